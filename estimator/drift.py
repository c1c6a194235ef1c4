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
    """Counts are plain Python lists: `observe` runs once per event on the estimator's hot path, where
    a numpy element update costs more than the arithmetic it does."""

    def __init__(self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = 25) -> None:
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        n, m = plant.delta.shape
        self.recent = [deque[int]() for _ in range(n)]
        self.window_rows = [[0] * m for _ in range(n)]
        self.reference_rows = [[0] * m for _ in range(n)]
        self.reference_totals = [0] * n
        self.quiet_until = [0] * n
        self.visits = [0] * n
        self.thresholds = chi2.ppf(1 - alpha, np.maximum(plant.defined.sum(axis=1) - 1, 1)).tolist()  # once
        self.seen = 0

    def window_counts(self, state: int) -> np.ndarray:
        """The counts of the state's last `window` visits, per event."""
        return np.array(self.window_rows[state], dtype=float)

    def observe(self, state: int, event: int) -> Alarm | None:
        """Take one event; return an alarm if this state's recent behaviour left its reference."""
        self.seen += 1
        self.visits[state] += 1
        recent = self.recent[state]
        recent.append(event)
        window = self.window_rows[state]
        window[event] += 1
        if len(recent) > self.window:
            old = recent.popleft()
            window[old] -= 1
            self.reference_rows[state][old] += 1
            self.reference_totals[state] += 1
        if self.visits[state] % self.check_every or len(recent) != self.window:
            return None
        if self.seen < self.quiet_until[state] or self.reference_totals[state] < self.window:
            return None
        statistic, threshold = self._g(state), self.thresholds[state]
        if statistic <= threshold:
            return None
        self.quiet_until[state] = self.seen + self.window * 4
        self.reference_rows[state] = list(window)  # the new behaviour becomes the reference
        self.reference_totals[state] = len(recent)
        return Alarm(state, self.seen, statistic, threshold)

    def _g(self, state: int) -> float:
        observed = np.array(self.window_rows[state], dtype=float)
        support = self.plant.defined[state]
        reference = np.array(self.reference_rows[state], dtype=float) + 0.5 * support
        expected = reference / reference.sum() * observed.sum()
        keep = support & (observed > 0)
        return 2.0 * float((observed[keep] * np.log(observed[keep] / expected[keep])).sum())
