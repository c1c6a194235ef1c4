"""A Bernoulli particle filter per kind of target, with hysteresis on its existence probability.

`TargetTracker` runs one filter per kind, all of them stepped together on arrays that hold every
kind's particles one after the other: the three kinds cost one set of numpy calls, not three (on a
slow machine a numpy call costs microseconds whatever its size). Each filter keeps r, the
probability that a target of its kind is in front of the robot, and particles for where it is, in
the robot's frame (x ahead, y to the left, metres). Each camera frame:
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
Every update ends with a resample, so between frames the particles are equally weighted and need
no weights; a birth replaces the last particles (those of the previous frame's births first).

`confirmed` turns on when r rises above `r_on` and off when it falls below `r_off`: the hysteresis
that turns a posterior into clean "find" and "lost" events.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Mapping, Sequence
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
        if not 0 < self.fov_deg <= 180:
            raise InputError(f"tracker fov_deg must lie in (0, 180], got {self.fov_deg}")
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


Detections = Mapping[str, Sequence[tuple[float, float]]]  # per kind: (bearing rad, range m) of this frame
Motion = tuple[float, float, float]  # (dx, dy, dθ) of the robot since the last frame, in its previous frame


class TargetTracker:
    """One Bernoulli filter per kind in `kinds`; `step(motion, detections)` once per camera frame."""

    def __init__(self, config: TrackerConfig, kinds: Sequence[str], rng: np.random.Generator) -> None:
        self.config = config
        self.kinds = tuple(kinds)
        self.rng = rng
        self.r = [0.0] * len(self.kinds)
        self.confirmed = dict.fromkeys(self.kinds, False)
        # x ahead, y to the left (robot frame, m): `particles` columns for the first kind, then the next
        self.xy = np.zeros((2, len(self.kinds) * config.particles))
        # the detections of the last `birth_frames` frames, oldest first: x, y (robot frame) and the kind's
        # index; and how many each of those frames had
        self.recent_xy = np.zeros((2, 0))
        self.recent_kind = np.zeros(0, dtype=np.intp)
        self.recent_counts: deque[int] = deque(maxlen=config.birth_frames)
        self._estimates: dict[str, tuple[float, float]] | None = None

    def step(self, motion: Motion, detections: Detections) -> dict[str, bool]:
        """One camera frame: predict by `motion`, update with this frame's detections; returns `confirmed`."""
        self.predict(motion)
        self.update(detections)
        points = [(r * math.cos(b), r * math.sin(b), k) for k, kind in enumerate(self.kinds)
                  for b, r in detections.get(kind, ())]  # fmt: skip
        self.recent_counts.append(len(points))
        first = len(self.recent_kind) - (sum(self.recent_counts) - len(points))  # the oldest frame still recent
        self.recent_xy, self.recent_kind = self.recent_xy[:, first:], self.recent_kind[first:]
        if points:
            x, y, kind = zip(*points, strict=True)
            self.recent_xy = np.hstack([self.recent_xy, [x, y]])
            self.recent_kind = np.r_[self.recent_kind, kind]
        return self.confirmed

    def predict(self, motion: Motion) -> None:
        """Move the particles by the robot's motion (in its previous frame) and mix in births."""
        cfg = self.config
        self.xy = _moved(self.xy, motion) + self.rng.normal(0.0, cfg.motion_noise_m, self.xy.shape)
        if self.recent_kind.size:
            self.recent_xy = _moved(self.recent_xy, motion)
        in_view = self._in_view(self.xy, _range_sq(self.xy)).reshape(len(self.kinds), -1).sum(axis=1).tolist()
        n_born = []
        for k, (r, seen) in enumerate(zip(self.r, in_view, strict=True)):
            p_survive = cfg.p_survive_out_of_view + (cfg.p_survive_in_view - cfg.p_survive_out_of_view) * (
                seen / cfg.particles
            )
            born = cfg.p_birth * (1.0 - r)
            self.r[k] = p_survive * r + born
            n_born.append(round(cfg.particles * born / self.r[k]))
        if any(n_born):
            births = self._born(n_born)
            for k, n in enumerate(n_born):  # births replace the last n particles of the kind
                end = (k + 1) * cfg.particles
                self.xy[:, end - n : end] = births[:, sum(n_born[:k]) : sum(n_born[: k + 1])]

    def update(self, detections: Detections) -> None:
        """Bayes' rule with this frame's (bearing rad, range m) detections of each kind."""
        cfg = self.config
        range_sq = _range_sq(self.xy)
        q = range_sq / cfg.half_range_m**2
        p_d = np.where(self._in_view(self.xy, range_sq), cfg.p_detect / (1.0 + q * q), 0.0)
        weights = 1.0 - p_d  # p_D < 1, so every weight is positive
        if any(detections.get(kind) for kind in self.kinds):
            weights += p_d * self._likelihood_ratio(np.sqrt(range_sq), detections)
        cumulative = np.cumsum(weights.reshape(len(self.kinds), -1), axis=1)
        for k, (kind, total) in enumerate(zip(self.kinds, cumulative[:, -1].tolist(), strict=True)):
            # with equal prior weights, Δ = Σ w (p_D − p_D·ratio) is 1 − the mean of the new weights
            delta, r = 1.0 - total / cfg.particles, self.r[k]
            self.r[k] = r = min(max((1.0 - delta) * r / (1.0 - delta * r), 0.0), 1.0)
            if r >= cfg.r_on:
                self.confirmed[kind] = True
            elif r <= cfg.r_off:
                self.confirmed[kind] = False
        self.xy = np.take(self.xy, systematic_resample(cumulative, self.rng), axis=1)
        self._estimates = None

    def estimate(self, kind: str) -> tuple[float, float]:
        """(bearing rad, range m) of the target of `kind`: the particles' median range, mean bearing."""
        if self._estimates is None:
            x, y = self.xy.reshape(2, len(self.kinds), -1)
            middle = (self.config.particles - 1) // 2  # the particles are equally weighted
            median = np.sqrt(np.partition(x * x + y * y, middle, axis=1)[:, middle])
            bearing = np.arctan2(y, x)
            mean = np.arctan2(np.sin(bearing).sum(1), np.cos(bearing).sum(1))
            self._estimates = dict(zip(self.kinds, zip(mean.tolist(), median.tolist(), strict=True), strict=True))
        return self._estimates[kind]

    def _in_view(self, xy: np.ndarray, range_sq: np.ndarray) -> np.ndarray:
        """Which particles lie in the field of view: |bearing| ≤ half the view ⇔ x·sin(half) ≥ |y|·cos(half)."""
        cfg = self.config
        half = math.radians(cfg.fov_deg) / 2
        seen: np.ndarray = (xy[0] * math.sin(half) >= np.abs(xy[1]) * math.cos(half)) & (range_sq <= cfg.max_range_m**2)
        return seen

    def _likelihood_ratio(self, rng_m: np.ndarray, detections: Detections) -> np.ndarray:
        """Σ over this frame's detections of its kind of g(z | x) / κ, per particle."""
        cfg = self.config
        seen = [list(detections.get(kind, ())) for kind in self.kinds]
        most = max(map(len, seen))
        # (kinds, detections, 1) against (kinds, 1, particles); a kind with fewer detections is padded
        # with detections at infinite range, whose likelihood is exactly 0
        z = np.array([[*d, *[(0.0, math.inf)] * (most - len(d))] for d in seen])[..., None]
        bearing = np.arctan2(self.xy[1], self.xy[0]).reshape(len(self.kinds), 1, -1)
        rng_m = rng_m.reshape(len(self.kinds), 1, -1)
        sigma_b = math.radians(cfg.bearing_noise_deg)
        sigma_r = cfg.range_noise_fraction * np.maximum(rng_m, 0.1)
        db = (z[:, :, 0] - bearing + math.pi) % (2 * math.pi) - math.pi
        g = np.exp(-0.5 * ((db / sigma_b) ** 2 + ((z[:, :, 1] - rng_m) / sigma_r) ** 2))
        g /= 2 * math.pi * sigma_b * sigma_r * cfg.clutter_density
        ratio: np.ndarray = g.sum(axis=1).ravel()
        return ratio

    def _born(self, n_born: list[int]) -> np.ndarray:
        """n_born[k] new particles of kind k, one kind after the other: around the kind's recent detections,
        or, for a kind with none, anywhere in the field of view."""
        cfg = self.config
        half = math.radians(cfg.fov_deg) / 2
        total = sum(n_born)
        b = self.rng.uniform(-half, half, total)
        r = self.rng.uniform(0.2, cfg.max_range_m, total)
        for k in sorted(set(self.recent_kind.tolist())):  # kinds seen lately: born around those sightings instead
            n, start = n_born[k], sum(n_born[:k])
            if not n:
                continue
            near = self.recent_xy[:, self.recent_kind == k]
            pick = near[:, self.rng.integers(0, near.shape[1], n)]
            noise_b = self.rng.normal(0, math.radians(cfg.bearing_noise_deg), n)
            noise_r = self.rng.normal(0, cfg.range_noise_fraction, n)
            b[start : start + n] = np.arctan2(pick[1], pick[0]) + noise_b
            r[start : start + n] = np.hypot(pick[0], pick[1]) * (1 + noise_r)
        return np.array([r * np.cos(b), r * np.sin(b)])


def _range_sq(xy: np.ndarray) -> np.ndarray:
    """Squared range of points (x, y) stacked on the first axis."""
    squared: np.ndarray = xy[0] * xy[0] + xy[1] * xy[1]
    return squared


def _moved(xy: np.ndarray, motion: Motion) -> np.ndarray:
    """Points (x, y) of the robot's previous frame, stacked on the first axis, seen from its frame after `motion`."""
    dx_m, dy_m, dtheta_rad = motion
    c, s = math.cos(dtheta_rad), math.sin(dtheta_rad)
    seen: np.ndarray = np.array([[c, s], [-s, c]]) @ (xy - np.array([[dx_m], [dy_m]]))
    return seen


def systematic_resample(cumulative: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling of each row of `cumulative` (rows × n, each row's cumulative weights), vectorised,
    from a seeded generator; safe when a row does not end at 1.

    Returns indices into the flattened rows: row k picks among k·n … k·n + n − 1. The rows are
    searched as one sorted array, row k's normalised cumulative weights and positions shifted up by k.
    """
    rows, n = cumulative.shape
    shift, grid, last = _grid(rows, n)
    positions = grid + rng.random((rows, 1)) / n
    index = np.searchsorted((cumulative / cumulative[:, -1:] + shift).ravel(), positions.ravel(), side="right")
    picked: np.ndarray = np.minimum(index, last)
    return picked


@functools.lru_cache(maxsize=8)
def _grid(rows: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For `systematic_resample`: each row's shift, its evenly spaced positions (before the random offset),
    and each flattened position's last index in its row."""
    shift = np.arange(rows, dtype=float)[:, None]
    grid = (shift, np.arange(n) / n + shift, np.repeat(np.arange(1, rows + 1) * n - 1, n))
    for array in grid:
        array.flags.writeable = False  # shared by every call
    return grid
