"""Every zenoh key expression lmid uses, built here and parsed here, nowhere else.

    lmid/<robot>/events                  events, one map or an array of maps
    lmid/<robot>/events/log              queryable: replay from the durable log (?after=SEQ;limit=N)
    lmid/<robot>/events/head             the generator's latest seq, as a heartbeat
    lmid/<robot>/raw                     what the robot executed, for its event generator
    lmid/<robot>/raw/ack                 the generator's receipt: raw reports logged up to here
    lmid/<robot>/raw/outbox              the robot's outbox: executed, unacknowledged, dropped
    lmid/<robot>/sensors/<name>          the physics robot's sensors (odometry sonar laser camera gripper)
    lmid/<robot>/estimate/{pi_tilde,mu,status}
    lmid/<robot>/policy                  the supervisor's policy; policy/active, the robot's ack
    lmid/<robot>/diagnostics/<agent>     rejected inputs and alarms, counted by reason, per agent
    lmid/<robot>/plant                   queryable: the robot's plant model
    lmid/<robot>/alive/<agent>           liveliness tokens
    lmid/fleet/estimate/<plant>/{pi_tilde,mu,status}   pooled over robots sharing a plant
    lmid/shard/<shard>/estimate/batch    one message per tick of an estimator shard: μ of every robot
                                         with news, and the supervisor's rule input (`protocol.batches`)

    lmid/<robot>/alive/eventgen/<gen>    beside alive/eventgen: which generator process serves the robot

One message per tick for all the robots of one process, keyed by the generator process `<gen>` it
concerns (`--name` of `lmid eventgen`; by default its first robot's id):

    lmid/eventgen/<gen>/events           the generator's new events of all its robots, every 10 ms
    lmid/eventgen/<gen>/raw/ack          its receipts for all its robots
    lmid/eventgen/<gen>/raw              the raw reports of its robots, from the robot process hosting them

The events and receipts are said by generator <gen> itself; the raw batch by the robot process that
hosts <gen>'s robots, which learns <gen> from the robots' `alive/eventgen/<gen>` tokens, so that no
generator has to discover its robot processes. Under a fleet's access table exactly one process may
put each of these keys, and the estimator counts an entry of <gen>'s batch only for a robot whose
token names <gen> (`protocol.owners`).

A robot id is one key chunk of letters, digits, '_' and '-', and never "fleet", "shard" or "eventgen". What
an estimate is about is a `Target`: a `Robot` or a `Fleet`. They are different types, so a robot named
like its plant can never stand for the fleet estimate of that plant, nor the other way round. A shard's
batch is about a `Shard`, a generator's batches about a `Generator`: the identity that publishes them,
so that an access table can let exactly that process say them.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

from protocol.errors import LmidError, Reason, Rejected

ROOT = "lmid"
FLEET = "fleet"
SHARD = "shard"
GENERATORS = "eventgen"  # the chunk after lmid/ of the generator processes' batch keys
RESERVED = (FLEET, SHARD, GENERATORS)  # key chunks no robot may be called
ESTIMATES = ("pi_tilde", "mu", "status")
AGENTS = ("robot", "eventgen", "estimator", "supervisor", "pool")
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


class KeyExprError(LmidError):
    """A robot id or key that lmid cannot use."""


def check_id(robot: str) -> str:
    if not isinstance(robot, str) or not is_id(robot):
        raise KeyExprError(
            f"invalid robot id {robot!r}: use 1-64 letters, digits, '_' or '-' (not {', '.join(map(repr, RESERVED))})"
        )
    return robot


@functools.lru_cache(maxsize=16_384)  # a batch names the same robots tick after tick
def is_id(robot: str) -> bool:
    """Whether `robot` is a valid robot id (`check_id` without the error)."""
    return _ID.fullmatch(robot) is not None and robot not in RESERVED


def check_name(name: str) -> str:
    """A plant name as a key chunk (the same alphabet as robot ids; "fleet" is allowed here)."""
    if not isinstance(name, str) or not _ID.fullmatch(name):
        raise KeyExprError(f"invalid name {name!r} for a key chunk: use 1-64 letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True, slots=True)
class Robot:
    """Estimates of one robot."""

    id: str

    def __post_init__(self) -> None:
        check_id(self.id)

    @property
    def label(self) -> str:
        """What the `robot` field of its messages says."""
        return self.id


@dataclass(frozen=True, slots=True)
class Fleet:
    """Estimates pooled over every robot of one plant."""

    plant: str

    def __post_init__(self) -> None:
        check_name(self.plant)

    @property
    def label(self) -> str:
        return FLEET


Target = Robot | Fleet


@dataclass(frozen=True, slots=True)
class Shard:
    """An estimator shard, as the publisher of its batches (a fleet file's estimator name)."""

    name: str

    def __post_init__(self) -> None:
        check_name(self.name)


@dataclass(frozen=True, slots=True)
class Generator:
    """An event-generator process, whose batch keys carry all its robots at once."""

    id: str

    def __post_init__(self) -> None:
        check_name(self.id)


def robot_key(robot: str, *rest: str) -> str:
    return "/".join((ROOT, check_id(robot), *rest))


def events(robot: str) -> str:
    return robot_key(robot, "events")


def event_log(robot: str) -> str:
    return robot_key(robot, "events", "log")


def event_head(robot: str) -> str:
    return robot_key(robot, "events", "head")


def raw(robot: str) -> str:
    return robot_key(robot, "raw")


def raw_ack(robot: str) -> str:
    return robot_key(robot, "raw", "ack")


def raw_outbox(robot: str) -> str:
    return robot_key(robot, "raw", "outbox")


def sensor(robot: str, name: str) -> str:
    return robot_key(robot, "sensors", name)


def _estimate_kind(what: str) -> str:
    if what not in ESTIMATES:
        raise KeyExprError(f"unknown estimate {what!r}; choose one of {ESTIMATES}")
    return what


def estimate(target: Target | str, what: str) -> str:
    """The key of one estimate of a robot (an id or a `Robot`) or of a `Fleet`."""
    if isinstance(target, Fleet):
        return "/".join((ROOT, FLEET, "estimate", target.plant, _estimate_kind(what)))
    robot = target.id if isinstance(target, Robot) else target
    return robot_key(robot, "estimate", _estimate_kind(what))


def fleet_estimate(plant: str, what: str) -> str:
    return estimate(Fleet(plant), what)


def shard_batch(shard: str) -> str:
    """The key of a shard's batch of estimates, one message per tick (named after the shard)."""
    return "/".join((ROOT, SHARD, check_name(shard), "estimate", "batch"))


def shard_pattern(shards: list[str] | tuple[str, ...] | None) -> list[str]:
    """Subscription keys for the batches of some shards, or of all of them (`None`)."""
    if shards is None:
        return ["/".join((ROOT, SHARD, "*", "estimate", "batch"))]
    return [shard_batch(s) for s in shards]


def policy(robot: str) -> str:
    return robot_key(robot, "policy")


def policy_active(robot: str) -> str:
    return robot_key(robot, "policy", "active")


def diagnostics(robot: str, agent: str) -> str:
    if agent not in AGENTS:
        raise KeyExprError(f"unknown agent {agent!r}; choose one of {AGENTS}")
    return robot_key(robot, "diagnostics", agent)


def plant(robot: str) -> str:
    return robot_key(robot, "plant")


def alive(robot: str, agent: str) -> str:
    return robot_key(robot, "alive", agent)


def alive_generator(robot: str | None, gen: str) -> str:
    """The token that says generator process `gen` serves `robot` (`None`: any robot's, to ask about)."""
    return "/".join((ROOT, "*" if robot is None else check_id(robot), "alive", GENERATORS, check_name(gen)))


def generator_tokens(robot: str | None) -> str:
    """Both generator tokens of a robot (or of every robot: `None`), old `alive/eventgen` and new."""
    return "/".join((ROOT, "*" if robot is None else check_id(robot), "alive", "eventgen", "**"))


def generator_of_token(key: str) -> tuple[str, str | None]:
    """(robot, generator process) of a generator token; None for the bare `alive/eventgen` of a generator
    that names no process (one from before batches)."""
    parts = key.split("/")
    if len(parts) not in (4, 5) or parts[0] != ROOT or parts[2:4] != ["alive", "eventgen"]:
        raise KeyExprError(f"{key[:200]!r} is not a generator token")
    return check_id(parts[1]), check_name(parts[4]) if len(parts) == 5 else None


def generator_key(gen: str | None, *rest: str) -> str:
    """A key of generator process `gen` (`None`: of every generator, to subscribe to)."""
    return "/".join((ROOT, GENERATORS, "*" if gen is None else check_name(gen), *rest))


def generator_events(gen: str | None) -> str:
    return generator_key(gen, "events")


def generator_raw(gen: str) -> str:
    return generator_key(gen, "raw")


def generator_acks(gen: str) -> str:
    return generator_key(gen, "raw", "ack")


BATCH_KINDS = ("events", "raw", "raw/ack")  # the kinds of a generator key


def robot_pattern(robots: list[str] | tuple[str, ...] | None, *rest: str) -> list[str]:
    """Subscription keys for some robots, or for all of them (`None`) with a `*` chunk."""
    if robots is None:
        return ["/".join((ROOT, "*", *rest))]
    return [robot_key(r, *rest) for r in robots]


@dataclass(frozen=True, slots=True)
class Route:
    """What a key is about: its target and its kind (the chunks after the target, e.g. "events/head")."""

    target: Target | Shard | Generator
    kind: str

    @property
    def robot(self) -> str:
        """The robot id; a `Rejected` for fleet and generator keys, which no robot owns."""
        if isinstance(self.target, Robot):
            return self.target.id
        raise Rejected(Reason.BAD_KEY, f"a {type(self.target).__name__.lower()} key has no robot ({self.kind})")


def route(key: str) -> Route:
    """Parse an lmid key; a key lmid does not use is `Rejected` with reason "bad_key"."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} is not an lmid key")
    try:
        if parts[1] == FLEET:
            if len(parts) != 5 or parts[2] != "estimate" or parts[4] not in ESTIMATES:
                raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} is not a fleet estimate key")
            return Route(Fleet(parts[3]), f"estimate/{parts[4]}")
        if parts[1] == SHARD:
            if len(parts) != 5 or parts[3:] != ["estimate", "batch"]:
                raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} is not a shard batch key")
            return Route(Shard(parts[2]), "estimate/batch")
        if parts[1] == GENERATORS:
            kind = "/".join(parts[3:])
            if kind not in BATCH_KINDS:
                raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} is not a generator batch key")
            return Route(Generator(parts[2]), kind)
        return Route(Robot(parts[1]), "/".join(parts[2:]))
    except KeyExprError as exc:
        raise Rejected(Reason.BAD_KEY, str(exc)) from None


def robot_of(key: str) -> str:
    """The robot chunk of an lmid key, unchecked (for naming where a key came from)."""
    parts = key.split("/")
    if len(parts) < 2 or parts[0] != ROOT:
        raise KeyExprError(f"{key!r} is not an lmid key")
    return parts[1]


def matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for `*` (one chunk) and `**` (any chunks), as a pure function."""
    return _match(pattern.split("/"), key.split("/"))


def _match(pattern: list[str], key: list[str]) -> bool:
    if not pattern:
        return not key
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == key[0] or (head == "*" and not key[0].startswith("@"))) and _match(rest, key[1:])
