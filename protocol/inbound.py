"""The one inbound seam: a received (key, payload) becomes a typed value, or `Rejected`.

Every key an lmid agent reads, and every reply it gets, comes through `read(key, payload)`:
1. the key is parsed (`keys.route`): its target (a `Robot` or a `Fleet`) and its kind;
2. the payload is decoded against the kind's complete schema (`protocol.messages`);
3. the robot the payload names must be the key's robot (for a fleet estimate: "fleet", and the
   key's plant) — checked here, once, for every kind;
4. nested shapes are checked (matrices rectangular and of the sizes the message declares, pairs of
   names), and the value is built: frozen dataclasses, numpy arrays for matrices.
A refusal is `Rejected(reason, detail)`; agents catch it once per input. Events are the exception
on the hot path: the estimator turns event payloads into columns with `protocol.event_columns`,
which makes the same checks; `read` on an events key gives their maps, for everything else.

A shard's batch (`lmid/shard/<shard>/estimate/batch`) becomes an `EstimateBatch`, columns across its
robots; an entry with a bad robot id or seq is refused on its own (`EstimateBatch.refused`), the
rest of the batch stands; a batch whose columns do not fit together is refused whole.
`protocol.batches` encodes the same value, so what a shard builds is what a supervisor reads.
A batch (`lmid/eventgen/<gen>/...`: one process's message for all its robots) reads as a `Batch`:
each robot's one-robot payload, unread, so that one entry's fault refuses that entry alone
(`read_entry` reads it as the robot's own key would, the estimator hands an event array to the column
parser); whether the robot is that generator's is the reader's to check (`protocol.owners`).

Queryables take their parameters through `replay_query`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from protocol import keys, messages
from protocol.errors import PlantError, Reason, Rejected
from protocol.keys import Fleet, Generator, Robot, Target
from protocol.plant import Plant
from protocol.plant_io import plant_from_mapping

MAX_REPLAY_LIMIT = 100_000


@dataclass(frozen=True, slots=True)
class EventMaps:
    """Events as validated maps (schema only: the plant's meaning is checked by whoever counts them)."""

    robot: str
    events: tuple[dict[str, Any], ...]


@dataclass(frozen=True, slots=True)
class Head:
    robot: str
    seq: int
    t: float
    state: str


@dataclass(frozen=True, slots=True)
class RawReport:
    robot: str
    t: float
    state: str
    event: str
    next: str
    policy: int
    epoch: int
    rseq: int
    floor: int


@dataclass(frozen=True, slots=True)
class RawBatch:
    robot: str
    reports: tuple[RawReport, ...]


@dataclass(frozen=True, slots=True)
class RawAck:
    robot: str
    epoch: int
    rseq: int
    t: float


@dataclass(frozen=True, slots=True)
class OutboxStatus:
    robot: str
    epoch: int
    executed: int
    unacknowledged: int
    dropped: int
    t: float


@dataclass(frozen=True, slots=True)
class Gap:
    """Seqs `first`..`last` of `robot` that name no event anyone can give any more."""

    robot: str
    first: int
    last: int
    reason: str
    t: float

    @property
    def size(self) -> int:
        return self.last - self.first + 1


Pairs = tuple[tuple[str, str], ...]


@dataclass(frozen=True, slots=True)
class Policy:
    robot: str
    version: int
    t: float
    disabled: Pairs
    based_on: int


@dataclass(frozen=True, slots=True)
class PolicyAck:
    robot: str
    version: int
    t: float
    disabled: Pairs


@dataclass(frozen=True, slots=True)
class PiTildeEstimate:
    target: Target
    plant: str
    seq: int
    t: float
    theta: np.ndarray
    states: tuple[str, ...]
    events: tuple[str, ...]
    pi_tilde: np.ndarray
    counts: np.ndarray
    n_events: int
    concentration: np.ndarray
    mode: str
    groups: tuple[tuple[Pairs, np.ndarray], ...] = ()  # the counts by the disabled set they were seen under
    evidence: np.ndarray | None = None  # a robot's: each row's uncensored counts since its last drift alarm
    segments: np.ndarray | None = None  # a robot's: each row's segment number, from 1


@dataclass(frozen=True, slots=True)
class MuEstimate:
    target: Target
    plant: str
    seq: int
    t: float
    states: tuple[str, ...]
    mu: np.ndarray
    mu_supervised: np.ndarray
    policy: int
    n_events: int


@dataclass(frozen=True, slots=True)
class StatusEstimate:
    target: Target
    plant: str
    seq: int
    t: float
    n_events: int
    gaussian: dict[str, Any]
    perron_frobenius: dict[str, Any]
    prior_rows: tuple[str, ...]
    intervals: dict[str, Any]
    gaps: dict[str, Any]
    behind_s: float = 0.0  # how long the robot has been behind its head (0: in step)
    dropped_heads: int = 0  # heads dropped as not borne out by the log
    checkpoint_failing_s: float = 0.0  # for how long the estimator's checkpoints have failed (0: written)
    checkpoint_error: str = ""  # why they fail


Estimate = PiTildeEstimate | MuEstimate | StatusEstimate


@dataclass(frozen=True, slots=True)
class Diagnostic:
    robot: str
    agent: str
    t: float
    counts: dict[str, int]
    reason: str
    detail: str


@dataclass(frozen=True, slots=True)
class PlantReply:
    robot: str
    plant: Plant


@dataclass(frozen=True, slots=True)
class SensorReading:
    robot: str
    name: str
    reading: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Batch:
    """One process's message for many robots, on a generator's key of `kind` ("events", "raw",
    "raw/ack"): each robot's payload as its one-robot key would carry it, and the entries refused
    already (an id that is no robot's, a value that is not bytes), each with its robot's name."""

    gen: str
    kind: str
    t: float
    entries: tuple[tuple[str, bytes], ...]
    refused: tuple[tuple[str, Rejected], ...] = ()


@dataclass(frozen=True, slots=True)
class ReplayQuery:
    after: int
    limit: int


@dataclass(frozen=True)
class EstimateBatch:
    """One tick of an estimator shard, as columns across the robots it carries.

    Per robot with news (R of them, `robots`): `seq`, `n_events`, `policy` (R) and μ (R×n). For K of
    them, the robots at indices `decide`: what the supervisor's rule reads, K×n×m (`pi_tilde`,
    `counts`, `evidence`) and K×n (`segments`, `concentration`). On the wire those matrices travel
    on `cells` only, the (state, event) index pairs (C×2) where they may be nonzero: the plant's
    transitions. `refused` lists the entries refused one by one on decoding, by robot."""

    shard: str
    plant: str
    t: float
    states: tuple[str, ...]
    events: tuple[str, ...]
    theta: np.ndarray
    mode: str
    cells: np.ndarray
    robots: tuple[str, ...]
    seq: np.ndarray
    n_events: np.ndarray
    policy: np.ndarray
    mu: np.ndarray
    mu_supervised: np.ndarray
    decide: np.ndarray
    pi_tilde: np.ndarray
    counts: np.ndarray
    evidence: np.ndarray
    segments: np.ndarray
    concentration: np.ndarray
    refused: tuple[tuple[str, Rejected], ...] = ()

    def mu_estimates(self) -> list[MuEstimate]:
        """Each robot's μ, as its own `estimate/mu` message would read."""
        head = (self.plant,)
        return [
            MuEstimate(Robot(r), *head, int(self.seq[k]), self.t, self.states, self.mu[k], self.mu_supervised[k],
                       int(self.policy[k]), int(self.n_events[k]))
            for k, r in enumerate(self.robots)
        ]  # fmt: skip

    def decisions(self) -> list[PiTildeEstimate]:
        """The entries that carry the rule's input, as the `PiTildeEstimate` the supervisor decides from
        (without `groups`, which only the pool reads, from the robot's own `estimate/pi_tilde`)."""
        return [
            PiTildeEstimate(
                Robot(self.robots[k]), self.plant, int(self.seq[k]), self.t, self.theta, self.states, self.events,
                self.pi_tilde[j], self.counts[j], int(self.n_events[k]), self.concentration[j], self.mode,
                evidence=self.evidence[j], segments=self.segments[j],
            )
            for j, k in enumerate(self.decide.tolist())
        ]  # fmt: skip


Inbound = (
    EventMaps
    | Head
    | RawBatch
    | RawAck
    | Gap
    | Policy
    | PolicyAck
    | Estimate
    | Diagnostic
    | PlantReply
    | SensorReading
    | EstimateBatch
    | Batch
)


def read(key: str, payload: bytes) -> Inbound:
    """The typed value of a payload received on `key`; `Rejected` if anything about it is wrong."""
    route = keys.route(key)
    kind = route.kind
    if isinstance(route.target, keys.Shard):
        return estimate_batch(route.target.name, payload)
    if isinstance(route.target, Generator):
        return batch(route.target.id, kind, payload)
    if kind.startswith("estimate/"):
        return _estimate(route.target, kind.removeprefix("estimate/"), payload)
    robot = route.robot
    if kind == "events/log":
        return log_item(robot, payload)
    reader = _READERS.get(kind)
    if reader is not None:
        return reader(robot, payload)
    if kind.startswith("sensors/"):
        name = kind.removeprefix("sensors/")
        reading = messages.decode_sensor(name, payload)
        _same_robot(robot, reading["robot"], name)
        return SensorReading(robot, name, reading)
    if kind.startswith("diagnostics/"):
        return _diagnostic(robot, kind.removeprefix("diagnostics/"), payload)
    raise Rejected(Reason.BAD_KEY, f"lmid agents read nothing on {key[:200]!r}")


def log_item(robot: str, payload: bytes) -> EventMaps | Gap | PolicyAck:
    """A reply of the event log: events (an array, or one event map), a declared gap, or a policy
    record (the disabled pairs of a version the robot acknowledged)."""
    data = messages.unpack(payload)
    if isinstance(data, dict) and "first" in data:
        return _gap(robot, data)
    if isinstance(data, dict) and "version" in data:
        return _policy_ack(robot, data)
    return _event_maps(robot, data)


_BATCH_SCHEMAS = {"events": "event_batch", "raw": "raw_batch", "raw/ack": "ack_batch"}


def batch(gen: str, kind: str, payload: bytes) -> Batch:
    """A batch of generator `gen` of `kind`; the whole is `Rejected` only for a fault of the whole (not
    msgpack, its schema, another generator's name, more than MAX_BATCH_ROBOTS robots)."""
    m = messages.decode(_BATCH_SCHEMAS[kind], payload)
    if m["gen"] != gen:
        raise Rejected(Reason.WRONG_GENERATOR, f"a batch of {m['gen'][:64]!r} on a key of {gen!r}")
    robots = m["robots"]
    if len(robots) > messages.MAX_BATCH_ROBOTS:
        raise Rejected(Reason.OVERSIZED, f"{len(robots)} robots in one batch")
    entries, refused = [], []
    for robot, value in robots.items():
        name = robot if isinstance(robot, str) else repr(robot)
        if not (isinstance(robot, str) and keys.is_id(robot)):
            refused.append((name, Rejected(Reason.BAD_KEY, f"{name[:64]!r} in a batch is not a robot id")))
        elif not isinstance(value, bytes):
            refused.append((name, Rejected(Reason.BAD_FIELD, f"the batch entry of {name!r} is not bytes")))
        else:
            entries.append((robot, value))
    return Batch(gen, kind, float(m["t"]), tuple(entries), tuple(refused))


def per_robot(key: str, payload: bytes) -> list[tuple[str, bytes]]:
    """What a sample says robot by robot: a generator's batch as the (key, payload) of each robot's own
    key that its entries stand for (`lmid/<robot>/events`, `raw`, `raw/ack`), any other sample as it
    is. `Rejected` for a batch that is refused whole; entries refused alone are left out."""
    route = keys.route(key)
    if not isinstance(route.target, Generator):
        return [(key, payload)]
    split = batch(route.target.id, route.kind, payload)
    return [(keys.robot_key(robot, *route.kind.split("/")), entry) for robot, entry in split.entries]


def read_entry(kind: str, robot: str, payload: bytes) -> EventMaps | RawBatch | RawAck:
    """One robot's entry of a batch of `kind`, read as the robot's own key of that kind is read."""
    return _READERS[kind](robot, payload)  # type: ignore[return-value]


def is_array(payload: bytes) -> bool:
    """Whether a payload is a msgpack array: how the event log sends events, apart from its gap and
    policy records (maps), so the estimator hands arrays to the event parser whole."""
    return bool(payload) and ((payload[0] & 0xF0) == 0x90 or payload[0] in (0xDC, 0xDD))


def replay_query(parameters: dict[str, str]) -> ReplayQuery:
    """`after=SEQ;limit=N` of a replay query: whole numbers, after ≥ 0, 1 ≤ limit (capped)."""
    unknown = sorted(set(parameters) - {"after", "limit"})
    if unknown:
        raise Rejected(Reason.BAD_QUERY, f"unknown replay parameters {unknown!r:.100} (use after=SEQ;limit=N)")
    values = {}
    for name, default in (("after", "0"), ("limit", str(MAX_REPLAY_LIMIT))):
        text = parameters.get(name, default)
        if not (text.isascii() and text.isdigit() and len(text) <= 18):
            raise Rejected(Reason.BAD_QUERY, f"replay parameter {name}={text[:40]!r} is not a whole number >= 0")
        values[name] = int(text)
    if values["limit"] < 1:
        raise Rejected(Reason.BAD_QUERY, "replay limit must be at least 1")
    return ReplayQuery(values["after"], min(values["limit"], MAX_REPLAY_LIMIT))


# -- the kinds --------------------------------------------------------------------------------------


def _same_robot(robot: str, named: str, kind: str) -> None:
    if named != robot:
        raise Rejected(Reason.WRONG_ROBOT, f"{kind} of {named[:64]!r} on a key of {robot!r}")


def _events(robot: str, payload: bytes) -> EventMaps:
    return _event_maps(robot, messages.unpack(payload))


def _event_maps(robot: str, data: Any) -> EventMaps:
    items = data if isinstance(data, list) else [data]
    if len(items) > messages.MAX_EVENTS_PER_MESSAGE:
        raise Rejected(Reason.OVERSIZED, f"{len(items)} events in one payload")
    for item in items:
        messages.check("event", item)
        _same_robot(robot, item["robot"], "event")
    return EventMaps(robot, tuple(items))


def _head(robot: str, payload: bytes) -> Head:
    m = messages.decode("head", payload)
    _same_robot(robot, m["robot"], "head")
    if m["seq"] < 0:
        raise Rejected(Reason.BAD_FIELD, f"head seq {m['seq']} < 0")
    return Head(robot, m["seq"], float(m["t"]), m["state"])


def _raw(robot: str, payload: bytes) -> RawBatch:
    data = messages.unpack(payload)
    items = data if isinstance(data, list) else [data]
    if len(items) > messages.MAX_EVENTS_PER_MESSAGE:
        raise Rejected(Reason.OVERSIZED, f"{len(items)} raw reports in one payload")
    reports = []
    for m in items:
        messages.check("raw", m)
        _same_robot(robot, m["robot"], "raw report")
        if m["epoch"] < 0 or m["rseq"] < 1 or not 1 <= m["floor"] <= m["rseq"] or m["policy"] < 0:
            raise Rejected(Reason.BAD_FIELD, f"raw report epoch/rseq/floor/policy out of range: {m['rseq']}")
        reports.append(
            RawReport(
                robot, float(m["t"]), m["state"], m["event"], m["next"], m["policy"], m["epoch"], m["rseq"], m["floor"]
            )
        )
    return RawBatch(robot, tuple(reports))


def _raw_ack(robot: str, payload: bytes) -> RawAck:
    m = messages.decode("raw_ack", payload)
    _same_robot(robot, m["robot"], "raw ack")
    if m["epoch"] < 0 or m["rseq"] < 0:
        raise Rejected(Reason.BAD_FIELD, "raw ack epoch/rseq < 0")
    return RawAck(robot, m["epoch"], m["rseq"], float(m["t"]))


def _outbox(robot: str, payload: bytes) -> OutboxStatus:
    m = messages.decode("outbox", payload)
    _same_robot(robot, m["robot"], "outbox")
    if min(m["epoch"], m["executed"], m["unacknowledged"], m["dropped"]) < 0:
        raise Rejected(Reason.BAD_FIELD, "outbox counts < 0")
    return OutboxStatus(robot, m["epoch"], m["executed"], m["unacknowledged"], m["dropped"], float(m["t"]))


def _gap(robot: str, data: Any) -> Gap:
    messages.check("gap", data)
    _same_robot(robot, data["robot"], "gap")
    if not 1 <= data["first"] <= data["last"]:
        raise Rejected(Reason.BAD_FIELD, f"gap {data['first']}..{data['last']} is not a range of seqs >= 1")
    return Gap(robot, data["first"], data["last"], data["reason"][:100], float(data["t"]))


def _pairs(value: list[Any], kind: str) -> Pairs:
    pairs = []
    for pair in value:
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(x, str) for x in pair)):
            raise Rejected(Reason.BAD_FIELD, f"{kind}.disabled holds {pair!r:.60}, not a [state, event] pair")
        pairs.append((pair[0], pair[1]))
    return tuple(pairs)


def _policy(robot: str, payload: bytes) -> Policy:
    m = messages.decode("policy", payload)
    _same_robot(robot, m["robot"], "policy")
    if m["version"] < 1:
        raise Rejected(Reason.BAD_FIELD, f"policy version {m['version']} < 1")
    return Policy(robot, m["version"], float(m["t"]), _pairs(m["disabled"], "policy"), m["based_on"])


def _policy_ack(robot: str, data: Any) -> PolicyAck:
    messages.check("policy_active", data)
    _same_robot(robot, data["robot"], "policy ack")
    if data["version"] < 0:
        raise Rejected(Reason.BAD_FIELD, f"policy ack version {data['version']} < 0")
    return PolicyAck(robot, data["version"], float(data["t"]), _pairs(data["disabled"], "policy_active"))


def _policy_active(robot: str, payload: bytes) -> PolicyAck:
    return _policy_ack(robot, messages.unpack(payload))


def _plant(robot: str, payload: bytes) -> PlantReply:
    m = messages.decode("plant", payload)
    _same_robot(robot, m["robot"], "plant")
    try:
        return PlantReply(robot, plant_from_mapping(m["plant"], source=f"the plant of {robot}"))
    except PlantError as exc:
        raise Rejected(Reason.BAD_PLANT, str(exc)[:300]) from None


def _diagnostic(robot: str, agent: str, payload: bytes) -> Diagnostic:
    m = messages.decode("diagnostics", payload)
    _same_robot(robot, m["robot"], "diagnostics")
    if m["agent"] != agent:
        raise Rejected(Reason.WRONG_ROBOT, f"diagnostics of agent {m['agent'][:40]!r} on the key of {agent!r}")
    counts = m["counts"]
    if not all(isinstance(k, str) and v.__class__ is int and v >= 0 for k, v in counts.items()):
        raise Rejected(Reason.BAD_FIELD, "diagnostics counts must map reasons to whole numbers")
    return Diagnostic(robot, agent, float(m["t"]), dict(counts), m["reason"], m["detail"])


_READERS = {
    "events": _events,
    "events/head": _head,
    "raw": _raw,
    "raw/ack": _raw_ack,
    "raw/outbox": _outbox,
    "policy": _policy,
    "policy/active": _policy_active,
    "plant": _plant,
}


# -- estimates ---------------------------------------------------------------------------------------


def _names(value: list[Any], what: str) -> tuple[str, ...]:
    if not all(isinstance(x, str) for x in value):
        raise Rejected(Reason.BAD_FIELD, f"{what} must be names")
    return tuple(value)


def _vector(value: list[Any], size: int, what: str, dtype: type = float) -> np.ndarray:
    return _array(value, (size,), what, dtype)


def _matrix(value: list[Any], shape: tuple[int, int], what: str, dtype: type = float) -> np.ndarray:
    return _array(value, shape, what, dtype)


def _array(value: list[Any], shape: tuple[int, ...], what: str, dtype: type) -> np.ndarray:
    """`value` (nested lists of numbers: no strings, booleans or nil) as a finite float array of `shape`,
    or (dtype int) an int64 array of whole numbers in [0, 2^62], read exactly (not through a float)."""
    try:
        raw = np.array(value)
    except (TypeError, ValueError, OverflowError):  # ragged, or nested in a way no array is
        raise Rejected(Reason.BAD_FIELD, f"{what} is not numeric") from None
    if raw.size == 0 and 0 in shape:
        raw = raw.astype(float).reshape(shape)  # none of something: `[]` stands for any empty shape
    if raw.size and raw.dtype.kind not in "iuf":  # strings, booleans, nil, ints past 64 bits
        raise Rejected(Reason.BAD_FIELD, f"{what} is not numeric")
    if raw.shape != shape:
        raise Rejected(Reason.BAD_FIELD, f"{what} has shape {raw.shape}, expected {shape}")
    if dtype is int:
        whole = raw.dtype.kind in "iu" or bool(np.isfinite(raw).all() and (raw == np.round(raw)).all())
        if not whole or (raw < 0).any() or (raw > 2**62).any():
            raise Rejected(Reason.BAD_FIELD, f"{what} must hold whole numbers >= 0")
        return raw.astype(np.int64)
    array = raw.astype(float)
    if not np.isfinite(array).all():
        raise Rejected(Reason.NAN, f"{what} holds NaN or infinity")
    return array


def _estimate(target: Target, what: str, payload: bytes) -> Estimate:
    m = messages.decode(what, payload)
    if m["robot"] != target.label or (isinstance(target, Fleet) and m["plant"] != target.plant):
        raise Rejected(Reason.WRONG_ROBOT, f"estimate of {m['robot'][:64]!r}/{m['plant'][:64]!r} on a key of {target}")
    if m["seq"] < 1 or m.get("n_events", 0) < 0:
        raise Rejected(Reason.BAD_FIELD, "estimate seq < 1 or n_events < 0")
    head = (target, m["plant"], m["seq"], float(m["t"]))
    if what == "mu":
        states = _names(m["states"], "mu.states")
        n = len(states)
        return MuEstimate(
            *head, states, _vector(m["mu"], n, "mu.mu"), _vector(m["mu_supervised"], n, "mu.mu_supervised"),
            m["policy"], m["n_events"],
        )  # fmt: skip
    if what == "status":
        behind_s, dropped = m.get("behind_s", 0.0), m.get("dropped_heads", 0)
        failing_s = m.get("checkpoint_failing_s", 0.0)
        if behind_s < 0 or dropped < 0 or failing_s < 0:
            raise Rejected(Reason.BAD_FIELD, "status behind_s, dropped_heads or checkpoint_failing_s < 0")
        return StatusEstimate(
            *head, m["n_events"], m["gaussian"], m["perron_frobenius"], _names(m["prior_rows"], "status.prior_rows"),
            m["intervals"], m["gaps"], float(behind_s), dropped, float(failing_s),
            m.get("checkpoint_error", "")[:500],
        )  # fmt: skip
    states, events = _names(m["states"], "pi_tilde.states"), _names(m["events"], "pi_tilde.events")
    shape = (len(states), len(events))
    return PiTildeEstimate(
        *head,
        theta=_vector(m["theta"], shape[0], "pi_tilde.theta"),
        states=states,
        events=events,
        pi_tilde=_matrix(m["pi_tilde"], shape, "pi_tilde.pi_tilde"),
        counts=_matrix(m["counts"], shape, "pi_tilde.counts", int),
        n_events=m["n_events"],
        concentration=_vector(m["concentration"], shape[0], "pi_tilde.concentration"),
        mode=m["mode"],
        groups=_groups(m.get("groups", []), shape),
        evidence=_matrix(m["evidence"], shape, "pi_tilde.evidence", int) if "evidence" in m else None,
        segments=_vector(m["segments"], shape[0], "pi_tilde.segments", int) if "segments" in m else None,
    )


def _groups(value: list[Any], shape: tuple[int, int]) -> tuple[tuple[Pairs, np.ndarray], ...]:
    groups = []
    for group in value:
        if not (isinstance(group, list) and len(group) == 2 and isinstance(group[0], list)):
            raise Rejected(Reason.BAD_FIELD, "pi_tilde.groups holds something other than [pairs, counts]")
        groups.append((_pairs(group[0], "pi_tilde.groups"), _matrix(group[1], shape, "pi_tilde.groups", int)))
    return tuple(groups)


def estimate_batch(shard: str, payload: bytes) -> EstimateBatch:
    """A shard's batch received on its key. The columns must fit together (else the whole batch is
    `Rejected`); an entry whose robot id is not one, repeats, or whose seq is below 1 is left out and
    listed in `refused`, with the entries of the rule's input that point at it."""
    m = messages.decode("estimate_batch", payload)
    if m["shard"] != shard:
        raise Rejected(Reason.WRONG_ROBOT, f"batch of shard {m['shard'][:64]!r} on the key of {shard!r}")
    robots = m["robots"]
    if len(robots) > messages.MAX_BATCH_ROBOTS:
        raise Rejected(Reason.OVERSIZED, f"{len(robots)} robots in one batch > {messages.MAX_BATCH_ROBOTS}")
    states, events = _names(m["states"], "estimate_batch.states"), _names(m["events"], "estimate_batch.events")
    n, size, decide = len(states), len(robots), m["decide"]
    cells = _array(m["cells"], (len(m["cells"]), 2), "estimate_batch.cells", int)
    if len(cells) and ((cells[:, 0] >= n).any() or (cells[:, 1] >= len(events)).any()):
        raise Rejected(Reason.BAD_FIELD, "estimate_batch.cells names a state or event the batch lacks")
    if len({(i, j) for i, j in cells.tolist()}) != len(cells):
        raise Rejected(Reason.BAD_FIELD, "estimate_batch.cells repeats an element")
    index = _column(decide, None, "estimate_batch.decide", int)
    if (index >= size).any() or len(set(index.tolist())) != len(index):
        raise Rejected(Reason.BAD_FIELD, "estimate_batch.decide must name distinct robots of the batch")
    columns = {name: _column(m[name], (size,), f"estimate_batch.{name}", int) for name in ("seq", "n_events", "policy")}
    per_robot = {name: _column(m[name], (size, n), f"estimate_batch.{name}", float) for name in ("mu", "mu_supervised")}
    k, c = len(index), len(cells)
    on_cells = {
        "pi_tilde": _column(m["pi_tilde"], (k, c), "estimate_batch.pi_tilde", float),
        "counts": _column(m["counts"], (k, c), "estimate_batch.counts", int),
        "evidence": _column(m["evidence"], (k, c), "estimate_batch.evidence", int),
    }
    dense = {name: _dense(values, (n, len(events)), cells) for name, values in on_cells.items()}
    batch = EstimateBatch(
        shard, m["plant"], float(m["t"]), states, events, _vector(m["theta"], n, "estimate_batch.theta"), m["mode"],
        cells, tuple(robots), columns["seq"], columns["n_events"], columns["policy"], per_robot["mu"],
        per_robot["mu_supervised"], index, dense["pi_tilde"], dense["counts"], dense["evidence"],
        _column(m["segments"], (k, n), "estimate_batch.segments", int),
        _column(m["concentration"], (k, n), "estimate_batch.concentration", float),
    )  # fmt: skip
    return _without_bad_entries(batch)


def _column(value: bytes | list[Any], shape: tuple[int, ...] | None, what: str, dtype: type) -> np.ndarray:
    """A batch's numeric column of `shape` (None: a vector of any length): packed little-endian int64 or
    float64 bytes, or (an earlier shard's) a list, read by `_array`. Floats must be finite; ints whole
    numbers >= 0, as `_array` asks."""
    if not isinstance(value, bytes):
        return _array(value, shape if shape is not None else (len(value),), what, dtype)
    width = 8
    if len(value) % width or (shape is not None and len(value) != width * int(np.prod(shape))):
        raise Rejected(Reason.BAD_FIELD, f"{what} has {len(value)} bytes, expected {shape} of {width}")
    array = np.frombuffer(value, dtype="<f8" if dtype is float else "<i8")
    array = array.reshape(shape if shape is not None else (len(array),)).astype(array.dtype.newbyteorder("="))
    if dtype is float and not np.isfinite(array).all():
        raise Rejected(Reason.NAN, f"{what} holds NaN or infinity")
    if dtype is int and ((array < 0).any() or (array > 2**62).any()):
        raise Rejected(Reason.BAD_FIELD, f"{what} must hold whole numbers >= 0")
    return array


def _is_robot_id(robot: object) -> bool:
    try:
        keys.check_id(robot)  # type: ignore[arg-type]
    except keys.KeyExprError:
        return False
    return True


def _dense(values: np.ndarray, shape: tuple[int, int], cells: np.ndarray) -> np.ndarray:
    """K×C values on `cells` → K×n×m, zero elsewhere."""
    dense = np.zeros((len(values), *shape), dtype=values.dtype)
    dense[:, cells[:, 0], cells[:, 1]] = values
    return dense


def _without_bad_entries(batch: EstimateBatch) -> EstimateBatch:
    """The batch without its entries whose robot id is not one, repeats an earlier one, or whose seq < 1."""
    refused: list[tuple[str, Rejected]] = []
    seen: set[str] = set()
    keep = np.ones(len(batch.robots), dtype=bool)
    for k, robot in enumerate(batch.robots):
        if not _is_robot_id(robot):
            refused.append((str(robot)[:64], Rejected(Reason.BAD_FIELD, f"batch entry {k}: not a robot id")))
        elif robot in seen:
            refused.append((robot, Rejected(Reason.BAD_FIELD, f"robot {robot!r} twice in one batch")))
        elif batch.seq[k] < 1:
            refused.append((robot, Rejected(Reason.BAD_FIELD, f"batch entry of {robot!r}: seq < 1")))
        else:
            seen.add(robot)
            continue
        keep[k] = False
    if keep.all():
        return batch
    kept = keep[batch.decide]
    renumber = np.cumsum(keep) - 1
    return replace(
        batch,
        robots=tuple(r for r, ok in zip(batch.robots, keep.tolist(), strict=True) if ok),
        **{name: getattr(batch, name)[keep] for name in ("seq", "n_events", "policy", "mu", "mu_supervised")},
        decide=renumber[batch.decide[kept]],
        **{
            name: getattr(batch, name)[kept] for name in ("pi_tilde", "counts", "evidence", "segments", "concentration")
        },
        refused=tuple(refused),
    )


def target_of(key: str) -> Target:
    """The target of an estimate key (`Rejected` for any other key)."""
    route = keys.route(key)
    if not route.kind.startswith("estimate/") or isinstance(route.target, keys.Shard | Generator):
        raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} is not an estimate key")
    return route.target


__all__ = ["Fleet", "Robot", "Target"]
