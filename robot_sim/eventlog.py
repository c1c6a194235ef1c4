"""The durable event log on the robot's side: the source of truth of a robot's event sequence.

One file per robot, `<robot>.events`: a header, then records, each framed as

    magic (2 bytes) | length (u32) | CRC-32 of the payload (u32) | payload (msgpack map)

A record is an event (the map as published, with its seq), a declared gap (`first`..`last`: seqs
that name no event anyone can give), or a policy record (the disabled pairs of a policy version the
robot acknowledged, so that a log replayed from scratch still says what was censored).

What it guarantees:
- **Nothing published is lost by a killed process.** Each batch is flushed to the OS before its
  events are published (`commit`), and fsynced every `fsync_interval_s` (a generator process
  syncs all its logs at once, `SyncGroup`).
- **A flipped or torn record is found, never read as an event.** On open the file is scanned and
  every record's CRC checked. A bad stretch in the middle is skipped, its seqs become a declared gap
  ("corrupt"); a bad tail is cut off.
- **A seq never names two different events.** Seqs are handed out against a reservation kept in
  `<robot>.seq` (written atomically, fsynced, with a checksum) before any of them is used, in blocks
  of about `RESERVE_S` seconds of events (at least `reserve_block`). After an unclean stop the seqs
  between the log's last one and the reservation may have been published before the log lost them (a
  power cut, a truncated file), so they become a declared gap ("unlogged") and the sequence resumes
  after it. A clean `close` shrinks the reservation to the last seq, so a clean restart leaves no
  gap. A missing or damaged reservation file beside a non-empty log is answered with a jump of
  `LOST_RESERVATION_JUMP` seqs.
- **One writer.** The log is locked (`<robot>.events.lock`, flock) for as long as it is open; a
  second writer gets `LogLocked`.
- **A full or failing disk loses nothing already taken.** Records are framed in memory (`append`,
  `declare_gap`, `record_policy` do no I/O) and written at `flush` (the reservation first, then the
  records, at their offsets, so a write cut short is written again whole). A write that fails raises
  `LogWriteError` and keeps everything in memory for the next `flush`; until one succeeds,
  `logged_seq` (what heads, receipts and replays may name) stays where the disk is. `close` never
  raises for the disk: it says what it could not write (`Unwritten`), and the reservation keeps
  those seqs from being used again.

`read_after(seq, limit)` serves replays; `scan(path)` reads a log without touching it.
"""

from __future__ import annotations

import bisect
import contextlib
import ctypes
import os
import struct
import time
import zlib
from array import array
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from protocol.durable import DirectoryLock, Locked, write_atomic
from protocol.errors import LmidError
from protocol.messages import SCHEMA_VERSION

HEADER = b"LMIDLOG\x02"
MAGIC = b"\xd5\x4c"
FRAME = struct.Struct("<2sII")  # magic, payload length, CRC-32 of the payload
MAX_RECORD_BYTES = 1 << 20
RESERVE_BLOCK = 256  # seqs reserved at least at a time: one small fsynced write per block
RESERVE_S = 2.0  # blocks grow to about this long at the rate events come (at most RESERVE_MAX seqs)
RESERVE_MAX = 1 << 16
LOST_RESERVATION_JUMP = 1_000_000


class SyncGroup:
    """The logs of one generator process made durable together: each is flushed to the OS at every
    commit, as `EventLog.commit` does, and every `interval_s` one syncfs(2) of their file system puts
    them all on disk at once, where an fsync per log cost a system call and a journal commit per
    robot (5000 a second for 1000 robots at 0.2 s, about half the generator's CPU). The bound on what
    a power cut can take is the same, `interval_s`. Where syncfs is missing (not Linux) or fails, each
    log that has something unsynced is fsynced, as before."""

    def __init__(self, interval_s: float = 0.2) -> None:
        if not interval_s > 0:
            raise ValueError(f"a sync interval must be positive, got {interval_s!r}")
        self.interval_s = interval_s
        self.last = -float("inf")
        self.pending: dict[str, EventLog] = {}  # logs written since the last sync, by path

    def commit(self, logs: Iterator[EventLog] | list[EventLog], now: float) -> list[LogWriteError]:
        """Flush these logs; sync every log written since the last sync when `interval_s` is due.
        Returns the failures, one per log that could not be written or synced (never raises them)."""
        failed = []
        for log in logs:
            try:
                log.flush()
            except LogWriteError as exc:
                failed.append(exc)  # what it wrote before is pending already; the rest waits for its next commit
                continue
            if log.unsynced:
                self.pending[str(log.path)] = log
        if self.pending and now - self.last >= self.interval_s:
            failed += self.sync(now)
        return failed

    def next_s(self, now: float) -> float | None:
        """Seconds until the next sync is due (0: now), or None when nothing waits for one."""
        return max(0.0, self.last + self.interval_s - now) if self.pending else None

    def sync(self, now: float) -> list[LogWriteError]:
        """Every pending log on disk now: what each had flushed when the sync began (what is written
        after stays unsynced, for the next). A closed log needs none (closing fsyncs it); a log that
        cannot be flushed has what it did write synced; a log whose fsync fails stays pending. Returns
        those failures, once the others are synced."""
        pending = [log for log in self.pending.values() if not log.closed]
        self.pending, self.last = {}, now
        flushed = []
        failed = []
        for log in pending:
            try:
                log.flush()
            except LogWriteError as exc:
                failed.append(exc)
            flushed.append(log.tell())
        if not pending:
            return failed
        if not _syncfs(pending[0].fileno()) or len({os.fstat(log.fileno()).st_dev for log in pending}) > 1:
            for k, log in enumerate(pending):
                try:
                    os.fsync(log.fileno())
                except OSError as exc:
                    failed.append(LogWriteError(log.robot, log.path, exc, "sync"))
                    flushed[k] = -1
                    self.pending[str(log.path)] = log
        for log, position in zip(pending, flushed, strict=True):
            if position >= 0:
                log.synced(now, position)
        return failed


def _syncfs(fd: int) -> bool:
    """syncfs(2) of the file system holding `fd`; False where it is missing or fails."""
    call = getattr(_LIBC, "syncfs", None) if _LIBC is not None else None
    return call is not None and call(fd) == 0


try:
    _LIBC: ctypes.CDLL | None = ctypes.CDLL(None, use_errno=True)
except OSError:  # no C library to load: fsync each log
    _LIBC = None


class LogError(LmidError):
    """An event log that cannot be used as it is."""


class LogLocked(LogError):
    """Another process has this log open for writing."""


class LogWriteError(LogError):
    """A log (or its seq reservation) that could not be written or synced: a full, read-only or failing
    disk. What was not written stays in memory, for the next `EventLog.flush`."""

    def __init__(self, robot: str, path: Path, exc: OSError, doing: str = "write") -> None:
        self.robot = robot
        self.path = path
        self.errno = exc.errno
        self.strerror = exc.strerror or str(exc) or type(exc).__name__
        super().__init__(f"cannot {doing} event log {path}: {self.strerror}")


@dataclass(frozen=True)
class Unwritten:
    """What a log closed on a disk it could not write left unwritten: seqs `first`..`last`, of which
    `events` events, and why. None of them was published or acknowledged (both wait for the write),
    so the robot's outbox still holds their reports; the next open declares the seqs its reservation
    covers a gap."""

    robot: str
    first: int
    last: int
    events: int
    reason: str


@dataclass(frozen=True)
class Record:
    """One record of a log: kind "event", "gap" or "policy", its map, and where it lies in the file."""

    kind: str
    fields: dict[str, Any]
    start: int
    end: int


def _kind(fields: Any) -> str | None:
    if not isinstance(fields, dict):
        return None
    if "seq" in fields:
        return "event" if isinstance(fields["seq"], int) else None
    if "first" in fields:
        return "gap" if isinstance(fields["first"], int) and isinstance(fields.get("last"), int) else None
    if "version" in fields:
        return "policy"
    return None


def frame(fields: dict[str, Any]) -> bytes:
    payload = msgpack.packb(fields, use_bin_type=True)
    return FRAME.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload


def _read_frame(data: bytes | memoryview, at: int) -> tuple[Any, int] | None:
    """The record at `at` and where the next one starts, or None if none whole and sound starts there."""
    if len(data) - at < FRAME.size:
        return None
    magic, size, crc = FRAME.unpack_from(data, at)
    end = at + FRAME.size + size
    if magic != MAGIC or size > MAX_RECORD_BYTES or end > len(data):
        return None
    payload = bytes(data[at + FRAME.size : end])
    if zlib.crc32(payload) != crc:
        return None
    try:
        fields = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError):
        return None
    return (fields, end) if _kind(fields) else None


def scan(path: Path) -> Iterator[Record]:
    """Every sound record of a log, in file order, read-only; bad stretches are skipped."""
    data = path.read_bytes()
    if data.startswith(HEADER):
        at = len(HEADER)
    elif data[:1] in (b"\x87", b"\x88"):  # a bare msgpack map: the format before records were framed
        raise LogError(f"{path} was written by an older lmid (format 1): move it away to start a new log")
    else:  # a damaged header, or not a log at all: whatever sound records it holds still count
        at = _resync(data, 0)
    while at < len(data):
        found = _read_frame(data, at)
        if found is None:
            at = _resync(data, at + 1)
            continue
        fields, end = found
        yield Record(_kind(fields) or "", fields, at, end)
        at = end


def _resync(data: bytes, at: int) -> int:
    """The start of the next sound record after a bad stretch (len(data) if there is none)."""
    while True:
        at = data.find(MAGIC, at)
        if at < 0:
            return len(data)
        if _read_frame(data, at) is not None:
            return at
        at += 1


def _reservation_path(path: Path) -> Path:
    return path.with_suffix(".seq")


def read_reservation(path: Path) -> int | None:
    """The reserved seq of a log, or None if its file is missing or damaged."""
    try:
        data = _reservation_path(path).read_bytes()
    except OSError:
        return None
    if len(data) != 12:
        return None
    reserved, crc = struct.unpack("<qI", data)
    return reserved if zlib.crc32(data[:8]) == crc and reserved >= 0 else None


def _write_reservation(path: Path, reserved: int) -> None:
    head = struct.pack("<q", reserved)
    write_atomic(_reservation_path(path), head + struct.pack("<I", zlib.crc32(head)))


class EventLog:
    """Append-only, seq-indexed log of one robot's events, gaps and policy records."""

    def __init__(
        self, path: Path, robot: str, fsync_interval_s: float = 0.2, reserve_block: int = RESERVE_BLOCK
    ) -> None:
        self.path = path
        self.robot = robot
        self.fsync_interval_s = fsync_interval_s
        self.reserve_block = reserve_block
        self._reserve_size = reserve_block
        self._reserved_at = time.monotonic()
        self.offsets = array("q")  # offsets[k]: the record of seq k + 1 (a gap's seqs all point at it)
        self.gaps: dict[int, dict[str, Any]] = {}  # first seq → gap map, of every gap in the log
        self._gap_starts: list[int] = []
        self.policies: dict[int, dict[str, Any]] = {}  # version → policy record
        self.last_event: dict[str, Any] | None = None
        self.last_origin: tuple[int, int] | None = None  # (epoch, rseq) of the last raw report logged
        self.declared: list[dict[str, Any]] = []  # gaps this open found and declared
        self._pending = bytearray()  # framed records after `_written`, not yet written to the file
        self._pending_events = 0  # events among them
        self._reserved_on_disk = -1  # the reservation as its file says (-1: none read or written)
        self._reserved = 0  # the reservation the next flush writes first, if it is beyond the file's
        self.failure: str | None = None  # why the last flush failed; None once one succeeds
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._lock = DirectoryLock(path.with_name(path.name + ".lock"), str(path))
        except Locked as exc:
            raise LogLocked(f"{exc}: only one event generator may write a robot's log") from None
        self._fd = -1
        try:
            self._recover()
            self._fd = os.open(path, os.O_WRONLY)  # records go at their offsets (pwrite): lives as long as the log
            self._written = self._sound_end  # the file's bytes up to here are whole records
            self._logged_seq = self.last_seq
            self.logged_event: dict[str, Any] | None = self.last_event  # the last event written to the file
            self._last_sync, self._synced_at = 0.0, -1
            self._resume()
        except LogWriteError as exc:
            self._abandon()
            raise LogError(str(exc)) from None
        except BaseException:
            self._abandon()
            raise

    def _abandon(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self._lock.close()

    @property
    def last_seq(self) -> int:
        """The last seq handed out (written or not)."""
        return len(self.offsets)

    @property
    def logged_seq(self) -> int:
        """The last seq whose record (and every one before it) is written to the file: what a head, a
        receipt or a replay may name."""
        return self._logged_seq

    # -- opening -------------------------------------------------------------------------------
    def _recover(self) -> None:
        if not self.path.exists() or self.path.stat().st_size == 0:
            with open(self.path, "wb") as f:
                f.write(HEADER)
            self._sound_end = len(HEADER)
            return
        good = len(HEADER)
        for record in scan(self.path):
            if record.start > good and record.kind in ("event", "gap"):
                first = int(record.fields["seq"] if record.kind == "event" else record.fields["first"])
                if first > self.last_seq + 1:  # a bad stretch before this record hid these seqs
                    self.declared.append(self._index_gap(self._gap(self.last_seq + 1, first - 1, "corrupt", 0.0), -1))
            self._index(record)
            good = record.end
        self._sound_end = good
        if good < self.path.stat().st_size:  # a torn or damaged tail: cut it off
            os.truncate(self.path, good)

    def _index(self, record: Record) -> None:
        fields = record.fields
        if record.kind == "policy":
            self.policies[int(fields["version"])] = fields
            return
        first = int(fields["seq"] if record.kind == "event" else fields["first"])
        if first != self.last_seq + 1:  # out of order: damaged in a way the CRC cannot see; skip it
            return
        if record.kind == "event":
            self.offsets.append(record.start)
            self._took(fields)
        elif int(fields["last"]) >= first:
            self._index_gap(fields, record.start)

    def _gap(self, first: int, last: int, reason: str, t: float) -> dict[str, Any]:
        return {"v": SCHEMA_VERSION, "robot": self.robot, "first": first, "last": last, "reason": reason, "t": t}

    def _index_gap(self, gap: dict[str, Any], offset: int) -> dict[str, Any]:
        """Index a gap's seqs (`offset`: its record, or −1 for a stretch found damaged on open)."""
        self.gaps[int(gap["first"])] = gap
        self._gap_starts.append(int(gap["first"]))
        self.offsets.extend([offset] * (int(gap["last"]) - int(gap["first"]) + 1))
        return gap

    def _resume(self) -> None:
        """Declare the seqs an unclean stop may have used, and reserve the next block."""
        reserved = found = read_reservation(self.path)
        self._reserved_on_disk = -1 if found is None else found
        if reserved is None and self.last_seq > 0:
            reserved = self.last_seq + LOST_RESERVATION_JUMP
            reason = "reservation_lost"
        else:
            reason = "unlogged"
        if reserved is not None and reserved > self.last_seq:
            self.declare_gap(self.last_seq + 1, reserved, reason, 0.0)
        self._reserved = self.last_seq  # nothing beyond is used yet: the first append reserves
        self.commit(0.0, force_sync=True)  # the reservation (if it moved), then the gap, on disk

    # -- writing -------------------------------------------------------------------------------
    def append(self, events: list[dict[str, Any]]) -> None:
        """Add events whose seqs continue the log (in memory: `commit` writes them, before they are
        published)."""
        if events and events[-1]["seq"] > self._reserved:  # on disk at the next flush, before any of them
            self._reserved = events[-1]["seq"] + self._block()
        for event in events:
            if event["seq"] != self.last_seq + 1:
                raise LogError(f"event log {self.path}: seq {event['seq']} after {self.last_seq}")
            self.offsets.append(self._written + len(self._pending))
            self._pending += frame(event)
            self._pending_events += 1
            self._took(event)

    def _block(self) -> int:
        """The next reservation's size: about RESERVE_S seconds at the rate the last one was used up, so
        that reserving stays rare at any rate and an unclean stop leaves a gap of seconds, not more."""
        now = time.monotonic()
        used_s, self._reserved_at = now - self._reserved_at, now
        if used_s < RESERVE_S / 2:
            self._reserve_size = min(self._reserve_size * 2, RESERVE_MAX)
        elif used_s > RESERVE_S * 4:
            self._reserve_size = max(self._reserve_size // 2, self.reserve_block)
        return self._reserve_size

    def _took(self, event: dict[str, Any]) -> None:
        self.last_event = event
        if isinstance(event.get("raw_epoch"), int) and isinstance(event.get("raw_rseq"), int):
            self.last_origin = (event["raw_epoch"], event["raw_rseq"])

    def declare_gap(self, first: int, last: int, reason: str, t: float) -> dict[str, Any]:
        """Record that seqs `first`..`last` name no event this log can give."""
        if first != self.last_seq + 1 or last < first:
            raise LogError(f"event log {self.path}: gap {first}..{last} after {self.last_seq}")
        gap = self._gap(first, last, reason, t)
        offset = self._written + len(self._pending)
        self._pending += frame(gap)
        self.declared.append(self._index_gap(gap, offset))
        return gap

    def record_policy(self, version: int, disabled: list[list[str]], t: float) -> bool:
        """Keep the disabled pairs of a policy version (once per version); whether it was new."""
        if version in self.policies:
            return False
        record = {"v": SCHEMA_VERSION, "robot": self.robot, "version": version, "t": t, "disabled": disabled}
        self._pending += frame(record)
        self.policies[version] = record
        return True

    def commit(self, now: float, force_sync: bool = False) -> None:
        """Flush to the OS (survives a killed process) and fsync when `fsync_interval_s` is due (and
        something was written since the last fsync). `LogWriteError` if either fails."""
        self.flush()
        if force_sync or (self.unsynced and now - self._last_sync >= self.fsync_interval_s):
            try:
                os.fsync(self._fd)
            except OSError as exc:
                raise LogWriteError(self.robot, self.path, exc, "sync") from None
            self.synced(now)

    @property
    def unsynced(self) -> bool:
        """Whether something was added since the last fsync (written or not)."""
        return self._written + len(self._pending) != self._synced_at

    @property
    def unwritten(self) -> int:
        """Seqs handed out whose records are not written yet (after a failed flush)."""
        return self.last_seq - self._logged_seq

    def fileno(self) -> int:
        return self._fd

    def flush(self) -> None:
        """To the OS (what a killed process leaves is in the log): the reservation if it moved, then the
        records not written yet. `LogWriteError` if the disk refuses; everything stays for the next try."""
        if self._fd < 0:
            return
        try:
            if self._reserved > self._reserved_on_disk:  # before any seq of the block is on disk or published
                _write_reservation(self.path, self._reserved)
                self._reserved_on_disk = self._reserved
            if self._pending:
                with memoryview(self._pending) as data:  # released even when a write fails
                    done = 0
                    while done < len(data):  # a short write: the rest, at its offset
                        done += os.pwrite(self._fd, data[done:], self._written + done)
                self._written += len(self._pending)
                self._pending = bytearray()
                self._pending_events = 0
        except OSError as exc:
            failed = LogWriteError(self.robot, self.path, exc)
            self.failure = failed.strerror
            raise failed from None
        self._logged_seq, self.logged_event, self.failure = self.last_seq, self.last_event, None

    def tell(self) -> int:
        """The end of what is written to the file."""
        return self._written

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def synced(self, now: float, position: int | None = None) -> None:
        """The log is on disk up to `position` (default: all flushed so far), by an fsync of it or
        `SyncGroup`'s syncfs."""
        self._last_sync, self._synced_at = now, self._written if position is None else position

    # -- reading -------------------------------------------------------------------------------
    def read_after(self, seq: int, limit: int) -> list[Record]:
        """Up to `limit` seqs after `seq`, in order: event records, and a gap record once for a gap
        (counting its seqs); then the policy records the events' versions name, ahead of them."""
        start, logged = max(seq, 0), self._logged_seq  # only what is written: what a head may have named
        if start >= logged or limit <= 0:
            return []
        out: list[Record] = []
        stop = min(logged, start + limit)
        low = next((self.offsets[k] for k in range(start, stop) if self.offsets[k] >= 0), None)
        high = next((self.offsets[k] for k in range(stop, logged) if self.offsets[k] >= 0), None)
        high = self._written if high is None else high
        data = b""
        if low is not None:
            with open(self.path, "rb") as f:
                f.seek(low)
                data = f.read(high - low)
        k = start
        while k < stop:
            gap = self._gap_at(k + 1)
            if gap is not None:
                out.append(Record("gap", gap, self.offsets[k], self.offsets[k]))
                k = int(gap["last"])
                continue
            offset = self.offsets[k]
            found = _read_frame(data, offset - (low or 0))
            if found is None:  # damaged since it was opened: that seq is lost now, as on the next open
                self._damaged(k + 1)
                continue
            out.append(Record("event", found[0], offset, offset + found[1] - (offset - (low or 0))))
            k += 1
        versions = {int(r.fields["policy"]) for r in out if r.kind == "event"}
        policies = [Record("policy", self.policies[v], -1, -1) for v in sorted(versions) if v in self.policies]
        return policies + out

    def _damaged(self, seq: int) -> None:
        """Seq `seq`'s record failed its CRC after the log was opened: declare it a corrupt gap, in
        memory (the next open finds the same damage and declares the same gap)."""
        gap = self._gap(seq, seq, "corrupt", 0.0)
        self.gaps[seq] = gap
        bisect.insort(self._gap_starts, seq)
        self.offsets[seq - 1] = -1
        self.declared.append(gap)

    def _gap_at(self, seq: int) -> dict[str, Any] | None:
        k = bisect.bisect_right(self._gap_starts, seq) - 1
        if k < 0:
            return None
        gap = self.gaps[self._gap_starts[k]]
        return gap if gap["first"] <= seq <= gap["last"] else None

    def close(self) -> Unwritten | None:
        """Flush, fsync, shrink the reservation to the last seq (a clean stop), and unlock. Twice is once.
        On a disk that refuses, nothing is raised: what was not written is returned (`Unwritten`)."""
        if self._fd < 0:
            return None
        unwritten: Unwritten | None = None
        try:
            try:
                self.flush()
            except LogWriteError as exc:
                events = self._pending_events
                unwritten = Unwritten(self.robot, self._logged_seq + 1, self.last_seq, events, exc.strerror)
            try:
                if os.fstat(self._fd).st_size > self._written:  # the torn tail of a write cut short
                    os.ftruncate(self._fd, self._written)
                os.fsync(self._fd)
            except OSError as exc:
                unwritten = unwritten or Unwritten(self.robot, self._logged_seq + 1, self.last_seq, 0, str(exc))
            if unwritten is None and self._reserved_on_disk != self.last_seq:
                with contextlib.suppress(OSError):  # a stale reservation costs a declared gap, never a reuse
                    _write_reservation(self.path, self.last_seq)
        finally:
            os.close(self._fd)
            self._fd = -1
            self._lock.close()
        return unwritten
