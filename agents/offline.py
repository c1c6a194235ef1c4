"""The offline commands, `lmid solve` and `lmid identify`: plain functions from arguments to reports.

Each builds a JSON-ready dict; `agents.cli` prints it as JSON or as tables. Nothing here touches
zenoh.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from estimator.frequency import FrequencyEstimator
from estimator.stopping import StoppingConfig, StoppingMonitor, stopping_report
from protocol.errors import InputError
from protocol.plant import ROW_SUM_TOLERANCE, Plant
from protocol.plant_io import read_structured_file
from robot_sim.markov import MarkovRobot
from supervisor.optimal import synthesize

CHUNK_EVENTS = 1 << 16

Progress = Callable[[int], None]


def solve_report(plant: Plant, pi_tilde: np.ndarray) -> dict[str, Any]:
    """μ open-loop, the optimal policy and μ under it, in the shape `lmid solve --json` prints."""
    policy = synthesize(plant, pi_tilde)
    return {
        "states": list(plant.state_names),
        "mu": policy.mu_open.tolist(),
        "policy": {"disabled": [list(pair) for pair in policy.disabled_pairs(plant)]},
        "mu_supervised": policy.mu.tolist(),
        "iterations": policy.iterations,
    }


def load_pi_tilde(path: Path, plant: Plant) -> np.ndarray:
    """Read an n×m π̃ from JSON/YAML: a bare matrix, or a map with `pi_tilde` or `pi_tilde_hat`
    (so the output of `lmid identify --json` can be fed back). Labels, if present, must match."""
    data = read_structured_file(path)
    if isinstance(data, dict):
        for key, expected in (("states", plant.state_names), ("events", plant.event_names)):
            if key in data and list(data[key]) != list(expected):
                raise InputError(f"{path}: its {key} {data[key]} differ from plant {plant.name!r}'s")
        matrix = data.get("pi_tilde", data.get("pi_tilde_hat"))
        if matrix is None:
            raise InputError(f"{path}: expected a key 'pi_tilde' or 'pi_tilde_hat'")
    else:
        matrix = data
    return check_pi_tilde(matrix, plant, str(path))


def check_pi_tilde(matrix: Any, plant: Plant, source: str) -> np.ndarray:
    """Validate a π̃ matrix against a plant: shape, finite, ≥ 0, zero off δ, rows ≤ 1 − θ."""
    try:
        pi = np.array(matrix, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source}: pi_tilde is not a numeric matrix: {exc}") from exc
    shape = (plant.n_states, plant.n_events)
    if pi.shape != shape:
        raise InputError(f"{source}: pi_tilde has shape {pi.shape}, plant {plant.name!r} needs {shape}")
    if not np.isfinite(pi).all() or (pi < 0).any():
        raise InputError(f"{source}: pi_tilde must be finite and >= 0")
    off = np.argwhere(~plant.defined & (pi != 0))
    if len(off):
        i, j = off[0]
        raise InputError(
            f"{source}: pi_tilde[{plant.state_names[i]}][{plant.event_names[j]}] = "
            f"{pi[i, j]} but the plant has no such transition"
        )
    over = np.flatnonzero(pi.sum(axis=1) > 1.0 - plant.theta + ROW_SUM_TOLERANCE)
    if len(over):
        i = over[0]
        raise InputError(f"{source}: row {plant.state_names[i]} sums to {pi[i].sum():.6g} > 1 - theta")
    return pi


def identify_report(
    plant: Plant, n_events: int, seed: int, config: StoppingConfig, progress: Progress | None = None
) -> dict[str, Any]:
    """Simulate `n_events` from the nominal π̃ and identify it; the `lmid identify --json` report."""
    if n_events < 1:
        raise InputError(f"--events must be at least 1, got {n_events}")
    truth = plant.nominal_pi_tilde()
    robot = MarkovRobot(plant, truth, np.random.default_rng(seed))
    estimator = FrequencyEstimator(plant)
    monitor = StoppingMonitor(plant, config)
    started = time.perf_counter()
    done = 0
    while done < n_events:
        states, events = robot.run(min(CHUNK_EVENTS, n_events - done))
        estimator.update_batch(states, events)
        monitor.observe(states, events)
        done += len(states)
        if progress is not None:
            progress(done)
    return _identify_dict(plant, truth, estimator, monitor, seed, time.perf_counter() - started)


def _identify_dict(
    plant: Plant, truth: np.ndarray, estimator: FrequencyEstimator, monitor: StoppingMonitor, seed: int, seconds: float
) -> dict[str, Any]:
    estimate = estimator.pi_tilde()
    errors = np.abs(estimate - truth)[estimator.visited]
    stopping = stopping_report(monitor, estimate, estimator.counts)
    return {
        "plant": plant.name,
        "seed": seed,
        "n_events": estimator.n_events,
        "seconds": seconds,
        "states": list(plant.state_names),
        "events": list(plant.event_names),
        "pi_tilde_true": truth.tolist(),
        "pi_tilde_hat": estimate.tolist(),
        "counts": estimator.counts.tolist(),
        "max_abs_error": float(errors.max()) if errors.size else None,
        "never_visited": stopping["gaussian"]["never_visited"],
        "stopping": stopping,
    }
