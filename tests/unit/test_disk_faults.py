"""A disk that refuses (full, read-only, failing): the retry policies, the event log that keeps what it
could not write, the generator that takes no report it cannot log, and the estimator that estimates
on without its checkpoints. The disk is simulated here (os.pwrite and the atomic writes raise ENOSPC);
tests/integration/test_disk_full.py fills a real tmpfs."""

from __future__ import annotations

import errno
import os
import time

import numpy as np
import pytest

import robot_sim.eventlog as eventlog
from agents.processes.estimator import EstimatorAgent
from estimator import checkpoint
from protocol.inbound import RawReport
from protocol.retry import Retry
from robot_sim.eventgen import EventGenerator
from robot_sim.eventlog import EventLog, LogWriteError, read_reservation, scan
from tests.unit.test_agents_fakebus import System, log_counts, logged_events


class Disk:
    """A simulated disk under `folder`: while `full`, every write of a log record, a seq reservation or a
    checkpoint there fails with ENOSPC (a write may first go half through: `torn`)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, folder) -> None:
        self.folder, self.full, self.torn, self.refused = str(folder), False, False, 0
        real_pwrite, real_atomic = os.pwrite, eventlog.write_atomic
        import protocol.durable as durable

        real_durable = durable.write_atomic

        def pwrite(fd, data, offset):
            if self.full and os.readlink(f"/proc/self/fd/{fd}").startswith(self.folder):
                self.refused += 1
                if self.torn and len(data) > 1:
                    real_pwrite(fd, bytes(data[: len(data) // 2]), offset)  # half of it lands, then the disk is full
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real_pwrite(fd, data, offset)

        def atomic(real):
            def write(path, data):
                if self.full and str(path).startswith(self.folder):
                    self.refused += 1
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                return real(path, data)

            return write

        monkeypatch.setattr(eventlog.os, "pwrite", pwrite)
        monkeypatch.setattr(eventlog, "write_atomic", atomic(real_atomic))
        monkeypatch.setattr(checkpoint, "write_atomic", atomic(real_durable))


# -- the retry policy ------------------------------------------------------------------------------
def test_a_retry_backs_off_doubling_to_its_ceiling_and_a_success_ends_the_outage():
    retry = Retry(0.1, 1.0)
    assert not retry.failing and retry.due(0.0) and retry.next_s(0.0) is None and retry.failing_s(5.0) == 0.0
    assert retry.failed(10.0) is True  # an outage begins
    assert not retry.due(10.05) and retry.due(10.1) and retry.next_s(10.0) == pytest.approx(0.1)
    waits = []
    now = 10.1
    for _ in range(6):
        assert retry.failed(now) is False  # the same outage
        waits.append(retry.wait_s)
        now = retry.next_at
    assert waits == pytest.approx([0.2, 0.4, 0.8, 1.0, 1.0, 1.0])
    assert retry.failing_s(now) == pytest.approx(now - 10.0) and retry.failures == 7
    assert retry.succeeded(now) == pytest.approx(now - 10.0)
    assert not retry.failing and retry.due(now) and retry.succeeded(now + 1) is None
    assert retry.failed(now + 2) is True and retry.wait_s == 0.1  # a new outage starts from the first wait again


@pytest.mark.parametrize("first, most", [(0.0, 1.0), (2.0, 1.0), (-1.0, 1.0), (0.1, float("inf"))])
def test_a_retry_needs_a_positive_finite_back_off(first, most):
    with pytest.raises(ValueError):
        Retry(first, most)


def test_checkpoint_health_flags_a_failing_checkpoint_until_one_is_written():
    health = checkpoint.CheckpointHealth(0.5, most_s=4.0)
    assert health.status(0.0) == {"checkpoint_failing_s": 0.0, "checkpoint_error": ""} and health.due(0.0)
    assert health.failed("No space left on device", 100.0) is True
    assert not health.due(100.4) and health.due(100.5)
    assert health.failed("No space left on device", 100.5) is False and not health.due(100.9)  # 1 s now
    assert health.status(103.0) == {"checkpoint_failing_s": 3.0, "checkpoint_error": "No space left on device"}
    assert health.written(103.0) == pytest.approx(3.0)
    assert health.status(104.0) == {"checkpoint_failing_s": 0.0, "checkpoint_error": ""} and health.due(104.0)
    assert health.written(105.0) is None  # no outage to end


# -- the event log ---------------------------------------------------------------------------------
def _report(k: int) -> RawReport:
    return RawReport("r1", float(k), "q9", "o", "q9", 0, 1, k, 1)


@pytest.mark.parametrize("torn", [False, True])
def test_a_log_that_cannot_write_keeps_everything_and_names_only_what_is_written(pioneer, tmp_path, monkeypatch, torn):
    disk = Disk(monkeypatch, tmp_path)
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1", reserve_block=16))
    for k in range(1, 11):
        gen.feed_raw(_report(k), 0.0)
    gen.log.commit(0.0)
    disk.full, disk.torn = True, torn
    for k in range(11, 41):  # past the reservation (16, then 32): its write must come first, and fails
        gen.feed_raw(_report(k), 1.0)
    with pytest.raises(LogWriteError, match="No space left on device") as failed:
        gen.log.flush()
    assert failed.value.robot == "r1" and gen.log.failure == "No space left on device"
    assert gen.log.logged_seq == 10 and gen.log.last_seq == 40 and gen.log.unwritten == 30
    assert [r.fields["seq"] for r in gen.log.read_after(0, 100)] == list(range(1, 11))  # only what is written
    assert gen.logged_state == pioneer.state_index["q9"]
    disk.full = False
    gen.log.commit(2.0)
    assert gen.log.logged_seq == 40 and gen.log.failure is None and read_reservation(gen.log.path) >= 40
    assert gen.log.close() is None
    events = [r.fields for r in scan(tmp_path / "r1.events")]
    assert [e["seq"] for e in events] == list(range(1, 41)) and [e["raw_rseq"] for e in events] == list(range(1, 41))


def test_closing_on_a_full_disk_raises_nothing_and_no_seq_is_ever_reused(pioneer, tmp_path, monkeypatch):
    disk = Disk(monkeypatch, tmp_path)
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1", reserve_block=16))
    for k in range(1, 21):
        gen.feed_raw(_report(k), 0.0)
    gen.log.commit(0.0)
    published = gen.log.logged_seq  # what heads and receipts may have named
    disk.full, disk.torn = True, True
    for k in range(21, 31):
        gen.feed_raw(_report(k), 1.0)
    unwritten = gen.log.close()
    assert unwritten is not None and (unwritten.first, unwritten.last, unwritten.events) == (21, 30, 10)
    assert gen.log.close() is None  # twice is once
    disk.full = False
    again = EventLog(tmp_path / "r1.events", "r1")  # the torn tail is cut; the reservation's rest a gap
    assert again.last_origin == (1, 20) and again.last_seq >= published
    records = list(scan(tmp_path / "r1.events"))
    assert [r.fields["seq"] for r in records if r.kind == "event"] == list(range(1, 21))
    again.close()


def test_a_sync_group_returns_a_write_failure_and_writes_the_log_when_committed_again(pioneer, tmp_path, monkeypatch):
    disk = Disk(monkeypatch, tmp_path)
    logs = [EventGenerator(pioneer, f"r{k}", EventLog(tmp_path / f"r{k}.events", f"r{k}")) for k in (1, 2)]
    group = eventlog.SyncGroup(0.2)
    disk.full = True
    for g in logs:
        g.emit(0, int(np.flatnonzero(pioneer.defined[0])[0]), 0, 1.0)
    failed = group.commit([g.log for g in logs], 1.0)
    assert sorted(f.robot for f in failed) == ["r1", "r2"] and all(g.log.unwritten == 1 for g in logs)
    disk.full = False
    assert group.commit([g.log for g in logs], 1.5) == [] and all(g.log.unwritten == 0 for g in logs)
    for g in logs:
        assert g.log.close() is None


def _on_a_disk(pioneer, tmp_path, monkeypatch, folder: str, agent: str):
    """(disk, system, said): a System whose `folder` is on a disk the test fills and frees, and the
    lines the agent named (`eventgen` or `estimator`) says."""
    disk = Disk(monkeypatch, tmp_path / folder)
    system = System(pioneer, tmp_path)
    said: list[str] = []
    getattr(system, agent).say = said.append
    return disk, system, said


# -- the event generator ---------------------------------------------------------------------------
def _acked(system) -> int:
    return system.robot.robots["r1"].outbox.acked


def _in_log(tmp_path) -> set[int]:
    return {e["raw_rseq"] for e in logged_events(tmp_path / "events" / "r1.events")}


def test_a_generator_on_a_full_disk_takes_and_receipts_nothing_it_cannot_log_then_loses_nothing(
    pioneer, tmp_path, monkeypatch
):
    disk, system, said = _on_a_disk(pioneer, tmp_path, monkeypatch, "events", "eventgen")
    system.step(1.0)
    disk.full = True
    system.step(0.3)
    at_full, written = _acked(system), system.eventgen.generators["r1"].log.logged_seq
    system.step(4.0)  # 800 more events executed: none of them taken, none receipted
    gen = system.eventgen
    assert "r1" in gen.failing and gen.refused["r1"] > 500 and _acked(system) == at_full
    assert set(range(1, _acked(system) + 1)) <= _in_log(tmp_path)  # every receipt names logged reports only
    assert gen.generators["r1"].log.logged_seq == written  # heads name no more than that either
    assert gen.diagnostics.counts["r1"] == {"log_unwritable": 1}  # once per outage, however many retries
    assert len(said) == 1 and "cannot write the event log of r1" in said[0] and "No space left" in said[0]
    retries = disk.refused
    system.step(2.0)
    assert 1 <= disk.refused - retries <= 3  # backed off to one try every 2 s, not one per tick
    disk.full = False
    system.step(4.0)
    assert "r1" not in gen.failing and len(said) == 2 and "written again" in said[1]
    system.agents.remove(system.robot)  # the robot stops; what it sent last reaches the generator
    system.step(1.0)
    events = logged_events(tmp_path / "events" / "r1.events")
    emitted = system.robot.robots["r1"].emitted
    assert [e["raw_rseq"] for e in events] == list(range(1, emitted + 1))  # each executed event once, in order
    assert [e["seq"] for e in events] == list(range(1, emitted + 1))  # contiguous seqs, none reused
    assert system.estimator.core.robots["r1"].last_seq == emitted
    np.testing.assert_array_equal(
        system.estimator.core.robots["r1"].counts, log_counts(pioneer, tmp_path / "events" / "r1.events")
    )


def test_a_generator_closed_on_a_full_disk_says_what_it_left_to_the_outbox_and_raises_nothing(
    pioneer, tmp_path, monkeypatch
):
    disk, system, said = _on_a_disk(pioneer, tmp_path, monkeypatch, "events", "eventgen")
    system.step(1.0)
    disk.full = True
    system.step(0.5)
    system.agents.remove(system.eventgen)
    system.eventgen.close(system.now)
    assert len(said) == 2 and "closing on event logs it cannot write" in said[1] and "outbox" in said[1]


# -- the estimator ---------------------------------------------------------------------------------
def _step_until(system, condition, what: str, timeout_s: float = 30.0) -> None:
    """Step the fake clock until `condition` holds: the checkpoint writer is a thread on the real clock."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        system.step(0.05)


def _status(system):
    return system.latest("lmid/r1/estimate/status", "status") or {}


def test_an_estimator_that_cannot_checkpoint_estimates_on_flags_it_and_clears_the_flag(pioneer, tmp_path, monkeypatch):
    disk, system, said = _on_a_disk(pioneer, tmp_path, monkeypatch, "state", "estimator")
    estimator: EstimatorAgent = system.estimator
    _step_until(system, lambda: _status(system).get("n_events", 0) > 100, "a first status")
    assert _status(system)["checkpoint_failing_s"] == 0.0 and _status(system)["checkpoint_error"] == ""
    disk.full = True
    _step_until(system, lambda: _status(system).get("checkpoint_failing_s", 0.0) > 0.0, "the status flag")
    assert "No space left on device" in _status(system)["checkpoint_error"]
    assert len(said) == 1 and "cannot write checkpoint" in said[0] and "estimating on" in said[0]
    counted = estimator.core.robots["r1"].last_seq
    _step_until(system, lambda: estimator.core.robots["r1"].last_seq > counted + 400, "counting on")
    assert estimator.diagnostics.counts["r1"]["checkpoint"] == 1
    tries = disk.refused
    system.step(5.0)
    assert disk.refused - tries <= 4  # backed off: not one checkpoint per interval
    disk.full = False
    _step_until(system, lambda: _status(system).get("checkpoint_failing_s", 1.0) == 0.0, "the flag cleared")
    assert _status(system)["checkpoint_error"] == "" and len(said) == 2 and "written again" in said[1]
    assert system.latest("lmid/r1/estimate/mu", "mu")["n_events"] > counted + 400


def test_an_estimator_closed_on_a_full_disk_says_so_and_raises_nothing(pioneer, tmp_path, monkeypatch):
    disk, system, said = _on_a_disk(pioneer, tmp_path, monkeypatch, "state", "estimator")
    system.step(1.0)
    disk.full = True
    system.estimator.close(system.now)
    assert said and "cannot write the final checkpoint" in said[-1] and "recounts the rest" in said[-1]
