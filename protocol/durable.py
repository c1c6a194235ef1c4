"""Files that survive crashes, and say so when they do not: atomic replacement, checksums, locks.

- `write_atomic(path, data)`: the bytes go to a temporary file of this process (its name holds the
  pid and a random part, so two processes never share one), are fsynced, and replace `path` by
  `os.replace`; the folder is fsynced too, so the rename survives a power cut. A reader sees the
  old file or the new one, never half.
- `seal(data)` / `unseal(sealed)`: a magic tag, a format version, the length and a SHA-256 around a
  payload, so that a truncated or flipped file is found (`Damaged`), never read as if sound.
- `DirectoryLock`: an exclusive flock on a file, holding the owner's pid, for "one owner per folder".
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import struct
from pathlib import Path
from typing import BinaryIO

from protocol.errors import LmidError

_SEAL = struct.Struct("<8sHQ32s")  # tag, format version, payload length, SHA-256 of the payload


class Damaged(LmidError):
    """A file whose checksum, length or tag is wrong: truncated, flipped, or not ours."""


class Locked(LmidError):
    """Another process holds the lock."""


def write_atomic(path: Path, data: bytes) -> None:
    """Replace `path` by `data`, atomically and durably."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    try:
        with open(temporary, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def seal(tag: bytes, version: int, payload: bytes) -> bytes:
    """`payload` behind a header that lets `unseal` prove it whole."""
    return _SEAL.pack(tag.ljust(8, b"\0")[:8], version, len(payload), hashlib.sha256(payload).digest()) + payload


def unseal(tag: bytes, version: int, sealed: bytes, what: str) -> bytes:
    """The payload of `seal`; `Damaged`, naming `what`, if anything about it is off."""
    if len(sealed) < _SEAL.size:
        raise Damaged(f"{what} is truncated ({len(sealed)} bytes)")
    found_tag, found_version, size, digest = _SEAL.unpack_from(sealed)
    payload = sealed[_SEAL.size :]
    if found_tag != tag.ljust(8, b"\0")[:8]:
        raise Damaged(f"{what} is not an lmid file of this kind")
    if found_version != version:
        raise Damaged(f"{what} has format {found_version}, this lmid reads {version}")
    if size != len(payload):
        raise Damaged(f"{what} is truncated or extended ({len(payload)} of {size} bytes)")
    if hashlib.sha256(payload).digest() != digest:
        raise Damaged(f"{what} fails its checksum (flipped or overwritten bytes)")
    return payload


class DirectoryLock:
    """An exclusive lock on `path` for this process, released by `close` (or the process's end)."""

    def __init__(self, path: Path, what: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.handle: BinaryIO = open(path, "a+b")  # noqa: SIM115 - held as long as the lock
        try:
            fcntl.flock(self.handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.handle.seek(0)
            holder = self.handle.read().decode(errors="replace").strip() or "another process"
            self.handle.close()
            raise Locked(f"{what} is in use by pid {holder}") from None
        os.pwrite(self.handle.fileno(), str(os.getpid()).ljust(12).encode(), 0)  # no truncate: it is slow here

    def close(self) -> None:
        self.handle.close()
