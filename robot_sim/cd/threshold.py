"""Raw thresholding, the baseline the particle filter is measured against.

A target counts as found in every camera frame that has a detection of its kind, and as lost in
every frame that has none. It has the tracker's interface, so the C/D generator and the benchmark
can swap one for the other.
"""

from __future__ import annotations


class ThresholdTracker:
    def __init__(self) -> None:
        self.confirmed = False
        self.nearest: tuple[float, float] = (0.0, 0.0)

    def step(self, motion: tuple[float, float, float], detections: list[tuple[float, float]]) -> bool:
        self.confirmed = bool(detections)
        if detections:
            self.nearest = min(detections, key=lambda d: d[1])
        return self.confirmed

    def estimate(self) -> tuple[float, float]:
        return self.nearest
