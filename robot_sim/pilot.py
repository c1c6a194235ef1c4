"""`PhysicsPilot`: the physics robot and its behaviour layer, stepped together.

Each `step` hands the behaviour the latest reading of every sensor and the DFSA state last heard
from the C/D generator, executes the velocity command it returns, and gives back the readings due
now and the controllable event executed (if any). The `lmid robot --sim physics` agent and the
in-process `Mission` both drive the robot through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.plant import Plant
from robot_sim.cd.generator import CDConfig
from robot_sim.physics.behaviour import Behaviour, BehaviourConfig
from robot_sim.physics.env import PhysicsConfig, PhysicsRobot
from robot_sim.physics.world import World

Disabled = frozenset[tuple[str, str]]


@dataclass(frozen=True)
class MissionConfig:
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    cd: CDConfig = field(default_factory=CDConfig)


class PhysicsPilot:
    def __init__(self, plant: Plant, config: MissionConfig, seed: np.random.SeedSequence) -> None:
        robot_seed, behaviour_seed = seed.spawn(2)
        self.robot = PhysicsRobot(config.physics)
        self.sensed, _ = self.robot.reset(seed=int(robot_seed.generate_state(1)[0]))
        self.world: World = self.robot.world  # type: ignore[assignment]  # reset() built it
        self.behaviour = Behaviour(
            plant,
            config.behaviour,
            np.random.default_rng(behaviour_seed),
            config.physics.world.home,
            config.physics.world.goal,
        )
        self.latest: dict[str, Any] = dict(self.sensed)
        self.disabled: Disabled = frozenset()

    @property
    def now(self) -> float:
        return self.robot.now

    def hear_state(self, state: str) -> None:
        self.behaviour.observe_state(state, self.robot.now)

    def decide(self) -> tuple[Any, str]:
        """The behaviour's command for this step and the controllable event it executes now."""
        return self.behaviour.step(self.robot.now, self.latest, lambda s, e: (s, e) not in self.disabled)

    def act(self, command: Any) -> dict[str, Any]:
        """Execute the command for one step; the readings due after it."""
        self.sensed, *_ = self.robot.step(command)
        self.latest.update(self.sensed)
        return self.sensed
