"""The estimator service: exactly-once counting, gaps, checkpoints, targets, and the closed loop."""

import numpy as np
import pytest

from estimator.censored import open_loop_row
from estimator.service import EstimatorCore
from protocol.keys import Fleet, Robot
from tests.support.events import columns_of, events_from, ingest


def test_every_event_counted_exactly_once_whatever_the_order(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 2000)
    shuffled = [events[i] for i in rng.permutation(len(events))]
    core = EstimatorCore(pioneer)
    for k in range(0, 1500, 100):
        core.ingest("r1", columns_of(pioneer, shuffled[k : k + 100]))
    assert core.robots["r1"].last_seq < 2000 and core.robots["r1"].sequence.behind
    ingest(core, shuffled[1500:] + events[:700])  # the rest, plus a replay that overlaps
    reference = EstimatorCore(pioneer)
    ingest(reference, events)
    np.testing.assert_array_equal(core.robots["r1"].counts, reference.robots["r1"].counts)
    assert core.robots["r1"].last_seq == 2000 and not core.robots["r1"].sequence.held


def test_a_gap_is_reported_and_filled(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 100)
    core = EstimatorCore(pioneer)
    result = ingest(core, events[:40] + events[60:])["r1"]
    assert result.accepted == 40 and result.behind and core.robots["r1"].last_seq == 40
    assert ingest(core, events[40:60])["r1"].accepted == 60
    assert core.robots["r1"].counts.sum() == 100 and not core.robots["r1"].sequence.behind


def test_repeated_and_backward_seqs_are_dropped(pioneer, rng):
    events = events_from(pioneer, "r1", rng, 10)
    core = EstimatorCore(pioneer)
    ingest(core, events)
    result = ingest(core, [events[3], events[9]])["r1"]
    assert result.repeats == 2 and result.accepted == 0
    assert core.robots["r1"].counts.sum() == 10


def test_checkpoint_state_round_trips(pioneer, rng):
    core = EstimatorCore(pioneer)
    ingest(core, events_from(pioneer, "r1", rng, 3000))
    core.note_policy("r1", 1, [("q2", "i")])
    core.declare_gap("r1", 3001, 3010, "unlogged")
    again = EstimatorCore(pioneer)
    again.restore(core.state())
    np.testing.assert_array_equal(again.robots["r1"].counts, core.robots["r1"].counts)
    assert again.robots["r1"].last_seq == 3010 and again.robots["r1"].sequence.missing == 10
    assert again.messages(Robot("r1"), 1, 0.0) == core.messages(Robot("r1"), 1, 0.0)


def test_unvisited_rows_carry_the_nominal_prior(pioneer, rng):
    core = EstimatorCore(pioneer)
    ingest(core, events_from(pioneer, "r1", rng, 50))
    pi = core.pi_tilde(["r1"])
    q13 = pioneer.state_index["q13"]
    np.testing.assert_allclose(pi[q13], pioneer.nominal_pi_tilde()[q13])
    assert "q13" in core.messages(Robot("r1"), 1, 0.0)["status"]["prior_rows"]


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
    core.note_policy("r1", 1, [(s, "i") for s in ("q2", "q14", "q17")])
    ingest(core, before + after)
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
    ingest(core, events_from(pioneer, "r1", rng, 500) + events_from(pioneer, "r2", rng, 700))
    fleet = core.messages(Fleet("pioneer-2at"), 1, 0.0)["pi_tilde"]
    assert fleet["n_events"] == 1200 and fleet["robot"] == "fleet" and fleet["plant"] == "pioneer-2at"
    np.testing.assert_array_equal(np.array(fleet["counts"]), core.robots["r1"].counts + core.robots["r2"].counts)


def test_a_robot_named_like_its_plant_is_not_the_fleet(pioneer, rng):
    """Robot and fleet are different targets: a robot called `pioneer-2at` cannot stand for the fleet."""
    core = EstimatorCore(pioneer)
    ingest(core, events_from(pioneer, "pioneer-2at", rng, 10) + events_from(pioneer, "r2", rng, 500))
    robot = core.messages(Robot("pioneer-2at"), 1, 0.0)["pi_tilde"]
    fleet = core.messages(Fleet("pioneer-2at"), 1, 0.0)["pi_tilde"]
    assert (robot["robot"], robot["n_events"]) == ("pioneer-2at", 10)
    assert (fleet["robot"], fleet["n_events"]) == ("fleet", 510)


def test_a_policy_change_is_not_mistaken_for_drift(pioneer):
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    censored = ("q2", "q14", "q17")
    for state in censored:
        enabled[pioneer.state_index[state], pioneer.event_index["i"]] = False
    rng = np.random.default_rng(12)
    before = events_from(pioneer, "r1", rng, 12_000)
    last = pioneer.state_index[before[-1]["next"]]
    after = events_from(pioneer, "r1", rng, 18_000, enabled=enabled, policy=1, start_seq=12_001, start_state=last)
    core = EstimatorCore(pioneer, mode="pf")
    core.note_policy("r1", 1, [(s, "i") for s in censored])
    alarms = ingest(core, before + after)["r1"].alarms
    assert not [a for a in alarms if pioneer.state_names[a.state] in censored]
