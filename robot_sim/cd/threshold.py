"""Thresholding, the baseline the particle filter is measured against.

Raw thresholding (`confirm_frames=1`) counts a target as found in every camera frame that has a
detection of its kind and as lost in every frame that has none. With `confirm_frames=k` it needs k
frames in a row to change its mind: slower, and the fair baseline at a matched detection delay.
It has the interface of `tracker.TargetTracker` (one instance follows every kind), so the C/D
generator and the benchmark can swap one for the other.
"""

from __future__ import annotations

from collections.abc import Sequence

from protocol.errors import InputError
from robot_sim.cd.tracker import Detections, Motion


class ThresholdTracker:
    def __init__(self, kinds: Sequence[str], confirm_frames: int = 1) -> None:
        if confirm_frames < 1:
            raise InputError(f"confirm_frames must be at least 1, got {confirm_frames}")
        self.kinds = tuple(kinds)
        self.confirm_frames = confirm_frames
        self.confirmed = dict.fromkeys(self.kinds, False)
        self.streak = dict.fromkeys(self.kinds, 0)  # frames in a row that disagree with `confirmed`
        self.nearest = dict.fromkeys(self.kinds, (0.0, 0.0))

    def step(self, motion: Motion, detections: Detections) -> dict[str, bool]:
        for kind in self.kinds:
            seen = bool(detections.get(kind))
            if seen:
                self.nearest[kind] = min(detections[kind], key=lambda d: d[1])
            self.streak[kind] = self.streak[kind] + 1 if seen != self.confirmed[kind] else 0
            if self.streak[kind] >= self.confirm_frames:
                self.confirmed[kind], self.streak[kind] = seen, 0
        return self.confirmed

    def estimate(self, kind: str) -> tuple[float, float]:
        return self.nearest[kind]
