"""When to try again what failed: a write to a full or failing disk, retried with a back-off.

`Retry` is a pure policy on the clock it is given (`now`): after the first failure of an outage the
next attempt is due `first_s` later, after each further failure in a row twice as long, at most
`most_s`; a success ends the outage and says how long it lasted. The event generator keeps one per
robot log it cannot write (`agents.processes.eventgen`), the estimator one for its checkpoint
(`agents.processes.estimator`).
"""

from __future__ import annotations

import math


class Retry:
    """One thing that may fail and be tried again: whether it is failing, since when, and when next."""

    def __init__(self, first_s: float, most_s: float) -> None:
        if not (0.0 < first_s <= most_s < math.inf):
            raise ValueError(f"a retry needs 0 < first_s <= most_s < inf, got {first_s!r} and {most_s!r}")
        self.first_s = first_s
        self.most_s = most_s
        self.since: float | None = None  # when the outage began (None: not failing)
        self.failures = 0  # failures in a row
        self.wait_s = 0.0  # the back-off after the last failure
        self.next_at = -math.inf  # when the next attempt is due

    @property
    def failing(self) -> bool:
        return self.since is not None

    def failed(self, now: float) -> bool:
        """One more failure at `now`; the next attempt is due after the back-off. Whether it began an outage."""
        began = self.since is None
        if began:
            self.since, self.failures, self.wait_s = now, 0, 0.0
        self.failures += 1
        self.wait_s = self.first_s if began else min(self.wait_s * 2.0, self.most_s)
        self.next_at = now + self.wait_s
        return began

    def succeeded(self, now: float) -> float | None:
        """A success at `now`: the outage (if there was one) is over. Returns how long it lasted, or None."""
        if self.since is None:
            return None
        lasted = max(0.0, now - self.since)
        self.since, self.failures, self.wait_s, self.next_at = None, 0, 0.0, -math.inf
        return lasted

    def due(self, now: float) -> bool:
        """Whether to try now: always when not failing, else once the back-off has passed."""
        return now >= self.next_at

    def next_s(self, now: float) -> float | None:
        """Seconds until the next attempt is due (0: now), or None when nothing failed."""
        return None if self.since is None else max(0.0, self.next_at - now)

    def failing_s(self, now: float) -> float:
        """For how long it has been failing (0 when it is not)."""
        return 0.0 if self.since is None else max(0.0, now - self.since)
