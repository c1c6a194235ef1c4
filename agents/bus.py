"""The transport every agent is given: publish, subscribe, serve queries, get, liveliness.

Agents never touch zenoh directly; they take a `Bus`, so tests can pass the in-memory one in
`tests/support/fakebus.py`. The zenoh implementation keeps every callback tiny: a callback only
puts the sample (or the query) on one queue, and the agent's main loop takes it from there with
`poll`. Queries are answered inside `poll`, on the main thread, by the handler `serve` registered.
An exception raised in a callback is queued too, and `poll` raises it as a `BusError` in the
main loop: nothing is printed and dropped.

`publish(..., latest=True)` keeps the last payload of that key and answers gets on it, so a late
subscriber that asks with `subscribe(..., history=True)` gets the latest estimate or policy at once.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from protocol.errors import LmidError
from protocol.keys import matches


@dataclass(frozen=True)
class Sample:
    key: str
    payload: bytes


Handler = Callable[[str, dict[str, str]], list[tuple[str, bytes]]]


class BusError(LmidError):
    """The transport failed, or a callback raised; raised in the agent's main loop."""


class Bus(Protocol):
    def publish(self, key: str, payload: bytes, *, latest: bool = False) -> None: ...
    def subscribe(self, key: str, *, history: bool = False) -> None: ...
    def serve(self, key: str, handler: Handler) -> None: ...
    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]: ...
    def poll(self, timeout_s: float) -> Sample | None: ...
    def token(self, key: str) -> None: ...
    def alive(self, key: str) -> bool: ...


def parse_parameters(text: str) -> dict[str, str]:
    """`a=1;b=2` (zenoh's selector parameters; `&` accepted too) as a dict."""
    pairs = [p for p in text.replace("&", ";").split(";") if p]
    return dict(p.partition("=")[::2] for p in pairs)


class ZenohBus:
    """A `Bus` over an open zenoh session (which the caller opened with `with`)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._inbox: queue.Queue[Any] = queue.Queue()  # not SimpleQueue: its timed get can miss SIGTERM (seen here)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._latest: dict[str, bytes] = {}
        self._handlers: list[tuple[str, Handler]] = []
        self._entities: list[Any] = []  # subscribers, queryables, tokens: kept alive until close

    def publish(self, key: str, payload: bytes, *, latest: bool = False) -> None:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = publisher
        if latest:
            if key not in self._latest:
                self._latest[key] = payload
                self.serve(key, self._answer_latest)
            self._latest[key] = payload
        publisher.put(payload)

    def _answer_latest(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        return [(k, v) for k, v in self._latest.items() if matches(key, k) or matches(k, key)]

    def subscribe(self, key: str, *, history: bool = False) -> None:
        self._entities.append(self.session.declare_subscriber(key, self._on_sample))
        if history:
            for sample in self.get(key):
                self._inbox.put(sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._inbox.put(Sample(str(sample.key_expr), sample.payload.to_bytes()))
        except Exception as exc:
            self._inbox.put(exc)

    def serve(self, key: str, handler: Handler) -> None:
        self._handlers.append((key, handler))
        self._entities.append(self.session.declare_queryable(key, self._inbox.put))

    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]:
        samples = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                samples.append(Sample(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return samples

    def poll(self, timeout_s: float) -> Sample | None:
        """The next sample, answering any queries that come first; None after `timeout_s`."""
        block = True
        while True:
            try:
                item = self._inbox.get(block, timeout_s if block else 0)
            except queue.Empty:
                return None
            if isinstance(item, Sample):
                return item
            if isinstance(item, Exception):
                raise BusError(f"a zenoh callback failed: {item!r}") from item
            self._answer(item)
            block = False

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        parameters = parse_parameters(str(query.parameters))
        try:
            for pattern, handler in self._handlers:
                if matches(pattern, key) or matches(key, pattern):
                    for reply_key, payload in handler(key, parameters):
                        query.reply(reply_key, payload)
        finally:
            query.drop()

    def token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def alive(self, key: str) -> bool:
        """Whether a liveliness token matching `key` is declared anywhere."""
        return any(reply.ok is not None for reply in self.session.liveliness().get(key, timeout=1.0))

    def close(self) -> None:
        for entity in reversed(self._entities):
            entity.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._entities.clear()
        self._publishers.clear()
