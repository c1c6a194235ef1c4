"""Seeded random plants, for tests and benchmarks: any size, every transition with π̃ > 0.

Each state gets `events_per_state` distinct events out of an alphabet of `n_events`, each leading
to a uniformly random target, with π̃ drawn from a Dirichlet and scaled to sum to 1 − θ. Random
targets make a worst case for sparse factorisations (no locality), which is why the benchmarks use
them. Built straight from arrays, so 10⁵ states take well under a second.
"""

from __future__ import annotations

import numpy as np

from protocol.plant import Event, Plant, State


def random_plant(
    n_states: int,
    rng: np.random.Generator,
    *,
    n_events: int = 8,
    events_per_state: int = 4,
    controllable_fraction: float = 0.5,
    theta: float = 0.05,
    chi_zero_fraction: float = 0.3,
) -> Plant:
    """A random DFSA with nominal π̃; reachability is not guaranteed (no warning is raised)."""
    k = min(events_per_state, n_events)
    events = tuple(Event(f"e{j}", bool(rng.random() < controllable_fraction)) for j in range(n_events))
    chi = np.where(rng.random(n_states) < chi_zero_fraction, 0.0, rng.uniform(-1, 1, n_states))
    states = tuple(State(f"q{i}", float(c)) for i, c in enumerate(chi))
    chosen = np.argsort(rng.random((n_states, n_events)), axis=1)[:, :k]
    rows = np.repeat(np.arange(n_states), k)
    delta = np.full((n_states, n_events), -1, dtype=np.int64)
    delta[rows, chosen.ravel()] = rng.integers(0, n_states, n_states * k)
    pi = np.zeros((n_states, n_events))
    pi[rows, chosen.ravel()] = (rng.dirichlet(np.ones(k), n_states) * (1 - theta)).ravel()
    return Plant(f"random-{n_states}", states, events, 0, delta, np.full(n_states, theta), pi)
