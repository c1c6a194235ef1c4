"""Catching up with a robot's log: when to ask for a page, when to give up on a head, when to say so.

A robot is *behind* while seqs are known to exist that are not counted (`Sequence.behind`): its
event generator's head is ahead of the count, or events are held back behind a hole. The agent then
asks the robot's durable log for pages (`events/log?after=SEQ;limit=N`), one page in flight per
robot. `CatchUp` decides, from `now` and what came back, and does no I/O (the agent asks, and
publishes what it is told to):
- `page(robot, after, now)`: the page to ask for now, or None (one in flight, backing off, or
  PAGES_IN_FLIGHT robots asked already). A page that brought nothing is asked again after
  RETRY_S, doubling up to RETRY_MAX_S; one whose answer never came, after ASK_TIMEOUT_S.
- A page that got no reply at all within its get's timeout is asked again half as large, down to
  PAGE_MIN_EVENTS, and grows back by doubling with each page that brings something. On a loaded
  machine a log's answer of PAGE_EVENTS events can take longer than the timeout to build and
  carry; asked again as large, it is built and carried again in vain, and the robots behind it in
  the same generator wait on that too. A smaller page gets through.
- `answered(...)`: what a page's answer means: caught up, ask the next page at once, ask again
  later, or drop the head.
- A head is never given up while the generator stands by it. It is dropped (`Verdict.DROP_HEAD`)
  only when the log does not bear it out (pages brought nothing for DOUBT_S, nothing is held) and
  the generator's own latest head claims no more than was counted: a head forged on an open router,
  or one from a log that lost it. A partition, a slow log or a lost reply never drops it: the pages
  go on every RETRY_MAX_S until the log answers. Each drop is counted (`dropped`), for the status.
- `sweep(now, still_behind)`: every robot behind for more than STALL_S while its generator was heard
  from within ALIVE_S (a head, a page with replies, its liveliness token) is `Stalled`, said again
  every TELL_EVERY_S while it lasts; a robot behind that long whose generator was not heard from is
  `AskAlive`: the agent asks its liveliness token, and `alive` takes the answer.
- `behind_s(robot, now)`: for how long the robot has been behind (0 in step), for its status.

Only robots that are behind have a record, so the cost follows the robots catching up, not the shard.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

PAGE_EVENTS = 20_000  # events asked for at once; the log answers in chunks of 2000
PAGE_MIN_EVENTS = 2_000  # a page that got no reply at all is halved, down to one chunk of the log's answer
RETRY_S = 0.5  # after a page that brought nothing; doubling up to RETRY_MAX_S
RETRY_MAX_S = 5.0
PAGE_TIMEOUT_S = 5.0  # the get of a page gives up after this long (its replies so far are counted)
ASK_TIMEOUT_S = 8.0  # a page whose answer has not come by then is asked again
PAGES_IN_FLIGHT = 64  # robots whose log is being asked at once
DOUBT_S = 10.0  # pages brought nothing this long: a head the generator does not stand by is dropped
STALL_S = 10.0  # behind this long while the generator answers: `Stalled`
ALIVE_S = 5.0  # the generator was heard from this recently: it answers (heads come every 0.5 s)
TELL_EVERY_S = 10.0  # a stall that lasts is said again this often
SWEEP_S = 1.0  # how often `sweep` looks at the robots behind


class Verdict(Enum):
    CAUGHT_UP = "caught_up"  # in step: nothing more to ask
    NEXT = "next"  # the page brought something: the next one at once
    LATER = "later"  # the page brought nothing: again after the back-off
    DROP_HEAD = "drop_head"  # the head is not borne out by the log nor claimed by the generator


@dataclass(frozen=True, slots=True)
class Page:
    robot: str
    after: int
    limit: int


@dataclass(frozen=True, slots=True)
class Stalled:
    """A robot behind for `behind_s` while its generator answered `heard_s` ago."""

    robot: str
    behind_s: float
    heard_s: float


@dataclass(frozen=True, slots=True)
class AskAlive:
    """Ask whether the robot's event generator is alive (its liveliness token)."""

    robot: str


@dataclass(slots=True)
class _Behind:
    since: float  # behind since (the first page asked)
    limit: int = PAGE_EVENTS  # events the next page asks for
    retry_at: float = 0.0
    backoff: float = 0.0  # 0: no page has come back empty since the last that brought something
    fruitless_since: float | None = None  # the first empty page since the last that brought something
    heard_at: float = float("-inf")  # the generator last answered
    told_at: float = float("-inf")
    asked_alive_at: float = float("-inf")


class CatchUp:
    def __init__(self) -> None:
        self.behind: dict[str, _Behind] = {}
        self.asking: dict[str, float] = {}  # robot → when its page in flight was asked
        self.dropped: dict[str, int] = {}  # robot → heads dropped
        self.next_sweep = 0.0

    def page(self, robot: str, after: int, now: float) -> Page | None:
        """The page of `robot`'s log to ask for now (after seq `after`), or None: not now."""
        record = self.behind.get(robot)
        if record is None:
            record = self.behind[robot] = _Behind(since=now)
        asked = self.asking.get(robot)
        if asked is not None and now - asked < ASK_TIMEOUT_S:
            return None  # one page in flight per robot; one whose answer never came is asked again
        if now < record.retry_at or (asked is None and len(self.asking) >= PAGES_IN_FLIGHT):
            return None
        self.asking[robot] = now
        return Page(robot, after, record.limit)

    def answered(
        self, robot: str, now: float, *, replies: int, brought: int, behind: bool, held: bool, claimed: bool
    ) -> Verdict:
        """A page came back with `replies` replies that let `brought` seqs be counted or skipped.
        `behind`, `held`: the robot's sequence after it; `claimed`: the generator's latest head says
        more than was counted."""
        self.asking.pop(robot, None)
        record = self.behind.get(robot)
        if record is None:
            record = self.behind[robot] = _Behind(since=now)
        if replies:
            record.heard_at = now
        else:
            record.limit = max(PAGE_MIN_EVENTS, record.limit // 2)
        if not behind:
            del self.behind[robot]
            return Verdict.CAUGHT_UP
        if brought:
            record.backoff, record.fruitless_since = 0.0, None
            record.limit = min(PAGE_EVENTS, record.limit * 2)
            return Verdict.NEXT
        if record.fruitless_since is None:
            record.fruitless_since = now
        if now - record.fruitless_since >= DOUBT_S and not held and not claimed:
            del self.behind[robot]
            self.dropped[robot] = self.dropped.get(robot, 0) + 1
            return Verdict.DROP_HEAD
        record.backoff = min(max(record.backoff * 2, RETRY_S), RETRY_MAX_S)
        record.retry_at = now + record.backoff
        return Verdict.LATER

    def heard(self, robot: str, now: float) -> None:
        """The robot's generator answered (a head came): it is alive."""
        record = self.behind.get(robot)
        if record is not None:
            record.heard_at = max(record.heard_at, now)

    def alive(self, robot: str, alive: bool, now: float) -> None:
        """The answer to `AskAlive`."""
        if alive:
            self.heard(robot, now)

    def sweep(self, now: float, still_behind: Callable[[str], bool]) -> list[Stalled | AskAlive]:
        """Forget robots back in step; the stalls to say and the generators to ask about, at most
        every SWEEP_S."""
        if now < self.next_sweep:
            return []
        self.next_sweep = now + SWEEP_S
        effects: list[Stalled | AskAlive] = []
        for robot in [r for r, at in self.asking.items() if now - at >= ASK_TIMEOUT_S]:
            del self.asking[robot]  # its answer never came: the room goes to another robot
        for robot in [r for r in self.behind if r not in self.asking and not still_behind(r)]:
            del self.behind[robot]
        for robot, record in self.behind.items():
            if now - record.since <= STALL_S:
                continue
            if now - record.heard_at <= ALIVE_S:
                if now - record.told_at >= TELL_EVERY_S:
                    record.told_at = now
                    effects.append(Stalled(robot, now - record.since, now - record.heard_at))
            elif now - record.asked_alive_at >= ALIVE_S:
                record.asked_alive_at = now
                effects.append(AskAlive(robot))
        return effects

    def behind_s(self, robot: str, now: float) -> float:
        record = self.behind.get(robot)
        return 0.0 if record is None else max(0.0, now - record.since)
