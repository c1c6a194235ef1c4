"""`lmid robot`: one process hosting one or more simulated robots.

Each robot runs its plant at `--rate-hz` events per second, reports every executed event on
`lmid/<robot>/raw` for its event generator, and enforces its policy: a disabled controllable event
is never executed; if the policy leaves no enabled event at its state, the robot aborts the mission
and restarts it at the initial state (its generator records the jump as a resync). A robot starts
only once its event generator is alive, so its first events are not lost.
It applies each newer policy version from `lmid/<robot>/policy`, acknowledges
it on `policy/active`, and answers gets on `lmid/<robot>/plant` with its plant model.
A policy that names unknown or uncontrollable events is rejected on diagnostics and not applied.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.bus import Bus, Sample
from agents.parsing import Parser
from agents.runtime import Diagnostics, add_zenoh_flags, parse_ids, run_agent
from protocol import keys, messages
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant, plant_to_mapping
from robot_sim.markov import MarkovRobot
from robot_sim.scenario import Scenario

SIMS = ("markov",)
MAX_EVENTS_PER_TICK = 10_000
ALIVE_CHECK_S = 0.2
SCENARIO_STEP = 50


@dataclass(frozen=True)
class RobotConfig:
    robots: tuple[str, ...]
    plant: str = "pioneer-2at"
    sim: str = "markov"
    rate_hz: float = 100.0
    seed: int = 0
    duration_s: float | None = None
    scenario: Path | None = None

    def __post_init__(self) -> None:
        for robot in self.robots:
            keys.check_id(robot)
        if self.sim not in SIMS:
            raise InputError(f"{self.sim!r} is not a robot simulation; choose one of {SIMS}")
        if not 0 < self.rate_hz <= 1e6:
            raise InputError(f"--rate-hz must lie in (0, 1e6], got {self.rate_hz}")


class SimulatedRobot:
    """One robot: its simulator, its policy version, its event clock."""

    def __init__(self, name: str, plant: Plant, rng: np.random.Generator, scenario: Scenario | None = None) -> None:
        self.name = name
        self.plant = plant
        self.scenario = scenario
        self.sim = MarkovRobot(plant, plant.nominal_pi_tilde(), rng, restart_when_blocked=True)
        self.policy = 0
        self.emitted = 0
        self.start: float | None = None

    def apply(self, policy: dict[str, Any]) -> None:
        enabled = np.ones(self.plant.delta.shape, dtype=bool)
        for pair in policy["disabled"]:
            if not (isinstance(pair, list) and len(pair) == 2):
                raise InputError(f"bad_pair: {pair!r}")
            state, event = pair
            if state not in self.plant.state_index or event not in self.plant.event_index:
                raise InputError(f"unknown_pair: ({state}, {event}) is not in the plant")
            j = self.plant.event_index[event]
            if not self.plant.events[j].controllable:
                raise InputError(f"uncontrollable: {event!r} cannot be disabled")
            enabled[self.plant.state_index[state], j] = False
        self.sim.set_enabled(enabled)
        self.policy = policy["version"]

    def due_events(self, now: float, rate_hz: float) -> list[dict[str, Any]]:
        due = min(int((now - (self.start or now)) * rate_hz) - self.emitted, MAX_EVENTS_PER_TICK)
        if due <= 0:
            return []
        if self.scenario is None:
            states, events = self.sim.run(due)
        else:  # a drifting plant: π̃ follows the scenario, re-read every SCENARIO_STEP events
            parts = []
            for start in range(0, due, SCENARIO_STEP):
                self.sim.set_pi_tilde(self.scenario.pi_tilde(self.emitted + start))
                parts.append(self.sim.run(min(SCENARIO_STEP, due - start)))
            states, events = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        self.emitted += due
        names, evnames, delta = self.plant.state_names, self.plant.event_names, self.plant.delta
        return [
            {
                "robot": self.name,
                "t": now,
                "state": names[s],
                "event": evnames[e],
                "next": names[delta[s, e]],
                "policy": self.policy,
            }
            for s, e in zip(states.tolist(), events.tolist(), strict=True)
        ]


class RobotAgent:
    def __init__(self, config: RobotConfig, bus: Bus, plant: Plant, scenario: Scenario | None = None) -> None:
        self.config = config
        self.bus = bus
        self.plant = plant
        self.diagnostics = Diagnostics(bus, "robot")
        self.next_alive_check = 0.0
        seeds = np.random.SeedSequence(config.seed).spawn(len(config.robots))
        self.robots = {
            name: SimulatedRobot(name, plant, np.random.default_rng(s), scenario)
            for name, s in zip(config.robots, seeds, strict=True)
        }
        mapping = plant_to_mapping(plant)
        self.plant_answers = {n: messages.encode("plant", {"robot": n, "plant": mapping}) for n in config.robots}
        for name in config.robots:
            bus.serve(keys.plant(name), self._answer_plant)
            bus.subscribe(keys.policy(name), history=True)
            bus.token(keys.alive(name, "robot"))

    def _answer_plant(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        robot = keys.robot_of(key)
        return [(keys.plant(robot), self.plant_answers[robot])] if robot in self.plant_answers else []

    def handle(self, sample: Sample, now: float) -> None:
        robot = keys.robot_of(sample.key)
        try:
            policy = messages.decode("policy", sample.payload)
            target = self.robots.get(policy["robot"])
            if target is None or policy["robot"] != robot:
                raise InputError(f"wrong_robot: policy for {policy['robot']!r} on {sample.key}")
            if policy["version"] <= target.policy:
                return  # an older or repeated policy (e.g. from history): nothing to do
            target.apply(policy)
        except (messages.DecodeError, InputError) as exc:
            reason = exc.reason if isinstance(exc, messages.DecodeError) else str(exc).partition(":")[0]
            self.diagnostics.report(robot, reason, str(exc), now)
            return
        ack = messages.encode("policy_active", {"robot": robot, "version": target.policy, "t": now})
        self.bus.publish(keys.policy_active(robot), ack, latest=True)

    def tick(self, now: float) -> float:
        for robot in self.robots.values():
            if robot.start is None:
                if now < self.next_alive_check:
                    continue
                if not self.bus.alive(keys.alive(robot.name, "eventgen")):
                    self.next_alive_check = now + ALIVE_CHECK_S
                    continue
                robot.start = now
                print(f"lmid robot: {robot.name} started: its event generator is alive", flush=True)
            raws = robot.due_events(now, self.config.rate_hz)
            if raws:
                self.bus.publish(keys.raw(robot.name), messages.encode_many("raw", raws))
        return max(0.0005, 1.0 / self.config.rate_hz / 2)

    def close(self, now: float) -> None:
        pass


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid robot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", required=True, help="robot id, or several separated by commas")
    parser.add_argument("--sim", default="markov", help=f"simulation backend ({', '.join(SIMS)})")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument("--rate-hz", "--rate", type=float, default=100.0, help="events per second per robot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", type=Path, metavar="FILE", help="scheduled changes of pi (robot_sim.scenario)")
    parser.add_argument("--duration-s", type=float, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> RobotConfig:
    return RobotConfig(
        parse_ids(args.id), args.plant, args.sim, args.rate_hz, args.seed, args.duration_s, args.scenario
    )


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    scenario = Scenario.load(plant, config.scenario) if config.scenario else None  # errors before any session
    ready = f"lmid robot: {', '.join(config.robots)} waiting for their event generators"
    return run_agent(args, config.duration_s, lambda bus: RobotAgent(config, bus, plant, scenario), ready)
