"""Every zenoh key expression lmid uses, built here and nowhere else.

    lmid/<robot>/events                  events, one map or an array of maps
    lmid/<robot>/events/log              queryable: replay from the durable log (?after=SEQ&limit=N)
    lmid/<robot>/events/head             the generator's latest seq, as a heartbeat
    lmid/<robot>/raw                     what the robot executed, for its event generator
    lmid/<robot>/sensors/<name>          the physics robot's sensors (odometry sonar laser camera gripper)
    lmid/<robot>/estimate/{pi_tilde,mu,status}
    lmid/<robot>/policy                  the supervisor's policy; policy/active, the robot's ack
    lmid/<robot>/diagnostics             rejected inputs and errors, counted, with reasons
    lmid/<robot>/plant                   queryable: the robot's plant model
    lmid/<robot>/alive/<agent>           liveliness tokens
    lmid/fleet/estimate/<plant>/{pi_tilde,mu,status}   pooled over robots sharing a plant

A robot id is one key chunk of letters, digits, '_' and '-', and never "fleet".
"""

from __future__ import annotations

import re

from protocol.errors import LmidError

ROOT = "lmid"
FLEET = "fleet"
ESTIMATES = ("pi_tilde", "mu", "status")
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class KeyExprError(LmidError):
    """A robot id or key that lmid cannot use."""


def check_id(robot: str) -> str:
    if not isinstance(robot, str) or not _ID.fullmatch(robot) or robot == FLEET:
        raise KeyExprError(f"invalid robot id {robot!r}: use 1-64 letters, digits, '_' or '-' (not {FLEET!r})")
    return robot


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


def sensor(robot: str, name: str) -> str:
    return robot_key(robot, "sensors", name)


def estimate(robot: str, what: str) -> str:
    if what not in ESTIMATES:
        raise KeyExprError(f"unknown estimate {what!r}; choose one of {ESTIMATES}")
    return robot_key(robot, "estimate", what)


def fleet_estimate(plant: str, what: str) -> str:
    if what not in ESTIMATES:
        raise KeyExprError(f"unknown estimate {what!r}; choose one of {ESTIMATES}")
    return "/".join((ROOT, FLEET, "estimate", check_id(plant), what))


def policy(robot: str) -> str:
    return robot_key(robot, "policy")


def policy_active(robot: str) -> str:
    return robot_key(robot, "policy", "active")


def diagnostics(robot: str) -> str:
    return robot_key(robot, "diagnostics")


def plant(robot: str) -> str:
    return robot_key(robot, "plant")


def alive(robot: str, agent: str) -> str:
    return robot_key(robot, "alive", agent)


def robot_pattern(robots: list[str] | None, *rest: str) -> list[str]:
    """Subscription keys for some robots, or for all of them (`None`) with a `*` chunk."""
    if robots is None:
        return ["/".join((ROOT, "*", *rest))]
    return [robot_key(r, *rest) for r in robots]


def robot_of(key: str) -> str:
    """The robot chunk of an lmid key."""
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
