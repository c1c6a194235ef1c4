"""Benchmarks of a deployed estimator shard: the cost of TLS + access control, and 1000 robots on one shard.

- `tls-acl`: the estimator's ingest (1 event/message, as fast as one publisher can put) and the event
  → μ latency at 100 ev/s, each on plain TCP and on the deployment's mutual TLS + usrpwd + default-deny
  ACL (configs from `lmid deploy render`), in the same run; the plain figure is the baseline.
- `shard`: one estimator shard holding 1000 robots at 10 ev/s each, fed by a load generator that
  replays pre-made events for all 1000 ids from one process. The generator acts as the robots'
  event generator (over TLS, the identity `eventgen-1` of the benchmark's fleet): it declares their
  liveliness tokens, answers their `plant` and `events/log` gets, and sends each robot's events on a
  fixed schedule. The backlog is what the schedule has sent minus what the shard's batches (μ of every
  robot with news, one message per tick) say is counted, sampled every 0.1 s; the latency of an event
  runs from its scheduled send time to the first batch that counts it, so a generator that falls
  behind its schedule makes the figure worse, not better. The observer also records when each robot's
  rule input (a batch entry with evidence) reaches it, as it would the supervisor: the longest gap per
  robot is issue 24's "the supervisor hears every robot at least once a second".

  `LMID_SHARD_ADMITTED=1` starts the shard from a checkpoint that holds every robot, as a restarted
  shard, for when live admission of every robot does not finish on a loaded machine
  (`LMID_SHARD_ADMIT_S`, 120 s by default, is how long a round waits for it).

- `shard-floor`: the same load through a relay in the shard's place, which estimates nothing and
  answers each event with one μ-sized message: what the transport, the load generator and the
  observer alone cost on this machine, the least any estimator shard could need.

    python -m tests.benchmarks.shard feed SETTINGS.json     (the load generator, run by the rows)
    python -m tests.benchmarks.shard relay ENDPOINT         (the relay of `shard-floor`)
    python -m tests.benchmarks.shard backlog                (a backlogged 1000-robot shard in one process)
"""

from __future__ import annotations

import json
import math
import os
import queue
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory

import msgpack
import numpy as np
import yaml
import zenoh

from agents.common.runtime import PARENT_ENV, ZenohSettings, client_config, follow_parent
from agents.deployment.children import Children, ProcessSpec
from agents.deployment.deploy import make_certs, render
from agents.processes.estimator import checkpoint_path
from estimator import checkpoint
from estimator.service import EstimatorCore
from protocol import keys, messages
from protocol.fleet import load_fleet
from protocol.keys import Robot
from protocol.plant_io import load_plant, plant_fingerprint, plant_to_mapping
from tests.benchmarks.harness import Measured, Row, p50_p99
from tests.integration.processes import LMID, TimedOut, free_endpoint
from tests.support.events import events_from

PLANT = load_plant("pioneer-2at")
INGEST_EVENTS = 100_000
INGEST_ROUNDS = 3  # after one warm-up round, not counted
LATENCY_EVENTS = 300
LATENCY_ROUNDS = 2
SHARD_ROBOTS = 1000
SHARD_RATE_HZ = 10.0
SHARD_SECONDS = 30.0
WARM_UP_S = 3.0
ADMIT_S = float(os.environ.get("LMID_SHARD_ADMIT_S", 120))  # how long a round waits for every robot's admission
ADMITTED = os.environ.get("LMID_SHARD_ADMITTED") == "1"  # the shard starts with every robot (see `deployment`)
GENERATOR = "eventgen-1"  # the load generator's process name in the shard rows (batched, as generators send)
TICK_S = 0.01  # a generator process's tick: one batch of all its robots' new events
HEAD_INTERVAL_S = 0.5  # as a generator announces each robot's head
BURST_S = 0.001  # the load generator sleeps at most once a millisecond: a sleep per event cost it more than the put


@dataclass(frozen=True)
class Setup:
    """How every process of one round reaches the router: plain TCP, or the rendered TLS configs."""

    endpoint: str
    deploy: Path | None = None  # None: plain TCP
    pids: dict[str, int] = field(default_factory=dict)  # router and estimator

    def argv(self, identity: str) -> tuple[str, ...]:
        if self.deploy is None:
            return ("--connect", self.endpoint)
        return ("--config", str(self.deploy / f"{identity}.json5"))

    def settings(self, identity: str) -> ZenohSettings:
        if self.deploy is None:
            return ZenohSettings((self.endpoint,), connect_timeout_s=30)
        return ZenohSettings(config_file=self.deploy / f"{identity}.json5", connect_timeout_s=30)

    def router(self) -> ProcessSpec:
        extra = () if self.deploy is None else ("--config", str(self.deploy / "router-bench.json5"))
        return ProcessSpec("router", (*LMID, "router", "--listen", self.endpoint, *extra))


@contextmanager
def deployment(
    robots: list[str], secure: bool, folder: Path, listed: bool = True, relay: bool = False, admitted: bool = False
) -> Iterator[Setup]:
    """A router and one estimator shard for `robots`, plain or with the rendered TLS + ACL configs; with
    `listed` false the shard takes every robot ('*'), as one subscription (see `shard_rows`); with
    `relay` (plain TCP only) the shard is `relay`, which estimates nothing (see `floor_rows`); with
    `admitted`, the shard starts from a checkpoint that holds every robot with nothing counted, as a
    restarted shard does, so it asks every log at once instead of admitting the robots one by one."""
    port = free_endpoint().rsplit(":", 1)[1]
    endpoint = f"tls/127.0.0.1:{port}" if secure else f"tcp/127.0.0.1:{port}"
    setup = Setup(endpoint)
    if secure:
        fleet_file = folder / "fleet.yaml"
        fleet_file.write_text(yaml.safe_dump({
            "fleet": "bench", "usrpwd": True,
            "hosts": [{"name": "bench", "listen": [endpoint], "state_dir": str(folder / "state"),
                       "robots_per_process": len(robots)}],
            "robots": [{"id": r, "host": "bench"} for r in robots],
            "estimators": [{"name": "bench", "host": "bench", "robots": robots}],
            "observers": [{"name": "bench", "host": "bench"}],
        }))  # fmt: skip
        fleet = load_fleet(fleet_file)
        make_certs(fleet, folder / "deploy")
        render(fleet, folder / "deploy", folder / "deploy", folder / "deploy", "lmid")
        setup = Setup(endpoint, folder / "deploy")
    selection = ",".join(robots) if listed else "*"
    if admitted:
        core = EstimatorCore(PLANT)
        for robot in robots:
            core.track(robot)
        (folder / "estimator").mkdir(parents=True, exist_ok=True)
        checkpoint.save(checkpoint_path(folder / "estimator", PLANT), plant_fingerprint(PLANT), core.state())
    estimator = (*LMID, "estimator", "--robots", selection, "--state-dir", str(folder / "estimator"),
                 *setup.argv("estimator-bench"))  # fmt: skip
    if relay:
        estimator = (sys.executable, "-m", "tests.benchmarks.shard", "relay", setup.endpoint, "--batched")
    children = Children(folder)
    try:
        for spec in (setup.router(), ProcessSpec("estimator", estimator)):
            children.start(spec)
        setup.pids.update({spec.name: process.pid for spec, process in children.running})
        yield setup
    finally:
        children.stop()


def cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per kind of thread of a process so far: the main thread ("main"), zenoh's runtime
    threads, Python's helper threads, each kind by its name without its number."""
    used: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            name = "main" if task.name == str(pid) else (task / "comm").read_text().strip().rstrip("0123456789-")
        except OSError:  # the thread ended meanwhile
            continue
        used[name] = used.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return used


# -- the load generator (its own process) ----------------------------------------------------------------


def feed(settings_path: Path) -> None:
    """Act as the event generator of many robots; send their pre-made events when told to go."""
    follow_parent()  # a benchmark that dies takes its load generator with it
    spec = json.loads(settings_path.read_text())
    robots, n, rate = spec["robots"], spec["events"], spec["rate_hz"]
    rng = np.random.default_rng(spec["seed"])
    # event 1 of each robot is its admission: the shard replays it from our log once it counts the robot
    payloads = {r: [messages.encode_many("event", [e]) for e in events_from(PLANT, r, rng, n + 1)] for r in robots}
    sent = dict.fromkeys(robots, 1)
    asked: set[str] = set()
    plant = plant_to_mapping(PLANT)
    settings = ZenohSettings(tuple(spec["connect"]), Path(spec["config"]) if spec["config"] else None, 30)

    def replay(query: zenoh.Query, robot: str) -> None:
        asked.add(robot)
        params = dict(p.split("=") for p in str(query.parameters).split(";") if "=" in p)
        after = int(params.get("after", 0))
        done = payloads[robot][after : sent[robot]]
        for k in range(0, len(done), 2000):
            query.reply(keys.event_log(robot), _array(done[k : k + 2000]))
        query.drop()

    gen = spec.get("gen")  # batched: act as this generator process, one message per tick for all robots
    ticks = _ticks(payloads, rate, gen) if gen else []
    with zenoh.open(client_config(settings)) as session:
        kept = []
        for r in robots:
            answer, key = messages.encode("plant", {"robot": r, "plant": plant}), keys.plant(r)
            kept.append(session.liveliness().declare_token(keys.alive(r, "eventgen")))
            if gen:
                kept.append(session.liveliness().declare_token(keys.alive_generator(r, gen)))
            kept.append(session.declare_queryable(key, lambda q, a=answer, k=key: _answer(q, k, a)))
            kept.append(session.declare_queryable(keys.event_log(r), lambda q, r=r: replay(q, r)))
        publishers = {
            r: session.declare_publisher(keys.events(r), congestion_control=zenoh.CongestionControl.BLOCK)
            for r in robots
        }
        heads = {r: session.declare_publisher(keys.event_head(r)) for r in robots}
        deadline = time.monotonic() + spec.get("admit_s", 120)
        while len(asked) < len(robots) and time.monotonic() < deadline:  # heads until the shard asks our log
            for r in robots:
                if r not in asked:
                    head = {"robot": r, "seq": 1, "t": time.time(), "state": PLANT.state_names[PLANT.initial]}
                    heads[r].put(messages.encode("head", head))
            time.sleep(0.3)  # a generator's head interval, shortened
        print(json.dumps({"ready": len(asked)}), flush=True)
        line = sys.stdin.readline()
        if not line.strip():  # the round was called off
            return
        start = float(line)
        if gen:
            batch_publisher = session.declare_publisher(
                keys.generator_events(gen), congestion_control=zenoh.CongestionControl.BLOCK
            )
            lag = _send_ticks(batch_publisher, heads, ticks, sent, start)
            batch_publisher.undeclare()
        else:
            lag = _send(publishers, payloads, sent, start, rate)
        print(json.dumps({"done": True, "worst_lag_s": lag}), flush=True)
        sys.stdin.readline()  # stay until told to leave: the shard may still ask for replays
        for entity in [*kept, *publishers.values(), *heads.values()]:
            entity.undeclare()


def relay(endpoint: str, batched: bool) -> None:
    """The transport without the estimator: take every robot's events as a shard does (one wildcard
    FIFO subscription, each admitted robot's key declared) and answer with μ-sized messages that say
    how many of each robot's events came: one per event payload on the robot's μ key, or (`batched`)
    one per generator batch, a shard batch of every robot in it. A robot is admitted at its first
    head, by one get of its log, as a shard's first replay."""
    follow_parent()
    n = PLANT.n_states
    shape = {"v": messages.SCHEMA_VERSION, "plant": PLANT.name, "states": list(PLANT.state_names),
             "mu": [0.5] * n, "mu_supervised": [0.5] * n, "policy": 0}  # fmt: skip
    with zenoh.open(client_config(ZenohSettings((endpoint,), connect_timeout_s=30))) as session:
        events = keys.generator_events(None) if batched else keys.robot_pattern(None, "events", "**")[0]
        feed = session.declare_subscriber(events, zenoh.handlers.FifoChannel(65_536))
        if batched:
            admitted = _Admitted(session)
            _heads = session.declare_subscriber(keys.robot_pattern(None, "events", "head")[0], admitted.on_head)
            out = session.declare_publisher(keys.shard_batch("relay"))
            while True:  # until the benchmark stops this process
                _relay_batch(feed.recv(), admitted, out, n)
        counted: dict[str, int] = {}
        publishers, declared = {}, []
        while True:
            sample = feed.recv()
            key = str(sample.key_expr)
            robot = keys.robot_of(key)
            if key.endswith("/head"):
                if robot not in counted:
                    counted[robot] = _log_size(session, robot)
                    declared += [session.declare_keyexpr(keys.events(robot)), session.declare_keyexpr(key)]
                    publishers[robot] = session.declare_publisher(keys.estimate(Robot(robot), "mu"))
                else:
                    continue
            elif robot in counted:
                counted[robot] += 1  # the load generator sends one event per payload
            else:
                continue
            message = {**shape, "robot": robot, "n_events": counted[robot], "t": time.time()}
            publishers[robot].put(msgpack.packb(message))


class _Admitted:
    """The batched relay's robots: admitted at their first head, by a thread that gets each one's log
    (a get inside zenoh's callback would wait on the thread that must deliver its reply)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.counted: dict[str, int] = {}
        self.lock = threading.Lock()
        self.heads: queue.SimpleQueue[str] = queue.SimpleQueue()
        threading.Thread(target=self._admit, daemon=True).start()

    def on_head(self, sample: zenoh.Sample) -> None:
        robot = keys.robot_of(str(sample.key_expr))
        if robot not in self.counted:
            self.heads.put(robot)

    def _admit(self) -> None:
        while True:
            robot = self.heads.get()
            if robot not in self.counted:
                size = _log_size(self.session, robot)
                with self.lock:
                    self.counted[robot] = size


def _log_size(session: zenoh.Session, robot: str) -> int:
    replies = session.get(keys.event_log(robot), consolidation=zenoh.ConsolidationMode.NONE)
    return sum(len(msgpack.unpackb(r.ok.payload.to_bytes())) for r in replies if r.ok)


def _relay_batch(sample: zenoh.Sample, admitted: _Admitted, out: zenoh.Publisher, n: int) -> None:
    """One generator batch: its admitted robots counted, and one batch back with each one's count and a
    μ-sized vector."""
    batch = msgpack.unpackb(sample.payload.to_bytes())
    counted = admitted.counted
    with admitted.lock:
        robots = [r for r in batch["robots"] if r in counted]
        for robot in robots:
            counted[robot] += len(msgpack.unpackb(batch["robots"][robot]))
        n_events = [counted[r] for r in robots]
    if robots:
        mu = [[0.5] * n] * len(robots)
        message = {"t": time.time(), "robots": robots, "n_events": n_events, "decide": [], "mu": mu,
                   "mu_supervised": mu}  # fmt: skip
        out.put(msgpack.packb(message))


def _answer(query: zenoh.Query, key: str, payload: bytes) -> None:
    """Reply, then finish the query at once: the asker's get completes now, not at its timeout."""
    query.reply(key, payload)
    query.drop()


def _array(payloads: list[bytes]) -> bytes:
    """Single-event payloads (maps) as one msgpack array of maps, as the event log replies."""
    return msgpack.packb([msgpack.unpackb(p) for p in payloads])


def send_time(start: float, rate: float, robots: int, index: int, seq: int) -> float:
    """When robot number `index` sends event `seq` (from 2; 1 was its admission): robots spread evenly
    within each period."""
    return start + (seq - 2 + index / robots) / rate


def _ticks(payloads: dict[str, list[bytes]], rate: float, gen: str) -> list[tuple[float, bytes, dict[str, int]]]:
    """The schedule as a generator process sends it: per TICK_S, one batch of every event that fell due in
    it (an entry per robot: its events as an array), as (due, payload, robot → events sent so far)."""
    robots = list(payloads)
    due: dict[int, dict[str, list[int]]] = {}
    for i, robot in enumerate(robots):
        for k in range(1, len(payloads[robot])):
            tick = math.ceil((send_time(0.0, rate, len(robots), i, k + 1)) / TICK_S - 1e-9)
            due.setdefault(tick, {}).setdefault(robot, []).append(k)
    out = []
    for tick in sorted(due):
        entries = {r: _array([payloads[r][k] for k in ks]) for r, ks in due[tick].items()}
        for payload in messages.encode_batches("event_batch", gen, tick * TICK_S, entries):
            out.append((tick * TICK_S, payload, {r: ks[-1] + 1 for r, ks in due[tick].items()}))
    return out


def _send_ticks(publisher, heads: dict, ticks: list, sent: dict, start: float) -> float:
    """Put each tick's batch at its time (never early), and every robot's head every HEAD_INTERVAL_S, as
    a generator process does; the worst lag behind the schedule."""
    worst, next_head = 0.0, start
    for due, payload, counts in ticks:
        now = time.time()
        if now < start + due:
            time.sleep(start + due - now)
        else:
            worst = max(worst, now - start - due)
        publisher.put(payload)
        sent.update(counts)
        if time.time() >= next_head:
            for robot, head in heads.items():
                message = {
                    "robot": robot,
                    "seq": sent[robot],
                    "t": time.time(),
                    "state": PLANT.state_names[PLANT.initial],
                }
                head.put(messages.encode("head", message))
            next_head += HEAD_INTERVAL_S
    return worst


def _send(publishers: dict, payloads: dict, sent: dict, start: float, rate: float) -> float:
    """Put every robot's events on schedule (rate 0: as fast as possible), each at its time or up to
    `BURST_S` after it (which counts against the latencies, measured from the schedule); the worst lag
    behind it."""
    robots = list(publishers)
    if rate <= 0:
        time.sleep(max(0.0, start - time.time()))
        for r in robots:
            put = publishers[r].put
            for payload in payloads[r][1:]:
                put(payload)
            sent[r] = len(payloads[r])
        return 0.0
    order = [(send_time(start, rate, len(robots), i, k + 1), r, k) for i, r in enumerate(robots)
             for k in range(1, len(payloads[r]))]  # fmt: skip
    order.sort()
    worst = 0.0
    for due, robot, k in order:
        now = time.time()
        if now < due:  # wake a little after it: what fell due meanwhile goes out in one burst, late, never early
            time.sleep(due - now + BURST_S)
        else:
            worst = max(worst, now - due)
        publishers[robot].put(payloads[robot][k])
        sent[robot] = k + 1
    return worst


# -- measuring ------------------------------------------------------------------------------------------------


class NotAdmitted(TimedOut):
    """The shard did not admit every robot of a round in time."""


class Feeder:
    def __init__(
        self, setup: Setup, robots: list[str], events: int, rate_hz: float, folder: Path, gen: str | None = None
    ) -> None:
        spec = {
            "gen": gen,
            "robots": robots,
            "events": events,
            "rate_hz": rate_hz,
            "seed": 7,
            "connect": [setup.endpoint],
            "config": str(setup.deploy / "eventgen-1.json5") if setup.deploy else "",
            "admit_s": ADMIT_S,
        }
        path = folder / f"feed-{time.monotonic_ns()}.json"
        path.write_text(json.dumps(spec))  # fmt: skip
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.benchmarks.shard", "feed", str(path)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env={**os.environ, PARENT_ENV: str(os.getpid())},
        )  # fmt: skip
        ready = json.loads(self.process.stdout.readline())
        if ready.get("ready") != len(robots):
            self.close()
            raise NotAdmitted(
                f"not measured: the shard admitted {ready.get('ready')} of {len(robots)} robots in {ADMIT_S:g} s"
            )

    def go(self, start: float) -> None:
        self.process.stdin.write(f"{start}\n")
        self.process.stdin.flush()

    def done(self) -> dict:
        return json.loads(self.process.stdout.readline())

    def close(self) -> None:
        self.process.stdin.write("\n")
        self.process.stdin.close()
        self.process.wait(30)


def _listed(column: bytes | list[int]) -> list[int]:
    """A shard batch's int column, packed (`protocol.batches`) or, from the relay, a list."""
    return np.frombuffer(column, dtype="<i8").tolist() if isinstance(column, bytes) else column


class Counted:
    """What the shard's messages say is counted per robot, and when each event first was: its batches
    (`lmid/shard/*/estimate/batch`, μ of every robot with news), or the per-robot μ keys (the relay's);
    and when each robot's rule input (a batch entry with evidence) reached this observer, subscribed as
    the supervisor is."""

    def __init__(self, session: zenoh.Session, robots: list[str]) -> None:
        self.index = {r: i for i, r in enumerate(robots)}
        self.counted = dict.fromkeys(robots, 0)
        self.arrived: list[tuple[float, str, int]] = []  # (when, robot, n_events) of each μ that counted more
        self.heard: dict[str, list[float]] = {r: [] for r in robots}  # when each robot's rule input came
        self.batches: list[tuple[float, float]] = []  # (the shard's clock at publishing, arrival) per batch
        self.lock = threading.Lock()
        self.subscribers = [
            session.declare_subscriber("lmid/*/estimate/mu", self._on_mu),
            session.declare_subscriber(keys.shard_pattern(None)[0], self._on_batch),
        ]

    def _on_mu(self, sample: zenoh.Sample) -> None:
        now = time.time()
        robot = str(sample.key_expr).split("/")[1]
        n = msgpack.unpackb(sample.payload.to_bytes())["n_events"]
        with self.lock:
            self._count(now, robot, n)

    def _on_batch(self, sample: zenoh.Sample) -> None:
        now = time.time()
        batch = msgpack.unpackb(sample.payload.to_bytes())
        robots = batch["robots"]
        n_events, decide = (_listed(batch[name]) for name in ("n_events", "decide"))
        with self.lock:
            self.batches.append((batch["t"], now))
            for robot, n in zip(robots, n_events, strict=True):
                self._count(now, robot, n)
            for k in decide:
                if robots[k] in self.heard:
                    self.heard[robots[k]].append(now)

    def _count(self, now: float, robot: str, n: int) -> None:
        if n > self.counted.get(robot, n):
            self.arrived.append((now, robot, n))
            self.counted[robot] = n

    def gaps(self, start: float, end: float) -> list[float]:
        """Per robot, the longest it went without its rule input between `start` and `end`."""
        with self.lock:
            heard = {r: list(times) for r, times in self.heard.items()}
        out = []
        for times in heard.values():
            inside = [t for t in times if start <= t <= end]
            out.append(float(np.max(np.diff([start, *inside, end]))))
        return out

    def ticks(self, start: float, end: float) -> tuple[float, float]:
        """Between `start` and `end`: the longest time between two batches by the shard's own clock (its
        longest tick), and the 99th percentile of a batch's delivery (arrival minus publishing)."""
        with self.lock:
            inside = [(t, arrived) for t, arrived in self.batches if start <= t <= end]
        if len(inside) < 2:
            return float("nan"), float("nan")
        published = [t for t, _ in inside]
        return float(np.max(np.diff(published))), float(np.percentile([a - t for t, a in inside], 99))

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()

    def reached(self, total: int) -> float | None:
        """When the μ messages first said `total` events were counted, over every robot."""
        with self.lock:
            arrived = list(self.arrived)
        counted = dict.fromkeys(self.counted, 0)
        for when, robot, n in arrived:
            counted[robot] = n
            if sum(counted.values()) >= total:
                return when
        return None

    def total(self) -> int:
        with self.lock:
            return sum(self.counted.values())

    def latencies(self, start: float, rate: float, skip_s: float) -> list[float]:
        """Per event: first μ counting it minus its scheduled send time (events sent after `skip_s`)."""
        done = dict.fromkeys(self.counted, 1)  # event 1 was each robot's admission, before the clock started
        out = []
        with self.lock:
            arrived = list(self.arrived)
        n_robots = len(self.index)
        for when, robot, n in arrived:
            for seq in range(done[robot] + 1, n + 1):
                sent = send_time(start, rate, n_robots, self.index[robot], seq)
                if sent - start >= skip_s:
                    out.append(when - sent)
            done[robot] = n
        return out


def run_round(
    setup: Setup, robots: list[str], events: int, rate: float, folder: Path, skip_s: float = 0.5, gen: str | None = None
) -> dict:
    """One feeding round: ingest rate (rate 0) or latencies and backlog (scheduled); with `gen`, the load
    generator sends as generator process `gen` does, one batch per tick (`_ticks`)."""
    feeder = Feeder(setup, robots, events, rate, folder, gen)
    total = (events + 1) * len(robots)
    try:
        with zenoh.open(client_config(setup.settings("observer-bench"))) as session:
            counted = Counted(session, robots)
            time.sleep(0.5)  # not a synchronisation: lets the subscription reach the router before events flow
            start = time.time() + 1.0
            feeder_before, observer_before = cpu_s(feeder.process.pid), time.process_time()
            feeder.go(start)
            backlog: list[tuple[float, int]] = []
            deadline = start + (events / rate if rate else 0) + 120
            while counted.total() < total and time.time() < deadline:
                now = time.time()
                if rate and now > start:
                    scheduled = sum(1 + min(events, max(0, int((now - start) * rate - i / len(robots)) + 1))
                                    for i in range(len(robots)))  # fmt: skip
                    backlog.append((now - start, scheduled - counted.total()))
                time.sleep(0.1)
            finished = time.time()
            report = feeder.done()
            cpu = {
                "feeder": cpu_s(feeder.process.pid) - feeder_before,
                "observer": time.process_time() - observer_before,
            }
            counted.close()
        if counted.total() < total:  # a rate or a percentile of the events that came would leave out the rest
            raise TimedOut(f"the shard counted {counted.total()} of {total} events in {deadline - start:.0f} s")
        reached = counted.reached(total)
        elapsed = (reached if reached is not None else finished) - start
        send_end = start + events / rate if rate else finished
        gaps = counted.gaps(start + skip_s, min(finished, send_end))
        ticks = counted.ticks(start + skip_s, min(finished, send_end))
        return {"counted": counted.total(), "total": total, "elapsed": elapsed, "backlog": backlog, "cpu_s": cpu,
                "latencies": counted.latencies(start, rate, skip_s) if rate else [], "gaps": gaps, "ticks": ticks,
                **report}  # fmt: skip
    finally:
        feeder.close()


def tls_acl_rows() -> list[Row]:
    """Both deployments run side by side and their rounds alternate, plain then TLS, so that a stall of
    the machine falls on both alike: per variant the ingest rate is the median of INGEST_ROUNDS rounds
    (each with a robot of its own) after a warm-up round; then the latency rounds, alternating too."""
    ingest_robots = [f"i{k}" for k in range(INGEST_ROUNDS + 1)]
    latency_robots = [f"l{k}" for k in range(LATENCY_ROUNDS)]
    rates: dict[bool, list[float]] = {False: [], True: []}
    latencies: dict[bool, list[float]] = {False: [], True: []}
    with (
        TemporaryDirectory() as plain_dir,
        TemporaryDirectory() as tls_dir,
        deployment([*ingest_robots, *latency_robots], False, Path(plain_dir)) as plain_setup,
        deployment([*ingest_robots, *latency_robots], True, Path(tls_dir)) as tls_setup,
    ):
        setups = {False: (plain_setup, Path(plain_dir)), True: (tls_setup, Path(tls_dir))}
        for k, robot in enumerate(ingest_robots):
            for secure, (setup, folder) in setups.items():
                result = run_round(setup, [robot], INGEST_EVENTS, 0.0, folder)
                if k:  # the first round of each is the warm-up
                    rates[secure].append(result["counted"] / result["elapsed"])
        for robot in latency_robots:
            for secure, (setup, folder) in setups.items():
                latencies[secure] += run_round(setup, [robot], LATENCY_EVENTS, 100.0, folder)["latencies"]
    plain, tls = statistics.median(rates[False]), statistics.median(rates[True])
    (plain_p50, plain_p99), (tls_p50, tls_p99) = p50_p99(latencies[False]), p50_p99(latencies[True])
    plain_rates, tls_rates = rates[False], rates[True]

    def spread(rates: list[float]) -> str:
        return f"median of {len(rates)}, {min(rates) / 1e3:.0f}–{max(rates) / 1e3:.0f} k"

    return [
        Row(
            "ingest over TLS + usrpwd + ACL, 1 event/message (ev/s)",
            Measured(tls, "ev/s", spread(tls_rates)),
            "the same over plain TCP",
            Measured(plain, "ev/s", spread(plain_rates)),
            "cost reported",
            None,
            higher_is_better=True,
        ),
        Row(
            "event → μ over TLS + usrpwd + ACL at 100 ev/s, p99",
            Measured(tls_p99, "s", f"p50 {tls_p50 * 1e3:.2f} ms"),
            "the same over plain TCP",
            Measured(plain_p99, "s", f"p50 {plain_p50 * 1e3:.2f} ms"),
            "cost reported",
            None,
        ),
    ]


def shard_rows() -> list[Row]:
    """The batched floor first (`floor_rows`), then the shard in the same run, and the whole pipeline's CPU
    per event (shard or relay, router, load generator, observer) of each beside the other."""
    floor, floor_pipeline = _shard_rows(relay=True)
    rows, pipeline = _shard_rows(relay=False)
    if floor_pipeline is None or pipeline is None:
        return [*floor, *rows]
    ratio_row = Row(
        f"the whole pipeline at {len(_robots())} robots × {SHARD_RATE_HZ:g} ev/s: CPU per event (shard, router, load "
        "generator, observer)",
        Measured(pipeline * 1e-6, "s"),
        "the same with the relay in the shard's place (the batched floor), this run",
        Measured(floor_pipeline * 1e-6, "s"),
        "≤ 2× the floor",
        pipeline <= 2 * floor_pipeline,
    )
    return [*floor, *rows, ratio_row]


def floor_rows() -> list[Row]:
    """`shard_rows` with the relay in the estimator's place: the transport's cost alone."""
    return _shard_rows(relay=True)[0]


def _robots() -> list[str]:
    return [f"b{k}" for k in range(1, int(os.environ.get("LMID_SHARD_ROBOTS", SHARD_ROBOTS)) + 1)]


def _shard_rows(relay: bool) -> tuple[list[Row], float | None]:
    """One shard subscribed to every robot ('*', one subscription), over plain TCP: an estimator given an
    explicit list subscribes once per robot, and `agents.common.bus` gives every such subscription a waiter
    thread of its own (3079 threads for 1010 robots, which stalled this 2-core VM: see docs/deploy.md).
    The baseline round feeds 10 other robots of the same shard first (c1..c10, also at 10 ev/s): the
    same path with a hundredth of the load. CPU seconds of the estimator and the router over the
    measured round give the capacity model its costs per event."""
    robots = _robots()
    few = [f"c{k}" for k in range(1, 11)]
    events = int(SHARD_SECONDS * SHARD_RATE_HZ)
    shard = "relay (no estimation)" if relay else "shard"
    with (
        TemporaryDirectory() as folder,
        deployment(robots + few, False, Path(folder), listed=False, relay=relay, admitted=ADMITTED) as setup,
    ):
        baseline = run_round(setup, few, int(10 * SHARD_RATE_HZ), SHARD_RATE_HZ, Path(folder), gen=GENERATOR)
        before = {name: cpu_s(pid) for name, pid in setup.pids.items()}
        threads_before = thread_cpu_s(setup.pids["estimator"])
        try:
            result = run_round(setup, robots, events, SHARD_RATE_HZ, Path(folder), WARM_UP_S, gen=GENERATOR)
        except NotAdmitted as exc:
            return [Row(f"one {shard}, {len(robots)} robots at {SHARD_RATE_HZ:g} ev/s", Measured(None, "", str(exc)),
                        "one second of events", Measured(len(robots) * SHARD_RATE_HZ, " ev"), "no growing backlog",
                        False, timed_out=True)], None  # fmt: skip
        used = {name: cpu_s(pid) - before[name] for name, pid in setup.pids.items()}
        threads = {k: v - threads_before.get(k, 0.0) for k, v in thread_cpu_s(setup.pids["estimator"]).items()}
    backlog = [b for t, b in result["backlog"] if t >= WARM_UP_S]
    third = max(1, len(backlog) // 3)
    early, late = statistics.mean(backlog[:third]), statistics.mean(backlog[-third:])
    p50, p99 = p50_p99(result["latencies"])
    base_p50, base_p99 = p50_p99(baseline["latencies"])
    second = len(robots) * SHARD_RATE_HZ
    used.update(result["cpu_s"])  # the load generator's and this observer's, over the same round
    per_event = {name: seconds / result["counted"] * 1e6 for name, seconds in used.items()}
    cores = len(os.sched_getaffinity(0))
    budget = cores / second * 1e6  # CPU µs the machine has per event at this rate
    busiest = sorted(threads.items(), key=lambda item: -item[1])[:4]
    split = ", ".join(f"{name} {seconds / result['counted'] * 1e6:.0f}" for name, seconds in busiest)
    note = (f"mean {early:.0f} in the first third, {late:.0f} in the last; {result['counted']} of {result['total']} "
            f"counted; generator at most {result['worst_lag_s'] * 1e3:.0f} ms behind its schedule; CPU per event: "
            f"{shard} {per_event['estimator']:.0f} µs ({split}), router {per_event['router']:.0f} µs, load generator "
            f"{per_event['feeder']:.0f} µs, this observer of every μ {per_event['observer']:.0f} µs; "
            f"{cores} cores give {budget:.0f} µs per event at {second:.0f} ev/s")  # fmt: skip
    pipeline = sum(per_event[name] for name in ("estimator", "router", "feeder", "observer"))
    return [
        Row(
            f"one {shard}, {len(robots)} robots at {SHARD_RATE_HZ:g} ev/s: worst backlog (events)",
            Measured(float(max(backlog)), " ev", note),
            "one second of events",
            Measured(second, " ev"),
            "no growing backlog",
            # keeping up: the last third's backlog no larger than the first's (with slack for noise), and
            # under one second of events; a plateau 18 s behind is not keeping up, though it does not grow
            late <= max(early, second * 0.1) * 1.5 and late <= second and result["counted"] == result["total"],
        ),
        Row(
            f"one {shard}, {len(robots)} robots at {SHARD_RATE_HZ:g} ev/s: event → μ p99",
            Measured(p99, "s", f"p50 {p50 * 1e3:.1f} ms, {len(result['latencies'])} events"),
            f"the same {shard}, 10 robots fed",
            Measured(base_p99, "s", f"p50 {base_p50 * 1e3:.1f} ms"),
            "p99 ≤ 50 ms",
            p99 <= 0.050,
        ),
        Row(
            f"one {shard}, {len(robots)} robots at {SHARD_RATE_HZ:g} ev/s: the {shard}'s CPU per event",
            Measured(per_event["estimator"] * 1e-6, "s", "the split is in the backlog row's note"),
            f"what {cores} cores give per event at {second:.0f} ev/s",
            Measured(budget * 1e-6, "s"),
            "cost reported" if relay else "≤ 40 µs",
            None if relay else per_event["estimator"] <= 40,
        ),
        *([] if relay else [_heard_row(len(robots), result["gaps"], result["ticks"])]),
    ], pipeline


def _heard_row(robots: int, gaps: list[float], ticks: tuple[float, float]) -> Row:
    """How often the supervisor hears each robot (issue 24): per robot, the longest it went without its rule
    input reaching a subscriber of the batches, as the supervisor is one, over the measured round; beside
    it the shard's longest time between two batches (by its clock) and the batches' delivery p99."""
    worst, median = max(gaps), statistics.median(gaps)
    longest_tick, delivery = ticks
    note = f"median robot's longest {median:.2f} s; batches at most {longest_tick:.2f} s apart"
    note += f", delivered in {delivery * 1e3:.0f} ms p99"
    return Row(
        f"one shard, {robots} robots at {SHARD_RATE_HZ:g} ev/s: longest a robot's rule input was not heard",
        Measured(worst, "s", note),
        "the target",
        Measured(1.0, "s"),
        "every robot at least once a second",
        worst <= 1.0,
    )


def backlog(robots: int = SHARD_ROBOTS, seconds: float = 6.0) -> None:
    """A backlogged shard in one process, the thread's CPU time as its clock: `seconds` of events of
    `robots` at 10 ev/s already queued, handed over DRAIN_BEFORE_TICK + 1 a tick as the runtime does, on
    the in-memory bus. Prints its tick times and, per robot, the longest time between two batch entries
    with its rule input: what the supervisor would hear from a shard that has a core of its own."""
    from agents.common.bus import Sample
    from agents.common.runtime import DRAIN_BEFORE_TICK
    from agents.processes.estimator import EstimatorAgent, EstimatorConfig
    from protocol import inbound
    from tests.support.fakebus import FakeNetwork

    network, ids = FakeNetwork(), [f"r{k}" for k in range(robots)]
    with TemporaryDirectory() as folder:
        agent = EstimatorAgent(EstimatorConfig(None, Path(folder), shard="a"), network.bus(), PLANT)
        for robot in ids:
            agent.admitted.add(robot)
            agent.core.track(robot)
        rng, n = np.random.default_rng(1), int(seconds * SHARD_RATE_HZ)
        payloads = {r: [msgpack.packb({"v": messages.SCHEMA_VERSION, **e}) for e in events_from(PLANT, r, rng, n)]
                    for r in ids}  # fmt: skip
        queue = [(r, payloads[r][k]) for k in range(n) for r in ids]  # in the order they were sent
        now, ticks, heard = 1000.0, [], {r: [] for r in ids}
        for k in range(0, len(queue), DRAIN_BEFORE_TICK + 1):
            started = time.thread_time()
            for robot, payload in queue[k : k + DRAIN_BEFORE_TICK + 1]:
                agent.handle(Sample(keys.events(robot), payload), now)
            agent.tick(now)
            for sample in network.on(keys.shard_batch("a")):
                for estimate in inbound.read(sample.key, sample.payload).decisions():
                    heard[estimate.target.id].append(now)
            network.published.clear()
            ticks.append(time.thread_time() - started)
            now += ticks[-1]
    gaps = [float(np.max(np.diff(times))) if len(times) > 1 else float("inf") for times in heard.values()]
    print(f"{len(queue)} events of {robots} robots in {len(ticks)} ticks, {now - 1000:.1f} s of CPU "
          f"({(now - 1000) / len(queue) * 1e6:.0f} µs per event, decoding the batches included); tick median "
          f"{np.median(ticks) * 1e3:.1f} ms, longest {max(ticks) * 1e3:.1f} ms; longest gap between a robot's "
          f"rule inputs {max(gaps):.2f} s (median robot's {np.median(gaps):.2f} s)")  # fmt: skip


if __name__ == "__main__":
    if sys.argv[1] == "relay":
        relay(sys.argv[2], batched="--batched" in sys.argv[3:])
    elif sys.argv[1] == "backlog":
        backlog()
    else:
        feed(Path(sys.argv[2]))
