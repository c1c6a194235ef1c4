"""Versioned msgpack messages: one complete schema per kind, checked on every encode and decode.

Every payload is a msgpack map carrying "v", the schema version. A schema lists every field any
lmid code reads, required or optional, with its types; a field that is not in the schema is
ignored (newer senders may add fields). `decode` refuses a payload with `Rejected`, whose reason
is one of:
- "oversized": more than `MAX_PAYLOAD_BYTES`;
- "not_msgpack": not decodable;
- "not_a_map", "version": wrong shape or schema version;
- "missing_field", "bad_field": a required field absent, or a field of the wrong type;
- "nan": a NaN or infinity anywhere in a number field.
This is the wire layer. `protocol.inbound` builds on it: typed values, the key's robot checked
against the payload's, nested shapes (matrices, pairs) checked. Meaning (an unknown state, a seq
that goes back) is checked by the cores that own it.

Version 2 (this one) added to version 1: `raw` reports carry `epoch`, `rseq` and `floor` (the
robot's outbox); the generator's receipt `raw_ack`; declared `gap`s of seqs; estimates name their
`plant`; `policy_active` carries the disabled pairs it acknowledges; `status` carries `gaps`.
Extended within version 2 by a kind on a key of its own, so that no reader of version 2 loses
anything: `estimate_batch`, one message per tick of an estimator shard (`protocol.batches`). Optional fields
added within version 2 (absent from an older sender, ignored by an older reader): `status` carries
`unidentified`, `behind_s`, `dropped_heads`, and `checkpoint_failing_s` / `checkpoint_error` (the
estimator's checkpoints failing, for how long and why; 0 and "" while they are written).

Batches (also version 2, on keys of their own, `protocol.keys.generator_key`): one message per tick
for all the robots of one process, `{v, gen, t, robots: {robot: payload}}`, where each robot's
payload is the bytes its one-robot message would carry (an `event` array, a `raw` array, a
`raw_ack` map), so the estimator hands its robot's event array to the column parser as it is and
an entry with a fault is refused alone. An agent that reads batches still reads one-robot messages:
a fleet of old and new agents works.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import msgpack

from protocol.errors import Reason, Rejected

SCHEMA_VERSION = 2
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
MAX_EVENTS_PER_MESSAGE = 100_000
MAX_BATCH_ROBOTS = 10_000  # robots in one batch, a shard's or a process's (what an estimator counts at most)
BATCH_BUDGET_BYTES = 1024 * 1024  # a batch past this is split in several messages (a backlog resent)
BATCH_KINDS = ("event_batch", "raw_batch", "ack_batch")

_NUM = (int, float)
_INT = (int,)
_STR = (str,)
_LIST = (list,)
_MAP = (dict,)
_COLUMN = (bytes, list)  # a batch's numeric column: packed little-endian (as `protocol.batches` sends it) or a list


@dataclass(frozen=True, slots=True)
class Field:
    types: tuple[type, ...]
    optional: bool = False
    numbers: bool = True  # whether a list or map holds numbers, each checked finite (a batch's map holds bytes)


def _fields(**spec: tuple[type, ...] | Field) -> dict[str, Field]:
    return {name: s if isinstance(s, Field) else Field(s) for name, s in spec.items()}


_ESTIMATE_HEAD = {"robot": _STR, "plant": _STR, "seq": _INT, "t": _NUM}

SCHEMAS: dict[str, dict[str, Field]] = {
    "event": _fields(robot=_STR, seq=_INT, t=_NUM, state=_STR, event=_STR, next=_STR, policy=_INT),
    # epoch: the robot process's start counter; rseq: the report's number in that epoch (from 1);
    # floor: the oldest rseq the robot's outbox still holds, so reports below it are known lost
    "raw": _fields(
        robot=_STR, t=_NUM, state=_STR, event=_STR, next=_STR, policy=_INT, epoch=_INT, rseq=_INT, floor=_INT
    ),
    "raw_ack": _fields(robot=_STR, epoch=_INT, rseq=_INT, t=_NUM),
    # the robot's outbox: reports executed in this epoch, not yet acknowledged, dropped for lack of room
    "outbox": _fields(robot=_STR, epoch=_INT, executed=_INT, unacknowledged=_INT, dropped=_INT, t=_NUM),
    "head": _fields(robot=_STR, seq=_INT, t=_NUM, state=_STR),  # state: the DFSA state after seq
    # seqs first..last that name no event the log can give: lost before they were logged
    "gap": _fields(robot=_STR, first=_INT, last=_INT, reason=_STR, t=_NUM),
    "pi_tilde": _fields(
        **_ESTIMATE_HEAD,
        theta=_LIST,
        states=_LIST,
        events=_LIST,
        pi_tilde=_LIST,
        counts=_LIST,
        n_events=_INT,
        concentration=_LIST,
        mode=_STR,
        groups=Field(_LIST, optional=True),  # [[disabled pairs, counts n×m], ...]: the counts by censoring
        # a robot's estimate: each row's uncensored counts since its last drift alarm (n×m), and the
        # number of the segment each row is in (n); what the anytime-valid supervisor rests on
        evidence=Field(_LIST, optional=True),
        segments=Field(_LIST, optional=True),
    ),
    "mu": _fields(**_ESTIMATE_HEAD, states=_LIST, mu=_LIST, mu_supervised=_LIST, policy=_INT, n_events=_INT),
    # one tick of an estimator shard (`protocol.batches`), as columns: per robot with news (R of them),
    # its seq, n_events, policy and μ (R×n); for K of them (`decide`, their indices) what the supervisor's
    # rule reads, on the matrix elements `cells` ([state, event] index pairs; every other element is 0)
    "estimate_batch": _fields(
        shard=_STR,
        plant=_STR,
        t=_NUM,
        states=_LIST,
        events=_LIST,
        theta=_LIST,
        mode=_STR,
        cells=_LIST,
        robots=_LIST,
        seq=_COLUMN,
        n_events=_COLUMN,
        policy=_COLUMN,
        mu=_COLUMN,
        mu_supervised=_COLUMN,
        decide=_COLUMN,
        pi_tilde=_COLUMN,
        counts=_COLUMN,
        evidence=_COLUMN,
        segments=_COLUMN,
        concentration=_COLUMN,
    ),
    "status": _fields(
        **_ESTIMATE_HEAD,
        n_events=_INT,
        gaussian=_MAP,
        perron_frobenius=_MAP,
        prior_rows=_LIST,
        intervals=_MAP,
        gaps=_MAP,
        unidentified=Field(_LIST, optional=True),  # [[state, event, reason], ...] the data leave open
        behind_s=Field(_NUM, optional=True),  # how long the robot has been behind its head (0: in step)
        dropped_heads=Field(_INT, optional=True),  # heads dropped as not borne out by the log (forged, lost)
        # the estimator's checkpoints: for how long they have failed to be written (0: written), and why
        checkpoint_failing_s=Field(_NUM, optional=True),
        checkpoint_error=Field(_STR, optional=True),
    ),
    "policy": _fields(
        robot=_STR,
        version=_INT,
        t=_NUM,
        disabled=_LIST,
        based_on=_INT,
        rule=Field(_STR, optional=True),  # "anytime" or "point_estimate"
        confidence=Field(_NUM, optional=True),  # the whole run's, under the anytime rule
        unidentified=Field(_STR, optional=True),  # how elements the data leave open were taken
        exploring=Field(_LIST, optional=True),  # disabled pairs a probe enables for now
    ),
    "policy_active": _fields(robot=_STR, version=_INT, t=_NUM, disabled=_LIST),
    "diagnostics": _fields(robot=_STR, agent=_STR, t=_NUM, counts=_MAP, reason=_STR, detail=_STR),
    "plant": _fields(robot=_STR, plant=_MAP),
    # the physics robot's sensors, on lmid/<robot>/sensors/<name>; t is simulated time in seconds
    "odometry": _fields(robot=_STR, t=_NUM, x_m=_NUM, y_m=_NUM, heading_rad=_NUM, v_mm_s=_NUM, omega_deg_s=_NUM),
    "sonar": _fields(robot=_STR, t=_NUM, angles_rad=_LIST, ranges_m=_LIST),
    "laser": _fields(
        robot=_STR,
        t=_NUM,
        angle_min_rad=_NUM,
        angle_max_rad=_NUM,
        angle_increment_rad=_NUM,
        range_min_m=_NUM,
        range_max_m=_NUM,
        ranges_m=_LIST,
    ),
    "camera": _fields(robot=_STR, t=_NUM, lighting=_NUM, detections=_LIST),
    "gripper": _fields(robot=_STR, t=_NUM, holding=_STR, result=_STR, results=_INT),
    # one process's robots at once: gen, the generator process the batch concerns; robots maps each robot
    # to the bytes of its one-robot message (event_batch: an event array, raw_batch: a raw array,
    # ack_batch: a raw_ack map)
    **{kind: _fields(gen=_STR, t=_NUM, robots=Field(_MAP, numbers=False)) for kind in BATCH_KINDS},
}
SENSORS = ("odometry", "sonar", "laser", "camera", "gripper")
DETECTION = {"kind": _STR, "bearing_rad": _NUM, "range_m": _NUM}


def encode(kind: str, fields: dict[str, Any]) -> bytes:
    """A message of `kind` as msgpack, with "v" set; the fields are checked as on decode."""
    message = {"v": SCHEMA_VERSION, **fields}
    check(kind, message)
    return msgpack.packb(message, use_bin_type=True)


def encode_many(kind: str, items: list[dict[str, Any]]) -> bytes:
    """One message as a map, several as an array of maps (events and raw reports travel so)."""
    messages = [{"v": SCHEMA_VERSION, **e} for e in items]
    for m in messages:
        check(kind, m)
    return msgpack.packb(messages[0] if len(messages) == 1 else messages, use_bin_type=True)


def encode_array(kind: str, items: list[dict[str, Any]]) -> bytes:
    """Messages as an array, even one alone (the event log's replies tell events from records so)."""
    messages = [{"v": SCHEMA_VERSION, **e} for e in items]
    for m in messages:
        check(kind, m)
    return msgpack.packb(messages, use_bin_type=True)


def encode_batches(kind: str, gen: str, t: float, entries: dict[str, bytes]) -> list[bytes]:
    """The entries (robot → its one-robot payload) as batch messages: one, unless together they pass
    BATCH_BUDGET_BYTES or MAX_BATCH_ROBOTS (then as few as fit; one entry alone is never split)."""
    if kind not in BATCH_KINDS:
        raise ValueError(f"{kind!r} is not a batch kind; choose one of {BATCH_KINDS}")
    out: list[bytes] = []
    part: dict[str, bytes] = {}
    size = 0
    for robot, payload in entries.items():
        if part and (size + len(payload) > BATCH_BUDGET_BYTES or len(part) >= MAX_BATCH_ROBOTS):
            out.append(encode(kind, {"gen": gen, "t": t, "robots": part}))
            part, size = {}, 0
        part[robot] = payload
        size += len(payload) + len(robot)
    if part:
        out.append(encode(kind, {"gen": gen, "t": t, "robots": part}))
    return out


def decode(kind: str, payload: bytes) -> dict[str, Any]:
    message = unpack(payload)
    check(kind, message)
    return message


def decode_many(kind: str, payload: bytes) -> list[dict[str, Any]]:
    """A map or an array of maps; the whole payload is refused on any error."""
    data = unpack(payload)
    messages = data if isinstance(data, list) else [data]
    if len(messages) > MAX_EVENTS_PER_MESSAGE:
        raise Rejected(Reason.OVERSIZED, f"{len(messages)} messages in one payload")
    for m in messages:
        check(kind, m)
    return messages


# per kind: (field, accepted types, optional, whether the value nests numbers that must be finite)
_PLANS = {
    kind: tuple(
        (name, f.types, f.optional, f.numbers and any(t in (list, dict) for t in f.types)) for name, f in schema.items()
    )
    for kind, schema in SCHEMAS.items()
}


def check(kind: str, message: Any) -> None:
    if message.__class__ is not dict:
        raise Rejected(Reason.NOT_A_MAP, f"a {kind} message must be a map, got {type(message).__name__}")
    version = message.get("v")
    if version.__class__ is not int or version != SCHEMA_VERSION:
        raise Rejected(Reason.VERSION, f"{kind} schema version {version!r:.40}, expected {SCHEMA_VERSION}")
    get = message.get
    for name, types, optional, nested in _PLANS[kind]:  # the hot path of every agent: keep it lean
        value = get(name, _MISSING)
        if value is _MISSING:
            if optional:
                continue
            raise Rejected(Reason.MISSING_FIELD, f"{kind} message lacks {name!r}")
        cls = value.__class__
        if cls is bool or not isinstance(value, types):
            wanted = "/".join(t.__name__ for t in types)
            raise Rejected(Reason.BAD_FIELD, f"{kind}.{name} must be {wanted}, got {type(value).__name__}")
        if (cls is float and not math.isfinite(value)) or (nested and not _finite_nested(value)):
            raise Rejected(Reason.NAN, f"{kind}.{name} holds NaN or infinity")


_MISSING = object()


def decode_sensor(name: str, payload: bytes) -> dict[str, Any]:
    """A sensor reading; numeric vectors must hold numbers, camera detections their three fields."""
    if name not in SENSORS:
        raise Rejected(Reason.BAD_KEY, f"{name!r:.40} is not one of {SENSORS}")
    message = decode(name, payload)
    for field in ("angles_rad", "ranges_m"):
        values = message.get(field, [])
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in values):
            raise Rejected(Reason.BAD_FIELD, f"{name}.{field} must hold numbers")
    if name == "sonar" and len(message["angles_rad"]) != len(message["ranges_m"]):
        raise Rejected(Reason.BAD_FIELD, "sonar angles_rad and ranges_m differ in length")
    for detection in message.get("detections", []):
        if not isinstance(detection, dict):
            raise Rejected(Reason.BAD_FIELD, "camera detections must be maps")
        for field, types in DETECTION.items():
            value = detection.get(field)
            if isinstance(value, bool) or not isinstance(value, types):
                raise Rejected(Reason.BAD_FIELD, f"camera detection {field!r} missing or not {types[0].__name__}")
        if not all(math.isfinite(detection[f]) for f in ("bearing_rad", "range_m")):
            raise Rejected(Reason.NAN, "camera detection holds NaN or infinity")
    return message


def unpack(payload: bytes) -> Any:
    """Msgpack to Python values, bounded in size; `Rejected` if it is not msgpack."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise Rejected(Reason.OVERSIZED, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError, RecursionError) as exc:
        raise Rejected(Reason.NOT_MSGPACK, str(exc)[:200] or type(exc).__name__) from None


_PLAIN = (int, str, bool, type(None))  # nothing in them can be NaN


def _finite_nested(value: Any) -> bool:
    try:
        return _finite(value)
    except RecursionError:  # nested deeper than anything lmid sends
        raise Rejected(Reason.BAD_FIELD, "values nested too deeply") from None


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list):
        try:  # a finite sum has only finite terms; a NaN, an infinity or an overflow is looked at term by term
            total = sum(map(sum, value)) if value and isinstance(value[0], list) else sum(value)
            if math.isfinite(total):
                return True
        except (TypeError, OverflowError):  # not numbers, ragged, or an int too large for a float
            pass
        items: Iterable[Any] = value
    elif isinstance(value, dict):
        items = value.values()
    else:
        return True
    return all(v.__class__ in _PLAIN or _finite(v) for v in items)
