"""When the costly part of a robot's estimate goes out: Π̃ and the status, on a budget.

A shard publishes μ for every robot with news at every tick: it is cheap (`estimator.batch`) and it
is what the supervisor and the latency target wait on. The rest of an estimate, Π̃ and the status
(stopping rules, intervals), costs a millisecond or more per robot, so at 10 events/s × 1000 robots
it cannot follow every μ. `RestCadence` decides whose rest goes out:
- a robot's rest goes out at most every `interval_s` (its first one at once), 0.1 s by default, as
  often as the status went out before;
- at most `per_s` rests per second over the whole shard, with bursts of `burst`: a token bucket
  on the caller's clock, so the CPU the rests take is bounded however many robots the shard holds
  (1000 robots at 50 per second: each robot's Π̃ every 20 s);
- robots wait in the order their rest went stale, so every one gets its turn (round robin).
Nothing is lost by waiting: a rest, when it goes out, carries the counts of the robot's latest μ.
"""

from __future__ import annotations

REST_INTERVAL_S = 0.1  # the status's old interval: a small shard publishes as often as before
REST_PER_S = 50.0
REST_BURST = 20
REST_POLL_S = 0.05  # how soon to look again while rests wait for their turn


class RestCadence:
    """Which robots' Π̃ and status are due, given when each went out and the shard's budget."""

    def __init__(self, interval_s: float = REST_INTERVAL_S, per_s: float = REST_PER_S, burst: int = REST_BURST) -> None:
        self.interval_s = interval_s
        self.per_s = per_s
        self.burst = burst
        self.waiting: dict[str, None] = {}  # robots whose latest rest is not out yet, stalest first
        self.sent_at: dict[str, float] = {}
        self.tokens = float(burst)
        self.refilled_at: float | None = None

    def stale(self, robot: str) -> None:
        """`robot` has a μ whose rest is not out; its place in the queue is kept if it had one."""
        self.waiting.setdefault(robot, None)

    def due(self, now: float, skip: dict[str, None] | set[str] | None = None) -> list[str]:
        """The waiting robots whose rest goes out now (not those in `skip`), taken from the queue."""
        if self.refilled_at is not None:
            self.tokens = min(float(self.burst), self.tokens + (now - self.refilled_at) * self.per_s)
        self.refilled_at = now
        out: list[str] = []
        for robot in self.waiting:
            if self.tokens < len(out) + 1:
                break
            if (skip is None or robot not in skip) and now - self.sent_at.get(robot, -1e18) >= self.interval_s:
                out.append(robot)
        self.tokens -= len(out)
        for robot in out:
            del self.waiting[robot]
            self.sent_at[robot] = now
        return out

    def take_all(self) -> list[str]:
        """Every waiting robot, whatever the budget (on exit: nothing is left unpublished)."""
        out, self.waiting = list(self.waiting), {}
        return out

    def next_due_s(self) -> float | None:
        """Seconds until `due` may give more; None when nothing waits."""
        return REST_POLL_S if self.waiting else None
