"""`lmid eventgen`: the continuous-to-discrete event generator, one process for one or more robots.

For each robot it turns what the robot executed (`lmid/<robot>/raw`) into events of the plant's
DFSA: it is the single authority that assigns seq numbers and tracks the DFSA state. With
`--sim physics` it also reads the robot's sensors (`lmid/<robot>/sensors/*`) and runs the C/D
generator of robot_sim.cd on them (particle-filter tracking, hysteresis); the robot's commands on
`raw` must then have been decided in the state the generator is in, or they are refused as stale.
Events carry the policy version the robot last acknowledged on `policy/active`. Every event
is written to the robot's durable log (`--log-dir`) and committed before it is published on
`lmid/<robot>/events`; the log answers replays on `lmid/<robot>/events/log?after=SEQ;limit=N`, and
`events/head` announces the latest seq twice a second, so an estimator notices what it missed even
when no new event comes.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.bus import Bus, Sample
from agents.parsing import Parser
from agents.runtime import Diagnostics, add_zenoh_flags, parse_ids, run_agent
from protocol import keys, messages
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.cd.generator import CDConfig, CDGenerator, check_plant
from robot_sim.eventgen import EventGenerator, Rejected
from robot_sim.eventlog import EventLog

HEAD_INTERVAL_S = 0.5
SIMS = ("markov", "physics")
REPLAY_CHUNK = 2000
REPLAY_MAX = 100_000


@dataclass(frozen=True)
class EventGenConfig:
    robots: tuple[str, ...]
    log_dir: Path
    plant: str = "pioneer-2at"
    duration_s: float | None = None
    sim: str = "markov"
    seed: int = 0

    def __post_init__(self) -> None:
        for robot in self.robots:
            keys.check_id(robot)
        if self.sim not in SIMS:
            raise InputError(f"{self.sim!r} is not a robot simulation; choose one of {SIMS}")


class EventGenAgent:
    def __init__(self, config: EventGenConfig, bus: Bus, plant: Plant) -> None:
        self.bus = bus
        self.diagnostics = Diagnostics(bus, "eventgen")
        self.generators = {r: EventGenerator(plant, r, EventLog(config.log_dir / f"{r}.events")) for r in config.robots}
        self.next_head = 0.0
        self.cd: dict[str, CDGenerator] = {}
        self.policy = dict.fromkeys(config.robots, 0)
        if config.sim == "physics":
            seeds = np.random.SeedSequence(config.seed).spawn(len(config.robots))
            for robot, seed in zip(config.robots, seeds, strict=True):
                state = self.generators[robot].state  # where the durable log left off
                self.cd[robot] = CDGenerator(plant, CDConfig(), np.random.default_rng(seed), state)
                bus.subscribe(keys.sensor(robot, "*"))
                bus.subscribe(keys.policy_active(robot), history=True)
        for robot in config.robots:
            bus.subscribe(keys.raw(robot))
            bus.serve(keys.event_log(robot), self._replay)
            bus.token(keys.alive(robot, "eventgen"))

    def handle(self, sample: Sample, now: float) -> None:
        robot = keys.robot_of(sample.key)
        try:
            if sample.key == keys.raw(robot):
                events = self._commands(robot, messages.decode_many("raw", sample.payload), now)
            elif sample.key == keys.policy_active(robot):
                acked = messages.decode("policy_active", sample.payload)["version"]
                self.policy[robot] = max(self.policy[robot], acked)
                return
            else:  # a sensor reading (only physics robots' generators subscribe to them)
                sensor = sample.key.rsplit("/", 1)[1]
                reading = messages.decode_sensor(sensor, sample.payload)
                events = [
                    self.generators[robot].emit(s, e, self.policy[robot], now)
                    for s, e in self.cd[robot].feed(sensor, reading)
                ]
        except messages.DecodeError as exc:
            self.diagnostics.report(robot, exc.reason, exc.detail, now)
            return
        if events:
            self.generators[robot].log.commit(now)
            self.bus.publish(keys.events(robot), messages.encode_many("event", [_fields(e) for e in events]))

    def _commands(self, robot: str, raws: list[dict], now: float) -> list[dict]:
        """What the robot executed: checked against the DFSA (Markov) or the C/D generator's state."""
        generator, cd, events = self.generators[robot], self.cd.get(robot), []
        for raw in raws:
            try:
                if cd is None:
                    events.append(generator.feed_raw(raw, now))
                else:
                    state, event = cd.command(raw["state"], raw["event"])
                    events.append(generator.emit(state, event, raw["policy"], now))
            except Rejected as exc:
                self.diagnostics.report(robot, exc.reason, exc.detail, now)
        return events

    def _replay(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        robot = keys.robot_of(key)
        try:
            after = int(parameters.get("after", "0"))
            limit = min(int(parameters.get("limit", str(REPLAY_MAX))), REPLAY_MAX)
        except ValueError:
            raise InputError(f"bad replay parameters {parameters}") from None
        events = self.generators[robot].log.read_after(after, limit)
        return [
            (keys.event_log(robot), messages.encode_many("event", [_fields(e) for e in events[k : k + REPLAY_CHUNK]]))
            for k in range(0, len(events), REPLAY_CHUNK)
        ]

    def tick(self, now: float) -> float:
        if now >= self.next_head:
            for robot, generator in self.generators.items():
                state = generator.plant.state_names[generator.state]
                head = messages.encode("head", {"robot": robot, "seq": generator.seq, "t": now, "state": state})
                self.bus.publish(keys.event_head(robot), head, latest=True)
            self.next_head = now + HEAD_INTERVAL_S
        return max(0.0, self.next_head - now)

    def close(self, now: float) -> None:
        for generator in self.generators.values():
            generator.log.close()


def _fields(event: dict) -> dict:
    return {k: v for k, v in event.items() if k != "v"}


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
    parser.add_argument("--seed", type=int, default=0, help="seed of the particle filters (physics)")
    parser.add_argument("--duration-s", type=float, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = EventGenConfig(parse_ids(args.id), args.log_dir, args.plant, args.duration_s, args.sim, args.seed)
    plant = load_plant(config.plant)
    if config.sim == "physics":
        check_plant(plant)  # before any session: a plant the physics robot cannot produce is an input error
    ready = f"lmid eventgen: ready for {', '.join(config.robots)}"
    return run_agent(args, config.duration_s, lambda bus: EventGenAgent(config, bus, plant), ready)
