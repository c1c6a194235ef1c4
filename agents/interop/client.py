"""The Python client of lmid: what a robot's estimates, policy and plant are, from your own code.

    from agents.interop.client import Client

    with Client(connect="tcp/127.0.0.1:7447") as c:
        plant = c.plant("r1")                # the robot's plant model (a protocol.plant.Plant)
        now = c.latest("r1")                 # the latest estimates and policy, as kept by their publishers
        print(now.mu.mu[plant.initial] if now.mu else "no estimate yet")
        for est in c.estimates("r1"):        # each new μ estimate as it is published (MuEstimate)
            print(est.n_events, est.mu[0])

Every value is decoded through `protocol.inbound`, so it is typed (frozen dataclasses, numpy arrays
for vectors and matrices) and checked against the wire schemas as lmid's own agents check it: a
message that fails them never reaches you (it is counted in `Client.refused`). Whether it fits the
robot's plant (its states, events, transitions) is checked by the agents that use it; compare with
`plant(robot)` where it matters to you. The client is a zenoh client of a
router, like every lmid process (`connect` endpoints, or a zenoh JSON5 `config` file for TLS and
credentials); it only listens and asks, never publishes.

Iterators (`estimates`, `events`) yield what is published after they start; `timeout_s` ends one
after that many seconds without a new message (None: wait for ever). They share one connection, and
a message waits in the client until an iterator of its key takes it, so use them from one thread.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from agents.common.bus import Bus, Sample
from agents.common.runtime import CONNECT_TIMEOUT_S, DEFAULT_ENDPOINT, ZenohSettings, open_bus
from protocol import inbound, keys
from protocol.errors import InputError, LmidError, Rejected
from protocol.keys import Fleet, Robot, Target
from protocol.plant import Plant

POLL_S = 0.1
ESTIMATES = (inbound.PiTildeEstimate, inbound.MuEstimate, inbound.StatusEstimate)


class NoAnswer(LmidError):
    """Nothing answered a get: the robot (or the agent that keeps that message) is not running."""


@dataclass(frozen=True)
class Latest:
    """The newest message of each kind for one robot (None where none was published yet)."""

    pi_tilde: inbound.PiTildeEstimate | None
    mu: inbound.MuEstimate | None
    status: inbound.StatusEstimate | None
    policy: inbound.Policy | None
    active: inbound.PolicyAck | None  # the robot's acknowledgement of the policy it applies


class Client:
    """A read-only connection to an lmid deployment; use it with `with`."""

    def __init__(
        self,
        connect: str | Sequence[str] = DEFAULT_ENDPOINT,
        *,
        config: Path | None = None,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
    ) -> None:
        endpoints = (connect,) if isinstance(connect, str) else tuple(connect)
        self.settings = ZenohSettings(endpoints, config, connect_timeout_s)
        self._stack = ExitStack()
        self._bus: Bus | None = None
        self._subscribed: set[str] = set()
        self._waiting: dict[str, deque[Sample]] = {}  # per subscribed pattern, samples no iterator took yet
        self.refused = 0

    @classmethod
    def on(cls, bus: Bus) -> Client:
        """A client over a bus you already have open (an agent's, or a test's in-memory one)."""
        client = cls()
        client._bus = bus
        return client

    def __enter__(self) -> Client:
        if self._bus is None:
            self._bus = self._stack.enter_context(open_bus(self.settings))
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self._stack.close()
        self._bus = None

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            raise InputError("the client is not connected: use it as `with Client(...) as c:`")
        return self._bus

    # -- asking --------------------------------------------------------------------------------
    def plant(self, robot: str, timeout_s: float = 2.0) -> Plant:
        """The plant model the robot's event generator checks its events against."""
        for value in self._get(keys.plant(keys.check_id(robot)), timeout_s):
            if isinstance(value, inbound.PlantReply):
                return value.plant
        raise NoAnswer(f"no plant for {robot!r}: is its event generator running?")

    def latest(self, target: str | Target, timeout_s: float = 2.0) -> Latest:
        """The latest estimates of a robot (an id) or a `Fleet`, and a robot's policy and acknowledgement."""
        target = Robot(target) if isinstance(target, str) else target
        found: dict[str, Any] = {}
        for what in keys.ESTIMATES:
            for value in self._get(keys.estimate(target, what), timeout_s):
                found[what] = _newer(found.get(what), value)
        if isinstance(target, Robot):
            for name, key in (("policy", keys.policy(target.id)), ("active", keys.policy_active(target.id))):
                for value in self._get(key, timeout_s):
                    found[name] = _newer(found.get(name), value)
        return Latest(*(found.get(name) for name in ("pi_tilde", "mu", "status", "policy", "active")))

    def _get(self, key: str, timeout_s: float) -> list[inbound.Inbound]:
        values = []
        for sample in self.bus.get(key, timeout_s):
            value = self._read(sample)
            if value is not None:
                values.append(value)
        return values

    # -- following -----------------------------------------------------------------------------
    def estimates(
        self, target: str | Target, kinds: Iterable[str] = ("mu",), timeout_s: float | None = None
    ) -> Iterator[inbound.Estimate]:
        """Each estimate of these kinds (of "mu", "pi_tilde", "status") of a robot or a `Fleet` published
        from this call on."""
        target = Robot(target) if isinstance(target, str) else target
        values = self._follow([keys.estimate(target, kind) for kind in kinds], timeout_s)
        return (
            v for v in values if isinstance(v, inbound.PiTildeEstimate | inbound.MuEstimate | inbound.StatusEstimate)
        )

    def events(self, robot: str, timeout_s: float | None = None) -> Iterator[dict[str, Any]]:
        """Each event of a robot published from this call on, as its map ({robot, seq, t, state, event,
        next, policy}), in the order published (exactly once and in seq order is the estimator's
        guarantee, from the durable log, not the client's)."""
        values = self._follow([keys.events(keys.check_id(robot)), keys.generator_events(None)], timeout_s)
        return (dict(e) for v in values for e in self._events_in(robot, v))

    def _events_in(self, robot: str, value: inbound.Inbound) -> tuple[dict[str, Any], ...]:
        """The robot's events in a value: its own key's, or its entry of a generator's batch of all its robots."""
        if isinstance(value, inbound.EventMaps):
            return value.events
        if isinstance(value, inbound.Batch):
            for name, payload in value.entries:
                if name == robot:
                    try:
                        return inbound.read_entry("events", name, payload).events  # type: ignore[union-attr]
                    except Rejected:
                        self.refused += 1
        return ()

    def _follow(self, patterns: list[str], timeout_s: float | None) -> Iterator[inbound.Inbound]:
        """Subscribe now (so nothing published from here on is missed), and iterate later."""
        for pattern in patterns:
            if pattern not in self._subscribed:
                self._subscribed.add(pattern)
                self._waiting[pattern] = deque()
                self.bus.subscribe(pattern)
        return self._values(patterns, timeout_s)

    def _values(self, patterns: list[str], timeout_s: float | None) -> Iterator[inbound.Inbound]:
        last = time.monotonic()
        while timeout_s is None or time.monotonic() - last < timeout_s:
            sample = self._next(patterns)
            if sample is None:
                continue
            last = time.monotonic()
            value = self._read(sample)
            if value is not None:
                yield value

    def _next(self, patterns: list[str]) -> Sample | None:
        """The oldest waiting sample of these patterns; else wait up to POLL_S for the bus, keeping
        what belongs to other iterators."""
        for pattern in patterns:
            if self._waiting[pattern]:
                return self._waiting[pattern].popleft()
        sample = self.bus.poll(POLL_S)
        while sample is not None:
            owner = next((p for p in self._subscribed if keys.matches(p, sample.key)), None)
            if owner in patterns:
                return sample
            if owner is not None:
                self._waiting[owner].append(sample)
            sample = self.bus.poll(0)
        return None

    def _read(self, sample: Sample) -> inbound.Inbound | None:
        try:
            return inbound.read(sample.key, sample.payload)
        except Rejected:
            self.refused += 1
            return None


def _newer(old: Any, new: Any) -> Any:
    """Of two messages of one key, the later (estimates by seq, policies by version)."""
    if old is None:
        return new
    rank = (lambda m: m.seq) if hasattr(new, "seq") else (lambda m: m.version)
    return new if rank(new) >= rank(old) else old


__all__ = ["Client", "Fleet", "Latest", "NoAnswer", "Robot"]
