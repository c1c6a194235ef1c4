"""A Bernoulli particle filter per kind of target, with hysteresis on its existence probability.

The filter keeps r, the probability that a target of its kind is in front of the robot, and
particles for where it is, in the robot's frame (x ahead, y to the left, metres). Each camera frame:
1. predict: move the particles by the robot's motion since the last frame (odometry) plus noise;
   a target survives with probability `p_survive_in_view` inside the field of view and
   `p_survive_out_of_view` outside it (what the robot no longer sees, it soon stops claiming), and
   one appears with probability `p_birth`, born around the detections of the last `birth_frames`
   frames, moved along with the robot (born from the frame it is then weighed against, a lone false
   detection would confirm itself);
2. update with the frame's detections of this kind, by the Bernoulli filter's formulas (Ristic et
   al., 2013): detection probability p_D(x) inside the field of view, Gaussian bearing/range noise,
   uniform false detections of intensity κ;
3. resample (systematic, vectorised, seeded).

`confirmed` turns on when r rises above `r_on` and off when it falls below `r_off`: the hysteresis
that turns a posterior into clean "find" and "lost" events.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol.errors import InputError


@dataclass(frozen=True)
class TrackerConfig:
    particles: int = 256
    birth_frames: int = 3
    r_on: float = 0.9
    r_off: float = 0.1
    p_birth: float = 0.02
    p_survive_in_view: float = 0.995
    p_survive_out_of_view: float = 0.85
    motion_noise_m: float = 0.03
    # what the filter assumes of the camera (robot_sim.physics.camera's defaults, average lighting)
    fov_deg: float = 60.0
    max_range_m: float = 5.0
    p_detect: float = 0.72
    half_range_m: float = 3.5
    bearing_noise_deg: float = 2.0
    range_noise_fraction: float = 0.05
    false_per_frame: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.r_off < self.r_on < 1:
            raise InputError(f"tracker needs 0 < r_off < r_on < 1, got {self.r_off}, {self.r_on}")
        if not 1 <= self.birth_frames <= 50:
            raise InputError(f"tracker birth_frames must lie in [1, 50], got {self.birth_frames}")
        if not 16 <= self.particles <= 100_000:
            raise InputError(f"tracker particles must lie in [16, 100000], got {self.particles}")
        probabilities = (self.p_birth, self.p_survive_in_view, self.p_survive_out_of_view, self.p_detect)
        if not all(0 < p < 1 for p in probabilities):
            raise InputError("tracker probabilities must lie in (0, 1)")
        if min(self.false_per_frame, self.motion_noise_m) <= 0:
            raise InputError("tracker false_per_frame and motion_noise_m must be positive")

    @property
    def clutter_density(self) -> float:
        """False detections of one kind per unit of (bearing rad × range m)."""
        return self.false_per_frame / (math.radians(self.fov_deg) * self.max_range_m)


class TargetTracker:
    """One kind of target. `update(detections, motion, rng)` once per camera frame."""

    def __init__(self, config: TrackerConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.r = 0.0
        self.confirmed = False
        self.xy = np.zeros((config.particles, 2))
        self.w = np.full(config.particles, 1.0 / config.particles)
        self.recent: deque[np.ndarray] = deque(maxlen=config.birth_frames)  # earlier detections, robot frame

    def _polar(self) -> tuple[np.ndarray, np.ndarray]:
        return np.arctan2(self.xy[:, 1], self.xy[:, 0]), np.hypot(self.xy[:, 0], self.xy[:, 1])

    def _p_detect(self, bearing: np.ndarray, rng_m: np.ndarray) -> np.ndarray:
        cfg = self.config
        inside = (np.abs(bearing) <= math.radians(cfg.fov_deg) / 2) & (rng_m <= cfg.max_range_m)
        return np.where(inside, cfg.p_detect / (1.0 + (rng_m / cfg.half_range_m) ** 4), 0.0)

    def _born(self, count: int) -> np.ndarray:
        cfg = self.config
        points = np.vstack(list(self.recent)) if self.recent else np.zeros((0, 2))
        if len(points):
            pick = self.rng.integers(0, len(points), count)
            b = np.arctan2(points[pick, 1], points[pick, 0])
            b = b + self.rng.normal(0, math.radians(cfg.bearing_noise_deg), count)
            r = np.hypot(points[pick, 0], points[pick, 1])
            r = r * (1 + self.rng.normal(0, cfg.range_noise_fraction, count))
        else:
            half = math.radians(cfg.fov_deg) / 2
            b = self.rng.uniform(-half, half, count)
            r = self.rng.uniform(0.2, cfg.max_range_m, count)
        return np.column_stack([r * np.cos(b), r * np.sin(b)])

    def predict(self, dx_m: float, dy_m: float, dtheta_rad: float) -> None:
        """Move the particles by the robot's motion (in its previous frame) and mix in births."""
        cfg = self.config
        self.xy = _moved(self.xy, dx_m, dy_m, dtheta_rad) + self.rng.normal(0.0, cfg.motion_noise_m, self.xy.shape)
        self.recent = deque((_moved(p, dx_m, dy_m, dtheta_rad) for p in self.recent), maxlen=cfg.birth_frames)
        bearing, rng_m = self._polar()
        inside = self._p_detect(bearing, rng_m) > 0
        p_survive = float(np.sum(self.w * np.where(inside, cfg.p_survive_in_view, cfg.p_survive_out_of_view)))
        alive = p_survive * self.r
        born = cfg.p_birth * (1.0 - self.r)
        self.r = alive + born
        n_born = round(cfg.particles * born / self.r)
        if n_born:
            keep = systematic_resample(self.w, self.rng)[: cfg.particles - n_born]
            self.xy = np.vstack([self.xy[keep], self._born(n_born)])
            self.w = np.full(cfg.particles, 1.0 / cfg.particles)

    def update(self, detections: list[tuple[float, float]]) -> None:
        """Bayes' rule with this frame's (bearing rad, range m) detections of the tracker's kind."""
        cfg = self.config
        bearing, rng_m = self._polar()
        p_d = self._p_detect(bearing, rng_m)
        sigma_b = math.radians(cfg.bearing_noise_deg)
        ratio = np.zeros_like(p_d)
        for zb, zr in detections:
            sigma_r = cfg.range_noise_fraction * np.maximum(rng_m, 0.1)
            db = (zb - bearing + math.pi) % (2 * math.pi) - math.pi
            g = np.exp(-0.5 * ((db / sigma_b) ** 2 + ((zr - rng_m) / sigma_r) ** 2)) / (2 * math.pi * sigma_b * sigma_r)
            ratio += g / cfg.clutter_density
        delta = float(np.sum(self.w * p_d) - np.sum(self.w * p_d * ratio))
        self.r = min(1.0, max(0.0, (1.0 - delta) * self.r / (1.0 - delta * self.r)))
        weights = self.w * (1.0 - p_d + p_d * ratio)
        total = weights.sum()
        if total > 0:
            self.w = weights / total
            index = systematic_resample(self.w, self.rng)
            self.xy = self.xy[index]
            self.w = np.full(cfg.particles, 1.0 / cfg.particles)
        if self.r >= cfg.r_on:
            self.confirmed = True
        elif self.r <= cfg.r_off:
            self.confirmed = False

    def step(self, motion: tuple[float, float, float], detections: list[tuple[float, float]]) -> bool:
        """One camera frame: predict by `motion` (dx, dy, dθ), update; returns `confirmed`."""
        self.predict(*motion)
        self.update(detections)
        self.recent.append(np.array([(r * math.cos(b), r * math.sin(b)) for b, r in detections]).reshape(-1, 2))
        return self.confirmed

    def estimate(self) -> tuple[float, float]:
        """(bearing rad, range m) of the target: the particles' weighted median range, mean bearing."""
        bearing, rng_m = self._polar()
        order = np.argsort(rng_m)
        median = rng_m[order][np.searchsorted(np.cumsum(self.w[order]), 0.5)]
        return float(np.arctan2(np.sum(self.w * np.sin(bearing)), np.sum(self.w * np.cos(bearing)))), float(median)


def _moved(xy: np.ndarray, dx_m: float, dy_m: float, dtheta_rad: float) -> np.ndarray:
    """Points of the robot's previous frame, seen from its frame after it moved by (dx, dy, dθ)."""
    c, s = math.cos(dtheta_rad), math.sin(dtheta_rad)
    shifted = xy - (dx_m, dy_m)
    return np.column_stack([c * shifted[:, 0] + s * shifted[:, 1], -s * shifted[:, 0] + c * shifted[:, 1]])


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling, vectorised, from a seeded generator; safe when the cumsum ends below 1."""
    k = len(weights)
    positions = (rng.random() + np.arange(k)) / k
    cumulative = np.cumsum(weights)
    cumulative /= cumulative[-1]
    return np.minimum(np.searchsorted(cumulative, positions, side="right"), k - 1)
