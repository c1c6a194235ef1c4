"""Interval coverage on the stationary Pioneer plant: how often each mode's 90 % intervals contain the true π̃.

Every seed is a Markov robot on the nominal plant. A mode's rows are independent (each sees only
its own state's visits), so all seeds run as one plant with a copy of every state per seed
(`replicated`), and one `Mode.update` steps every copy at once. At each checkpoint the intervals
are the service's: `pi_tilde_intervals` with the mode's estimate and concentration, the events never
seen marked. An element counts once per seed and checkpoint if its row has `min_visits` visits.
The elements at an edge, π̃ = 0 or the whole row (the partner of zero-π̃ transitions), are counted
apart: an interval that contains its edge, as it must, covers them every time.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimator.modes import Mode, make_mode
from estimator.uncertainty import pi_tilde_intervals
from protocol.errors import PlantWarning
from protocol.plant import Plant, State
from robot_sim.markov import MarkovRobot

LEVEL = 0.9


@dataclass(frozen=True)
class Coverage:
    hits: int  # elements strictly inside (0, 1 − θ) whose interval held the truth
    total: int
    zero_hits: int  # the same for the elements at an edge: π̃ = 0, or π̃ = 1 − θ in a row of several events
    zero_total: int

    @property
    def rate(self) -> float:
        return self.hits / self.total

    @property
    def zero_rate(self) -> float:
        return self.zero_hits / self.zero_total

    @property
    def pooled(self) -> float:
        return (self.hits + self.zero_hits) / (self.total + self.zero_total)


def replicated(plant: Plant, copies: int) -> Plant:
    """The plant with every state repeated `copies` times (state k of copy c is index c·n + k), the
    copies joined by nothing: only copy 0 is reachable, which is all a mode's rows need."""
    states = [s for c in range(copies) for s in (_renamed(s, c) for s in plant.states)]
    rows, cols = np.nonzero(plant.defined)
    transitions = [
        (
            f"{c}/{plant.state_names[i]}",
            plant.event_names[j],
            f"{c}/{plant.state_names[plant.delta[i, j]]}",
            plant.pi_nominal[i, j],
        )
        for c in range(copies)
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True)
    ]
    theta = {f"{c}/{name}": float(plant.theta[i]) for c in range(copies) for i, name in enumerate(plant.state_names)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlantWarning)
        return Plant.build(
            plant.name, states, plant.events, f"0/{plant.state_names[plant.initial]}", transitions, theta
        )


def _renamed(state: State, copy: int) -> State:
    return State(f"{copy}/{state.name}", state.chi, state.description)


Summary = Callable[[Plant, Mode, np.ndarray], tuple[np.ndarray, np.ndarray]]  # (plant, mode, counts) → (lo, hi)


def service_intervals(plant: Plant, mode: Mode, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The intervals the estimator publishes for a mode's estimate."""
    return pi_tilde_intervals(plant, mode.pi_tilde(), mode.concentration(), LEVEL, observed=counts > 0)


def coverage(
    plant: Plant,
    mode: str,
    seeds: range,
    checkpoints: list[int],
    min_visits: int = 30,
    summary: Summary = service_intervals,
) -> Coverage:
    """Coverage of `mode`'s intervals (by `summary`) over `seeds` × `checkpoints` (event counts)."""
    copies = replicated(plant, len(seeds))
    n = plant.n_states
    paths = [
        MarkovRobot(plant, plant.nominal_pi_tilde(), np.random.default_rng(s)).run(max(checkpoints)) for s in seeds
    ]
    truth = np.tile(plant.nominal_pi_tilde(), (len(seeds), 1))
    estimator = make_mode(mode, copies)
    counts = np.zeros(copies.delta.shape, dtype=np.int64)
    hits = total = zero_hits = zero_total = 0
    done = 0
    for checkpoint in checkpoints:
        states = np.concatenate([s[done:checkpoint] + c * n for c, (s, _) in enumerate(paths)])
        events = np.concatenate([e[done:checkpoint] for _, e in paths])
        estimator.update(states, events)
        np.add.at(counts, (states, events), 1)
        done = checkpoint
        lo, hi = summary(copies, estimator, counts)
        inside = (lo <= truth + 1e-12) & (truth <= hi + 1e-12)
        counted = (
            copies.defined & (counts.sum(axis=1) >= min_visits)[:, None] & (copies.defined.sum(axis=1) >= 2)[:, None]
        )
        edge = (truth == 0) | (truth >= (1.0 - copies.theta)[:, None] - 1e-12)
        positive, zero = counted & ~edge, counted & edge
        hits, total = hits + int(inside[positive].sum()), total + int(positive.sum())
        zero_hits, zero_total = zero_hits + int(inside[zero].sum()), zero_total + int(zero.sum())
    return Coverage(hits, total, zero_hits, zero_total)
