"""Checkpoints on disk: written atomically, sealed with a checksum, checked before they are used.

`save` seals the estimator's state (`protocol.durable.seal`: tag, format version, length, SHA-256)
and replaces the file atomically, through a temporary file unique to this process. `load` gives the
state back only if the seal holds, the plant fingerprint is this estimator's, and the state keeps
its own invariants (`check_state`): per robot, shapes that fit the plant, counts only on
transitions the plant has, the counts summing to `last_seq` less the seqs its declared gaps left
uncounted, the stopping-rule monitor agreeing with the counts, the drift detector's segments fitting
them (`_check_segments`), policies naming controllable pairs. Anything else is `CheckpointError`,
and the agent recounts from the durable logs instead: a bad checkpoint is never used, not even in
part. A checkpoint of format 2, from before the segments were kept, is refused the same way, by its
format number: restoring its counts without their segments would put the old plant's visits back
into the evidence at segment 1's budget, while the recount gives the segments of the whole log.
`CheckpointWriter` does the writing on a thread of its own, so an fsync never stalls the agent's loop;
a write that fails (a full, read-only or failing disk) is reported back, never raised, and
`CheckpointHealth` says when to try again (`protocol.retry`: the checkpoint interval, doubling to
CHECKPOINT_RETRY_MOST_S) and what each status says about it until one succeeds. A checkpoint is only
a shortcut over the logs: an estimator that cannot write one estimates on.
Taking the state is the loop's own work, tens of milliseconds for a thousand robots:
`next_checkpoint_in` spaces checkpoints so that it takes at most CHECKPOINT_SHARE of the time.
Nothing is lost by a later checkpoint: after a crash the logs give whatever came after it.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from protocol.durable import Damaged, seal, unseal, write_atomic
from protocol.errors import LmidError
from protocol.plant import Plant
from protocol.retry import Retry

CHECKPOINT_VERSION = 3  # 3: with the drift detector's segments
CHECKPOINT_SHARE = 0.02  # of the time, at most, spent taking the state for checkpoints
CHECKPOINT_RETRY_MOST_S = 10.0  # a failed checkpoint is tried again at most this late (the interval, doubling)
_TAG = b"lmidckpt"


class CheckpointError(LmidError):
    """A checkpoint that cannot be used: unreadable, damaged, inconsistent, or for another plant."""


def save(path: Path, fingerprint: str, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = msgpack.packb({"plant": fingerprint, "state": state}, use_bin_type=True)
    write_atomic(path, seal(_TAG, CHECKPOINT_VERSION, payload))


def load(path: Path, plant: Plant, fingerprint: str) -> dict[str, Any] | None:
    """The saved state, checked; None if there is no checkpoint yet; `CheckpointError` if it is bad."""
    try:
        sealed = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} is unreadable: {exc.strerror or exc}") from None
    try:
        data = msgpack.unpackb(unseal(_TAG, CHECKPOINT_VERSION, sealed, f"checkpoint {path}"), strict_map_key=False)
    except Damaged as exc:
        raise CheckpointError(str(exc)) from None
    except (msgpack.UnpackException, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} is sealed but not readable: {exc}") from None
    if not isinstance(data, dict) or data.get("plant") != fingerprint:
        raise CheckpointError(f"checkpoint {path} was written for another plant model")
    state = data.get("state")
    try:
        check_state(plant, state)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise CheckpointError(f"checkpoint {path} is inconsistent: {exc}") from None
    return state


def check_state(plant: Plant, state: Any) -> None:
    """Raise ValueError (or TypeError, KeyError) unless `state` is one an estimator of `plant` could have saved."""
    n, m = plant.delta.shape
    if not isinstance(state, dict) or set(state) != {"robots", "policies"}:
        raise ValueError("not an estimator state")
    for robot, track in state["robots"].items():
        last, head = _whole(track["last_seq"]), _whole(track["head_seq"])
        if head < last:
            raise ValueError(f"{robot}: head_seq {head} below last_seq {last}")
        missing = 0
        for first, gap_last, _reason, counted in track["gaps"]:
            if not (1 <= _whole(first) <= _whole(gap_last) <= last and 0 <= _whole(counted) <= gap_last - first + 1):
                raise ValueError(f"{robot}: gap {first}..{gap_last} does not fit")
            missing += gap_last - first + 1 - counted
        total = np.zeros((n, m), dtype=np.int64)
        for version, flat in track["by_version"].items():
            _whole(int(version))
            counts = np.array(flat, dtype=np.int64)
            if counts.shape != (n * m,) or (counts < 0).any():
                raise ValueError(f"{robot}: counts of version {version} have the wrong shape or sign")
            total += counts.reshape(n, m)
        if (total[~plant.defined] != 0).any():
            raise ValueError(f"{robot}: counts on transitions the plant does not have")
        if int(total.sum()) != last - missing:
            raise ValueError(f"{robot}: {int(total.sum())} events counted, but last_seq {last} less {missing} missing")
        monitor = track["monitor"]
        if _whole(monitor["n_events"]) != total.sum() or monitor["visits"] != total.sum(axis=1).tolist():
            raise ValueError(f"{robot}: the stopping-rule monitor disagrees with the counts")
        if len(monitor["imbalance"]) != n or len(monitor["gaussian_met_at"]) != n:
            raise ValueError(f"{robot}: the stopping-rule monitor does not fit the plant")
        _check_segments(plant, robot, track["drift"], total)
    allowed = plant.defined & plant.controllable[None, :]
    for robot, versions in state["policies"].items():
        for version, pairs in versions.items():
            _whole(int(version))
            for i, j in pairs:
                if not (0 <= i < n and 0 <= j < m and allowed[i, j]):
                    raise ValueError(f"{robot}: policy {version} disables ({i}, {j}), not a controllable pair")


def _check_segments(plant: Plant, robot: str, drift: Any, total: np.ndarray) -> None:
    """Raise ValueError unless the detector's segments fit the counts: a number from 1 per row; a start,
    within the row's counts, for each row past segment 1 and no other; pending starts only after an alarm."""
    n, m = plant.delta.shape
    if not isinstance(drift, dict) or set(drift) != {"segments", "starts", "pending"}:
        raise ValueError(f"{robot}: not the drift detector's segments")
    segments = [_whole(number) for number in drift["segments"]]
    if len(segments) != n or min(segments, default=1) < 1:
        raise ValueError(f"{robot}: the drift segments do not fit the plant")
    rows = [_whole(row) for row, _ in drift["starts"]]
    if rows != [row for row in range(n) if segments[row] > 1]:
        raise ValueError(f"{robot}: drift segment starts {rows[:8]} are not those of the rows past segment 1")
    for row, start in drift["starts"]:
        counts = [_whole(count) for count in start]
        if len(counts) != m or (np.array(counts) > total[row]).any():
            raise ValueError(f"{robot}: the drift segment of row {row} starts beyond its counts")
    pending = [_whole(row) for row in drift["pending"]]
    if len(set(pending)) != len(pending) or any(row >= n or segments[row] < 2 for row in pending):
        raise ValueError(f"{robot}: a pending drift segment that no alarm began")


def _whole(value: Any) -> int:
    if value.__class__ is not int or value < 0:
        raise ValueError(f"{value!r:.40} is not a whole number >= 0")
    return value


def next_checkpoint_in(interval_s: float, cost_s: float) -> float:
    """Seconds until the next checkpoint: `interval_s`, or longer if taking the state cost `cost_s`
    of CPU, so that checkpoints take at most CHECKPOINT_SHARE of the time."""
    return max(interval_s, cost_s / CHECKPOINT_SHARE)


class CheckpointHealth:
    """Whether the checkpoints are being written, and when to try the next one after a failure: the
    policy of an estimator that estimates on without them. Pure: it is told each write's outcome and
    the time."""

    def __init__(self, interval_s: float, most_s: float = CHECKPOINT_RETRY_MOST_S) -> None:
        self.retry = Retry(interval_s, max(interval_s, most_s))
        self.error = ""  # why the latest write failed ("" while they succeed)

    @property
    def failing(self) -> bool:
        return self.retry.failing

    def failed(self, error: str, now: float) -> bool:
        """A write failed at `now` for `error`; the next is due after the back-off. Whether it began an outage."""
        self.error = error or "unknown error"
        return self.retry.failed(now)

    def written(self, now: float) -> float | None:
        """A write succeeded at `now`. Returns how long the outage it ends lasted, or None if there was none."""
        self.error = ""
        return self.retry.succeeded(now)

    def due(self, now: float) -> bool:
        """Whether a checkpoint may be taken now, as far as failures go (the interval is the caller's)."""
        return self.retry.due(now)

    def status(self, now: float) -> dict[str, Any]:
        """What a robot's status says about the checkpoints: for how long they have failed (0: written) and why."""
        return {"checkpoint_failing_s": self.retry.failing_s(now), "checkpoint_error": self.error}


class CheckpointWriter:
    """Saves checkpoints in the background; only the newest pending state is written. Each write's
    outcome (None, or why it failed) is kept for `outcomes`; nothing about the disk is raised."""

    def __init__(self, path: Path, fingerprint: str) -> None:
        self.path = path
        self.fingerprint = fingerprint
        self._pending: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=1)
        self._outcomes: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="checkpoint", daemon=True)
        self._thread.start()

    def submit(self, state: dict[str, Any]) -> None:
        """Queue `state` for writing, replacing one that is still waiting."""
        with contextlib.suppress(queue.Empty):
            self._pending.get_nowait()  # an older state still waiting: the newer one replaces it
        self._pending.put(state)

    def outcomes(self) -> list[str | None]:
        """What the writes finished since the last call came to, in order: None for one written, else why not."""
        out: list[str | None] = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._outcomes.get_nowait())
        return out

    def _run(self) -> None:
        while (state := self._pending.get()) is not None:
            self._outcomes.put(self._save(state))

    def _save(self, state: dict[str, Any]) -> str | None:
        try:
            save(self.path, self.fingerprint, state)
        except OSError as exc:
            return exc.strerror or str(exc) or type(exc).__name__
        return None

    def close(self, final: dict[str, Any]) -> str | None:
        """Write `final` synchronously after whatever is pending, and stop the thread. Returns why the final
        write failed, or None."""
        self._pending.put(None)
        self._thread.join()
        return self._save(final)
