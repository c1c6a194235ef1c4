"""What every agent process shares: zenoh configuration, the session, signals and the main loop.

Agents are zenoh **clients** of a router (`--connect`, default tcp/127.0.0.1:7447), or take a
zenoh JSON5 file (`--config`) for TLS and credentials. Multicast scouting is always off.

Connecting waits for a router for at most `--connect-timeout-s` (default 10 s), retrying every
250–500 ms, then fails in one line (exit code 2). The session is opened on a thread of its own, so
SIGINT and SIGTERM stop a process at once even while it connects. Once connected, a client rejoins
a restarted router by itself within about half a second.

A process started by `lmid up` (or `lmid launch`) knows its parent's pid ($LMID_PARENT_PID): the
kernel sends it SIGTERM when that parent dies, however it dies (PR_SET_PDEATHSIG), so no agent
outlives the command that started it.

An agent is an object with `handle(sample, now)`, `tick(now) -> seconds until next tick` and
`close(now)`; `run_loop` drives it until SIGINT/SIGTERM or `--duration-s`.
"""

from __future__ import annotations

import argparse
import ctypes
import faulthandler
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import zenoh

from agents.common.bus import Bus, Sample, ZenohBus
from protocol import keys, messages
from protocol.diagnostics import OVERFLOW as OVERFLOW_ROBOT
from protocol.diagnostics import DiagnosticCounter
from protocol.errors import InputError, LmidError, Rejected
from protocol.plant import Plant
from protocol.plant_io import plant_to_mapping

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
PARENT_ENV = "LMID_PARENT_PID"
DRAIN_BEFORE_TICK = 512
CONNECT_TIMEOUT_S = 10.0
PR_SET_PDEATHSIG = 1


class NoRouter(LmidError):
    """No zenoh router answered in time, or the session could not be opened."""


class Interrupted(LmidError):
    """SIGINT or SIGTERM arrived before the process was ready."""


@dataclass(frozen=True)
class ZenohSettings:
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    config_file: Path | None = None
    connect_timeout_s: float = CONNECT_TIMEOUT_S

    def __post_init__(self) -> None:
        if not 0.0 <= self.connect_timeout_s <= 86_400:
            raise InputError(f"--connect-timeout-s must lie in [0, 86400], got {self.connect_timeout_s}")
        if self.config_file is not None and not self.config_file.is_file():
            raise InputError(f"--config: no zenoh config file at {self.config_file}")


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--config", type=Path, metavar="FILE", help="a zenoh JSON5 config file (TLS, credentials)")
    parser.add_argument(
        "--connect-timeout-s",
        type=float,
        default=CONNECT_TIMEOUT_S,
        help=f"give up when no router answers within this many seconds (default {CONNECT_TIMEOUT_S:g})",
    )


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(tuple(args.connect or (DEFAULT_ENDPOINT,)), args.config, args.connect_timeout_s)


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
    settings = zenoh_settings(args)
    if duration_s is not None:  # --duration-s bounds the whole run, connecting included
        settings = replace(settings, connect_timeout_s=min(settings.connect_timeout_s, duration_s))
    with open_bus(settings, stop) as bus:
        agent = make(bus)
        print(ready, flush=True)
        run_loop(bus, agent, stop, duration_s)
    return 0


def _base_config(config_file: Path | None) -> zenoh.Config:
    try:
        config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise InputError(f"--config {config_file}: not a valid zenoh config: {str(exc).splitlines()[0]}") from None
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _endpoints(config: zenoh.Config, where: str, endpoints: list[str] | tuple[str, ...]) -> None:
    """Set `where` ("connect" or "listen") to `endpoints`; one that zenoh cannot parse is an InputError."""
    try:
        config.insert_json5(f"{where}/endpoints", json.dumps(list(endpoints)))
    except zenoh.ZError:
        raise InputError(
            f"--{where} {', '.join(endpoints)}: not a zenoh endpoint (<protocol>/<address>, e.g. tcp/127.0.0.1:7447)"
        ) from None


def client_config(settings: ZenohSettings) -> zenoh.Config:
    config = _base_config(settings.config_file)
    config.insert_json5("mode", '"client"')
    if not settings.config_file or settings.connect != (DEFAULT_ENDPOINT,):
        _endpoints(config, "connect", settings.connect)
    config.insert_json5("connect/timeout_ms", str(round(settings.connect_timeout_s * 1000)))
    config.insert_json5("connect/retry", '{"period_init_ms": 250, "period_max_ms": 500}')
    config.insert_json5("listen/endpoints", "[]")
    return config


def router_config(listen: list[str], config_file: Path | None) -> zenoh.Config:
    config = _base_config(config_file)
    config.insert_json5("mode", '"router"')
    _endpoints(config, "listen", listen)
    return config


def open_session(config: zenoh.Config, stop: StopFlag | None, what: str) -> zenoh.Session:
    """`zenoh.open` on a thread of its own, so that a signal stops the wait at once.

    A failure (no router within the connect timeout) is `NoRouter`, in one line; a stop is `Interrupted`.
    """
    outcome: list[zenoh.Session | BaseException] = []
    done = threading.Event()

    def opener() -> None:
        try:
            outcome.append(zenoh.open(config))
        except BaseException as exc:  # handed to the waiting thread, which raises it as NoRouter
            outcome.append(exc)
        done.set()

    threading.Thread(target=opener, name="zenoh open", daemon=True).start()
    while not done.wait(0.1):
        if stop is not None and stop.is_set():
            raise Interrupted("stopped while connecting")
    if isinstance(outcome[0], zenoh.Session):
        return outcome[0]
    first = str(outcome[0]).splitlines()[0] if str(outcome[0]) else type(outcome[0]).__name__
    raise NoRouter(f"{what}: {first.split(' at /')[0]}")


@contextmanager
def open_bus(settings: ZenohSettings, stop: StopFlag | None = None) -> Iterator[ZenohBus]:
    endpoints = ", ".join(settings.connect) if not settings.config_file else str(settings.config_file)
    what = f"no zenoh router answered at {endpoints} within {settings.connect_timeout_s:g} s"
    with open_session(client_config(settings), stop, what) as session:
        bus = ZenohBus(session)
        try:
            yield bus
        finally:
            bus.close()


def follow_parent() -> None:
    """In a child of `lmid up`/`lmid launch`: have the kernel SIGTERM us when that parent dies.

    The parent's pid comes in $LMID_PARENT_PID; if it is already gone (we were reparented before we
    got here), stop at once.
    """
    parent = os.environ.get(PARENT_ENV, "")
    if not parent.isdigit():
        return
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):
        os.kill(os.getpid(), signal.SIGTERM)


class StopFlag:
    """Set by SIGINT or SIGTERM, or when the parent named in $LMID_PARENT_PID is gone (no orphans).

    The signal handler only stores a bool. A Python handler runs in the main thread between two
    bytecodes, possibly while that thread holds the lock inside `threading.Event`; a handler that
    set the event itself would then wait for that lock for ever (seen: a router whose parent died
    while it waited, SIGTERMed twice, hung inside `Event.set`). Waiting is done in slices of 0.2 s,
    so a signal is noticed within 0.2 s.
    """

    def __init__(self) -> None:
        self.event = threading.Event()  # set by other threads (`set`)
        self.signalled = False  # set by the signal handler: a plain store, no lock
        parent = os.environ.get(PARENT_ENV)
        self.parent = int(parent) if parent and parent.isdigit() else None

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: object) -> None:
        self.signalled = True

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        if self.signalled or (self.parent is not None and os.getppid() != self.parent):
            return True
        return self.event.is_set()

    def wait(self, timeout_s: float | None) -> None:
        """Sleep until set or `timeout_s` passes, noticing a signal or a vanished parent within 0.2 s."""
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


class Diagnostics:
    """An agent's refusals and alarms, counted per robot and reason (`protocol.diagnostics`), and
    published on `lmid/<robot>/diagnostics/<agent>` at most every 0.25 s per robot by `flush`."""

    def __init__(self, bus: Bus, agent: str) -> None:
        self.bus = bus
        self.counter = DiagnosticCounter(agent)

    def report(self, robot: str, reason: str, detail: str, now: float) -> None:
        self.counter.count(robot if _valid(robot) else OVERFLOW_ROBOT, reason, detail, now)

    def rejected(self, robot: str, exc: Rejected, now: float) -> None:
        self.report(robot, exc.reason, exc.detail, now)

    def flush(self, now: float) -> float:
        """Publish what is due; seconds until more may be."""
        for fields in self.counter.due(now):
            key = keys.diagnostics(fields["robot"], self.counter.agent)
            self.bus.publish(key, messages.encode("diagnostics", fields), latest=True)
        return self.counter.next_due_s(now)

    @property
    def total(self) -> int:
        return self.counter.total()

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        """Refusals counted so far, per robot and reason."""
        return {robot: dict(entry.counts) for robot, entry in self.counter.robots.items()}


def _valid(robot: str) -> bool:
    try:
        keys.check_id(robot)
    except keys.KeyExprError:
        return False
    return True


def serve_plant(bus: Bus, robot: str, plant: Plant) -> None:
    """Answer gets on `lmid/<robot>/plant` with `plant`: the model that robot's events are checked against."""
    answer = messages.encode("plant", {"robot": robot, "plant": plant_to_mapping(plant)})
    bus.serve(keys.plant(robot), lambda key, _parameters: [(key, answer)])
