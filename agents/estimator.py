"""`lmid estimator`: identifies Π̃ and μ for many robots and publishes the estimates.

It subscribes to the events of `--robots` (a list, or '*' for every robot), counts each event
exactly once (`estimator.service`), and publishes, at most every `--publish-interval-s` per robot,
`lmid/<robot>/estimate/{pi_tilde,mu,status}`, plus the pooled `lmid/fleet/estimate/<plant>/...`.
μ, which the supervisor waits on, goes out at once; Π̃ and the status follow at the next tick, at
most 1 ms later and before any new event is counted, so that on a busy machine the CPU first goes
to delivering μ (on this 2-core VM the event → μ p99 fell from 4.0–9.0 to 3.5–4.7 ms).

Nothing is lost or counted twice:
- a checkpoint (`--state-dir`) is written atomically every `--checkpoint-interval-s` and on exit;
  after a kill -9 the estimator restores it and asks each robot's log for what came after;
- a gap in seq, or an `events/head` ahead of what was counted (after a router restart, or on a
  late start), makes it fetch the missing events from the log; duplicates are refused by seq.
Before counting a robot's first event it gets `lmid/<robot>/plant`; a robot with another plant
model is reported on diagnostics and nothing of it is counted.
"""

from __future__ import annotations

import argparse
import operator
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from agents.bus import Bus, Sample
from agents.parsing import Parser
from agents.runtime import Diagnostics, add_zenoh_flags, parse_selection, run_agent
from estimator import checkpoint
from estimator.modes import MODES
from estimator.service import EstimatorCore
from estimator.stopping import StoppingConfig
from protocol import keys, messages
from protocol.errors import InputError, PlantError
from protocol.event_columns import ColumnDecoder, EventColumns
from protocol.plant import Plant
from protocol.plant_io import load_plant, plant_fingerprint, plant_from_mapping

REPLAY_LIMIT = 100_000
REPLAY_RETRY_S = 0.5
HEAD_GRACE_S = 0.3  # a head ahead of the count may just mean events in flight: replay only if it persists
STATUS_INTERVAL_S = 0.1
MAX_ROUTES = 100_000  # keys whose (robot, kind) is remembered
KeyOf = Callable[[str, str], str]  # (robot or fleet name, kind) → key
REST_DELAY_S = 0.001  # μ leaves first; the rest of an estimate waits this long, the CPU left to deliver μ
FLEET_INTERVAL_S = 1.0  # the pooled estimate is a summary: once a second keeps it off the hot path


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

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        if self.publish_interval_s < 0 or self.checkpoint_interval_s <= 0:
            raise InputError("intervals must be positive")
        if self.mode not in MODES:
            raise InputError(f"{self.mode!r} is not an estimator mode; choose one of {MODES}")
        if not 0.0 < self.forgetting_rate <= 1.0:
            raise InputError(f"--forgetting-rate must lie in (0, 1], got {self.forgetting_rate}")


class EstimatorAgent:
    def __init__(self, config: EstimatorConfig, bus: Bus, plant: Plant) -> None:
        self.config = config
        self.bus = bus
        self.plant = plant
        self.fingerprint = plant_fingerprint(plant)
        self.core = EstimatorCore(plant, config.stopping, config.mode, config.forgetting_rate)
        self.parser = ColumnDecoder(plant)
        self.diagnostics = Diagnostics(bus, "estimator")
        self.checkpoint_path = config.state_dir / f"estimator-{plant.name}.ckpt"
        saved = checkpoint.load(self.checkpoint_path, self.fingerprint)
        self.writer = checkpoint.CheckpointWriter(self.checkpoint_path, self.fingerprint)
        self.incoming: dict[str, list[bytes]] = {}  # per events key, payloads waiting for tick
        self.rest: list[tuple[str, KeyOf, Iterator[tuple[str, dict]]]] = []  # estimates' messages after μ, in order
        self.routes: dict[str, tuple[str, str]] = {}
        if saved:
            self.core.restore(saved)
        self.verified: set[str] = set(self.core.robots)
        self.wanted: dict[str, int] = {r: t.last_seq for r, t in self.core.robots.items()}
        self.replay_at: dict[str, float] = {}
        self.head_seen: dict[str, tuple[int, float]] = {}
        self.published_at: dict[str, float] = {}
        self.publish_seq: dict[str, int] = {}
        self.status_at: dict[str, float] = {}
        self.status_stale: set[str] = set()
        self.next_checkpoint = 0.0
        self.next_fleet = 0.0
        self.fleet_changed = False
        robots = list(config.robots) if config.robots else None
        for what in ("events", "events/head", "policy"):
            for key in keys.robot_pattern(robots, *what.split("/")):
                bus.subscribe(key, history=what != "events", stream=what == "events")
        for robot in robots or ():
            bus.token(keys.alive(robot, "estimator"))

    # -- input ---------------------------------------------------------------------------------
    def handle(self, sample: Sample, now: float) -> None:
        waiting = self.incoming.get(sample.key)
        if waiting is not None:  # the hot path, once per event: more events of a key already waiting
            waiting.append(sample.payload)
            return
        route = self.routes.get(sample.key)
        if route is None:  # (robot, kind) of a key, remembered: a key's first sample in every tick comes here
            if len(self.routes) >= MAX_ROUTES:
                self.routes.clear()
            route = self.routes[sample.key] = (keys.robot_of(sample.key), sample.key.split("/", 2)[2])
        robot, kind = route
        try:
            if kind == "events":  # parsed and counted in tick, in one batch with the rest of the drained inbox
                self.incoming[sample.key] = [sample.payload]
            elif kind == "events/head":
                head = messages.decode("head", sample.payload)
                if self.core.note_head(head["robot"], head["seq"]) is not None:
                    self.head_seen.setdefault(head["robot"], (head["seq"], now))
            elif kind == "policy":
                policy = messages.decode("policy", sample.payload)
                self.core.note_policy(policy["robot"], policy["version"], policy["disabled"])
        except messages.DecodeError as exc:
            self.diagnostics.report(robot, exc.reason, exc.detail, now)
        except ValueError as exc:
            reason, _, detail = str(exc).partition(": ")
            self.diagnostics.report(robot, reason, detail, now)

    def _ingest(self, robot: str, payloads: list[bytes], now: float, replayed: bool) -> None:
        """Count a robot's event payloads, in order. The common case, every payload plain and valid,
        is one pass of the compiled parser (`protocol.event_columns`); otherwise each payload goes on
        its own, and one the parser refuses takes the reference decoder, which names what is wrong.
        A malformed payload, or one naming another robot, is refused whole."""
        columns = self.parser.decode(payloads, robot)
        if columns is not None:
            self._events(robot, columns, now, replayed)
            return
        parsed: list[EventColumns] = []  # the valid payloads since the last refused one, counted together
        for payload in payloads:
            columns = self.parser.decode([payload], robot)
            if columns is not None:
                parsed.append(columns)
                continue
            if parsed:
                self._events(robot, EventColumns.joined(parsed), now, replayed)
                parsed = []
            try:
                decoded = messages.decode_many("event", payload)
            except messages.DecodeError as exc:
                self.diagnostics.report(robot, exc.reason, exc.detail, now)
                continue
            if _all_of(robot, decoded):
                self._events(robot, decoded, now, replayed)
            else:
                self.diagnostics.report(robot, "wrong_robot", f"events of another robot on {keys.events(robot)}", now)
        if parsed:
            self._events(robot, EventColumns.joined(parsed), now, replayed)

    def _events(self, robot: str, events: EventColumns | list[dict], now: float, replayed: bool) -> None:
        """Count events that all name `robot`: parsed columns, or maps that the core checks one by one."""
        if robot not in self.verified:
            self._verify(robot, now)
        if isinstance(events, EventColumns):
            result = self.core.ingest_columns(robot, events)
        else:
            result = self.core.ingest(events, robot)
        for name, reason, detail in result.rejected:
            if not (replayed and reason == "seq_not_increasing"):  # replays overlap by design
                self.diagnostics.report(name, reason, detail, now)
        self.wanted.update(result.gaps)
        for name, alarm in result.alarms:
            detail = (
                f"state {self.plant.state_names[alarm.state]}: G = {alarm.statistic:.1f} > {alarm.threshold:.1f} "
                f"over its last visits, at event {alarm.event_index}"
            )
            self.diagnostics.report(name, "drift", detail, now)
        if result.accepted:
            self.fleet_changed = True

    def _verify(self, robot: str, now: float) -> None:
        """Compare the robot's plant with ours; a mismatch stops all counting for that robot."""
        self.verified.add(robot)
        try:
            keys.check_id(robot)
        except keys.KeyExprError:
            return
        for sample in self.bus.get(keys.plant(robot), timeout_s=1.0):
            try:
                theirs = plant_from_mapping(messages.decode("plant", sample.payload)["plant"], source=robot)
            except (messages.DecodeError, PlantError) as exc:
                self.diagnostics.report(robot, "bad_plant", str(exc), now)
                continue
            if plant_fingerprint(theirs) != self.fingerprint:
                detail = f"robot runs plant {theirs.name!r}, this estimator {self.plant.name!r}; counting nothing"
                self.core.track(robot).mismatch = detail
                self.diagnostics.report(robot, "plant_mismatch", detail, now)

    def _replay(self, now: float) -> None:
        """Fetch what each robot's log has after the last counted seq; retry at most every 0.5 s."""
        for robot, after in list(self.wanted.items()):
            if now < self.replay_at.get(robot, 0.0):
                continue
            del self.wanted[robot]
            self.replay_at[robot] = now + REPLAY_RETRY_S
            selector = f"{keys.event_log(robot)}?after={after};limit={REPLAY_LIMIT}"
            for sample in self.bus.get(selector, timeout_s=2.0):
                self._ingest(robot, [sample.payload], now, replayed=True)

    # -- output --------------------------------------------------------------------------------
    def tick(self, now: float) -> float:
        self._finish()  # the rest of the last estimates, before any new event changes the counts
        if self.incoming:
            incoming, self.incoming = self.incoming, {}
            for key, payloads in incoming.items():
                self._ingest(keys.robot_of(key), payloads, now, replayed=False)
        wait = 0.1
        for robot, (seq, seen_at) in list(self.head_seen.items()):
            if now - seen_at >= HEAD_GRACE_S:
                del self.head_seen[robot]
                if self.core.robots[robot].last_seq < seq:
                    self.wanted[robot] = self.core.robots[robot].last_seq
            else:
                wait = min(wait, HEAD_GRACE_S)
        if self.wanted:
            self._replay(now)
        for robot, track in self.core.robots.items():
            if track.mismatch or not (track.changed or robot in self.status_stale):
                continue
            due = self.published_at.get(robot, 0.0) + self.config.publish_interval_s
            status_due = self.status_at.get(robot, 0.0) + STATUS_INTERVAL_S
            if (track.changed and now >= due) or (robot in self.status_stale and now >= status_due):
                with_status = now >= status_due
                self._publish(robot, keys.estimate, now, with_status)
                if track.changed:  # only news is rate-limited: a status on its timer must not hold back the next μ
                    self.published_at[robot] = now
                track.changed = False
                if with_status:
                    self.status_at[robot] = now
                    self.status_stale.discard(robot)
                else:
                    self.status_stale.add(robot)
            wait = min(wait, max(0.0, (due if track.changed else status_due) - now))
        if self.fleet_changed and now >= self.next_fleet and self.core.robots:
            self._publish(self.plant.name, keys.fleet_estimate, now)
            self.fleet_changed = False
            self.next_fleet = now + FLEET_INTERVAL_S
        if now >= self.next_checkpoint:
            self._checkpoint()
            self.next_checkpoint = now + self.config.checkpoint_interval_s
        return min(wait, REST_DELAY_S) if self.rest else wait

    def _publish(self, name: str, key_of: KeyOf, now: float, status: bool = True) -> None:
        """Publish μ now and the rest of the estimate (Π̃, status) at the next tick."""
        seq = self.publish_seq.get(name, 0) + 1
        self.publish_seq[name] = seq
        stream = self.core.message_stream(name, seq, now, status)
        kind, fields = next(stream)
        self.bus.publish(key_of(name, kind), messages.encode(kind, fields), latest=True)
        self.rest.append((name, key_of, stream))

    def _finish(self) -> None:
        rest, self.rest = self.rest, []
        for name, key_of, stream in rest:
            for kind, fields in stream:
                self.bus.publish(key_of(name, kind), messages.encode(kind, fields), latest=True)

    def _checkpoint(self) -> None:
        self.writer.submit(self.core.state())

    def close(self, now: float) -> None:
        if self.incoming:
            self.tick(now)
        self._finish()
        self.writer.close(self.core.state())


_ROBOT = operator.itemgetter("robot")


def _all_of(robot: str, events: list[dict]) -> bool:
    """Whether every event names `robot`."""
    return set(map(_ROBOT, events)) <= {robot}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid estimator", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument("--state-dir", type=Path, default=Path("lmid-state"), help="checkpoint folder")
    parser.add_argument("--publish-interval-s", type=float, default=0.005, help="min time between estimates")
    parser.add_argument("--checkpoint-interval-s", type=float, default=1.0)
    parser.add_argument(
        "--mode",
        default="cumulative",
        help="estimator mode: cumulative (the paper's, default), forgetting, or pf (particle-filter smoothing)",
    )
    parser.add_argument("--forgetting-rate", type=float, default=0.99, help="λ of the forgetting mode")
    parser.add_argument("--epsilon", type=float, default=0.05, help="stopping rule 1 error bound")
    parser.add_argument("--lambda", dest="lam", type=float, default=0.05, help="stopping rule 1 risk")
    parser.add_argument("--eta", type=float, default=0.01, help="stopping rule 2 tolerance")
    parser.add_argument("--duration-s", type=float, help="stop after this many seconds")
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
    )


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    ready = f"lmid estimator: ready, {len(config.robots or ()) or 'all'} robot(s), mode {config.mode}"
    return run_agent(args, config.duration_s, lambda bus: EstimatorAgent(config, bus, plant), ready)
