"""`lmid pool`: the fleet estimate of one plant, summed from the estimator shards' per-robot counts.

It subscribes to `lmid/<robot>/estimate/pi_tilde` and `estimate/status` of `--robots` (a list, or
'*'), keeps each robot's latest counts by disabled set (`estimator.pooling`), and publishes
`lmid/fleet/estimate/<plant>/{mu,pi_tilde,status}` at most every `--interval-s` when they change.
So N shards on N hosts give one fleet estimate, exactly the one a single estimator of every robot
would give. An estimate of another plant, or whose groups do not add up to its counts, is refused
on `lmid/<robot>/diagnostics/pool`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds
from agents.common.runtime import Diagnostics, add_zenoh_flags, parse_selection, run_agent
from estimator.pooling import PoolCore
from protocol import inbound, keys, messages
from protocol.errors import InputError, Reason, Rejected
from protocol.keys import Fleet
from protocol.plant import Plant
from protocol.plant_io import load_plant

INTERVAL_S = 1.0


@dataclass(frozen=True)
class PoolConfig:
    robots: tuple[str, ...] | None
    plant: str = "pioneer-2at"
    interval_s: float = INTERVAL_S
    duration_s: float | None = None

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        if self.robots is not None and not self.robots:
            raise InputError("--robots names no robot (use '*' for every robot)")
        if not 0.0 < self.interval_s <= 3600:
            raise InputError(f"--interval-s must lie in (0, 3600], got {self.interval_s}")


class PoolAgent:
    def __init__(self, config: PoolConfig, bus: Bus, plant: Plant) -> None:
        self.config = config
        self.bus = bus
        self.core = PoolCore(plant, interval_s=config.interval_s)
        self.target = Fleet(plant.name)
        self.diagnostics = Diagnostics(bus, "pool")
        robots = list(config.robots) if config.robots else None
        for what in ("pi_tilde", "status"):
            for key in keys.robot_pattern(robots, "estimate", what):
                bus.subscribe(key, history=True)

    def handle(self, sample: Sample, now: float) -> None:
        robot = keys.robot_of(sample.key)
        try:
            estimate = inbound.read(sample.key, sample.payload)
            if not isinstance(estimate.target, keys.Robot):  # type: ignore[union-attr]
                raise Rejected(Reason.BAD_KEY, f"the pool reads robots' estimates, not {sample.key[:200]!r}")
            if isinstance(estimate, inbound.PiTildeEstimate):
                self.core.take(estimate)
            elif isinstance(estimate, inbound.StatusEstimate):
                self.core.take_status(estimate)
        except Rejected as exc:
            self.diagnostics.rejected(robot, exc, now)

    def tick(self, now: float) -> float:
        for kind, fields in self.core.due(now):
            self.bus.publish(keys.estimate(self.target, kind), messages.encode(kind, fields), latest=True)
        wait = self.core.next_due_s(now)
        return min(0.1 if wait is None else wait, 0.1, self.diagnostics.flush(now))

    def close(self, now: float) -> None:
        self.diagnostics.flush(now + 1.0)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid pool", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument(
        "--interval-s", type=float, default=INTERVAL_S, help=f"publish at most this often (default {INTERVAL_S:g} s)"
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> PoolConfig:
    return PoolConfig(parse_selection(args.robots), args.plant, args.interval_s, args.duration_s)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    ready = f"lmid pool: ready, plant {plant.name}, {len(config.robots or ()) or 'all'} robot(s)"
    return run_agent(args, config.duration_s, lambda bus: PoolAgent(config, bus, plant), ready)
