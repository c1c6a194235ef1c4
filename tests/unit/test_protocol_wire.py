"""Keys and messages: every kind round-trips, and every kind of malformed payload has its reason."""

import math

import msgpack
import pytest

from protocol import keys, messages
from protocol.errors import Rejected

V = messages.SCHEMA_VERSION

EXAMPLES = {
    "event": {"robot": "r1", "seq": 1, "t": 1.5, "state": "q0", "event": "s", "next": "q1", "policy": 0},
    "raw": {
        "robot": "r1",
        "t": 1.5,
        "state": "q0",
        "event": "s",
        "next": "q1",
        "policy": 0,
        "epoch": 1,
        "rseq": 4,
        "floor": 2,
    },
    "raw_ack": {"robot": "r1", "epoch": 1, "rseq": 3, "t": 1.6},
    "outbox": {"robot": "r1", "epoch": 1, "executed": 40, "unacknowledged": 3, "dropped": 0, "t": 1.7},
    "gap": {"robot": "r1", "first": 10, "last": 20, "reason": "unlogged", "t": 0.0},
    "head": {"robot": "r1", "seq": 9, "t": 2.0, "state": "q1"},
    "pi_tilde": {
        "robot": "r1",
        "plant": "p",
        "seq": 1,
        "t": 0.0,
        "theta": [0.05],
        "states": ["q0"],
        "events": ["s"],
        "pi_tilde": [[0.95]],
        "counts": [[3]],
        "n_events": 3,
        "concentration": [3.5],
        "mode": "cumulative",
    },
    "mu": {
        "robot": "r1",
        "plant": "p",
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
        "plant": "p",
        "seq": 1,
        "t": 0.0,
        "n_events": 3,
        "gaussian": {},
        "perron_frobenius": {},
        "prior_rows": [],
        "intervals": {},
        "gaps": {"missing": 0, "declared": []},
    },
    "policy": {"robot": "r1", "version": 2, "t": 0.0, "disabled": [["q2", "i"]], "based_on": 1700},
    "policy_active": {"robot": "r1", "version": 2, "t": 0.0, "disabled": [["q2", "i"]]},
    "diagnostics": {
        "robot": "r1",
        "agent": "estimator",
        "t": 0.0,
        "counts": {"nan": 1},
        "reason": "nan",
        "detail": "x",
    },
    "plant": {"robot": "r1", "plant": {"name": "p"}},
    "odometry": {
        "robot": "r1",
        "t": 0.1,
        "x_m": 1.0,
        "y_m": 2.0,
        "heading_rad": 0.5,
        "v_mm_s": 250.0,
        "omega_deg_s": 3,
    },
    "sonar": {"robot": "r1", "t": 0.1, "angles_rad": [0.0, 1.5], "ranges_m": [2.0, 5.0]},
    "laser": {
        "robot": "r1",
        "t": 0.2,
        "angle_min_rad": -1.57,
        "angle_max_rad": 1.57,
        "angle_increment_rad": 3.14,
        "range_min_m": 0.05,
        "range_max_m": 8.0,
        "ranges_m": [1.0, 2.0],
    },
    "camera": {
        "robot": "r1",
        "t": 0.1,
        "lighting": 0.8,
        "detections": [{"kind": "goal", "bearing_rad": 0.1, "range_m": 3.0}],
    },
    "gripper": {"robot": "r1", "t": 0.1, "holding": "object1", "result": "grabbed", "results": 1},
    "estimate_batch": {
        "shard": "a",
        "plant": "p",
        "t": 1.0,
        "states": ["q0", "q1"],
        "events": ["s"],
        "theta": [0.1, 0.1],
        "mode": "cumulative",
        "cells": [[0, 0], [1, 0]],
        "robots": ["r1", "r2"],
        "seq": [5, 6],
        "n_events": [3, 0],
        "policy": [0, 1],
        "mu": [[0.5, -0.2], [0.1, 0.0]],
        "mu_supervised": [[0.5, -0.2], [0.1, 0.0]],
        "decide": [0],
        "pi_tilde": [[0.9, 0.9]],
        "counts": [[2, 1]],
        "evidence": [[2, 1]],
        "segments": [[1, 1]],
        "concentration": [[3.0, 2.0]],
    },
    # one process's robots at once: each robot's one-robot payload as bytes
    "event_batch": {"gen": "g1", "t": 0.1, "robots": {"r1": b"\x91\x80", "r2": b"\x90"}},
    "raw_batch": {"gen": "g1", "t": 0.1, "robots": {"r1": b"\x90"}},
    "ack_batch": {"gen": "g1", "t": 0.1, "robots": {}},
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
        (pack({"v": V, "robot": "r1", "t": 1.0}), "missing_field"),
        (pack({"v": V, "robot": "r1", "seq": "9", "t": 1.0}), "bad_field"),
        (pack({"v": V, "robot": "r1", "seq": True, "t": 1.0}), "bad_field"),
        (pack({"v": V, "robot": "r1", "seq": 9, "t": math.nan}), "nan"),
        (pack({**EXAMPLES["head"], "v": float(V)}), "version"),
        (b"\x00" * (messages.MAX_PAYLOAD_BYTES + 1), "oversized"),
    ],
)
def test_malformed_payloads_have_reasons(payload, reason):
    with pytest.raises(Rejected) as info:
        messages.decode("head", payload)
    assert info.value.reason == reason


def test_nan_deep_inside_a_matrix_is_caught():
    bad = {**EXAMPLES["pi_tilde"], "v": V, "pi_tilde": [[math.inf]]}
    with pytest.raises(Rejected, match="nan"):
        messages.decode("pi_tilde", pack(bad))


def test_an_array_with_one_bad_event_is_rejected_whole():
    payload = pack([{**EXAMPLES["event"], "v": V}, {**EXAMPLES["event"], "v": V, "seq": "2"}])
    with pytest.raises(Rejected, match="bad_field"):
        messages.decode_many("event", payload)


@pytest.mark.parametrize("robot", ["", "a/b", "fleet", "x" * 65, "r*", "r 1", "@r"])
def test_invalid_robot_ids(robot):
    with pytest.raises(keys.KeyExprError, match="invalid robot id"):
        keys.events(robot)


def test_keys_and_matching():
    assert keys.events("r1") == "lmid/r1/events"
    assert keys.fleet_estimate("pioneer-2at", "mu") == "lmid/fleet/estimate/pioneer-2at/mu"
    assert keys.estimate(keys.Robot("pioneer-2at"), "mu") == "lmid/pioneer-2at/estimate/mu"
    assert keys.route("lmid/fleet/estimate/pioneer-2at/mu").target == keys.Fleet("pioneer-2at")
    assert keys.route("lmid/pioneer-2at/estimate/mu").target == keys.Robot("pioneer-2at")
    assert keys.diagnostics("r1", "estimator") == "lmid/r1/diagnostics/estimator"
    assert keys.robot_pattern(None, "events") == ["lmid/*/events"]
    assert keys.matches("lmid/*/events", "lmid/r1/events")
    assert not keys.matches("lmid/*/events", "lmid/r1/events/log")
    assert keys.matches("lmid/**", "lmid/r1/events/log")
    assert not keys.matches("lmid/*/x", "lmid/@adv/x")
    assert keys.robot_of("lmid/r7/policy/active") == "r7"


def test_every_reading_of_the_physics_robot_is_a_valid_sensor_message():
    from robot_sim.cd import readings
    from robot_sim.physics.env import Command, PhysicsRobot

    robot = PhysicsRobot()
    seen = set()
    observation, _ = robot.reset(seed=3)
    for _ in range(20):
        for name, reading in observation.items():
            decoded = messages.decode_sensor(name, messages.encode(name, {"robot": "r1", **reading}))
            assert decoded["t"] == reading["t"]
            readings.check(name, decoded)  # and plausible: the C/D generator's bounds refuse no real reading
            seen.add(name)
        observation, *_ = robot.step(Command(200.0, 10.0, "grab"))
    assert seen == set(messages.SENSORS)


def test_the_unwrapped_heading_of_a_robot_that_keeps_turning_is_plausible():
    """Odometry heading accumulates every turn; a long mission passes any small multiple of π."""
    from robot_sim.cd import readings
    from robot_sim.physics.env import Command, PhysicsRobot

    robot = PhysicsRobot()
    observation, _ = robot.reset(seed=3)
    for _ in range(20_000):
        if abs(observation["odometry"]["heading_rad"]) > 6 * math.pi:
            break
        readings.check("odometry", observation["odometry"])
        observation, *_ = robot.step(Command(0.0, 90.0))
    assert abs(observation["odometry"]["heading_rad"]) > 6 * math.pi
    readings.check("odometry", observation["odometry"])


@pytest.mark.parametrize(
    ("name", "change", "reason"),
    [
        ("camera", {"detections": [{"kind": "goal", "bearing_rad": 0.1}]}, "bad_field"),
        ("camera", {"detections": ["goal"]}, "bad_field"),
        ("camera", {"detections": [{"kind": "goal", "bearing_rad": math.nan, "range_m": 1.0}]}, "nan"),
        ("sonar", {"ranges_m": [1.0]}, "bad_field"),
        ("sonar", {"ranges_m": ["far", 1.0]}, "bad_field"),
        ("laser", {"ranges_m": [1.0, math.inf]}, "nan"),
        ("gripper", {"results": "1"}, "bad_field"),
    ],
)
def test_malformed_sensor_readings_are_refused_with_a_reason(name, change, reason):
    with pytest.raises(Rejected) as info:
        messages.decode_sensor(name, pack({"v": V, **EXAMPLES[name], **change}))
    assert info.value.reason == reason


def test_an_unknown_sensor_is_refused():
    with pytest.raises(Rejected) as info:
        messages.decode_sensor("radar", pack({"v": V, **EXAMPLES["sonar"]}))
    assert info.value.reason == "bad_key"


EVENT = {**EXAMPLES["event"], "v": V}


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({}, None),
        ({"t": 3}, None),
        ({"v": float(V)}, "version"),  # the version is a whole number, as both parsers read it
        ({"note": "x"}, None),  # a field the schema does not name travels on
        ({"v": V + 1}, "version"),
        ({"seq": True}, "bad_field"),
        ({"seq": "1"}, "bad_field"),
        ({"state": 3}, "bad_field"),
        ({"policy": 1.5}, "bad_field"),
        ({"t": math.nan}, "nan"),
        ({"t": -math.inf}, "nan"),
        ({"next": None}, "bad_field"),
    ],
)
def test_event_payloads_alone_or_in_an_array_are_refused_with_their_reason(change, reason):
    event = {**EVENT, **change}
    for payload in (pack(event), pack([EVENT, event])):
        if reason is None:
            assert messages.decode_many("event", payload)[-1] == event
        else:
            with pytest.raises(Rejected) as info:
                messages.decode_many("event", payload)
            assert info.value.reason == reason
    with pytest.raises(Rejected, match="missing_field"):
        messages.decode_many("event", pack({k: v for k, v in EVENT.items() if k != "seq"}))


@pytest.mark.parametrize(
    ("name", "change"),
    [
        ("odometry", {"x_m": 1e30}),
        ("odometry", {"t": 1e300}),
        ("odometry", {"heading_rad": 1e15}),
        ("laser", {"ranges_m": [1.0] * 20_000}),
        ("laser", {"angle_increment_rad": 1e15}),
        ("sonar", {"ranges_m": [-1.0, 2.0]}),
        ("camera", {"detections": [{"kind": "goal", "bearing_rad": 1e15, "range_m": 3.0}]}),
        ("camera", {"detections": [{"kind": "goal", "bearing_rad": 0.1, "range_m": 3.0}] * 1000}),
    ],
)
def test_absurd_readings_are_refused_before_any_filter_sees_them(name, change):
    from robot_sim.cd import readings

    with pytest.raises(Rejected, match="bad_field"):
        readings.check(name, {**EXAMPLES[name], **change})
