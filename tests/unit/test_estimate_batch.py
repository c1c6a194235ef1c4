"""A shard's batch (`protocol.batches`): what the core builds is what inbound reads, entry for entry the
estimates each robot's own keys carry; bad entries are refused one by one, bad columns whole; and the
owners' check refuses a robot that is not the publishing shard's."""

import msgpack
import numpy as np
import pytest

from estimator.service import EstimatorCore
from protocol import batches, inbound, keys, messages
from protocol.errors import InputError, Rejected
from protocol.keys import Robot
from supervisor.owners import CLAIM_S, ShardOwners
from tests.support.events import events_from, ingest

KEY = keys.shard_batch("a")


def _core(pioneer, rng, robots):
    core = EstimatorCore(pioneer)
    mask = np.zeros(pioneer.delta.shape, dtype=bool)
    mask[pioneer.state_index["q2"], pioneer.event_index["i"]] = True
    for k, robot in enumerate(robots):
        if k % 2:  # every other robot under a policy: censored rows, the slow path
            core.note_policy(robot, 1, [("q2", "i")])
            ingest(core, events_from(pioneer, robot, rng, 300 + 50 * k, enabled=~mask, policy=1))
        else:
            ingest(core, events_from(pioneer, robot, rng, 5 + 100 * k))
    return core


def _wire(payload, **change):
    message = msgpack.unpackb(payload)
    message.update(change)
    return msgpack.packb(message)


def test_a_batch_round_trips_and_each_entry_is_the_robots_own_estimate(pioneer, rng):
    robots = [f"r{k}" for k in range(6)]
    core = _core(pioneer, rng, robots)
    seqs = list(range(10, 16))
    (batch,) = core.estimate_batches("a", robots, seqs, {"r1", "r2", "r5"}, 7.0)
    read = inbound.read(KEY, batches.encode(batch))
    assert isinstance(read, inbound.EstimateBatch) and read.robots == tuple(robots) and not read.refused
    for name in ("seq", "n_events", "policy", "mu", "mu_supervised", "decide", "pi_tilde", "counts", "evidence"):
        np.testing.assert_array_equal(getattr(read, name), getattr(batch, name), err_msg=name)
    for k, (robot, mu) in enumerate(zip(robots, read.mu_estimates(), strict=True)):
        alone = core.messages(Robot(robot), seqs[k], 7.0, status=False)
        assert batches.mu_fields(read, k) == alone["mu"]  # the per-robot μ, bit for bit
        own = inbound.read(keys.estimate(robot, "mu"), messages.encode("mu", alone["mu"]))
        assert (mu.target, mu.seq, mu.n_events, mu.policy) == (own.target, own.seq, own.n_events, own.policy)
        np.testing.assert_array_equal(mu.mu_supervised, own.mu_supervised)
    decided = {d.target.id: d for d in read.decisions()}
    assert sorted(decided) == ["r1", "r2", "r5"]
    for robot, estimate in decided.items():
        own = inbound.read(keys.estimate(robot, "pi_tilde"), messages.encode("pi_tilde", core.messages(
            Robot(robot), estimate.seq, 7.0, status=False)["pi_tilde"]))  # fmt: skip
        for name in ("pi_tilde", "counts", "evidence", "segments", "concentration", "theta"):
            np.testing.assert_array_equal(getattr(estimate, name), getattr(own, name), err_msg=f"{robot} {name}")
        assert (estimate.n_events, estimate.states, estimate.events) == (own.n_events, own.states, own.events)


def test_a_batch_with_its_columns_as_lists_reads_as_the_packed_one(pioneer, rng):
    """An earlier shard sent the numeric columns as msgpack lists: a mixed fleet reads both the same."""
    robots = [f"r{k}" for k in range(4)]
    (batch,) = _core(pioneer, rng, robots).estimate_batches("a", robots, [5, 6, 7, 8], {"r1", "r2"}, 1.0)
    payload = batches.encode(batch)
    message = msgpack.unpackb(payload)
    shapes = {"mu": (4, 17), "mu_supervised": (4, 17), "pi_tilde": (2, 35), "concentration": (2, 17)}
    as_lists = {
        name: np.frombuffer(value, dtype="<f8" if name in shapes else "<i8").reshape(shapes.get(name, (-1,))).tolist()
        for name, value in message.items()
        if isinstance(value, bytes)
    }
    for name in ("counts", "evidence"):
        as_lists[name] = np.array(as_lists[name]).reshape(2, 35).tolist()
    as_lists["segments"] = np.array(as_lists["segments"]).reshape(2, 17).tolist()
    packed, listed = inbound.read(KEY, payload), inbound.read(KEY, _wire(payload, **as_lists))
    for name in ("seq", "n_events", "policy", "mu", "mu_supervised", "decide", "pi_tilde", "counts", "evidence",
                 "segments", "concentration"):  # fmt: skip
        np.testing.assert_array_equal(getattr(listed, name), getattr(packed, name), err_msg=name)
        assert getattr(listed, name).dtype == getattr(packed, name).dtype, name


def test_bad_entries_are_refused_one_by_one_and_the_rest_stands(pioneer, rng):
    robots = ["r0", "r1", "r2", "r3"]
    (batch,) = _core(pioneer, rng, robots).estimate_batches("a", robots, [5, 6, 7, 8], set(robots), 1.0)
    payload = batches.encode(batch)
    bad = _wire(payload, robots=["r0", "fleet", "r0", "r3"], seq=[5, 6, 7, 0])
    read = inbound.read(KEY, bad)
    assert read.robots == ("r0",) and [r for r, _ in read.refused] == ["fleet", "r0", "r3"]
    assert {exc.reason for _, exc in read.refused} == {"bad_field"}
    assert [d.target.id for d in read.decisions()] == ["r0"] and read.mu.shape == (1, pioneer.n_states)
    np.testing.assert_array_equal(read.counts[0], batch.counts[0])


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"shard": "b"}, "wrong_robot"),  # another shard's batch on this shard's key
        ({"seq": [5, 6, 7]}, "bad_field"),  # a column shorter than the robots
        ({"mu": [[0.0]] * 4}, "bad_field"),  # μ not one per state
        ({"decide": [0, 0]}, "bad_field"),  # one robot's rule input twice
        ({"decide": [4]}, "bad_field"),  # past the robots
        ({"cells": [[99, 0]] * 35}, "bad_field"),  # a state the batch lacks
        ({"counts": [[-1] * 35] * 4}, "bad_field"),  # counts below zero
        ({"mu": [[float("nan")] * 17] * 4}, "nan"),
        ({"robots": [f"r{k}" for k in range(messages.MAX_BATCH_ROBOTS + 1)]}, "oversized"),
        ({"v": 1}, "version"),
        ({"mu": b"\x00" * 8}, "bad_field"),  # packed: not one per state and robot
        ({"seq": b"\x01" * 7}, "bad_field"),  # packed: not a whole number of int64
        ({"mu": np.full((4, 17), np.nan).tobytes()}, "nan"),
        ({"concentration": np.full((4, 17), np.inf).tobytes()}, "nan"),
        ({"counts": np.full((4, 35), -1, dtype="<i8").tobytes()}, "bad_field"),
        ({"decide": np.array([0, 0], dtype="<i8").tobytes()}, "bad_field"),
    ],
)
def test_a_batch_whose_columns_do_not_fit_together_is_refused_whole(pioneer, rng, change, reason):
    robots = ["r0", "r1", "r2", "r3"]
    (batch,) = _core(pioneer, rng, robots).estimate_batches("a", robots, [5, 6, 7, 8], set(robots), 1.0)
    with pytest.raises(Rejected) as info:
        inbound.read(KEY, _wire(batches.encode(batch), **change))
    assert info.value.reason == reason


def test_a_batch_key_names_a_shard_and_no_robot_is_called_so():
    assert keys.route(KEY).target == keys.Shard("a") and keys.route(KEY).kind == "estimate/batch"
    with pytest.raises(Rejected, match="not a shard batch key"):
        keys.route("lmid/shard/a/estimate/mu")
    with pytest.raises(keys.KeyExprError):
        keys.check_id("shard")
    used = ("lmid/*/estimate/*", "lmid/*/estimate/mu", "lmid/*/diagnostics/*", "lmid/fleet/**")  # watch, record
    assert not any(keys.matches(p, KEY) for p in used)


def test_the_encoder_refuses_what_the_wire_would_lose(pioneer, rng):
    (batch,) = _core(pioneer, rng, ["r0"]).estimate_batches("a", ["r0"], [1], {"r0"}, 1.0)
    off = np.argwhere(~pioneer.defined)[0]
    batch.counts[0, off[0], off[1]] = 1
    with pytest.raises(ValueError, match="off its cells"):
        batches.encode(batch)


def test_batches_split_past_their_size_and_keep_every_robot(pioneer, rng):
    from estimator.service import BATCH_ROBOTS

    core = EstimatorCore(pioneer)
    robots = [f"r{k}" for k in range(BATCH_ROBOTS + 5)]
    for robot in robots:
        core.track(robot)
    out = core.estimate_batches("a", robots, list(range(1, len(robots) + 1)), {robots[-1]}, 1.0)
    assert [len(b.robots) for b in out] == [BATCH_ROBOTS, 5]
    assert [b.robots[k] for b in out for k in b.decide.tolist()] == [robots[-1]]
    assert len(batches.encode(out[0])) < messages.MAX_PAYLOAD_BYTES


def test_a_robot_is_taken_only_from_the_shard_the_fleet_file_gives_it():
    owners = ShardOwners([("a", ["r1", "r2"]), ("b", ["r3"])])
    owners.check("a", "r1", 0.0)
    for shard, robot in (("b", "r1"), ("a", "r3"), ("a", "r9")):
        with pytest.raises(Rejected) as info:
            owners.check(shard, robot, 1e6)
        assert info.value.reason == "wrong_robot"
    with pytest.raises(InputError, match="in shards"):
        ShardOwners([("a", ["r1"]), ("b", ["r1"])])


def test_without_a_table_a_robot_is_its_first_shards_while_that_shard_speaks_for_it():
    owners = ShardOwners()
    owners.check("a", "r1", 0.0)
    for now in np.arange(0.5, 3 * CLAIM_S, 0.5):  # a keeps speaking: b is refused throughout
        owners.check("a", "r1", float(now))
        with pytest.raises(Rejected, match="which shard 'a' holds"):
            owners.check("b", "r1", float(now))
    silent_since = 3 * CLAIM_S - 0.5
    with pytest.raises(Rejected):
        owners.check("b", "r1", silent_since + CLAIM_S - 0.01)
    owners.check("b", "r1", silent_since + CLAIM_S)  # a silent for CLAIM_S: b takes the robot over
    with pytest.raises(Rejected):
        owners.check("a", "r1", silent_since + CLAIM_S + 0.1)


def test_whatever_a_batch_holds_reading_it_gives_a_batch_or_rejected(pioneer, rng):
    """Every field of a valid batch replaced in turn by values of the wrong shape or type, and random
    bytes flipped: `inbound.read` returns a batch or raises `Rejected`, nothing else."""
    robots = ["r0", "r1", "r2"]
    (batch,) = _core(pioneer, rng, robots).estimate_batches("a", robots, [5, 6, 7], {"r0", "r2"}, 1.0)
    payload = batches.encode(batch)
    odd = [None, -1, 2**63, 1.5, "x", [], [[]], [["x"]], {"a": 1}, [1, [2]], [[1, 2, 3]] * 3, [True] * 3,
           b"", b"\x00" * 5, b"\xff" * 8 * 51, np.full(51, np.nan).tobytes()]  # fmt: skip
    fields = list(msgpack.unpackb(payload))
    outcomes = set()
    for name in fields:
        for value in odd:
            try:
                outcomes.add(type(inbound.read(KEY, _wire(payload, **{name: value}))).__name__)
            except Rejected:
                outcomes.add("Rejected")
    for _ in range(300):
        flipped = bytearray(payload)
        for k in rng.integers(0, len(flipped), 3):
            flipped[k] = int(rng.integers(0, 256))
        try:
            outcomes.add(type(inbound.read(KEY, bytes(flipped))).__name__)
        except Rejected:
            outcomes.add("Rejected")
    assert outcomes <= {"EstimateBatch", "Rejected"} and "Rejected" in outcomes
