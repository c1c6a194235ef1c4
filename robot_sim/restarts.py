"""A simulated robot's start counter, and the random stream it draws from.

Each start of a robot process counts one more start in `<robot>.starts` (a durable, checksummed
file), and that count is the process's `epoch`. The robot's randomness is derived from the seed,
the robot's id and the epoch, so a restarted robot draws fresh events instead of replaying the
same stream as new evidence, while the same seed, id and epoch always give the same run.

A missing file is a first start (epoch 1). A damaged one cannot say how many starts there were, so
the epoch becomes the wall clock in seconds: larger than any count, so the event generator still
sees it as newer (`robot_sim.outbox.RawOrder` drops reports of older epochs).
"""

from __future__ import annotations

import struct
import time
import zlib
from pathlib import Path

import numpy as np

from protocol.durable import Damaged, seal, unseal, write_atomic

_TAG, _VERSION = b"starts", 1


def next_epoch(folder: Path, robot: str, clock: float | None = None) -> int:
    """Count a start of `robot` in `folder` and return it."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{robot}.starts"
    try:
        previous = struct.unpack("<q", unseal(_TAG, _VERSION, path.read_bytes(), str(path)))[0]
    except FileNotFoundError:
        previous = 0
    except (Damaged, struct.error):
        previous = int(time.time() if clock is None else clock)
    epoch = previous + 1
    write_atomic(path, seal(_TAG, _VERSION, struct.pack("<q", epoch)))
    return epoch


def robot_seed(seed: int, robot: str, epoch: int) -> np.random.SeedSequence:
    """The seed of one robot's stream in one epoch."""
    return np.random.SeedSequence([seed & 0xFFFFFFFF, zlib.crc32(robot.encode()), epoch])
