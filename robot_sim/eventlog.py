"""The durable event log on the robot's side: every generated event, in seq order, on disk.

Records are msgpack event maps appended to one file. Each batch is committed (flushed to the
OS) before its events are published, so a killed process loses nothing it published; `fsync_interval_s`
bounds what a power cut could lose. On open, the file is scanned: the last seq and the DFSA state
are recovered, so a restarted generator continues the sequence, and a torn final record (a kill
in mid-write) is cut off. `read_after(seq)` serves replays to estimators that missed events;
`scan(path)` reads a log without touching it (`lmid plot convergence` reads a live one so).
"""

from __future__ import annotations

import os
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack


def scan(path: Path) -> Iterator[tuple[int, int, dict[str, Any]]]:
    """(start, end, record) of every whole record of a log, read-only; stops at a torn tail."""
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False)
        start = 0
        while True:
            try:
                record = unpacker.unpack()
            except (msgpack.OutOfData, msgpack.UnpackException, ValueError):
                return
            end = unpacker.tell()
            yield start, end, record
            start = end


class EventLog:
    """Append-only, seq-indexed log of event maps."""

    def __init__(self, path: Path, fsync_interval_s: float = 0.2) -> None:
        self.path = path
        self.fsync_interval_s = fsync_interval_s
        self.offsets = array("q")  # offsets[k] is where the event with seq k + 1 starts
        self.last_event: dict[str, Any] | None = None
        path.parent.mkdir(parents=True, exist_ok=True)
        self._recover()
        self._file = open(path, "ab")  # noqa: SIM115 - lives as long as the log
        self._last_sync = 0.0

    @property
    def last_seq(self) -> int:
        return len(self.offsets)

    def _recover(self) -> None:
        if not self.path.exists():
            return
        good = 0
        for offset, end, record in scan(self.path):
            self.offsets.append(offset)
            good = end
            self.last_event = record
        if good < self.path.stat().st_size:
            os.truncate(self.path, good)

    def append(self, events: list[dict[str, Any]]) -> None:
        """Write events whose seqs continue the log; `commit` before publishing them."""
        position = self._file.tell()
        for event in events:
            if event["seq"] != self.last_seq + 1:
                raise ValueError(f"event log {self.path}: seq {event['seq']} after {self.last_seq}")
            record = msgpack.packb(event, use_bin_type=True)
            self.offsets.append(position)
            position += len(record)
            self._file.write(record)
            self.last_event = event

    def commit(self, now: float) -> None:
        """Flush to the OS (survives a killed process) and fsync when `fsync_interval_s` is due."""
        self._file.flush()
        if now - self._last_sync >= self.fsync_interval_s:
            os.fsync(self._file.fileno())
            self._last_sync = now

    def read_after(self, seq: int, limit: int) -> list[dict[str, Any]]:
        """Up to `limit` events with seq > `seq`, in order."""
        start = max(seq, 0)
        if start >= self.last_seq or limit <= 0:
            return []
        self._file.flush()
        with open(self.path, "rb") as f:
            f.seek(self.offsets[start])
            unpacker = msgpack.Unpacker(f, raw=False)
            return [unpacker.unpack() for _ in range(min(limit, self.last_seq - start))]

    def close(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
