"""The two event parsers: the compiled one against the reference, on valid and on mutated payloads.

The compiled pass may refuse what the reference accepts (the decoder then takes the reference path),
but it must never accept what the reference rejects, and what it accepts must read the same. The
two `EventDecoder`s, compiled and pure Python, must then give identical results on any burst.
"""

from __future__ import annotations

import contextlib
import math
import struct

import msgpack
import numpy as np
import pytest

from protocol import _event_columns, messages
from protocol.errors import InputError, Rejected
from protocol.event_columns import EventColumns, EventDecoder, event_rows
from tests.support.events import events_from

ROBOT = "r1"


def pairs_map(pairs: list[tuple[object, bytes]]) -> bytes:
    """A msgpack map from (key, encoded value) pairs, which may repeat a key."""
    assert len(pairs) < 16
    return bytes([0x80 | len(pairs)]) + b"".join(msgpack.packb(k) + v for k, v in pairs)


def int_forms(value: int) -> list[bytes]:
    """Every msgpack encoding of `value` that holds it."""
    forms = [msgpack.packb(value)]
    for tag, fmt in ((0xCC, ">B"), (0xCD, ">H"), (0xCE, ">I"), (0xCF, ">Q"), (0xD0, ">b"), (0xD1, ">h")):
        with contextlib.suppress(struct.error):  # a form too narrow for the value
            forms.append(bytes([tag]) + struct.pack(fmt, value))
    forms += [bytes([0xD2]) + struct.pack(">i", value), bytes([0xD3]) + struct.pack(">q", value)]
    return forms


V = messages.SCHEMA_VERSION


def reference(plant, payload: bytes, robot: str) -> list[tuple[int, int, int, int]] | None:
    """What the reference path reads from `payload` alone: (seq, state, event, policy) per event,
    or None if it refuses any part of it (the payload, the robot, or an event's meaning)."""
    try:
        return event_rows(plant, payload, robot)
    except Rejected:
        return None


class Compiled:
    """The compiled pass alone (what the decoder tries first): columns, or None."""

    def __init__(self, plant) -> None:
        delta = np.ascontiguousarray(plant.delta, dtype=np.int64).tobytes()
        self.table = _event_columns.table(list(plant.state_names), list(plant.event_names), delta, V)

    def decode(self, payloads, robot):
        parsed = _event_columns.columns(
            self.table, payloads, robot, messages.MAX_PAYLOAD_BYTES, messages.MAX_EVENTS_PER_MESSAGE
        )
        return None if parsed is None else EventColumns(*np.frombuffer(parsed, dtype=np.int64).reshape(4, -1))


def rows_of(columns: EventColumns) -> list[tuple[int, int, int, int]]:
    return list(zip(*(c.tolist() for c in columns), strict=True))


def mutations(event: dict, rng: np.random.Generator) -> bytes:
    """One event payload, changed in one of many ways, some harmless."""
    values = [
        "q0", "q99", "", ROBOT, "r2", 0, 1, -1, 2**63, 2**64 - 1, 1.0, 0.5, math.nan, math.inf, -math.inf,
        True, False, None, b"q0", [1], {"a": 1},
    ]  # fmt: skip
    fields = [(k, msgpack.packb(v)) for k, v in {"v": V, **event}.items()]
    kind = int(rng.integers(9))
    name = fields[int(rng.integers(len(fields)))][0]
    if kind == 0:  # a field takes another value
        value = values[int(rng.integers(len(values)))]
        fields = [(k, msgpack.packb(value) if k == name else v) for k, v in fields]
    elif kind == 1:  # a field is missing
        fields = [(k, v) for k, v in fields if k != name]
    elif kind == 2:  # an extra field
        fields.insert(int(rng.integers(len(fields) + 1)), ("note", msgpack.packb("x")))
    elif kind == 3:  # a repeated key
        fields.append((name, dict(fields)[name]))
    elif kind == 4:  # an int in another of its encodings
        if isinstance(event.get(name, 1), int):
            forms = int_forms(event.get(name, 1))
            fields = [(k, forms[int(rng.integers(len(forms)))] if k == name else v) for k, v in fields]
    elif kind == 5:  # t as float32
        fields = [(k, b"\xca" + struct.pack(">f", 0.25) if k == "t" else v) for k, v in fields]
    payload = pairs_map([(k, v) for k, v in fields])
    if kind == 6:  # a byte flipped
        at = int(rng.integers(len(payload)))
        payload = payload[:at] + bytes([int(rng.integers(256))]) + payload[at + 1 :]
    elif kind == 7:  # truncated, or with bytes trailing
        payload = payload[: int(rng.integers(len(payload)))] if rng.random() < 0.5 else payload + b"\x00"
    elif kind == 8:  # inside an array, maybe with a valid neighbour, maybe nested once more
        valid = msgpack.packb({"v": V, **event})
        payload = b"\x92" + payload + valid if rng.random() < 0.7 else b"\x91\x91" + payload
    return payload


@pytest.fixture
def parser(pioneer):
    return Compiled(pioneer)


def test_valid_bursts_read_as_the_reference_reads_them(pioneer, parser, rng):
    events = events_from(pioneer, ROBOT, rng, 500)
    singles = [messages.encode_many("event", [e]) for e in events[:200]]
    batches = [messages.encode_many("event", events[k : k + 60]) for k in range(200, 500, 60)]
    payloads = [*singles, *batches, msgpack.packb([])]
    columns = parser.decode(payloads, ROBOT)
    assert columns is not None
    assert rows_of(columns) == [row for p in payloads for row in reference(pioneer, p, ROBOT)]
    assert rows_of(columns)[:2] == [
        (e["seq"], pioneer.state_index[e["state"]], pioneer.event_index[e["event"]], e["policy"]) for e in events[:2]
    ]
    assert parser.decode([], ROBOT).size == 0


def test_every_integer_encoding_and_float32_time_are_read(pioneer, parser, rng):
    event = {**events_from(pioneer, ROBOT, rng, 1)[0], "seq": 7, "policy": 3}
    for seq in int_forms(7):
        for policy in int_forms(3):
            fields = {k: msgpack.packb(v) for k, v in {"v": V, **event}.items()} | {"seq": seq, "policy": policy}
            fields["t"] = b"\xca" + struct.pack(">f", 1.5)
            columns = parser.decode([pairs_map(list(fields.items()))], ROBOT)
            assert columns is not None and rows_of(columns)[0][::3] == (7, 3)


def test_mutated_payloads_are_never_accepted_where_the_reference_refuses(pioneer, parser, rng):
    events = events_from(pioneer, ROBOT, rng, 3000)
    accepted = refused_by_both = 0
    for event in events:
        payload = mutations(event, rng)
        expected = reference(pioneer, payload, ROBOT)
        columns = parser.decode([payload], ROBOT)
        if columns is not None:
            assert expected is not None, payload
            assert rows_of(columns) == expected
            accepted += 1
        refused_by_both += columns is None and expected is None
    assert accepted > 300 and refused_by_both > 1000  # both sides of the property were exercised


def test_one_bad_payload_refuses_the_burst(pioneer, parser, rng):
    good = [messages.encode_many("event", [e]) for e in events_from(pioneer, ROBOT, rng, 3)]
    wrong_robot = messages.encode_many("event", [{**events_from(pioneer, "r2", rng, 1)[0]}])
    for bad in (b"\xc1", wrong_robot, b"\x00" * (messages.MAX_PAYLOAD_BYTES + 1), b""):
        assert parser.decode([good[0], bad, good[1]], ROBOT) is None
    assert parser.decode(good, ROBOT) is not None


def test_a_count_beyond_what_the_payload_can_hold_is_refused_before_allocating(parser):
    huge_claim = b"\xdd" + struct.pack(">I", 2**32 - 1) + b"\x80" * 64
    many_claims = [b"\xdc" + struct.pack(">H", 60_000) + b"\x80" * 10] * 1000
    assert parser.decode([huge_claim], ROBOT) is None
    assert parser.decode(many_claims, ROBOT) is None


def test_the_table_refuses_repeated_names_and_a_delta_of_the_wrong_size():
    delta = np.zeros((2, 1), dtype=np.int64).tobytes()
    with pytest.raises(ValueError, match="twice"):
        _event_columns.table(["a", "a"], ["x"], delta, V)
    with pytest.raises(ValueError, match="n_states"):
        _event_columns.table(["a", "b"], ["x"], delta[:8], V)
    with pytest.raises(TypeError):
        _event_columns.columns(_event_columns.table(["a", "b"], ["x"], delta, V), ["not bytes"], ROBOT, 10, 10)


def test_the_compiled_and_the_pure_python_decoders_give_identical_results(pioneer, rng):
    """The one interface, two implementations: on bursts mixing valid, unusual and broken payloads,
    the same events counted in the same order, and the same payloads refused for the same reasons."""
    compiled, pure = EventDecoder(pioneer, "compiled"), EventDecoder(pioneer, "python")
    events = events_from(pioneer, ROBOT, rng, 4000)
    for start in range(0, 4000, 40):
        burst = [
            messages.encode_many("event", [e]) if rng.random() < 0.6 else mutations(e, rng)
            for e in events[start : start + 40]
        ]
        a, b = compiled.decode(burst, ROBOT), pure.decode(burst, ROBOT)
        assert rows_of(a.columns) == rows_of(b.columns)
        assert [(r.reason, r.detail) for r in a.rejected] == [(r.reason, r.detail) for r in b.rejected]
    assert compiled.parser == "compiled" and pure.parser == "python"


def test_a_refused_payload_is_refused_alone_with_its_reason(pioneer, rng):
    for decoder in (EventDecoder(pioneer, "compiled"), EventDecoder(pioneer, "python")):
        good = [messages.encode_many("event", [e]) for e in events_from(pioneer, ROBOT, rng, 3)]
        other = messages.encode_many("event", events_from(pioneer, "r2", rng, 1))
        decoded = decoder.decode([good[0], b"\xc1", good[1], other, good[2]], ROBOT)
        assert decoded.columns.size == 3
        assert [r.reason for r in decoded.rejected] == ["not_msgpack", "wrong_robot"]


def test_an_unknown_parser_name_lists_the_known_ones(pioneer):
    with pytest.raises(InputError, match="choose one of"):
        EventDecoder(pioneer, "fortran")
