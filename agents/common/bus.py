"""The transport every agent is given: publish, subscribe, serve queries, get, liveliness.

Agents never touch zenoh directly; they take a `Bus`, so tests can pass the in-memory one in
`tests/support/fakebus.py`. Everything an agent receives reaches it on its main thread, through
`poll` (wait up to a timeout for the next sample) and `drain` (up to N samples that are ready now,
never waiting; a burst of events costs a few list appends per sample, against 1.5 µs per `poll`):
- a high-rate subscription (`stream=True`: events) is a zenoh FIFO channel (`Feed`) that the main
  thread drains with `try_recv`. No Python runs on zenoh's threads for it, so a busy agent does not
  fight zenoh for the GIL once per sample (with the same decoding work, 195–340 k samples/s against
  83–86 k through a callback appending to a deque). When every feed is empty, `poll` lends each
  feed to its waiter thread, which blocks in `recv` and hands the next sample back: the feed is then
  the main thread's again. One owner at a time keeps its order. A stream opened with `runs=True`
  hands over what waits of one key as one `Sample` (`more` holds all but the first payload): a
  sample object and an agent's call per payload were a third of a fast robot's ingest.
- other subscriptions, queries and history replies arrive through callbacks that only append to
  the inbox, run on zenoh's own thread (`indirect=False`: given a plain function, zenoh-python
  starts a Python thread per subscription, 3000 of them in an estimator of 1000 listed robots).
  Their samples come at once: lending and reclaiming a feed per sample costs thread
  switches, which raised the policy swap's p99 from 11 to 38–46 ms when every key was a feed.
  Queries are answered inside `poll`/`drain`, by the handler `serve` registered. An exception
  raised in a callback or a waiter is queued too, and `poll`/`drain` raise it as a `BusError` in
  the main loop: nothing is printed and dropped.
- `request` sends a get (or `alive_request` / `alive_keys_request` a liveliness get) without waiting:
  the replies are gathered on zenoh's own thread (`indirect=False`: zenoh-python would otherwise
  start a Python thread per get and per queryable, thousands of them in a shard of 1000 robots),
  and the `done` callback runs with them on the main thread, inside `poll`/`drain`, once the get
  is complete. An agent never stalls on a peer that does not answer.
  Gets never consolidate replies: a queryable may answer in several replies on one key (a replay
  in chunks), and every one is delivered.

`expect(key)` says that a concrete key will carry a stream of samples on a wildcard subscription (a
shard of every robot, `lmid/*/events`). zenoh routes a sample whose key it has no resource for by
matching the key against every resource the session declared, per sample: beside a thousand
robots' estimates and tokens that walk cost the receiving session 466 µs a sample, against 9.7 µs
once the key is declared (`session.declare_keyexpr`), since a declared resource keeps its route
(`python -m tests.benchmarks --only routing`). An agent expects only keys it accepted (the estimator: robots it
admitted), so a flood of made-up keys does not grow the tree every other sample is matched against.

`publish(..., latest=True)` keeps the last payload of that key and answers gets on it, so a late
subscriber that asks with `subscribe(..., history=True)` gets the latest estimate or policy at once.
`declare(key, latest=...)` makes the publisher and queryable ahead of the first publish: beside a
thousand robots' keys each zenoh declaration costs about a millisecond (it matches the new key
against every resource), better paid when a robot is admitted than in the path of its estimates.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import zenoh

from protocol.errors import LmidError


class Sample(NamedTuple):
    """One received payload and its key (a tuple: built once per event, it must be cheap); from a
    subscription opened with `runs=True`, a run of samples of that key in their order: `payload`,
    then each of `more`. Only such a subscription fills `more`: whoever opens one reads it."""

    key: str
    payload: bytes
    more: list[bytes] | tuple[()] = ()

    def payloads(self) -> list[bytes]:
        """`payload` and `more`, in order."""
        return [self.payload, *self.more]


Handler = Callable[[str, dict[str, str]], list[tuple[str, bytes]]]
Done = Callable[[list["Sample"]], None]
AliveDone = Callable[[bool], None]
AliveKeysDone = Callable[[list[str]], None]


class BusError(LmidError):
    """The transport failed, or a callback raised; raised in the agent's main loop."""


class Bus(Protocol):
    def publish(self, key: str, payload: bytes, *, latest: bool = False) -> None: ...
    def subscribe(self, key: str, *, history: bool = False, stream: bool = False, runs: bool = False) -> None: ...
    def serve(self, key: str, handler: Handler) -> None: ...
    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]: ...
    def request(self, selector: str, done: Done, timeout_s: float = 2.0) -> None: ...
    def alive_request(self, key: str, done: AliveDone, timeout_s: float = 1.0) -> None: ...
    def alive_keys_request(self, key: str, done: AliveKeysDone, timeout_s: float = 1.0) -> None: ...
    def poll(self, timeout_s: float) -> Sample | None: ...
    def drain(self, limit: int) -> list[Sample]: ...
    def token(self, key: str) -> None: ...
    def alive(self, key: str) -> bool: ...
    def expect(self, key: str) -> None: ...
    def declare(self, key: str, *, latest: bool = False) -> None: ...
    def router_up(self) -> bool: ...


def parse_parameters(text: str) -> dict[str, str]:
    """`a=1;b=2` (zenoh's selector parameters; `&` accepted too) as a dict."""
    pairs = [p for p in text.replace("&", ";").split(";") if p]
    return dict(p.partition("=")[::2] for p in pairs)


# Samples a feed holds before zenoh waits for the agent: it blocks, so nothing is lost. While zenoh's receive
# task waits, other traffic on that link may wait too, so under that much overload a `get` can time out (the
# estimator's replays retry).
FEED_CAPACITY = 65_536
MAX_FEEDS = 32  # feeds per session, each with its waiter thread; stream keys past them are callbacks
FEED_BURST = 64  # payloads a busy feed yields in a row before the next feed's turn
WAITER_JOIN_S = 5.0  # how long closing a feed waits for its waiter thread to leave zenoh


class Feed:
    """One subscription's FIFO channel, and the waiter thread that watches it while the agent idles."""

    def __init__(self, subscriber: zenoh.Subscriber, deliver: Callable[[Any], None], runs: bool = False) -> None:
        self.subscriber = subscriber
        self.deliver = deliver
        key = str(subscriber.key_expr)
        self.key = None if "*" in key else key  # without wildcards every sample has this key: no str() per sample
        self.runs = runs
        self.lent = False  # the waiter owns the channel: the main thread must not take from it
        self.closed = False
        self._armed = threading.Event()
        self._waiter = threading.Thread(target=self._wait, name=f"feed {subscriber.key_expr}", daemon=True)
        self._waiter.start()

    def take(self, into: list[Sample], limit: int) -> int:
        """Move up to `limit` waiting payloads into `into` (none while lent), each as a `Sample`, or with
        `runs` each run of one key as one; how many payloads it moved."""
        if self.lent:
            return 0
        if self.runs:
            return self._take_runs(into, limit)
        receive, taken, key = self.subscriber.try_recv, 0, self.key
        make = Sample._make  # three quarters of Sample()'s cost
        while taken < limit:
            sample = receive()
            if sample is None:
                break
            into.append(make((key or str(sample.key_expr), sample.payload.to_bytes(), ())))
            taken += 1
        return taken

    def _take_runs(self, into: list[Sample], limit: int) -> int:
        run: list[bytes]
        receive, taken, key = self.subscriber.try_recv, 0, self.key
        run_key, run = "", []  # the run being gathered: its key, its payloads
        while taken < limit:
            sample = receive()
            if sample is None:
                break
            taken += 1
            this = key or str(sample.key_expr)
            if this != run_key and run:
                into.append(Sample(run_key, run[0], run[1:]))
                run = []
            run_key = this
            run.append(sample.payload.to_bytes())
        if run:
            into.append(Sample(run_key, run[0], run[1:]))
        return taken

    def lend(self) -> None:
        """Let the waiter block on the channel until its next sample."""
        if not self.lent:
            self.lent = True
            self._armed.set()

    def _wait(self) -> None:
        handler = self.subscriber.handler  # its own object: recv here, try_recv and undeclare elsewhere
        while not self.closed:
            self._armed.wait()
            if self.closed:
                return
            try:
                sample = handler.recv()
            except zenoh.ZError:  # the channel closed: the subscriber was undeclared
                return
            except Exception as exc:  # anything else reaches the agent's main loop, raised by poll
                self.deliver(exc)
                return
            self._armed.clear()
            self.deliver((self, sample))

    def close(self) -> None:
        """Undeclare, and wait for the waiter to end: a daemon thread still inside zenoh's `recv` when
        the interpreter finalizes is unwound by force, and the process aborts ("exception not rethrown")."""
        self.closed = True
        self.subscriber.undeclare()
        self._armed.set()  # a waiter still parked wakes, finds the channel closed, and ends
        self._waiter.join(WAITER_JOIN_S)


class ZenohBus:
    """A `Bus` over an open zenoh session (which the caller opened with `with`)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._inbox: deque[Any] = deque()  # appends are atomic: callbacks and waiters need no lock
        self._wake = threading.Event()
        self._feeds: list[Feed] = []
        self._next_feed = 0  # feeds are drained in turn, so a busy one cannot starve the others
        self._burst = 0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._latest: dict[str, bytes | None] = {}  # per key a queryable answers, its latest payload
        self._expected: dict[str, zenoh.KeyExpr] = {}
        self._entities: list[Any] = []  # subscribers, queryables, tokens: kept alive until close

    def publish(self, key: str, payload: bytes, *, latest: bool = False) -> None:
        publisher = self._publishers.get(key)
        if publisher is None or (latest and key not in self._latest):
            self.declare(key, latest=latest)
            publisher = self._publishers[key]
        if latest:
            self._latest[key] = payload
        publisher.put(payload)

    def declare(self, key: str, *, latest: bool = False) -> None:
        """Declare the publisher of `key` (with `latest`, the queryable of its latest payload too)
        ahead of its first publish."""
        if key not in self._publishers:
            block = zenoh.CongestionControl.BLOCK
            self._publishers[key] = self.session.declare_publisher(key, congestion_control=block)
        if latest and key not in self._latest:
            self._latest[key] = None  # nothing published yet: a get is answered with nothing
            self.serve(key, self._answer_latest)

    def _answer_latest(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        payload = self._latest.get(key)
        return [] if payload is None else [(key, payload)]

    def subscribe(self, key: str, *, history: bool = False, stream: bool = False, runs: bool = False) -> None:
        """`stream`: a high-rate key (events), read from a FIFO feed (the first MAX_FEEDS such keys: a
        feed has a waiter thread, the rest are callbacks); otherwise a callback delivers each sample at
        once, the lower latency for occasional ones (estimates, policies). `runs`: a feed's waiting
        samples of one key come as one `Sample` (see `Sample.more`)."""
        if stream and len(self._feeds) < MAX_FEEDS:
            subscriber = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(FEED_CAPACITY))
            self._feeds.append(Feed(subscriber, self._deliver, runs))
        else:
            callback = zenoh.handlers.Callback(self._on_sample, indirect=False)  # no thread per subscription
            self._entities.append(self.session.declare_subscriber(key, callback))
        if history:
            for sample in self.get(key):
                self._deliver(sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._deliver(_converted(sample))
        except Exception as exc:  # raised in the agent's main loop by poll
            self._deliver(exc)

    def _deliver(self, item: Any) -> None:
        self._inbox.append(item)
        self._wake.set()

    def serve(self, key: str, handler: Handler) -> None:
        """Answer gets on `key` (one concrete key): `handler(key, parameters)` gives the replies, in
        `poll`/`drain`. It is called with the key it was declared for, whatever the query's key
        expression (`lmid/*/plant` reaches every robot's plant queryable, each with its own key)."""
        deliver = zenoh.handlers.Callback(lambda query: self._deliver(_Query(key, handler, query)), indirect=False)
        queryable = self.session.declare_queryable(key, deliver)
        self._entities.append(queryable)

    def get(self, selector: str, timeout_s: float = 2.0) -> list[Sample]:
        """Every reply to a get, waiting for all of them (or `timeout_s`)."""
        samples = []
        for reply in self.session.get(selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                samples.append(_converted(reply.ok))
        return samples

    def request(self, selector: str, done: Done, timeout_s: float = 2.0) -> None:
        """A get that does not wait: `done(replies)` runs in `poll`/`drain` once it is complete."""
        replies: list[Sample] = []

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                if reply.ok is not None:
                    replies.append(_converted(reply.ok))
            except Exception as exc:  # raised in the agent's main loop by poll
                self._deliver(exc)

        handler = zenoh.handlers.Callback(on_reply, lambda: self._deliver(_Finished(done, replies)), indirect=False)
        self.session.get(selector, handler, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)

    def alive_request(self, key: str, done: AliveDone, timeout_s: float = 1.0) -> None:
        """Whether a liveliness token matching `key` is declared anywhere, without waiting: `done(alive)`."""
        seen: list[bool] = []
        handler = zenoh.handlers.Callback(
            lambda reply: seen.append(reply.ok is not None),
            lambda: self._deliver(_Finished(lambda _: done(any(seen)), [])),
            indirect=False,
        )
        self.session.liveliness().get(key, handler, timeout=timeout_s)

    def alive_keys_request(self, key: str, done: AliveKeysDone, timeout_s: float = 1.0) -> None:
        """The keys of every liveliness token matching `key` (a wildcard answers many robots in one
        get), without waiting: `done(keys)`."""
        found: list[str] = []
        handler = zenoh.handlers.Callback(
            lambda reply: found.append(str(reply.ok.key_expr)) if reply.ok is not None else None,
            lambda: self._deliver(_Finished(lambda _: done(found), [])),
            indirect=False,
        )
        self.session.liveliness().get(key, handler, timeout=timeout_s)

    def poll(self, timeout_s: float) -> Sample | None:
        """The next sample, answering any queries that come first; None after `timeout_s`."""
        deadline = None
        while True:
            ready = self.drain(1)
            if ready:
                return ready[0]
            now = time.monotonic()
            deadline = now + timeout_s if deadline is None else deadline
            if now >= deadline:
                return None
            self._wake.clear()
            if self._inbox:
                continue
            for feed in self._feeds:
                feed.lend()
            self._wake.wait(deadline - now)

    def drain(self, limit: int) -> list[Sample]:
        """Up to `limit` samples that are ready now (payloads: a run counts each), answering queries on
        the way; it never waits. An agent's loop drains a burst of events in one call: per sample this
        is a few list appends."""
        ready: list[Sample] = []
        inbox = self._inbox
        count = 0
        while count < limit:
            if not inbox:
                taken = self._take_feeds(ready, limit - count)
                if taken:
                    count += taken
                    continue
                break
            item = inbox.popleft()
            if isinstance(item, Sample):
                ready.append(item)
                count += 1
            elif isinstance(item, _Finished):
                item.done(item.replies)
            elif isinstance(item, _Query):
                self._answer(item)
            elif isinstance(item, tuple):  # a waiter's sample: its feed is the main thread's again
                feed, sample = item
                feed.lent = False
                ready.append(_converted(sample))
                count += 1
            elif isinstance(item, Exception):
                if ready:  # hand these over first: the error is raised by the next call
                    inbox.appendleft(item)
                    break
                raise BusError(f"a zenoh callback failed: {item!r}") from item

        return ready

    def _take_feeds(self, ready: list[Sample], room: int) -> int:
        """Payloads of the current feed, up to FEED_BURST in a row, else of the next non-empty feed (at
        most `room`); how many, 0 when every feed is empty."""
        feeds = self._feeds
        if not feeds:
            return 0
        if self._burst >= FEED_BURST:  # the current feed had its turn
            self._next_feed, self._burst = (self._next_feed + 1) % len(feeds), 0
        for k in range(len(feeds)):
            index = (self._next_feed + k) % len(feeds)
            burst = self._burst if k == 0 else 0
            taken = feeds[index].take(ready, min(room, FEED_BURST - burst))
            if taken:
                self._next_feed, self._burst = index, burst + taken
                return taken
        return 0

    def _answer(self, item: _Query) -> None:
        try:
            for reply_key, payload in item.handler(item.key, parse_parameters(str(item.query.parameters))):
                item.query.reply(reply_key, payload)
        finally:
            item.query.drop()

    def token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def router_up(self) -> bool:
        """Whether this session is linked to a router now (a client without one hears nothing)."""
        return bool(self.session.info.routers_zid())

    def alive(self, key: str) -> bool:
        """Whether a liveliness token matching `key` is declared anywhere."""
        return any(reply.ok is not None for reply in self.session.liveliness().get(key, timeout=1.0))

    def expect(self, key: str) -> None:
        """Declare `key` (concrete) to zenoh, so that its samples are routed by a cached route."""
        if key not in self._expected:
            self._expected[key] = self.session.declare_keyexpr(key)

    def close(self) -> None:
        for feed in self._feeds:
            feed.close()
        self._feeds.clear()
        for entity in reversed(self._entities):
            entity.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        for key_expr in self._expected.values():
            self.session.undeclare(key_expr)
        self._entities.clear()
        self._expected.clear()
        self._publishers.clear()


class _Query(NamedTuple):
    """A get to answer: the key its queryable was declared for, the handler, zenoh's query."""

    key: str
    handler: Handler
    query: zenoh.Query


class _Finished(NamedTuple):
    """A complete `request`: its callback and replies, run on the main thread."""

    done: Done
    replies: list[Sample]


def _converted(sample: zenoh.Sample) -> Sample:
    return Sample(str(sample.key_expr), sample.payload.to_bytes())
