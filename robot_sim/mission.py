"""One physics robot's whole mission in one process: world, behaviour, C/D generator, policy.

`Mission` wires the pieces exactly as the agents do across processes — the robot steps its world
and publishes readings, the C/D generator turns them into events, the behaviour hears the DFSA
state back and executes commands the policy allows — but in a single deterministic loop. Tests,
benchmarks and `lmid plot world` use it; `policy_for` lets a caller swap the policy as it goes,
like the supervisor does live.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from protocol.errors import Rejected
from protocol.plant import Plant
from robot_sim.cd.generator import CDGenerator
from robot_sim.pilot import Disabled, MissionConfig, PhysicsPilot

PolicyFor = Callable[["MissionRecord"], Disabled]


@dataclass
class MissionRecord:
    """What a run produced: events as (t, state, event, next) names, the path, deliveries."""

    events: list[tuple[float, str, str, str]] = field(default_factory=list)
    path: list[tuple[float, float]] = field(default_factory=list)
    delivered: list[str] = field(default_factory=list)
    rejected: int = 0
    sim_s: float = 0.0


class Mission:
    def __init__(self, plant: Plant, config: MissionConfig, seed: int) -> None:
        self.plant = plant
        pilot_seed, cd_seed = np.random.SeedSequence(seed).spawn(2)
        self.pilot = PhysicsPilot(plant, config, pilot_seed)
        self.cd = CDGenerator(plant, config.cd, np.random.default_rng(cd_seed))
        self.record = MissionRecord()

    def run(self, duration_s: float, policy_for: PolicyFor | None = None) -> MissionRecord:
        """Run `duration_s` more simulated seconds; `policy_for(record)` is asked after every event."""
        pilot = self.pilot
        end = pilot.now + duration_s
        while pilot.now < end - 1e-9:
            for name, reading in pilot.sensed.items():
                self._emit(self.cd.feed(name, reading), policy_for)
            pilot.hear_state(self.cd.state_name)
            command, event = pilot.decide()
            if event:
                try:
                    self._emit([self.cd.command(pilot.behaviour.state, event)], policy_for)
                except Rejected:
                    self.record.rejected += 1
            pilot.act(command)
            x, y, _ = pilot.world.pose
            self.record.path.append((x, y))
        self.record.delivered = list(pilot.robot.gripper.delivered)
        self.record.sim_s = pilot.now
        return self.record

    def _emit(self, events: list[tuple[int, int]], policy_for: PolicyFor | None) -> None:
        names, evnames, delta = self.plant.state_names, self.plant.event_names, self.plant.delta
        for s, e in events:
            self.record.events.append((self.pilot.now, names[s], evnames[e], names[delta[s, e]]))
            if policy_for is not None:
                self.pilot.disabled = policy_for(self.record)
