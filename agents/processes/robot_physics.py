"""The physics robot inside `lmid robot --sim physics`: steps a `PhysicsPilot` and publishes what it senses.

The simulated clock runs `speed` times faster than the wall clock, in the pilot's fixed steps. Each
reading goes out on `lmid/<robot>/sensors/<name>`; each controllable event the behaviour executes
goes to the event generator on `lmid/<robot>/raw`, tagged with the DFSA state it was decided in.
The DFSA state comes back on `lmid/<robot>/events` (and `events/head`), from the generator. After a
command the simulated clock waits for the generator's answer (at most `ANSWER_TIMEOUT_S` of wall
time, after which the behaviour may issue the command again): compressed time would otherwise turn
a few milliseconds of round trip into simulated seconds, and the robot would act on a stale state.
"""

from __future__ import annotations

import numpy as np

from protocol import keys, messages
from protocol.plant import Plant
from robot_sim.cd.generator import check_plant
from robot_sim.outbox import Outbox
from robot_sim.physics.env import PhysicsConfig
from robot_sim.physics.velocity_model import DT_S, VelocityModelConfig
from robot_sim.pilot import MissionConfig, PhysicsPilot

MAX_STEPS_PER_TICK = 200
ANSWER_TIMEOUT_S = 1.0


class PhysicsHost:
    def __init__(
        self, name: str, plant: Plant, seed: np.random.SeedSequence, speed: float, friction_noise: float, epoch: int
    ) -> None:
        self.name = name
        self.plant = plant
        self.speed = speed
        physics = PhysicsConfig(velocity=VelocityModelConfig(friction_noise))
        self.pilot = PhysicsPilot(check_plant(plant), MissionConfig(physics=physics), seed)
        self.outbox = Outbox(epoch)
        self.policy = 0
        self.heard = -1  # seq of the latest event heard
        self.awaiting: tuple[float, int] | None = None  # (wall time, seq heard) when a command went out
        self.last_tick: float | None = None
        self.start: float | None = None
        self.sensor_keys = {s: keys.sensor(name, s) for s in messages.SENSORS}

    def check(self, pairs: frozenset[tuple[str, str]]) -> None:
        """Any policy will do: where it enables no command, the robot goes on searching."""

    def apply(self, version: int, pairs: frozenset[tuple[str, str]]) -> None:
        self.pilot.disabled = pairs
        self.policy = version

    def hear(self, seq: int, state: str) -> None:
        """The DFSA state after event `seq`, from an event or the generator's heartbeat."""
        if seq >= self.heard and state in self.plant.state_index:
            self.heard = seq
            self.pilot.hear_state(state)

    def advance(self, now: float) -> list[tuple[str, bytes]]:
        """Step the simulation up to the wall clock's `now`; what to publish, in order."""
        out = [
            (keys.raw(self.name), messages.encode_many("raw", resent)) for resent in [self.outbox.due(now)] if resent
        ]
        last, self.last_tick = self.last_tick, now
        if self.awaiting is not None:
            sent, seq = self.awaiting
            if self.heard == seq and now - sent < ANSWER_TIMEOUT_S:
                if self.start is not None and last is not None:
                    self.start += now - last  # the simulated clock stands still while it waits
                return out
            self.awaiting = None
        target = (now - (self.start or now)) * self.speed
        for _ in range(MAX_STEPS_PER_TICK):
            if self.pilot.now + DT_S > target + 1e-9:
                break
            command, event = self.pilot.decide()
            if event:
                state = self.pilot.behaviour.state
                nxt = self.plant.state_names[
                    self.plant.delta[self.plant.state_index[state], self.plant.event_index[event]]
                ]
                raw = {"robot": self.name, "t": now, "state": state, "event": event, "next": nxt, "policy": self.policy}
                out.append((keys.raw(self.name), messages.encode("raw", self.outbox.add(raw, now))))
            for sensor, reading in self.pilot.act(command).items():
                out.append((self.sensor_keys[sensor], messages.encode(sensor, {"robot": self.name, **reading})))
            if event:
                self.awaiting = (now, self.heard)
                break
        return out

    def wait_s(self) -> float:
        return DT_S / self.speed
