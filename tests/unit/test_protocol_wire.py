"""Keys and messages: every kind round-trips, and every kind of malformed payload has its reason."""

import math

import msgpack
import pytest

from protocol import keys, messages

EXAMPLES = {
    "event": {"robot": "r1", "seq": 1, "t": 1.5, "state": "q0", "event": "s", "next": "q1", "policy": 0},
    "raw": {"robot": "r1", "t": 1.5, "state": "q0", "event": "s", "next": "q1", "policy": 0},
    "head": {"robot": "r1", "seq": 9, "t": 2.0},
    "pi_tilde": {
        "robot": "r1",
        "seq": 1,
        "t": 0.0,
        "theta": [0.05],
        "states": ["q0"],
        "events": ["s"],
        "pi_tilde": [[0.95]],
        "counts": [[3]],
        "n_events": 3,
    },
    "mu": {
        "robot": "r1",
        "seq": 1,
        "t": 0.0,
        "states": ["q0"],
        "mu": [0.1],
        "mu_supervised": [0.1],
        "policy": 0,
        "n_events": 3,
    },
    "status": {
        "robot": "r1",
        "seq": 1,
        "t": 0.0,
        "n_events": 3,
        "gaussian": {},
        "perron_frobenius": {},
        "prior_rows": [],
    },
    "policy": {"robot": "r1", "version": 2, "t": 0.0, "disabled": [["q2", "i"]], "based_on": 1700},
    "policy_active": {"robot": "r1", "version": 2, "t": 0.0},
    "diagnostics": {
        "robot": "r1",
        "agent": "estimator",
        "t": 0.0,
        "counts": {"nan": 1},
        "reason": "nan",
        "detail": "x",
    },
    "plant": {"robot": "r1", "plant": {"name": "p"}},
}


def test_every_schema_has_an_example():
    assert set(EXAMPLES) == set(messages.SCHEMAS)


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_round_trip(kind):
    decoded = messages.decode(kind, messages.encode(kind, EXAMPLES[kind]))
    assert decoded == {"v": messages.SCHEMA_VERSION, **EXAMPLES[kind]}


def test_events_travel_one_or_many():
    one = messages.encode_many("event", [EXAMPLES["event"]])
    many = messages.encode_many("event", [EXAMPLES["event"], {**EXAMPLES["event"], "seq": 2}])
    assert isinstance(msgpack.unpackb(one), dict) and len(messages.decode_many("event", many)) == 2


def pack(obj) -> bytes:
    return msgpack.packb(obj)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\x00", "not_msgpack"),
        (pack([1, 2]), "not_a_map"),
        (pack({**EXAMPLES["head"], "v": 99}), "version"),
        (pack({"v": 1, "robot": "r1", "t": 1.0}), "missing_field"),
        (pack({"v": 1, "robot": "r1", "seq": "9", "t": 1.0}), "bad_field"),
        (pack({"v": 1, "robot": "r1", "seq": True, "t": 1.0}), "bad_field"),
        (pack({"v": 1, "robot": "r1", "seq": 9, "t": math.nan}), "nan"),
        (b"\x00" * (messages.MAX_PAYLOAD_BYTES + 1), "oversized"),
    ],
)
def test_malformed_payloads_have_reasons(payload, reason):
    with pytest.raises(messages.DecodeError) as info:
        messages.decode("head", payload)
    assert info.value.reason == reason


def test_nan_deep_inside_a_matrix_is_caught():
    bad = {**EXAMPLES["pi_tilde"], "v": 1, "pi_tilde": [[math.inf]]}
    with pytest.raises(messages.DecodeError, match="nan"):
        messages.decode("pi_tilde", pack(bad))


def test_an_array_with_one_bad_event_is_rejected_whole():
    payload = pack([{**EXAMPLES["event"], "v": 1}, {**EXAMPLES["event"], "v": 1, "seq": "2"}])
    with pytest.raises(messages.DecodeError, match="bad_field"):
        messages.decode_many("event", payload)


@pytest.mark.parametrize("robot", ["", "a/b", "fleet", "x" * 65, "r*", "r 1", "@r"])
def test_invalid_robot_ids(robot):
    with pytest.raises(keys.KeyExprError, match="invalid robot id"):
        keys.events(robot)


def test_keys_and_matching():
    assert keys.events("r1") == "lmid/r1/events"
    assert keys.fleet_estimate("pioneer-2at", "mu") == "lmid/fleet/estimate/pioneer-2at/mu"
    assert keys.robot_pattern(None, "events") == ["lmid/*/events"]
    assert keys.matches("lmid/*/events", "lmid/r1/events")
    assert not keys.matches("lmid/*/events", "lmid/r1/events/log")
    assert keys.matches("lmid/**", "lmid/r1/events/log")
    assert not keys.matches("lmid/*/x", "lmid/@adv/x")
    assert keys.robot_of("lmid/r7/policy/active") == "r7"
