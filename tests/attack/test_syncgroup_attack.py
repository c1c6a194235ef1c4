"""Attack on claim 3: SyncGroup flushes at once and syncs every log within interval_s."""

import os

import pytest

import robot_sim.eventlog as eventlog
from robot_sim.eventlog import EventLog, SyncGroup


def _event(log, seq):
    return {"v": 2, "robot": log.robot, "seq": seq, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}


@pytest.fixture
def fsyncs(monkeypatch):
    """Where syncfs is missing: SyncGroup fsyncs each log. Count the fsyncs per file."""
    calls = []
    real = os.fsync
    monkeypatch.setattr(eventlog, "_syncfs", lambda fd: False)
    monkeypatch.setattr(
        eventlog.os, "fsync", lambda fd: (calls.append(os.readlink(f"/proc/self/fd/{fd}")), real(fd))[1]
    )
    return calls


def test_a_log_closed_while_pending(tmp_path, fsyncs):
    a, b = EventLog(tmp_path / "a.events", "a"), EventLog(tmp_path / "b.events", "b")
    group = SyncGroup(0.2)
    for log in (a, b):
        log.append([_event(log, 1)])
    group.commit([a, b], 0.0)
    for log in (a, b):
        log.append([_event(log, 2)])
    group.commit([a, b], 0.05)  # both pending
    a.close()
    errors = []
    t = 0.05
    while t < 2.0:
        t += 0.05
        try:
            group.commit([], t)
        except Exception as exc:
            errors.append(type(exc).__name__)
    print("errors", errors[:3], "b unsynced", b.unsynced)
    assert not b.unsynced, f"b written at 0.05 still unsynced at 2 s (errors: {errors[:1]})"


def test_an_fsync_error_midway(tmp_path, monkeypatch):
    """Fallback path: one fsync fails (EIO); the logs after it are dropped from pending unsynced."""
    monkeypatch.setattr(eventlog, "_syncfs", lambda fd: False)
    real = os.fsync
    state = {"fail": True}

    def flaky(fd):
        if state["fail"]:
            state["fail"] = False
            raise OSError(5, "EIO")
        return real(fd)

    a, b = EventLog(tmp_path / "a.events", "a"), EventLog(tmp_path / "b.events", "b")
    group = SyncGroup(0.2)
    for log in (a, b):
        log.append([_event(log, 1)])
        log.flush()  # the seq reservation is written (fsynced) at the first flush: the EIO is for the fsync
    monkeypatch.setattr(eventlog.os, "fsync", flaky)
    errors = []
    try:
        group.commit([a, b], 0.0)
    except OSError as exc:
        errors.append(exc)
    t = 0.0
    while t < 2.0:
        t += 0.05
        group.commit([], t)
    assert not (a.unsynced or b.unsynced), (
        f"after one EIO at 0 s: a unsynced={a.unsynced}, b unsynced={b.unsynced} at 2 s"
    )


def test_two_file_systems(tmp_path, monkeypatch):
    """Logs on /dev/shm and on the disk: syncfs of one fs must not mark the other synced."""
    if not os.path.isdir("/dev/shm") or os.stat("/dev/shm").st_dev == os.stat(tmp_path).st_dev:
        pytest.skip("no second file system")
    calls = []
    real_fsync, real_syncfs = os.fsync, eventlog._syncfs
    monkeypatch.setattr(
        eventlog.os,
        "fsync",
        lambda fd: (calls.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))), real_fsync(fd))[1],
    )
    monkeypatch.setattr(
        eventlog,
        "_syncfs",
        lambda fd: (calls.append(("syncfs", os.readlink(f"/proc/self/fd/{fd}"))), real_syncfs(fd))[1],
    )
    import tempfile

    shm = tempfile.mkdtemp(dir="/dev/shm")
    try:
        from pathlib import Path

        a, b = EventLog(tmp_path / "a.events", "a"), EventLog(Path(shm) / "b.events", "b")
        group = SyncGroup(0.2)
        for log in (a, b):
            log.append([_event(log, 1)])
        calls.clear()
        group.commit([a, b], 1.0)
        print(calls)
        fsynced = {p for k, p in calls if k == "fsync"}
        assert str(a.path) in fsynced and str(b.path) in fsynced
        a.close()
        b.close()
    finally:
        import shutil

        shutil.rmtree(shm)
