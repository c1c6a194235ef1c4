"""`lmid up --robots N --rate-hz 10`, as a user types it, end to end: does every robot's μ keep up?

The row starts `lmid up` (its embedded router, its default grouping of robot and event-generator
processes, the estimator, the supervisor, the pool) with N Markov robots at 10 events a second each,
and watches from a zenoh session of its own, as `lmid watch` would: each robot's head (the
generator's latest seq) and what the shard's batches say is counted. A robot's lag is head −
counted, in seconds of its events. After `SETTLE_S` (admission and start-up), the lag of every
robot is sampled every 0.5 s for `MEASURE_S`: the target is that the worst stays within 5 s of
events. The CPU of each kind of process (from /proc, over the measured window) is the capacity
model's input (docs/deploy.md), with the events counted meanwhile.

    python -m tests.benchmarks --only up              (100, 300 and 1000 robots)
    LMID_UP_ROBOTS=1000 python -m tests.benchmarks --only up
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path
from tempfile import TemporaryDirectory

import zenoh

from agents.common.runtime import PARENT_ENV, ZenohSettings, client_config
from protocol import inbound, keys, messages
from tests.benchmarks.harness import Measured, Row
from tests.benchmarks.shard import cpu_s
from tests.integration.processes import LMID, free_endpoint

RATE_HZ = 10.0
SETTLE_S = 60.0
MEASURE_S = 60.0
TARGET_S = 5.0  # the worst robot's μ within this many seconds of events of its head
SIZES = tuple(int(n) for n in os.environ.get("LMID_UP_ROBOTS", "100,300,1000").split(","))


class Lags:
    """Each robot's head and counted events, as the observer hears them."""

    def __init__(self, session: zenoh.Session) -> None:
        self.heads: dict[str, int] = {}
        self.counted: dict[str, int] = {}
        self.lock = threading.Lock()
        self.subscribers = [
            session.declare_subscriber(keys.robot_pattern(None, "events", "head")[0], self._head),
            session.declare_subscriber(keys.shard_pattern(None)[0], self._batch),
        ]

    def _head(self, sample: zenoh.Sample) -> None:
        head = messages.decode("head", sample.payload.to_bytes())
        with self.lock:
            self.heads[head["robot"]] = max(self.heads.get(head["robot"], 0), head["seq"])

    def _batch(self, sample: zenoh.Sample) -> None:
        batch = inbound.read(str(sample.key_expr), sample.payload.to_bytes())
        with self.lock:
            for robot, n in zip(batch.robots, batch.n_events.tolist(), strict=True):
                self.counted[robot] = max(self.counted.get(robot, 0), n)

    def worst(self, robots: list[str]) -> tuple[int, int]:
        """(the largest head − counted over `robots`, how many have been counted at all)."""
        with self.lock:
            lag = max(self.heads.get(r, 0) - self.counted.get(r, 0) for r in robots)
            return lag, sum(r in self.counted for r in robots)

    def total(self) -> int:
        with self.lock:
            return sum(self.counted.values())

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()


def children_of(pid: int) -> dict[int, str]:
    """The processes `lmid up` started, by pid, with their agent's name (`lmid <agent>`)."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        parent = int(stat.rsplit(")", 1)[1].split()[1])
        if parent == pid and b"agents.cli" in argv:
            out[int(entry.name)] = argv[argv.index(b"agents.cli") + 1].decode()
    return out


def one_size(robots: int) -> list[Row]:
    endpoint = free_endpoint()
    ids = [f"r{k}" for k in range(1, robots + 1)]
    with TemporaryDirectory() as state, open(Path(state) / "up.out", "w") as out:
        argv = [*LMID, "up", "--robots", str(robots), "--rate-hz", f"{RATE_HZ:g}", "--listen", endpoint,
                "--state-dir", str(Path(state) / "lmid")]  # fmt: skip
        up = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, PARENT_ENV: str(os.getpid())}
        )
        try:
            time.sleep(2.0)  # not a synchronisation: the router's start; the session below retries its connect
            with zenoh.open(client_config(ZenohSettings((endpoint,), connect_timeout_s=30))) as session:
                lags = Lags(session)
                started = time.monotonic()
                admitted_at = None
                while time.monotonic() - started < SETTLE_S:
                    if admitted_at is None and lags.worst(ids)[1] == robots:
                        admitted_at = time.monotonic() - started
                    if up.poll() is not None:
                        raise RuntimeError(f"lmid up stopped: {(Path(state) / 'up.out').read_text()[-500:]}")
                    time.sleep(0.5)
                kinds = children_of(up.pid)
                before = {pid: cpu_s(pid) for pid in kinds}
                counted_before = lags.total()
                worst, samples = 0, []
                window = time.monotonic()
                while time.monotonic() - window < MEASURE_S:
                    lag, seen = lags.worst(ids)
                    if admitted_at is None and seen == robots:
                        admitted_at = time.monotonic() - started
                    samples.append(lag)
                    worst = max(worst, lag)
                    time.sleep(0.5)
                counted = lags.total() - counted_before
                cpu: dict[str, float] = defaultdict(float)
                processes: dict[str, int] = defaultdict(int)
                for pid, kind in kinds.items():
                    cpu[kind] += cpu_s(pid) - before[pid]
                    processes[kind] += 1
                lags.close()
        finally:
            up.terminate()
            try:
                up.wait(60)
            except subprocess.TimeoutExpired:
                up.kill()
    load = os.getloadavg()[0]
    split = ", ".join(
        f"{kind} ×{processes[kind]} {cpu[kind] / max(counted, 1) * 1e6:.0f} µs"
        for kind in sorted(cpu, key=lambda k: -cpu[k])
    )
    total_us = sum(cpu.values()) / max(counted, 1) * 1e6
    admitted = (
        f"every robot counted after {admitted_at:.0f} s" if admitted_at is not None else "not every robot counted"
    )
    rate = counted / MEASURE_S / robots
    note = (f"{counted} events counted in {MEASURE_S:.0f} s ({rate:.1f} ev/s/robot); {admitted}; "
            f"CPU per event: {split}; all {total_us:.0f} µs; load {load:.1f}")  # fmt: skip
    return [
        Row(
            f"lmid up --robots {robots} --rate-hz {RATE_HZ:g}: worst robot's μ behind its head, after {SETTLE_S:.0f} s",
            Measured(worst / RATE_HZ, "s", note),
            "the target",
            Measured(TARGET_S, "s"),
            f"≤ {TARGET_S:g} s of events",
            worst / RATE_HZ <= TARGET_S and counted > 0.9 * robots * RATE_HZ * MEASURE_S,
        )
    ]


def up_rows() -> list[Row]:
    return [row for robots in SIZES for row in one_size(robots)]
