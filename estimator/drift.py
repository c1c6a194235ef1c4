"""Drift detection per state: exact two-sample tests of the row's recent visits against the visits before them.

For each state we keep its visits since its last alarm (its segment), in chunks of `check_every`.
Every `check_every` visits, a ladder of windows, the last 300, 600 and 1200 visits (`window` ·
2^k for `scales` rungs), is compared with the segment's visits before each window (its
reference), one event at a time: given how often event e occurred in both together (C_e), the
number in the window is hypergeometric under "no drift", since then every split of the pooled
visits into a window and a reference is equally likely. Its two-sided exact p-value is compared
with alpha / (scales · k) (Bonferroni over the windows and over the k events the row has seen; a
row of two events makes one comparison per window, its two counts being complementary). So the
false-alarm probability of every test, the whole ladder, is at most `alpha`, whatever the sizes
of the windows and references: nothing treats the estimated reference row as exact, as the χ²
test of one window against the reference's frequencies did (it fired 3.4 times too often, 16
times with a reference of 300–599 visits). The short window sees a large change soon; the long
ones a small persistent one (a window of 300 could tell 0.63 from 0.74 only half the time). A
window is tested once its reference is as large as itself.

The exact tails are computed only for tests whose normal approximation comes near a rejection:
|z| within `SCREEN_MARGIN` of the normal quantile of the threshold (on 20 000 random tables, no
exact p-value below a threshold of 10⁻⁵ to 0.017 came with a z that low). The screen can only
drop alarms, never add one, so the bound holds whatever it does.

After an alarm the row starts again from nothing: the window that fired is neither the new
reference (it was selected for being extreme, and would make the next test too eager) nor part of
the new evidence. The next test comes once a fresh reference and a fresh window are full.

The detector also cuts each row's history into **segments**, numbered 1, 2, … from the start, a new
one after every alarm. `evidence(counts)` turns a row's uncensored counts so far into the counts of
its current segment: it remembers the counts at the first call after each alarm. The anytime-valid
supervisor rests its decisions on them (`estimator.anytime`): within a segment the visits are
independent draws of one row, if the detector is right that nothing changed.

`state()`/`restore()` carry the segments through a checkpoint: each row's number, the counts where
its current segment starts, and the rows whose new segment has not been given its start yet. So a
restarted estimator gives the same evidence, under the same segment numbers, as one that never
stopped (without them it would start again from segment 1 and all its counts: the old plant's
visits back, at segment 1's looser budget, and each lifetime's α added to the last). The test
windows are not kept: after a restore a row's next test comes once a fresh reference and window
are full, as after an alarm: a change may be seen later than without the restart, and every
test keeps its false-alarm bound.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import gammaln, ndtri

from estimator.batch import SMALL_BATCH
from estimator.columns import Cell
from protocol.errors import InputError
from protocol.plant import Plant

if TYPE_CHECKING:
    from estimator.columns import Columns

CHECK_EVERY = 25  # visits of a state between two of its tests
SCREEN_MARGIN = 1.0  # a test whose largest |z| is this far below the threshold's normal quantile is not computed


@dataclass(frozen=True)
class Alarm:
    state: int
    event_index: int
    statistic: float  # the smallest exact p-value over the row's events
    threshold: float  # alpha / k, what it had to reach
    window: tuple[int, ...] = ()  # the window's counts per event when the alarm fired


class DriftDetector:
    """A segment moves in chunks of `check_every` visits, the spacing of the tests: a visit only joins
    its state's open chunk, and a full chunk enters every window, leaving the windows it is now too
    old for. At every test each window is exactly the last `window`·2^k visits, and `observe_many`,
    the estimator's hot path, does Python work per state and per chunk, not per event (the counts
    are plain Python sequences: a numpy element update costs more than the arithmetic it does).
    A detector lives as long as its robot, so what it keeps is held in a few objects, to give Python's
    cyclic garbage collector little to walk: the open chunks are one uint8 array (state × `check_every`,
    with each state's length beside it: in a shard, a view of the robot's slot of
    `estimator.columns.Columns`, where `estimator.lane` fills them for every robot at once), the
    closed chunks one untracked `bytearray` per state (a visit's event index and a chunk's count of an
    event are below 256), and the windows' and segments' counts one flat list each. As lists of lists
    and a deque of lists per state, a shard of 1000 robots made every full collection walk some 750
    objects per robot
    (`python -m tests.benchmarks.gc_tracks`)."""

    seen = Cell("_seen", 0)  # events observed, over every state

    def __init__(
        self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = CHECK_EVERY, scales: int = 3
    ) -> None:
        if window <= 0 or check_every <= 0 or window % check_every:
            raise InputError(f"drift window {window} must be a positive multiple of check_every {check_every}")
        if not 0.0 < alpha <= 0.05 or scales < 1:
            raise InputError(f"drift alpha must lie in (0, 0.05] and scales be at least 1, got {alpha}, {scales}")
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        self.sizes = [window << k for k in range(scales)]  # the ladder of windows, in visits
        n, m = plant.delta.shape
        if check_every > 255 or m > 256:
            raise InputError(f"drift check_every {check_every} must be at most 255, and events at most 256, got {m}")
        self.m = int(m)
        # each state's visits (event indices) since its last test, the first `open_len[state]` of its row
        self.open_events = np.zeros((n, check_every), dtype=np.uint8)
        self.open_len = np.zeros(n, dtype=np.int64)
        # per state, the counts of the longest window's chunks, oldest first: one byte per defined event each
        self.chunks = [bytearray() for _ in range(n)]
        self.windows = [0] * (n * scales * m)  # per state, per rung, per event: `_at(state, rung)`
        self.totals = [0] * (n * m)  # per state, per event: its segment's counts in closed chunks
        self.visits = [0] * n  # per state, its segment's visits in closed chunks
        self.segments = [1] * n
        self.restarted: set[int] = set()  # rows whose segment began since the last `evidence` call
        self.segment_start = np.zeros((n, m), dtype=np.int64)  # their counts where the segment began
        self.support = [tuple(np.flatnonzero(row).tolist()) for row in plant.defined]
        most = max(map(len, self.support), default=0)
        self.screens = {k: _screen(alpha / scales, k) for k in range(2, most + 1)}  # per number k of events seen
        self._seen = np.zeros(1, dtype=np.int64)  # events observed, over every state
        self.tests = 0  # tests made (a ladder at a time), over every state: the false-alarm rate's denominator

    def bind(self, columns: Columns, slot: int) -> None:
        """Keep the open chunks and the events seen in slot `slot` of `columns` (see `estimator.columns`)."""
        for name, view in (
            ("open_events", columns.open_events[slot]), ("open_len", columns.open_len[slot]),
            ("_seen", columns.seen[slot]),
        ):  # fmt: skip
            view[...] = getattr(self, name)
            setattr(self, name, view)

    def window_counts(self, state: int) -> np.ndarray:
        """The counts of the state's last `window` visits up to its latest test, per event."""
        return np.array(self._window(state, 0), dtype=float)

    def evidence(self, counts: np.ndarray) -> np.ndarray:
        """The counts of each row's current segment (n×m), from its uncensored counts so far (n×m)."""
        counts = np.asarray(counts, dtype=np.int64)
        for state in self.restarted:
            self.segment_start[state] = counts[state]
        self.restarted.clear()
        return counts - self.segment_start

    def state(self) -> dict[str, Any]:
        """The segments, as a checkpoint keeps them (see the module's docstring); a row still in segment 1
        starts at 0, so only the others' starts are listed, as [row, counts]."""
        later = [row for row, number in enumerate(self.segments) if number > 1]
        return {
            "segments": list(self.segments),
            "starts": [[row, self.segment_start[row].tolist()] for row in later],
            "pending": sorted(self.restarted),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Take the segments of `state()` back (checked by `estimator.checkpoint.check_state`)."""
        self.segments = [int(number) for number in state["segments"]]
        self.segment_start = np.zeros_like(self.segment_start)
        for row, start in state["starts"]:
            self.segment_start[row] = start
        self.restarted = {int(row) for row in state["pending"]}

    def observe(self, state: int, event: int) -> Alarm | None:
        """Take one event; return an alarm if this state's recent behaviour left its reference (the
        per-event callers' form: the pf mode's restarts; `observe_many` is the same for a batch)."""
        size = int(self.open_len[state])
        self.open_events[state, size] = event
        seen = self._seen[0] = self._seen[0] + 1
        if size + 1 < self.check_every:
            self.open_len[state] = size + 1
            return None
        self.open_len[state] = 0
        return self._close_chunk(state, self.open_events[state].tobytes(), int(seen))

    def observe_few(self, states: list[int], events: list[int]) -> list[Alarm]:
        """A few events, as lists, one by one: the same as `observe_many`, without its sort."""
        return [a for s, e in zip(states, events, strict=True) if (a := self.observe(s, e))]

    def observe_many(self, states: np.ndarray, events: np.ndarray) -> list[Alarm]:
        """Take events (int arrays) in order; the alarms they raise, in order.

        The batch is grouped by state with one stable sort, so the Python work is per state visited
        and per chunk closed, not per event; within a state, visits keep their order."""
        states, events = np.asarray(states, dtype=np.int64), np.asarray(events, dtype=np.int64)
        if states.size <= SMALL_BATCH:  # a few events: one by one costs less than the sort
            return self.observe_few(states.tolist(), events.tolist())
        order = states.argsort(kind="stable")
        sorted_states = states[order]
        changes = ((sorted_states[1:] != sorted_states[:-1]).nonzero()[0] + 1).tolist()
        bounds = [0, *changes, states.size] if states.size else []  # each state's run in the sorted batch
        grouped_events, positions = events[order].tolist(), order.tolist()
        alarms = []
        size = self.check_every
        for start, stop in itertools.pairwise(bounds):
            state = int(sorted_states[start])
            earlier = self.open_events[state, : self.open_len[state]].tobytes()  # the open chunk's visits so far
            pending = earlier + bytes(grouped_events[start:stop])
            full = len(pending) - len(pending) % size
            for end in range(size, full + 1, size):  # visit `end - 1` of `pending` closes a chunk
                position = positions[start + end - 1 - len(earlier)]
                alarm = self._close_chunk(state, pending[end - size : end], self.seen + position + 1)
                if alarm is not None:
                    alarms.append(alarm)
            rest = pending[full:]
            self.open_events[state, : len(rest)] = np.frombuffer(rest, dtype=np.uint8)
            self.open_len[state] = len(rest)
        self.seen += states.size
        alarms.sort(key=lambda alarm: alarm.event_index)
        return alarms

    def _at(self, state: int, rung: int) -> int:
        """Where the state's window of rung `rung` begins in `windows`."""
        return (state * len(self.sizes) + rung) * self.m

    def _window(self, state: int, rung: int) -> list[int]:
        at = self._at(state, rung)
        return self.windows[at : at + self.m]

    def _close_chunk(self, state: int, chunk: bytes | bytearray, seen: int) -> Alarm | None:
        """Add one chunk to the state's segment and windows, then test them (`seen`: events observed so far)."""
        support = self.support[state]
        k = len(support)
        counts = bytes(map(chunk.count, support))  # per defined event: only those can occur
        chunks = self.chunks[state]
        chunks += counts
        closed = len(chunks) // k
        totals, windows, base = self.totals, self.windows, state * self.m
        for j, c in zip(support, counts, strict=True):
            totals[base + j] += c
        for rung, size in enumerate(self.sizes):
            at = self._at(state, rung)
            for j, c in zip(support, counts, strict=True):
                windows[at + j] += c
            span = size // self.check_every
            if closed > span:  # the chunk that has just become too old for this window
                for j, c in zip(support, chunks[(closed - span - 1) * k : (closed - span) * k], strict=True):
                    windows[at + j] -= c
        if closed > self.sizes[-1] // self.check_every:
            del chunks[:k]
        self.visits[state] += self.check_every
        if self.visits[state] < 2 * self.window:
            return None
        self.tests += 1
        p_value, threshold, rung = self._test(state)
        if p_value > threshold:
            return None
        fired = tuple(self._window(state, rung))
        self._start_again(state)
        return Alarm(state, seen, p_value, threshold, fired)

    def _start_again(self, state: int) -> None:
        """A new segment: nothing kept of the old one."""
        m, at, span = self.m, self._at(state, 0), len(self.sizes) * self.m
        self.windows[at : at + span] = [0] * span
        self.totals[state * m : (state + 1) * m] = [0] * m
        self.visits[state] = 0
        self.chunks[state].clear()
        self.segments[state] += 1
        self.restarted.add(state)

    def _test(self, state: int) -> tuple[float, float, int]:
        """(the smallest two-sided exact p-value over the ladder's windows and the row's events, the
        Bonferroni threshold, the rung where it is). Plain floats for the screen, which most tests
        stop at (a row has a few events)."""
        total, support = self.totals[state * self.m : (state + 1) * self.m], self.support[state]
        seen = [j for j in support if total[j]]
        k = len(seen)
        if k < 2:
            return 1.0, 0.0, 0
        threshold, screen = self.screens[k]
        pooled = float(self.visits[state])
        best, rung = 1.0, 0
        for index, size in enumerate(self.sizes):
            drawn = float(size)
            if pooled < 2.0 * drawn:  # a window is tested once its reference is as large as itself
                break
            window = self._window(state, index)
            spread = drawn * (pooled - drawn) / (pooled - 1.0)
            shares = [(window[j], total[j] / pooled) for j in seen]
            if all(abs(w - drawn * c) < screen * math.sqrt(spread * c * (1.0 - c)) for w, c in shares):
                continue
            observed = np.array([window[j] for j in seen], dtype=float)
            successes = np.array([total[j] for j in seen], dtype=float)
            p_value = float(hypergeometric_two_sided(observed, successes, drawn, pooled).min())
            if p_value < best:
                best, rung = p_value, index
        return best, threshold, rung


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
