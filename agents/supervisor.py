"""`lmid supervisor`: keeps every robot under the language-measure-optimal policy.

It subscribes to `lmid/<robot>/estimate/pi_tilde`, synthesises the optimal policy for each new
estimate (`supervisor.service`), and publishes a new version on `lmid/<robot>/policy` only when
the disabled set changes. On start it reads the robots' `policy/active` acknowledgements, so a
restarted supervisor continues their version numbers.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from agents.bus import Bus, Sample
from agents.parsing import Parser
from agents.runtime import Diagnostics, add_zenoh_flags, parse_selection, run_agent
from protocol import keys, messages
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant
from supervisor.explore import ExploreConfig
from supervisor.service import SupervisorCore


@dataclass(frozen=True)
class SupervisorConfig:
    robots: tuple[str, ...] | None
    plant: str = "pioneer-2at"
    min_events: int | None = None
    confidence: float = 0.99
    duration_s: float | None = None
    explore: ExploreConfig | None = None

    def __post_init__(self) -> None:
        for robot in self.robots or ():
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
        self.latest_seen: dict[str, int] = {}
        self.pending: dict[str, dict] = {}
        robots = list(config.robots) if config.robots else None
        for key in keys.robot_pattern(robots, "policy", "active"):
            for sample in bus.get(key):
                self._resume(sample)
        for key in keys.robot_pattern(robots, "estimate", "pi_tilde"):
            bus.subscribe(key, history=True)
        for robot in robots or ():
            bus.token(keys.alive(robot, "supervisor"))

    def _resume(self, sample: Sample) -> None:
        try:
            ack = messages.decode("policy_active", sample.payload)
        except messages.DecodeError:
            return
        self.core.resume(ack["robot"], ack["version"], [])

    def handle(self, sample: Sample, now: float) -> None:
        robot = keys.robot_of(sample.key)
        try:
            estimate = messages.decode("pi_tilde", sample.payload)
            if estimate["robot"] != robot:
                raise InputError(f"wrong_robot: estimate of {estimate['robot']!r} on {sample.key}")
            if estimate["seq"] <= self.latest_seen.get(robot, 0):
                return  # an older estimate (history after a live one): nothing new
            self.latest_seen[robot] = estimate["seq"]
            self.pending[robot] = estimate  # a burst of estimates is synthesised once, at tick
        except messages.DecodeError as exc:
            self.diagnostics.report(robot, exc.reason, exc.detail, now)
        except InputError as exc:
            self._reject(robot, exc, now)

    def _reject(self, robot: str, exc: Exception, now: float) -> None:
        reason, _, detail = str(exc).partition(": ")
        self.diagnostics.report(robot, reason, detail, now)

    def tick(self, now: float) -> float:
        for robot, estimate in self.pending.items():
            try:
                policy = self.core.on_estimate(estimate, now)
            except InputError as exc:
                self._reject(robot, exc, now)
                continue
            if policy is not None:
                self.bus.publish(keys.policy(robot), messages.encode("policy", policy), latest=True)
        self.pending.clear()
        return 0.1

    def close(self, now: float) -> None:
        pass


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
        default=0.99,
        help="the probability that no decision of the whole run is wrong, however often it is checked "
        "(0: act on the point estimate, with no guarantee)",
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
    parser.add_argument("--duration-s", type=float, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    explore = ExploreConfig(budget=args.explore_budget) if args.explore else None
    config = SupervisorConfig(
        parse_selection(args.robots), args.plant, args.min_events, args.confidence, args.duration_s, explore
    )
    plant = load_plant(config.plant)
    return run_agent(args, config.duration_s, lambda bus: SupervisorAgent(config, bus, plant), "lmid supervisor: ready")
