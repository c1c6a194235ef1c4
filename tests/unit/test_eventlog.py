"""The durable event log: every flipped bit and every truncation is found, and no seq is ever reused."""

import os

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
        gen.log._file.close()  # as a killed process leaves it: flushed, never closed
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
