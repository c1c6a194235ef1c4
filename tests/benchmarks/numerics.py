"""Benchmarks of the numerical core: μ solves, synthesis, batch identification.

Plants are `protocol.random_plant` DFSAs with 4 events per state and uniformly random targets,
the worst case for sparse factorisation. A "small change" rescales the π̃ of 10 rows by 0.9, as
one batch of events touching 10 states would.
"""

from __future__ import annotations

import numpy as np

from estimator.frequency import FrequencyEstimator
from estimator.measure import language_measure, transition_cost_matrix
from protocol.plant_io import load_plant
from protocol.random_plant import random_plant
from supervisor.optimal import synthesize
from tests.benchmarks.harness import Measured, Row, time_median, time_with_limit

SIZES = (17, 1_000, 10_000, 100_000)
BASELINE_LIMIT_S = 45.0


def _plant(n: int):
    return load_plant("pioneer-2at") if n == 17 else random_plant(n, np.random.default_rng(n))


def _repeats(n: int) -> int:
    return 5 if n <= 1_000 else 1


def solve_once(n: int, method: str) -> float:
    """Median seconds of a cold μ solve (module-level so a spawned child can run it)."""
    plant = _plant(n)
    pi = transition_cost_matrix(plant, plant.nominal_pi_tilde())
    return time_median(lambda: language_measure(pi, plant.chi, method=method), repeat=_repeats(n), warmup=n <= 1_000)


def synthesize_once(n: int, method: str) -> float:
    plant = _plant(n)
    return time_median(
        lambda: synthesize(plant, plant.nominal_pi_tilde(), method=method), repeat=_repeats(n), warmup=n <= 1_000
    )


def _baseline(fn, n: int, method: str, infeasible: str | None) -> Measured:
    if infeasible:
        return Measured(None, "s", infeasible)
    return time_with_limit(fn, (n, method), BASELINE_LIMIT_S)


def solve_rows() -> list[Row]:
    rows = []
    for n in SIZES:
        plant = _plant(n)
        pi = transition_cost_matrix(plant, plant.nominal_pi_tilde())
        cold = time_median(lambda pi=pi, plant=plant: language_measure(pi, plant.chi), repeat=5)
        target = "≤ 0.25 s" if n == 100_000 else ""
        met = cold <= 0.25 if n == 100_000 else None
        dense_gb = 8 * n * n / 1e9
        rows.append(
            Row(
                f"μ solve cold, n={n}",
                Measured(cold, "s"),
                "numpy dense solve",
                _baseline(solve_once, n, "dense", f"not run: needs {dense_gb:.0f} GB" if n > 10_000 else None),
                target,
                met,
            )
        )
        rows.append(
            Row(
                f"μ solve cold, n={n}",
                Measured(cold, "s"),
                "scipy spsolve (SuperLU)",
                _baseline(solve_once, n, "direct", None),
            )
        )
    rows.append(_warm_row(100_000))
    return rows


def _warm_row(n: int) -> Row:
    plant = _plant(n)
    pi_tilde = plant.nominal_pi_tilde()
    mu = language_measure(transition_cost_matrix(plant, pi_tilde), plant.chi)
    changed = pi_tilde.copy()
    changed[np.random.default_rng(1).choice(n, 10, replace=False)] *= 0.9
    pi = transition_cost_matrix(plant, changed)
    warm = time_median(lambda: language_measure(pi, plant.chi, x0=mu), repeat=7)
    cold = time_median(lambda: language_measure(pi, plant.chi), repeat=7)
    return Row(
        f"μ solve warm after a 10-row change, n={n}",
        Measured(warm, "s"),
        "the same solve, cold",
        Measured(cold, "s"),
        "≤ 20 ms",
        warm <= 0.020,
    )


def synthesis_rows() -> list[Row]:
    rows = []
    for n in SIZES:
        plant = _plant(n)
        ours = time_median(lambda plant=plant: synthesize(plant, plant.nominal_pi_tilde()), repeat=3)
        policy = synthesize(plant, plant.nominal_pi_tilde())
        note = f"{policy.iterations} iterations, {int(policy.disabled.sum())} disabled"
        target, met = ("about 1 s", ours <= 1.5) if n == 10_000 else ("", None)
        rows.append(
            Row(
                f"optimal synthesis, n={n}",
                Measured(ours, "s", note),
                "same iteration, spsolve",
                _baseline(synthesize_once, n, "direct", None),
                target,
                met,
            )
        )
    return rows


def identification_rows() -> list[Row]:
    plant = load_plant("pioneer-2at")
    rng = np.random.default_rng(0)
    pairs = np.argwhere(plant.defined)
    pick = rng.integers(0, len(pairs), 10_000_000)
    states, events = np.ascontiguousarray(pairs[pick, 0]), np.ascontiguousarray(pairs[pick, 1])
    estimator = FrequencyEstimator(plant)
    ours = time_median(lambda: estimator.update_batch(states, events), repeat=3)
    rate = len(states) / ours

    loop_states, loop_events = states[:1_000_000].tolist(), events[:1_000_000].tolist()

    def python_loop() -> None:
        counts = [[0] * plant.n_events for _ in range(plant.n_states)]
        for s, e in zip(loop_states, loop_events, strict=True):
            counts[s][e] += 1

    loop_rate = len(loop_states) / time_median(python_loop, repeat=3)
    return [
        Row(
            "batch identification (events/s)",
            Measured(rate, "ev/s"),
            "plain Python loop",
            Measured(loop_rate, "ev/s"),
            "≥ 10⁷ ev/s",
            rate >= 1e7,
            higher_is_better=True,
        )
    ]
