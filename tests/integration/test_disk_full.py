"""A real disk that fills up under real processes: a 2 MB tmpfs, filled and then freed.

The event generator's log dir on it: a stand-in robot (`robot_sim.outbox.Outbox`, in this process)
sends raw reports and checks every receipt against the log file. The generator keeps running, takes
and receipts nothing it cannot log, writes all of it once the disk has room again, and closing it
while the disk is still full raises nothing; after a restart every report is logged exactly once,
under seqs that only rise. The estimator's state dir on it: it estimates on, flags the failing
checkpoint in each status, and clears the flag once one is written again.

Mounting needs root (or CAP_SYS_ADMIN): without it these tests are skipped, and only then.
"""

from __future__ import annotations

import contextlib
import errno
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agents.common.runtime import ZenohSettings, open_bus
from protocol import inbound, keys, messages
from protocol.errors import Rejected
from protocol.plant_io import load_plant
from robot_sim.eventlog import scan
from robot_sim.outbox import Outbox
from tests.integration.processes import free_endpoint, wait_until

PLANT = load_plant("pioneer-2at")


class Tmpfs:
    """A small tmpfs at `path`, which `fill` fills to the last block and `free` empties again."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.filler = path / "filler"

    def fill(self) -> None:
        chunk = b"\0" * 65536
        with open(self.filler, "ab", buffering=0) as f:
            while True:
                try:
                    f.write(chunk)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    if len(chunk) == 1:
                        return
                    chunk = chunk[: len(chunk) // 2]  # to the last byte tmpfs has

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)


@pytest.fixture
def disk(agents, tmp_path):
    """A 2 MB tmpfs under tmp_path; skipped only if it cannot be mounted. Every agent is stopped and the
    tmpfs unmounted afterwards, whatever the test did."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    tried = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True)
    if tried.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {tried.stderr.decode(errors='replace').strip()}")
    try:
        yield Tmpfs(mount)
    finally:
        agents.stop_all()  # nothing may hold a file there any more
        done = subprocess.run(["umount", str(mount)], capture_output=True)
        if done.returncode != 0:
            subprocess.run(["umount", "-l", str(mount)], check=False)


class StandIn:
    """A robot in this process: numbered raw reports on `lmid/r1/raw` from an `Outbox`, a random walk on
    the plant, and the generator's receipts on `lmid/r1/raw/ack`."""

    def __init__(self, bus, seed: int = 7) -> None:
        self.bus = bus
        self.outbox = Outbox(epoch=1, resend_after_s=0.3, batch=100)
        self.rng = np.random.default_rng(seed)
        self.state = PLANT.initial
        self.clock = 0.0
        self.receipts: list[int] = []  # every receipt's rseq, as it came
        bus.subscribe(keys.raw_ack("r1"))
        bus.subscribe(keys.diagnostics("r1", "eventgen"))
        self.diagnostics: list[dict] = []

    def execute(self, n: int) -> None:
        """Execute and send `n` more events, and whatever the outbox sends again."""
        self.clock += 0.01
        reports = []
        for _ in range(n):
            event = int(self.rng.choice(np.flatnonzero(PLANT.defined[self.state])))
            nxt = int(PLANT.delta[self.state, event])
            report = {
                "robot": "r1",
                "t": self.clock,
                "state": PLANT.state_names[self.state],
                "event": PLANT.event_names[event],
                "next": PLANT.state_names[nxt],
                "policy": 0,
            }
            reports.append(self.outbox.add(report, self.clock))
            self.state = nxt
        self.send(reports)

    def send(self, reports: list[dict]) -> None:
        reports = reports + self.outbox.due(self.clock)
        if reports:
            self.bus.publish(keys.raw("r1"), messages.encode_array("raw", reports))

    def pump(self, log: Path) -> None:
        """Take in receipts and diagnostics; each receipt must name only reports the log holds."""
        while (sample := self.bus.poll(0)) is not None:
            try:
                message = inbound.read(sample.key, sample.payload)
            except Rejected:
                continue
            if isinstance(message, inbound.RawAck):
                logged = logged_rseqs(log)
                assert set(range(1, message.rseq + 1)) <= logged, f"receipt {message.rseq} names unlogged reports"
                self.receipts.append(message.rseq)
                self.outbox.ack(message.epoch, message.rseq, self.clock)
            elif isinstance(message, inbound.Diagnostic):
                self.diagnostics.append({"reason": message.reason, "detail": message.detail})

    @property
    def acked(self) -> int:
        return self.outbox.acked

    def resend_all(self, log: Path) -> bool:
        """Step the outbox's clock past its resend delay and send what it holds again; whether all is receipted."""
        self.clock += 0.31
        self.send([])
        self.pump(log)
        return self.acked == self.outbox.next_rseq - 1


def logged_rseqs(log: Path) -> set[int]:
    return {r.fields["raw_rseq"] for r in scan(log) if r.kind == "event"} if log.exists() else set()


def test_a_generator_on_a_full_disk_takes_nothing_it_cannot_log_and_loses_nothing(agents, disk, tmp_path):
    endpoint = free_endpoint()
    connect = ("--connect", endpoint)
    log_dir = disk.path / "events"
    log = log_dir / "r1.events"
    eventgen = ("eventgen", "--id", "r1", "--log-dir", str(log_dir), *connect)
    agents.start("router", "router", "--listen", endpoint)
    agents.start("eventgen", *eventgen)
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=60)) as bus:
        wait_until(lambda: "ready" in agents.log("eventgen"), 60, "the generator to be ready")
        robot = StandIn(bus)

        def executed_and_pumped(n: int) -> None:
            robot.execute(n)
            robot.pump(log)

        robot.execute(10)
        wait_until(lambda: robot.resend_all(log), 30, "the first receipt")  # the generator hears the robot
        for _ in range(19):
            robot.execute(10)
        wait_until(lambda: robot.resend_all(log), 30, "200 reports receipted")
        assert robot.acked == 200

        disk.fill()
        wait_until(
            lambda: executed_and_pumped(10) or any(d["reason"] == "log_unwritable" for d in robot.diagnostics),
            30,
            "the generator to say it cannot write",
        )
        sent = robot.outbox.next_rseq - 1
        at_full = robot.acked
        wait_until(lambda: executed_and_pumped(10) or robot.outbox.next_rseq - 1 > sent + 300, 30, "300 more")
        for _ in range(10):  # resends too: the outbox's oldest, again and again, none of them receipted
            robot.resend_all(log)
        assert agents.processes["eventgen"].poll() is None, "the generator died on a full disk"
        assert robot.acked == at_full < robot.outbox.next_rseq - 1  # nothing it could not log is receipted
        assert "cannot write the event log of r1" in agents.log("eventgen")

        disk.free()
        wait_until(lambda: robot.resend_all(log), 30, "everything receipted once the disk has room")
        assert "written again" in agents.log("eventgen")
        events = [r.fields for r in scan(log) if r.kind == "event"]
        executed = robot.outbox.next_rseq - 1
        assert [e["raw_rseq"] for e in events] == list(range(1, executed + 1))  # each once, in order
        assert [e["seq"] for e in events] == list(range(1, executed + 1))  # contiguous: no seq skipped or reused

        disk.fill()  # full again, and the generator stopped while it is
        wait_until(
            lambda: executed_and_pumped(10) or agents.log("eventgen").count("cannot write the event log") >= 2,
            30,
            "the generator to say it cannot write, again",
        )
        for _ in range(10):
            executed_and_pumped(10)
        assert agents.stop("eventgen") == 0
        disk.free()
        agents.start("eventgen", *eventgen)
        wait_until(lambda: "ready" in agents.log("eventgen").split("closing on event logs")[-1], 60, "a restart")
        wait_until(lambda: robot.resend_all(log), 60, "everything receipted by the new generator")

    said = agents.log("eventgen")
    assert "Traceback" not in said and "closing on event logs it cannot write" in said
    executed = robot.outbox.next_rseq - 1
    records = list(scan(log))
    events = [r.fields for r in records if r.kind == "event"]
    assert [e["raw_rseq"] for e in events] == list(range(1, executed + 1))  # each report logged exactly once
    seqs = [r.fields["seq"] if r.kind == "event" else r.fields["first"] for r in records if r.kind != "policy"]
    ends = [r.fields["seq"] if r.kind == "event" else r.fields["last"] for r in records if r.kind != "policy"]
    assert seqs[0] == 1 and all(b == a + 1 for a, b in zip(ends, seqs[1:], strict=False))  # contiguous, never reused
    gaps = [r.fields for r in records if r.kind == "gap"]
    assert all(g["reason"] == "unlogged" for g in gaps)  # at most the unwritten reservation of the stop on a full disk
    if not gaps:
        assert [e["seq"] for e in events] == list(range(1, executed + 1))


def _status(bus, latest: dict) -> dict:
    while (sample := bus.poll(0)) is not None:
        with contextlib.suppress(Rejected):
            latest[sample.key] = messages.decode(sample.key.rsplit("/", 1)[-1], sample.payload)
    return latest


def test_an_estimator_that_cannot_checkpoint_estimates_on_and_flags_it(agents, disk, tmp_path):
    endpoint = free_endpoint()
    connect = ("--connect", endpoint)
    state = disk.path / "state"
    agents.start("router", "router", "--listen", endpoint)
    agents.start("eventgen", "eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), *connect)
    agents.start("robot", "robot", "--id", "r1", "--rate-hz", "200", "--state-dir", str(tmp_path / "robots"), *connect)
    argv = ("estimator", "--robots", "r1", "--state-dir", str(state), "--checkpoint-interval-s", "0.2", *connect)
    agents.start("estimator", *argv)
    status_key, mu_key = keys.estimate("r1", "status"), keys.estimate("r1", "mu")
    latest: dict = {}
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=60)) as bus:
        bus.subscribe(status_key)
        bus.subscribe(mu_key)

        def status() -> dict:
            return _status(bus, latest).get(status_key) or {}

        def counted() -> int:
            return (_status(bus, latest).get(mu_key) or {}).get("n_events", 0)

        wait_until(lambda: status().get("n_events", 0) > 200, 60, "a first status")
        wait_until(lambda: (state / "estimator-pioneer-2at.ckpt").exists(), 30, "a first checkpoint")
        assert status()["checkpoint_failing_s"] == 0.0

        disk.fill()
        wait_until(lambda: status().get("checkpoint_failing_s", 0.0) > 0.0, 30, "the status flag")
        assert "No space left on device" in status()["checkpoint_error"]
        at_flag = counted()
        wait_until(lambda: counted() > at_flag + 400, 30, "estimates to go on")
        assert agents.processes["estimator"].poll() is None, "the estimator stopped on a full state dir"
        assert "cannot write checkpoint" in agents.log("estimator")

        disk.free()
        wait_until(lambda: status().get("checkpoint_failing_s", 1.0) == 0.0, 30, "the flag cleared")
        assert status()["checkpoint_error"] == "" and "written again" in agents.log("estimator")
    assert agents.stop("estimator") == 0
    assert "Traceback" not in agents.log("estimator")
