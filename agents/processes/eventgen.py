"""`lmid eventgen`: the continuous-to-discrete event generator, one process for one or more robots.

For each robot it turns what the robot executed (`lmid/<robot>/raw`) into events of the plant's
DFSA: it is the single authority that assigns seq numbers and tracks the DFSA state. With
`--sim physics` it also reads the robot's sensors (`lmid/<robot>/sensors/*`) and runs the C/D
generator of robot_sim.cd on them (particle-filter tracking, hysteresis); the robot's commands on
`raw` must then have been decided in the state the generator is in, or they are refused as stale.

Nothing the robot executed is lost to an outage: the robot keeps its raw reports until this
generator's receipt says they are logged, and sends them again after an outage; reports the robot had
to drop become a declared gap (`robot_sim.outbox`). Events carry the policy version the robot
reported; the disabled pairs of each version the robot acknowledged on `policy/active` are kept in
the log too. Every event is written to the robot's durable log (`--log-dir`, `robot_sim.eventlog`)
as it is made; the log answers replays on `lmid/<robot>/events/log?after=SEQ;limit=N` (events,
declared gaps and policy records), and `events/head` announces the latest seq twice a second, so an
estimator notices what it missed even when no new event comes. Like the robot, it answers gets on
`lmid/<robot>/plant` with the plant it checks events against, so an estimator can verify a robot
whose log it replays while the robot itself is off.

One message per tick for all its robots. The process has a name (`--name`, by default its first
robot's id), declared beside each robot's `alive/eventgen` token as `alive/eventgen/<name>`. Its tick
comes at most every BATCH_INTERVAL_S (10 ms; the first event after a quiet spell goes out at once):
it commits the logs that moved, and only then publishes every robot's new events in one message on
`lmid/eventgen/<name>/events`, and the receipts of the robots whose process reports in batches
(`lmid/eventgen/<name>/raw`) in one message on `lmid/eventgen/<name>/raw/ack`. A robot process from
before batches still reports on `lmid/<robot>/raw` and gets its receipt on `lmid/<robot>/raw/ack`.
With `--per-robot-events` (and always with `--sim physics`, whose robot hears its DFSA state there)
events go out on each robot's own `lmid/<robot>/events` instead, as they did before batches; heads and
the log are per robot either way, and they are what people, `lmid record` and late joiners read.

One generator per robot: it refuses to start, in one line, when another process holds the robot's
log, or when another generator of that robot is alive on the network.

A log it cannot write (a full, read-only or failing disk) stops nothing but that robot's intake: it
says so in one line on stderr and on the robot's diagnostics (`log_unwritable`), takes no more of
the robot's reports (with `--sim physics`, nor its sensor readings), acknowledges none it has not
written (so the robot's outbox keeps them), publishes none of the events it could not write, and
tries the write again with a back-off
(LOG_RETRY_FIRST_S doubling to LOG_RETRY_MOST_S, `protocol.retry`). Once a write succeeds it
publishes what it held, in order, acknowledges it, and takes reports again: nothing lost, no seq
reused. Closing on a disk still full says in one line what was not written (its reports stay in the
robot's outbox); nothing raises.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds, seed_value
from agents.common.runtime import Diagnostics, add_zenoh_flags, parse_ids, run_agent, serve_plant
from protocol import inbound, keys, messages
from protocol.errors import InputError, LmidError, Reason, Rejected
from protocol.plant import Plant
from protocol.plant_io import load_plant
from protocol.retry import Retry
from robot_sim.cd.generator import CDConfig, CDGenerator, check_plant
from robot_sim.eventgen import EventGenerator, published
from robot_sim.eventlog import EventLog, LogError, LogWriteError, SyncGroup, Unwritten

HEAD_INTERVAL_S = 0.5
BATCH_INTERVAL_S = 0.01  # the generator's tick: its robots' new events and receipts go out at most this often
SIMS = ("markov", "physics")
REPLAY_CHUNK = 2000
LOG_RETRY_FIRST_S = 0.1  # a log that could not be written is tried again this soon, then twice as late each time
LOG_RETRY_MOST_S = 2.0  # ... at most this late: a disk that has room again is written within this
SAY_ROBOTS = 5  # robots named in one line; the rest are counted


class AlreadyRunning(LmidError):
    """Another event generator already serves one of these robots, or goes by this process's name."""


@dataclass(frozen=True)
class EventGenConfig:
    robots: tuple[str, ...]
    log_dir: Path
    plant: str = "pioneer-2at"
    duration_s: float | None = None
    sim: str = "markov"
    seed: int = 0
    name: str | None = None  # the process's name in its batch keys; None: its first robot's id
    per_robot_events: bool = False  # events on each robot's own key too (forced on for the physics robot)

    def __post_init__(self) -> None:
        if not self.robots:
            raise InputError("--id names no robot")
        for robot in self.robots:
            keys.check_id(robot)
        if len(set(self.robots)) != len(self.robots):
            raise InputError("--id names a robot twice")
        if self.sim not in SIMS:
            raise InputError(f"{self.sim!r} is not a robot simulation; choose one of {SIMS}")
        if self.name is not None:
            keys.check_name(self.name)

    @property
    def gen(self) -> str:
        """The name of this generator process in its keys (`lmid/eventgen/<gen>/...`)."""
        return self.name or self.robots[0]

    @property
    def batched(self) -> bool:
        """Whether events go out as one batch per tick (the physics robot hears its state on its own key)."""
        return not (self.per_robot_events or self.sim == "physics")


def open_logs(config: EventGenConfig) -> dict[str, EventLog]:
    """Every robot's log, locked for this process; a clear error if one is held or unusable."""
    logs: dict[str, EventLog] = {}
    try:
        for robot in config.robots:
            logs[robot] = EventLog(config.log_dir / f"{robot}.events", robot)
    except (LogError, OSError) as exc:
        for log in logs.values():
            log.close()  # nothing was taken yet: nothing can be left unwritten
        if isinstance(exc, OSError):
            raise InputError(f"cannot write the event logs in {config.log_dir}: {exc.strerror or exc}") from None
        raise
    return logs


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _names(robots: list[str]) -> str:
    """Robots for one line: the first SAY_ROBOTS, and how many more."""
    more = len(robots) - SAY_ROBOTS
    return ", ".join(robots[:SAY_ROBOTS]) + (f" and {more} more" if more > 0 else "")


class EventGenAgent:
    def __init__(
        self,
        config: EventGenConfig,
        bus: Bus,
        plant: Plant,
        logs: dict[str, EventLog] | None = None,
        say: Callable[[str], None] = _stderr,
    ) -> None:
        self.bus = bus
        self.say = say
        self.config = config
        self.gen = config.gen
        logs = open_logs(config) if logs is None else logs
        self.diagnostics = Diagnostics(bus, "eventgen")
        for robot in config.robots:
            if bus.alive(keys.alive(robot, "eventgen")):
                raise AlreadyRunning(f"an event generator of {robot} is already running on this network")
        if bus.alive(keys.alive_generator(None, self.gen)):
            raise AlreadyRunning(f"an event generator named {self.gen} is already running on this network")
        self.generators = {r: EventGenerator(plant, r, logs[r]) for r in config.robots}
        self.sync = SyncGroup()  # every log on disk at most 0.2 s after it is written, one syncfs for all
        self.next_head = 0.0
        self.next_flush = 0.0
        self.now = 0.0
        self.cd: dict[str, CDGenerator] = {}
        self.policy = dict.fromkeys(config.robots, 0)
        self.acked: dict[str, tuple[int, int]] = {}  # the receipt last published per robot
        self.asked_policy: set[tuple[str, int]] = set()
        self.news: dict[str, list[dict[str, Any]]] = {}  # per robot, events logged since the last tick's publish
        self.receipts: set[str] = set()  # robots whose receipt may have moved since then
        self.batched: set[str] = set()  # robots whose reports come in the robot process's batch
        self.failing: dict[str, Retry] = {}  # robots whose log cannot be written now: their reports are not taken
        self.refused: dict[str, int] = {}  # per failing robot, reports (resends included) not taken meanwhile
        for robot, generator in self.generators.items():
            for gap in generator.log.declared:
                detail = f"seqs {gap['first']}..{gap['last']} declared lost ({gap['reason']})"
                self.diagnostics.report(robot, Reason.GAP, detail, 0.0)
        if config.sim == "physics":
            seeds = np.random.SeedSequence(config.seed).spawn(len(config.robots))
            for robot, seed in zip(config.robots, seeds, strict=True):
                state = self.generators[robot].state  # where the durable log left off
                self.cd[robot] = CDGenerator(plant, CDConfig(), np.random.default_rng(seed), state)
                bus.subscribe(keys.sensor(robot, "*"))
        bus.subscribe(keys.generator_raw(self.gen))
        for robot in config.robots:
            bus.subscribe(keys.policy_active(robot), history=True)
            bus.subscribe(keys.raw(robot))  # a robot process from before batches
            bus.serve(keys.event_log(robot), self._replay)
            serve_plant(bus, robot, plant)
            bus.token(keys.alive(robot, "eventgen"))
            bus.token(keys.alive_generator(robot, self.gen))

    def handle(self, sample: Sample, now: float) -> None:
        self.now = now
        robot = keys.robot_of(sample.key)
        try:
            message = inbound.read(sample.key, sample.payload)
            if isinstance(message, inbound.Batch) and message.kind == "raw":
                self._raw_batch(message, now)
                return
            if robot not in self.generators:
                raise Rejected(Reason.BAD_KEY, f"this generator does not serve {robot[:64]!r}")
            if isinstance(message, inbound.RawBatch):
                self.batched.discard(robot)
                if not self._refusing(robot, len(message.reports)):
                    self._take(robot, self._reports(robot, message, now))
            elif isinstance(message, inbound.PolicyAck):
                self._policy(robot, message, now)
            elif isinstance(message, inbound.SensorReading) and robot in self.cd:
                if self._refusing(robot, 1):  # no event is made that could not be logged
                    return
                events = [
                    self.generators[robot].emit(s, e, self.policy[robot], now)
                    for s, e in self.cd[robot].feed(message.name, message.reading)
                ]
                self._take(robot, events, reports=False)
            else:
                raise Rejected(Reason.BAD_KEY, f"the event generator reads nothing on {sample.key[:200]!r}")
        except Rejected as exc:
            self.diagnostics.rejected(robot, exc, now)

    def _raw_batch(self, batch: inbound.Batch, now: float) -> None:
        """The robot process's reports of all this generator's robots it hosts: each entry read, and
        refused, alone."""
        for robot, exc in batch.refused:
            self.diagnostics.rejected(robot, exc, now)
        for robot, payload in batch.entries:
            try:
                if robot not in self.generators:
                    raise Rejected(Reason.WRONG_GENERATOR, f"generator {self.gen} does not serve {robot[:64]!r}")
                reports = inbound.read_entry("raw", robot, payload)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)
                continue
            self.batched.add(robot)
            if not self._refusing(robot, len(reports.reports)):  # type: ignore[union-attr]
                self._take(robot, self._reports(robot, reports, now))  # type: ignore[arg-type]

    def _refusing(self, robot: str, reports: int) -> bool:
        """Whether `robot`'s log cannot be written now, so its reports are not taken (counted): they stay
        in its outbox, which sends them again."""
        if robot not in self.failing:
            return False
        self.refused[robot] = self.refused.get(robot, 0) + reports
        return True

    def _take(self, robot: str, events: list[dict[str, Any]], reports: bool = True) -> None:
        """Logged events, to go out at the next tick, after the log's commit, and the receipt with them
        if it moved; after raw reports whatever it says (resends mean the robot missed a receipt)."""
        if events:
            self.news.setdefault(robot, []).extend(events)
        self.receipts.add(robot)
        if reports:
            self.acked.pop(robot, None)

    def _flush(self, now: float, force: bool = False) -> None:
        """Commit the logs that moved, then publish: all robots' new events in one message (or each on its
        robot's key; a backlog of a robot's events in arrays of REPLAY_CHUNK, over as many messages, in
        order), and the receipts, in one message for the robots that report in batches. A robot whose log
        cannot be written (or waits for its retry; `force`: try every one) has its events and receipt
        held back until it can be."""
        news, self.news = self.news, {}
        receipts, self.receipts = self.receipts, set()
        moved = receipts | news.keys()
        waiting = (
            {r for r in moved if r in self.failing and not (force or self.failing[r].due(now))}
            if self.failing
            else set()
        )
        trying = [robot for robot in moved if robot not in waiting] if waiting else list(moved)
        failures = self.sync.commit([self.generators[robot].log for robot in trying], now)
        for robot in waiting | self._written(trying, failures, now):
            if robot in news:
                self.news[robot] = news.pop(robot)  # nothing new is taken meanwhile: still in order
            self.receipts.add(robot)
            receipts.discard(robot)
        longest = max(map(len, news.values()), default=0)
        for k in range(0, longest, REPLAY_CHUNK):  # a backlog in arrays of REPLAY_CHUNK events, in order
            arrays = {
                r: messages.encode_array("event", [published(e) for e in events[k : k + REPLAY_CHUNK]])
                for r, events in news.items()
                if len(events) > k
            }
            if self.config.batched:
                for payload in messages.encode_batches("event_batch", self.gen, now, arrays):
                    self.bus.publish(keys.generator_events(self.gen), payload)
            else:
                for robot, payload in arrays.items():
                    self.bus.publish(keys.events(robot), payload)
        batch: dict[str, bytes] = {}
        for robot in receipts:
            ack = self._receipt(robot, now)
            if ack is None:
                continue
            if robot in self.batched:
                batch[robot] = ack
            else:
                self.bus.publish(keys.raw_ack(robot), ack, latest=True)
        for payload in messages.encode_batches("ack_batch", self.gen, now, batch):
            self.bus.publish(keys.generator_acks(self.gen), payload)

    def _written(self, tried: list[str], failures: list[LogWriteError], now: float) -> set[str]:
        """What came of writing the logs of `tried` (and of the sync): each robot whose log failed is
        failing, retried after its back-off, and said once per outage in one line and on its diagnostics;
        each failing robot written now is taken again, said in one line. Returns the robots that failed."""
        if not (failures or self.failing):  # the common case: every log written
            return set()
        failed = {exc.robot: exc for exc in failures}
        began = []
        for robot, exc in failed.items():
            retry = self.failing.get(robot)
            if retry is None:
                retry = self.failing[robot] = Retry(LOG_RETRY_FIRST_S, LOG_RETRY_MOST_S)
                self.refused[robot] = 0
            if retry.failed(now):
                began.append(robot)
                detail = f"{exc}: no report is taken until it can be (they stay in the robot's outbox)"
                self.diagnostics.report(robot, Reason.LOG_UNWRITABLE, detail, now)
            self.receipts.add(robot)  # tried again at the first publish once its back-off is up
        if began:
            first = failed[began[0]]
            whose, where = ("its", "the robot's outbox") if len(began) == 1 else ("their", "the robots' outboxes")
            self.say(
                f"lmid eventgen: cannot write the event log of {_names(began)} in {first.path.parent} "
                f"({first.strerror}): taking none of {whose} reports until it can (they stay in {where}), "
                f"trying again within {LOG_RETRY_MOST_S:g} s"
            )
        back = []
        for robot in tried:
            if robot in self.failing and robot not in failed:
                lasted = self.failing.pop(robot).succeeded(now) or 0.0
                back.append((robot, lasted, self.refused.pop(robot, 0)))
        if back:
            lasted, refused = max(b[1] for b in back), sum(b[2] for b in back)
            self.say(
                f"lmid eventgen: the event log of {_names([b[0] for b in back])} is written again after "
                f"{lasted:.1f} s; taking reports again ({refused} refused meanwhile, resends included, come again "
                "from the outbox)"
            )
        return set(failed)

    def _receipt(self, robot: str, now: float) -> bytes | None:
        """The receipt of which of its reports are logged (sent after the commit, never before), of the
        epoch it heard from last; None when it was said already."""
        order = self.generators[robot].order
        receipt = (order.epoch, order.logged)
        if order.epoch < 0 or receipt == self.acked.get(robot):
            return None
        self.acked[robot] = receipt
        return messages.encode("raw_ack", {"robot": robot, "epoch": order.epoch, "rseq": order.logged, "t": now})

    def _reports(self, robot: str, batch: inbound.RawBatch, now: float) -> list[dict]:
        """What the robot executed, in its order: checked against the DFSA (Markov) or the C/D
        generator's state (physics); reports its outbox lost become a declared gap."""
        generator, cd, events = self.generators[robot], self.cd.get(robot), []
        ordered = generator.order_reports(list(batch.reports))
        for lost, report in ordered.reports:
            if lost:
                gap = generator.declare_lost(lost, "outbox_overflow", now)
                self.diagnostics.report(robot, Reason.GAP, f"{lost} executed events lost by the robot's outbox "
                                        f"(seqs {gap['first']}..{gap['last']})", now)  # fmt: skip
            try:
                if report.policy > 0:
                    self._want_policy(robot, report.policy)
                if cd is None:
                    events.append(generator.feed_raw(report, now))
                else:
                    state, event = cd.command(report.state, report.event)
                    events.append(generator.emit(state, event, report.policy, now, (report.epoch, report.rseq)))
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)
        return events

    def _policy(self, robot: str, ack: inbound.PolicyAck, now: float) -> None:
        self.policy[robot] = max(self.policy[robot], ack.version)
        if ack.version > 0:
            self.generators[robot].note_policy(ack.version, [list(p) for p in ack.disabled], now)

    def _want_policy(self, robot: str, version: int) -> None:
        """A report under a policy version the log has no record of (its ack was lost): ask for it."""
        if version in self.generators[robot].log.policies or (robot, version) in self.asked_policy:
            return
        self.asked_policy.add((robot, version))
        self.bus.request(keys.policy_active(robot), lambda replies: self._policy_replies(robot, replies))

    def _policy_replies(self, robot: str, replies: list[Sample]) -> None:
        for sample in replies:
            try:
                message = inbound.read(sample.key, sample.payload)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, self.now)
                continue
            if isinstance(message, inbound.PolicyAck):
                self._policy(robot, message, self.now)

    def _replay(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer a replay: event arrays of up to REPLAY_CHUNK events, gap and policy records as maps."""
        robot = keys.robot_of(key)
        try:
            query = inbound.replay_query(parameters)
        except Rejected as exc:
            self.diagnostics.rejected(robot, exc, self.now)
            return []
        replies, run = [], []
        log = self.generators[robot].log
        known = len(log.declared)
        records = log.read_after(query.after, query.limit)
        for gap in log.declared[known:]:  # records found damaged since the log was opened
            detail = f"seqs {gap['first']}..{gap['last']} declared lost ({gap['reason']}: damaged on disk)"
            self.diagnostics.report(robot, Reason.GAP, detail, self.now)
        for record in records:
            if record.kind == "event":
                run.append(published(record.fields))
                if len(run) < REPLAY_CHUNK:
                    continue
            if run:
                replies.append((key, messages.encode_array("event", run)))
                run = []
            if record.kind == "gap":
                replies.append((key, messages.encode("gap", _body(record.fields))))
            elif record.kind == "policy":
                replies.append((key, messages.encode("policy_active", _body(record.fields))))
        if run:
            replies.append((key, messages.encode_array("event", run)))
        return replies

    def tick(self, now: float) -> float:
        """Every BATCH_INTERVAL_S at most: what was logged since, published; every HEAD_INTERVAL_S each
        robot's head, and its receipt again at the next publish (a lost one is not final). A head may name
        events that go out at the next publish, at most BATCH_INTERVAL_S later: an estimator waits for
        a head ahead of its count for longer than that before it asks the log."""
        self.now = now
        heads = now >= self.next_head
        if heads:
            self.receipts.update(self.generators)
            self.acked.clear()
        if now >= self.next_flush and self._flushable(now):
            self._flush(now)
            self.next_flush = now + BATCH_INTERVAL_S
        if heads:
            for robot, generator in self.generators.items():  # what the log holds (a failing log: up to its failure)
                state, seq = generator.plant.state_names[generator.logged_state], generator.log.logged_seq
                head = messages.encode("head", {"robot": robot, "seq": seq, "t": now, "state": state})
                self.bus.publish(keys.event_head(robot), head, latest=True)
            self.next_head = now + HEAD_INTERVAL_S
        failures = self.sync.commit([], now)  # logs written at the last publish, on disk once the interval is up
        if failures:
            self._written([], failures, now)
        wait = min(self.next_head - now, self.diagnostics.flush(now))
        syncing = self.sync.next_s(now)
        wait = wait if syncing is None else min(wait, syncing)
        if self._flushable(now):
            wait = min(wait, self.next_flush - now)
        for retry in self.failing.values():  # a held robot's retry, at the first publish it is due for
            wait = min(wait, max(retry.next_s(now) or 0.0, self.next_flush - now))
        return max(0.0, wait)

    def _flushable(self, now: float) -> bool:
        """Whether a publish has something to do: news or receipts of a robot not waiting for its retry."""
        if not self.failing:
            return bool(self.news or self.receipts)
        return any(r not in self.failing or self.failing[r].due(now) for r in itertools.chain(self.news, self.receipts))

    def close(self, now: float) -> None:
        """Publish what is logged and close the logs; what a disk still refusing leaves unwritten is said in
        one line (never published nor acknowledged: the robots' outboxes still hold those reports)."""
        self._flush(now, force=True)
        self.diagnostics.flush(now + 1.0)
        left = [u for u in (generator.log.close() for generator in self.generators.values()) if u is not None]
        if left:
            self.say(f"lmid eventgen: closing on event logs it cannot write ({left[0].reason}): {_unwritten(left)}")


def _unwritten(left: list[Unwritten]) -> str:
    """What closing left unwritten, for one line."""
    parts = [
        f"{u.robot} seqs {u.first}..{u.last} ({u.events} events)" if u.last >= u.first else f"{u.robot} not synced"
        for u in left[:SAY_ROBOTS]
    ]
    more = f" and {len(left) - SAY_ROBOTS} more robots" if len(left) > SAY_ROBOTS else ""
    return (
        f"{', '.join(parts)}{more} not written, never published or acknowledged: their reports stay in the "
        f"robots' outboxes, for the next generator"
    )


def _body(fields: dict) -> dict:
    return {k: v for k, v in fields.items() if k != "v"}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid eventgen", description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", required=True, help="robot id, or several separated by commas")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument(
        "--log-dir",
        type=Path,
        default=Path("lmid-state/events"),
        help="folder of the durable event logs (default lmid-state/events)",
    )
    parser.add_argument("--sim", default="markov", help=f"what the robot is ({', '.join(SIMS)})")
    parser.add_argument("--seed", type=seed_value, default=0, help="seed of the particle filters (physics)")
    parser.add_argument("--name", help="this process's name in its batch keys (default: its first robot's id)")
    parser.add_argument(
        "--per-robot-events",
        action="store_true",
        help="publish each robot's events on lmid/<robot>/events, not in one batch per tick",
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> EventGenConfig:
    return EventGenConfig(
        parse_ids(args.id),
        args.log_dir,
        args.plant,
        args.duration_s,
        args.sim,
        args.seed,
        args.name,
        args.per_robot_events,
    )


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    if config.sim == "physics":
        check_plant(plant)  # before any session: a plant the physics robot cannot produce is an input error
    logs = open_logs(config)  # before any session: a log another process holds is an input error
    ready = f"lmid eventgen: ready for {', '.join(config.robots)}"
    try:
        return run_agent(args, config.duration_s, lambda bus: EventGenAgent(config, bus, plant, logs), ready)
    finally:
        for log in logs.values():
            log.close()
