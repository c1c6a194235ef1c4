"""Decisions you can trust: each of issue 16's figures, lmid against the procedure of commit 1d5d350
(`tests.benchmarks.before`), on the same seeds and events, in one run.

- `decisions`: false disables on the stationary Pioneer plant (the true optimum disables nothing)
  and the swap on the q16 ramp, timed from the true optimum's switch k*, early swaps counted as
  early (negative), every run from event 0; today's cumulative mode on the censored MLE the service
  deployed;
- `drift-alarms`: the detector's false alarms per test on 100 stationary runs, its first tests of
  a segment apart, and the delays to the first alarm on the step and ramp scenarios;
- `intervals`: how often the 90 % intervals on π̃ hold the truth, per mode, and the edge elements;
- `rowwise`: stopping rule 1 read per row, and "met overall" on the shipped plant;
- `explore`: the reversed q16 ramp with and without `--explore`: recovery and its cost;
- `censored-split`: the forgetting mode's split among disabled events after 20 000 censored visits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import optimize, stats

from estimator.drift import DriftDetector
from estimator.measure import measure_of, measures
from estimator.modes import MODES, make_mode
from estimator.stopping import StoppingConfig, StoppingMonitor, conservative_bound, row_bounds, stopping_report
from protocol.plant_io import load_plant
from robot_sim.markov import MarkovRobot
from robot_sim.scenario import Scenario
from supervisor.explore import ExploreConfig
from supervisor.optimal import synthesize
from supervisor.targeted import log_inverse_alphas
from tests.benchmarks.before import OldDriftDetector, PerLook, old_concentration, old_forget_and_add, old_intervals
from tests.benchmarks.harness import Measured, Row
from tests.benchmarks.tracking import drift_scenarios
from tests.support.closed_loop import Anytime, KnownRows, Oracle, Run, box_rule, closed_loop, wrong_acts
from tests.support.coverage import LEVEL, coverage
from tests.support.plants import split_plant

ROOT = Path(__file__).resolve().parents[2]
INTO_Q16 = {("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")}
STATIONARY_RUNS, OLD_RUNS, EVENTS = 100, 20, 40_000
RAMP_SEEDS, RAMP_EVENTS, RAMP_TARGETED_EVENTS = 20, 120_000, 60_000  # the box swaps up to ~+90 000 after k*
REVERSED_SEEDS, REVERSED_EVENTS = 5, 120_000  # after the fall at 100 000 nothing changes without --explore
REACH_RUNS, REACH_EVENTS = 50, 40_000
DECIDE_EVERY = 200  # events between the closed loops' decisions in swap-events and reach
BOUNDARY_STREAMS, BOUNDARY_EVENTS = 1000, 50_000
# q16's self-loop at which μ*(q16) is 0, +0.01 and −0.01 (brentq on synthesize's μ, as in tests/unit/test_targeted.py)
BOUNDARY = {0.0: 0.6279359317817805, 0.01: 0.6225769287760747, -0.01: 0.6395448955177385}


def _plant():
    return load_plant("pioneer-2at")


def _with_self_loop(plant, x: float) -> np.ndarray:
    pi = plant.nominal_pi_tilde().copy()
    q16 = plant.state_index["q16"]
    pi[q16, plant.event_index["X"]], pi[q16, plant.event_index["s"]] = x, 0.95 - x
    return pi


def _q16_ramp(plant) -> Scenario:
    change = {"from": "q16", "event": "X", "kind": "ramp", "start": 6000, "end": 24_000, "to": 0.70, "compensate": "s"}
    return Scenario.from_mapping(plant, {"changes": [change]})


def false_disable_rows() -> list[Row]:
    plant = _plant()
    stationary = Scenario.from_mapping(plant, {"changes": []})
    runs = closed_loop(plant, stationary, Anytime(plant, STATIONARY_RUNS), range(STATIONARY_RUNS), EVENTS)
    ours = sum(1 for run in runs if run.changes)
    rows = []
    for mode in MODES:
        old = closed_loop(plant, stationary, PerLook(plant, mode, OLD_RUNS), range(OLD_RUNS), EVENTS)
        theirs = sum(1 for run in old if run.changes)
        rows.append(
            Row(
                f"stationary Pioneer, {mode}: runs with a false disable ({EVENTS} events, a look every 50)",
                Measured(
                    ours / STATIONARY_RUNS, "", f"{ours} of {STATIONARY_RUNS}; the rule is the same in every mode"
                ),
                "P(μ<0) ≥ 0.95 at every look",
                Measured(theirs / OLD_RUNS, "", f"{theirs} of {OLD_RUNS}"),
                "≤ α = 0.01",
                ours <= 0.01 * STATIONARY_RUNS,
            )
        )
    return rows


def _swaps(runs: list[Run], k_star: int, events: int) -> tuple[list[int], str]:
    """Signed swap times (swap − k*; early is negative), and a note; a run with no swap counts as `events`."""
    times = [run.first(INTO_Q16) for run in runs]
    signed = [(t if t is not None else events) - k_star for t in times]
    early = sum(1 for t in times if t is not None and t < k_star - 500)
    missing = sum(1 for t in times if t is None)
    note = f"{early} of {len(runs)} before k*−500, earliest {min(signed):+d}, latest {max(signed):+d}"
    return signed, note + (f", {missing} not by event {events}" if missing else "")


def _switch(plant, scenario: Scenario, since: int = 0) -> int:
    """k*: the first look (every 50 events) from `since` at which the true optimum disables the i's into q16."""
    return next(
        k
        for k in range(since, since + 60_000, 50)
        if set(synthesize(plant, scenario.pi_tilde(k)).disabled_pairs(plant)) >= INTO_Q16
    )


def _three(plant, scenario: Scenario, seeds: int, events: int, box_events: int | None = None) -> dict[str, list[Run]]:
    """The same seeds under the targeted rule, the box rule of before (to `box_events`, if longer) and
    the oracle that knows every row but q16's, deciding every `DECIDE_EVERY` events."""
    strategies = {
        "targeted": (Anytime(plant, seeds), events),
        "box": (Anytime(plant, seeds, rule=box_rule), box_events or events),
        "oracle": (KnownRows(plant, scenario, seeds, {"q16"}), events),
    }
    return {
        name: closed_loop(plant, scenario, s, range(seeds), n, every=DECIDE_EVERY)
        for name, (s, n) in strategies.items()
    }


def _optimum_steps(plant, scenario: Scenario, events: int, every: int = 50) -> tuple[list[frozenset], np.ndarray]:
    """Per step of `every` events: the true optimum's disabled set and its measure μ(q0)."""
    sets, draws = [], []
    for k in range(0, events, every):
        truth = scenario.pi_tilde(k)
        policy = synthesize(plant, truth)
        sets.append(frozenset(policy.disabled_pairs(plant)))
        draws.append(np.where(policy.disabled, 0.0, truth))
    return sets, measures(plant, np.array(draws))[:, plant.initial]


def _regret_rows(name: str, plant, scenario: Scenario, runs: dict[str, list[Run]], events: int) -> list[Row]:
    """The time-average μ(q0) of the policy in force, and the events a policy other than the true
    optimum's is in force, per rule, beside the box and the oracle."""
    every = DECIDE_EVERY
    sets, best = _optimum_steps(plant, scenario, events, every)
    steps = len(sets)  # the box may have run longer: every rule over the same events
    average = {k: float(np.mean([np.mean(r.measure[:steps]) for r in v])) for k, v in runs.items()}
    wrong = {
        k: [every * sum(r.in_force(every * s) != sets[s] for s in range(steps)) for r in v] for k, v in runs.items()
    }
    optimum = float(np.mean(best))
    rows = []
    for baseline in ("box", "oracle"):
        label = "box rule (before)" if baseline == "box" else "oracle: only q16's row unknown"
        rows.append(
            Row(
                f"{name}: time-average μ(q0) of the policy in force, {len(runs['targeted'])} seeds × {events}",
                Measured(
                    average["targeted"],
                    "",
                    f"regret to the optimum's {optimum:.4f}: {optimum - average['targeted']:.4f}",
                ),
                label,
                Measured(average[baseline], "", f"regret {optimum - average[baseline]:.4f}"),
                higher_is_better=True,
            )
        )
    for baseline in ("box", "oracle"):
        label = "box rule (before)" if baseline == "box" else "oracle: only q16's row unknown"
        ours, theirs = wrong["targeted"], wrong[baseline]
        rows.append(
            Row(
                f"{name}: events a policy other than the optimum's is in force (median over seeds)",
                Measured(float(np.median(ours)), " ev", f"{min(ours)} to {max(ours)}"),
                label,
                Measured(float(np.median(theirs)), " ev", f"{min(theirs)} to {max(theirs)}"),
            )
        )
    return rows


def swap_rows() -> list[Row]:
    plant = _plant()
    ramp = _q16_ramp(plant)
    k_star = _switch(plant, ramp)
    runs = _three(plant, ramp, RAMP_SEEDS, RAMP_TARGETED_EVENTS, RAMP_EVENTS)
    (ours, our_note), (box, box_note), (oracle, oracle_note) = (
        _swaps(runs[name], k_star, RAMP_EVENTS if name == "box" else RAMP_TARGETED_EVENTS)
        for name in ("targeted", "box", "oracle")
    )
    figure = f"q16 ramp (k* = {k_star}): median swap − k* over {RAMP_SEEDS} seeds"
    rows = [
        Row(
            figure,
            Measured(float(np.median(ours)), " ev", our_note),
            "box rule (before)",
            Measured(float(np.median(box)), " ev", box_note),
            "≤ +18 000, none before k* − 500",
            float(np.median(ours)) <= 18_000 and min(ours) >= -500,
        ),
        Row(
            figure + ", against the oracle (ratio: ours / oracle's)",
            Measured(float(np.median(ours)), " ev"),
            "oracle: only q16's row unknown",
            Measured(float(np.median(oracle)), " ev", oracle_note),
            "≤ 1.3×",
            float(np.median(ours)) <= 1.3 * float(np.median(oracle)),
            higher_is_better=True,
        ),
        Row(
            "q16 ramp: runs in which the box rule swapped before the targeted test",
            Measured(float(sum(b < o for b, o in zip(box, ours, strict=True))), "", f"of {RAMP_SEEDS}"),
            "—",
            Measured(None, "", "—"),
        ),
    ]
    rows += _regret_rows("q16 ramp", plant, ramp, runs, RAMP_TARGETED_EVENTS)
    back = Scenario.load(plant, ROOT / "deploy" / "scenarios" / "q16-reversed.yaml")
    rows += _regret_rows(
        "reversed q16 ramp, no --explore",
        plant,
        back,
        _three(plant, back, REVERSED_SEEDS, REVERSED_EVENTS),
        REVERSED_EVENTS,
    )
    return rows


def reach_rows() -> list[Row]:
    """The stationary plant with q16's self-loop at 0.64 (μ*(q16) = −0.0104; the optimum disables the
    four i's): the share of 50 runs whose policy is the optimum's by 40 000 events."""
    plant = _plant()
    change = {"from": "q16", "event": "X", "kind": "step", "start": 0, "to": 0.64, "compensate": "s"}
    scenario = Scenario.from_mapping(plant, {"changes": [change]})
    strategies = {
        "targeted": Anytime(plant, REACH_RUNS),
        "box": Anytime(plant, REACH_RUNS, rule=box_rule),
        "oracle": KnownRows(plant, scenario, REACH_RUNS, {"q16"}),
    }
    missed = {}
    for name, strategy in strategies.items():
        runs = closed_loop(plant, scenario, strategy, range(REACH_RUNS), REACH_EVENTS, every=DECIDE_EVERY)
        missed[name] = 100.0 * sum(run.first(INTO_Q16) is None for run in runs) / REACH_RUNS
    figure = f"q16 self-loop 0.64, stationary: runs NOT at the optimum by {REACH_EVENTS} events ({REACH_RUNS} runs)"
    return [
        Row(
            figure,
            Measured(missed["targeted"], " %", f"reached: {100 - missed['targeted']:.0f} %"),
            "box rule (before)",
            Measured(missed["box"], " %"),
            "≤ 10 % (≥ 90 % reach)",
            missed["targeted"] <= 10,
        ),
        Row(
            figure,
            Measured(missed["targeted"], " %"),
            "oracle: only q16's row unknown",
            Measured(missed["oracle"], " %"),
        ),
        reach_floor_row(plant, scenario),
    ]


def reach_floor_row(plant, scenario: Scenario) -> Row:
    """The floor of the design space for the 0.64 target: the power, by 40 000 events, of the most
    powerful level-α test there is for μ*(q16) ≥ 0 against the true row, given every other row exactly,
    one look at the end (no anytime price), α = 1 − confidence for q16 alone (no share over states), and
    all of q16's visits of an open loop (nothing disabled before the decision). It is the one-sided
    binomial test of q16's self-loop share at the boundary plant (Neyman–Pearson: the share is the only
    unknown, and μ*(q16) falls as it rises). No valid rule can reach the optimum in more runs than this
    power (and α)."""
    q16, loop = plant.state_index["q16"], plant.event_index["X"]
    truth = scenario.pi_tilde(0)

    def at(share_of_loop: float) -> np.ndarray:
        change = {"from": "q16", "event": "X", "kind": "step", "start": 0, "to": share_of_loop, "compensate": "s"}
        return Scenario.from_mapping(plant, {"changes": [change]}).pi_tilde(0)

    boundary = optimize.brentq(lambda x: synthesize(plant, at(x)).mu[q16], 0.55, 0.70, xtol=1e-12)
    null_share = at(boundary)[q16, loop] / at(boundary)[q16].sum()
    true_share = truth[q16, loop] / truth[q16].sum()
    powers = []
    for seed in range(REACH_RUNS):
        states, _ = MarkovRobot(plant, truth, np.random.default_rng(seed)).run(REACH_EVENTS)
        visits = int((states == q16).sum())
        powers.append(float(stats.binom.sf(stats.binom.isf(0.01, visits, null_share), visits, true_share)))
    floor = 100.0 * (1.0 - float(np.mean(powers)))
    return Row(
        f"the floor: runs the most powerful level-0.01 test of q16's row alone cannot decide by {REACH_EVENTS} events",
        Measured(floor, " %", f"boundary self-loop {boundary:.4f}; q16 visits by then about {visits}"),
        "the target",
        Measured(10.0, " %"),
        "≤ 10 %: not reachable by any valid rule if this floor is above it",
        bool(floor <= 10),
    )


def validity_rows() -> list[Row]:
    """P(ever wrong) at the boundary plants, μ*(q16) = 0 and ±0.01: 1000 streams of 50 000 events,
    the rule read every 50 (`tests.support.closed_loop.wrong_acts`), beside the budget."""
    plant = _plant()
    share = float(np.exp(-log_inverse_alphas(plant, np.ones(plant.n_states), 0.01)))
    rows, size = [], f"{BOUNDARY_STREAMS} × {BOUNDARY_EVENTS} events read every 50"
    for seed, (target, x) in enumerate(BOUNDARY.items()):
        streams = wrong_acts(plant, _with_self_loop(plant, x), seed, BOUNDARY_STREAMS, BOUNDARY_EVENTS, 50, 0.01)
        wrong = int(streams.ever_wrong.sum())
        rate = wrong / BOUNDARY_STREAMS
        error = np.sqrt(max(rate, share) * (1 - max(rate, share)) / BOUNDARY_STREAMS)
        rows.append(
            Row(
                f"boundary μ*(q16) = {target:+.2f} (self-loop {x:.4f}): streams with a wrong act, {size}",
                Measured(
                    rate,
                    "",
                    f"{wrong} of {BOUNDARY_STREAMS} ± {error:.4f} (binomial s.e.); streams that disabled "
                    f"{int((streams.disables > 0).sum())}, re-enabled {int((streams.enables > 0).sum())}",
                ),
                "budget α_j of q16 (α = 0.01)",
                Measured(share, ""),
                "≤ α = 0.01",
                rate <= 0.01,
            )
        )
    return rows


def _alarm_rate(detector_class, seeds: range) -> tuple[float, int, int, float]:
    """(alarms per test, tests, alarms, the rate on the first tests of a segment) on stationary runs."""
    plant = _plant()
    tests = alarms = first_tests = first_alarms = 0
    for seed in seeds:
        states, events = MarkovRobot(plant, plant.nominal_pi_tilde(), np.random.default_rng(1000 + seed)).run(EVENTS)
        detector = detector_class(plant)
        recorded = _record_first(detector)
        for k in range(0, EVENTS, 500):
            alarms += len(detector.observe_many(states[k : k + 500], events[k : k + 500]))
        tests += detector.tests
        first_tests += recorded[0]
        first_alarms += recorded[1]
    return alarms / tests, tests, alarms, first_alarms / max(first_tests, 1)


def _record_first(detector) -> list[int]:
    """Counts [tests, alarms] of the tests right after a start or a re-arm, by wrapping the test.
    Old: a reference of 300–599 visits; lmid: a segment of fewer than 900 visits."""
    counts = [0, 0]
    old = isinstance(detector, OldDriftDetector)
    inner = detector._g if old else detector._test

    def wrapped(state):
        result = inner(state)
        if (detector.reference_totals[state] < 600) if old else (detector.visits[state] < 900):
            counts[0] += 1
            counts[1] += (result > detector.thresholds[state]) if old else (result[0] <= result[1])
        return result

    if old:
        detector._g = wrapped
    else:
        detector._test = wrapped
    return counts


def _delays(detector_class, scenario: Scenario, seeds: range, events: int) -> dict[str, float]:
    """Per drifting state, the median events from the change's start to its first alarm (`events` if none)."""
    plant = _plant()
    starts = {change.state: change.start for change in scenario.changes}
    found: dict[int, list[int]] = {state: [] for state in starts}
    for seed in seeds:
        robot = MarkovRobot(plant, scenario.pi_tilde(0), np.random.default_rng(seed))
        detector = detector_class(plant)
        first: dict[int, int] = {}
        for k in range(0, events, 50):
            robot.set_pi_tilde(scenario.pi_tilde(k))
            states, evs = robot.run(50)
            for alarm in detector.observe_many(states, evs):
                if alarm.state in starts and alarm.event_index >= starts[alarm.state]:
                    first.setdefault(alarm.state, alarm.event_index - starts[alarm.state])
        for state in starts:
            found[state].append(first.get(state, events))
    return {plant.state_names[s]: float(np.median(v)) for s, v in found.items()}


def drift_alarm_rows() -> list[Row]:
    rate, tests, alarms, first = _alarm_rate(DriftDetector, range(STATIONARY_RUNS))
    old_rate, old_tests, old_alarms, old_first = _alarm_rate(OldDriftDetector, range(STATIONARY_RUNS))
    rows = [
        Row(
            f"drift: false alarms per test, {STATIONARY_RUNS} stationary runs × {EVENTS}",
            Measured(rate, "", f"{alarms} in {tests}; right after a start or re-arm {first:.2g}"),
            "one-sample G test, window vs reference taken as exact",
            Measured(old_rate, "", f"{old_alarms} in {old_tests}; with a reference of 300–599 visits {old_first:.2g}"),
            "≤ 1e-4",
            rate <= 1e-4,
        )
    ]
    plant = _plant()
    for name, scenario in drift_scenarios(plant, EVENTS).items():
        if not scenario.changes:
            continue
        ours, theirs = (
            _delays(DriftDetector, scenario, range(20), EVENTS),
            _delays(OldDriftDetector, scenario, range(20), EVENTS),
        )
        for state in ours:
            rows.append(
                Row(
                    f"drift: {name}, {state}: median events from the change to the first alarm (20 seeds)",
                    Measured(ours[state], " ev"),
                    "one-sample G test",
                    Measured(theirs[state], " ev"),
                )
            )
    return rows


def interval_rows() -> list[Row]:
    plant = _plant()
    checkpoints = [2000, 3000, 4000, 5000, 6000]
    rows = []
    for mode in MODES:
        ours = coverage(plant, mode, range(100), checkpoints)

        def today(copies, estimator, counts, mode=mode):
            concentration = (
                counts.sum(axis=1) + 0.5 * copies.defined.sum(axis=1)
                if mode == "cumulative"
                else old_concentration(estimator)
            )
            return old_intervals(copies, estimator.pi_tilde(), concentration, LEVEL)

        theirs = coverage(plant, mode, range(100), checkpoints, summary=today)
        rows.append(
            Row(
                f"90 % intervals on π̃, {mode}: coverage (100 seeds × 5 checkpoints, 0 < π̃ < 1 − θ)",
                Measured(
                    100 * ours.rate, " %", f"edges (π̃ = 0 or the whole row) {ours.zero_rate:.1%} of {ours.zero_total}"
                ),
                "posterior Σα, equal-tailed Beta",
                Measured(100 * theirs.rate, " %", f"edges {theirs.zero_rate:.1%}"),
                "0.88–0.92; edges covered",
                0.88 <= ours.rate <= 0.92 and ours.zero_rate >= 0.9,
            )
        )
    return rows


def rowwise_rows() -> list[Row]:
    plant = _plant()
    config = StoppingConfig()
    rows = []
    rng = np.random.default_rng(61)
    for state in ("q1", "q4"):
        i = plant.state_index[state]
        truth = plant.nominal_pi_tilde()[i][plant.defined[i]]
        p = truth / truth.sum()

        def held(visits: int, p: np.ndarray = p, truth: np.ndarray = truth) -> float:
            draws = rng.multinomial(visits, p, size=20_000) / visits * 0.95
            return 100.0 * float((np.abs(draws - truth) < config.epsilon).all(axis=1).mean())

        needed = int(row_bounds(plant, config)[i])
        rows.append(
            Row(
                f"rule 1, {state} ({int(plant.defined[i].sum())} events): all elements within ε at once, 20 000 seeds",
                Measured(held(needed), " %", f"at the per-row bound, {needed} visits"),
                "per-element bound",
                Measured(held(conservative_bound(config)), " %", f"{conservative_bound(config)} visits"),
                "≥ 1 − λ = 95 %",
                held(needed) >= 95.0,
                higher_is_better=True,
            )
        )
    states, events = MarkovRobot(plant, plant.nominal_pi_tilde(), np.random.default_rng(1)).run(60_000)
    monitor = StoppingMonitor(plant, config)
    monitor.observe(states, events)
    counts = np.zeros(plant.delta.shape, dtype=np.int64)
    np.add.at(counts, (states, events), 1)
    gaussian = stopping_report(monitor, counts / np.maximum(counts.sum(axis=1, keepdims=True), 1) * 0.95, counts)[
        "gaussian"
    ]
    visited = monitor.gaussian_met_at[monitor.visits > 0]
    old = int(visited.max()) if (visited > 0).all() else None
    met = gaussian["met_at"]
    note = (
        f"over the recurrent states; transient: {gaussian['transient']}"
        if met is not None
        else f"waiting: {gaussian['waiting']}"
    )
    rows.append(
        Row(
            "rule 1 met overall, shipped plant, 60 000 events (seed 1)",
            Measured(None if met is None else float(met), " ev", note),
            "over every visited state",
            Measured(
                None if old is None else float(old),
                " ev",
                "never: q0 is visited once per mission" if old is None else "",
            ),
        )
    )
    return rows


def explore_rows() -> list[Row]:
    plant = _plant()
    scenario = Scenario.load(plant, ROOT / "deploy" / "scenarios" / "q16-reversed.yaml")
    seeds, events, fall, every = (0, 1, 2, 3, 4), 140_000, 100_000, 200
    arms = [ExploreConfig()] * len(seeds) + [None] * len(seeds)
    runs = closed_loop(plant, scenario, Anytime(plant, len(arms), explore=arms), seeds + seeds, events, every=every)
    oracle = closed_loop(plant, scenario, Oracle(plant, scenario), seeds, events, every=every)
    explored, frozen = runs[: len(seeds)], runs[len(seeds) :]
    back = next(k for k in range(fall, events, 50) if not synthesize(plant, scenario.pi_tilde(k)).disabled.any())
    recovery = [run.first(INTO_Q16, since=fall, present=False, decided=True) for run in explored]
    delays = [(r if r is not None else events) - back for r in recovery]
    optimum = measure_of(plant, scenario.pi_tilde(events))[plant.initial]
    after = slice((fall + 2000) // every, None)
    high = slice(90_000 // every, fall // every)
    rows = [
        Row(
            "reversed q16 ramp: events from the optimum's switch back to re-enabling i (median of 5)",
            Measured(float(np.median(delays)), " ev", f"all {delays}; {sum(r.probes for r in explored)} probes"),
            "--explore off",
            Measured(None, " ev", "never: q16 is not visited again"),
            "≤ 30 000",
            max(delays) <= 30_000,
        ),
        Row(
            "reversed q16 ramp: measure after the fall, share of the optimum's",
            Measured(
                float(np.mean([np.mean(r.measure[after]) for r in explored]) / optimum),
                "",
                "μ(q0) of the policy in force",
            ),
            "--explore off",
            Measured(float(np.mean([np.mean(r.measure[after]) for r in frozen]) / optimum), ""),
            higher_is_better=True,
        ),
        Row(
            "reversed q16 ramp: cost of probing at 0.70 (measure, events 90 000–100 000)",
            Measured(float(np.mean([np.mean(r.measure[high]) for r in explored])), "", "μ(q0)"),
            "--explore off",
            Measured(float(np.mean([np.mean(r.measure[high]) for r in frozen])), ""),
            "≥ 0.9 × off",
            np.mean([np.mean(r.measure[high]) for r in explored])
            >= 0.9 * np.mean([np.mean(r.measure[high]) for r in frozen]),
            higher_is_better=True,
        ),
    ]
    late = [(r // every if r is not None else len(explored[0].chi)) for r in recovery]
    chi = [np.sum(run.chi[s:]) / max((len(run.chi) - s) * every, 1) for run, s in zip(explored, late, strict=True)]
    chi_frozen = [np.sum(run.chi[s:]) / max((len(run.chi) - s) * every, 1) for run, s in zip(frozen, late, strict=True)]
    chi_oracle = [np.sum(run.chi[s:]) / max((len(run.chi) - s) * every, 1) for run, s in zip(oracle, late, strict=True)]
    rows.append(
        Row(
            "reversed q16 ramp: χ per event after re-enabling, share of the oracle policy's",
            Measured(float(np.mean(chi) / np.mean(chi_oracle)), "", "χ per event is not what the optimum maximises"),
            "--explore off",
            Measured(
                float(np.mean(chi_frozen) / np.mean(chi_oracle)), "", "keeps i disabled: the robot spreads its share"
            ),
            "within 15 % of the oracle",
            abs(np.mean(chi) / np.mean(chi_oracle) - 1.0) <= 0.15,
        )
    )
    return rows


def censored_split_rows() -> list[Row]:
    plant = split_plant()
    rng = np.random.default_rng(41)
    p = plant.nominal_pi_tilde()[0] / 0.95
    first = rng.choice(4, size=3000, p=p)
    later = rng.choice(2, size=20_000, p=p[:2] / p[:2].sum())
    enabled = np.array([True, True, False, False])
    ours = make_mode("forgetting", plant)
    theirs = plant.defined[0] * 0.5  # the old mode's α for the one row
    for e in first.tolist():
        ours.observe(0, e)
        old_forget_and_add(theirs, e, 0.99, plant.defined[0] * 0.5, plant.defined[0], None)
    before = ours.p_hat()[0, 3] / ours.p_hat()[0, 2]
    for e in later.tolist():
        ours.observe(0, e, enabled)
        old_forget_and_add(theirs, e, 0.99, plant.defined[0] * 0.5, plant.defined[0], enabled)
    return [
        Row(
            "forgetting: p_d/p_c after 20 000 visits with c, d disabled",
            Measured(float(ours.p_hat()[0, 3] / ours.p_hat()[0, 2]), "", f"{before:.3f} before"),
            "forgetting towards the prior inside the disabled block",
            Measured(float(theirs[3] / theirs[2]), ""),
            "kept",
            abs(ours.p_hat()[0, 3] / ours.p_hat()[0, 2] - before) < 1e-9,
        )
    ]
