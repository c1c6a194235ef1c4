"""Drift detection per state: an exact two-sample test of the last `window` visits against the visits before them.

For each state we keep the counts of its last `window` visits (the window) and of every visit before
them since the row's last alarm (the reference). Every `check_every` visits the two are compared, one
event at a time: given how often event e occurred in both together (C_e), the number in the window
is hypergeometric under "no drift", since then every split of the pooled visits into a window and a
reference is equally likely. Its two-sided exact p-value is compared with `alpha / k` (Bonferroni
over the k events the row has seen; a row of two events has one comparison, its two counts being
complementary). So the false-alarm probability of every test is at most `alpha`, whatever the sizes
of the window and the reference: nothing treats the estimated reference row as exact, as the χ² test
of the window against the reference's frequencies did (it fired 3.4 times too often, 16 times with a
reference of 300–599 visits). The exact tails are computed only for tests whose normal approximation
comes near a rejection: |z| within `SCREEN_MARGIN` of the normal quantile of the threshold (on 20 000
random tables, no exact p-value below 10⁻² came with a z that low). The screen can only drop alarms,
never add one, so the bound holds whatever it does.

After an alarm the row starts again from nothing: the window that fired is neither the new
reference (it was selected for being extreme, and would make the next test too eager) nor part of
the new evidence. The next test comes once a fresh reference and a fresh window are full.

The detector also cuts each row's history into **segments**, numbered 1, 2, … from the start, a new
one after every alarm. `evidence(counts)` turns a row's uncensored counts so far into the counts of
its current segment: it remembers the counts at the first call after each alarm. The anytime-valid
supervisor rests its decisions on them (`estimator.anytime`): within a segment the visits are
independent draws of one row, if the detector is right that nothing changed. The segments are not
in a checkpoint: a restarted estimator starts again from segment 1 and all its counts.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln, ndtri

from protocol.errors import InputError
from protocol.plant import Plant

SCREEN_MARGIN = 1.0  # a test whose largest |z| is this far below the threshold's normal quantile is not computed


@dataclass(frozen=True)
class Alarm:
    state: int
    event_index: int
    statistic: float  # the smallest exact p-value over the row's events
    threshold: float  # alpha / k, what it had to reach
    window: tuple[int, ...] = ()  # the window's counts per event when the alarm fired


class DriftDetector:
    """The window moves in chunks of `check_every` visits, the spacing of the tests: a visit only
    joins its state's open chunk, and a full chunk enters the window, pushing the oldest one into
    the reference. At every test this is exactly the last `window` visits, and `observe_many`, the
    estimator's hot path, does Python work per state and per chunk, not per event (the counts are
    plain Python lists: a numpy element update costs more than the arithmetic it does)."""

    def __init__(self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = 25) -> None:
        if window <= 0 or check_every <= 0 or window % check_every:
            raise InputError(f"drift window {window} must be a positive multiple of check_every {check_every}")
        if not 0.0 < alpha <= 1e-2:
            raise InputError(f"drift alpha must lie in (0, 0.01], got {alpha}")
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        n, m = plant.delta.shape
        self.open_chunks: list[list[int]] = [[] for _ in range(n)]  # each state's visits since its last test
        self.chunks = [deque[list[int]]() for _ in range(n)]  # per-event counts of the window's chunks
        self.window_rows = [[0] * m for _ in range(n)]
        self.reference_rows = [[0] * m for _ in range(n)]
        self.reference_totals = [0] * n
        self.segments = [1] * n
        self.restarted: set[int] = set()  # rows whose segment began since the last `evidence` call
        self.segment_start = np.zeros((n, m), dtype=np.int64)  # their counts where the segment began
        self.support = [np.flatnonzero(row).tolist() for row in plant.defined]
        most = max(map(len, self.support), default=0)
        self.screens = {k: _screen(alpha, k) for k in range(2, most + 1)}  # per number k of events seen
        self.seen = 0
        self.tests = 0  # tests made, over every state: the false-alarm rate's denominator

    def window_counts(self, state: int) -> np.ndarray:
        """The counts of the state's last `window` visits up to its latest test, per event."""
        return np.array(self.window_rows[state], dtype=float)

    def evidence(self, counts: np.ndarray) -> np.ndarray:
        """The counts of each row's current segment (n×m), from its uncensored counts so far (n×m)."""
        counts = np.asarray(counts, dtype=np.int64)
        for state in self.restarted:
            self.segment_start[state] = counts[state]
        self.restarted.clear()
        return counts - self.segment_start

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
        if len(chunks) * self.check_every < self.window or self.reference_totals[state] < self.window:
            return None
        self.tests += 1
        p_value, threshold = self._test(state)
        if p_value > threshold:
            return None
        fired = tuple(window)
        self.window_rows[state] = [0] * self.plant.n_events  # start again from nothing
        self.reference_rows[state] = [0] * self.plant.n_events
        self.reference_totals[state] = 0
        chunks.clear()
        self.segments[state] += 1
        self.restarted.add(state)
        return Alarm(state, seen, p_value, threshold, fired)

    def _test(self, state: int) -> tuple[float, float]:
        """(the smallest two-sided exact p-value over the row's events, the Bonferroni threshold); plain
        floats for the screen, which most tests stop at (a row has a few events)."""
        window, reference = self.window_rows[state], self.reference_rows[state]
        pairs = [(window[j], window[j] + reference[j]) for j in self.support[state] if window[j] + reference[j]]
        k = len(pairs)
        if k < 2:
            return 1.0, 0.0
        threshold, screen = self.screens[k]
        drawn, total = float(self.window), float(self.window + self.reference_totals[state])
        spread = drawn * (total - drawn) / (total - 1.0)
        if all(
            abs(w - drawn * c / total) < screen * math.sqrt(spread * c / total * (1.0 - c / total)) for w, c in pairs
        ):
            return 1.0, threshold
        observed, successes = (np.array(column, dtype=float) for column in zip(*pairs, strict=True))
        return float(hypergeometric_two_sided(observed, successes, drawn, total).min()), threshold


def _screen(alpha: float, k: int) -> tuple[float, float]:
    """(the per-event threshold for a row that has seen k events, the |z| below which no test is computed).
    A row of two events makes one comparison: their counts are complementary."""
    threshold = alpha if k == 2 else alpha / k
    return threshold, float(ndtri(1.0 - threshold / 2.0)) - SCREEN_MARGIN


def hypergeometric_two_sided(observed: np.ndarray, successes: np.ndarray, drawn: float, total: float) -> np.ndarray:
    """Per entry, the two-sided exact p-value 2·min(P(X ≤ x), P(X ≥ x)) (capped at 1) of X ~
    Hypergeometric(total, successes, drawn): x successes among `drawn` taken from `total` of which
    `successes` are. Summed from log-pmfs on every feasible x, all entries at once."""
    x = np.arange(int(drawn) + 1, dtype=float)[None, :]
    n = successes[:, None]
    feasible = (x <= n) & (drawn - x <= total - n)
    log_pmf = (
        gammaln(n + 1)
        - gammaln(x + 1)
        - gammaln(np.maximum(n - x, 0) + 1)
        + gammaln(total - n + 1)
        - gammaln(np.maximum(drawn - x, 0) + 1)
        - gammaln(np.maximum(total - n - drawn + x, 0) + 1)
        - (gammaln(total + 1) - gammaln(drawn + 1) - gammaln(total - drawn + 1))
    )
    pmf = np.where(feasible, np.exp(log_pmf), 0.0)
    below = np.where(x <= observed[:, None], pmf, 0.0).sum(axis=1)
    above = np.where(x >= observed[:, None], pmf, 0.0).sum(axis=1)
    return np.minimum(1.0, 2.0 * np.minimum(below, above))
