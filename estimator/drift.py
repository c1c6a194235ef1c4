"""Drift detection per state: a windowed likelihood-ratio (G) test against the long-run row.

For each state we keep the counts of its last `window` visits and the counts of everything before
them. Once both are large enough, G = 2 Σ o log(o / e) compares the window with the rate the
reference predicts; under "no drift" G is about χ² with (events seen − 1) degrees of freedom. An
alarm fires when G exceeds the χ² quantile for false-alarm probability `alpha` per test; the
window becomes the state's reference, and the state stays quiet for four windows' worth of events,
so one change gives one alarm, not a stream.
"""

from __future__ import annotations

import itertools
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
    estimator's hot path, does Python work per state and per chunk, not per event (the counts are
    plain Python lists: a numpy element update costs more than the arithmetic it does)."""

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
        """Take one event; return an alarm if this state's recent behaviour left its reference (the
        per-event callers' form: the pf mode's restarts; `observe_many` is the same for a batch)."""
        chunk = self.open_chunks[state]
        chunk.append(event)
        self.seen += 1
        if len(chunk) < self.check_every:
            return None
        self.open_chunks[state] = []
        return self._close_chunk(state, chunk, self.seen)

    def observe_many(self, states: np.ndarray, events: np.ndarray) -> list[Alarm]:
        """Take events (int arrays) in order; the alarms they raise, in order.

        The batch is grouped by state with one stable sort, so the Python work is per state visited
        and per chunk closed, not per event; within a state, visits keep their order."""
        states, events = np.asarray(states, dtype=np.int64), np.asarray(events, dtype=np.int64)
        order = states.argsort(kind="stable")
        sorted_states = states[order]
        changes = ((sorted_states[1:] != sorted_states[:-1]).nonzero()[0] + 1).tolist()
        bounds = [0, *changes, states.size] if states.size else []  # each state's run in the sorted batch
        grouped_events, positions = events[order].tolist(), order.tolist()
        alarms = []
        size = self.check_every
        for start, stop in itertools.pairwise(bounds):
            state = int(sorted_states[start])
            earlier = self.open_chunks[state]  # visits of the open chunk, from earlier batches
            pending = earlier + grouped_events[start:stop]
            full = len(pending) - len(pending) % size
            for end in range(size, full + 1, size):  # visit `end - 1` of `pending` closes a chunk
                position = positions[start + end - 1 - len(earlier)]
                alarm = self._close_chunk(state, pending[end - size : end], self.seen + position + 1)
                if alarm is not None:
                    alarms.append(alarm)
            self.open_chunks[state] = pending[full:]
        self.seen += states.size
        alarms.sort(key=lambda alarm: alarm.event_index)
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
