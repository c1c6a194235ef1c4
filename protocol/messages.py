"""Versioned msgpack messages: one schema per kind, checked on every decode.

Every payload is a msgpack map carrying "v", the schema version. `decode` rejects, with a
`DecodeError` whose `reason` is a short stable word for counting on diagnostics:
- "oversized": more than `MAX_PAYLOAD_BYTES`;
- "not_msgpack": not decodable;
- "not_a_map", "version": wrong shape or schema version;
- "missing_field", "bad_field": a field absent or of the wrong type;
- "nan": a NaN or infinity anywhere in a number field.
Meaning (an unknown state, a seq that goes back) is checked by the cores that own it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import msgpack

from protocol.errors import LmidError

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
MAX_EVENTS_PER_MESSAGE = 100_000

_NUM = (int, float)
_MISSING = object()
_LIST = (list,)
_MAP = (dict,)

SCHEMAS: dict[str, dict[str, tuple[type, ...]]] = {
    "event": {
        "robot": (str,),
        "seq": (int,),
        "t": _NUM,
        "state": (str,),
        "event": (str,),
        "next": (str,),
        "policy": (int,),
    },
    "raw": {"robot": (str,), "t": _NUM, "state": (str,), "event": (str,), "next": (str,), "policy": (int,)},
    "head": {"robot": (str,), "seq": (int,), "t": _NUM, "state": (str,)},  # state: the DFSA state after seq
    "pi_tilde": {
        "robot": (str,),
        "seq": (int,),
        "t": _NUM,
        "theta": _LIST,
        "states": _LIST,
        "events": _LIST,
        "pi_tilde": _LIST,
        "counts": _LIST,
        "n_events": (int,),
    },
    "mu": {
        "robot": (str,),
        "seq": (int,),
        "t": _NUM,
        "states": _LIST,
        "mu": _LIST,
        "mu_supervised": _LIST,
        "policy": (int,),
        "n_events": (int,),
    },
    "status": {
        "robot": (str,),
        "seq": (int,),
        "t": _NUM,
        "n_events": (int,),
        "gaussian": _MAP,
        "perron_frobenius": _MAP,
    },
    "policy": {"robot": (str,), "version": (int,), "t": _NUM, "disabled": _LIST, "based_on": (int,)},
    "policy_active": {"robot": (str,), "version": (int,), "t": _NUM},
    "diagnostics": {"robot": (str,), "agent": (str,), "t": _NUM, "counts": _MAP, "reason": (str,), "detail": (str,)},
    "plant": {"robot": (str,), "plant": _MAP},
    # the physics robot's sensors, on lmid/<robot>/sensors/<name>; t is simulated time in seconds
    "odometry": {
        "robot": (str,),
        "t": _NUM,
        "x_m": _NUM,
        "y_m": _NUM,
        "heading_rad": _NUM,
        "v_mm_s": _NUM,
        "omega_deg_s": _NUM,
    },
    "sonar": {"robot": (str,), "t": _NUM, "angles_rad": _LIST, "ranges_m": _LIST},
    "laser": {
        "robot": (str,),
        "t": _NUM,
        "angle_min_rad": _NUM,
        "angle_max_rad": _NUM,
        "angle_increment_rad": _NUM,
        "range_min_m": _NUM,
        "range_max_m": _NUM,
        "ranges_m": _LIST,
    },
    "camera": {"robot": (str,), "t": _NUM, "lighting": _NUM, "detections": _LIST},
    "gripper": {"robot": (str,), "t": _NUM, "holding": (str,), "result": (str,), "results": (int,)},
}
SENSORS = ("odometry", "sonar", "laser", "camera", "gripper")
DETECTION = {"kind": (str,), "bearing_rad": _NUM, "range_m": _NUM}


class DecodeError(LmidError):
    """A payload that is not a valid message; `reason` is a stable word for counting."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def encode(kind: str, fields: dict[str, Any]) -> bytes:
    """A message of `kind` as msgpack, with "v" set; the fields are checked as on decode."""
    message = {"v": SCHEMA_VERSION, **fields}
    check(kind, message)
    return msgpack.packb(message, use_bin_type=True)


def encode_many(kind: str, items: list[dict[str, Any]]) -> bytes:
    """One message as a map, several as an array of maps (events and raw events travel so)."""
    messages = [{"v": SCHEMA_VERSION, **e} for e in items]
    for m in messages:
        check(kind, m)
    return msgpack.packb(messages[0] if len(messages) == 1 else messages, use_bin_type=True)


def decode(kind: str, payload: bytes) -> dict[str, Any]:
    message = _unpack(payload)
    check(kind, message)
    return message


def decode_many(kind: str, payload: bytes) -> list[dict[str, Any]]:
    """A map or an array of maps; the whole payload is rejected on any error. (The estimator's hot
    path parses events to columns in C, `protocol.event_columns`, and comes here for what it refuses.)"""
    data = _unpack(payload)
    messages = data if isinstance(data, list) else [data]
    if len(messages) > MAX_EVENTS_PER_MESSAGE:
        raise DecodeError("oversized", f"{len(messages)} messages in one payload")
    for m in messages:
        check(kind, m)
    return messages


# per kind: (field, accepted types, whether the value nests numbers that must be finite)
_PLANS = {
    kind: tuple((name, types, any(t in (list, dict) for t in types)) for name, types in schema.items())
    for kind, schema in SCHEMAS.items()
}


def check(kind: str, message: Any) -> None:
    if not isinstance(message, dict):
        raise DecodeError("not_a_map", f"a {kind} message must be a map, got {type(message).__name__}")
    if message.get("v") != SCHEMA_VERSION:
        raise DecodeError("version", f"{kind} schema version {message.get('v')!r}, expected {SCHEMA_VERSION}")
    for name, types, nested in _PLANS[kind]:  # the hot path of every agent: keep it lean
        value = message.get(name, _MISSING)
        if value is _MISSING:
            raise DecodeError("missing_field", f"{kind} message lacks {name!r}")
        if value.__class__ is bool or not isinstance(value, types):
            raise DecodeError(
                "bad_field", f"{kind}.{name} must be {'/'.join(t.__name__ for t in types)}, got {type(value).__name__}"
            )
        if (nested and not _finite(value)) or (value.__class__ is float and not math.isfinite(value)):
            raise DecodeError("nan", f"{kind}.{name} holds NaN or infinity")


def decode_sensor(name: str, payload: bytes) -> dict[str, Any]:
    """A sensor reading; numeric vectors must hold numbers, camera detections their three fields."""
    if name not in SENSORS:
        raise DecodeError("unknown_sensor", f"{name!r} is not one of {SENSORS}")
    message = decode(name, payload)
    for field in ("angles_rad", "ranges_m"):
        values = message.get(field, [])
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in values):
            raise DecodeError("bad_field", f"{name}.{field} must hold numbers")
    if name == "sonar" and len(message["angles_rad"]) != len(message["ranges_m"]):
        raise DecodeError("bad_field", "sonar angles_rad and ranges_m differ in length")
    for detection in message.get("detections", []):
        if not isinstance(detection, dict):
            raise DecodeError("bad_field", "camera detections must be maps")
        for field, types in DETECTION.items():
            value = detection.get(field)
            if isinstance(value, bool) or not isinstance(value, types):
                raise DecodeError("bad_field", f"camera detection {field!r} missing or not {types[0].__name__}")
    return message


def _unpack(payload: bytes) -> Any:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise DecodeError("not_msgpack", str(exc) or type(exc).__name__) from exc


_PLAIN = (int, str, bool, type(None))  # nothing in them can be NaN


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
