"""A Markov-chain robot: the plant's own π̃ drives it.

At state q_i the next event σ_j is drawn with probability π̃_ij / Σ_k π̃_ik, where the sum runs
over the events the current policy enables. Disabled controllable events never happen, so the
observed frequencies under a policy are the open-loop ones conditioned on "not disabled". The
same seed gives the same path. A policy can leave a state with no enabled event (e.g. disabling
`i` at the Pioneer's q3): with `restart_when_blocked` the robot then aborts the mission and starts
again at the initial state, counting it in `restarts`; otherwise `run` raises.
"""

from __future__ import annotations

from bisect import bisect_right

import numpy as np

from protocol.errors import InputError
from protocol.plant import Plant


class MarkovRobot:
    """Walks the plant's DFSA; `run(n)` returns n (state, event) pairs, vectorised per chunk."""

    def __init__(
        self, plant: Plant, pi_tilde: np.ndarray, rng: np.random.Generator, restart_when_blocked: bool = False
    ) -> None:
        self.plant = plant
        self.restart_when_blocked = restart_when_blocked
        self.restarts = 0
        self.pi_tilde = np.asarray(pi_tilde, dtype=float)
        self.rng = rng
        self.state = plant.initial
        self.set_enabled(np.ones((plant.n_states, plant.n_events), dtype=bool))

    def set_pi_tilde(self, pi_tilde: np.ndarray) -> None:
        """Change the plant's true π̃ (a drifting plant), keeping the installed policy."""
        self.pi_tilde = np.asarray(pi_tilde, dtype=float)
        self.set_enabled(self.enabled)

    def set_enabled(self, enabled: np.ndarray) -> None:
        """Install a policy: `enabled` masks the (state, event) pairs the robot may execute."""
        self.enabled = np.asarray(enabled, dtype=bool)
        weights = np.where(self.plant.defined & enabled, self.pi_tilde, 0.0)
        totals = weights.sum(axis=1)
        self._events: list[list[int]] = []
        self._cumulative: list[list[float]] = []
        for i in range(self.plant.n_states):
            support = np.flatnonzero(weights[i] > 0)
            self._events.append(support.tolist())
            self._cumulative.append((np.cumsum(weights[i, support]) / totals[i]).tolist() if len(support) else [])

    def run(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next n events as arrays of state and event indices."""
        states = np.empty(n, dtype=np.int64)
        events = np.empty(n, dtype=np.int64)
        uniforms = self.rng.random(n).tolist()
        cumulative, support = self._cumulative, self._events
        delta = self.plant.delta.tolist()
        state = self.state
        for k, u in enumerate(uniforms):
            cum = cumulative[state]
            if not cum:
                if not (self.restart_when_blocked and cumulative[self.plant.initial]):
                    self.state = state
                    name = self.plant.state_names[state]
                    raise InputError(f"state {name!r} has no enabled event with pi > 0: the robot is blocked")
                self.restarts += 1
                state = self.plant.initial
                cum = cumulative[state]
            # the cumulative sum may end a hair below 1: clamp to the last event
            event = support[state][min(bisect_right(cum, u), len(cum) - 1)]
            states[k] = state
            events[k] = event
            state = delta[state][event]
        self.state = state
        return states, events
