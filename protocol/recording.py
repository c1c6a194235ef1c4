"""Recordings: lmid's messages in one MCAP file, as JSON, readable by Foxglove and the mcap CLI as they are.

Layout of a recording (`RecordingWriter` writes it, `Recording` reads it):
- one **channel per lmid key**, its topic the key with a leading slash (`/lmid/r1/events`), message
  encoding "json";
- one **JSON Schema per message kind** (schema name `lmid.<kind>`: `lmid.event`, `lmid.mu`,
  `lmid.laser`, ...), made from the wire schemas of `protocol.messages`, so a viewer knows each
  field's type;
- one MCAP message per lmid message: a payload holding an array of events (or raw reports) becomes
  one MCAP message per event. Its JSON is the message map as it travelled, "v" included, so
  re-encoding it gives the same message. `log_time` is when it happened, its own `t` (ns since the
  epoch; for sensors, whose `t` is simulated, when the recorder took it), so players show the run in
  the order it happened; `publish_time` is when the recorder received it (`Entry.received_ns`), so a
  recorder's lag can be read off the file;
- seqs the recorder fetched from a robot's durable log after missing them live are recorded on
  their usual topic; the log's declared gaps (seqs that name no event) on `/lmid/<robot>/events/log`
  with schema `lmid.gap`;
- every robot's **plant model as an attachment**, `plants/<robot>.yaml` (the plant file format),
  and a metadata record `lmid` with the schema version and the robots.

Every payload is decoded through `protocol.inbound` before it is written, so a recording holds only
messages an lmid agent would have accepted; a refused one raises `Rejected` to the recorder.
"""

from __future__ import annotations

import bisect
import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from protocol import inbound, keys, messages
from protocol.errors import InputError, PlantError, Reason, Rejected
from protocol.plant import Plant
from protocol.plant_io import load_yaml, plant_from_mapping, plant_to_mapping

PROFILE = "lmid"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # how every MCAP file begins
ENCODING = "json"
GAP_KIND = "gap"
PLANT_PREFIX = "plants/"
CHUNK_BYTES = 1024 * 1024  # a chunk is written when it holds this much: what a killed recorder loses at most

_JSON_TYPES = {int: "integer", float: "number", str: "string", list: "array", dict: "object"}


def topic(key: str) -> str:
    return "/" + key


def key_of(topic_name: str) -> str:
    return topic_name.removeprefix("/")


def kind_of(key: str) -> str:
    """The message kind (a `protocol.messages` schema) of what travels on an lmid key.

    `Rejected` for keys that carry no message of their own (queryables, liveliness, unknown ones)."""
    kind = keys.route(key).kind
    if kind.startswith("estimate/"):
        return kind.removeprefix("estimate/")
    if kind.startswith("sensors/") and kind.removeprefix("sensors/") in messages.SENSORS:
        return kind.removeprefix("sensors/")
    if kind.startswith("diagnostics/"):
        return "diagnostics"
    named = {"events": "event", "events/head": "head", "raw": "raw", "raw/ack": "raw_ack", "policy": "policy"}
    if kind in named:
        return named[kind]
    if kind == "policy/active":
        return "policy_active"
    raise Rejected(Reason.BAD_KEY, f"{key[:200]!r} carries no message lmid records")


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of one message kind, from its wire schema: every field typed, the required ones listed."""
    fields = messages.SCHEMAS[kind]
    properties: dict[str, Any] = {"v": {"type": "integer", "const": messages.SCHEMA_VERSION}}
    for name, spec in fields.items():
        types = sorted({_JSON_TYPES[t] for t in spec.types})
        if types == ["integer", "number"]:
            types = ["number"]
        properties[name] = {"type": types[0] if len(types) == 1 else types}
    required = ["v", *(name for name, spec in fields.items() if not spec.optional)]
    return {"title": f"lmid.{kind}", "type": "object", "properties": properties, "required": required}


def message_maps(key: str, payload: bytes) -> list[dict[str, Any]]:
    """The message maps a payload holds (an array of events or raw reports gives one per item),
    after `protocol.inbound` accepted it; `Rejected` if it would not."""
    value = inbound.read(key, payload)
    if isinstance(value, inbound.EventMaps):
        return [dict(event) for event in value.events]
    data = messages.unpack(payload)
    return list(data) if isinstance(data, list) else [data]


def log_time_ns(kind: str, fields: dict[str, Any], received_ns: int) -> int:
    """When a message happened, as its MCAP log time: its own `t` (seconds since the epoch, as every
    agent stamps what it publishes), so a recording plays in the order things happened, history
    fetched late from a log included; the time it was received for sensors (their `t` is the
    simulator's) and for a `t` that is not a positive finite number."""
    t = fields.get("t")
    if kind in messages.SENSORS or not isinstance(t, int | float) or not 0 < t < 1e11:
        return received_ns
    return int(t * 1e9)


@dataclass(frozen=True, slots=True)
class Entry:
    """One recorded message: its key, kind, when it was recorded (ns) and its map."""

    key: str
    kind: str
    log_time_ns: int
    fields: dict[str, Any]
    received_ns: int = 0  # when the recorder received it (0: not known)

    @property
    def robot(self) -> str:
        return keys.robot_of(self.key)


class RecordingWriter:
    """Writes a recording; `close` finishes the file (its index and summary), which makes it readable."""

    def __init__(self, path: Path, library: str, chunk_bytes: int = CHUNK_BYTES) -> None:
        try:
            self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - open until close()
        except OSError as exc:
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        self.path = path
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}  # messages written per kind
        self.plants: dict[str, str] = {}  # robot → plant name, of the attachments written

    def log_item(self, robot: str, fields: dict[str, Any], log_time_ns: int, received_ns: int | None = None) -> None:
        """An event or a declared gap that the robot's durable log gave (`fields` checked by the caller)."""
        if "first" in fields:
            self.write(keys.event_log(robot), GAP_KIND, fields, log_time_ns, received_ns)
        else:
            self.write(keys.events(robot), "event", fields, log_time_ns, received_ns)

    def write(
        self, key: str, kind: str, fields: dict[str, Any], log_time_ns: int, received_ns: int | None = None
    ) -> None:
        """One message map of `kind`, received on `key` (see `kind_of`, `message_maps`) at `received_ns`
        (default: `log_time_ns`)."""
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(kind)
            if schema is None:
                data = json.dumps(json_schema(kind)).encode()
                schema = self._schemas[kind] = self._writer.register_schema(f"lmid.{kind}", "jsonschema", data)
            channel = self._channels[key] = self._writer.register_channel(topic(key), ENCODING, schema)
        data = json.dumps(fields, separators=(",", ":")).encode()
        self._writer.add_message(channel, log_time_ns, data, log_time_ns if received_ns is None else received_ns)
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def attach_plant(self, robot: str, plant: Plant, log_time_ns: int) -> None:
        text = yaml.safe_dump(plant_to_mapping(plant), sort_keys=False, allow_unicode=True)
        name = f"{PLANT_PREFIX}{robot}.yaml"
        self._writer.add_attachment(log_time_ns, log_time_ns, name, "application/yaml", text.encode())
        self.plants[robot] = plant.name

    def close(self) -> None:
        """Write the metadata, the index and the summary, and close the file. Twice is once."""
        if self._file.closed:
            return
        try:
            robots = sorted({keys.robot_of(k) for k in self._channels} - {keys.FLEET})
            self._writer.add_metadata(
                PROFILE, {"schema_version": str(messages.SCHEMA_VERSION), "robots": ",".join(robots)}
            )
            self._writer.finish()
        finally:
            self._file.close()


@dataclass
class Recording:
    """A recording read back: its plants, and its messages in the order they were recorded."""

    path: Path
    plants: dict[str, Plant] = field(default_factory=dict)
    topics: tuple[str, ...] = ()

    @classmethod
    def open(cls, path: Path) -> Recording:
        """Read a recording's summary and plant attachments; `InputError` if it is not one."""
        recording = cls(path)
        with recording._reader() as reader:
            try:
                summary = _summary(reader.get_summary(), path)
            except (McapError, ValueError, EOFError, OSError, struct.error) as exc:
                raise InputError(
                    f"{path}: damaged or unfinished recording ({_what(exc)[:80]}); a recording cut short (its "
                    f"recorder killed) is read again up to its last whole chunk by `lmid record --recover {path}`"
                ) from None
            recording.topics = tuple(sorted(key_of(c.topic) for c in summary.channels.values()))
            for attachment in _attachments(reader, path):
                if attachment.name.startswith(PLANT_PREFIX):
                    robot = attachment.name.removeprefix(PLANT_PREFIX).removesuffix(".yaml")
                    recording.plants[robot] = _plant(attachment.data, f"{path}: {attachment.name}")
        return recording

    @property
    def robots(self) -> tuple[str, ...]:
        found = {keys.robot_of(k) for k in self.topics} - {keys.FLEET}
        return tuple(sorted(found | set(self.plants)))

    def entries(self, robots: Iterable[str] | None = None, kinds: Iterable[str] | None = None) -> Iterator[Entry]:
        """The recorded messages of these robots (fleet keys too, when `robots` is None) and kinds, in
        the order they were recorded."""
        wanted_robots = None if robots is None else set(robots)
        wanted_kinds = None if kinds is None else set(kinds)
        with self._reader() as reader:
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=True):
                    key = key_of(channel.topic)
                    kind = schema.name.removeprefix("lmid.") if schema is not None else ""
                    if wanted_kinds is not None and kind not in wanted_kinds:
                        continue
                    if wanted_robots is not None and keys.robot_of(key) not in wanted_robots:
                        continue
                    yield Entry(key, kind, message.log_time, json.loads(message.data), message.publish_time)
            except (McapError, ValueError, EOFError, OSError, struct.error) as exc:
                raise InputError(f"{self.path}: damaged recording ({_what(exc)})") from None

    def _reader(self) -> _Reader:
        return _Reader(self.path)


class _Reader:
    """An MCAP reader on an open file, closed on exit; `InputError` for files that are not MCAP."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> Any:
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise InputError(f"cannot read {self.path}: {exc.strerror or exc}") from None
        try:
            return make_reader(self._file)
        except (McapError, ValueError, EOFError, OSError, struct.error) as exc:
            self._file.close()
            raise InputError(f"{self.path} is not an MCAP recording ({_what(exc)})") from None

    def __exit__(self, *exc: object) -> None:
        self._file.close()


def is_mcap(path: Path) -> bool:
    """Whether the file begins as every MCAP file does (`InputError` if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None


def salvage(cut: Path, out: Path) -> int:
    """Copy what a recording cut short (its writer killed: no summary, a torn last chunk) holds up to
    its last whole record into a finished recording at `out`; the number of messages kept.

    The file is read as a stream, record by record, as it was written: schemas, channels, messages
    of every whole chunk, attachments (the plants) and metadata; the torn tail ends the stream."""
    kept = 0
    try:
        source = open(cut, "rb")  # noqa: SIM115 - closed below, after the writer
    except OSError as exc:
        raise InputError(f"cannot read {cut}: {exc.strerror or exc}") from None
    try:
        target = open(out, "xb")  # noqa: SIM115
    except OSError as exc:
        source.close()
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    with source, target:
        writer = Writer(target, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="lmid record --recover")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for record in StreamReader(source, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.schema_id in schemas:
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas[record.schema_id]
                    )
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time)
                    kept += 1
                elif isinstance(record, Attachment):
                    when, name = (record.create_time, record.log_time), record.name
                    writer.add_attachment(*when, name, record.media_type, record.data)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
        except (McapError, ValueError, EOFError, OSError, struct.error):
            pass  # the torn tail: everything before it is kept
        writer.finish()
    return kept


def _summary(summary: Any, path: Path) -> Any:
    if summary is None:
        raise InputError(f"{path}: the recording has no summary (was the recorder stopped before it finished?)")
    return summary


def _attachments(reader: Any, path: Path) -> Iterator[Any]:
    try:
        yield from reader.iter_attachments()
    except (McapError, ValueError, EOFError, OSError, struct.error) as exc:
        raise InputError(f"{path}: damaged recording ({_what(exc)})") from None


def _what(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:200] if str(exc) else type(exc).__name__


def _plant(data: bytes, source: str) -> Plant:
    try:
        return plant_from_mapping(load_yaml(data.decode()), source=source)
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise PlantError(f"{source}: not a plant file: {exc}") from None


class SeqTracker:
    """Which of a robot's event seqs a recorder has, and which it still lacks (holes to fetch).

    `take(seq)` says whether an event is new: the next one, one past a hole (which opens the hole),
    or one inside a known hole (which fills it). Anything else was recorded already."""

    def __init__(self, first_seq: int = 1) -> None:
        """`first_seq`: the seq from which events are wanted (1: the robot's whole history, so seqs
        before the first one heard are a hole too); 0: from whichever seq comes first."""
        self.next_seq = first_seq  # 0: no event seen yet
        self.holes: list[list[int]] = []  # [first, last] ranges still missing, in order

    def take(self, seq: int) -> bool:
        if self.next_seq == 0 or seq == self.next_seq:
            self.next_seq = seq + 1
            return True
        if seq > self.next_seq:
            self.holes.append([self.next_seq, seq - 1])
            self.next_seq = seq + 1
            return True
        return self._fill(seq)

    def _fill(self, seq: int) -> bool:
        for k, (first, last) in enumerate(self.holes):
            if first <= seq <= last:
                pieces = [p for p in ([first, seq - 1], [seq + 1, last]) if p[0] <= p[1]]
                self.holes[k : k + 1] = pieces
                return True
        return False

    def settle(self, first: int, last: int) -> None:
        """Seqs first..last name no event (the log declared them lost): no longer holes, and not
        awaited either. Seqs between the last one seen and `first` become a hole."""
        if first > self.next_seq > 0:
            self.holes.append([self.next_seq, first - 1])
        kept: list[list[int]] = []
        for a, b in self.holes:
            kept += [p for p in ([a, min(b, first - 1)], [max(a, last + 1), b]) if p[0] <= p[1]]
        self.holes = kept
        self.next_seq = max(self.next_seq, last + 1)

    def expect_upto(self, head: int) -> None:
        """Seqs up to `head` exist (a head said so): those not seen yet become a hole."""
        if head >= self.next_seq > 0:
            self.holes.append([self.next_seq, head])
            self.next_seq = head + 1

    @property
    def missing(self) -> int:
        return sum(last - first + 1 for first, last in self.holes)


NOT_RECORDED = "not_recorded"


class LogView:
    """A robot's durable log as far as a recording knows it, for `events/log` queries during a replay.

    It holds every event and declared gap of the recording, and answers like the real log
    (`robot_sim.eventlog.EventLog.read_after`), but only up to `upto`, the highest seq published so
    far: a replayed robot cannot have logged what it has not yet done. Seqs below that which the
    recording lacks (it started after them, or missed them for good) are declared a gap with reason
    "not_recorded", since no one can give them any more."""

    def __init__(self, robot: str, events: list[dict[str, Any]], gaps: list[dict[str, Any]]) -> None:
        self.robot = robot
        self.events = {e["seq"]: e for e in events}
        self.seqs = sorted(self.events)
        self.gaps = sorted(gaps, key=lambda g: g["first"])
        self.policies: dict[int, dict[str, Any]] = {}  # version → policy record (an acknowledgement)
        self.upto = 0

    def read_after(self, after: int, limit: int) -> list[tuple[str, dict[str, Any]]]:
        """("event" | "gap" | "policy", map) for up to `limit` seqs after `after`, in order, after the
        policy records that the events' versions name."""
        stop = min(self.upto, after + limit)
        out: list[tuple[str, dict[str, Any]]] = []
        seq = max(after, 0) + 1
        while seq <= stop:
            if seq in self.events:
                out.append(("event", self.events[seq]))
                seq += 1
                continue
            gap = next((g for g in self.gaps if g["first"] <= seq <= g["last"]), None)
            if gap is not None:
                out.append(("gap", gap))
                seq = gap["last"] + 1
                continue
            following = [s for s in (self._next_seq(seq), self._next_gap(seq)) if s is not None]
            last = min([stop, *(s - 1 for s in following)])
            out.append(("gap", self._unrecorded(seq, last)))
            seq = last + 1
        versions = sorted({e["policy"] for kind, e in out if kind == "event"})
        return [("policy", self.policies[v]) for v in versions if v in self.policies] + out

    def _next_seq(self, seq: int) -> int | None:
        k = bisect.bisect_right(self.seqs, seq)
        return self.seqs[k] if k < len(self.seqs) else None

    def _next_gap(self, seq: int) -> int | None:
        return next((g["first"] for g in self.gaps if g["first"] > seq), None)

    def _unrecorded(self, first: int, last: int) -> dict[str, Any]:
        return {"robot": self.robot, "first": first, "last": last, "reason": NOT_RECORDED, "t": 0.0}
