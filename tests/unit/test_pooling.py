"""The pool: per-robot counts from several shards add up to exactly one estimator's fleet estimate."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.pooling import PoolCore, censored_pi_tilde
from estimator.service import EstimatorCore
from protocol import inbound, keys, messages
from protocol.errors import Rejected
from protocol.keys import Fleet, Robot
from tests.support.events import events_from, ingest

CENSORED = [(s, "i") for s in ("q2", "q14", "q17")]


def supervised_events(plant, robot, rng):
    """Events before and under a policy that disables i at three states: two groups of counts."""
    enabled = np.ones(plant.delta.shape, dtype=bool)
    for state, event in CENSORED:
        enabled[plant.state_index[state], plant.event_index[event]] = False
    before = events_from(plant, robot, rng, 1500)
    last = plant.state_index[before[-1]["next"]]
    return before + events_from(plant, robot, rng, 2000, enabled=enabled, policy=1, start_seq=1501, start_state=last)


def wire(core: EstimatorCore, target, seq: int = 1):
    fields = core.messages(target, seq, 0.0)["pi_tilde"]
    return inbound.read(keys.estimate(target, "pi_tilde"), messages.encode("pi_tilde", fields))


def test_three_shards_pool_into_what_one_estimator_gives(pioneer, rng):
    robots = [f"r{k}" for k in range(6)]
    streams = {r: supervised_events(pioneer, r, rng) if k % 2 else events_from(pioneer, r, rng, 1000)
               for k, r in enumerate(robots)}  # fmt: skip
    single, shards = EstimatorCore(pioneer), [EstimatorCore(pioneer) for _ in range(3)]
    pool = PoolCore(pioneer)
    for k, robot in enumerate(robots):
        for core in (single, shards[k % 3]):
            if robot in robots[1::2]:
                core.note_policy(robot, 1, CENSORED)
            ingest(core, streams[robot])
        assert pool.take(wire(shards[k % 3], Robot(robot)))
    expected = single.messages(Fleet("pioneer-2at"), 1, 0.0)
    pooled = dict(pool.message_stream(1, 0.0))
    np.testing.assert_array_equal(pooled["pi_tilde"]["counts"], expected["pi_tilde"]["counts"])
    np.testing.assert_allclose(pooled["pi_tilde"]["pi_tilde"], expected["pi_tilde"]["pi_tilde"], atol=1e-12)
    np.testing.assert_allclose(pooled["mu"]["mu"], expected["mu"]["mu"], atol=1e-12)
    assert pooled["pi_tilde"]["n_events"] == sum(len(s) for s in streams.values())
    assert len(pooled["pi_tilde"]["groups"]) == 2  # uncensored, and under the one disabled set
    for kind, fields in pooled.items():
        inbound.read(keys.fleet_estimate("pioneer-2at", kind), messages.encode(kind, fields))


def test_the_newest_counts_of_a_robot_replace_older_ones(pioneer, rng):
    core, pool = EstimatorCore(pioneer), PoolCore(pioneer)
    ingest(core, events_from(pioneer, "r1", rng, 500))
    assert pool.take(wire(core, Robot("r1"), seq=5))
    assert not pool.take(wire(core, Robot("r1"), seq=4))  # an older one, e.g. history after a live one
    assert int(pool.counts.sum()) == 500


def test_counts_that_do_not_add_up_are_refused(pioneer, rng):
    core, pool = EstimatorCore(pioneer), PoolCore(pioneer)
    ingest(core, events_from(pioneer, "r1", rng, 500))
    fields = core.messages(Robot("r1"), 1, 0.0)["pi_tilde"]
    fields["groups"] = []
    estimate = inbound.read(keys.estimate("r1", "pi_tilde"), messages.encode("pi_tilde", fields))
    with pytest.raises(Rejected, match="do not add up"):
        pool.take(estimate)
    fields = core.messages(Robot("r1"), 1, 0.0)["pi_tilde"]
    fields["plant"] = "other"
    with pytest.raises(Rejected, match="plant 'other'"):
        pool.take(inbound.read(keys.estimate("r1", "pi_tilde"), messages.encode("pi_tilde", fields)))


def test_no_data_gives_the_prior(pioneer):
    np.testing.assert_allclose(censored_pi_tilde(pioneer, []), pioneer.pi_nominal)


def test_the_fleet_estimate_goes_out_after_a_change_at_most_once_per_interval_with_rising_seqs(pioneer, rng):
    core, pool = EstimatorCore(pioneer), PoolCore(pioneer, interval_s=1.0)
    assert pool.due(1000.0) == [] and pool.next_due_s(1000.0) is None  # nothing held: nothing to say
    seqs, sent_at, seq = [], [], 0
    for step in range(300):  # 30 s on a 0.1 s clock, new counts of r1 every 0.3 s
        now = 1000.0 + 0.1 * step
        if step % 3 == 0:
            ingest(core, events_from(pioneer, "r1", rng, 20, start_seq=20 * (step // 3) + 1))
            seq += 1
            assert pool.take(wire(core, Robot("r1"), seq=seq))
            wait = pool.next_due_s(now)
            assert wait is not None and wait <= 1.0
        out = pool.due(now)
        if out:
            assert [kind for kind, _ in out] == ["mu", "pi_tilde", "status"]
            assert out[1][1]["n_events"] == 20 * seq  # the counts held now
            seqs.append(out[0][1]["seq"])
            sent_at.append(now)
    assert min(np.diff(sent_at)) >= 1.0 - 1e-9 and len(sent_at) >= 28  # at most once a second, and each second
    assert (np.diff(seqs) > 0).all()
    pool.due(1000.0 + 31.0)  # the last change, if it had not gone out yet
    assert pool.due(1000.0 + 35.0) == [] and pool.next_due_s(1035.0) is None  # then nothing new, nothing out
