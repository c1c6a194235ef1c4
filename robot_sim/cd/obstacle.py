"""The distance to the nearest obstacle ahead, smoothed by a Kalman filter, with hysteresis.

The measurement is the smallest range within ±`front_half_deg` of the heading, from the laser scan and
the front sonars, whichever came last. filterpy's `KalmanFilter` tracks [distance, rate] with a
constant-rate model, so a single specular sonar miss or a noisy beam does not flip the state.
`blocked` turns on below `enter_m` and off above `leave_m`. The innovation covariance is 1 × 1, so
its inverse is a reciprocal: filterpy lets us set `inv`, and numpy's general inverse costs more than
the rest of an update.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.errors import InputError


@dataclass(frozen=True)
class ObstacleConfig:
    enter_m: float = 0.6
    leave_m: float = 0.9
    front_half_deg: float = 30.0
    measurement_noise_m: float = 0.15
    rate_noise_m_s: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.enter_m < self.leave_m:
            raise InputError(f"obstacle needs 0 < enter_m < leave_m, got {self.enter_m}, {self.leave_m}")
        if not 0 < self.front_half_deg <= 90:
            raise InputError(f"obstacle front_half_deg must lie in (0, 90], got {self.front_half_deg}")


class ObstacleFilter:
    def __init__(self, config: ObstacleConfig) -> None:
        # imported here, not with the module: filterpy.kalman imports scipy.stats, 1.5 s of start-up on a
        # slow machine, and the robot's process imports this package to check plants but filters nothing
        from filterpy.kalman import KalmanFilter

        self.config = config
        self.kf = KalmanFilter(dim_x=2, dim_z=1)
        self.kf.x = np.array([[10.0], [0.0]])
        self.kf.H = np.array([[1.0, 0.0]])
        self.kf.P *= 10.0
        self.kf.R *= config.measurement_noise_m**2
        self.kf.inv = np.reciprocal  # of the 1 × 1 innovation covariance
        self.blocked = False
        self.time: float | None = None

    def front_range(self, angles_rad: Sequence[float], ranges_m: Sequence[float]) -> float:
        """The smallest of `ranges_m` whose beam lies within ±`front_half_deg`, or ∞ if none does."""
        front = np.asarray(ranges_m)[_within(tuple(angles_rad), math.radians(self.config.front_half_deg))]
        return float(front.min()) if front.size else math.inf

    def step(self, now: float, measured_m: float) -> bool:
        """Fold in one front-range measurement taken at `now`; returns `blocked`."""
        if self.time is not None and now > self.time:
            dt = now - self.time
            self.kf.F, self.kf.Q = _constant_rate(dt, self.config.rate_noise_m_s)
            self.kf.predict()
        self.time = now
        if math.isfinite(measured_m):
            self.kf.update(np.array([[measured_m]]))
        distance = float(self.kf.x[0, 0])
        if distance < self.config.enter_m:
            self.blocked = True
        elif distance > self.config.leave_m:
            self.blocked = False
        return self.blocked


@functools.lru_cache(maxsize=16)
def _within(angles_rad: tuple[float, ...], half_rad: float) -> np.ndarray:
    """Which beams lie within ±`half_rad` (read-only): a scanner's beams are the same every scan."""
    mask: np.ndarray = np.abs(np.array(angles_rad)) <= half_rad
    mask.flags.writeable = False
    return mask


@functools.lru_cache(maxsize=64)
def _constant_rate(dt: float, rate_noise_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The constant-rate model's F and Q over `dt`, read-only: the gaps between readings, differences of
    multiples of the 0.1 s step, take a few dozen values in floating point."""
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = rate_noise_m_s**2 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    f.flags.writeable = q.flags.writeable = False
    return f, q
