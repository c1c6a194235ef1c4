"""`lmid estimator`: identifies Π̃ and μ for many robots and publishes the estimates.

It subscribes to the events of `--robots` (a list, or '*' for every robot): each robot's own
`lmid/<robot>/events` (from generators that publish per robot) and the generators' batches,
`lmid/eventgen/<gen>/events`, one message per tick for all of a generator's robots (every
generator's with '*'; with a list, those of the generators its robots' tokens name, learned as they
are admitted). A batch entry is counted only for a robot whose token `alive/eventgen/<gen>` names
that generator (`protocol.owners`); any other entry is refused alone, on that robot's diagnostics as
`wrong_generator`. It counts each event exactly once (`estimator.service`), and publishes one batch per tick on
`lmid/shard/<--shard>/estimate/batch` and each robot's `lmid/<robot>/estimate/{mu,pi_tilde,status}`
(the pooled `lmid/fleet/...` comes from `lmid pool`):
- the batch (`protocol.batches`): μ of every robot with news (once per `--publish-interval-s` per
  robot on average, never two within half of one: `estimator.cadence.Spacing`), all robots of a
  tick in one stacked solve (`estimator.batch`), their events counted in one set of array
  operations (`estimator.lane`), and for each robot at
  most every 0.5 s the supervisor's rule input (evidence, segments, counts, π̃): what the supervisor
  decides from, so it hears every robot at least once a second however large the shard;
- each robot's own μ, a latest value for people and the client, 500 a second over the shard at most on average
  (`estimator.cadence.robot_mu_interval_s`: every tick for a few robots, every 2 s at 1000);
- Π̃ and the status, which cost a millisecond or more per robot, on the cadence of
  `estimator.cadence`: at most every 0.1 s per robot, at most 50 robots a second over the
  shard, and at most 10 % of the time in CPU. They go out at the next tick after a μ, at most
  1 ms later and before any new event is counted, with that μ's seq and counts, so that on a
  busy machine the CPU first goes to μ. On exit every robot's latest estimate goes out whole.
A tick's work is done at once when events wait, else at most every `--publish-interval-s` or when a
robot's held-back news falls due (`estimator.cadence.TickPace`): a thousand robots' heads wake the
loop thousands of times a second.

A robot is counted only once it is known to be real: its event generator's liveliness token is
present (the same get learns which generator process serves it) and its plant queryable answers
with this estimator's plant model (asked without waiting, so one silent robot stalls nobody).
Robots announcing themselves are queued and asked about up to VERIFY_IN_FLIGHT at once: a shard of
every robot ('*') asks one liveliness get `lmid/*/alive/eventgen/**` for all of them, a shard with
a list one per robot (its rights name its robots), and plant answers are read once per distinct
plant (`PlantAnswers`). Until then a robot's events are dropped, not
lost: once admitted, the robot's durable log gives them all.

Nothing is lost or counted twice:
- a checkpoint (`--state-dir`) is sealed with a checksum and written atomically every
  `--checkpoint-interval-s` (less often if taking it would cost over 2 % of the time) and on
  exit; after a kill -9 the estimator restores it and asks each
  robot's log for what came after. A checkpoint that fails its checksum or its own proofs (its
  invariants, among them every robot in it one this estimator serves; the repeat of its untied
  fields; an exact restore: `estimator.checkpoint`) is never used: the estimator says so in one
  line, moves it aside, and recounts from the logs (`--rebuild` does the same on purpose);
- a gap in seq, or an `events/head` ahead of what was counted (after an outage, or on a late start),
  makes it page through the log (`events/log?after=SEQ;limit=N`, consolidation off) until it is
  back in step, whatever the gap's size; duplicates are dropped by seq, declared gaps are recorded
  as known-missing and reported in the status. No robot is given up while its generator's latest
  head says more than was counted, and one behind for more than 10 s while its generator answers is
  said on diagnostics (`behind`) and in its status (`behind_s`): `estimator.catchup`.
One estimator per state dir: a second one refuses to start, in one line.

A checkpoint is only a shortcut over the logs: one that cannot be written (a full, read-only or
failing state dir) stops nothing. The estimator says so in one line on stderr and on each robot's
diagnostics (`checkpoint`), every robot's status carries `checkpoint_failing_s` (for how long, 0 when
written) and `checkpoint_error` (why), and it tries again after a back-off (the checkpoint interval,
doubling to 10 s: `estimator.checkpoint.CheckpointHealth`); once one is written again it says so and
the flag clears. A final checkpoint that cannot be written on exit is said in one line: the next
start restores the last one written and recounts the rest from the event logs.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds
from agents.common.runtime import Diagnostics, add_zenoh_flags, parse_selection, run_agent
from estimator import catchup, checkpoint
from estimator.cadence import (
    DECIDE_INTERVAL_S,
    DECIDE_MOST,
    NewsCadence,
    RestCadence,
    Spacing,
    TickPace,
    robot_mu_interval_s,
)
from estimator.modes import MODES
from estimator.service import EstimatorCore, Ingested
from estimator.stopping import StoppingConfig
from protocol import batches, inbound, keys, messages
from protocol.durable import DirectoryLock, Locked
from protocol.errors import InputError, Reason, Rejected
from protocol.event_columns import EventDecoder, compiled_available, parser_name
from protocol.keys import Generator, Robot, Route
from protocol.owners import Owners
from protocol.plant import Plant
from protocol.plant_io import load_plant, plant_fingerprint

ASK_TIMEOUT_S = 8.0  # a get or liveliness query whose answer has not come by then is asked again
REPLAY_OVERLAP_S = 1.0  # live events this soon after a replay may repeat what it counted: no diagnostic
HEAD_GRACE_S = 0.3  # a head ahead of the count may just mean events in flight: replay only if it persists
MAX_ROUTES = 100_000  # keys whose route is remembered
MAX_FEEDS = 16  # robots listed whose events come through feeds of their own; beyond, through callbacks
MAX_ROBOTS = 10_000  # robots counted by one estimator
MAX_REFUSED = 10_000  # robots not admitted whose next check is remembered
VERIFY_IN_FLIGHT = 1024  # robots being verified at once
ALIVE_TIMEOUT_S = 5.0  # for the answers about a window of robots (a loaded machine took 1.5 s for 1000)
VERIFY_POLL_S = 0.01  # how soon to look again while robots wait for room in the window
MAX_PLANTS_KNOWN = 64  # plant answers whose fingerprint is remembered
VERIFY_RETRY_S = 1.0  # doubling up to VERIFY_RETRY_MAX_S while a robot cannot be verified
VERIFY_RETRY_MAX_S = 30.0
REST_DELAY_S = 0.001  # μ leaves first; the rest of an estimate waits this long, the CPU left to deliver μ


@dataclass(frozen=True)
class EstimatorConfig:
    robots: tuple[str, ...] | None  # None: every robot
    state_dir: Path
    plant: str = "pioneer-2at"
    publish_interval_s: float = 0.005
    checkpoint_interval_s: float = 1.0
    stopping: StoppingConfig = field(default_factory=StoppingConfig)
    mode: str = "cumulative"
    forgetting_rate: float = 0.99
    duration_s: float | None = None
    rebuild: bool = False
    shard: str = "default"  # the shard's name: its batches' key, `lmid/shard/<shard>/estimate/batch`

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        keys.check_name(self.shard)
        if self.robots is not None and not self.robots:
            raise InputError("--robots names no robot (use '*' for every robot)")
        if not (0.0 <= self.publish_interval_s < float("inf") and 0.0 < self.checkpoint_interval_s < float("inf")):
            raise InputError("--publish-interval-s must be >= 0 and --checkpoint-interval-s > 0, both finite")
        if self.mode not in MODES:
            raise InputError(f"{self.mode!r} is not an estimator mode; choose one of {MODES}")
        if not 0.0 < self.forgetting_rate <= 1.0:
            raise InputError(f"--forgetting-rate must lie in (0, 1], got {self.forgetting_rate}")


@dataclass
class Admission:
    """Robots waiting to be checked before they are counted, those being checked, and when to try again
    those that failed. A flood of robots announcing themselves at once waits in `waiting`, in order,
    and is asked about VERIFY_IN_FLIGHT at a time as answers come, not at each robot's next event."""

    waiting: dict[str, None] = field(default_factory=dict)  # robots to ask about, first come first
    pending: dict[str, dict[str, object]] = field(default_factory=dict)  # robot → answers so far
    asked_at: dict[str, float] = field(default_factory=dict)  # in the order asked
    retry_at: dict[str, float] = field(default_factory=dict)
    backoff: dict[str, float] = field(default_factory=dict)

    def want(self, robot: str, now: float) -> None:
        """Queue `robot` unless it is queued, being asked about, or refused until later. At most
        MAX_REFUSED wait: beyond, a robot is queued at its next event."""
        if robot in self.pending or robot in self.waiting or now < self.retry_at.get(robot, 0.0):
            return
        if len(self.waiting) < MAX_REFUSED:
            self.waiting[robot] = None

    def start(self, now: float) -> list[str]:
        """The queued robots to ask about now (those asked ASK_TIMEOUT_S ago and never answered are
        forgotten first: they may be queued again)."""
        for stale in [r for r, at in self.asked_at.items() if now - at >= ASK_TIMEOUT_S]:
            self.pending.pop(stale, None)
            del self.asked_at[stale]
        room = VERIFY_IN_FLIGHT - len(self.pending)
        batch = list(itertools.islice(self.waiting, max(room, 0)))
        for robot in batch:
            del self.waiting[robot]
            self.pending[robot] = {}
            self.asked_at[robot] = now
        return batch

    def done(self, robot: str, admitted: bool, now: float) -> None:
        """The answers about `robot` are in: admitted, or asked again after a doubling backoff."""
        self.pending.pop(robot, None)
        self.asked_at.pop(robot, None)
        if admitted:
            self.backoff.pop(robot, None)
            return
        wait = min(self.backoff.get(robot, VERIFY_RETRY_S / 2) * 2, VERIFY_RETRY_MAX_S)
        self.refuse(robot, now + wait, backoff=wait)

    def refuse(self, robot: str, until: float, backoff: float | None = None) -> None:
        """Ask about `robot` again no sooner than `until`. At most MAX_REFUSED robots are remembered
        (a flood of made-up ids must not grow memory); the longest refused are forgotten first, and
        a forgotten robot is simply asked again at its next event."""
        self.retry_at.pop(robot, None)  # re-inserted at the end: the dict keeps the order of refusals
        self.retry_at[robot] = until
        if backoff is not None:
            self.backoff[robot] = backoff
        while len(self.retry_at) > MAX_REFUSED:
            oldest = next(iter(self.retry_at))
            del self.retry_at[oldest]
            self.backoff.pop(oldest, None)


class PlantAnswers:
    """What each robot's plant answer says, remembered by the plant's content: reading a plant and
    taking its fingerprint costs milliseconds, and a shard of 1000 robots of one plant gets the same
    plant 1000 times. A hit still checks the answer's key, schema version and robot; the content is
    byte for byte one already read in full (`inbound.read`), so it passes the same checks."""

    def __init__(self) -> None:
        self.known: dict[bytes, tuple[str, str]] = {}  # msgpack of the plant → (fingerprint, name)

    def fingerprint(self, robot: str, sample: Sample, diagnostics: Diagnostics, now: float) -> tuple[str, str] | None:
        """(fingerprint, name) of the plant a reply gives, or None (said on diagnostics) if it is wrong."""
        try:
            message = messages.unpack(sample.payload)
            content = message.get("plant") if isinstance(message, dict) else None
            key = msgpack.packb(content, use_bin_type=True) if isinstance(content, dict) else None
            hit = self.known.get(key) if key is not None else None
            same = message.get("robot") == robot and message.get("v") == messages.SCHEMA_VERSION if hit else False
            if hit is not None and same and sample.key == keys.plant(robot):
                return hit
            reply = inbound.read(sample.key, sample.payload)
        except Rejected as exc:
            diagnostics.rejected(robot, exc, now)
            return None
        if not isinstance(reply, inbound.PlantReply):
            return None
        found = (plant_fingerprint(reply.plant), reply.plant.name)
        if key is not None and len(self.known) < MAX_PLANTS_KNOWN:
            self.known[key] = found
        return found


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class EstimatorAgent:
    def __init__(
        self,
        config: EstimatorConfig,
        bus: Bus,
        plant: Plant,
        saved: dict | None = None,
        rebuilt: str = "",
        say: Callable[[str], None] = _stderr,
    ) -> None:
        self.config = config
        self.say = say
        self.bus = bus
        self.plant = plant
        self.fingerprint = plant_fingerprint(plant)
        self.core = EstimatorCore(plant, config.stopping, config.mode, config.forgetting_rate)
        self.decoder = EventDecoder(plant)
        self.diagnostics = Diagnostics(bus, "estimator")
        self.checkpoint_path = checkpoint_path(config.state_dir, plant)
        self.writer = checkpoint.CheckpointWriter(self.checkpoint_path, self.fingerprint)
        self.checkpoints = checkpoint.CheckpointHealth(config.checkpoint_interval_s)  # written, or failing and why
        self.incoming: dict[str, list[bytes]] = {}  # per robot, event payloads waiting for tick
        self.rest: list[str] = []  # robots whose Π̃ and status go out at the next tick, after their μ
        self.cadence = RestCadence()
        self.pace = TickPace(config.publish_interval_s)  # the tick's work at most so often, however many messages come
        self.singles = NewsCadence()  # robots whose own estimate/mu is to go out
        self.decisions = NewsCadence()  # robots whose rule input is to ride in the batch
        self.batch_key = keys.shard_batch(config.shard)
        bus.declare(self.batch_key)
        self.routes: dict[str, Route] = {}
        if saved:
            self.core.restore(saved)
        self.admitted: set[str] = set(self.core.robots)
        self.admission = Admission()
        self.plants = PlantAnswers()
        self.wanted: set[str] = set(self.admitted)  # robots whose log to ask for what came after
        self.replayed_at: dict[str, float] = {}
        self.head_seen: dict[str, float] = {}
        self.published_at: dict[str, float] = {}  # per robot, when its latest μ went out
        self.spacing = Spacing()  # per robot, when its next μ may go (the publish interval)
        self.publish_seq: dict[str, int] = {}
        self.own_mu_seq: dict[str, int] = {}  # per robot, the seq of its latest μ on its own key
        self.mu_keys: dict[str, str] = {}  # per counted robot, its μ key
        self.next_checkpoint = 0.0
        self.now = 0.0
        self.rebuilt = rebuilt  # why the checkpoint was not used: told on each robot's diagnostics
        robots = list(config.robots) if config.robots else None
        self.ours = None if robots is None else frozenset(robots)
        self.owners = Owners()  # each robot's generator process, whose batch may carry its events
        self.batch_keys: set[str] = set()  # generators' batch keys subscribed to
        self.feeds = robots is None or len(robots) <= MAX_FEEDS  # a feed has a thread: many robots share callbacks
        for what in ("events", "events/head", "policy"):  # events and heads, thousands a second: read from feeds
            for key in keys.robot_pattern(robots, *what.split("/")):
                stream = what != "policy" and self.feeds
                bus.subscribe(key, history=what != "events", stream=stream, runs=what == "events")
        if robots is None:  # every generator's batches; a list learns its robots' generators from their tokens
            self._subscribe_batches(keys.generator_events(None))
        self.tokens: set[str] = set()
        for robot in robots or ():
            self._token(robot)
        for robot in sorted(self.admitted):
            self._accept(robot)
        self._look_up(sorted(self.admitted), 0.0)  # restored from the checkpoint: whose batches they come in

    def _token(self, robot: str) -> None:
        """Say on the network that this estimator counts `robot` (with '*': once it is admitted)."""
        if robot not in self.tokens:
            self.tokens.add(robot)
            self.bus.token(keys.alive(robot, "estimator"))

    def _accept(self, robot: str) -> None:
        """`robot` is admitted: its token; its event keys declared to the transport (`Bus.expect`),
        which then routes each of its events by a cached route; and, if it is counted, its estimates'
        publishers (`Bus.declare`), now rather than in the path of its first estimates."""
        self.admitted.add(robot)
        self._token(robot)
        self.bus.expect(keys.events(robot))
        self.bus.expect(keys.event_head(robot))
        if not self.core.track(robot).mismatch:
            for kind in ("mu", "pi_tilde", "status"):
                self.bus.declare(keys.estimate(Robot(robot), kind), latest=True)

    # -- input ---------------------------------------------------------------------------------
    def handle(self, sample: Sample, now: float) -> None:
        route = self.routes.get(sample.key)
        if route is not None and route.kind == "events":  # the hot path, once per run of events (`Sample.more`)
            target = route.target
            if isinstance(target, Generator):
                for payload in sample.payloads():
                    self._batch(target.id, payload, now)
                return
            waiting = self.incoming.get(target.id)  # type: ignore[union-attr]
            if waiting is None:
                waiting = self.incoming[target.id] = []  # type: ignore[union-attr]
            waiting.append(sample.payload)
            if sample.more:
                waiting.extend(sample.more)
            return
        self.now = now
        try:
            if route is None:
                route = self._route(sample.key)
            if route.kind == "events":  # its first: the route is known now, the hot path takes it
                self.handle(sample, now)
                return
            robot = route.robot
            message = inbound.read(sample.key, sample.payload)
            if isinstance(message, inbound.Head):
                if robot in self.admitted:
                    if self.core.note_head(robot, message.seq):
                        self.head_seen.setdefault(robot, now)
                else:
                    self._admit(robot, now)
            elif isinstance(message, inbound.Policy) and robot in self.admitted:
                self.core.note_policy(robot, message.version, message.disabled)
        except Rejected as exc:
            self.diagnostics.rejected(keys.robot_of(sample.key), exc, now)

    def _route(self, key: str) -> Route:
        if len(self.routes) >= MAX_ROUTES:
            self.routes.clear()
        route = self.routes[key] = keys.route(key)
        return route

    def _batch(self, gen: str, payload: bytes, now: float) -> None:
        """A generator's events of all its robots: each entry of a robot whose token names that generator
        waits for the tick beside its robot's one-robot messages, to be counted the same way. An entry for
        a robot the token gives to another generator is refused alone and counted (`wrong_generator`), as
        is an entry that is no robot's; a robot not known yet is looked up, and its events wait in its log."""
        try:
            batch = inbound.batch(gen, "events", payload)
        except Rejected as exc:  # the whole message: said on the diagnostics of no robot in particular
            self.diagnostics.rejected(keys.GENERATORS, exc, now)
            return
        ours = self.ours
        entries = batch.entries if ours is None else [e for e in batch.entries if e[0] in ours]
        sorted_ = self.owners.sort(gen, entries, now)
        for robot, refusal in (*batch.refused, *sorted_.refused):
            self.diagnostics.rejected(robot, refusal, now)
        incoming = self.incoming
        for robot, events in sorted_.counted:
            waiting = incoming.get(robot)
            if waiting is not None:
                waiting.append(events)
            else:
                incoming[robot] = [events]
        for robot in sorted_.unknown:
            if robot not in self.admitted:
                self._admit(robot, now)  # verification looks its token up
        self._look_up([r for r in sorted_.look_up if r in self.admitted], now)

    def _look_up(self, robots: list[str], now: float) -> None:
        """Ask the generator tokens of these robots, to learn whose batches carry them: one get for all
        of them when this estimator takes every robot, else one each (its rights name its robots)."""
        if not robots:
            return
        self.owners.asking(robots, now)
        if self.config.robots is None and len(robots) > 1:
            learned = functools.partial(self._learned, robots=robots)
            self.bus.alive_keys_request(keys.generator_tokens(None), learned, ALIVE_TIMEOUT_S)
            return
        for robot in robots:
            self.bus.alive_keys_request(
                keys.generator_tokens(robot), lambda found, r=robot: self._learned(found, [r]), ALIVE_TIMEOUT_S
            )

    def _learned(self, found: list[str], robots: list[str]) -> None:
        """Tokens found about `robots`: their generator processes, whose batch keys are declared to the
        transport (`Bus.expect`: routed by a cached route) and, for a shard of named robots, subscribed to."""
        self.owners.learn(found, robots)
        for robot in robots:
            gen = self.owners.of.get(robot)
            if gen is None or (self.ours is not None and robot not in self.ours):
                continue
            key = keys.generator_events(gen)
            self.bus.expect(key)
            if self.ours is not None:
                self._subscribe_batches(key)

    def _subscribe_batches(self, key: str) -> None:
        if key not in self.batch_keys:
            self.batch_keys.add(key)
            self.bus.subscribe(key, stream=self.feeds, runs=True)

    def _ingest(self, robot: str, payloads: list[bytes], now: float, trusted: bool) -> int:
        """Count a robot's event payloads, in order; each payload the parser refuses is reported.
        Returns how many events were counted."""
        decoded = self.decoder.decode(payloads, robot)
        for exc in decoded.rejected:
            self.diagnostics.rejected(robot, exc, now)
        if not decoded.columns.size:
            return 0
        result = self.core.ingest(robot, decoded.columns, trusted)
        self._took(robot, result, now, trusted)
        return result.accepted

    def _count_live(self, now: float) -> None:
        """The live events since the last tick: decoded robot by robot (each payload the parser refuses
        is reported), then counted for every robot at once (`EstimatorCore.ingest_tick`)."""
        incoming, self.incoming = self.incoming, {}
        items = []
        for robot, payloads in incoming.items():
            if robot not in self.admitted:
                detail = "its events wait in its log until it is verified (generator alive, plant ours)"
                self.diagnostics.report(robot, Reason.UNVERIFIED_ROBOT, detail, now)
                self._admit(robot, now)
                continue
            decoded = self.decoder.decode(payloads, robot)
            for exc in decoded.rejected:
                self.diagnostics.rejected(robot, exc, now)
            if decoded.columns.size:
                items.append((robot, decoded.columns))
        for robot, result in self.core.ingest_tick(items).items():
            self._took(robot, result, now, trusted=False)

    def _took(self, robot: str, result: Ingested, now: float, trusted: bool) -> None:
        for exc in result.refused:
            self.diagnostics.rejected(robot, exc, now)
        if result.repeats and not trusted and now - self.replayed_at.get(robot, -1e9) > REPLAY_OVERLAP_S:
            # live events a replay counted first are expected; other repeats are worth a count
            self.diagnostics.report(robot, Reason.SEQ_NOT_INCREASING, f"{result.repeats} events already counted", now)
        for gap in result.gaps:
            detail = f"seqs {gap.first}..{gap.last} declared lost ({gap.reason}); {gap.missing} never counted"
            self.diagnostics.report(robot, Reason.GAP, detail, now)
        for alarm in result.alarms:
            detail = (
                f"state {self.plant.state_names[alarm.state]}: G = {alarm.statistic:.1f} > {alarm.threshold:.1f} "
                f"over its last visits, at event {alarm.event_index}"
            )
            self.diagnostics.report(robot, Reason.DRIFT, detail, now)
        if result.behind:
            self.wanted.add(robot)

    # -- admission -----------------------------------------------------------------------------
    def _admit(self, robot: str, now: float) -> None:
        """Queue a robot not counted yet for verification (its generator alive, its plant ours)."""
        if len(self.admitted) >= MAX_ROBOTS and robot not in self.admission.pending:
            if now >= self.admission.retry_at.get(robot, 0.0):
                detail = f"this estimator counts {MAX_ROBOTS} robots"
                self.diagnostics.report(robot, Reason.TOO_MANY_ROBOTS, detail, now)
                self.admission.refuse(robot, now + VERIFY_RETRY_MAX_S)
            return
        self.admission.want(robot, now)

    def _verify(self, now: float) -> float:
        """Ask about the queued robots, up to VERIFY_IN_FLIGHT at once: one liveliness get for all of
        them when this estimator takes every robot ('*': its rights cover `lmid/*/alive/**`), else one
        per robot; and one plant get per robot. The tokens found also say which generator process
        serves each robot (`protocol.owners`). Returns the seconds until it should look again."""
        batch = self.admission.start(now)
        if not batch:
            return VERIFY_POLL_S if self.admission.waiting else 0.1
        self.owners.asking(batch, now)
        if self.config.robots is None and len(batch) > 1:
            asked = list(batch)

            def alive_all(found: list[str]) -> None:
                self._learned(found, asked)
                alive = {keys.robot_of(key) for key in found}
                for robot in asked:
                    self._answered(robot, "alive", robot in alive)

            self.bus.alive_keys_request(keys.generator_tokens(None), alive_all, ALIVE_TIMEOUT_S)
        else:
            for robot in batch:

                def alive_one(found: list[str], r: str = robot) -> None:
                    self._learned(found, [r])
                    self._answered(r, "alive", bool(found))

                self.bus.alive_keys_request(keys.generator_tokens(robot), alive_one, ALIVE_TIMEOUT_S)
        for robot in batch:
            answered = lambda replies, r=robot: self._answered(r, "plant", replies)  # noqa: E731
            self.bus.request(keys.plant(robot), answered, ALIVE_TIMEOUT_S)
        return 0.1

    def _answered(self, robot: str, what: str, answer: object) -> None:
        answers = self.admission.pending.get(robot)
        if answers is None:
            return  # given up on, and asked again: the newer answers decide
        answers[what] = answer
        if "alive" in answers and "plant" in answers:
            self._verdict(robot, answers)

    def _verdict(self, robot: str, answers: dict[str, object]) -> None:
        now = self.now
        replies: list[Sample] = answers["plant"]  # type: ignore[assignment]
        theirs = [t for t in (self.plants.fingerprint(robot, s, self.diagnostics, now) for s in replies) if t]
        self.admission.done(robot, bool(answers["alive"] and theirs), now)
        if answers["alive"] and theirs:
            other = next((name for fingerprint, name in theirs if fingerprint != self.fingerprint), None)
            track = self.core.track(robot)  # a track at once: `_replay` asks the log of tracked robots only
            if other is not None:
                detail = f"robot runs plant {other!r}, this estimator {self.plant.name!r}; counting nothing"
                track.mismatch = detail
                self.diagnostics.report(robot, Reason.PLANT_MISMATCH, detail, now)
            self._accept(robot)
            self.wanted.add(robot)  # from its first seq: the log has everything
            if self.rebuilt:
                self.diagnostics.report(robot, Reason.CHECKPOINT, f"recounted from the event log: {self.rebuilt}", now)
            return
        missing = "its event generator is not alive" if not answers["alive"] else "its plant queryable did not answer"
        self.diagnostics.report(robot, Reason.UNVERIFIED_ROBOT, f"not counted yet: {missing}", now)

    # -- replays -------------------------------------------------------------------------------
    def _replay(self, now: float) -> None:
        """Ask each robot that is behind for the next page of its log, as `estimator.catchup` allows
        (one page in flight per robot, back-off after empty pages, a bounded number of robots at once)."""
        for robot in list(self.wanted):
            track = self.core.robots.get(robot)
            if track is None or track.mismatch:
                self.wanted.discard(robot)
                continue
            page = self.core.catchup.page(robot, track.last_seq, now)
            if page is None:
                continue
            self.wanted.discard(robot)
            selector = f"{keys.event_log(robot)}?after={page.after};limit={page.limit}"
            done = lambda replies, r=robot: self._replayed(r, replies)  # noqa: E731
            self.bus.request(selector, done, timeout_s=catchup.PAGE_TIMEOUT_S)

    def _replayed(self, robot: str, replies: list[Sample]) -> None:
        """A page of the log: policy records, declared gaps and events, counted in order; then what
        `estimator.catchup` makes of it (the next page, later, or a head the log does not bear out)."""
        now = self.now
        self.replayed_at[robot] = now
        brought = 0  # seqs this page let us count or skip: progress, whatever the live stream did meanwhile
        for sample in replies:
            if inbound.is_array(sample.payload):
                brought += self._ingest(robot, [sample.payload], now, trusted=True)
                continue
            try:
                item = inbound.log_item(robot, sample.payload)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)
                continue
            if isinstance(item, inbound.Gap):
                result = self.core.declare_gap(robot, item.first, item.last, item.reason)
                brought += result.accepted + sum(g.missing for g in result.gaps)
                self._took(robot, result, now, True)
            elif isinstance(item, inbound.PolicyAck):
                try:
                    self.core.note_policy(robot, item.version, item.disabled)
                except Rejected as exc:
                    self.diagnostics.rejected(robot, exc, now)
            else:
                brought += self._ingest(robot, [sample.payload], now, trusted=True)
        sequence = self.core.robots[robot].sequence
        verdict = self.core.catchup.answered(
            robot, now, replies=len(replies), brought=brought, behind=sequence.behind, held=bool(sequence.held),
            claimed=sequence.claimed,
        )  # fmt: skip
        if verdict is catchup.Verdict.DROP_HEAD:
            head = self.core.drop_head(robot)
            detail = (
                f"a head said seq {head}, but the log gives nothing after {sequence.last_seq} and the generator's "
                f"latest head says {sequence.announced}: dropped"
            )
            self.diagnostics.report(robot, Reason.HEAD_NOT_IN_LOG, detail, now)
        elif verdict is not catchup.Verdict.CAUGHT_UP:
            self.wanted.add(robot)  # the next page at once, or after the back-off

    def _behind(self, now: float) -> None:
        """Say which robots stay behind while their generator answers, and ask about the generators
        not heard from (`estimator.catchup`)."""
        for effect in self.core.sweep_behind(now):
            robot = effect.robot
            if isinstance(effect, catchup.Stalled):
                sequence = self.core.robots[robot].sequence
                detail = (
                    f"behind for {effect.behind_s:.0f} s: counted up to seq {sequence.last_seq}, its head says "
                    f"{sequence.head_seq}, {len(sequence.held)} held; its generator answered {effect.heard_s:.1f} s ago"
                )
                self.diagnostics.report(robot, Reason.BEHIND, detail, now)
            else:
                answer = lambda alive, r=robot: self.core.catchup.alive(r, alive, self.now)  # noqa: E731
                self.bus.alive_request(keys.alive(robot, "eventgen"), answer, ALIVE_TIMEOUT_S)

    # -- output --------------------------------------------------------------------------------
    def tick(self, now: float) -> float:
        """The tick's work, when `TickPace` says; the seconds until it should be called again."""
        waiting = self.pace.wait_s(now, bool(self.incoming))
        return waiting if waiting else self._work(now)

    def _work(self, now: float) -> float:
        self.now = now
        self._finish()  # the rest of the last estimates, before any new event changes the counts
        if self.incoming:
            self._count_live(now)
        wait = min(0.1, self._verify(now))
        for robot, seen_at in list(self.head_seen.items()):
            if now - seen_at >= HEAD_GRACE_S:
                del self.head_seen[robot]
                if self.core.robots[robot].sequence.behind:
                    self.core.catchup.heard(robot, seen_at)  # a head is the generator's heartbeat
                    self.wanted.add(robot)
            else:
                wait = min(wait, HEAD_GRACE_S)
        if self.wanted:
            self._replay(now)
            if self.wanted:
                wait = min(wait, catchup.RETRY_S)
        self._behind(now)
        wait = min(wait, self._publish_news(now))
        self._checkpointed(now)
        if now >= self.next_checkpoint and self.checkpoints.due(now):
            started = time.thread_time()
            self.writer.submit(self.core.state())
            cost = time.thread_time() - started
            self.next_checkpoint = now + checkpoint.next_checkpoint_in(self.config.checkpoint_interval_s, cost)
        wait = min(wait, self.diagnostics.flush(now))
        return min(wait, REST_DELAY_S) if self.rest else wait

    def _checkpointed(self, now: float) -> None:
        """What the checkpoint writes finished since the last tick came to: a first failure is said in one
        line and on every robot's diagnostics, a success after failures in one line; either way every
        robot's status goes out again, with the flag (`CheckpointHealth.status`)."""
        for error in self.writer.outcomes():
            if error is None:
                lasted = self.checkpoints.written(now)
                if lasted is None:
                    continue
                self.say(f"lmid estimator: checkpoint {self.checkpoint_path} written again, after {lasted:.1f} s")
            else:
                if not self.checkpoints.failed(error, now):
                    continue
                detail = (
                    f"cannot write checkpoint {self.checkpoint_path} ({error}): estimating on, trying again within "
                    f"{checkpoint.CHECKPOINT_RETRY_MOST_S:g} s; a restart now recounts from the event logs what came "
                    "after the last checkpoint written"
                )
                self.say(f"lmid estimator: {detail}")
                for robot, track in self.core.robots.items():
                    if not track.mismatch:
                        self.diagnostics.report(robot, Reason.CHECKPOINT, detail, now)
            for robot, track in self.core.robots.items():  # the flag set or cleared in every robot's status
                if not track.mismatch:
                    self.core.changed[robot] = None

    def _publish_news(self, now: float) -> float:
        """One batch for every robot with news (each as its `Spacing` allows), computed in
        one stacked solve; in it, the rule input of the robots the decision cadence picks; beside it, the
        per-robot μ the single cadence picks (`estimator.cadence`); then the robots whose Π̃ and status
        are due, for the next tick. Returns the seconds until more may be due."""
        later: dict[str, None] = {}
        ready: list[str] = []
        wait = 0.1
        for robot in self.core.take_news():
            due = self.spacing.at(robot)
            if now >= due:
                ready.append(robot)
            else:
                later[robot] = None
                wait = min(wait, due - now)
                self.pace.wake_at(due)  # its μ goes out when its interval allows, not a tick later
        self.core.keep_news(later)
        self.singles.news(ready)
        self.decisions.news(ready)
        every = robot_mu_interval_s(len(self.core.robots), self.config.publish_interval_s)
        self._publish_batch(
            ready, self.singles.due(now, every), self.decisions.due(now, DECIDE_INTERVAL_S, DECIDE_MOST), now
        )
        self.rest += self.cadence.due(now, skip=later)  # a robot with unpublished news waits for its μ
        for waiting in (self.cadence.next_due_s(), self.singles.next_due_s(now)):
            wait = wait if waiting is None else min(wait, waiting)
        waiting = self.decisions.next_due_s(now)
        return wait if waiting is None else min(wait, waiting)

    def _publish_batch(self, news: list[str], single: list[str], decide: list[str], now: float) -> None:
        """Publish the batch of the robots with news and of those due their own μ (`single`) or their rule
        input (`decide`), one message per BATCH_ROBOTS; and the per-robot μ of those in `single`, from it.
        An estimate's seq is the clock in ms (or one more than the last), so it rises across restarts."""
        robots = list(dict.fromkeys([*news, *single, *decide]))
        if not robots:
            return
        seqs = [max(self.publish_seq.get(r, 0) + 1, int(now * 1000)) for r in robots]
        single_set = set(single)
        for batch in self.core.estimate_batches(self.config.shard, robots, seqs, set(decide), now):
            for k, robot in enumerate(batch.robots):  # the small messages first: they are sooner out
                if robot in single_set:
                    key = self.mu_keys.get(robot)
                    if key is None:
                        key = self.mu_keys[robot] = keys.estimate(Robot(robot), "mu")
                    self.bus.publish(key, messages.encode("mu", batches.mu_fields(batch, k)), latest=True)
            self.bus.publish(self.batch_key, batches.encode(batch))
        for robot, seq in zip(robots, seqs, strict=True):
            self.publish_seq[robot] = seq
            self.published_at[robot] = now
            self.spacing.sent(robot, now, self.config.publish_interval_s)
            if robot in single_set:  # its own μ went out: its Π̃ and status may follow with that seq
                self.own_mu_seq[robot] = seq
                self.cadence.stale(robot)

    def _finish(self) -> None:
        """Π̃ and the status of the robots the cadence picked, with the seq and time of their own latest μ,
        so that on a robot's keys μ, Π̃ and status of one publication share its seq and counts. A robot
        whose latest batch entry came after its own μ (its μ is rate-limited, the batch is not) is given
        its own μ again, at its own rate, which marks it again. The cadence is told their CPU time, its budget."""
        rest, self.rest = self.rest, []
        if not rest:
            return
        started = time.thread_time()
        for robot in rest:
            if self.own_mu_seq.get(robot) != self.publish_seq[robot]:
                self.singles.news([robot])  # its own μ goes out again at its own rate, and marks it then
                continue
            target = Robot(robot)
            stream = self.core.rest_stream(target, self.publish_seq[robot], self.published_at[robot])
            for kind, fields in stream:
                if kind == "status":
                    fields.update(self.checkpoints.status(self.now))
                self.bus.publish(keys.estimate(target, kind), messages.encode(kind, fields), latest=True)
        self.cadence.spent(time.thread_time() - started)

    def close(self, now: float) -> None:
        """Count what has come, and publish every estimate not out yet, whatever the rate limits."""
        self._work(now)
        self._finish()
        news = self.core.take_news()
        self.singles.news(news)
        self.decisions.news(news)
        waiting = self.cadence.take_all()  # Π̃ and status not out yet: their own μ goes out again with them
        behind = [r for r in waiting if self.own_mu_seq.get(r) != self.publish_seq.get(r)]
        decide = self.decisions.take_all()
        final = list(dict.fromkeys([*news, *self.singles.take_all(), *behind, *decide]))
        self._publish_batch(news, final, decide, now)  # every robot of the last batch on its own keys too
        self.rest += list(dict.fromkeys([*waiting, *self.cadence.take_all()]))
        self._finish()
        self.diagnostics.flush(now + 1.0)
        error = self.writer.close(self.core.state())
        if error is not None:
            self.say(
                f"lmid estimator: cannot write the final checkpoint {self.checkpoint_path} ({error}): the next "
                "start restores the last one written and recounts the rest from the event logs"
            )


def checkpoint_path(state_dir: Path, plant: Plant) -> Path:
    return state_dir / f"estimator-{plant.name}.ckpt"


def open_state(
    config: EstimatorConfig, plant: Plant, say: Callable[[str], None]
) -> tuple[DirectoryLock, dict | None, str]:
    """Lock the state dir for this estimator and read its checkpoint; a bad one (or `--rebuild`) is
    moved aside, said in one line, and the estimator starts from nothing, to recount from the logs.
    Returns the lock, the saved state, and why it was not used (empty if it was, or there was none)."""
    try:
        config.state_dir.mkdir(parents=True, exist_ok=True)
        lock = DirectoryLock(config.state_dir / "estimator.lock", f"state dir {config.state_dir}")
    except Locked as exc:
        raise InputError(f"{exc}: only one estimator may use a state dir") from None
    except OSError as exc:
        raise InputError(f"cannot use state dir {config.state_dir}: {exc.strerror or exc}") from None
    path = checkpoint_path(config.state_dir, plant)
    try:
        fingerprint = plant_fingerprint(plant)  # a robot the checkpoint has that `config.robots` lacks refuses it
        saved = None if config.rebuild else checkpoint.load(path, plant, fingerprint, config.stopping, config.robots)
    except checkpoint.CheckpointError as exc:
        aside = _move_aside(path)
        say(f"lmid estimator: {exc}; moved it to {aside.name} and recounting from the event logs")
        return lock, None, str(exc)
    if config.rebuild and path.exists():
        aside = _move_aside(path)
        say(f"lmid estimator: --rebuild: moved {path.name} to {aside.name}; recounting from the event logs")
        return lock, None, "--rebuild"
    return lock, saved, ""


def _move_aside(path: Path) -> Path:
    aside = path.with_name(f"{path.name}.bad-{time.strftime('%Y%m%dT%H%M%S')}")
    shutil.move(path, aside)
    return aside


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid estimator", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument("--state-dir", type=Path, default=Path("lmid-state"), help="checkpoint folder")
    parser.add_argument(
        "--shard", default="default", help="this shard's name: its batches go out on lmid/shard/<shard>/estimate/batch"
    )
    parser.add_argument(
        "--publish-interval-s",
        type=float,
        default=0.005,
        help="a robot's estimates go out once per interval on average (never two within half of one), "
        "and ticks without events at most this often",
    )
    parser.add_argument(
        "--checkpoint-interval-s", type=float, default=1.0, help="at least this often (at most 2 %% of the CPU)"
    )
    parser.add_argument(
        "--mode",
        default="cumulative",
        help="estimator mode: cumulative (the paper's, default), forgetting, or pf (particle-filter smoothing)",
    )
    parser.add_argument("--forgetting-rate", type=float, default=0.99, help="λ of the forgetting mode")
    parser.add_argument("--epsilon", type=float, default=0.05, help="stopping rule 1 error bound")
    parser.add_argument("--lambda", dest="lam", type=float, default=0.05, help="stopping rule 1 risk")
    parser.add_argument("--eta", type=float, default=0.01, help="stopping rule 2 tolerance")
    parser.add_argument(
        "--rebuild", action="store_true", help="ignore the checkpoint (moved aside) and recount from the event logs"
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> EstimatorConfig:
    return EstimatorConfig(
        robots=parse_selection(args.robots),
        state_dir=args.state_dir,
        plant=args.plant,
        publish_interval_s=args.publish_interval_s,
        checkpoint_interval_s=args.checkpoint_interval_s,
        stopping=StoppingConfig(args.epsilon, args.lam, args.eta),
        mode=args.mode,
        forgetting_rate=args.forgetting_rate,
        duration_s=args.duration_s,
        rebuild=args.rebuild,
        shard=args.shard,
    )


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    if not compiled_available() and parser_name() == "python" and "LMID_EVENT_PARSER" not in os.environ:
        print(
            "lmid estimator: notice: the compiled event parser was not built (no C compiler at install); "
            "using the pure-Python one, which counts the same at a few times the CPU per event",
            file=sys.stderr,
            flush=True,
        )
    lock, saved, rebuilt = open_state(config, plant, lambda line: print(line, file=sys.stderr, flush=True))
    ready = f"lmid estimator: ready, {len(config.robots or ()) or 'all'} robot(s), mode {config.mode}"
    make = lambda bus: EstimatorAgent(config, bus, plant, saved, rebuilt)  # noqa: E731 - one line is clearer
    try:
        return run_agent(args, config.duration_s, make, ready)
    finally:
        lock.close()
