"""Anytime-valid decisions: the confidence sequences, the range of μ* over a box, the rule, and the
supervisor over whole runs (100 stationary runs; 20 on the q16 ramp), not one look at a time."""

import functools

import numpy as np
import pytest

from estimator.anytime import bernoulli_bounds, check_evidence, log_mixture, row_bounds
from protocol.errors import Rejected
from protocol.plant_io import load_plant
from protocol.random_plant import random_plant
from robot_sim.scenario import Scenario
from supervisor.anytime import anytime_policy, decide
from supervisor.optimal import synthesize
from supervisor.robust import box_of, measure_bounds
from tests.support.closed_loop import Anytime, box_rule, closed_loop, visit_frequencies

INTO_Q16 = {("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")}
ALPHA = 0.01  # the supervisor's default: confidence 0.99 over the whole run


@pytest.mark.parametrize(("k", "n"), [(0, 0), (0, 40), (3, 10), (300, 1000), (999, 1000), (1000, 1000)])
def test_the_bounds_are_the_mixture_set_found_by_brute_force(k, n):
    lo, hi = bernoulli_bounds(np.array([k]), np.array([n]), np.array([np.log(1e3)]))
    grid = np.linspace(1e-7, 1 - 1e-7, 400_001)
    inside = grid[log_mixture(k, n) - (k * np.log(grid) + (n - k) * np.log1p(-grid)) < np.log(1e3)]
    assert lo[0] <= inside.min() <= lo[0] + 1e-5 and hi[0] - 1e-5 <= inside.max() <= hi[0]


def test_the_bounds_hold_at_every_time_at_once():
    """200 Bernoulli sequences of 4000 draws, the bounds read after every draw: the truth leaves them,
    ever, in at most δ of the sequences (it would in most, for a fixed-N 95 % interval read so often)."""
    rng = np.random.default_rng(31)
    p, delta, draws = 0.3, 0.05, 4000
    k = np.cumsum(rng.random((200, draws)) < p, axis=1)
    n = np.arange(1, draws + 1)[None, :]
    lo, hi = bernoulli_bounds(k, np.broadcast_to(n, k.shape), np.full(k.shape, np.log(1 / delta)))
    escaped = ((lo > p) | (hi < p)).any(axis=1).mean()
    assert escaped <= delta
    z = 1.96 * np.sqrt(p * (1 - p) / n)
    assert (np.abs(k / n - p) > z).any(axis=1).mean() > 3 * delta  # the per-look interval, for contrast


def test_boxes_know_what_is_known_and_nothing_else(pioneer):
    counts = np.zeros(pioneer.delta.shape)
    lo, hi = row_bounds(pioneer, counts, np.ones(pioneer.n_states), ALPHA)
    q0, q2 = pioneer.state_index["q0"], pioneer.state_index["q2"]
    assert lo[q0, pioneer.event_index["s"]] == hi[q0, pioneer.event_index["s"]] == pytest.approx(0.95)  # its only event
    assert lo[q2].sum() == 0 and hi[q2][pioneer.defined[q2]] == pytest.approx([0.95, 0.95])  # no evidence: anything
    assert (lo[~pioneer.defined] == 0).all() and (hi[~pioneer.defined] == 0).all()
    with pytest.raises(Rejected, match="bad_field"):
        check_evidence(pioneer, -counts - 1, np.ones(pioneer.n_states))


@pytest.mark.parametrize("seed", range(40))
def test_the_range_of_mu_star_holds_every_plant_of_the_box_and_is_attained(seed):
    rng = np.random.default_rng(seed)
    plant = random_plant(int(rng.integers(3, 8)), rng, n_events=4, events_per_state=int(rng.integers(1, 4)))
    pi, scale = plant.nominal_pi_tilde(), (1 - plant.theta)[:, None]
    width = rng.random(pi.shape) * 0.3 * scale
    lo, hi = (
        np.where(plant.defined, np.clip(pi - width, 0, None), 0),
        np.where(plant.defined, np.minimum(pi + width, scale), 0),
    )
    mu_lo, mu_hi = measure_bounds(plant, lo, hi)
    box = box_of(plant)
    compact_lo, compact_hi = box.compact(lo), box.compact(hi)
    for best in (True, False):
        for _ in range(15):
            point = box.vertex(compact_lo, compact_hi, rng.normal(size=compact_lo.shape), best)
            mu = box.optimal(point)
            assert (mu >= mu_lo - 1e-9).all() and (mu <= mu_hi + 1e-9).all()
    for bound, best in ((mu_lo, False), (mu_hi, True)):
        attained = box.optimal(box.vertex(compact_lo, compact_hi, box.values(bound), best))
        np.testing.assert_allclose(attained, bound, atol=1e-9)
    assert np.allclose(box.optimal(box.compact(pi)), synthesize(plant, pi).mu, atol=1e-9)


def drifted(plant, self_loop):
    pi = plant.nominal_pi_tilde().copy()
    q16 = plant.state_index["q16"]
    pi[q16, plant.event_index["X"]], pi[q16, plant.event_index["s"]] = self_loop, 0.95 - self_loop
    return pi


def test_the_rule_disables_when_sure_keeps_when_unsure_and_drops_what_the_fresh_evidence_does_not_hold(pioneer):
    none = np.zeros(pioneer.delta.shape, dtype=bool)
    q16 = np.arange(pioneer.n_states) == pioneer.state_index["q16"]
    unsure = np.zeros(pioneer.n_states, dtype=bool)
    sure_bad = anytime_policy(pioneer, q16, unsure, none)
    assert {(pioneer.state_names[i], pioneer.event_names[j]) for i, j in np.argwhere(sure_bad)} == INTO_Q16
    assert not anytime_policy(pioneer, unsure, unsure, none).any()  # unsure: nothing is disabled
    assert (anytime_policy(pioneer, unsure, unsure, sure_bad) == sure_bad).all()  # unsure: the disable stays
    assert not anytime_policy(pioneer, unsure, q16, sure_bad).any()  # sure it is good: enabled again
    assert not anytime_policy(pioneer, unsure, unsure, sure_bad, renewed=True).any()  # renewed, no longer sure
    assert (anytime_policy(pioneer, q16, unsure, sure_bad, renewed=True) == sure_bad).all()
    other = np.arange(pioneer.n_states) == pioneer.state_index["q1"]
    assert (anytime_policy(pioneer, unsure, unsure, sure_bad, renewed=other) == sure_bad).all()  # another row's alarm


def test_both_tests_read_evidence_as_the_rule_needs_it(pioneer):
    """The targeted test and the box of before, on the same counts: plenty of evidence of a bad q16
    disables the i's into it, and sure evidence of a good one enables them again; little evidence
    changes nothing."""
    none, ones = np.zeros(pioneer.delta.shape, dtype=bool), np.ones(pioneer.n_states)

    def evidence(pi, events):  # the expected counts of `events` events
        frequencies, rows = visit_frequencies(pioneer, pi, none)
        return np.round(frequencies[:, None] * events * rows)

    for rule in (decide, box_rule):
        bad = rule(pioneer, evidence(drifted(pioneer, 0.72), 3_000_000), ones, none, None, ALPHA)
        assert {(pioneer.state_names[i], pioneer.event_names[j]) for i, j in np.argwhere(bad)} == INTO_Q16
        assert not rule(pioneer, evidence(drifted(pioneer, 0.72), 2000), ones, none, None, ALPHA).any()
        assert not rule(pioneer, evidence(pioneer.nominal_pi_tilde(), 3_000_000), ones, bad, None, ALPHA).any()
        kept = rule(pioneer, evidence(pioneer.nominal_pi_tilde(), 2000), ones, bad, None, ALPHA)
        assert (kept == bad).all()


@functools.cache
def stationary_runs():
    """100 runs × 40 000 events of the stationary Pioneer plant under the anytime supervisor (every
    200 events from the 1700th on), shared by the two tests below. The decision rests on the
    evidence of the drift detectors, which is the same in every estimator mode: the mode changes
    only the published point estimate, so these runs stand for all three modes."""
    plant = load_plant("pioneer-2at")
    scenario = Scenario.from_mapping(plant, {"changes": []})
    return closed_loop(plant, scenario, Anytime(plant, 100, 1 - ALPHA), range(100), 40_000, every=200)


def test_the_stationary_plant_is_never_falsely_supervised_over_whole_runs():
    """The true optimum disables nothing; any disable, in any run, is false. With probability 1 − α no
    decision of a run is wrong, so in 100 runs at most α·100 = 1."""
    runs = stationary_runs()
    assert sum(1 for run in runs if run.changes) <= ALPHA * len(runs)


def test_the_near_boundary_plant_is_never_falsely_supervised():
    """q16's self-loop at 0.62 (μ*(q16) = +0.015, the i's rightly enabled): no false disable in 50
    runs of 40 000 events, read every 200."""
    plant = load_plant("pioneer-2at")
    change = {"from": "q16", "event": "X", "kind": "step", "start": 0, "to": 0.62, "compensate": "s"}
    scenario = Scenario.from_mapping(plant, {"changes": [change]})
    assert synthesize(plant, scenario.pi_tilde(0)).mu[plant.state_index["q16"]] > 0.01
    runs = closed_loop(plant, scenario, Anytime(plant, 50, 1 - ALPHA), range(200, 250), 40_000, every=200)
    assert not [run.changes for run in runs if run.changes]


def test_the_drift_detector_false_alarm_rate_per_test_is_at_most_its_alpha():
    runs = stationary_runs()
    tests, alarms = sum(run.tests for run in runs), sum(run.alarms for run in runs)
    assert tests > 100_000  # the denominator: every test of every run, from the first one on
    assert alarms / tests <= 1e-4


def test_no_swap_comes_early_on_the_q16_ramp(pioneer):
    """20 seeds of the q16 ramp moved late (0.60 → 0.70 over events 26 000–44 000, so that the rule is
    live long before: every row has its 100 visits by about 17 000 events): the true optimum switches at
    k*, and no run disables the i's into q16 before k* − 500. (That the rule does act once the evidence
    allows, through the real estimator and supervisor cores, is tested in `test_supervisor.py`,
    `test_the_anytime_rule_acts_on_evidence_and_says_so`; the benchmark times it on the ramp itself.)"""
    change = {"from": "q16", "event": "X", "kind": "ramp", "start": 26_000, "end": 44_000, "to": 0.70}
    ramp = Scenario.from_mapping(pioneer, {"changes": [{**change, "compensate": "s"}]})
    k_star = next(
        k
        for k in range(20_000, 50_000, 50)
        if set(synthesize(pioneer, ramp.pi_tilde(k)).disabled_pairs(pioneer)) >= INTO_Q16
    )
    assert 30_500 <= k_star <= 31_000
    runs = closed_loop(pioneer, ramp, Anytime(pioneer, 20, 1 - ALPHA), range(20), k_star - 500, every=50)
    assert not [run.changes for run in runs if run.changes]
