"""The estimator service: exactly-once counting, gaps, rejects, checkpoints, and the closed loop."""

import numpy as np
import pytest

from estimator.censored import open_loop_row
from estimator.service import EstimatorCore
from tests.support.events import events_from


def test_every_event_counted_exactly_once_whatever_the_order(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 2000)
    shuffled = [events[i] for i in rng.permutation(len(events))]
    core = EstimatorCore(pioneer)
    result = core.ingest(shuffled[:1500])
    assert result.gaps.get("r1", 0) < 2000
    core.ingest(shuffled[1500:] + events[:700])  # the rest, plus a replay that overlaps
    reference = EstimatorCore(pioneer)
    reference.ingest(events)
    np.testing.assert_array_equal(core.robots["r1"].counts, reference.robots["r1"].counts)
    assert core.robots["r1"].last_seq == 2000 and not core.robots["r1"].held


def test_a_gap_is_reported_and_filled(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 100)
    core = EstimatorCore(pioneer)
    result = core.ingest(events[:40] + events[60:])
    assert result.accepted == 40 and result.gaps == {"r1": 40}
    assert core.ingest(events[40:60]).accepted == 60
    assert core.robots["r1"].counts.sum() == 100


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"state": "q99"}, "unknown_state"),
        ({"event": "zz"}, "unknown_event"),
        ({"event": "X"}, "no_transition"),
        ({"next": "q5"}, "no_transition"),
        ({"robot": "bad/id"}, "bad_robot"),
        ({"seq": 0}, "bad_field"),
    ],
)
def test_bad_events_are_rejected_and_change_nothing(pioneer, change, reason):
    core = EstimatorCore(pioneer)
    event = {"robot": "r1", "seq": 1, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}
    result = core.ingest([{**event, **change}])
    assert result.accepted == 0 and [r[1] for r in result.rejected] == [reason]
    assert sum(t.counts.sum() for t in core.robots.values()) == 0


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"state": "q99"}, "unknown_state"),
        ({"event": "X"}, "no_transition"),
        ({"robot": "bad/id"}, "bad_robot"),
        ({"seq": 7}, "seq_not_increasing"),
        ({"policy": -1}, "bad_field"),
    ],
)
def test_one_bad_event_in_a_running_batch_is_rejected_and_the_rest_counted(pioneer, rng, change, reason):
    events = events_from(pioneer, "r1", rng, 120)
    core = EstimatorCore(pioneer)
    core.ingest(events[:20])  # a known robot: its next batches take the in-order path
    batch = events[20:120]
    batch[50] = {**batch[50], **change}
    result = core.ingest(batch)
    assert [r[1] for r in result.rejected] == [reason]
    reference = EstimatorCore(pioneer)
    reference.ingest(events[:70] + events[71:])  # the same events, one by one, the bad one left out
    np.testing.assert_array_equal(core.robots["r1"].counts, reference.robots["r1"].counts)
    assert core.robots["r1"].last_seq == 70 and result.gaps == {"r1": 70}  # held after the gap the bad one left


def test_repeated_and_backward_seqs_are_rejected(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 10)
    core = EstimatorCore(pioneer)
    core.ingest(events)
    result = core.ingest([events[3], events[9]])
    assert [r[1] for r in result.rejected] == ["seq_not_increasing"] * 2
    assert core.robots["r1"].counts.sum() == 10


def test_checkpoint_state_round_trips(pioneer, rng):
    core = EstimatorCore(pioneer)
    core.ingest(events_from(pioneer, "r1", rng, 3000))
    core.note_policy("r1", 1, [["q2", "i"]])
    again = EstimatorCore(pioneer)
    again.restore(core.state())
    np.testing.assert_array_equal(again.robots["r1"].counts, core.robots["r1"].counts)
    assert again.messages("r1", 1, 0.0) == core.messages("r1", 1, 0.0)


def test_unvisited_rows_carry_the_nominal_prior(pioneer, rng):
    core = EstimatorCore(pioneer)
    core.ingest(events_from(pioneer, "r1", rng, 50))
    pi = core.pi_tilde(["r1"])
    q13 = pioneer.state_index["q13"]
    np.testing.assert_allclose(pi[q13], pioneer.nominal_pi_tilde()[q13])
    assert "q13" in core.messages("r1", 1, 0.0)["status"]["prior_rows"]


def test_censored_mle_single_group_is_the_frequency():
    p, unidentified = open_loop_row(np.array([[True, True, False]]), np.array([[3, 1, 0]]))
    np.testing.assert_allclose(p, [0.75, 0.25, 0.0])
    assert unidentified.tolist() == [False, False, True]


def test_closed_loop_estimate_converges_to_the_open_loop_one(pioneer):
    """With supervision on, Π̃ converges to the same values as without it; naive counting does not."""
    truth = pioneer.nominal_pi_tilde()
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    for state in ("q2", "q14", "q17"):
        enabled[pioneer.state_index[state], pioneer.event_index["i"]] = False
    rng = np.random.default_rng(11)
    before = events_from(pioneer, "r1", rng, 20_000)
    last = pioneer.state_index[before[-1]["next"]]
    after = events_from(pioneer, "r1", rng, 60_000, enabled=enabled, policy=1, start_seq=20_001, start_state=last)
    core = EstimatorCore(pioneer)
    core.note_policy("r1", 1, [[s, "i"] for s in ("q2", "q14", "q17")])
    core.ingest(before + after)
    estimate = core.pi_tilde(["r1"])
    naive = core.robots["r1"].counts / np.maximum(core.robots["r1"].counts.sum(axis=1, keepdims=True), 1) * 0.95
    q2, i = pioneer.state_index["q2"], pioneer.event_index["i"]
    assert estimate[q2, i] == pytest.approx(truth[q2, i], abs=0.03)
    assert naive[q2, i] < truth[q2, i] - 0.2  # the bias the closed-loop estimate removes
    visits = core.robots["r1"].counts.sum(axis=1)
    bound = 4.5 * 0.95 * np.sqrt(0.25 / np.maximum(visits, 1))  # 4.5 σ of the worst-case binomial
    assert (np.abs(estimate - truth).max(axis=1) < bound)[visits > 0].all()


def test_fleet_estimate_pools_counts_exactly(pioneer, rng):
    core = EstimatorCore(pioneer)
    core.ingest(events_from(pioneer, "r1", rng, 500) + events_from(pioneer, "r2", rng, 700))
    fleet = core.messages("pioneer-2at", 1, 0.0)["pi_tilde"]
    assert fleet["n_events"] == 1200
    np.testing.assert_array_equal(np.array(fleet["counts"]), core.robots["r1"].counts + core.robots["r2"].counts)


def test_a_policy_change_is_not_mistaken_for_drift(pioneer):
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    censored = ("q2", "q14", "q17")
    for state in censored:
        enabled[pioneer.state_index[state], pioneer.event_index["i"]] = False
    rng = np.random.default_rng(12)
    before = events_from(pioneer, "r1", rng, 20_000)
    last = pioneer.state_index[before[-1]["next"]]
    after = events_from(pioneer, "r1", rng, 30_000, enabled=enabled, policy=1, start_seq=20_001, start_state=last)
    core = EstimatorCore(pioneer, mode="pf")
    core.note_policy("r1", 1, [[s, "i"] for s in censored])
    alarms = core.ingest(before + after).alarms
    assert not [a for _, a in alarms if pioneer.state_names[a.state] in censored]
