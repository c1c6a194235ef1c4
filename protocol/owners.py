"""Which event-generator process serves each robot, and so whose batch may carry its events.

A generator process `<gen>` declares, beside each robot's `lmid/<robot>/alive/eventgen`, the token
`lmid/<robot>/alive/eventgen/<gen>`. A liveliness get on `keys.generator_tokens(...)` finds both, and
`Owners.learn` keeps what they say: the robot's generator process, or None for a generator that names
none (one from before batches, which publishes on the robot's own keys). Under a fleet's access table
only the generator the fleet file pairs with a robot may declare its token, so the token says what
the fleet file says.

`Owners.sort` splits a batch of generator `<gen>` into the entries to count (robots whose token names
`<gen>`), the entries refused (`wrong_generator`: another generator's robot, or one whose generator
names no process), and the robots whose token should be looked up: those not known yet, and, at most
every `recheck_s` per robot, those refused (a robot may have moved to a new generator process). Pure:
the caller asks the liveliness and passes `now`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from protocol import keys
from protocol.errors import InputError, Reason, Rejected
from protocol.keys import KeyExprError

RECHECK_S = 1.0
MAX_OWNERS = 20_000  # robots remembered; past it the longest known are forgotten (and looked up again)
_UNKNOWN = object()


@dataclass
class Sorted:
    """A batch's entries: those to count, those refused (robot, why), and robots to look up."""

    counted: list[tuple[str, bytes]] = field(default_factory=list)
    refused: list[tuple[str, Rejected]] = field(default_factory=list)
    unknown: list[str] = field(default_factory=list)
    look_up: list[str] = field(default_factory=list)


def named(tokens: Iterable[str]) -> dict[str, set[str | None]]:
    """Per robot, the generator processes its tokens name (None for a bare `alive/eventgen`)."""
    found: dict[str, set[str | None]] = {}
    for token in tokens:
        try:
            robot, gen = keys.generator_of_token(token)
        except KeyExprError:
            continue
        found.setdefault(robot, set()).add(gen)
    return found


def process_of(gens: set[str | None]) -> str | None:
    """The one generator process named, or None: none named, or two claiming one robot (neither is believed)."""
    processes = gens - {None}
    return next(iter(processes)) if len(processes) == 1 else None


class Owners:
    """Each robot's generator process, as its tokens said at the last look-up."""

    def __init__(self, recheck_s: float = RECHECK_S, max_owners: int = MAX_OWNERS) -> None:
        if recheck_s <= 0 or max_owners < 1:
            raise InputError("owners: recheck_s and max_owners must be positive")
        self.recheck_s = recheck_s
        self.max_owners = max_owners
        self.of: dict[str, str | None] = {}
        self.asked_at: dict[str, float] = {}

    def learn(self, tokens: Iterable[str], robots: Iterable[str]) -> None:
        """What a look-up about `robots` found (token keys). A robot with no token at all keeps what was
        known (its generator may be restarting)."""
        found = named(tokens)
        for robot in robots:
            gens = found.get(robot)
            if gens is None:
                continue
            self.of.pop(robot, None)  # re-inserted last: the longest known are forgotten first
            self.of[robot] = process_of(gens)
            while len(self.of) > self.max_owners:
                del self.of[next(iter(self.of))]

    def asking(self, robots: Iterable[str], now: float) -> None:
        """`robots` are being looked up now."""
        for robot in robots:
            self.asked_at.pop(robot, None)
            self.asked_at[robot] = now
            while len(self.asked_at) > self.max_owners:
                del self.asked_at[next(iter(self.asked_at))]

    def sort(self, gen: str, entries: Iterable[tuple[str, bytes]], now: float) -> Sorted:
        out = Sorted()
        for robot, payload in entries:
            owner = self.of.get(robot, _UNKNOWN)
            if owner == gen:
                out.counted.append((robot, payload))
                continue
            if owner is _UNKNOWN:
                out.unknown.append(robot)
            else:
                said = f"its token names {owner!r}" if owner else "its generator names no process"
                out.refused.append((robot, Rejected(Reason.WRONG_GENERATOR, f"in the batch of {gen!r}; {said}")))
            if now - self.asked_at.get(robot, -1e18) >= self.recheck_s:
                out.look_up.append(robot)
        self.asking(out.look_up, now)
        return out
