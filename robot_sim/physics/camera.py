"""A colour camera that recognises objects, the goal and home, as the seed's Sony EVI D30 did.

Each frame reports detections (kind, bearing, range) of the landmarks in its field of view and not
hidden behind an obstacle. A landmark at range r is detected with probability
p0 · lighting / (1 + (r / r50)⁴); the lighting varies slowly in time and is dimmer on the arena's
right half. Bearing and range carry Gaussian noise, and a Poisson number of false detections
(random kind, bearing and range) appears in every frame. This is the noise that makes raw
thresholding flicker between "find" and "lost".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import InputError
from robot_sim.physics.world import World, bearing

KINDS = ("object1", "object2", "goal", "home")


@dataclass(frozen=True)
class CameraConfig:
    rate_hz: float = 10.0
    fov_deg: float = 60.0
    max_range_m: float = 5.0
    p_detect: float = 0.9
    half_range_m: float = 3.5  # r50: where detection probability halves in full light
    lighting_depth: float = 0.4  # lighting swings between 1 and 1 − depth
    lighting_period_s: float = 120.0
    bearing_noise_deg: float = 2.0
    range_noise_fraction: float = 0.05
    false_per_frame: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.fov_deg <= 180:
            raise InputError(f"camera fov_deg must lie in (0, 180], got {self.fov_deg}")
        if not (0 < self.p_detect <= 1 and 0 <= self.lighting_depth < 1):
            raise InputError("camera p_detect must lie in (0, 1] and lighting_depth in [0, 1)")
        if min(self.max_range_m, self.half_range_m, self.lighting_period_s) <= 0:
            raise InputError("camera ranges and lighting period must be positive")
        if min(self.bearing_noise_deg, self.range_noise_fraction, self.false_per_frame) < 0:
            raise InputError("camera noise levels must be ≥ 0")

    @property
    def half_fov_rad(self) -> float:
        return math.radians(self.fov_deg) / 2


class Camera:
    def __init__(self, config: CameraConfig) -> None:
        self.config = config

    def lighting(self, x: float, now: float, width_m: float) -> float:
        cfg = self.config
        swing = 0.5 + 0.5 * math.sin(2 * math.pi * now / cfg.lighting_period_s + 3.0 * x / width_m)
        return 1.0 - cfg.lighting_depth * swing

    def p_detect(self, range_m: float, lighting: float) -> float:
        cfg = self.config
        return cfg.p_detect * lighting / (1.0 + (range_m / cfg.half_range_m) ** 4)

    def sightings(self, world: World) -> list[tuple[str, float, float]]:
        """(kind, bearing, range) of every landmark the camera could see now: in range, in view, not hidden."""
        cfg = self.config
        x, y, _ = pose = world.pose
        out = []
        for kind, tx, ty in world.landmarks():
            r = math.hypot(tx - x, ty - y)
            angle = bearing(pose, tx, ty)
            if r <= cfg.max_range_m and abs(angle) <= cfg.half_fov_rad and world.visible(x, y, tx, ty):
                out.append((kind, angle, r))
        return out

    def read(self, world: World, now: float, rng: np.random.Generator) -> dict[str, Any]:
        cfg = self.config
        light = self.lighting(world.pose[0], now, world.config.width_m)
        detections = []
        for kind, angle, r in self.sightings(world):
            if rng.random() >= self.p_detect(r, light):
                continue
            detections.append(
                {
                    "kind": kind,
                    "bearing_rad": angle + rng.normal(0.0, math.radians(cfg.bearing_noise_deg)),
                    "range_m": max(0.05, r * (1.0 + rng.normal(0.0, cfg.range_noise_fraction))),
                }
            )
        for _ in range(rng.poisson(cfg.false_per_frame)):
            detections.append(
                {
                    "kind": KINDS[int(rng.integers(0, 3))],
                    "bearing_rad": float(rng.uniform(-cfg.half_fov_rad, cfg.half_fov_rad)),
                    "range_m": float(rng.uniform(0.3, cfg.max_range_m)),
                }
            )
        return {"t": now, "lighting": light, "detections": detections}
