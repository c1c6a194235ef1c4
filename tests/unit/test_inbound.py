"""The inbound seam: typed values from every key, the key's robot checked, and nothing but `Rejected`
for anything wrong, whatever the bytes."""

import contextlib
import math

import msgpack
import numpy as np
import pytest

from protocol import inbound, messages
from protocol.errors import Rejected
from protocol.keys import Fleet, Robot
from tests.unit.test_protocol_wire import EXAMPLES

V = messages.SCHEMA_VERSION
ESTIMATE_KEYS = {"pi_tilde": "estimate/pi_tilde", "mu": "estimate/mu", "status": "estimate/status"}
KINDS_BY_KEY = {
    "lmid/r1/events": "event",
    "lmid/r1/events/head": "head",
    "lmid/r1/raw": "raw",
    "lmid/r1/raw/ack": "raw_ack",
    "lmid/r1/raw/outbox": "outbox",
    "lmid/r1/estimate/pi_tilde": "pi_tilde",
    "lmid/r1/estimate/mu": "mu",
    "lmid/r1/estimate/status": "status",
    "lmid/r1/policy": "policy",
    "lmid/r1/policy/active": "policy_active",
    "lmid/r1/diagnostics/estimator": "diagnostics",
    "lmid/r1/sensors/odometry": "odometry",
    "lmid/r1/sensors/camera": "camera",
    "lmid/r1/events/log": "gap",
}


def wire(kind, **change):
    return msgpack.packb({"v": V, **EXAMPLES[kind], **change})


@pytest.mark.parametrize(("key", "kind"), sorted(KINDS_BY_KEY.items()))
def test_every_key_reads_its_example_and_refuses_another_robots(key, kind):
    assert inbound.read(key, wire(kind)) is not None
    with pytest.raises(Rejected) as info:
        inbound.read(key, wire(kind, robot="r2"))
    assert info.value.reason == "wrong_robot"


def test_typed_values_carry_arrays_and_targets():
    estimate = inbound.read("lmid/r1/estimate/pi_tilde", wire("pi_tilde"))
    assert isinstance(estimate, inbound.PiTildeEstimate) and estimate.target == Robot("r1")
    assert estimate.pi_tilde.shape == (1, 1) and estimate.counts.dtype == np.int64
    policy = inbound.read("lmid/r1/policy", wire("policy"))
    assert policy.disabled == (("q2", "i"),)


def test_a_fleet_estimate_is_the_fleets_and_no_robots():
    fleet = inbound.read("lmid/fleet/estimate/p/mu", wire("mu", robot="fleet"))
    assert fleet.target == Fleet("p")
    for key, payload in (
        ("lmid/fleet/estimate/p/mu", wire("mu")),  # a robot's estimate on the fleet key
        ("lmid/fleet/estimate/q/mu", wire("mu", robot="fleet")),  # another plant's fleet
        ("lmid/r1/estimate/mu", wire("mu", robot="fleet")),  # the fleet's estimate on a robot key
    ):
        with pytest.raises(Rejected, match="wrong_robot"):
            inbound.read(key, payload)


@pytest.mark.parametrize(
    ("kind", "change"),
    [
        ("pi_tilde", {"concentration": ["a"]}),
        ("pi_tilde", {"concentration": [1.0, 2.0]}),
        ("pi_tilde", {"pi_tilde": [[0.5, 0.4]]}),
        ("pi_tilde", {"pi_tilde": [[0.5], [0.4]]}),
        ("pi_tilde", {"counts": [[1.5]]}),
        ("pi_tilde", {"counts": [[-1]]}),
        ("pi_tilde", {"theta": []}),
        ("mu", {"mu": [1.0, 2.0]}),
        ("mu", {"states": [1]}),
        ("policy", {"disabled": [["q2"]]}),
        ("policy", {"disabled": ["q2 i"]}),
        ("policy", {"version": 0}),
        ("raw", {"rseq": 0}),
        ("raw", {"floor": 9}),
        ("gap", {"first": 5, "last": 4}),
        ("head", {"seq": -1}),
        ("diagnostics", {"counts": {"x": "y"}}),
        ("diagnostics", {"agent": "robot"}),
    ],
)
def test_nested_shapes_are_checked(kind, change):
    key = next(k for k, v in KINDS_BY_KEY.items() if v == kind)
    with pytest.raises(Rejected, match=r"bad_field|wrong_robot"):
        inbound.read(key, wire(kind, **change))


@pytest.mark.parametrize(
    "key",
    ["lmid", "lmid/r1", "x/r1/events", "lmid/not a valid id/events/head", "lmid/r1/nothing", "lmid/fleet/events",
     "lmid/fleet/estimate/p/x", "lmid/" + "r" * 65 + "/events/head", "lmid/r1/sensors/radar",
     "lmid/r1/diagnostics/nobody"],
)  # fmt: skip
def test_keys_lmid_does_not_read_are_refused(key):
    with pytest.raises(Rejected) as info:
        inbound.read(key, wire("head"))
    assert info.value.reason in ("bad_key", "wrong_robot", "bad_field", "missing_field")


@pytest.mark.parametrize(
    ("parameters", "ok"),
    [
        ({}, True),
        ({"after": "12", "limit": "50"}, True),
        ({"after": "abc"}, False),
        ({"after": "-1"}, False),
        ({"limit": "0"}, False),
        ({"limit": "1e9"}, False),
        ({"after": "9" * 40}, False),
        ({"after": "1", "drop": "tables"}, False),
        ({"after": "١٢"}, False),  # digits, but not ASCII ones
    ],
)
def test_replay_parameters(parameters, ok):
    if ok:
        query = inbound.replay_query(parameters)
        assert query.limit <= inbound.MAX_REPLAY_LIMIT
    else:
        with pytest.raises(Rejected, match="bad_query"):
            inbound.replay_query(parameters)


def mutate(payload: bytes, rng) -> bytes:
    """Bytes flipped, cut, grown, or a value swapped for something of another type."""
    choice = int(rng.integers(5))
    if choice == 0 and payload:
        at = int(rng.integers(len(payload)))
        return payload[:at] + bytes([int(rng.integers(256))]) + payload[at + 1 :]
    if choice == 1:
        return payload[: int(rng.integers(len(payload) + 1))]
    if choice == 2:
        return payload + bytes(rng.integers(0, 256, int(rng.integers(1, 20))).astype(np.uint8))
    data = msgpack.unpackb(payload)
    strange = [None, True, -1, 2**64 - 1, 1e308, math.nan, "", "x" * 300, [], {}, [[1, [2]]], {"a": {"b": 1}}, b"\x00"]
    field = list(data)[int(rng.integers(len(data)))]
    data[field] = strange[int(rng.integers(len(strange)))]
    return msgpack.packb(data)


def test_no_bytes_make_the_seam_raise_anything_but_rejected(rng):
    """Twenty thousand mutated payloads on every key: each is read or `Rejected`, nothing else escapes."""
    for key, kind in sorted(KINDS_BY_KEY.items()):
        payload = wire(kind if kind != "event" else "event")
        for _ in range(1500):
            with contextlib.suppress(Rejected):
                inbound.read(key, mutate(payload, rng))
    deep = b"\x91" * 5000 + b"\x90"  # arrays nested far deeper than anything lmid sends
    for key in KINDS_BY_KEY:
        with pytest.raises(Rejected):
            inbound.read(key, deep)
