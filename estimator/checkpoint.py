"""Checkpoints on disk: written atomically, sealed with a checksum, checked before they are used.

`save` seals the estimator's state (`protocol.durable.seal`: tag, format version, length, SHA-256)
and replaces the file atomically, through a temporary file unique to this process. `load` gives the
state back only if the seal holds, the plant fingerprint is this estimator's, and the payload is one
an estimator of this plant and stopping configuration could have written. The seal proves the bytes
are the ones written; it cannot prove they were right when written (a tool that edits the payload can
seal it again). So the payload proves itself too, in three ways:

- **Invariants** (`check_state`) over every key any restore reads, with its type, shape and range:
  per robot, counts only on transitions the plant has, summing to `last_seq` less the seqs its
  declared gaps left uncounted; the stopping-rule monitor's visits, events and imbalance equal to
  what the counts give, and the events at which it met each rule possible for those counts; the drift
  detector's segments fitting the counts (`_check_segments`); policies naming controllable pairs; every
  robot a valid id, and one this estimator serves when it serves a list (`robots`).
- **A repeat of the untied fields.** Some fields no invariant ties to the rest: each robot's name
  and head seq, its policy versions and gap reasons, the events at which the stopping rules were
  met, the drift segments' numbers and starts, the policies. A changed one would still be a state an
  estimator could have saved, so the writer writes them twice (`untied`, under "repeat"), and a
  payload whose two copies differ is refused. A robot renamed, r3 to s3, is refused this way too when
  the estimator serves every robot ('*'), where no list says which names are real.
- **An exact restore.** The state is restored into a scratch `EstimatorCore` and taken again: it must
  be the payload's state, key for key and type for type (compared as msgpack), so that what is
  restored is exactly what was written, nothing coerced, defaulted or dropped.

Anything else is `CheckpointError`, with a reason in one line, and the agent moves the file aside
and recounts from the durable logs instead: a bad checkpoint is never used, not even in part. A
checkpoint of an earlier format (2, before the segments; 3, before the repeat) is refused the same way,
by its format number: restoring format 2's counts without their segments would put the old plant's
visits back into the evidence at segment 1's budget, while the recount gives the segments of the whole
log. A checkpoint written under another stopping configuration (ε, λ, η) is refused by the monitor's
invariants and recounted, which gives the events at which the new rules were met.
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
from collections.abc import Collection
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from estimator.service import EstimatorCore
from estimator.stopping import StoppingConfig, conservative_bound, perron_frobenius_n_stop, row_bounds
from protocol.durable import Damaged, seal, unseal, write_atomic
from protocol.errors import InputError, LmidError
from protocol.keys import is_id
from protocol.plant import Plant
from protocol.retry import Retry

CHECKPOINT_VERSION = 4  # 3: with the drift detector's segments; 4: with the repeat of the untied fields
CHECKPOINT_SHARE = 0.02  # of the time, at most, spent taking the state for checkpoints
MAX_WHOLE = 2**48  # above any count or seq (10^14), so that no sum of a robot's counts overflows int64
CHECKPOINT_RETRY_MOST_S = 10.0  # a failed checkpoint is tried again at most this late (the interval, doubling)
_TAG = b"lmidckpt"
_TRACK = {"last_seq", "head_seq", "gaps", "by_version", "monitor", "drift"}
_MONITOR = {"visits", "gaussian_met_at", "row_met_at", "imbalance", "n_events", "pf_met_at"}
# what a restore may raise on a state `check_state` missed: refused like any other bad checkpoint
_MALFORMED = (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError, InputError)


class CheckpointError(LmidError):
    """A checkpoint that cannot be used: unreadable, damaged, inconsistent, or for another plant."""


def payload_of(fingerprint: str, state: dict[str, Any]) -> bytes:
    """What `save` seals: the plant's fingerprint, the state, and the repeat of its untied fields."""
    return _packed({"plant": fingerprint, "state": state, "repeat": untied(state)})


def save(path: Path, fingerprint: str, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, seal(_TAG, CHECKPOINT_VERSION, payload_of(fingerprint, state)))


def load(
    path: Path,
    plant: Plant,
    fingerprint: str,
    config: StoppingConfig | None = None,
    robots: Collection[str] | None = None,
) -> dict[str, Any] | None:
    """The saved state, checked; None if there is no checkpoint yet; `CheckpointError` if it is bad.
    `config` is the estimator's stopping configuration; `robots` the robots it serves (None: every one)."""
    try:
        sealed = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} is unreadable: {exc.strerror or exc}") from None
    return read(sealed, f"checkpoint {path}", plant, fingerprint, config, robots)


def read(
    sealed: bytes,
    what: str,
    plant: Plant,
    fingerprint: str,
    config: StoppingConfig | None = None,
    robots: Collection[str] | None = None,
) -> dict[str, Any]:
    """The state of a sealed checkpoint's bytes (`what` names it in errors), checked as `load` says."""
    config = config or StoppingConfig()
    try:
        data = msgpack.unpackb(unseal(_TAG, CHECKPOINT_VERSION, sealed, what), strict_map_key=False)
    except Damaged as exc:
        raise CheckpointError(str(exc)) from None
    except (msgpack.UnpackException, ValueError, TypeError) as exc:  # TypeError: a map key that is a map
        raise CheckpointError(f"{what} is sealed but not readable: {_line(exc)}") from None
    if not isinstance(data, dict) or data.get("plant") != fingerprint:
        raise CheckpointError(f"{what} was written for another plant model")
    if set(data) != {"plant", "state", "repeat"}:
        raise CheckpointError(f"{what} is inconsistent: not a checkpoint's fields")
    state = data["state"]
    try:
        check_state(plant, state, config, robots)
        if _packed(untied(state)) != _packed(data["repeat"]):
            raise ValueError("its repeat of the untied fields differs from the state")
    except _MALFORMED as exc:
        raise CheckpointError(f"{what} is inconsistent: {_line(exc)}") from None
    try:
        scratch = EstimatorCore(plant, config)
        scratch.restore(state)
        again = scratch.state()
    except _MALFORMED as exc:
        raise CheckpointError(f"{what} does not restore: {_line(exc)}") from None
    if _packed(again) != _packed(state):
        raise CheckpointError(f"{what} does not restore exactly: restored, it is another state")
    return state  # type: ignore[no-any-return]


def untied(state: dict[str, Any]) -> dict[str, Any]:
    """The fields of a state that no invariant ties to the others, as the repeat keeps them (a field
    missing is left out: the invariants refuse its state anyway)."""
    robots = []
    for robot, track in state["robots"].items():
        monitor, drift = track.get("monitor", {}), track.get("drift", {})
        robots.append(
            [
                robot,
                track.get("head_seq"),
                list(track.get("by_version", ())),
                [gap[2:3] for gap in track.get("gaps", ())],
                [monitor.get(name) for name in ("gaussian_met_at", "row_met_at", "pf_met_at")],
                [drift.get(name) for name in ("segments", "starts", "pending")],
            ]
        )
    return {"robots": robots, "policies": state["policies"]}


def check_state(
    plant: Plant, state: Any, config: StoppingConfig | None = None, robots: Collection[str] | None = None
) -> None:
    """Raise ValueError (or TypeError, KeyError) unless `state` is one an estimator of `plant` and
    `config` serving `robots` (None: every robot) could have saved. Every key a restore reads is
    checked here, so that a state that passes restores without an error."""
    config = config or StoppingConfig()
    n, m = plant.delta.shape
    _fields(state, {"robots", "policies"}, "the state")
    for robot, track in _mapping(state["robots"], "robots").items():
        _robot(robot, robots)
        _fields(track, _TRACK, f"{robot}'s track")
        last, head = _whole(track["last_seq"]), _whole(track["head_seq"])
        if head < last:
            raise ValueError(f"{robot}: head_seq {head} below last_seq {last}")
        missing = 0
        for gap in _list(track["gaps"], f"{robot}'s gaps"):
            first, gap_last, reason, counted = _list(gap, f"{robot}'s gap", 4)
            if not (1 <= _whole(first) <= _whole(gap_last) <= last and 0 <= _whole(counted) <= gap_last - first + 1):
                raise ValueError(f"{robot}: gap {first}..{gap_last} does not fit")
            if not isinstance(reason, str):
                raise ValueError(f"{robot}: gap {first}..{gap_last} has no reason")
            missing += gap_last - first + 1 - counted
        total = np.zeros((n, m), dtype=np.int64)
        for version, flat in _mapping(track["by_version"], f"{robot}'s counts").items():
            _version(version, robot)
            counts = np.array([_whole(c) for c in _list(flat, f"{robot}'s counts of version {version}", n * m)])
            total += counts.reshape(n, m)
        if (total[~plant.defined] != 0).any():
            raise ValueError(f"{robot}: counts on transitions the plant does not have")
        if int(total.sum()) != last - missing:
            raise ValueError(f"{robot}: {int(total.sum())} events counted, but last_seq {last} less {missing} missing")
        _check_monitor(plant, config, robot, track["monitor"], total)
        _check_segments(plant, robot, track["drift"], total)
    allowed = plant.defined & plant.controllable[None, :]
    for robot, versions in _mapping(state["policies"], "policies").items():
        _robot(robot, robots)
        for version, pairs in _mapping(versions, f"{robot}'s policies").items():
            _version(version, robot)
            for pair in _list(pairs, f"{robot}'s policy {version}"):
                i, j = (_whole(k) for k in _list(pair, f"{robot}'s policy {version}", 2))
                if not (i < n and j < m and allowed[i, j]):
                    raise ValueError(f"{robot}: policy {version} disables ({i}, {j}), not a controllable pair")


def _check_monitor(plant: Plant, config: StoppingConfig, robot: str, monitor: Any, total: np.ndarray) -> None:
    """Raise ValueError unless the stopping-rule monitor is the one these counts give: its visits, events
    and imbalance (departures less arrivals) equal to theirs, and each rule met, if at all, at an event
    that could have met it (a row at the visit that brought it its bound, rule 2 from N_stop on)."""
    _fields(monitor, _MONITOR, f"{robot}'s stopping-rule monitor")
    n = plant.n_states
    visits = total.sum(axis=1)
    arrivals = np.bincount(plant.delta[plant.defined], weights=total[plant.defined], minlength=n).astype(np.int64)
    n_events = int(visits.sum())
    if _whole(monitor["n_events"]) != n_events or _wholes(monitor["visits"], n, robot) != visits.tolist():
        raise ValueError(f"{robot}: the stopping-rule monitor disagrees with the counts")
    imbalance = _list(monitor["imbalance"], f"{robot}'s imbalance", n)
    if any(k.__class__ is not int for k in imbalance) or imbalance != (visits - arrivals).tolist():
        raise ValueError(f"{robot}: the stopping-rule monitor's imbalance disagrees with the counts")
    for name, required in (
        ("gaussian_met_at", np.full(n, conservative_bound(config))),
        ("row_met_at", row_bounds(plant, config)),
    ):
        for row, met_at in enumerate(_wholes(monitor[name], n, robot)):
            reached = visits[row] >= required[row]
            if (met_at != 0) != reached or (reached and not required[row] <= met_at <= n_events):
                raise ValueError(f"{robot}: {name} of row {row} is {met_at}, but the row has {visits[row]} visits")
    pf_met_at = _whole(monitor["pf_met_at"])
    if pf_met_at and not perron_frobenius_n_stop(n, config) <= pf_met_at <= n_events:
        raise ValueError(f"{robot}: rule 2 met at event {pf_met_at}, before N_stop or after the last event")


def _check_segments(plant: Plant, robot: str, drift: Any, total: np.ndarray) -> None:
    """Raise ValueError unless the detector's segments fit the counts: a number from 1 per row; a start,
    within the row's counts, for each row past segment 1 and no other; pending starts only after an alarm."""
    n, m = plant.delta.shape
    _fields(drift, {"segments", "starts", "pending"}, f"{robot}'s drift segments")
    segments = _wholes(drift["segments"], n, robot)
    if min(segments, default=1) < 1:
        raise ValueError(f"{robot}: the drift segments do not fit the plant")
    starts = [_list(each, f"{robot}'s drift segment start", 2) for each in _list(drift["starts"], "starts")]
    rows = [_whole(row) for row, _ in starts]
    if rows != [row for row in range(n) if segments[row] > 1]:
        raise ValueError(f"{robot}: drift segment starts {rows[:8]} are not those of the rows past segment 1")
    for row, start in starts:
        if (np.array(_wholes(start, m, robot)) > total[row]).any():
            raise ValueError(f"{robot}: the drift segment of row {row} starts beyond its counts")
    pending = [_whole(row) for row in _list(drift["pending"], f"{robot}'s pending drift segments")]
    if len(set(pending)) != len(pending) or any(row >= n or segments[row] < 2 for row in pending):
        raise ValueError(f"{robot}: a pending drift segment that no alarm began")


def _robot(robot: Any, robots: Collection[str] | None) -> None:
    """Raise ValueError unless `robot` is a robot id, and one of `robots` if the estimator serves a list."""
    if not isinstance(robot, str) or not is_id(robot):
        raise ValueError(f"{robot!r:.40} is not a robot id")
    if robots is not None and robot not in robots:
        raise ValueError(f"robot {robot} is not one this estimator serves")


def _version(version: Any, robot: str) -> None:
    """Raise ValueError unless `version` is a policy version as `state()` writes it: a whole number, in decimal."""
    if not isinstance(version, str) or not version.isdecimal() or str(_whole(int(version))) != version:
        raise ValueError(f"{robot}: policy version {version!r:.40} is not a whole number in decimal")


def _fields(value: Any, names: set[str], what: str) -> None:
    if not isinstance(value, dict) or set(value) != names:
        raise ValueError(
            f"not {what}: fields {sorted(map(str, value))[:8] if isinstance(value, dict) else type(value).__name__}"
        )


def _mapping(value: Any, what: str) -> dict[Any, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{what} are not a map")
    return value


def _list(value: Any, what: str, size: int | None = None) -> list[Any]:
    if not isinstance(value, list) or (size is not None and len(value) != size):
        raise ValueError(f"{what} is not a list" + ("" if size is None else f" of {size}"))
    return value


def _wholes(value: Any, size: int, robot: str) -> list[int]:
    """`value`, a list of `size` whole numbers, or ValueError."""
    return [_whole(k) for k in _list(value, f"{robot}: a list", size)]


def _whole(value: Any) -> int:
    if value.__class__ is not int or not 0 <= value < MAX_WHOLE:
        raise ValueError(f"{value!r:.40} is not a whole number in [0, 2^48)")
    return value


def _packed(value: Any) -> bytes:
    """`value` as msgpack: equal bytes mean equal values of equal types (1 is not 1.0 nor True)."""
    return msgpack.packb(value, use_bin_type=True)  # type: ignore[no-any-return]


def _line(exc: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(exc).split()) or type(exc).__name__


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
