"""Raw reports from a robot to its event generator, with nothing lost to an outage of either side.

A robot never waits for its generator: it executes, and every executed event becomes a raw report
numbered `rseq` = 1, 2, 3, ... within the robot process's `epoch` (its durable start counter). The
robot keeps each report in its `Outbox` until the generator's receipt (`raw/ack`: logged up to
rseq) covers it, and sends again what is still unacknowledged once the generator has been silent
for `resend_after_s`: the oldest `batch`, and the next batch as soon as the receipt covers that one,
so a backlog drains as fast as the generator logs it. So a generator that was down, or a router
that was, gets everything when it comes back, as long as it fits in the outbox (`capacity`
reports: at 200 events/s, the default holds 5 minutes). When the outbox is full its oldest reports
are dropped, and every report carries `floor`, the oldest rseq still held: the generator then knows
the reports below the floor are gone and declares them a gap instead of waiting for them. The robot
says where its outbox stands (`status`, on `raw/outbox`), so an operator sees a backlog drain.

The generator's side is `RawOrder`: it puts one robot's reports back in rseq order, drops what it
logged already (resends overlap), holds a bounded number that came early, and says how many were
lost below a floor.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from protocol.errors import InputError

CAPACITY = 60_000
RESEND_AFTER_S = 1.0
RESEND_BATCH = 2_000
MAX_EARLY = 10_000


class Outbox:
    """The robot's unacknowledged raw reports, oldest first."""

    def __init__(
        self, epoch: int, capacity: int = CAPACITY, resend_after_s: float = RESEND_AFTER_S, batch: int = RESEND_BATCH
    ) -> None:
        if capacity < 1 or resend_after_s <= 0 or batch < 1:
            raise InputError("outbox capacity, resend delay and batch must be positive")
        self.epoch = epoch
        self.capacity = capacity
        self.resend_after_s = resend_after_s
        self.batch = batch
        self.reports: deque[dict[str, Any]] = deque()
        self.next_rseq = 1
        self.acked = 0
        self.dropped = 0
        self.resent = 0
        self._heard_at: float | None = None  # when the generator last moved the ack, or a send began
        self._resent_to = 0  # the last rseq of the batch sent again last, until the receipt covers it

    @property
    def floor(self) -> int:
        """The oldest rseq still held (the next one when empty)."""
        return self.reports[0]["rseq"] if self.reports else self.next_rseq

    def add(self, report: dict[str, Any], now: float) -> dict[str, Any]:
        """Number a new report and keep it; the report as it goes on the wire."""
        if len(self.reports) >= self.capacity:
            self.reports.popleft()
            self.dropped += 1
        numbered = {**report, "epoch": self.epoch, "rseq": self.next_rseq}
        self.next_rseq += 1
        self.reports.append(numbered)
        if self._heard_at is None:
            self._heard_at = now
        return {**numbered, "floor": self.floor}

    def ack(self, epoch: int, rseq: int, now: float) -> None:
        """The generator logged every report up to `rseq` of `epoch`."""
        if epoch != self.epoch or rseq <= self.acked:
            return
        self.acked = min(rseq, self.next_rseq - 1)
        while self.reports and self.reports[0]["rseq"] <= self.acked:
            self.reports.popleft()
        self._heard_at = now if self.reports else None
        if self._resent_to and self.acked >= self._resent_to and self.reports:
            self._heard_at = now - self.resend_after_s  # the last batch is logged: the next one at once

    def due(self, now: float) -> list[dict[str, Any]]:
        """Reports to send again now: the oldest `batch` unacknowledged ones, once the generator has
        been silent for `resend_after_s` (then the clock restarts, so resends come at that pace)."""
        if not self.reports or self._heard_at is None or now - self._heard_at < self.resend_after_s:
            return []
        self._heard_at = now
        floor = self.floor
        out = [{**r, "floor": floor} for r in itertools.islice(self.reports, self.batch)]
        self._resent_to = out[-1]["rseq"]
        self.resent += len(out)
        return out

    def status(self) -> dict[str, int]:
        """What the robot says about its outbox (on `raw/outbox`): executed, unacknowledged, dropped."""
        return {
            "epoch": self.epoch,
            "executed": self.next_rseq - 1,
            "unacknowledged": len(self.reports),
            "dropped": self.dropped,
        }


@dataclass
class Ordered:
    """What `RawOrder.take` made of some reports: those to log now, in order, each with the number of
    reports lost (dropped from the robot's outbox) right before it."""

    reports: list[tuple[int, Any]] = field(default_factory=list)  # (reports lost right before, report)
    duplicates: int = 0


@dataclass
class _Epoch:
    logged: int  # the last rseq taken (or known lost)
    early: dict[int, Any] = field(default_factory=dict)  # reports that came before an earlier one
    lost: int = 0  # reports known lost since the last one taken


class RawOrder:
    """One robot's raw reports, put back in rseq order, per epoch, on the generator's side.

    Each epoch (a start of the robot process) is ordered on its own, and the last `max_epochs` are
    remembered. An epoch met for the first time starts at its report's floor: what came before it is
    unknown, not lost, so nothing is declared (a forged report with a made-up epoch thus costs one
    entry, and freezes nothing)."""

    def __init__(self, epoch: int = -1, logged: int = 0, max_early: int = MAX_EARLY, max_epochs: int = 16) -> None:
        self.max_early = max_early
        self.max_epochs = max_epochs
        self.epochs: dict[int, _Epoch] = {} if epoch < 0 else {epoch: _Epoch(logged)}
        self.epoch = epoch  # the epoch of the last report taken

    @property
    def logged(self) -> int:
        """The last rseq taken of the latest epoch (what the receipt says)."""
        return self.epochs[self.epoch].logged if self.epoch in self.epochs else 0

    @property
    def lost(self) -> int:
        return self.epochs[self.epoch].lost if self.epoch in self.epochs else 0

    def take(self, reports: list[Any]) -> Ordered:
        """Reports (with `.epoch`, `.rseq`, `.floor`) as they arrived → those to log, in order."""
        out = Ordered()
        for report in reports:
            state = self.epochs.pop(report.epoch, None)
            if state is None:
                state = _Epoch(report.floor - 1)
                while len(self.epochs) >= self.max_epochs:  # forget the least recently heard
                    del self.epochs[next(iter(self.epochs))]
            self.epochs[report.epoch] = state  # most recently heard last
            if report.rseq <= state.logged or report.rseq in state.early:
                out.duplicates += 1
                continue
            self.epoch = report.epoch
            state.early[report.rseq] = report
            while state.logged + 1 < report.floor:  # below the floor: what we lack the robot no longer has
                self._advance(state, out)
            while state.logged + 1 in state.early:
                self._advance(state, out)
            if len(state.early) > self.max_early:  # keep the ones nearest in line; the rest come again
                for rseq in sorted(state.early)[self.max_early :]:
                    del state.early[rseq]
        return out

    @staticmethod
    def _advance(state: _Epoch, out: Ordered) -> None:
        state.logged += 1
        report = state.early.pop(state.logged, None)
        if report is None:
            state.lost += 1
        else:
            out.reports.append((state.lost, report))
            state.lost = 0
