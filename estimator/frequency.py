"""The paper's recursive frequency estimator of Π̃ (seed eqs. 15–20).

For every observed event σ_j at state q_i the counts grow, n_ij ← n_ij + 1 and N_i ← N_i + 1
(eq. 19); the estimate is p̂_ij = n_ij / N_i (eq. 18) and π̃̂_ij = p̂_ij (1 − θ_i) (eq. 20). A state
never visited has p̂ = 0, as the paper's initial condition p̂(0) = 0 says; `visited` tells those
rows apart. One event costs O(1); a batch is one `np.bincount`.
"""

from __future__ import annotations

import numpy as np

from protocol.errors import InputError
from protocol.plant import Plant


class FrequencyEstimator:
    """Counts n_ij per (state, event) of one plant, and the estimates derived from them."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.counts = np.zeros((plant.n_states, plant.n_events), dtype=np.int64)

    @property
    def visits(self) -> np.ndarray:
        """N_i of eq. 17: the events observed at each state."""
        return self.counts.sum(axis=1)

    @property
    def n_events(self) -> int:
        return int(self.counts.sum())

    @property
    def visited(self) -> np.ndarray:
        return self.visits > 0

    def update(self, state: int, event: int) -> None:
        """Eq. 19 for one event σ_event observed at q_state."""
        if (
            not (0 <= state < self.plant.n_states and 0 <= event < self.plant.n_events)
            or self.plant.delta[state, event] < 0
        ):
            raise InputError(f"({state}, {event}) is not a transition of plant {self.plant.name!r}")
        self.counts[state, event] += 1

    def update_batch(self, states: np.ndarray, events: np.ndarray) -> None:
        """Eq. 19 for a whole batch at once; the batch is rejected whole if any pair is invalid."""
        states = np.asarray(states, dtype=np.int64)
        events = np.asarray(events, dtype=np.int64)
        if states.shape != events.shape or states.ndim != 1:
            raise InputError("states and events must be 1-D arrays of one length")
        n, m = self.plant.n_states, self.plant.n_events
        if len(states) == 0:
            return
        in_range = min(states.min(), events.min()) >= 0 and states.max() < n and events.max() < m
        flat = states * m + events if in_range else None
        if flat is None or not self.plant.defined.ravel()[flat].all():
            raise InputError(
                f"batch entry {self._first_invalid(states, events)}: not a transition of plant "
                f"{self.plant.name!r}; nothing from this batch was counted"
            )
        self.counts += np.bincount(flat, minlength=n * m).reshape(n, m)

    def _first_invalid(self, states: np.ndarray, events: np.ndarray) -> str:
        n, m = self.plant.n_states, self.plant.n_events
        ok = (states >= 0) & (states < n) & (events >= 0) & (events < m)
        ok[ok] = self.plant.defined[states[ok], events[ok]]
        k = int(np.argmin(ok))
        return f"{k} ({states[k]}, {events[k]})"

    def p_hat(self) -> np.ndarray:
        """p̂_ij = n_ij / N_i (eq. 18), 0 on rows never visited."""
        visits = self.visits
        return np.divide(self.counts, visits[:, None], out=np.zeros(self.counts.shape), where=visits[:, None] > 0)

    def pi_tilde(self) -> np.ndarray:
        """π̃̂_ij = p̂_ij (1 − θ_i) (eq. 20)."""
        return self.p_hat() * (1.0 - self.plant.theta)[:, None]
