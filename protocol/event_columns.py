"""Event payloads as columns: the estimator's hot path, one interface with two parsers.

A burst of one robot's event payloads becomes `EventColumns`, four int64 arrays (seq, state
index, event index, policy version), which the estimator counts with numpy. `EventDecoder.decode`
returns them with a `Rejected` for each payload it refused; a payload is refused whole, for any
fault of any of its events: not a valid event message (schema), another robot's, a state, event or
transition the plant lacks, seq < 1 or policy < 0.

Two parsers give identical results, chosen by name (`parser=`, or $LMID_EVENT_PARSER):
- "compiled" (`_event_columns.c`): one pass over the whole burst in C, no Python object per event.
  It accepts only the plain case (exactly the schema's fields, each once, `v` an int); for a burst
  holding anything else it returns None, and each payload is tried alone, the ones it still
  refuses taking the reference path below, which accepts them or names their fault. So it never
  accepts what the reference refuses (tests/unit/test_event_columns.py checks thousands of
  mutated payloads), and what it accepts reads the same.
- "python": the reference path for every payload: msgpack, then the schema, then the plant.
"auto", the default, is "compiled" where the extension was built and "python" where it was not
(an install on a machine without a C compiler): `pip install` builds it when it can.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import numpy as np

from protocol import messages
from protocol.errors import InputError, Reason, Rejected
from protocol.plant import Plant

try:
    import protocol._event_columns as _compiled
except ImportError:  # built without a C compiler: the pure path serves
    _compiled = None  # type: ignore[assignment]

PARSER_ENV = "LMID_EVENT_PARSER"
PARSERS = ("auto", "compiled", "python")


class EventColumns(NamedTuple):
    """Events in arrival order, one int64 array per field the estimator counts."""

    seq: np.ndarray
    state: np.ndarray
    event: np.ndarray
    policy: np.ndarray

    @classmethod
    def of_rows(cls, rows: list[tuple[int, int, int, int]]) -> EventColumns:
        """Columns of (seq, state, event, policy) rows; none gives empty columns."""
        table = np.array(rows, dtype=np.int64).reshape(len(rows), 4)
        return cls(*(np.ascontiguousarray(column) for column in table.T))

    @classmethod
    def joined(cls, parts: list[EventColumns]) -> EventColumns:
        """The events of `parts`, one after the other."""
        if not parts:
            return cls.of_rows([])
        return cls(*(np.concatenate(column) for column in zip(*parts, strict=True)))

    @property
    def size(self) -> int:
        """The number of events."""
        return len(self.seq)


class Decoded(NamedTuple):
    """What a burst of payloads held: the events of the payloads accepted, in order, and why each other
    payload was refused."""

    columns: EventColumns
    rejected: list[Rejected]


def compiled_available() -> bool:
    return _compiled is not None


def parser_name(requested: str | None = None) -> str:
    """The parser to use: `requested`, else $LMID_EVENT_PARSER, else "auto", resolved to one that exists."""
    name = requested or os.environ.get(PARSER_ENV) or "auto"
    if name not in PARSERS:
        raise InputError(f"{name!r} is not an event parser; choose one of {PARSERS}")
    if name == "compiled" and _compiled is None:
        raise InputError("the compiled event parser is not built here (no C compiler at install); use 'python'")
    if name == "auto":
        return "compiled" if _compiled is not None else "python"
    return name


class EventDecoder:
    """One plant's event parser: its names and δ, and the parser chosen."""

    def __init__(self, plant: Plant, parser: str | None = None) -> None:
        self.plant = plant
        self.parser = parser_name(parser)
        self._table = None
        if self.parser == "compiled":
            delta = np.ascontiguousarray(plant.delta, dtype=np.int64)
            self._table = _compiled.table(
                list(plant.state_names), list(plant.event_names), delta.tobytes(), messages.SCHEMA_VERSION
            )

    def decode(self, payloads: list[bytes], robot: str) -> Decoded:
        """The events of `robot` in `payloads`, and a `Rejected` per payload refused."""
        if self._table is not None:
            whole = self._compiled(payloads, robot)
            if whole is not None:
                return Decoded(whole, [])
        parts: list[EventColumns] = []
        rejected: list[Rejected] = []
        for payload in payloads:
            columns = self._compiled([payload], robot) if self._table is not None else None
            if columns is None:
                try:
                    columns = EventColumns.of_rows(event_rows(self.plant, payload, robot))
                except Rejected as exc:
                    rejected.append(exc)
                    continue
            parts.append(columns)
        return Decoded(EventColumns.joined(parts), rejected)

    def _compiled(self, payloads: list[bytes], robot: str) -> EventColumns | None:
        parsed = _compiled.columns(
            self._table, payloads, robot, messages.MAX_PAYLOAD_BYTES, messages.MAX_EVENTS_PER_MESSAGE
        )
        if parsed is None:
            return None
        seq, state, event, policy = np.frombuffer(parsed, dtype=np.int64).reshape(4, -1)
        return EventColumns(seq, state, event, policy)


def event_rows(plant: Plant, payload: bytes, robot: str) -> list[tuple[int, int, int, int]]:
    """The reference reading of one payload: (seq, state, event, policy) per event, or `Rejected`."""
    data = messages.unpack(payload)
    items = data if isinstance(data, list) else [data]
    if len(items) > messages.MAX_EVENTS_PER_MESSAGE:
        raise Rejected(Reason.OVERSIZED, f"{len(items)} events in one payload")
    return [_row(plant, item, robot) for item in items]


def _row(plant: Plant, event: Any, robot: str) -> tuple[int, int, int, int]:
    messages.check("event", event)
    if event["robot"] != robot:
        raise Rejected(Reason.WRONG_ROBOT, f"an event of {event['robot'][:64]!r} among the events of {robot!r}")
    state = plant.state_index.get(event["state"])
    if state is None:
        raise Rejected(Reason.UNKNOWN_STATE, f"{event['state'][:64]!r}")
    index = plant.event_index.get(event["event"])
    if index is None:
        raise Rejected(Reason.UNKNOWN_EVENT, f"{event['event'][:64]!r}")
    target = plant.delta[state, index]
    if target < 0 or plant.state_names[target] != event["next"]:
        raise Rejected(Reason.NO_TRANSITION, f"{event['state']} --{event['event']}--> {event['next'][:64]}")
    if event["seq"] < 1 or event["policy"] < 0 or event["seq"] >= 2**63 or event["policy"] >= 2**63:
        raise Rejected(Reason.BAD_FIELD, f"seq {event['seq']} / policy {event['policy']} out of range")
    return event["seq"], state, index, event["policy"]
