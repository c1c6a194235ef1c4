"""Plausible sensor readings: what the C/D generator's filters can take without breaking.

The wire schema (`protocol.messages`) already guarantees fields of the right types and finite
numbers. A reading can still be absurd, a pose a light-year away, a laser of a million beams, a
bearing of 10¹⁵ radians, and a particle filter fed one goes to NaN and fails its next resampling.
`check` refuses such a reading with `Rejected("bad_field", ...)` before any filter sees it. The
bounds are far outside anything a Pioneer-class robot senses, so no real reading is refused.
"""

from __future__ import annotations

import math
from typing import Any

from protocol.errors import Reason, Rejected

MAX_POSITION_M = 1e4  # no arena is 10 km across
MAX_RANGE_M = 1e3
MAX_SPEED_MM_S = 1e5
MAX_RATE_DEG_S = 1e5
MAX_BEAMS = 10_000
MAX_DETECTIONS = 256
MAX_TIME_S = 1e9  # simulated seconds: thirty years
# Odometry heading is unwrapped: it accumulates every turn the robot makes, so a long mission
# passes ±4π. A million radians is some 160 000 turns, and sin/cos stay exact far beyond it.
MAX_HEADING_RAD = 1e6


def check(sensor: str, reading: dict[str, Any]) -> None:
    """Raise `Rejected` unless `reading` is one a real robot could send."""
    _within(reading["t"], 0.0, MAX_TIME_S, f"{sensor}.t")
    if sensor == "odometry":
        for name in ("x_m", "y_m"):
            _within(reading[name], -MAX_POSITION_M, MAX_POSITION_M, f"odometry.{name}")
        _within(reading["heading_rad"], -MAX_HEADING_RAD, MAX_HEADING_RAD, "odometry.heading_rad")
        _within(reading["v_mm_s"], -MAX_SPEED_MM_S, MAX_SPEED_MM_S, "odometry.v_mm_s")
        _within(reading["omega_deg_s"], -MAX_RATE_DEG_S, MAX_RATE_DEG_S, "odometry.omega_deg_s")
    elif sensor in ("sonar", "laser"):
        ranges = reading["ranges_m"]
        if len(ranges) > MAX_BEAMS or not all(0.0 <= r <= MAX_RANGE_M for r in ranges):
            raise Rejected(
                Reason.BAD_FIELD, f"{sensor}: {len(ranges)} ranges, or a range outside [0, {MAX_RANGE_M:g}] m"
            )
        if sensor == "sonar" and not all(-4 * math.pi <= a <= 4 * math.pi for a in reading["angles_rad"]):
            raise Rejected(Reason.BAD_FIELD, "sonar: an angle outside ±4π")
        if sensor == "laser":
            _within(reading["angle_min_rad"], -4 * math.pi, 4 * math.pi, "laser.angle_min_rad")
            _within(reading["angle_increment_rad"], -math.pi, math.pi, "laser.angle_increment_rad")
    elif sensor == "camera":
        detections = reading["detections"]
        if len(detections) > MAX_DETECTIONS:
            raise Rejected(Reason.BAD_FIELD, f"camera: {len(detections)} detections")
        for d in detections:
            _within(d["bearing_rad"], -4 * math.pi, 4 * math.pi, "camera detection bearing_rad")
            _within(d["range_m"], 0.0, MAX_RANGE_M, "camera detection range_m")
        _within(reading["lighting"], 0.0, 10.0, "camera.lighting")


def _within(value: float, low: float, high: float, what: str) -> None:
    if not low <= value <= high:
        raise Rejected(Reason.BAD_FIELD, f"{what} = {value:.6g} lies outside [{low:g}, {high:g}]")
