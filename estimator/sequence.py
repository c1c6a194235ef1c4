"""One robot's place in its event sequence: each seq counted exactly once, in order, whatever comes.

Seqs rise by one per robot from 1, and the durable log on the robot's side holds every one of them.
`Sequence.take(columns)` gives back the events to count now, in seq order:
- a seq at or below the last counted one is a repeat (replays overlap by design) and is dropped;
- a seq further ahead is held back until the seqs before it arrive (the agent fetches them from the
  log). The hold is bounded twice, so no flood can freeze counting: seqs more than `max_ahead`
  beyond the next one are refused outright ("seq_too_far"), and of the at most `max_held` events
  held, the farthest ahead are dropped first when more come (the log still has them, and the next
  in-order event never needs a place to wait);
- events from the log itself (`trusted`) replace held ones of the same seq: the log is the truth.
A declared gap (`declare`: seqs the log cannot give, lost before they were logged) is known-missing:
it is neither waited for nor counted, except for the events of it that were already counted or held
before it was known, which did happen and stay counted. Every gap is kept with how many of its seqs
were counted, so that counted events = last seq − known-missing, always (checkpoints are checked
against that).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.columns import Cell
from protocol.event_columns import EventColumns

MAX_HELD = 100_000
MAX_AHEAD = 1_000_000
_GAP = -1  # the state column of a held gap marker; its event column holds the gap's last seq


@dataclass
class DeclaredGap:
    first: int
    last: int
    reason: str
    counted: int  # seqs of the gap that were counted anyway (they arrived before the gap was known)

    @property
    def missing(self) -> int:
        return self.last - self.first + 1 - self.counted


@dataclass
class Taken:
    """What one `take` or `declare` made of its input."""

    counted: EventColumns
    repeats: int = 0
    too_far: int = 0
    dropped: int = 0  # held events pushed out by nearer ones (the log still has them)
    gaps: list[DeclaredGap] = field(default_factory=list)


class Sequence:
    last_seq = Cell("_pos", 0)  # every seq up to here is counted or known-missing
    head_seq = Cell("_pos", 1)  # the highest seq known to exist (from the generator's heads and the log)

    def __init__(self, max_held: int = MAX_HELD, max_ahead: int = MAX_AHEAD) -> None:
        self.max_held = max_held
        self.max_ahead = max_ahead
        self._pos = np.zeros(2, dtype=np.int64)  # last_seq, head_seq: a private row, or a view of a slot
        self.announced = 0  # the seq the latest head said (heads can be forged: the highest is not the latest)
        self.held: dict[int, tuple[int, int, int]] = {}  # seq → (state, event, policy), or a gap marker
        self.gaps: list[DeclaredGap] = []
        self.pending_gaps: dict[int, str] = {}  # first seq → reason, of gaps held in line
        self._farthest = 0  # the highest seq held (kept, so a full hold costs no max() per event)
        self.missing = 0

    def bind(self, pos: np.ndarray) -> None:
        """Keep last_seq and head_seq in `pos` (a view of a slot of `estimator.columns.Columns`)."""
        pos[...] = self._pos
        self._pos = pos

    @property
    def behind(self) -> bool:
        """Whether seqs are known to exist that are not counted yet."""
        return self.last_seq < self.head_seq or bool(self.held)

    @property
    def claimed(self) -> bool:
        """Whether the latest head says more than was counted: the generator stands by its log."""
        return self.announced > self.last_seq

    def note_head(self, seq: int) -> None:
        self.announced = seq
        self.head_seq = max(self.head_seq, min(seq, self.last_seq + self.max_ahead))

    def forget_head(self) -> int:
        """The log gave nothing past `last_seq` for a while, nothing is held, and the latest head
        does not say more (`estimator.catchup` decides): the head that said more is not believed (a
        forged one, or one from a log that lost it). Back to what was counted; the next head that
        says more raises it again. Returns the head forgotten."""
        forgotten, self.head_seq = self.head_seq, self.last_seq
        return forgotten

    def take(self, columns: EventColumns, trusted: bool = False) -> Taken:
        """The events of `columns` (valid events of this robot) to count now, in seq order."""
        seq = columns.seq
        if not columns.size:
            return Taken(columns)
        if not self.held and columns.size == 1 and int(seq[0]) == self.last_seq + 1:  # the commonest case
            self.last_seq += 1
            self.head_seq = max(self.head_seq, self.last_seq)
            return Taken(columns)
        if not self.held and seq[0] == self.last_seq + 1 and (seq[1:] - seq[:-1] == 1).all():  # the common case
            self.last_seq = int(seq[-1])
            self.head_seq = max(self.head_seq, self.last_seq)
            return Taken(columns)
        taken = Taken(EventColumns.of_rows([]))
        for row in zip(*(c.tolist() for c in columns), strict=True):
            self._hold(row[0], row[1:], trusted, taken)
        taken.counted = self._drain(taken)
        self.head_seq = max(self.head_seq, self.last_seq)
        return taken

    def declare(self, first: int, last: int, reason: str) -> Taken:
        """Seqs `first`..`last` are lost for good; what of them and after them to count now."""
        taken = Taken(EventColumns.of_rows([]))
        if any(g.first == first and g.last == last for g in self.gaps):
            return taken  # told again (a replay overlaps): nothing new
        if first > self.last_seq + 1:  # not reached yet: it waits in line like an event
            if first - self.last_seq <= self.max_ahead:
                self.held[first] = (_GAP, last, 0)
                self.pending_gaps[first] = reason
            return taken
        self.head_seq = max(self.head_seq, last)
        counted_before = max(0, min(self.last_seq, last) - first + 1)
        rows = self._open_gap(first, last, reason, counted_before, taken)
        taken.counted = EventColumns.joined([EventColumns.of_rows(rows), self._drain(taken)])
        return taken

    # -- inside ----------------------------------------------------------------------------------
    def _hold(self, seq: int, rest: tuple[int, ...], trusted: bool, taken: Taken) -> None:
        if seq <= self.last_seq or (seq in self.held and not trusted):
            taken.repeats += 1
            return
        if seq - self.last_seq > self.max_ahead:
            taken.too_far += 1
            return
        if trusted:
            self.head_seq = max(self.head_seq, seq)
        if seq not in self.held and len(self.held) >= self.max_held:
            if seq > self._farthest:
                taken.dropped += 1
                return
            ordered = sorted(self.held)
            for far in ordered[-max(1, self.max_held // 8) :]:  # make room in one go, not per event
                if self.held[far][0] != _GAP:
                    del self.held[far]
                    taken.dropped += 1
            self._farthest = max(self.held, default=0)
        self.held[seq] = (rest[0], rest[1], rest[2])
        self._farthest = max(self._farthest, seq)

    def _drain(self, taken: Taken) -> EventColumns:
        """Count what is held in line after the last counted seq."""
        rows: list[tuple[int, int, int, int]] = []
        held = self.held
        while self.last_seq + 1 in held:
            seq = self.last_seq + 1
            state, event, policy = held.pop(seq)
            if state == _GAP:
                reason = self.pending_gaps.pop(seq, "")
                rows += self._open_gap(seq, event, reason, 0, taken)
                continue
            self.last_seq = seq
            rows.append((seq, state, event, policy))
        return EventColumns.of_rows(rows)

    def _open_gap(self, first: int, last: int, reason: str, counted: int, taken: Taken) -> list:
        """Skip a declared gap starting at or before the next seq: held events inside it are counted."""
        rows = []
        inside = sorted(s for s in self.held if max(first, self.last_seq + 1) <= s <= last)
        for seq in inside:
            held = self.held.pop(seq)
            if held[0] == _GAP:  # a gap declared inside this one: this one covers it
                self.pending_gaps.pop(seq, None)
                continue
            rows.append((seq, *held))
            counted += 1
        gap = DeclaredGap(first, last, reason, counted)
        self.gaps.append(gap)
        self.missing += gap.missing
        self.last_seq = max(self.last_seq, last)
        taken.gaps.append(gap)
        return rows

    # -- checkpoints -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "last_seq": self.last_seq,
            "head_seq": self.head_seq,
            "gaps": [[g.first, g.last, g.reason, g.counted] for g in self.gaps],
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.last_seq = int(state["last_seq"])
        self.head_seq = int(state["head_seq"])
        self.gaps = [DeclaredGap(int(f), int(la), str(r), int(c)) for f, la, r, c in state["gaps"]]
        self.missing = sum(g.missing for g in self.gaps)
