"""A ring of 16 sonars, as on the Pioneer 2 AT: each a cone built from a fan of ray casts.

A sonar reports the nearest echo inside its cone, with range noise, and now and then a specular miss
(the max range) — the flicker that makes raw thresholding of obstacles noisy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import InputError
from robot_sim.physics.world import World

PIONEER_ANGLES_DEG = (90, 50, 30, 10, -10, -30, -50, -90, -90, -130, -150, -170, 170, 150, 130, 90)


@dataclass(frozen=True)
class SonarConfig:
    rate_hz: float = 10.0
    cone_deg: float = 15.0
    rays_per_cone: int = 5
    min_range_m: float = 0.1
    max_range_m: float = 5.0
    noise_m: float = 0.02
    miss_probability: float = 0.02

    def __post_init__(self) -> None:
        if not (0 < self.cone_deg <= 60 and 1 <= self.rays_per_cone <= 31):
            raise InputError("sonar cone_deg must lie in (0, 60] and rays_per_cone in [1, 31]")
        if not 0 < self.min_range_m < self.max_range_m:
            raise InputError("sonar needs 0 < min_range_m < max_range_m")
        if not (self.noise_m >= 0 and 0 <= self.miss_probability < 1):
            raise InputError("sonar noise_m must be ≥ 0 and miss_probability in [0, 1)")


class SonarRing:
    def __init__(self, config: SonarConfig) -> None:
        self.config = config
        spread = np.linspace(-0.5, 0.5, config.rays_per_cone) * math.radians(config.cone_deg)
        self.angles_rad = np.radians(PIONEER_ANGLES_DEG)
        self.fans = (self.angles_rad[:, None] + spread).ravel()  # every ray of every cone, cone by cone

    def read(self, world: World, now: float, rng: np.random.Generator) -> dict[str, Any]:
        cfg = self.config
        x, y, heading = world.pose
        rays = world.ranges(x, y, heading + self.fans, cfg.max_range_m)
        true = rays.reshape(len(self.angles_rad), -1).min(axis=1)  # the nearest echo in each cone
        ranges = true + rng.normal(0.0, cfg.noise_m, true.size)
        ranges[rng.random(true.size) < cfg.miss_probability] = cfg.max_range_m
        return {
            "t": now,
            "angles_rad": self.angles_rad.tolist(),
            "ranges_m": np.minimum(np.maximum(ranges, cfg.min_range_m), cfg.max_range_m).tolist(),
        }
