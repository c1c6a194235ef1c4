"""Which of a robot's estimates are news to the supervisor, whatever the other hosts' clocks say.

An estimate's seq is its estimator's clock in milliseconds (one more than the last if that is not
larger), so seqs rise across an estimator's restarts without a file. The supervisor takes an
estimate whose seq is above the newest it took for that robot, and leaves the others: a history
reply after a live estimate, a Π̃ after the batch that carried the same seq.

It used to refuse a seq more than 60 s ahead of its own clock, against a forged seq far ahead
(every real estimate after it would look old). But two hosts' clocks may differ by minutes, and
then every estimate of the host ahead was refused. Nothing here compares a seq with this host's
clock. Instead, when only seqs at or below the newest taken have come for STALE_S seconds (of
this supervisor's clock) while none above it came, the source is taken to have moved back (its
clock stepped back, it restarted on a host whose clock is behind, or the newest was a forgery)
and its newest seq since then is taken. A forged seq far ahead so holds a robot's estimates back
for STALE_S, not for the 60 s of before; a real estimator sends a robot's rule input at least
every 0.5 s, so a live source is never mistaken for a moved one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

STALE_S = 5.0


@dataclass
class _Robot:
    newest: int  # the newest seq taken
    lower_since: float | None = None  # when the run of seqs not above `newest` began (None: no run)
    lower_newest: int = 0  # the newest seq of that run


@dataclass
class Freshness:
    """Per robot, the newest estimate seq taken; `is_news` says whether an estimate is to be taken."""

    stale_s: float = STALE_S
    robots: dict[str, _Robot] = field(default_factory=dict)

    def is_news(self, robot: str, seq: int, now: float) -> bool:
        """Whether the estimate of `robot` with `seq`, arriving at `now` (seconds), is to be taken (and
        if so, it is the newest from now on)."""
        held = self.robots.get(robot)
        if held is None or seq > held.newest:
            self.robots[robot] = _Robot(seq)
            return True
        if held.lower_since is None or now < held.lower_since:  # a run begins (or this clock stepped back)
            held.lower_since, held.lower_newest = now, seq
            return False
        held.lower_newest = max(held.lower_newest, seq)
        if now - held.lower_since >= self.stale_s and seq == held.lower_newest:
            self.robots[robot] = _Robot(seq)  # the source moved back: follow it from its newest
            return True
        return False

    def __contains__(self, robot: str) -> bool:
        return robot in self.robots

    def __len__(self) -> int:
        return len(self.robots)
