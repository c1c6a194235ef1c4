"""Thresholding, the baseline the particle filter is measured against.

Raw thresholding (`confirm_frames=1`) counts a target as found in every camera frame that has a
detection of its kind and as lost in every frame that has none. With `confirm_frames=k` it needs k
frames in a row to change its mind: slower, and the fair baseline at a matched detection delay.
It has the tracker's interface, so the C/D generator and the benchmark can swap one for the other.
"""

from __future__ import annotations

from protocol.errors import InputError


class ThresholdTracker:
    def __init__(self, confirm_frames: int = 1) -> None:
        if confirm_frames < 1:
            raise InputError(f"confirm_frames must be at least 1, got {confirm_frames}")
        self.confirm_frames = confirm_frames
        self.confirmed = False
        self.streak = 0  # frames in a row that disagree with `confirmed`
        self.nearest: tuple[float, float] = (0.0, 0.0)

    def step(self, motion: tuple[float, float, float], detections: list[tuple[float, float]]) -> bool:
        if detections:
            self.nearest = min(detections, key=lambda d: d[1])
        self.streak = self.streak + 1 if bool(detections) != self.confirmed else 0
        if self.streak >= self.confirm_frames:
            self.confirmed, self.streak = bool(detections), 0
        return self.confirmed

    def estimate(self) -> tuple[float, float]:
        return self.nearest
