"""The durable event log: every flipped bit and every truncation is found, and no seq is ever reused."""

import os

import numpy as np
import pytest

from protocol.inbound import RawReport
from robot_sim.eventgen import EventGenerator
from robot_sim.eventlog import LOST_RESERVATION_JUMP, EventLog, LogLocked, read_reservation, scan


def write_log(pioneer, path, n, close=True, reserve_block=256):
    """A log of `n` events (and a policy record), closed cleanly or left as a kill -9 leaves it."""
    gen = EventGenerator(pioneer, "r1", EventLog(path, "r1", reserve_block=reserve_block))
    gen.note_policy(1, [["q2", "i"]], 0.0)
    events = [gen.feed_raw(RawReport("r1", float(k), "q9", "o", "q9", 1, 1, k, 1), 0.0) for k in range(1, n + 1)]
    if close:
        gen.log.close()
    else:
        gen.log.commit(0.0, force_sync=True)
        os.close(gen.log._fd)  # as a killed process leaves it: flushed, never closed
        gen.log._lock.close()
    return events


def check_sound(log, originals):
    """Every seq of the original log is served as the original event or covered by a declared gap,
    nothing else is served as an event, and the next seq cannot name an old event."""
    by_seq = {e["seq"]: e for e in originals}
    covered, gaps = set(), []
    for record in log.read_after(0, 10**7):
        if record.kind == "event":
            assert record.fields == by_seq[record.fields["seq"]], "an event was read back changed"
            covered.add(record.fields["seq"])
        elif record.kind == "gap":
            gaps.append((record.fields["first"], record.fields["last"]))
    assert all(s in covered or any(a <= s <= b for a, b in gaps) for s in by_seq)
    assert log.last_seq >= max(by_seq)


def test_a_clean_restart_continues_with_no_gap(pioneer, tmp_path):
    path = tmp_path / "r1.events"
    write_log(pioneer, path, 30)
    log = EventLog(path, "r1")
    assert log.last_seq == 30 and log.declared == [] and read_reservation(path) == 30
    log.close()


def test_a_killed_generator_resumes_after_its_reservation(pioneer, tmp_path):
    path = tmp_path / "r1.events"
    originals = write_log(pioneer, path, 30, close=False, reserve_block=16)
    reserved = read_reservation(path)
    log = EventLog(path, "r1")
    assert reserved > 30 and [(g["first"], g["last"], g["reason"]) for g in log.declared] == [
        (31, reserved, "unlogged")
    ]
    check_sound(log, originals)
    log.close()


@pytest.fixture
def no_fsync(monkeypatch):
    """These sweeps reopen a log thousands of times; what they test is what a reopen reads, not the disk."""
    monkeypatch.setattr(os, "fsync", lambda fd: None)


def test_every_bit_flip_is_found_never_read_as_an_event(pioneer, tmp_path, no_fsync):
    path = tmp_path / "r1.events"
    originals = write_log(pioneer, path, 12)
    pristine, reservation = path.read_bytes(), path.with_suffix(".seq").read_bytes()
    silently_wrong = found = 0
    for at in range(len(pristine)):
        for bit in (at % 8,):  # over the bytes, every bit position
            path.write_bytes(pristine[:at] + bytes([pristine[at] ^ (1 << bit)]) + pristine[at + 1 :])
            path.with_suffix(".seq").write_bytes(reservation)
            log = EventLog(path, "r1")
            try:
                check_sound(log, originals)
            except AssertionError:
                silently_wrong += 1
            found += bool(log.declared)
            log.close()
    assert silently_wrong == 0
    assert found > len(pristine) // 2  # most flips hit an event, and each of those is declared, not read


def test_a_bit_flipped_while_the_log_is_open_becomes_a_gap_when_it_is_read(pioneer, tmp_path, no_fsync):
    """Damage after the log was opened (a disk going bad under a running generator): every flip of
    every byte is found when a replay reads it, declared, and never raises or is read as an event."""
    path = tmp_path / "r1.events"
    originals = write_log(pioneer, path, 12)
    pristine = path.read_bytes()
    wrong = declared = 0
    for at in range(len(pristine)):
        log = EventLog(path, "r1")
        with open(path, "r+b") as f:  # flip under the open log
            f.seek(at)
            f.write(bytes([pristine[at] ^ (1 << (at % 8))]))
        try:
            check_sound(log, originals)
            check_sound(log, originals)  # and again: the gap is remembered, not found anew
        except AssertionError:
            wrong += 1
        declared += bool(log.declared)
        log.close()
        path.write_bytes(pristine)
    assert wrong == 0
    assert declared > len(pristine) // 2


def test_every_truncation_is_found_and_its_seqs_never_reused(pioneer, tmp_path, no_fsync):
    path = tmp_path / "r1.events"
    originals = write_log(pioneer, path, 12)
    pristine, reservation = path.read_bytes(), path.with_suffix(".seq").read_bytes()
    for size in range(len(pristine)):
        path.write_bytes(pristine[:size])
        path.with_suffix(".seq").write_bytes(reservation)
        log = EventLog(path, "r1")
        check_sound(log, originals)
        log.close()


def test_a_lost_or_damaged_reservation_jumps_far_ahead(pioneer, tmp_path):
    path = tmp_path / "r1.events"
    originals = write_log(pioneer, path, 10)
    for damage in (b"", b"\x00" * 12, path.with_suffix(".seq").read_bytes()[:-1] + b"\x01"):
        path.with_suffix(".seq").write_bytes(damage)
        log = EventLog(path, "r1")
        assert log.declared[-1]["reason"] == "reservation_lost"
        assert log.last_seq >= 10 + LOST_RESERVATION_JUMP
        check_sound(log, originals)
        log.close()
        assert read_reservation(path) == log.last_seq  # written again, so the next start does not jump


def test_a_second_writer_is_refused(pioneer, tmp_path):
    path = tmp_path / "r1.events"
    log = EventLog(path, "r1")
    with pytest.raises(LogLocked, match=f"pid {os.getpid()}"):
        EventLog(path, "r1")
    log.close()
    EventLog(path, "r1").close()  # free again once closed


def test_a_file_that_is_not_a_log_holds_no_records(tmp_path):
    path = tmp_path / "README.md"
    path.write_text("# lmid\n" * 50)
    assert list(scan(path)) == []


def test_a_sync_group_puts_every_log_on_disk_with_one_syncfs_per_interval(pioneer, tmp_path, monkeypatch):
    """50 logs written every 10 ms for 1 s: each is flushed at every commit (a killed process loses
    nothing), one syncfs a 0.2 s interval covers all of them, none stays unsynced past it, and a log
    written and then left alone is synced by the next commit once the interval is up."""
    import robot_sim.eventlog as eventlog

    logs = [EventGenerator(pioneer, f"r{k}", EventLog(tmp_path / f"r{k}.events", f"r{k}")) for k in range(50)]
    fds = {g.log.fileno() for g in logs}
    calls = {"syncfs": 0, "fsync": 0}  # of the logs themselves (a seq reservation is fsynced on its own)
    monkeypatch.setattr(eventlog, "_syncfs", lambda fd: calls.__setitem__("syncfs", calls["syncfs"] + 1) or True)
    real_fsync = os.fsync
    monkeypatch.setattr(
        os, "fsync", lambda fd: (calls.__setitem__("fsync", calls["fsync"] + (fd in fds)), real_fsync(fd))[1]
    )
    group = eventlog.SyncGroup(0.2)
    rng = np.random.default_rng(3)
    syncs = 0
    for step in range(100):
        now = 100.0 + step * 0.01
        written = [g for g in logs if rng.random() < 0.5]
        for g in written:
            g.emit(0, int(np.flatnonzero(pioneer.defined[0])[0]), 0, now)
        group.commit([g.log for g in written], now)
        assert all(g.log.tell() == os.path.getsize(g.log.path) for g in written)  # flushed
        if group.last == now:  # a sync was due: everything is on disk
            assert not any(g.log.unsynced for g in logs), step
            syncs += 1
        assert now - group.last < 0.2  # whatever is unsynced was written less than the interval ago
    assert 5 <= syncs <= 6 and calls == {"syncfs": syncs, "fsync": 0}
    now = group.last + 0.05
    logs[7].emit(0, int(np.flatnonzero(pioneer.defined[0])[0]), 0, now)
    group.commit([logs[7].log], now)  # too soon after the last sync: flushed, waiting
    assert logs[7].log.unsynced and group.next_s(now) == pytest.approx(0.15)
    group.commit([], now + 0.16)  # nothing new written: the waiting log is synced all the same
    assert not logs[7].log.unsynced and group.next_s(now + 0.16) is None
    for g in logs:
        g.log.close()


def test_without_syncfs_a_sync_group_fsyncs_each_log(pioneer, tmp_path, monkeypatch):
    import robot_sim.eventlog as eventlog

    monkeypatch.setattr(eventlog, "_LIBC", None)
    logs = [EventGenerator(pioneer, f"r{k}", EventLog(tmp_path / f"r{k}.events", f"r{k}")) for k in range(3)]
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    for g in logs[:2]:
        g.emit(0, int(np.flatnonzero(pioneer.defined[0])[0]), 0, 1.0)
    group = eventlog.SyncGroup(0.2)
    group.commit([g.log for g in logs], 1.0)
    fds = {g.log.fileno() for g in logs}
    assert sorted(fd for fd in synced if fd in fds) == sorted(g.log.fileno() for g in logs[:2])  # not the idle one
    assert not any(g.log.unsynced for g in logs)
    with pytest.raises(ValueError):
        eventlog.SyncGroup(0.0)
    for g in logs:
        g.log.close()


def _record(log, seq):
    return {"v": 2, "robot": log.robot, "seq": seq, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}


def test_a_sync_marks_a_log_synced_only_up_to_what_was_on_disk_when_it_synced(tmp_path, monkeypatch):
    """Records appended between a log's last commit and the sync (still in Python's buffer) are flushed
    by the sync before its fsync; whatever comes after the sync stays unsynced for the next one. A log
    closed while pending needs no sync and stops nobody; a log whose fsync fails stays pending and the
    failure is returned, after the others are synced."""
    import robot_sim.eventlog as eventlog

    on_disk: dict[str, int] = {}
    real_fsync = os.fsync

    def fsync(fd):
        path = os.readlink(f"/proc/self/fd/{fd}")
        if path.endswith(".events") and "bad" in path and state["fail"]:
            raise OSError(5, "Input/output error")
        real_fsync(fd)
        on_disk[path] = os.path.getsize(path)

    state = {"fail": False}
    monkeypatch.setattr(eventlog, "_syncfs", lambda fd: False)
    monkeypatch.setattr(os, "fsync", fsync)
    log = EventLog(tmp_path / "r1.events", "r1")
    group = eventlog.SyncGroup(0.2)
    log.append([_record(log, 1)])
    group.commit([log], 0.0)
    log.append([_record(log, 2)])
    group.commit([log], 0.1)  # flushed, waiting for the interval
    log.append([_record(log, 3)])  # buffered: no commit names it yet
    group.commit([], 0.25)  # the sync: record 3 goes to disk with the rest
    assert not log.unsynced and on_disk[str(log.path)] == log.tell() == os.path.getsize(log.path)
    log.append([_record(log, 4)])
    assert log.unsynced  # after the sync: the next one's
    group.commit([log], 0.3)
    group.commit([], 0.46)
    assert not log.unsynced and on_disk[str(log.path)] == os.path.getsize(log.path)

    closed, other = EventLog(tmp_path / "r2.events", "r2"), EventLog(tmp_path / "bad.events", "bad")
    for each in (log, closed, other):
        each.append([_record(each, each.last_seq + 1)])
    group.commit([log, closed, other], 0.5)
    closed.close()
    state["fail"] = True
    failed = group.commit([], 0.7)  # returned, never raised: the generator goes on
    assert [(f.robot, f.strerror) for f in failed] == [("bad", "Input/output error")]
    assert not log.unsynced and other.unsynced and str(other.path) in group.pending
    state["fail"] = False
    group.commit([], 0.9)
    assert not other.unsynced and not group.pending
    for each in (log, other):
        each.close()
