"""An in-memory `Bus` for driving real agents in tests, with zenoh's matching and delivery rules.

Buses joined to one `FakeNetwork` see each other's publications (and their own, as zenoh
delivers to local subscribers); `get` calls the serving bus's handler synchronously.
"""

from __future__ import annotations

from collections import deque

from agents.bus import Handler, Sample
from protocol.keys import matches


class FakeNetwork:
    def __init__(self) -> None:
        self.buses: list[FakeBus] = []
        self.published: list[Sample] = []

    def bus(self) -> FakeBus:
        bus = FakeBus(self)
        self.buses.append(bus)
        return bus

    def on(self, prefix: str) -> list[Sample]:
        return [s for s in self.published if s.key.startswith(prefix)]


class FakeBus:
    def __init__(self, network: FakeNetwork) -> None:
        self.network = network
        self.inbox: deque[Sample] = deque()
        self.subscriptions: list[str] = []
        self.handlers: list[tuple[str, Handler]] = []
        self.latest: dict[str, bytes] = {}
        self.tokens: list[str] = []
        self.connected = True

    def publish(self, key: str, payload: bytes, *, latest: bool = False) -> None:
        if latest:
            self.latest[key] = payload
        if not self.connected:
            return  # like zenoh: put() neither raises nor blocks while the link is down
        sample = Sample(key, payload)
        self.network.published.append(sample)
        for bus in self.network.buses:
            if bus.connected and any(matches(p, key) for p in bus.subscriptions):
                bus.inbox.append(sample)

    def subscribe(self, key: str, *, history: bool = False, stream: bool = False) -> None:
        self.subscriptions.append(key)
        if history:
            self.inbox.extend(self.get(key))

    def serve(self, key: str, handler: Handler) -> None:
        self.handlers.append((key, handler))

    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]:
        key, _, params = selector.partition("?")
        from agents.bus import parse_parameters

        replies = []
        for bus in self.network.buses:
            if not (bus.connected and self.connected):
                continue
            replies += [Sample(k, v) for k, v in bus.latest.items() if matches(key, k)]
            for pattern, handler in bus.handlers:
                if matches(pattern, key) or matches(key, pattern):
                    replies += [Sample(k, v) for k, v in handler(key, parse_parameters(params))]
        return replies

    def poll(self, timeout_s: float) -> Sample | None:
        return self.inbox.popleft() if self.inbox else None

    def drain(self, limit: int) -> list[Sample]:
        return [self.inbox.popleft() for _ in range(min(limit, len(self.inbox)))]

    def token(self, key: str) -> None:
        self.tokens.append(key)

    def alive(self, key: str) -> bool:
        return any(matches(key, t) for bus in self.network.buses if bus.connected for t in bus.tokens)
