"""When each part of a robot's estimate goes out.

A shard publishes one batch per tick (`protocol.batches`) carrying μ of every robot with news: it
is cheap (`estimator.batch`) and it is what the latency target waits on. Two `NewsCadence`s pick,
among the robots with news, those whose batch entry also carries the supervisor's rule input (at
most every DECIDE_INTERVAL_S per robot, so every robot's decision input reaches the supervisor at
least once a second however many robots the shard holds) and those whose own `estimate/mu` goes out
on its per-robot key (`robot_mu_interval_s`: every tick for a few robots, at most ROBOT_MU_PER_S
messages a second over the shard: a message per robot costs a put, a router hop and a delivery,
which the batch pays once for all).

`TickPace` spaces the ticks' work (at the publish interval, 5 ms by default).

`Spacing` is the rate limit of each of these per-robot channels: one send per interval on average,
and never two less than half an interval apart (the generic cell rate algorithm, with a tolerance of
half an interval). A plain "at most every interval" holds back an event that comes a little early on
a steady stream (at 100 events/s with a 5 ms interval, one 4 ms after the last μ), and its μ then
waits out the interval.

The rest of an estimate, Π̃ and the status
(stopping rules, intervals), costs a millisecond or more per robot, so at 10 events/s × 1000 robots
it cannot follow every μ. `RestCadence` decides whose rest goes out:
- a robot's rest goes out at most every `interval_s` (its first one at once), 0.1 s by default, as
  often as the status went out before;
- at most `per_s` rests per second over the whole shard, with bursts of `burst`: a token bucket
  on the caller's clock (1000 robots at 50 per second: each robot's Π̃ every 20 s);
- at most a `share` of the time, 10 % by default: the caller says what each batch of rests cost
  (`spent`, its CPU seconds), and rests wait while that budget is overdrawn, so the CPU the rests
  take is bounded however many robots the shard holds and however costly its plant makes a rest
  (a status takes about 4 ms for the Pioneer on a loaded machine: 50 a second would be a fifth of
  a core); and no more at once than the credit pays for at their recent cost, at most 10 ms
  however long the shard was quiet, since a tick's rests hold back the next tick's μ (the
  event → μ target is 50 ms);
- robots wait in the order their rest went stale, so every one gets its turn (round robin).
Nothing is lost by waiting: a rest, when it goes out, carries the counts of the robot's latest μ.
"""

from __future__ import annotations

import heapq
import math

REST_INTERVAL_S = 0.1  # the status's old interval: a small shard publishes as often as before
REST_PER_S = 50.0
REST_BURST = 20
REST_SHARE = 0.1  # of the time, at most, spent on rests
REST_CREDIT_S = 0.01  # the most CPU time rests may spend in one burst: a burst holds back the μ behind it
REST_POLL_S = 0.05  # how soon to look again while rests wait for their turn
DECIDE_INTERVAL_S = 0.5  # a robot's rule input rides in the batch at most this often (twice per target second)
DECIDE_MOST = 1000  # robots whose rule input one tick carries, at most (about 0.4 KB each)
ROBOT_MU_PER_S = 500.0  # per-robot μ messages a shard publishes a second, at most, beside its batches


class TickPace:
    """When a shard does a tick's work. Its runtime ticks it whenever its inbox is drained, and with a
    thousand robots that is on almost every message (each robot's head, twice a second, wakes it):
    the work is per tick, not per robot (see `estimator.lane`), so doing it on every wake-up would pay
    it thousands of times a second for nothing. Events are worth a tick at once (the event → μ
    latency waits on it); anything else (heads, timers, replies) waits for the first call
    `interval_s` after the last work (the shard's publish interval: no robot's estimate goes out
    more often anyway), or for the time `wake_at` names, if sooner: a robot's news that its publish
    interval held back is due then, and waiting a whole interval past it would put its μ that much
    late, and, at a steady rate, each next μ as late again (its interval then counts from a late
    publication)."""

    def __init__(self, interval_s: float) -> None:
        if not interval_s >= 0.0:
            raise ValueError(f"a tick interval must be at least 0 s, got {interval_s!r}")
        self.interval_s = interval_s
        self.last = -math.inf
        self.wake = math.inf

    def wake_at(self, t: float) -> None:
        """Work is due at `t` (seconds on the same clock), events or not."""
        self.wake = min(self.wake, t)

    def wait_s(self, now: float, events: bool) -> float:
        """0 if the work is to be done now (and it is taken to be done now), else the seconds until it
        is due; `events`: events are waiting to be counted."""
        due = min(self.last + self.interval_s, self.wake)
        if events or now >= due or now < self.last:  # a clock stepped back: work now, not an interval later
            self.last, self.wake = now, math.inf
            return 0.0
        return due - now


def robot_mu_interval_s(robots: int, floor_s: float) -> float:
    """How often each of `robots` gets its own μ message: at most ROBOT_MU_PER_S over the shard, and
    never more often than `floor_s` (the shard's publish interval). 5 ms for a few robots, 0.2 s at
    100 and 2 s at 1000."""
    return max(floor_s, robots / ROBOT_MU_PER_S)


class Spacing:
    """Per robot, when its next send may go. A send at `now` moves it to half an interval past the later
    of `now` and half an interval after the time it was allowed: over any long run sends are one per
    interval on average, no two are less than half an interval apart, and a robot that was quiet may
    send again half an interval after its last send rather than a whole one."""

    def __init__(self) -> None:
        self.allowed: dict[str, float] = {}

    def at(self, robot: str) -> float:
        """The time from which `robot` may send (-inf before its first)."""
        return self.allowed.get(robot, -math.inf)

    def sent(self, robot: str, now: float, interval_s: float) -> None:
        half = interval_s / 2
        self.allowed[robot] = max(self.at(robot) + half, now) + half


class NewsCadence:
    """Robots with news for one channel, each sent as `Spacing` allows (its first at once): news a robot
    gets while it waits goes out with it, none is dropped. The waiting robots are a heap by when each
    may send, so a tick costs a few operations per robot it sends, not one per robot waiting."""

    def __init__(self) -> None:
        self.heap: list[tuple[float, str]] = []  # (when it may send, robot) of each robot with news not sent
        self.waiting: set[str] = set()
        self.spacing = Spacing()

    def news(self, robots: list[str]) -> None:
        for robot in robots:
            if robot not in self.waiting:
                self.waiting.add(robot)
                heapq.heappush(self.heap, (self.spacing.at(robot), robot))

    def due(self, now: float, interval_s: float, most: int | None = None) -> list[str]:
        """The waiting robots whose turn it is (at most `most`, the longest allowed first), taken from the
        queue; each next one `interval_s` after (see `Spacing`)."""
        out: list[str] = []
        heap = self.heap
        while heap and heap[0][0] <= now and (most is None or len(out) < most):
            robot = heapq.heappop(heap)[1]
            self.waiting.discard(robot)
            self.spacing.sent(robot, now, interval_s)
            out.append(robot)
        return out

    def next_due_s(self, now: float) -> float | None:
        """Seconds until `due` gives a robot that waits now; None when none waits."""
        return max(0.0, self.heap[0][0] - now) if self.heap else None

    def take_all(self) -> list[str]:
        """Every waiting robot, whatever the interval (on exit: nothing is left unsent)."""
        out = [robot for _, robot in sorted(self.heap)]
        self.heap, self.waiting = [], set()
        return out


class RestCadence:
    """Which robots' Π̃ and status are due, given when each went out and the shard's budget."""

    def __init__(
        self,
        interval_s: float = REST_INTERVAL_S,
        per_s: float = REST_PER_S,
        burst: int = REST_BURST,
        share: float = REST_SHARE,
    ) -> None:
        self.interval_s = interval_s
        self.per_s = per_s
        self.burst = burst
        self.share = share
        self.credit_s = REST_CREDIT_S  # CPU seconds rests may still spend; negative: overdrawn
        self.cost_s = 0.0  # what one rest has cost lately (CPU seconds, a moving average)
        self.given = 0  # rests of the latest `due`, whose cost `spent` is told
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
            elapsed = max(0.0, now - self.refilled_at)
            self.tokens = min(float(self.burst), self.tokens + elapsed * self.per_s)
            self.credit_s = min(REST_CREDIT_S, self.credit_s + elapsed * self.share)
        self.refilled_at = now
        out: list[str] = []
        self.given = 0
        if self.credit_s <= 0.0:
            return out
        # no more than the credit pays for at the recent cost: a burst of rests would hold back μ
        room = min(self.tokens, max(1.0, self.credit_s / self.cost_s) if self.cost_s > 0 else self.tokens)
        for robot in self.waiting:
            if room < len(out) + 1:
                break
            if (skip is None or robot not in skip) and now - self.sent_at.get(robot, -1e18) >= self.interval_s:
                out.append(robot)
        self.tokens -= len(out)
        self.given = len(out)
        for robot in out:
            del self.waiting[robot]
            self.sent_at[robot] = now
        return out

    def spent(self, cpu_s: float) -> None:
        """The rests that the latest `due` gave out cost `cpu_s` seconds of CPU."""
        self.credit_s -= cpu_s
        if self.given:
            each = cpu_s / self.given
            self.cost_s = each if self.cost_s == 0.0 else 0.8 * self.cost_s + 0.2 * each

    def take_all(self) -> list[str]:
        """Every waiting robot, whatever the budget (on exit: nothing is left unpublished)."""
        out, self.waiting = list(self.waiting), {}
        return out

    def next_due_s(self) -> float | None:
        """Seconds until `due` may give more; None when nothing waits."""
        return REST_POLL_S if self.waiting else None
