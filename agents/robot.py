"""`lmid robot`: one process hosting one or more simulated robots.

`--sim markov` runs the plant itself at `--rate-hz` events per second and reports every executed
event on `lmid/<robot>/raw`; if the policy leaves no enabled event at its state, the robot aborts
the mission and restarts it at the initial state (its generator records the jump as a resync).
`--sim physics` runs the pymunk world `--speed` times faster than real time, publishes its sensors
on `lmid/<robot>/sensors/<name>`, sends the commands it executes on `raw`, and hears its DFSA state
back on `lmid/<robot>/events` (agents.robot_physics). Either way a disabled controllable event is
never executed, and a robot starts only once its event generator is alive, so nothing is lost.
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
from agents.robot_physics import PhysicsHost
from agents.runtime import Diagnostics, add_zenoh_flags, parse_ids, run_agent
from protocol import keys, messages
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant, plant_to_mapping
from robot_sim.cd.generator import check_plant
from robot_sim.markov import MarkovRobot
from robot_sim.physics.velocity_model import VelocityModelConfig
from robot_sim.policy import disabled_pairs, enabled_matrix
from robot_sim.scenario import Scenario

SIMS = ("markov", "physics")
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
    speed: float = 20.0  # the physics robot's simulated seconds per wall second
    friction_noise: float = VelocityModelConfig.friction_noise

    def __post_init__(self) -> None:
        for robot in self.robots:
            keys.check_id(robot)
        if self.sim not in SIMS:
            raise InputError(f"{self.sim!r} is not a robot simulation; choose one of {SIMS}")
        if not 0 < self.rate_hz <= 1e6:
            raise InputError(f"--rate-hz must lie in (0, 1e6], got {self.rate_hz}")
        if not 0 < self.speed <= 10_000:
            raise InputError(f"--speed must lie in (0, 10000], got {self.speed}")
        VelocityModelConfig(self.friction_noise)  # validates it
        if self.sim == "physics" and self.scenario is not None:
            raise InputError("--scenario drives the Markov robot; the physics robot's plant is its world")


class MarkovHost:
    """One Markov robot: its simulator, its policy version, its event clock."""

    def __init__(
        self, name: str, plant: Plant, rng: np.random.Generator, rate_hz: float, scenario: Scenario | None = None
    ) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self.plant = plant
        self.scenario = scenario
        self.sim = MarkovRobot(plant, plant.nominal_pi_tilde(), rng, restart_when_blocked=True)
        self.policy = 0
        self.emitted = 0
        self.start: float | None = None

    def apply(self, policy: dict[str, Any]) -> None:
        self.sim.set_enabled(enabled_matrix(self.plant, disabled_pairs(self.plant, policy["disabled"])))
        self.policy = policy["version"]

    def hear(self, seq: int, state: str) -> None:
        pass  # the Markov robot keeps its own DFSA state

    def wait_s(self) -> float:
        return max(0.0005, 1.0 / self.rate_hz / 2)

    def advance(self, now: float) -> list[tuple[str, bytes]]:
        """The events due by `now`, as one raw message for the event generator."""
        raws = self.due_events(now)
        return [(keys.raw(self.name), messages.encode_many("raw", raws))] if raws else []

    def due_events(self, now: float) -> list[dict[str, Any]]:
        due = min(int((now - (self.start or now)) * self.rate_hz) - self.emitted, MAX_EVENTS_PER_TICK)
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
        self.robots: dict[str, MarkovHost | PhysicsHost] = {
            name: PhysicsHost(name, plant, s, config.speed, config.friction_noise)
            if config.sim == "physics"
            else MarkovHost(name, plant, np.random.default_rng(s), config.rate_hz, scenario)
            for name, s in zip(config.robots, seeds, strict=True)
        }
        mapping = plant_to_mapping(plant)
        self.plant_answers = {n: messages.encode("plant", {"robot": n, "plant": mapping}) for n in config.robots}
        for name in config.robots:
            bus.serve(keys.plant(name), self._answer_plant)
            bus.subscribe(keys.policy(name), history=True)
            if config.sim == "physics":
                bus.subscribe(keys.events(name))  # the DFSA state, from the C/D generator
                bus.subscribe(keys.event_head(name), history=True)
            bus.token(keys.alive(name, "robot"))

    def _answer_plant(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        robot = keys.robot_of(key)
        return [(keys.plant(robot), self.plant_answers[robot])] if robot in self.plant_answers else []

    def handle(self, sample: Sample, now: float) -> None:
        robot = keys.robot_of(sample.key)
        if sample.key in (keys.events(robot), keys.event_head(robot)):
            self._hear(robot, sample, now)
            return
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

    def _hear(self, robot: str, sample: Sample, now: float) -> None:
        try:
            if sample.key == keys.event_head(robot):
                head = messages.decode("head", sample.payload)
                seq, state = head["seq"], head["state"]
            else:
                last = messages.decode_many("event", sample.payload)[-1]
                seq, state = last["seq"], last["next"]
        except messages.DecodeError as exc:
            self.diagnostics.report(robot, exc.reason, exc.detail, now)
            return
        if robot in self.robots:
            self.robots[robot].hear(seq, state)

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
            for key, payload in robot.advance(now):
                self.bus.publish(key, payload)
        return min(robot.wait_s() for robot in self.robots.values())

    def close(self, now: float) -> None:
        pass


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid robot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", required=True, help="robot id, or several separated by commas")
    parser.add_argument("--sim", default="markov", help=f"simulation backend ({', '.join(SIMS)})")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument(
        "--rate-hz", "--rate", type=float, default=100.0, help="Markov robot: events per second per robot"
    )
    parser.add_argument(
        "--speed", type=float, default=20.0, help="physics robot: simulated seconds per wall second (default 20)"
    )
    parser.add_argument(
        "--friction-noise",
        type=float,
        default=VelocityModelConfig.friction_noise,
        help=f"physics robot: floor-friction process noise, relative (default {VelocityModelConfig.friction_noise})",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", type=Path, metavar="FILE", help="scheduled changes of pi (robot_sim.scenario)")
    parser.add_argument("--duration-s", type=float, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> RobotConfig:
    return RobotConfig(
        parse_ids(args.id),
        args.plant,
        args.sim,
        args.rate_hz,
        args.seed,
        args.duration_s,
        args.scenario,
        args.speed,
        args.friction_noise,
    )


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    if config.sim == "physics":
        check_plant(plant)  # before any session
    scenario = Scenario.load(plant, config.scenario) if config.scenario else None  # errors before any session
    ready = f"lmid robot: {', '.join(config.robots)} waiting for their event generators"
    return run_agent(args, config.duration_s, lambda bus: RobotAgent(config, bus, plant, scenario), ready)
