"""An in-memory `Bus` for driving real agents in tests, with zenoh's matching and delivery rules.

Buses joined to one `FakeNetwork` see each other's publications (and their own, as zenoh
delivers to local subscribers). `get` calls the serving buses' handlers synchronously, each with
the key it was declared for; `request` does the same but hands the replies to its callback at the
caller's next `poll`/`drain`, as the real bus does. A bus can be cut off (`connected = False`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from agents.common.bus import AliveDone, AliveKeysDone, Done, Handler, Sample, parse_parameters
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
        self.pending: deque[Callable[[], None]] = deque()  # finished requests, run at the next poll/drain
        self.subscriptions: list[str] = []
        self.runs: list[str] = []  # subscriptions opened with runs=True: `drain` joins their samples as zenoh's does
        self.handlers: list[tuple[str, Handler]] = []
        self.latest: dict[str, bytes] = {}
        self.tokens: list[str] = []
        self.expected: set[str] = set()
        self.declared: set[str] = set()
        self.connected = True
        self.closed = False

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

    def subscribe(self, key: str, *, history: bool = False, stream: bool = False, runs: bool = False) -> None:
        self.subscriptions.append(key)
        if runs and stream:
            self.runs.append(key)
        if history:
            self.inbox.extend(self.get(key))

    def serve(self, key: str, handler: Handler) -> None:
        self.handlers.append((key, handler))

    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]:
        key, _, params = selector.partition("?")
        replies = []
        for bus in self.network.buses:
            if not (bus.connected and self.connected):
                continue
            replies += [Sample(k, v) for k, v in bus.latest.items() if matches(key, k)]
            for declared, handler in bus.handlers:
                if matches(declared, key) or matches(key, declared):
                    replies += [Sample(k, v) for k, v in handler(declared, parse_parameters(params))]
        return replies

    def request(self, selector: str, done: Done, timeout_s: float = 2.0) -> None:
        replies = self.get(selector, timeout_s)
        self.pending.append(lambda: done(replies))

    def alive_request(self, key: str, done: AliveDone, timeout_s: float = 1.0) -> None:
        alive = self.alive(key)
        self.pending.append(lambda: done(alive))

    def alive_keys_request(self, key: str, done: AliveKeysDone, timeout_s: float = 1.0) -> None:
        found = [t for bus in self.network.buses if bus.connected for t in bus.tokens if matches(key, t)]
        self.pending.append(lambda: done(found))

    def _run_pending(self) -> None:
        while self.pending:
            self.pending.popleft()()

    def poll(self, timeout_s: float) -> Sample | None:
        self._run_pending()
        return self.inbox.popleft() if self.inbox else None

    def drain(self, limit: int) -> list[Sample]:
        """Up to `limit` payloads; consecutive ones of a key a runs subscription matches as one `Sample`."""
        self._run_pending()
        ready: list[Sample] = []
        count = 0
        while self.inbox and count < limit:
            sample = self.inbox.popleft()
            count += 1
            previous = ready[-1] if ready else None
            if previous is not None and previous.key == sample.key and any(matches(p, sample.key) for p in self.runs):
                ready[-1] = Sample(previous.key, previous.payload, [*previous.more, sample.payload])
            else:
                ready.append(sample)
        return ready

    def token(self, key: str) -> None:
        self.tokens.append(key)

    def declare(self, key: str, *, latest: bool = False) -> None:
        self.declared.add(key)

    def expect(self, key: str) -> None:
        if "*" in key or "$" in key:
            raise ValueError(f"expect takes a concrete key, not {key!r}")  # zenoh's declare_keyexpr would take it
        self.expected.add(key)

    def router_up(self) -> bool:
        return self.connected

    def alive(self, key: str) -> bool:
        return any(matches(key, t) for bus in self.network.buses if bus.connected for t in bus.tokens)

    def close(self) -> None:
        self.closed = True
        self.network.buses.remove(self)
