"""Drift detection per state: a windowed likelihood-ratio (G) test against the long-run row.

For each state we keep the counts of its last `window` visits and the counts of everything before
them. Once both are large enough, G = 2 Σ o log(o / e) compares the window with the rate the
reference predicts; under "no drift" G is about χ² with (events seen − 1) degrees of freedom. An
alarm fires when G exceeds the χ² quantile for false-alarm probability `alpha` per test; the
state then re-arms after another full window, so one change gives one alarm, not a stream.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from protocol.plant import Plant


@dataclass(frozen=True)
class Alarm:
    state: int
    event_index: int
    statistic: float
    threshold: float


class DriftDetector:
    def __init__(self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = 25) -> None:
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        n, m = plant.delta.shape
        self.recent = [deque[int]() for _ in range(n)]
        self.window_counts = np.zeros((n, m))
        self.reference = np.zeros((n, m))
        self.quiet_until = np.zeros(n, dtype=np.int64)
        self.visits = np.zeros(n, dtype=np.int64)
        self.thresholds = chi2.ppf(1 - alpha, np.maximum(plant.defined.sum(axis=1) - 1, 1))  # computed once
        self.seen = 0

    def observe(self, state: int, event: int) -> Alarm | None:
        """Take one event; return an alarm if this state's recent behaviour left its reference."""
        self.seen += 1
        self.visits[state] += 1
        recent = self.recent[state]
        recent.append(event)
        self.window_counts[state, event] += 1
        if len(recent) > self.window:
            old = recent.popleft()
            self.window_counts[state, old] -= 1
            self.reference[state, old] += 1
        due = self.visits[state] % self.check_every == 0 and len(recent) == self.window
        if not due or self.seen < self.quiet_until[state] or self.reference[state].sum() < self.window:
            return None
        statistic, threshold = self._g(state), float(self.thresholds[state])
        if statistic <= threshold:
            return None
        self.quiet_until[state] = self.seen + self.window * 4
        self.reference[state] = self.window_counts[state]  # the new behaviour becomes the reference
        return Alarm(state, self.seen, statistic, threshold)

    def _g(self, state: int) -> float:
        observed = self.window_counts[state]
        support = self.plant.defined[state]
        reference = self.reference[state] + 0.5 * support
        expected = reference / reference.sum() * observed.sum()
        keep = support & (observed > 0)
        return 2.0 * float((observed[keep] * np.log(observed[keep] / expected[keep])).sum())
