"""Checkpoints on disk, written atomically: a reader sees the old file or the new one, never half.

The bytes go to a temporary file in the same folder, are fsynced, and replace the old file by
`os.replace`; the folder is fsynced too, so the rename survives a crash. `CheckpointWriter` does
this on a thread of its own, so an fsync never stalls the agent's loop; it writes the newest
state handed to it, and `close` writes the last one before returning.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from pathlib import Path
from typing import Any

import msgpack

from protocol.errors import LmidError

CHECKPOINT_VERSION = 1


class CheckpointError(LmidError):
    """A checkpoint that cannot be used: unreadable, or written for another plant."""


def save(path: Path, fingerprint: str, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = msgpack.packb({"v": CHECKPOINT_VERSION, "plant": fingerprint, "state": state}, use_bin_type=True)
    temporary = path.with_suffix(path.suffix + ".tmp")
    with open(temporary, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def load(path: Path, fingerprint: str) -> dict[str, Any] | None:
    """The saved state, or None if there is no checkpoint yet."""
    if not path.exists():
        return None
    try:
        data = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=False)
    except (OSError, msgpack.UnpackException, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} is unreadable: {exc}; move it away to start afresh") from exc
    if not isinstance(data, dict) or data.get("v") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint {path} has an unknown format")
    if data.get("plant") != fingerprint:
        raise CheckpointError(f"checkpoint {path} was written for another plant model; use another --state-dir")
    state: dict[str, Any] = data["state"]
    return state


class CheckpointWriter:
    """Saves checkpoints in the background; only the newest pending state is written."""

    def __init__(self, path: Path, fingerprint: str) -> None:
        self.path = path
        self.fingerprint = fingerprint
        self._pending: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=1)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="checkpoint", daemon=True)
        self._thread.start()

    def submit(self, state: dict[str, Any]) -> None:
        """Queue `state` for writing, replacing one that is still waiting; re-raise a failed write."""
        if self._error is not None:
            raise CheckpointError(f"writing checkpoint {self.path} failed: {self._error}") from self._error
        with contextlib.suppress(queue.Empty):
            self._pending.get_nowait()  # an older state still waiting: the newer one replaces it
        self._pending.put(state)

    def _run(self) -> None:
        while (state := self._pending.get()) is not None:
            try:
                save(self.path, self.fingerprint, state)
            except OSError as exc:
                self._error = exc

    def close(self, final: dict[str, Any]) -> None:
        """Write `final` synchronously after whatever is pending, and stop the thread."""
        self._pending.put(None)
        self._thread.join()
        save(self.path, self.fingerprint, final)
