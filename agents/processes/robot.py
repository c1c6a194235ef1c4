"""`lmid robot`: one process hosting one or more simulated robots.

`--sim markov` runs the plant itself at `--rate-hz` events per second and reports every executed
event to its generator (below); if the policy leaves no enabled event at its state, the robot aborts
the mission and restarts it at the initial state (its generator records the jump as a resync).
`--sim physics` runs the pymunk world `--speed` times faster than real time, publishes its sensors
on `lmid/<robot>/sensors/<name>`, sends the commands it executes on `raw`, and hears its DFSA state
back on `lmid/<robot>/events` (agents.processes.robot_physics). Either way a disabled controllable event is
never executed.

A robot starts once its event generator is alive, and from then on never waits for it: every
report stays in the robot's outbox until the generator's receipt covers it, and what is
unacknowledged is sent again after an outage (`robot_sim.outbox`). The generator's token
(`alive/eventgen/<gen>`) names the generator process: the Markov robots of one generator then report
in one message per tick on `lmid/eventgen/<gen>/raw` and hear their receipts in one on
`lmid/eventgen/<gen>/raw/ack`; a generator that names no process (one from before batches), and the
physics robot, use the robot's own `lmid/<robot>/raw` and `raw/ack`. Each start of the process is
counted in `--state-dir` (`<robot>.starts`), and the count, the epoch, seeds the robot's randomness
with `--seed`: a restarted robot draws fresh events, and the same seed and epoch give the same run.

It applies each newer policy version from `lmid/<robot>/policy`, acknowledges it on
`policy/active` (with the pairs it disables), and answers gets on `lmid/<robot>/plant` with its
plant model. A policy that names unknown or uncontrollable events, or that leaves the Markov
robot's initial state nothing to do (so that it could never move again), is refused on
diagnostics and not applied.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds, seed_value
from agents.common.runtime import Diagnostics, add_zenoh_flags, parse_ids, run_agent, serve_plant
from agents.processes.robot_physics import PhysicsHost
from protocol import inbound, keys, messages
from protocol.errors import InputError, Reason, Rejected
from protocol.owners import named, process_of
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.cd.generator import check_plant
from robot_sim.markov import MarkovRobot
from robot_sim.outbox import CAPACITY as OUTBOX_EVENTS
from robot_sim.outbox import RESEND_BATCH, Outbox
from robot_sim.physics.velocity_model import VelocityModelConfig
from robot_sim.policy import blocks_start, disabled_pairs, enabled_matrix
from robot_sim.restarts import next_epoch, robot_seed
from robot_sim.scenario import Scenario

SIMS = ("markov", "physics")
MAX_EVENTS_PER_TICK = 10_000
ALIVE_CHECK_S = 0.2
ASKS_PER_CHECK = 64  # robots asked about per ALIVE_CHECK_S while they wait for their generator
ASK_TIMEOUT_S = 5.0
SCENARIO_STEP = 50
CLOSE_GRACE_S = 2.0  # on stop, how long to wait for the generator's receipts to move before giving up
CLOSE_MAX_S = 8.0  # and at most this long in all (lmid up kills what has not stopped in 10 s)
OUTBOX_INTERVAL_S = 0.5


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
    state_dir: Path = Path("lmid-state/robots")
    outbox_events: int = OUTBOX_EVENTS

    def __post_init__(self) -> None:
        if not self.robots:
            raise InputError("--id names no robot")
        for robot in self.robots:
            keys.check_id(robot)
        if len(set(self.robots)) != len(self.robots):
            raise InputError("--id names a robot twice")
        if self.sim not in SIMS:
            raise InputError(f"{self.sim!r} is not a robot simulation; choose one of {SIMS}")
        if not 0 < self.rate_hz <= 1e6:
            raise InputError(f"--rate-hz must lie in (0, 1e6], got {self.rate_hz}")
        if not 0 < self.speed <= 10_000:
            raise InputError(f"--speed must lie in (0, 10000], got {self.speed}")
        VelocityModelConfig(self.friction_noise)  # validates it
        if self.sim == "physics" and self.scenario is not None:
            raise InputError("--scenario drives the Markov robot; the physics robot's plant is its world")
        if not 1 <= self.outbox_events <= 10_000_000:
            raise InputError(f"--outbox-events must lie in [1, 10^7], got {self.outbox_events}")


class MarkovHost:
    """One Markov robot: its simulator, its policy version, its event clock."""

    def __init__(
        self,
        name: str,
        plant: Plant,
        rng: np.random.Generator,
        rate_hz: float,
        epoch: int,
        scenario: Scenario | None = None,
        outbox_events: int = OUTBOX_EVENTS,
    ) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self.plant = plant
        self.scenario = scenario
        self.sim = MarkovRobot(plant, plant.nominal_pi_tilde(), rng, restart_when_blocked=True)
        self.outbox = Outbox(epoch, outbox_events)
        self.policy = 0
        self.disabled: frozenset[tuple[str, str]] = frozenset()
        self.emitted = 0
        self.start: float | None = None

    def check(self, pairs: frozenset[tuple[str, str]]) -> None:
        """Refuse a policy this robot cannot run under."""
        if blocks_start(self.plant, self.sim.pi_tilde, enabled_matrix(self.plant, pairs)):
            start = self.plant.state_names[self.plant.initial]
            raise Rejected(
                Reason.POLICY_BLOCKS, f"it leaves the initial state {start} no event: the robot could not move"
            )

    def apply(self, version: int, pairs: frozenset[tuple[str, str]]) -> None:
        self.sim.set_enabled(enabled_matrix(self.plant, pairs))
        self.policy, self.disabled = version, pairs

    def hear(self, seq: int, state: str) -> None:
        pass  # the Markov robot keeps its own DFSA state

    def wait_s(self) -> float:
        return max(0.0005, 1.0 / self.rate_hz / 2)

    def reports(self, now: float) -> list[dict[str, Any]]:
        """The events due by `now`, and what the outbox sends again, as raw reports for the generator."""
        return [self.outbox.add(r, now) for r in self.due_events(now)] + self.outbox.due(now)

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
    def __init__(
        self,
        config: RobotConfig,
        bus: Bus,
        plant: Plant,
        epochs: dict[str, int] | None = None,
        scenario: Scenario | None = None,
    ) -> None:
        epochs = epochs or dict.fromkeys(config.robots, 1)
        self.config = config
        self.bus = bus
        self.plant = plant
        self.diagnostics = Diagnostics(bus, "robot")
        self.next_alive_check = 0.0
        self.ask_from = 0  # where the next round of asks about waiting robots begins
        self.next_outbox = 0.0
        self.checking: dict[str, float] = {}  # robot → when its generator was asked about
        self.generator_of: dict[str, str] = {}  # robot → the generator process whose batches carry it
        self.ack_keys: set[str] = set()  # generators whose receipts are subscribed to
        self.robots: dict[str, MarkovHost | PhysicsHost] = {}
        for name in config.robots:
            seed = robot_seed(config.seed, name, epochs[name])
            self.robots[name] = (
                PhysicsHost(name, plant, seed, config.speed, config.friction_noise, epochs[name])
                if config.sim == "physics"
                else MarkovHost(
                    name,
                    plant,
                    np.random.default_rng(seed),
                    config.rate_hz,
                    epochs[name],
                    scenario,
                    config.outbox_events,
                )
            )
        self.now = 0.0
        for name in config.robots:
            serve_plant(bus, name, plant)
            bus.subscribe(keys.policy(name), history=True)
            bus.subscribe(keys.raw_ack(name), history=True)
            if config.sim == "physics":
                bus.subscribe(keys.events(name))  # the DFSA state, from the C/D generator
                bus.subscribe(keys.event_head(name), history=True)
            bus.token(keys.alive(name, "robot"))

    def handle(self, sample: Sample, now: float) -> None:
        self.now = now
        robot = keys.robot_of(sample.key)
        try:
            message = inbound.read(sample.key, sample.payload)
            if isinstance(message, inbound.Batch):
                self._acks(message, now)
                return
            host = self.robots.get(robot)
            if host is None:
                raise Rejected(Reason.BAD_KEY, f"this process hosts no robot {robot[:64]!r}")
            if isinstance(message, inbound.Policy):
                self._policy(host, message, now)
            elif isinstance(message, inbound.RawAck):
                host.outbox.ack(message.epoch, message.rseq, now)
            elif isinstance(message, inbound.Head):
                host.hear(message.seq, message.state)
            elif isinstance(message, inbound.EventMaps) and message.events:
                host.hear(message.events[-1]["seq"], message.events[-1]["next"])
        except Rejected as exc:
            self.diagnostics.rejected(robot, exc, now)

    def _acks(self, batch: inbound.Batch, now: float) -> None:
        """A generator's receipts of all its robots: those of the robots here (a generator may serve
        robots of other processes too), each read, and refused, alone."""
        if batch.kind != "raw/ack":
            raise Rejected(Reason.BAD_KEY, f"a robot reads no {batch.kind} batch")
        for robot, exc in batch.refused:
            self.diagnostics.rejected(robot, exc, now)
        for robot, payload in batch.entries:
            host = self.robots.get(robot)
            if host is None or self.generator_of.get(robot) != batch.gen:
                continue
            try:
                ack = inbound.read_entry("raw/ack", robot, payload)
            except Rejected as exc:
                self.diagnostics.rejected(robot, exc, now)
                continue
            host.outbox.ack(ack.epoch, ack.rseq, now)  # type: ignore[union-attr]

    def _policy(self, host: MarkovHost | PhysicsHost, policy: inbound.Policy, now: float) -> None:
        if policy.version <= host.policy:
            return  # an older or repeated policy (e.g. from history): nothing to do
        pairs = disabled_pairs(self.plant, list(policy.disabled))
        host.check(pairs)
        host.apply(policy.version, pairs)
        ack = {"robot": host.name, "version": host.policy, "t": now, "disabled": [list(p) for p in sorted(pairs)]}
        self.bus.publish(keys.policy_active(host.name), messages.encode("policy_active", ack), latest=True)

    def tick(self, now: float) -> float:
        self.now = now
        say_outbox = now >= self.next_outbox
        due: dict[str, list[dict[str, Any]]] = {}
        if now >= self.next_alive_check:
            self._check_generators(now)
        for robot in self.robots.values():
            if robot.start is None:
                continue
            if isinstance(robot, MarkovHost):
                due[robot.name] = robot.reports(now)
            else:
                for key, payload in robot.advance(now):
                    self.bus.publish(key, payload)
            if say_outbox:
                status = {"robot": robot.name, **robot.outbox.status(), "t": now}
                self.bus.publish(keys.raw_outbox(robot.name), messages.encode("outbox", status), latest=True)
        self._send(due, now)
        if say_outbox:
            self.next_outbox = now + OUTBOX_INTERVAL_S
        wait = min(robot.wait_s() for robot in self.robots.values())
        return min(wait, self.diagnostics.flush(now))

    def _send(self, due: dict[str, list[dict[str, Any]]], now: float) -> None:
        """Raw reports to their generators: one message per generator process for all its robots here,
        or, to a generator that names no process, on each robot's own key (in chunks of RESEND_BATCH)."""
        batches: dict[str, dict[str, bytes]] = {}
        for name, reports in due.items():
            if not reports:
                continue
            gen = self.generator_of.get(name)
            if gen is not None:
                batches.setdefault(gen, {})[name] = messages.encode_array("raw", reports)
                continue
            for k in range(0, len(reports), RESEND_BATCH):
                self.bus.publish(keys.raw(name), messages.encode_many("raw", reports[k : k + RESEND_BATCH]))
        for gen, entries in batches.items():
            for payload in messages.encode_batches("raw_batch", gen, now, entries):
                self.bus.publish(keys.generator_raw(gen), payload)

    def _check_generators(self, now: float) -> None:
        """Every ALIVE_CHECK_S, ask about up to ASKS_PER_CHECK of the robots still waiting for their
        generator, in turn (a process of many robots starts them all within seconds, and a generator that
        is down costs at most ASKS_PER_CHECK liveliness gets per round)."""
        waiting = [r for r in self.robots.values() if r.start is None]
        if waiting:
            first = self.ask_from % len(waiting)
            asked = 0
            for robot in waiting[first:] + waiting[:first]:
                if asked >= ASKS_PER_CHECK:
                    break
                asked += self._check_generator(robot, now)
            self.ask_from = first + asked
        self.next_alive_check = now + ALIVE_CHECK_S

    def _check_generator(self, robot: MarkovHost | PhysicsHost, now: float) -> bool:
        """Start a robot once its event generator is alive (asked without waiting); its token also says
        which generator process serves it, whose batch keys its reports and receipts then travel on (the
        physics robot's stay on its own keys). Whether it asked."""
        asked = self.checking.get(robot.name)
        if asked is not None and now - asked < ASK_TIMEOUT_S:
            return False  # an answer that never comes does not hold the robot back longer than ASK_TIMEOUT_S
        self.checking[robot.name] = now

        def answered(found: list[str]) -> None:
            self.checking.pop(robot.name, None)
            if not found or robot.start is not None:
                return
            gen = process_of(named(found).get(robot.name, set()))
            if gen is not None and isinstance(robot, MarkovHost):
                self.generator_of[robot.name] = gen
                if gen not in self.ack_keys:
                    self.ack_keys.add(gen)
                    self.bus.subscribe(keys.generator_acks(gen))
            robot.start = self.now
            print(f"lmid robot: {robot.name} started: its event generator is alive", flush=True)

        self.bus.alive_keys_request(keys.generator_tokens(robot.name), answered)
        return True

    def close(self, now: float) -> None:
        """Before the process ends, give the generator a moment to log what is still unacknowledged, and
        say what was executed (a report still unacknowledged at exit is lost with the process)."""
        give_up = time.monotonic() + CLOSE_MAX_S
        deadline = time.monotonic() + CLOSE_GRACE_S
        while any(r.outbox.reports for r in self.robots.values()) and time.monotonic() < min(deadline, give_up):
            outstanding = sum(len(r.outbox.reports) for r in self.robots.values())
            resend = {r.name: _with_floor(r, list(r.outbox.reports)[:RESEND_BATCH]) for r in self.robots.values()}
            self._send(resend, now)
            sample = self.bus.poll(0.2)
            while sample is not None:
                self.handle(sample, now)
                sample = self.bus.poll(0)
            if sum(len(r.outbox.reports) for r in self.robots.values()) < outstanding:
                deadline = time.monotonic() + CLOSE_GRACE_S  # receipts still come: keep waiting
        for robot in self.robots.values():
            print(
                f"lmid robot: {robot.name}: {robot.outbox.next_rseq - 1} events executed in epoch "
                f"{robot.outbox.epoch}, {len(robot.outbox.reports)} unacknowledged at exit",
                flush=True,
            )
        self.diagnostics.flush(now + 1.0)


def _with_floor(robot: MarkovHost | PhysicsHost, reports: list[dict[str, Any]]) -> list[dict[str, Any]]:
    floor = robot.outbox.floor
    return [{**r, "floor": floor} for r in reports]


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
    parser.add_argument(
        "--seed", type=seed_value, default=0, help="seed of the robots' randomness (with their start count)"
    )
    parser.add_argument("--scenario", type=Path, metavar="FILE", help="scheduled changes of pi (robot_sim.scenario)")
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=Path("lmid-state/robots"),
        help="where each robot's start count is kept (default lmid-state/robots)",
    )
    parser.add_argument(
        "--outbox-events",
        type=int,
        default=OUTBOX_EVENTS,
        help=f"raw reports kept until the generator logs them: rate × the outage to ride out (default {OUTBOX_EVENTS})",
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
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
        args.state_dir,
        args.outbox_events,
    )


def count_starts(config: RobotConfig) -> dict[str, int]:
    """Each robot's epoch: this start, counted durably (before any session)."""
    try:
        return {robot: next_epoch(config.state_dir, robot) for robot in config.robots}
    except OSError as exc:
        raise InputError(f"cannot keep the robots' start counts in {config.state_dir}: {exc.strerror or exc}") from None


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    if config.sim == "physics":
        check_plant(plant)  # before any session
    scenario = Scenario.load(plant, config.scenario) if config.scenario else None  # errors before any session
    epochs = count_starts(config)
    ready = f"lmid robot: {', '.join(config.robots)} waiting for their event generators"
    return run_agent(args, config.duration_s, lambda bus: RobotAgent(config, bus, plant, epochs, scenario), ready)
