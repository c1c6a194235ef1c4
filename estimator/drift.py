"""Drift detection per state: a windowed likelihood-ratio (G) test against the long-run row.

For each state we keep the counts of its last `window` visits and the counts of everything before
them. Once both are large enough, G = 2 Σ o log(o / e) compares the window with the rate the
reference predicts; under "no drift" G is about χ² with (events seen − 1) degrees of freedom. An
alarm fires when G exceeds the χ² quantile for false-alarm probability `alpha` per test; the
window becomes the state's reference, and the state stays quiet for four windows' worth of events,
so one change gives one alarm, not a stream.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from protocol.errors import InputError
from protocol.plant import Plant


@dataclass(frozen=True)
class Alarm:
    state: int
    event_index: int
    statistic: float
    threshold: float


class DriftDetector:
    """The window moves in chunks of `check_every` visits, the spacing of the tests: a visit only
    joins its state's open chunk, and a full chunk enters the window, pushing the oldest one into
    the reference. At every test this is exactly the last `window` visits, and `observe_many`, the
    estimator's hot path, does a list append per event (the counts are plain Python lists: a numpy
    element update costs more than the arithmetic it does)."""

    def __init__(self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = 25) -> None:
        if window <= 0 or check_every <= 0 or window % check_every:
            raise InputError(f"drift window {window} must be a positive multiple of check_every {check_every}")
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        n, m = plant.delta.shape
        self.open_chunks: list[list[int]] = [[] for _ in range(n)]  # each state's visits since its last test
        self.chunks = [deque[list[int]]() for _ in range(n)]  # per-event counts of the window's chunks
        self.window_rows = [[0] * m for _ in range(n)]
        self.reference_rows = [[0] * m for _ in range(n)]
        self.reference_totals = [0] * n
        self.quiet_until = [0] * n
        self.support = [np.flatnonzero(row).tolist() for row in plant.defined]
        self.thresholds = chi2.ppf(1 - alpha, np.maximum(plant.defined.sum(axis=1) - 1, 1)).tolist()  # once
        self.seen = 0

    def window_counts(self, state: int) -> np.ndarray:
        """The counts of the state's last `window` visits up to its latest test, per event."""
        return np.array(self.window_rows[state], dtype=float)

    def observe(self, state: int, event: int) -> Alarm | None:
        """Take one event; return an alarm if this state's recent behaviour left its reference."""
        alarms = self.observe_many([state], [event])
        return alarms[0] if alarms else None

    def observe_many(self, states: list[int], events: list[int]) -> list[Alarm]:
        """Take events in order; the alarms they raise, in order."""
        alarms = []
        open_chunks, size = self.open_chunks, self.check_every
        for k, (state, event) in enumerate(zip(states, events, strict=True)):
            chunk = open_chunks[state]
            chunk.append(event)
            if len(chunk) == size:
                open_chunks[state] = []
                alarm = self._close_chunk(state, chunk, self.seen + k + 1)
                if alarm is not None:
                    alarms.append(alarm)
        self.seen += len(states)
        return alarms

    def _close_chunk(self, state: int, chunk: list[int], seen: int) -> Alarm | None:
        """Slide the state's window by one chunk, then test it (`seen`: events observed so far)."""
        support = self.support[state]
        counts = [chunk.count(j) for j in support]  # per defined event: only those can occur
        window, chunks = self.window_rows[state], self.chunks[state]
        chunks.append(counts)
        for j, c in zip(support, counts, strict=True):
            window[j] += c
        if len(chunks) * self.check_every > self.window:
            reference = self.reference_rows[state]
            for j, c in zip(support, chunks.popleft(), strict=True):
                window[j] -= c
                reference[j] += c
            self.reference_totals[state] += self.check_every
        if len(chunks) * self.check_every < self.window:
            return None
        if seen < self.quiet_until[state] or self.reference_totals[state] < self.window:
            return None
        statistic, threshold = self._g(state), self.thresholds[state]
        if statistic <= threshold:
            return None
        self.quiet_until[state] = seen + self.window * 4
        self.reference_rows[state] = list(window)  # the new behaviour becomes the reference
        self.reference_totals[state] = self.window
        return Alarm(state, seen, statistic, threshold)

    def _g(self, state: int) -> float:
        """G over the state's defined events, the reference smoothed by ½ per event (a few of
        them: plain floats beat numpy here)."""
        support, observed, reference = self.support[state], self.window_rows[state], self.reference_rows[state]
        scale = sum(observed[j] for j in support) / (sum(reference[j] for j in support) + 0.5 * len(support))
        statistic = 0.0
        for j in support:
            if observed[j]:
                statistic += observed[j] * math.log(observed[j] / ((reference[j] + 0.5) * scale))
        return 2.0 * statistic
