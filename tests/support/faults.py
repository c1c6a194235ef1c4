"""Fault injection on real processes: a running system, faults done to it, and the books checked.

`System` runs a router, one event generator and one robot process for `robots` Markov robots, and
an estimator, all on loopback. A scenario does something an operator's bad day does (kill -9,
SIGSTOP, an outage of the router or the generator, a truncated log, a flipped checkpoint), then
waits, on a condition, until the system is back in step: for every robot, its outbox drained (what
it executed is logged), and its counted events plus the seqs its declared gaps left uncounted equal
the generator's head. `Outcome` holds what a
scenario measured; `books` compares the estimator's final counts with the logs entry by entry.

The test suite runs shortened outages (tests/integration/test_faults.py); the benchmark runs the
full ones (`python -m tests.benchmarks --only faults`). Both use this one harness.
"""

from __future__ import annotations

import os
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.common.runtime import ZenohSettings, open_bus
from estimator import checkpoint
from protocol import inbound, keys
from protocol.errors import Rejected
from protocol.plant_io import load_plant, plant_fingerprint
from robot_sim.eventlog import scan
from tests.integration.processes import Agents, free_endpoint, wait_until

PLANT = load_plant("pioneer-2at")


@dataclass
class Outcome:
    """One scenario's figures."""

    scenario: str
    in_log: int = 0  # events in the logs afterwards (all robots)
    counted: int = 0  # events the estimator counted
    lost: int = 0  # executed events missing from the logs (known only for epochs whose robot stopped cleanly)
    double: int = 0  # events counted more often than the logs hold them
    gaps: int = 0  # seqs declared lost, never counted
    catch_up_s: float = 0.0  # from the end of the fault to back in step
    notes: list[str] = field(default_factory=list)


class System:
    def __init__(self, folder: Path, robots: int, rate_hz: float) -> None:
        self.folder = folder
        self.ids = [f"r{k}" for k in range(1, robots + 1)]
        self.rate_hz = rate_hz
        self.endpoint = free_endpoint()
        self.agents = Agents(folder)
        self.bus_context = None
        self.latest: dict[str, object] = {}
        self.arrived: dict[str, float] = {}  # when each key's latest value came
        self.mu_keys = {keys.estimate(r, "mu"): r for r in self.ids}
        # per robot, (published at, counted + missing) of the μ estimates since the head it was last compared with
        self.accounted: dict[str, list[tuple[float, int]]] = {r: [] for r in self.ids}
        self.unreceipted_at_kill = 0  # the outboxes' unreceipted reports at the last kill -9

    # -- processes -------------------------------------------------------------------------------
    def connect(self) -> tuple[str, ...]:
        return ("--connect", self.endpoint)

    def start_router(self) -> None:
        self.agents.start("router", "router", "--listen", self.endpoint)

    def start_eventgen(self) -> None:
        ids = ",".join(self.ids)
        self.agents.start(
            "eventgen", "eventgen", "--id", ids, "--log-dir", str(self.folder / "events"), *self.connect()
        )

    def start_robot(self) -> None:
        ids, rate = ",".join(self.ids), str(self.rate_hz)
        state = str(self.folder / "robots")
        self.agents.start("robot", "robot", "--id", ids, "--rate-hz", rate, "--state-dir", state, *self.connect())

    def start_estimator(self) -> None:
        state = str(self.folder / "state")
        argv = ("estimator", "--robots", ",".join(self.ids), "--state-dir", state, "--checkpoint-interval-s", "0.2")
        self.agents.start("estimator", *argv, *self.connect())

    def __enter__(self) -> System:
        self.start_router()
        self.start_eventgen()
        self.start_robot()
        self.bus_context = open_bus(ZenohSettings((self.endpoint,), connect_timeout_s=60))
        self.bus = self.bus_context.__enter__()
        for what in ("estimate/mu", "estimate/status", "events/head", "raw/outbox"):
            self.bus.subscribe(f"lmid/*/{what}")
        return self

    def __exit__(self, *exc: object) -> None:
        self.bus_context.__exit__(None, None, None)
        self.agents.stop_all()

    def pid(self, name: str) -> int:
        return self.agents.processes[name].pid

    # -- what the system says ----------------------------------------------------------------------
    def pump(self) -> None:
        while (sample := self.bus.poll(0)) is not None:
            try:
                value = inbound.read(sample.key, sample.payload)
            except Rejected:
                continue
            now = time.monotonic()
            self.latest[sample.key] = value
            self.arrived[sample.key] = now
            robot = self.mu_keys.get(sample.key)
            if robot is not None:
                self.accounted[robot].append((value.t, value.n_events + self.missing_of(robot)))

    def heads(self) -> dict[str, int]:
        self.pump()
        return {r: getattr(self.latest.get(keys.event_head(r)), "seq", 0) for r in self.ids}

    def counted(self) -> dict[str, int]:
        self.pump()
        return {r: self.counted_of(r) for r in self.ids}

    def counted_of(self, robot: str) -> int:
        """The events the estimator's latest μ estimate counted for `robot` (no pump)."""
        return getattr(self.latest.get(keys.estimate(robot, "mu")), "n_events", 0)

    def missing(self) -> dict[str, int]:
        self.pump()
        return {r: self.missing_of(r) for r in self.ids}

    def missing_of(self, robot: str) -> int:
        """The seqs the estimator's latest status declares missing for `robot` (no pump)."""
        status = self.latest.get(keys.estimate(robot, "status"))
        return status.gaps.get("missing", 0) if status is not None else 0

    def in_step(self, since: float = 0.0, outboxes: bool = True) -> bool:
        """Every robot's outbox is drained (what is unacknowledged is only what is in flight), and its
        counted events plus its known-missing seqs equal its generator's head (`accounted_for`); by
        heads and outbox reports that came after `since`, so that none predates the fault."""
        heads = self.heads()
        outboxes_now = {r: self.latest.get(keys.raw_outbox(r)) for r in self.ids}
        fresh = all(
            self.arrived.get(keys.event_head(r), 0.0) > since
            and (not outboxes or self.arrived.get(keys.raw_outbox(r), 0.0) > since)
            for r in self.ids
        )
        slack = max(10, self.rate_hz / 10)  # reports in flight
        drained = not outboxes or all(o is not None and o.unacknowledged <= slack for o in outboxes_now.values())
        return fresh and drained and all(heads[r] > 0 and self.accounted_for(r) for r in self.ids)

    def accounted_for(self, robot: str) -> bool:
        """Whether the estimator's counted events plus known-missing seqs equal the robot's latest head:
        by its latest μ estimate, or by any μ published since the generator announced that head.

        While the robots run the head (announced twice a second) stands still as the count moves
        past it, so the latest count equals it only in the few milliseconds after each head, which a
        look now and then seldom meets (at 2000 events/s, almost never). The μ estimates since the
        head were each the latest for a moment: this is the same equality, looked at on every one.
        Published after the head, a count cannot equal it by running ahead of the generator."""
        head = self.latest.get(keys.event_head(robot))
        if head is None:
            return False
        self.accounted[robot] = [(t, n) for t, n in self.accounted[robot] if t >= head.t]
        latest = self.counted_of(robot) + self.missing_of(robot)
        return latest == head.seq or any(n == head.seq for _, n in self.accounted[robot])

    def wait_in_step(self, timeout_s: float, what: str, outboxes: bool = True) -> float:
        """Wait until the system is back in step; the seconds it took, from now (the fault's end).
        `outboxes=False` once the robots are stopped: they say nothing any more. What came before
        now is taken in first, so that no head or outbox report queued during the fault counts as
        after it."""
        self.pump()
        started = time.monotonic()

        def explain() -> str:
            outbox = {r: getattr(self.latest.get(keys.raw_outbox(r)), "unacknowledged", None) for r in self.ids}
            return f"heads {self.heads()}, counted {self.counted()}, missing {self.missing()}, unacknowledged {outbox}"

        wait_until(lambda: self.in_step(started, outboxes), timeout_s, what, explain=explain)
        return time.monotonic() - started

    def wait_events(self, n: int, timeout_s: float) -> None:
        wait_until(lambda: min(self.heads().values()) >= n, timeout_s, f"{n} events per robot")

    # -- the books ---------------------------------------------------------------------------------
    def log_records(self, robot: str) -> list:
        return list(scan(self.folder / "events" / f"{robot}.events"))

    def lost(self, executed: dict[str, dict[int, int]]) -> int:
        """Executed events (by what each cleanly stopped robot said on exit) that are not in the logs."""
        lost = 0
        for robot, epochs in executed.items():
            events = [r.fields for r in self.log_records(robot) if r.kind == "event"]
            for epoch, count in epochs.items():
                logged = {e.get("raw_rseq") for e in events if e.get("raw_epoch") == epoch}
                lost += count - len(logged & set(range(1, count + 1)))
        return lost

    def books(self, outcome: Outcome) -> Outcome:
        """Stop the estimator (its final checkpoint) and compare it with the logs, entry by entry."""
        self.agents.stop("estimator")
        saved = checkpoint.load(self.folder / "state" / "estimator-pioneer-2at.ckpt", PLANT, plant_fingerprint(PLANT))
        assert saved is not None
        for robot in self.ids:
            records = self.log_records(robot)
            counts = np.zeros(PLANT.delta.shape, dtype=np.int64)
            for record in records:
                if record.kind == "event":
                    e = record.fields
                    counts[PLANT.state_index[e["state"]], PLANT.event_index[e["event"]]] += 1
            track = saved["robots"][robot]
            counted = sum(np.array(v, dtype=np.int64).reshape(PLANT.delta.shape) for v in track["by_version"].values())
            counted_in_gaps = sum(g[3] for g in track["gaps"])
            outcome.in_log += int(counts.sum())
            outcome.counted += int(counted.sum())
            outcome.double += int(np.maximum(counted - counts, 0).sum()) - counted_in_gaps
            outcome.gaps += sum(g[1] - g[0] + 1 - g[3] for g in track["gaps"])
            if not (counted - counts <= 0).all() and counted_in_gaps == 0:
                outcome.notes.append(f"{robot}: counts exceed the log")
        return outcome

    def stop_robot(self) -> dict[str, dict[int, int]]:
        """Stop the robot process cleanly; what each robot executed, per epoch, as it said on exit."""
        self.agents.stop("robot")
        executed: dict[str, dict[int, int]] = {}
        for robot, count, epoch in re.findall(
            r"lmid robot: (\w+): (\d+) events executed in epoch (\d+)", self.agents.log("robot")
        ):
            executed.setdefault(robot, {})[int(epoch)] = int(count)
        return executed


# -- the scenarios ------------------------------------------------------------------------------
def late_start(system: System, events: int) -> float:
    """The estimator starts after `events` events per robot: it pages through the logs."""
    system.wait_events(events, 600)
    system.start_estimator()
    return system.wait_in_step(300, f"a late estimator to count {events} events per robot")


def kill9(system: System, name: str, restart, down_s: float = 0.0) -> float:
    system.pump()  # a robot killed takes its unreceipted reports with it: how many, by its last outbox report
    system.unreceipted_at_kill = sum(
        getattr(system.latest.get(keys.raw_outbox(r)), "unacknowledged", 0) for r in system.ids
    )
    os.kill(system.pid(name), signal.SIGKILL)
    system.agents.processes.pop(name).wait(30)
    time.sleep(down_s)  # the outage itself: its length is what is being tested
    restart()
    return system.wait_in_step(300, f"back in step after kill -9 of the {name}")


def pause(system: System, name: str, seconds: float) -> float:
    """SIGSTOP a process for `seconds`, then SIGCONT it."""
    os.kill(system.pid(name), signal.SIGSTOP)
    time.sleep(seconds)  # the pause itself
    os.kill(system.pid(name), signal.SIGCONT)
    return system.wait_in_step(300, f"back in step after a {seconds:g} s pause of the {name}")


def truncated_log(system: System, robot: str, records: int) -> float:
    """Kill -9 the generator, cut `records` whole records and half of one off a robot's log, restart."""
    os.kill(system.pid("eventgen"), signal.SIGKILL)
    system.agents.processes.pop("eventgen").wait(30)
    path = system.folder / "events" / f"{robot}.events"
    ends = [r.end for r in scan(path)]
    cut = ends[-records - 1] + (ends[-records] - ends[-records - 1]) // 2
    os.truncate(path, cut)
    system.start_eventgen()
    return system.wait_in_step(300, "back in step after a truncated log")


def flipped_checkpoint(system: System) -> float:
    """Stop the estimator, flip bytes of its checkpoint, start it: it must recount from the logs."""
    system.agents.stop("estimator")
    path = system.folder / "state" / "estimator-pioneer-2at.ckpt"
    data = bytearray(path.read_bytes())
    for at in range(40, len(data), max(1, len(data) // 7)):
        data[at] ^= 0x5A
    path.write_bytes(bytes(data))
    system.start_estimator()
    return system.wait_in_step(300, "back in step after a flipped checkpoint")
