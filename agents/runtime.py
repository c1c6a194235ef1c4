"""What every agent process shares: zenoh configuration, the session, signals and the main loop.

Agents are zenoh **clients** of a router (`--connect`, default tcp/127.0.0.1:7447), or take a
zenoh JSON5 file (`--config`) for TLS and credentials. Multicast scouting is always off, and a
client waits for a router that is not up yet, retrying every 250–500 ms, so start order does not
matter and a restarted router is rejoined within about half a second.

An agent is an object with `handle(sample, now)`, `tick(now) -> seconds until next tick` and
`close(now)`; `run_loop` drives it until SIGINT/SIGTERM or `--duration-s`.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import zenoh

from agents.bus import Bus, Sample, ZenohBus
from protocol import keys, messages

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
PARENT_ENV = "LMID_PARENT_PID"
DRAIN_BEFORE_TICK = 512


@dataclass(frozen=True)
class ZenohSettings:
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    config_file: Path | None = None


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--config", type=Path, metavar="FILE", help="a zenoh JSON5 config file (TLS, credentials)")


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(tuple(args.connect or (DEFAULT_ENDPOINT,)), args.config)


def parse_ids(text: str) -> tuple[str, ...]:
    """`r1,r2` as robot ids (each checked when its config is built)."""
    return tuple(r for r in text.split(",") if r)


def parse_selection(text: str) -> tuple[str, ...] | None:
    """`r1,r2`, or `*` for every robot (None)."""
    return None if text.strip() == "*" else parse_ids(text)


def run_agent(args: argparse.Namespace, duration_s: float | None, make: Callable[[Bus], Agent], ready: str) -> int:
    """The body of every agent's `main`: open the bus, build the agent on it, run it until stopped.

    `kill -USR1 <pid>` prints every thread's stack to the agent's stderr, to see where one is stuck.
    """
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = StopFlag().install()
    with open_bus(zenoh_settings(args)) as bus:
        agent = make(bus)
        print(ready, flush=True)
        run_loop(bus, agent, stop, duration_s)
    return 0


def _base_config(config_file: Path | None) -> zenoh.Config:
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def client_config(settings: ZenohSettings) -> zenoh.Config:
    config = _base_config(settings.config_file)
    config.insert_json5("mode", '"client"')
    if not settings.config_file or settings.connect != (DEFAULT_ENDPOINT,):
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("connect/timeout_ms", "-1")
    config.insert_json5("connect/retry", '{"period_init_ms": 250, "period_max_ms": 500}')
    config.insert_json5("listen/endpoints", "[]")
    return config


def router_config(listen: list[str], config_file: Path | None) -> zenoh.Config:
    config = _base_config(config_file)
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(listen))
    return config


@contextmanager
def open_bus(settings: ZenohSettings) -> Iterator[ZenohBus]:
    with zenoh.open(client_config(settings)) as session:
        bus = ZenohBus(session)
        try:
            yield bus
        finally:
            bus.close()


class StopFlag:
    """Set by SIGINT or SIGTERM, or when the parent named in $LMID_PARENT_PID is gone (no orphans)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        parent = os.environ.get(PARENT_ENV)
        self.parent = int(parent) if parent and parent.isdigit() else None

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.event.set())
        return self

    def is_set(self) -> bool:
        if self.parent is not None and os.getppid() != self.parent:
            self.event.set()
        return self.event.is_set()

    def wait(self, timeout_s: float | None) -> None:
        """Sleep until set or `timeout_s` passes, noticing a vanished parent within 0.2 s."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.is_set() and (deadline is None or time.monotonic() < deadline):
            self.event.wait(0.2 if deadline is None else min(0.2, max(0.0, deadline - time.monotonic())))


class Agent(Protocol):
    def handle(self, sample: Sample, now: float) -> None: ...
    def tick(self, now: float) -> float: ...
    def close(self, now: float) -> None: ...


def run_loop(
    bus: Bus, agent: Agent, stop: StopFlag, duration_s: float | None = None, clock: Callable[[], float] = time.time
) -> None:
    """Hand samples to the agent; tick it whenever its inbox is drained or a tick is due."""
    deadline = clock() + duration_s if duration_s else None
    try:
        wait = agent.tick(clock())
        while not stop.is_set() and (deadline is None or clock() < deadline):
            sample = bus.poll(min(wait, 0.1))
            if sample is not None:
                now = clock()
                agent.handle(sample, now)
                for sample in bus.drain(DRAIN_BEFORE_TICK):
                    agent.handle(sample, now)
            wait = agent.tick(clock())
    finally:
        agent.close(clock())


@dataclass
class Diagnostics:
    """Rejected inputs and alarms per robot, counted by reason, published on `lmid/<robot>/diagnostics`."""

    bus: Bus
    agent: str
    counts: dict[str, dict[str, int]] = field(default_factory=dict)

    def report(self, robot: str, reason: str, detail: str, now: float) -> None:
        robot = robot if _valid(robot) else "unknown"
        per_robot = self.counts.setdefault(robot, {})
        per_robot[reason] = per_robot.get(reason, 0) + 1
        payload = messages.encode(
            "diagnostics",
            {
                "robot": robot,
                "agent": self.agent,
                "t": now,
                "counts": dict(per_robot),
                "reason": reason,
                "detail": detail[:500],
            },
        )
        self.bus.publish(keys.diagnostics(robot), payload, latest=True)

    @property
    def total(self) -> int:
        return sum(sum(c.values()) for c in self.counts.values())


def _valid(robot: str) -> bool:
    try:
        keys.check_id(robot)
    except keys.KeyExprError:
        return False
    return True
