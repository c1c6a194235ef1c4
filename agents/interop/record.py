"""`lmid record FILE.mcap [--robots R1,R2|'*'] [--duration-s S]`: every lmid key into one MCAP file.

It subscribes to every key of the chosen robots that carries a message and to the fleet estimates,
and writes each message it receives as JSON, one channel per key and one JSON Schema per message
kind (`protocol.recording`): events, heads, estimates, policies, acknowledgements, diagnostics and
sensors; with `--raw` also the raw reports the robots send their generators and the receipts (as
many messages again as events, and what they become is in the events). Foxglove and the `mcap` CLI
read the file as it is.
Estimates are snapshots that the estimator publishes up to every 5 ms per robot, and each one costs
milliseconds to write as JSON, so of each estimate key the recorder keeps the latest once every
`--estimate-interval-s` (0.1 s; 0 keeps every one), and always the last; every other message is
recorded.
On start it also asks for the latest estimate, policy, acknowledgement, head and diagnostics of
every robot (their publishers keep them), so a recording started late still opens with them.

Events are complete from each robot's seq 1 to its last head: the history before the recorder
started, and any seq missed live (a router restart, a slow link), are holes that the recorder
fetches from the robot's durable log (`events/log`), a page at a time, and on stop it fetches what
the last heads name and it has not seen. `--from-now` records events from the first one heard. The log's
declared gaps are recorded too. Each robot's plant model, asked for once on its `plant` queryable,
is attached to the file.

Messages an lmid agent would refuse are not recorded; they are counted by reason and named when
the recorder stops. It stops on Ctrl-C, SIGTERM or after `--duration-s`, and then finishes the
file (its index and summary). Each message's log time is when it happened, its own `t`, history
fetched from a log too, so the file plays in order. A recorder killed with SIGKILL leaves a file
without a summary, which readers refuse; `lmid record --recover FILE` keeps everything in it up to
its last whole chunk (the cut file is kept beside it as FILE.cut).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds
from agents.common.runtime import add_zenoh_flags, parse_selection, run_agent
from protocol import inbound, keys, messages, recording
from protocol.errors import InputError, PlantError, Rejected
from protocol.inbound import MAX_REPLAY_LIMIT
from protocol.recording import RecordingWriter, SeqTracker

# kinds whose publishers keep the latest message and answer gets: asked for once on start
HISTORY = (("estimate", "*"), ("policy",), ("policy", "active"), ("events", "head"), ("diagnostics", "*"))
LIVE = (("events",), ("sensors", "*"), *HISTORY)  # what is recorded: every key that carries a message of its own
RAW = (("raw",), ("raw", "ack"))  # with --raw: the robot's reports to its generator, and the receipts
PROGRESS_INTERVAL_S = 10.0
FINAL_FETCH_TIMEOUT_S = 3.0
DRAIN_AT_CLOSE = 4096
LIBRARY = "lmid record"
SNAPSHOTS = ("pi_tilde", "mu", "status")  # estimates: snapshots, recorded at most once an interval per key
ESTIMATE_INTERVAL_S = 0.1


@dataclass(frozen=True)
class RecordConfig:
    file: Path
    robots: tuple[str, ...] | None  # None: every robot
    duration_s: float | None = None
    estimate_interval_s: float = ESTIMATE_INTERVAL_S
    from_now: bool = False  # events from the first heard, not from seq 1
    raw: bool = False  # the raw reports and receipts too (as many messages again as events)
    overwrite: bool = False

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        if self.robots is not None and not self.robots:
            raise InputError("--robots names no robot (use '*' for every robot)")
        if not 0 <= self.estimate_interval_s <= 3600:
            raise InputError(f"--estimate-interval-s must lie in [0, 3600], got {self.estimate_interval_s}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise InputError(f"--duration-s must be positive, got {self.duration_s}")
        if self.file.suffix.lower() != ".mcap":
            raise InputError(f"{self.file}: a recording is an MCAP file: name it FILE.mcap")
        if not self.file.parent.is_dir():
            raise InputError(f"cannot write {self.file}: no folder {self.file.parent}")
        if self.file.exists() and not self.overwrite:
            raise InputError(f"{self.file} exists: record to another file, or pass --overwrite to replace it")


class Recorder:
    """Writes what the bus delivers; fetches missed seqs from the robots' logs; attaches plants."""

    def __init__(
        self,
        config: RecordConfig,
        bus: Bus,
        writer: RecordingWriter,
        clock_ns: Callable[[], int] = time.time_ns,
        say: Callable[[str], None] = print,
    ) -> None:
        self.bus = bus
        self.writer = writer
        self.clock_ns = clock_ns
        self.say = say
        self.robots = set(config.robots) if config.robots else None
        self.from_now = config.from_now
        self.seqs: dict[str, SeqTracker] = {}
        self.heads: dict[str, int] = {}
        self.plant_asked: set[str] = set()
        self.fetching: set[tuple[str, int]] = set()  # (robot, after) of the log requests in flight
        self.interval_s = config.estimate_interval_s
        self.pending: dict[str, tuple[Sample, str, str | None]] = {}  # per estimate key: the latest not recorded
        self.snapshot_at: dict[str, float] = {}  # per estimate key, when the next may be recorded
        self.refused: Counter[str] = Counter()
        self.duplicates = 0
        self.next_progress = 0.0
        robots = list(config.robots) if config.robots else None
        live = LIVE + (RAW if config.raw else ())
        for pattern in [
            f"{keys.ROOT}/{keys.FLEET}/**",
            keys.generator_events(None),  # the events of generators that batch their robots
            *(p for chunks in live for p in keys.robot_pattern(robots, *chunks)),
        ]:
            bus.subscribe(pattern, stream=True)
        history = [f"{keys.ROOT}/{keys.FLEET}/estimate/*/*"]
        for chunks in HISTORY:
            history += keys.robot_pattern(robots, *chunks)
        for key in history:
            for sample in bus.get(key):
                self.handle(sample, 0.0)

    def handle(self, sample: Sample, now: float) -> None:
        key = sample.key
        try:
            route = keys.route(key)
            if isinstance(route.target, keys.Generator):
                self._batch(route.target.id, sample.payload)
                return
            robot = route.target.id if isinstance(route.target, keys.Robot) else None
            if robot is not None and self.robots is not None and robot not in self.robots:
                return
            kind = recording.kind_of(key)
        except Rejected as exc:
            self.refused[exc.reason] += 1
            return
        if kind in SNAPSHOTS and self.interval_s > 0:
            self.pending[key] = (sample, kind, robot)
            if now < self.snapshot_at.get(key, 0.0):
                return  # the latest of this interval waits for `tick`
            del self.pending[key]
            self.snapshot_at[key] = now + self.interval_s
        self._record(key, kind, robot, sample.payload)

    def _batch(self, gen: str, payload: bytes) -> None:
        """A generator's events of all its robots: each chosen robot's recorded as if it came on its own key."""
        try:
            batch = inbound.batch(gen, "events", payload)
        except Rejected as exc:
            self.refused[exc.reason] += 1
            return
        for _, refusal in batch.refused:
            self.refused[refusal.reason] += 1
        for robot, events in batch.entries:
            if self.robots is None or robot in self.robots:
                self._record(keys.events(robot), "event", robot, events)

    def _record(self, key: str, kind: str, robot: str | None, payload: bytes) -> None:
        try:
            maps = recording.message_maps(key, payload)
        except Rejected as exc:
            self.refused[exc.reason] += 1
            return
        log_time = self.clock_ns()
        if robot is not None:
            self._ask_plant(robot)
        if kind == "event" and robot is not None:
            maps = self._new_events(robot, maps)
        elif kind == "head" and robot is not None:
            self.heads[robot] = max(self.heads.get(robot, 0), maps[0]["seq"])
        for fields in maps:
            self.writer.write(key, kind, fields, recording.log_time_ns(kind, fields, log_time), log_time)

    def _flush_snapshots(self, now: float, every: bool = False) -> float:
        """Record the latest estimate of each key whose interval has passed (`every`: all); seconds
        until the next one is due."""
        wait = PROGRESS_INTERVAL_S
        for key, (sample, kind, robot) in list(self.pending.items()):
            due = self.snapshot_at.get(key, 0.0)
            if every or now >= due:
                del self.pending[key]
                self.snapshot_at[key] = now + self.interval_s
                self._record(key, kind, robot, sample.payload)
            else:
                wait = min(wait, due - now)
        return wait

    def _new_events(self, robot: str, maps: list[dict]) -> list[dict]:
        """The events not recorded yet; a seq jump opens a hole, fetched from the robot's log."""
        tracker = self._tracker(robot)
        new = [m for m in maps if tracker.take(m["seq"])]
        self.duplicates += len(maps) - len(new)
        self._fetch_holes(robot)
        return new

    def _tracker(self, robot: str) -> SeqTracker:
        return self.seqs.setdefault(robot, SeqTracker(0 if self.from_now else 1))

    def _fetch_holes(self, robot: str) -> None:
        """Ask the robot's log for the first page of each hole not being asked for already."""
        for first, last in self._tracker(robot).holes:
            after = first - 1
            if (robot, after) in self.fetching:
                continue
            self.fetching.add((robot, after))
            selector = f"{keys.event_log(robot)}?after={after};limit={min(last - after, MAX_REPLAY_LIMIT)}"
            self.bus.request(selector, lambda replies, a=after: self._fetched(robot, a, replies), timeout_s=5.0)

    def _fetched(self, robot: str, after: int, replies: list[Sample]) -> None:
        self.fetching.discard((robot, after))
        if self._take_log(robot, replies):
            self._fetch_holes(robot)  # the next page of what is still missing

    def _take_log(self, robot: str, replies: list[Sample]) -> bool:
        """Record the events of a log reply that are still missing, and its declared gaps; whether
        the reply brought anything new."""
        tracker, log_time = self._tracker(robot), self.clock_ns()
        missing = tracker.missing
        for sample in replies:
            try:
                item = inbound.log_item(robot, sample.payload)
            except Rejected as exc:
                self.refused[exc.reason] += 1
                continue
            if isinstance(item, inbound.EventMaps):
                for event in item.events:
                    if tracker.take(event["seq"]):
                        happened = recording.log_time_ns("event", event, log_time)
                        self.writer.log_item(robot, dict(event), happened, log_time)
            elif isinstance(item, inbound.Gap):
                tracker.settle(item.first, item.last)
                gap = messages.unpack(sample.payload)
                self.writer.log_item(robot, gap, recording.log_time_ns(recording.GAP_KIND, gap, log_time), log_time)
        return tracker.missing < missing

    def _ask_plant(self, robot: str) -> None:
        if robot in self.plant_asked:
            return
        self.plant_asked.add(robot)
        self.bus.request(keys.plant(robot), lambda replies: self._plant(robot, replies))

    def _plant(self, robot: str, replies: list[Sample]) -> None:
        for sample in replies:
            try:
                reply = inbound.read(sample.key, sample.payload)
            except Rejected as exc:
                self.refused[exc.reason] += 1
                continue
            if isinstance(reply, inbound.PlantReply) and robot not in self.writer.plants:
                self.writer.attach_plant(robot, reply.plant, self.clock_ns())

    def tick(self, now: float) -> float:
        wait = self._flush_snapshots(now)
        if now >= self.next_progress:
            if self.next_progress:
                self.say(f"lmid record: {self.summary()}")
            self.next_progress = now + PROGRESS_INTERVAL_S
        return max(0.0, min(wait, self.next_progress - now))

    def finish(self, now: float) -> None:
        """Record what has arrived and not been handled yet; then fetch, synchronously, every hole and
        the seqs up to each robot's current head that were not seen."""
        deadline = time.monotonic() + FINAL_FETCH_TIMEOUT_S
        while time.monotonic() < deadline and (ready := self.bus.drain(DRAIN_AT_CLOSE)):
            for sample in ready:
                self.handle(sample, now)
        self._flush_snapshots(now, every=True)  # the last estimate of every key is always recorded
        for robot, tracker in self.seqs.items():
            for reply in self.bus.get(keys.event_head(robot), timeout_s=FINAL_FETCH_TIMEOUT_S):
                self.handle(reply, now)
            head = self.heads.get(robot, 0)
            tracker.expect_upto(head)  # what the head names and was not heard: one more hole
            progress = True
            while progress and tracker.holes:  # a page at a time, while pages bring something
                first, last = tracker.holes[0]
                selector = f"{keys.event_log(robot)}?after={first - 1};limit={min(last - first + 1, MAX_REPLAY_LIMIT)}"
                progress = self._take_log(robot, self.bus.get(selector, timeout_s=FINAL_FETCH_TIMEOUT_S))

    def summary(self) -> str:
        counts = self.writer.counts
        missing = sum(t.missing for t in self.seqs.values())
        refused = ", ".join(f"{reason} {n}" for reason, n in self.refused.most_common()) or "none"
        return (
            f"{sum(counts.values())} messages ({counts.get('event', 0)} events of {len(self.seqs)} robots), "
            f"{len(self.writer.plants)} plants; seqs still missing {missing}; repeats skipped {self.duplicates}; "
            f"refused: {refused}"
        )

    def close(self, now: float) -> None:
        self.finish(now)
        self.say(f"lmid record: {self.writer.path}: {self.summary()}")
        self.writer.close()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid record", description=__doc__.split("\n\n")[0])
    parser.add_argument("file", type=Path, help="the MCAP file to write (FILE.mcap)")
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds (default: on Ctrl-C)")
    parser.add_argument(
        "--estimate-interval-s",
        type=float,
        default=ESTIMATE_INTERVAL_S,
        help=f"record each estimate key at most this often, its latest (default {ESTIMATE_INTERVAL_S:g}; 0: all)",
    )
    parser.add_argument(
        "--from-now",
        action="store_true",
        help="record events from the first one heard (default: each robot's whole history, from its log)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    parser.add_argument(
        "--recover",
        action="store_true",
        help="FILE is a recording cut short (a killed recorder): keep what it holds up to its last whole chunk",
    )
    parser.add_argument(
        "--raw",
        action="store_true",
        help="also record the robots' raw reports to their generators and the receipts (as many messages as events)",
    )
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> RecordConfig:
    return RecordConfig(
        args.file,
        parse_selection(args.robots),
        args.duration_s,
        args.estimate_interval_s,
        from_now=args.from_now,
        overwrite=args.overwrite,
        raw=args.raw,
    )


def recover(path: Path) -> str:
    """Salvage the cut recording `path` in place: the cut file moves to PATH.cut, what it holds up to
    its last whole chunk becomes PATH; what was done, in one line."""
    cut = path.with_name(path.name + ".cut")
    if not path.is_file():
        raise InputError(f"{path}: no such recording to recover")
    if not recording.is_mcap(path):
        raise InputError(f"{path} is not an MCAP recording (it does not begin as one): nothing to recover")
    try:
        recording.Recording.open(path)
    except (InputError, PlantError):
        pass  # not whole: recover it
    else:
        raise InputError(f"{path} is a whole recording (its summary reads): nothing to recover, nothing changed")
    if cut.exists():
        raise InputError(f"{cut} exists: move it away first (it may be an earlier cut file)")
    path.rename(cut)
    try:
        kept = recording.salvage(cut, path)
    except InputError:
        cut.rename(path)
        raise
    return f"lmid record: {path}: recovered {kept} messages up to the last whole chunk; the cut file is {cut}"


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.recover:
        print(recover(args.file), flush=True)
        return 0
    config = config_from(args)
    writer = RecordingWriter(config.file, LIBRARY)
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731 - one line is clearer
    try:
        make = lambda bus: Recorder(config, bus, writer, say=say)  # noqa: E731
        return run_agent(args, config.duration_s, make, f"lmid record: recording to {config.file}")
    finally:
        writer.close()
