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

A robot id is one key chunk of letters, digits, '_' and '-', and never "fleet" or "shard". What an
estimate is about is a `Target`: a `Robot` or a `Fleet`. They are different types, so a robot named
like its plant can never stand for the fleet estimate of that plant, nor the other way round. A
shard's batch is about a `Shard`, the identity that publishes it, so an access table can let
exactly that shard say it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import LmidError, Reason, Rejected

ROOT = "lmid"
FLEET = "fleet"
SHARD = "shard"
RESERVED = (FLEET, SHARD)  # key chunks no robot may be called
ESTIMATES = ("pi_tilde", "mu", "status")
AGENTS = ("robot", "eventgen", "estimator", "supervisor", "pool")
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


class KeyExprError(LmidError):
    """A robot id or key that lmid cannot use."""


def check_id(robot: str) -> str:
    if not isinstance(robot, str) or not _ID.fullmatch(robot) or robot in RESERVED:
        raise KeyExprError(
            f"invalid robot id {robot!r}: use 1-64 letters, digits, '_' or '-' (not {FLEET!r} or {SHARD!r})"
        )
    return robot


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


def robot_pattern(robots: list[str] | tuple[str, ...] | None, *rest: str) -> list[str]:
    """Subscription keys for some robots, or for all of them (`None`) with a `*` chunk."""
    if robots is None:
        return ["/".join((ROOT, "*", *rest))]
    return [robot_key(r, *rest) for r in robots]


@dataclass(frozen=True, slots=True)
class Route:
    """What a key is about: its target and its kind (the chunks after the target, e.g. "events/head")."""

    target: Target | Shard
    kind: str

    @property
    def robot(self) -> str:
        """The robot id; a `Rejected` for fleet and shard keys, which no robot owns."""
        if isinstance(self.target, Robot):
            return self.target.id
        raise Rejected(Reason.BAD_KEY, f"a fleet or shard key has no robot ({self.kind})")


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
