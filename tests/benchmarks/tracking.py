"""Tracking a drifting plant: every estimator mode on the same event sequences.

Scenarios on the reference plant (`drift_scenarios`): stationary; a ramp (the q16 self-loop from
0.60 to 0.70, the seed's fragile optimum, plus q1's X↔o); a step in three rows. Both drifts begin
after a fifth or a half of the run, so that the detector has a stationary plant to start from. Per
mode we measure the tracking error (total variation between p̂ and the true row of the state just
visited, averaged over events), the mean predictive log score, and the cost per event.

"Under drift" is the error on the rows that drift from the first change on: while the plant drifts,
and after it has drifted. The events before the first change are a stationary plant, which the
stationary scenario measures on its own; the whole-run error and its quarters (error against the
number of events) are printed beside it.
"""

from __future__ import annotations

import time

import numpy as np

from estimator.modes import Mode, make_mode
from protocol.plant_io import load_plant
from robot_sim.markov import MarkovRobot
from robot_sim.scenario import Scenario
from tests.benchmarks.harness import Measured, Row

EVENTS = 40_000
SEEDS = (1, 2, 3)
RATES = (0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999)
CHUNK = 50


def drift_scenarios(plant, events: int = EVENTS) -> dict[str, Scenario]:
    start, end = events // 5, 4 * events // 5
    ramp = [
        {"from": "q16", "event": "X", "kind": "ramp", "start": start, "end": end, "to": 0.70, "compensate": "s"},
        {"from": "q1", "event": "X", "kind": "ramp", "start": start, "end": end, "to": 0.2087, "compensate": "o"},
    ]
    step = [
        {"from": "q1", "event": "X", "kind": "step", "start": events // 2, "to": 0.2087, "compensate": "o"},
        {"from": "q16", "event": "X", "kind": "step", "start": events // 2, "to": 0.75, "compensate": "s"},
        {"from": "q4", "event": "c", "kind": "step", "start": events // 2, "to": 0.2, "compensate": "w"},
    ]
    return {
        name: Scenario.from_mapping(plant, {"changes": changes})
        for name, changes in (("stationary", []), ("ramp", ramp), ("step", step))
    }


def simulate(plant, scenario: Scenario, events: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, events and the true p row of each event's state at its time."""
    robot = MarkovRobot(plant, scenario.pi_tilde(0), np.random.default_rng(seed))
    states, evs, truth = [], [], []
    for k in range(0, events, CHUNK):
        pi = scenario.pi_tilde(k)
        robot.set_pi_tilde(pi)
        s, e = robot.run(CHUNK)
        states.append(s)
        evs.append(e)
        rows = pi[s] / pi[s].sum(axis=1, keepdims=True)
        truth.append(rows)
    return np.concatenate(states), np.concatenate(evs), np.concatenate(truth)


def track(
    mode: Mode, states: np.ndarray, events: np.ndarray, truth: np.ndarray, drifting: set[int], since: int = 0
) -> np.ndarray:
    """[TV error on drifting rows from event `since` on, on drifting rows, on all rows, log score, seconds, then
    the drifting-row error in each quarter of the run] per event of one sequence."""
    errors = np.zeros(len(states))
    score = 0.0
    started = time.perf_counter()
    for k, (s, e) in enumerate(zip(states.tolist(), events.tolist(), strict=True)):
        score += float(np.log(mode.predictive(s)[e]))
        mode.observe(s, e)
        errors[k] = 0.5 * float(np.abs(mode.row(s) - truth[k]).sum())
    elapsed = time.perf_counter() - started
    on_drifting = np.isin(states, sorted(drifting)) if drifting else np.ones(len(states), dtype=bool)
    quarters = [errors[q][on_drifting[q]].mean() for q in np.array_split(np.arange(len(states)), 4)]
    under_drift = errors[since:][on_drifting[since:]].mean()
    summary = [under_drift, errors[on_drifting].mean(), errors.mean(), score / len(states), elapsed / len(states)]
    return np.array([*summary, *quarters])


def evaluate(events: int = EVENTS, seeds: tuple[int, ...] = SEEDS) -> dict[str, dict[str, np.ndarray]]:
    """scenario → mode label → `track`'s figures, seed-averaged."""
    plant = load_plant("pioneer-2at")
    labels = ["cumulative", *(f"forgetting {r}" for r in RATES), "pf"]
    results: dict[str, dict[str, np.ndarray]] = {}
    for name, scenario in drift_scenarios(plant, events).items():
        drifting = {c.state for c in scenario.changes}
        since = min((c.start for c in scenario.changes), default=0)
        sums = {label: np.zeros(9) for label in labels}
        for seed in seeds:
            states, evs, truth = simulate(plant, scenario, events, seed)
            for label in labels:
                kind, _, rate = label.partition(" ")
                mode = make_mode(kind, plant, float(rate or 0.99))
                sums[label] += track(mode, states, evs, truth, drifting, since)
        results[name] = {label: v / len(seeds) for label, v in sums.items()}
    return results


def _whole(figures: np.ndarray, drifting: bool) -> str:
    """The whole-run figures of `track`, printed beside the one a target judges."""
    run = f"whole run {figures[1]:.4f}, " if drifting else ""
    quarters = np.round(figures[5:], 4).tolist()
    return f"{run}all rows {figures[2]:.4f}, by quarter {quarters}, log score {figures[3]:.4f}"


def tracking_rows() -> list[Row]:
    results = evaluate()
    rows = []
    for name, by_mode in results.items():
        rates = [label for label in by_mode if label.startswith("forgetting")]
        best_label = min(rates, key=lambda label: by_mode[label][0])
        pf, best, cum = by_mode["pf"], by_mode[best_label], by_mode["cumulative"]
        drifting = name != "stationary"
        which = "rows that drift, under drift" if drifting else "all rows"

        rows.append(
            Row(
                f"{name}: pf tracking error (TV, {which})",
                Measured(pf[0], "", _whole(pf, drifting)),
                f"best fixed rate ({best_label})",
                Measured(best[0], "", _whole(best, drifting)),
                "≤ 1.1× best fixed",
                pf[0] <= 1.1 * best[0],
            )
        )
        every = ", ".join(f"{label.replace('forgetting', 'λ')} {v[0]:.4f}/{v[3]:.3f}" for label, v in by_mode.items())
        rows.append(
            Row(
                f"{name}: pf tracking error (TV, {which})",
                Measured(pf[0], "", f"every mode, error/log score: {every}"),
                "cumulative (the paper's)",
                Measured(cum[0], "", _whole(cum, drifting)),
                "≥ 3× lower" if drifting else "≤ 1.5×",
                pf[0] * 3 <= cum[0] if drifting else pf[0] <= 1.5 * cum[0],
            )
        )
    stationary = results["stationary"]
    for label in ("pf", "forgetting 0.99"):
        rows.append(
            Row(
                f"cost per event, {label}",
                Measured(stationary[label][4], "s"),
                "cumulative, per event",
                Measured(stationary["cumulative"][4], "s"),
            )
        )
    return rows
