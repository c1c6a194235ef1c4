"""Benchmarks of the agents over zenoh, on loopback, with real processes.

- ingest: N events through a router into the estimator process, against raw zenoh-python
  pub/sub of the same payload through the same kind of router, measured in the same run;
- event → μ latency: events at 100/s, timed from the event's publication to the estimate that
  counts it, as the supervisor receives it;
- policy swap: estimates that flip the optimum, timed to the robot's acknowledgement;
- fleet: 16 Markov robots at 200 events/s each; the backlog is head seq minus counted events.
"""

from __future__ import annotations

import queue
import statistics
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import zenoh

from agents.common.bus import ZenohBus
from agents.common.runtime import ZenohSettings, client_config, open_bus, serve_plant
from agents.deployment.children import Children, ProcessSpec
from agents.deployment.up import UpConfig, plan_processes
from estimator.service import EstimatorCore
from protocol import keys, messages
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from protocol.plant_io import load_plant
from robot_sim import MarkovRobot
from tests.benchmarks.harness import Measured, Row, p50_p99
from tests.integration.processes import LMID, TimedOut, free_endpoint, wait_until
from tests.support.events import events_from

INGEST_EVENTS = 100_000
INGEST_REPEATS = 3


@contextmanager
def processes(specs: list[ProcessSpec]) -> Iterator[Path]:
    with TemporaryDirectory() as folder:
        children = Children(Path(folder))
        try:
            for spec in specs:
                children.start(spec)
            yield Path(folder)
        finally:
            children.stop()


def router_and_estimator(endpoint: str, robots: str, state_dir: str) -> list[ProcessSpec]:
    """A router and an estimator for `robots`: what the ingest and latency rows measure against."""
    estimator = (*LMID, "estimator", "--robots", robots, "--state-dir", state_dir, "--connect", endpoint)
    return [ProcessSpec("router", (*LMID, "router", "--listen", endpoint)), ProcessSpec("estimator", estimator)]


def pioneer_events(robot: str, n: int, seed: int = 0) -> list[dict]:
    return events_from(load_plant("pioneer-2at"), robot, np.random.default_rng(seed), n)


def raw_rate(endpoint: str, payloads: list[bytes]) -> float:
    """Messages/s of plain zenoh pub/sub, publisher session → router → subscriber session."""
    received = threading.Event()
    count = [0]

    def on_sample(_: zenoh.Sample) -> None:
        count[0] += 1
        if count[0] == len(payloads):
            received.set()

    settings = ZenohSettings((endpoint,))
    with zenoh.open(client_config(settings)) as sub_session, zenoh.open(client_config(settings)) as pub_session:
        subscriber = sub_session.declare_subscriber("bench/raw", on_sample)
        publisher = pub_session.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: publisher.matching_status.matching, 10, "the raw subscriber")
        started = time.perf_counter()
        put_all(publisher, payloads)
        arrived = received.wait(60)
        elapsed = time.perf_counter() - started
        subscriber.undeclare()
        publisher.undeclare()
    if not arrived:
        raise TimedOut(f"raw pub/sub delivered {count[0]} of {len(payloads)} messages in 60 s")
    return count[0] / elapsed


class StandInGenerator:
    """What the estimator asks of a robot's event generator before and while it counts the robot: its
    liveliness token, its plant, and its log (`events/log?after=SEQ`, from the payloads `sent` so far).
    Queries are answered while the benchmark polls its bus."""

    def __init__(self, bus: ZenohBus, robot: str) -> None:
        self.sent: list[tuple[int, bytes]] = []  # (last seq, payload) in the order published
        bus.token(keys.alive(robot, "eventgen"))
        serve_plant(bus, robot, load_plant("pioneer-2at"))
        bus.serve(keys.event_log(robot), self._log)

    def publish(self, publish, payload: bytes, last_seq: int) -> None:
        self.sent.append((last_seq, payload))
        publish(payload)

    def _log(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        after = int(parameters.get("after", "0"))
        return [(key, payload) for last, payload in self.sent if last > after]


def put_all(publisher: zenoh.Publisher, payloads: list[bytes]) -> None:
    """The publishing loop of both rates, so that they differ only in who receives."""
    for payload in payloads:
        publisher.put(payload)


def estimator_rate(endpoint: str, robot: str, payloads: list[bytes], total: int) -> float:
    """Events/s from the first publication until the estimator's estimate counts all `total` events."""
    with open_bus(ZenohSettings((endpoint,))) as bus:
        bus.subscribe(keys.estimate(robot, "mu"))
        wait_until(lambda: bus.alive(keys.alive(robot, "estimator")), 30, "the estimator")
        generator = StandInGenerator(bus, robot)
        publisher = bus.session.declare_publisher(keys.events(robot), congestion_control=zenoh.CongestionControl.BLOCK)
        per_payload = total // len(payloads)
        generator.publish(publisher.put, payloads[0], per_payload)  # its admission, kept out of the clock:
        wait_until(lambda: bus.poll(0.1), 30, "the first estimate")  # once verified, the log gives it
        generator.sent += [(per_payload * (k + 1), p) for k, p in enumerate(payloads[1:], start=1)]
        started = time.perf_counter()
        put_all(publisher, payloads[1:])
        counted = 0
        deadline = time.monotonic() + 120
        while counted < total and time.monotonic() < deadline:
            sample = bus.poll(0.5)
            if sample is not None:
                counted = max(counted, messages.decode("mu", sample.payload)["n_events"])
        elapsed = time.perf_counter() - started
        publisher.undeclare()
    if counted < total:
        raise TimedOut(f"the estimator counted {counted} of {robot}'s {total} events in 120 s")
    return (counted - per_payload) / elapsed


def ingest_rows() -> list[Row]:
    """Each rate is the median of INGEST_REPEATS rounds, raw and lmid interleaved, each round with robots
    of its own, after one warm-up round of each that is not counted: the estimator is a long-running
    service, and its first round pays for one-time costs (the first estimates, lazy imports) that cut it
    by a third. A round of raw pub/sub lasts a fraction of a second, so one VM stall moves a single round a
    lot: single rounds of 20 000 messages once ranged from 218 to 767 k msg/s."""
    endpoint = free_endpoint()
    events = pioneer_events("r", INGEST_EVENTS)
    rounds = [(f"s{k}", f"m{k}") for k in range(INGEST_REPEATS + 1)]
    raw, single, batched = [], [], []
    with (
        TemporaryDirectory() as state,
        processes(router_and_estimator(endpoint, ",".join(r for pair in rounds for r in pair), state)),
    ):
        for one, hundred in rounds:
            singles = [messages.encode_many("event", [{**e, "robot": one}]) for e in events]
            raw.append(raw_rate(endpoint, singles))
            single.append(estimator_rate(endpoint, one, singles, INGEST_EVENTS))
            many = [{**e, "robot": hundred} for e in events]
            batches = [messages.encode_many("event", many[k : k + 100]) for k in range(0, INGEST_EVENTS, 100)]
            batched.append(estimator_rate(endpoint, hundred, batches, INGEST_EVENTS))
    del raw[0], single[0], batched[0]  # the warm-up round: first connections, first estimates, lazy imports
    raw_median = statistics.median(raw)
    single_rate, batched_rate = statistics.median(single), statistics.median(batched)

    def spread(rates: list[float]) -> str:
        return f"median of {len(rates)}, {min(rates) / 1e3:.0f}–{max(rates) / 1e3:.0f} k"

    return [
        Row(
            "estimator ingest through zenoh, 1 event/message (ev/s)",
            Measured(single_rate, "ev/s", spread(single)),
            "raw zenoh pub/sub, same message",
            Measured(raw_median, "msg/s", spread(raw)),
            "≥ 0.9×",
            single_rate >= 0.9 * raw_median,
            higher_is_better=True,
        ),
        Row(
            "estimator ingest through zenoh, 100 events/message (ev/s)",
            Measured(batched_rate, "ev/s", spread(batched)),
            "raw zenoh pub/sub, 1 event/message",
            Measured(raw_median, "msg/s"),
            "far higher: ≥ 2×",  # 4× the single-event target; above raw alone would not be "far"
            batched_rate >= 2 * raw_median,
            higher_is_better=True,
        ),
    ]


def latency_rows() -> list[Row]:
    endpoint = free_endpoint()
    events = pioneer_events("l1", 600, seed=3)
    with (
        TemporaryDirectory() as state,
        processes(router_and_estimator(endpoint, "l1", state)),
        open_bus(ZenohSettings((endpoint,))) as bus,
    ):
        bus.subscribe(keys.estimate("l1", "mu"))
        wait_until(lambda: bus.alive(keys.alive("l1", "estimator")), 30, "the estimator")
        generator = StandInGenerator(bus, "l1")
        sent: dict[int, float] = {}
        latencies: list[float] = []
        first = messages.encode_many("event", [events[0]])
        # the estimator verifies the robot and replays its log once: keep that out
        generator.publish(lambda p: bus.publish(keys.events("l1"), p), first, 1)
        wait_until(lambda: bus.poll(0.1), 30, "the first estimate")
        next_at = time.perf_counter()
        for event in events[1:]:
            while time.perf_counter() < next_at:
                _collect(bus, sent, latencies, 0.0005)
            sent[event["seq"]] = time.perf_counter()
            generator.publish(
                lambda p: bus.publish(keys.events("l1"), p), messages.encode_many("event", [event]), event["seq"]
            )
            next_at += 0.01
        deadline = time.perf_counter() + 2
        while time.perf_counter() < deadline and sent:  # the last events' estimates, still on their way
            _collect(bus, sent, latencies, 0.01)
        if sent:  # a percentile of the events that did come would leave out the slowest
            raise TimedOut(f"{len(sent)} of {len(events) - 1} events never counted in a μ within 2 s of the last")
        echo_p50, echo_p99 = echo_round_trip(endpoint)
    pauses, longest = machine_pauses()
    p50, p99 = p50_p99(latencies)
    note = f"p50 {p50 * 1e3:.2f} ms, {len(latencies)} events"
    machine = f"p50 {echo_p50 * 1e3:.2f} ms; a bare loop paused {pauses}× > 2 ms in 5 s, longest {longest * 1e3:.0f} ms"
    return [
        Row(
            "event → μ latency at 100 ev/s, p99",
            Measured(p99, "s", note),
            "raw zenoh round trip, p99",
            Measured(echo_p99, "s", machine),
            "p99 ≤ 5 ms",
            p99 <= 0.005,
        )
    ]


def machine_pauses(seconds: float = 5.0, threshold_s: float = 0.002) -> tuple[int, float]:
    """How often, and how long at most, a spinning Python loop is kept from running: the VM's own
    scheduling stalls, which bound every p99 measured on this machine."""
    pauses, longest = 0, 0.0
    started = last = time.perf_counter()
    while last - started < seconds:
        now = time.perf_counter()
        if now - last > threshold_s:
            pauses += 1
            longest = max(longest, now - last)
        last = now
    return pauses, longest


def echo_round_trip(endpoint: str, n: int = 600, interval_s: float = 0.01) -> tuple[float, float]:
    """p50 and p99 of a raw zenoh round trip (client → router → echo process → router → client) at 100/s."""
    echo = ProcessSpec("echo", (sys.executable, "-m", "tests.benchmarks.echo", endpoint))
    with processes([echo]), zenoh.open(client_config(ZenohSettings((endpoint,)))) as session:
        replies: queue.Queue[float] = queue.Queue()
        subscriber = session.declare_subscriber("bench/echo/out", lambda _: replies.put(time.perf_counter()))
        publisher = session.declare_publisher("bench/echo/in")
        wait_until(
            lambda: any(r.ok for r in session.liveliness().get("bench/echo/alive", timeout=1.0)),
            30,
            "the echo process",
        )
        latencies = []
        for _ in range(n):
            sent = time.perf_counter()
            publisher.put(b"x" * 200)
            try:
                latencies.append(replies.get(timeout=1.0) - sent)
            except queue.Empty:
                raise TimedOut(f"the echo's reply {len(latencies) + 1} of {n} did not come within 1 s") from None
            time.sleep(max(0.0, interval_s - (time.perf_counter() - sent)))
        publisher.put(b"stop")
        subscriber.undeclare()
        publisher.undeclare()
    return p50_p99(latencies)


def _collect(bus: ZenohBus, sent: dict[int, float], latencies: list[float], timeout_s: float) -> None:
    sample = bus.poll(timeout_s)
    if sample is None:
        return
    counted = messages.decode("mu", sample.payload)["n_events"]
    now = time.perf_counter()
    for seq in [s for s in sent if s <= counted]:
        latencies.append(now - sent.pop(seq))


def _estimate_of(plant, pi_tilde: np.ndarray, seed: int, events: int = 200_000) -> dict:
    """The Π̃ message an estimator publishes after `events` events of a robot whose π̃ is `pi_tilde`:
    evidence enough for the supervisor to decide at once."""
    states, evs = MarkovRobot(plant, pi_tilde, np.random.default_rng(seed)).run(events)
    core = EstimatorCore(plant)
    columns = EventColumns(np.arange(1, events + 1), states, evs, np.zeros(events, dtype=np.int64))
    core.ingest("p1", columns)
    return core.messages(Robot("p1"), 1, 0.0, status=False)["pi_tilde"]


def policy_swap_rows(swaps: int = 1000) -> list[Row]:
    endpoint = free_endpoint()
    plant = load_plant("pioneer-2at")
    nominal = plant.nominal_pi_tilde()
    drifted = nominal.copy()
    q16 = plant.state_index["q16"]
    drifted[q16, plant.event_index["X"]], drifted[q16, plant.event_index["s"]] = 0.70, 0.25
    estimates = [_estimate_of(plant, pi, seed) for seed, pi in enumerate((drifted, nominal))]  # the optimum moves
    with (
        processes(
            [
                ProcessSpec("router", (*LMID, "router", "--listen", endpoint)),
                ProcessSpec(
                    "supervisor", (*LMID, "supervisor", "--robots", "p1", "--min-events", "0", "--connect", endpoint)
                ),
                ProcessSpec("robot", (*LMID, "robot", "--id", "p1", "--rate-hz", "1", "--connect", endpoint)),
            ]
        ),
        open_bus(ZenohSettings((endpoint,))) as bus,
    ):
        bus.subscribe(keys.policy_active("p1"))
        for agent in ("supervisor", "robot"):
            wait_until(lambda agent=agent: bus.alive(keys.alive("p1", agent)), 30, f"the {agent}")
        latencies = []
        acked = 0
        for k in range(swaps + 1):
            # each estimate follows a drift alarm on every row (its segment numbers rise), as when the
            # robot's behaviour changes: on renewed evidence the anytime-valid rule may undo its last
            # decision, where on the same evidence it keeps a sure disable for the whole run
            estimate = {**estimates[k % 2], "seq": k + 1, "segments": [k + 1] * plant.n_states}
            started = time.perf_counter()
            bus.publish(keys.estimate("p1", "pi_tilde"), messages.encode("pi_tilde", estimate))
            while True:
                sample = bus.poll(2.0)
                if sample is None:  # a p99 of the swaps that did come would leave out the slowest
                    raise TimedOut(f"estimate {k} of {swaps}: no new policy acknowledged by the robot within 2 s")
                version = messages.decode("policy_active", sample.payload)["version"]
                if version > acked:
                    acked = version
                    if k > 0:  # the first one also creates the policy: not a swap
                        latencies.append(time.perf_counter() - started)
                    break
        echo_p50, echo_p99 = echo_round_trip(endpoint)
    p50, p99 = p50_p99(latencies)
    return [
        Row(
            "policy swap, optimum-changing estimate → robot ack, p99",
            Measured(p99, "s", f"p50 {p50 * 1e3:.2f} ms, {len(latencies)}/{swaps} swaps"),
            "raw zenoh round trip, p99",
            Measured(echo_p99, "s", f"p50 {echo_p50 * 1e3:.2f} ms"),
            "p99 ≤ 20 ms",
            p99 <= 0.020,
        )
    ]


def watch_fleet(bus, robots: int, seconds: float, startup_s: float = 5.0) -> tuple[int, int]:
    """Over `seconds`, robots r1..rN: the worst backlog (head − counted) after start-up, and the
    events counted in all."""
    ids = [f"r{k}" for k in range(1, robots + 1)]
    bus.subscribe("lmid/*/estimate/mu")
    bus.subscribe("lmid/*/events/head")
    counted, heads, worst = dict.fromkeys(ids, 0), dict.fromkeys(ids, 0), 0
    started = time.monotonic()
    while time.monotonic() - started < seconds:
        sample = bus.poll(0.1)
        while sample is not None:
            robot = keys.robot_of(sample.key)
            if sample.key.endswith("/mu"):
                counted[robot] = max(counted[robot], messages.decode("mu", sample.payload)["n_events"])
            else:
                heads[robot] = max(heads[robot], messages.decode("head", sample.payload)["seq"])
            sample = bus.poll(0)
        if time.monotonic() - started > startup_s:
            worst = max([worst] + [heads[r] - counted[r] for r in ids])
    return worst, sum(counted.values())


def fleet_rows(robots: int = 16, rate_hz: float = 200.0, seconds: float = 20.0) -> list[Row]:
    endpoint = free_endpoint()
    with TemporaryDirectory() as state:
        config = UpConfig(
            robots=robots, rate_hz=rate_hz, listen=endpoint, state_dir=Path(state), publish_interval_s=0.05
        )
        (Path(state) / "logs").mkdir()
        with processes(plan_processes(config)), open_bus(ZenohSettings((endpoint,))) as bus:
            worst_lag, total = watch_fleet(bus, robots, seconds)
    achieved = total / seconds / robots
    note = f"{achieved:.0f} ev/s/robot counted, {total} events"
    return [
        Row(
            f"{robots} Markov robots at {rate_hz:g} ev/s: worst backlog (events)",
            Measured(float(worst_lag), " ev", note),
            "one second of events",
            Measured(rate_hz, " ev"),
            "no backlog",
            worst_lag <= rate_hz,
        )
    ]
