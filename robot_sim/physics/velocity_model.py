"""The Pioneer 2 AT's velocity response, eqs. 27–28 of the seed: x[n+1] = A x[n] + B u[n], y[n] = C x[n].

u is the commanded [v (mm/s), ω (deg/s)] and y the velocity the robot actually has; the model runs
at `DT_S`. The seed identified it with n4sid at Player's 10 Hz cycle; its 0.1 s step is our
reconstruction (the text does not print the sample time), and it fits Fig. 3: a step settles in
about 1.5 s.

The extracted text lost every minus sign of A, B and C: as printed, A has spectral radius 1.32, so
the model would diverge. We restored the signs by search (every sign pattern of the off-diagonal
entries of A, of B and of C's second row, 4096 × 256 × 16): the chosen one makes A stable
(spectral radius 0.86), gives a DC gain within 0.025 of the identity (command v, get v), and has
the least step overshoot and cross-coupling among the 11 850 patterns whose DC gain is within 0.15
of the identity. The magnitudes are the paper's. `tests/unit/test_velocity_model.py` checks all
three properties.

Commands are clipped to the paper's limits |v| ≤ 300 mm/s, |ω| ≤ 80 deg/s (those of its
identification experiments), and so is the output. Floor friction is process noise on x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.errors import InputError

DT_S = 0.1
V_MAX_MM_S = 300.0
OMEGA_MAX_DEG_S = 80.0

A = np.array(
    [
        [0.8579, -0.0958, -0.3488, 0.0118],
        [-0.0012, 0.6882, 0.1532, 0.0540],
        [-0.1415, -0.3104, 0.6644, -0.5791],
        [-0.0893, 0.2350, 0.3603, 0.6374],
    ]
)
B = np.array([[0.3081, 0.0037], [-0.0032, 0.6524], [0.4281, -0.2781], [0.1809, -0.4719]])
C = np.array([[0.4808, 0.2368, 0.5129, 0.2716], [0.0138, 0.4664, 0.0547, -0.2910]])
LIMITS = np.array([V_MAX_MM_S, OMEGA_MAX_DEG_S])
NOISE_SCALE = np.abs(B) @ LIMITS  # friction noise on each state, per unit of `friction_noise`


@dataclass(frozen=True)
class VelocityModelConfig:
    """`friction_noise`: standard deviation of the process noise on x, relative to the command scale."""

    friction_noise: float = 0.02

    def __post_init__(self) -> None:
        if not 0 <= self.friction_noise <= 1:
            raise InputError(f"friction_noise must lie in [0, 1], got {self.friction_noise}")


class VelocityModel:
    """The identified model with the paper's limits; `step` takes the command and returns y."""

    def __init__(self, config: VelocityModelConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.x = np.zeros(4)

    def reset(self) -> None:
        self.x = np.zeros(4)

    def step(self, v_mm_s: float, omega_deg_s: float) -> tuple[float, float]:
        """Advance one `DT_S`; returns the actual (v mm/s, ω deg/s) after the step."""
        u = np.array([_clip(v_mm_s, V_MAX_MM_S), _clip(omega_deg_s, OMEGA_MAX_DEG_S)])
        self.x = A @ self.x + B @ u
        if self.config.friction_noise:
            self.x += self.rng.normal(0.0, self.config.friction_noise, 4) * NOISE_SCALE
        v, omega = (C @ self.x).tolist()
        return _clip(v, V_MAX_MM_S), _clip(omega, OMEGA_MAX_DEG_S)


def _clip(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)
