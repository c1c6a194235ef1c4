"""`PhysicsRobot`: the simulated Pioneer 2 AT as a Gymnasium-style environment.

`reset(seed)` builds the world and returns the first observation; `step(command)` advances one
fixed step of `DT_S` (the velocity model's cycle) and returns `(observation, reward, terminated,
truncated, info)`. The observation holds the readings due at this step: odometry every step, each
other sensor at its own `rate_hz`. The reward is the number of objects delivered in the step.
Everything random comes from the seed, so the same seed and commands give the same run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from protocol.errors import InputError
from robot_sim.physics.camera import Camera, CameraConfig
from robot_sim.physics.gripper import Gripper, GripperConfig
from robot_sim.physics.laser import Laser, LaserConfig
from robot_sim.physics.sonar import SonarConfig, SonarRing
from robot_sim.physics.velocity_model import DT_S, VelocityModel, VelocityModelConfig
from robot_sim.physics.world import World, WorldConfig

SENSORS = ("sonar", "laser", "camera", "gripper")


class Sensor(Protocol):
    def read(self, world: World, now: float, rng: np.random.Generator) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Command:
    """What the behaviour layer asks for in one step."""

    v_mm_s: float = 0.0
    omega_deg_s: float = 0.0
    gripper: str = ""  # "", "grab" or "drop"


@dataclass(frozen=True)
class PhysicsConfig:
    world: WorldConfig = field(default_factory=WorldConfig)
    velocity: VelocityModelConfig = field(default_factory=VelocityModelConfig)
    sonar: SonarConfig = field(default_factory=SonarConfig)
    laser: LaserConfig = field(default_factory=LaserConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    sensors: tuple[str, ...] = SENSORS

    def __post_init__(self) -> None:
        unknown = set(self.sensors) - set(SENSORS)
        if unknown:
            raise InputError(f"unknown sensors {sorted(unknown)}; choose from {SENSORS}")
        for name in self.sensors:
            period = 1.0 / (getattr(self, name).rate_hz * DT_S)
            if getattr(self, name).rate_hz <= 0 or abs(period - round(period)) > 1e-9:
                raise InputError(f"{name} rate_hz must divide the {1 / DT_S:g} Hz step rate")

    def every(self, name: str) -> int:
        """Steps between two readings of sensor `name`."""
        rate_hz: float = getattr(self, name).rate_hz
        return round(1.0 / (rate_hz * DT_S))


class PhysicsRobot:
    def __init__(self, config: PhysicsConfig | None = None) -> None:
        self.config = config or PhysicsConfig()
        self.world: World | None = None

    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        cfg = self.config
        seeds = np.random.SeedSequence(seed).spawn(3)
        self.rng = np.random.default_rng(seeds[0])  # sensor noise
        self.world = World(cfg.world, np.random.default_rng(seeds[1]))
        self.model = VelocityModel(cfg.velocity, np.random.default_rng(seeds[2]))
        self.gripper = Gripper(cfg.gripper)
        self.sensors: dict[str, Sensor] = {
            "sonar": SonarRing(cfg.sonar),
            "laser": Laser(cfg.laser),
            "camera": Camera(cfg.camera),
            "gripper": self.gripper,
        }
        self.steps = 0
        self.velocity = (0.0, 0.0)
        return self._observe(), {}

    @property
    def now(self) -> float:
        return self.steps * DT_S

    def step(self, command: Command) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self.world is None:
            raise InputError("call reset() before step()")
        v, omega = self.model.step(command.v_mm_s, command.omega_deg_s)
        self.world.drive(v / 1000.0, math.radians(omega), DT_S)
        self.velocity = (v, omega)
        delivered = len(self.gripper.delivered)
        if command.gripper:
            self.gripper.act(command.gripper, self.world, self.rng)
        self.steps += 1
        reward = float(len(self.gripper.delivered) - delivered)
        return self._observe(), reward, False, False, {"delivered": len(self.gripper.delivered)}

    def _observe(self) -> dict[str, Any]:
        world = self.world
        if world is None:
            raise InputError("call reset() before step()")
        x, y, heading = world.pose
        obs: dict[str, Any] = {
            "odometry": {
                "t": self.now,
                "x_m": x,
                "y_m": y,
                "heading_rad": heading,
                "v_mm_s": self.velocity[0],
                "omega_deg_s": self.velocity[1],
            }
        }
        for name in self.config.sensors:
            if self.steps % self.config.every(name) == 0:
                obs[name] = self.sensors[name].read(world, self.now, self.rng)
        return obs
