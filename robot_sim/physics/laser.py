"""A 180° laser scanner (the seed's SICK LMS200), published with the fields of a ROS LaserScan."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import InputError
from robot_sim.physics.world import World


@dataclass(frozen=True)
class LaserConfig:
    rate_hz: float = 5.0
    resolution_deg: float = 1.0
    min_range_m: float = 0.05
    max_range_m: float = 8.0
    noise_m: float = 0.01

    def __post_init__(self) -> None:
        if not 0.25 <= self.resolution_deg <= 10:
            raise InputError(f"laser resolution_deg must lie in [0.25, 10], got {self.resolution_deg}")
        if not 0 < self.min_range_m < self.max_range_m:
            raise InputError("laser needs 0 < min_range_m < max_range_m")
        if self.noise_m < 0:
            raise InputError("laser noise_m must be ≥ 0")


class Laser:
    def __init__(self, config: LaserConfig) -> None:
        self.config = config
        count = round(180 / config.resolution_deg) + 1
        self.angles_rad = np.linspace(-math.pi / 2, math.pi / 2, count)

    def read(self, world: World, now: float, rng: np.random.Generator) -> dict[str, Any]:
        cfg = self.config
        x, y, heading = world.pose
        true = world.ranges(x, y, heading + self.angles_rad, cfg.max_range_m)
        noisy = true + rng.normal(0.0, cfg.noise_m, true.size)
        ranges = np.minimum(np.maximum(noisy, cfg.min_range_m), cfg.max_range_m)
        return {
            "t": now,
            "angle_min_rad": float(self.angles_rad[0]),
            "angle_max_rad": float(self.angles_rad[-1]),
            "angle_increment_rad": float(self.angles_rad[1] - self.angles_rad[0]),
            "range_min_m": cfg.min_range_m,
            "range_max_m": cfg.max_range_m,
            "ranges_m": ranges.tolist(),
        }
