"""Both stopping rules: the bounds, exact event indices, and empirical coverage over many seeds."""

import numpy as np
import pytest

from estimator.frequency import FrequencyEstimator
from estimator.stopping import (
    StoppingConfig,
    StoppingMonitor,
    conservative_bound,
    perron_frobenius_n_stop,
    plugin_bounds,
    recurrent_states,
    row_bounds,
    stopping_report,
)
from protocol import Event, Plant, State
from protocol.errors import InputError
from robot_sim import MarkovRobot


@pytest.mark.parametrize(
    ("lam", "eps", "expected"), [(0.05, 0.05, 385), (0.05, 0.01, 9604), (0.01, 0.02, 4147), (0.1, 0.05, 271)]
)
def test_conservative_bound_uses_the_two_sided_quantile(lam, eps, expected):
    assert conservative_bound(StoppingConfig(epsilon=eps, lam=lam)) == expected


def test_plugin_bound_is_eq_22_and_below_the_conservative_one():
    config = StoppingConfig()
    bounds = plugin_bounds(np.array([[0.475, 0.475], [0.95, 0.0]]), config)
    z = config.z
    assert bounds.tolist() == [
        int(np.ceil((z / 0.05) ** 2 * 0.475 * 0.525)),
        int(np.ceil((z / 0.05) ** 2 * 0.95 * 0.05)),
    ]
    assert (bounds <= conservative_bound(config)).all()


def test_perron_frobenius_n_stop():
    assert perron_frobenius_n_stop(17, StoppingConfig(eta=0.01)) == 1700


def test_config_is_validated():
    with pytest.raises(InputError, match="epsilon must lie in"):
        StoppingConfig(epsilon=0.0)


def brute_force(plant, states, events, config):
    """Both rules, one event at a time, straight from their definitions."""
    visits = np.zeros(plant.n_states, dtype=int)
    imbalance = np.zeros(plant.n_states, dtype=int)
    gaussian = np.zeros(plant.n_states, dtype=int)
    pf = 0
    n_required, n_stop = conservative_bound(config), perron_frobenius_n_stop(plant.n_states, config)
    for k, (s, e) in enumerate(zip(states, events, strict=True), start=1):
        visits[s] += 1
        if visits[s] == n_required:
            gaussian[s] = k
        imbalance[s] += 1
        imbalance[plant.delta[s, e]] -= 1
        if not pf and k >= n_stop and np.abs(imbalance).sum() / k <= config.eta / plant.n_states:
            pf = k
    return gaussian, pf


def test_monitor_gives_the_exact_event_index_whatever_the_batching(pioneer, rng):
    config = StoppingConfig(epsilon=0.1, eta=0.1)
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(30_000)
    gaussian, pf = brute_force(pioneer, states, events, config)
    whole = None
    # one batch; large batches (numpy); batches of 1 to 12 events (element by element below SCALAR_BATCH)
    for cuts in ([30_000], rng.integers(1, 3000, 40).cumsum(), rng.integers(1, 13, 6000).cumsum()):
        monitor = StoppingMonitor(pioneer, config)
        for chunk in np.split(np.arange(30_000), [c for c in cuts if c < 30_000]):
            monitor.observe(states[chunk], events[chunk])
        np.testing.assert_array_equal(monitor.gaussian_met_at, gaussian)
        assert monitor.pf_met_at == pf > 0
        whole = whole or monitor.state()
        assert monitor.state() == whole  # visits, rule 1 per row, the imbalance: the same whatever the batching


def coverage_plant() -> Plant:
    return Plant.build(
        "coverage",
        [State("a", 0.5), State("b", -0.5)],
        [Event("x", False), Event("y", False), Event("z", False), Event("w", False)],
        "a",
        [("a", "x", "a", 0.475), ("a", "y", "b", 0.285), ("a", "z", "b", 0.19), ("b", "w", "a", 0.95)],
        theta=0.05,
    )


def coverage(visits_at_a: int, seeds: range) -> np.ndarray:
    """Fraction of seeds with |π̃̂ − π̃| < ε, per event of state a, after `visits_at_a` visits."""
    plant = coverage_plant()
    truth = plant.nominal_pi_tilde()
    hits = np.zeros(3)
    for seed in seeds:
        states, events = MarkovRobot(plant, truth, np.random.default_rng(seed)).run(3 * visits_at_a)
        end = np.flatnonzero(states == 0)[visits_at_a - 1] + 1
        est = FrequencyEstimator(plant)
        est.update_batch(states[:end], events[:end])
        hits += np.abs(est.pi_tilde()[0, :3] - truth[0, :3]) < 0.05
    return hits / len(seeds)


SEEDS = range(600)
MONTE_CARLO_SLACK = 3 * np.sqrt(0.05 * 0.95 / len(SEEDS))


def test_rule_1_coverage_holds_empirically():
    config = StoppingConfig(epsilon=0.05, lam=0.05)
    conservative = coverage(conservative_bound(config), SEEDS)
    plugin = coverage(int(plugin_bounds(coverage_plant().nominal_pi_tilde(), config)[0]), SEEDS)
    assert (conservative >= 0.95 - MONTE_CARLO_SLACK).all(), conservative
    assert (plugin >= 0.95 - MONTE_CARLO_SLACK).all(), plugin


def test_coverage_check_can_fail_with_too_few_visits():
    # A quarter of the plug-in bound halves the interval's reach: coverage drops well below 1 − λ.
    config = StoppingConfig(epsilon=0.05, lam=0.05)
    quarter = int(plugin_bounds(coverage_plant().nominal_pi_tilde(), config)[0]) // 4
    assert coverage(quarter, SEEDS)[0] < 0.95 - MONTE_CARLO_SLACK


def row_coverage(plant, state, visits, config, seeds=5000):
    """Fraction of `seeds` rows of `visits` draws of the state's nominal row whose every element is within ε at once."""
    truth = plant.nominal_pi_tilde()[state]
    defined = plant.defined[state]
    p = truth[defined] / truth[defined].sum()
    draws = np.random.default_rng(61).multinomial(visits, p, size=seeds)  # a state's visits are independent draws
    estimate = draws / visits * (1 - plant.theta[state])
    return (np.abs(estimate - truth[defined]) < config.epsilon).all(axis=1).mean()


def test_rule_1_per_row_holds_for_every_element_at_once(pioneer):
    """q1 has five events. At the per-element bound (385 visits) all five are within ε at once only
    93.5 % of the time, less than 1 − λ; at the per-row bound they are, over 5000 seeds."""
    config = StoppingConfig(epsilon=0.05, lam=0.05)
    q1 = pioneer.state_index["q1"]
    rows = row_bounds(pioneer, config)
    assert rows[q1] > conservative_bound(config) == rows[pioneer.state_index["q16"]]  # two events: no more needed
    slack = 3 * np.sqrt(0.05 * 0.95 / 5000)
    assert row_coverage(pioneer, q1, rows[q1], config) >= 0.95 - slack
    assert row_coverage(pioneer, q1, conservative_bound(config), config) < 0.95 - slack


def test_overall_rule_1_is_over_the_recurrent_states_and_lists_the_transient_apart(pioneer, rng):
    config = StoppingConfig()
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(60_000)
    monitor = StoppingMonitor(pioneer, config)
    monitor.observe(states, events)
    counts = np.zeros(pioneer.delta.shape, dtype=np.int64)
    np.add.at(counts, (states, events), 1)
    report = stopping_report(monitor, counts / np.maximum(counts.sum(axis=1, keepdims=True), 1) * 0.95, counts)
    gaussian = report["gaussian"]
    assert gaussian["transient"] == ["q0"] and gaussian["never_visited"] == ["q13"]
    recurrent = [s for s in pioneer.state_names if s not in ("q0", "q13")]
    met = [row["met_at"] for row in gaussian["per_state"] if row["state"] in recurrent]
    if all(met):
        assert gaussian["met_at"] == max(met) and gaussian["waiting"] == []
    else:
        assert gaussian["met_at"] is None and gaussian["waiting"]
    row_met = [row["met_at"] for row in gaussian["row"]["per_state"] if row["state"] in recurrent]
    assert gaussian["row"]["met_at"] == (max(row_met) if all(row_met) else None)
    assert gaussian["row"]["met_at"] is None or gaussian["row"]["met_at"] >= (gaussian["met_at"] or 0)


def test_a_checkpoint_without_row_progress_restores_conservatively(pioneer, rng):
    config = StoppingConfig()
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(20_000)
    monitor = StoppingMonitor(pioneer, config)
    monitor.observe(states, events)
    old = {k: v for k, v in monitor.state().items() if k != "row_met_at"}
    again = StoppingMonitor(pioneer, config)
    again.restore(old)
    reached = monitor.visits >= monitor.row_required
    assert (again.row_met_at[reached] == 20_000).all() and (again.row_met_at[~reached] == 0).all()
    assert (monitor.row_met_at[reached] <= 20_000).all()


def test_the_recurrent_states_follow_the_seen_transitions_however_often_asked(pioneer, rng):
    """Remembered per pattern of seen transitions: the answer must change as soon as the pattern does.
    Checked against a closed class computed here by reachability (a state is recurrent when every state
    it reaches reaches it back, over the transitions seen)."""

    def by_reachability(counts):
        seen = pioneer.defined & (counts > 0)
        n = pioneer.n_states
        reach = np.eye(n, dtype=bool)
        for i, j in zip(*np.nonzero(seen), strict=True):
            reach[i, pioneer.delta[i, j]] = True
        for k in range(n):  # transitive closure
            reach |= reach[:, [k]] & reach[[k], :]
        visited = counts.sum(axis=1) > 0
        return np.array([visited[i] and all(reach[j, i] for j in np.flatnonzero(reach[i])) for i in range(n)])

    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(3000)
    counts = np.zeros(pioneer.delta.shape, dtype=np.int64)
    for k, (s, e) in enumerate(zip(states.tolist(), events.tolist(), strict=True)):
        counts[s, e] += 1
        if k % 37 == 0 or k < 60:  # early, while the pattern grows, and now and then after
            for _ in range(2):  # asked again: remembered, the same
                assert (recurrent_states(pioneer, counts) == by_reachability(counts)).all(), k
