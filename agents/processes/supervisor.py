"""`lmid supervisor`: keeps every robot under the language-measure-optimal policy.

It subscribes to the estimator shards' batches, `lmid/shard/<shard>/estimate/batch`, which carry
each robot's rule input (evidence, segments, counts, π̃) at least twice a second, and to each robot's
own `lmid/<robot>/estimate/pi_tilde` (a shard that publishes no batches, or any other publisher:
a mixed fleet works; an estimate without evidence is decided by the point-estimate rule). A batch
entry for a robot the shard does not own is refused, counted as "wrong_robot" on the robot's
diagnostics (`supervisor.owners`: the fleet file's assignment, `--shard NAME=R1,R2`, or else the
first shard to speak for a robot). The newest estimate of a robot wins, whichever way it came (its
seq, the estimator's clock in ms). It synthesises the optimal policy for each new estimate
(`supervisor.service`), and publishes a new version on `lmid/<robot>/policy` only when the disabled
set or the probes in force change, and again every 2 s until the robot acknowledges it on
`policy/active` (a put that falls in a network partition is lost for good). On start it reads those
acknowledgements, so a restarted supervisor continues their version numbers.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds
from agents.common.runtime import Diagnostics, add_zenoh_flags, parse_selection, run_agent
from protocol import inbound, keys, messages
from protocol.errors import InputError, Reason, Rejected
from protocol.plant import Plant
from protocol.plant_io import load_plant
from supervisor.explore import ExploreConfig
from supervisor.freshness import Freshness
from supervisor.owners import ShardOwners
from supervisor.service import DEFAULT_CONFIDENCE, SupervisorCore

MAX_ROBOTS = 10_000  # robots one supervisor serves
BATCH_PREFIX = f"{keys.ROOT}/{keys.SHARD}/"


@dataclass(frozen=True)
class SupervisorConfig:
    robots: tuple[str, ...] | None
    plant: str = "pioneer-2at"
    min_events: int | None = None
    confidence: float = DEFAULT_CONFIDENCE
    duration_s: float | None = None
    explore: ExploreConfig | None = None
    shards: tuple[tuple[str, tuple[str, ...]], ...] | None = None  # the fleet file's (shard, robots)

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        for shard, robots in self.shards or ():
            keys.check_name(shard)
            for robot in robots:
                keys.check_id(robot)
        if not 0.0 <= self.confidence < 1.0:
            raise InputError(f"--confidence must lie in [0, 1), got {self.confidence}")
        if self.min_events is not None and self.min_events < 0:
            raise InputError(f"--min-events must be >= 0, got {self.min_events}")


class SupervisorAgent:
    def __init__(self, config: SupervisorConfig, bus: Bus, plant: Plant) -> None:
        self.bus = bus
        self.core = SupervisorCore(plant, config.min_events, config.confidence, explore=config.explore)
        self.diagnostics = Diagnostics(bus, "supervisor")
        self.freshness = Freshness()  # which estimates are news, whatever the estimators' clocks
        self.pending: dict[str, inbound.PiTildeEstimate] = {}
        self.robots = set(config.robots) if config.robots else None
        self.owners = ShardOwners(config.shards)
        robots = list(config.robots) if config.robots else None
        for key in keys.robot_pattern(robots, "policy", "active"):
            for sample in bus.get(key):
                self._resume(sample)
        for key in keys.robot_pattern(robots, "estimate", "pi_tilde"):
            bus.subscribe(key, history=True)
        for key in keys.shard_pattern(None if config.shards is None else [s for s, _ in config.shards]):
            bus.subscribe(key)  # no history: a batch is no latest value (each robot's pi_tilde is)
        for key in keys.robot_pattern(robots, "policy", "active"):
            bus.subscribe(key)  # acknowledgements: a policy not acknowledged is published again
        self.tokens: set[str] = set()
        for robot in robots or ():
            self._token(robot)

    def _token(self, robot: str) -> None:
        """Say on the network that this supervisor serves `robot` (with '*': from its first estimate)."""
        if robot not in self.tokens and len(self.tokens) < MAX_ROBOTS:
            self.tokens.add(robot)
            self.bus.token(keys.alive(robot, "supervisor"))

    def _acknowledged(self, sample: Sample, now: float) -> None:
        try:
            ack = inbound.read(sample.key, sample.payload)
        except Rejected as exc:
            self.diagnostics.rejected(keys.robot_of(sample.key), exc, now)
            return
        if isinstance(ack, inbound.PolicyAck):
            self.core.acknowledged(ack.robot, ack.version)

    def _resume(self, sample: Sample) -> None:
        try:
            ack = inbound.read(sample.key, sample.payload)
        except Rejected as exc:
            self.diagnostics.rejected(keys.robot_of(sample.key), exc, 0.0)
            return
        if isinstance(ack, inbound.PolicyAck):
            self.core.resume(ack.robot, ack.version, [list(p) for p in ack.disabled])

    def handle(self, sample: Sample, now: float) -> None:
        if sample.key.startswith(BATCH_PREFIX):
            self._batch(sample, now)
            return
        robot = keys.robot_of(sample.key)
        if sample.key.endswith("/policy/active"):
            self._acknowledged(sample, now)
            return
        try:
            estimate = inbound.read(sample.key, sample.payload)
            if not isinstance(estimate, inbound.PiTildeEstimate) or not isinstance(estimate.target, keys.Robot):
                raise Rejected(Reason.BAD_KEY, f"the supervisor reads robots' pi_tilde, not {sample.key[:200]!r}")
            self._take(robot, estimate, now)
        except Rejected as exc:
            self.diagnostics.rejected(robot, exc, now)

    def _batch(self, sample: Sample, now: float) -> None:
        """A shard's batch: the entries that carry the rule's input, each checked against the shard's
        robots; a batch refused whole is counted under the diagnostics of no robot."""
        try:
            batch = inbound.read(sample.key, sample.payload)
            if not isinstance(batch, inbound.EstimateBatch):
                raise Rejected(Reason.BAD_KEY, f"the supervisor reads shards' batches, not {sample.key[:200]!r}")
        except Rejected as exc:
            self.diagnostics.rejected(keys.SHARD, exc, now)
            return
        for robot, refusal in batch.refused:
            self.diagnostics.rejected(robot, refusal, now)
        for estimate in batch.decisions():
            robot = estimate.target.label
            try:
                if self.robots is not None and robot not in self.robots:
                    raise Rejected(Reason.WRONG_ROBOT, f"this supervisor does not serve {robot!r}")
                self.owners.check(batch.shard, robot, now)
                self._take(robot, estimate, now)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)

    def _take(self, robot: str, estimate: inbound.PiTildeEstimate, now: float) -> None:
        """Keep a robot's estimate for the next tick, if it is newer than any before."""
        if robot not in self.freshness and len(self.freshness) >= MAX_ROBOTS:
            raise Rejected(Reason.TOO_MANY_ROBOTS, f"this supervisor serves {MAX_ROBOTS} robots")
        if not self.freshness.is_news(robot, estimate.seq, now):
            return  # an older estimate (history after a live one, a Π̃ after its batch): nothing new
        self.pending[robot] = estimate  # a burst of estimates is synthesised once, at tick
        self._token(robot)

    def tick(self, now: float) -> float:
        for robot, estimate in self.pending.items():
            try:
                policy = self.core.on_estimate(estimate, now)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)
                continue
            if policy is not None:
                self.bus.publish(keys.policy(robot), messages.encode("policy", policy), latest=True)
        self.pending.clear()
        for policy in self.core.resends(now):
            self.bus.publish(keys.policy(policy["robot"]), messages.encode("policy", policy), latest=True)
        return min(0.1, self.diagnostics.flush(now))

    def close(self, now: float) -> None:
        self.diagnostics.flush(now + 1.0)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid supervisor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument(
        "--min-events",
        type=int,
        help="supervise only estimates resting on this many events (default: stopping rule 2's N_stop = n/η, η = 0.01)",
    )
    parser.add_argument(
        "--confidence",
        type=float,
        default=DEFAULT_CONFIDENCE,
        help="the probability that no decision of the whole run is wrong, however often it is checked "
        "(default %(default)s; 0: act on the point estimate, with no guarantee)",
    )
    parser.add_argument(
        "--explore",
        action="store_true",
        help="now and then re-enable a disabled event, so that a state the policy froze is seen again (off by default)",
    )
    parser.add_argument(
        "--explore-budget",
        type=float,
        default=ExploreConfig.budget,
        help="with --explore: the largest share of events spent with a disabled event enabled again",
    )
    parser.add_argument(
        "--shard",
        action="append",
        type=shard_entry,
        metavar="NAME=R1,R2",
        help="an estimator shard and its robots, as the fleet file assigns them (repeat per shard); without "
        "any, a robot's batch entries are taken from the first shard that speaks for it",
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def shard_entry(text: str) -> tuple[str, tuple[str, ...]]:
    """`NAME=R1,R2` → (NAME, (R1, R2)): a shard and the robots it owns."""
    name, sep, robots = text.partition("=")
    if not sep or not name or not robots:
        raise argparse.ArgumentTypeError(f"{text!r:.80} is not NAME=R1,R2,...")
    return name, tuple(robots.split(","))


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    explore = ExploreConfig(budget=args.explore_budget) if args.explore else None
    shards = tuple(args.shard) if args.shard else None
    config = SupervisorConfig(
        parse_selection(args.robots), args.plant, args.min_events, args.confidence, args.duration_s, explore, shards
    )
    plant = load_plant(config.plant)
    return run_agent(args, config.duration_s, lambda bus: SupervisorAgent(config, bus, plant), "lmid supervisor: ready")
