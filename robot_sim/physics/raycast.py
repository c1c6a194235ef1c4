"""Ray casts against the world's static shapes, many rays at once, as numpy does them.

The sonar ring casts 80 rays a step and the laser 181 every other step. pymunk's
`segment_query_first` costs 8–20 µs a call on a slow machine, almost all of it Python around the
C call, so `StaticGeometry` casts a whole scan in a few array operations instead. It reads the shapes
from the pymunk space (pymunk stays the one place the geometry is defined) and answers what
`space.segment_query_first(a, b, 0, filter)` answers for them, up to rounding
(`tests/unit/test_physics.py` checks it against pymunk):
- the world's shapes are axis-aligned: box obstacles (polygons of radius 0) and walls (segments
  of radius r along x or y), each wall a box 2r wide around its segment plus a circle of radius r
  at each end;
- a ray p + t·u (u a unit vector) is inside a box while it is between both pairs of its sides, so
  it enters the box at the later of the two distances t at which it comes between a pair, and
  leaves it at the earlier of the two at which it goes out of one (the slab test); it meets a
  circle where |p + t·u − centre| = radius;
- a ray that starts inside a shape (or on its edge) meets it at t = 0, as in pymunk.
`ranges` gives, per ray, the distance to the first shape it meets, or the maximum range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from protocol.errors import InputError

TINY = 1e-300  # stands in for a zero direction component: (side − start) / TINY keeps the sign, and 0 on a side


@dataclass(frozen=True)
class StaticGeometry:
    """Boxes as columns of their sides (x0 over x1, y0 over y1), and circles; rays run along the last axis."""

    xs: np.ndarray  # (2 · boxes, 1): every box's x_min, then every box's x_max
    ys: np.ndarray  # (2 · boxes, 1)
    centres_x: np.ndarray  # (circles, 1)
    centres_y: np.ndarray
    radii_sq: np.ndarray

    @classmethod
    def of_shapes(cls, shapes: list[pymunk.Shape]) -> StaticGeometry:
        """The geometry of static `shapes`: axis-aligned boxes, and segments of radius > 0 along an axis."""
        boxes: list[tuple[float, float, float, float]] = []
        circles: set[tuple[float, float, float]] = set()  # walls that meet at a corner share its circle
        for shape in shapes:
            if isinstance(shape, pymunk.Poly) and shape.radius == 0 and _is_box(shape.get_vertices()):
                xs, ys = zip(*shape.get_vertices(), strict=True)
                boxes.append((min(xs), max(xs), min(ys), max(ys)))
            elif isinstance(shape, pymunk.Segment) and shape.radius > 0 and _along_an_axis(shape.a, shape.b):
                a, b, r = shape.a, shape.b, shape.radius
                wide, tall = r * (a.x == b.x), r * (a.y == b.y)  # the box is 2r across the segment, not along it
                boxes.append((min(a.x, b.x) - wide, max(a.x, b.x) + wide, min(a.y, b.y) - tall, max(a.y, b.y) + tall))
                circles |= {(a.x, a.y, r), (b.x, b.y, r)}
            else:
                raise InputError(f"ray casts handle axis-aligned boxes and round segments along an axis, not {shape!r}")
        sides = np.array(boxes).reshape(-1, 4)
        round_ends = np.array(sorted(circles)).reshape(-1, 3)
        return cls(
            np.r_[sides[:, 0], sides[:, 1]][:, None],
            np.r_[sides[:, 2], sides[:, 3]][:, None],
            round_ends[:, :1],
            round_ends[:, 1:2],
            round_ends[:, 2:] ** 2,
        )

    def ranges(self, x: float, y: float, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        """Distance along each ray from (x, y) at `angles_rad` to the first shape, or `max_range_m`."""
        ux, uy = np.cos(angles_rad), np.sin(angles_rad)
        ranges: np.ndarray = np.minimum(
            np.minimum(self._box_hit(x, y, ux, uy), self._circle_hit(x, y, ux, uy)), max_range_m
        )
        return ranges

    def _box_hit(self, x: float, y: float, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """Per unit ray: the distance at which it first meets a box (0 from inside one), or ∞."""
        n = len(self.xs) // 2
        tx = (self.xs - x) / np.where(ux == 0, TINY, ux)  # where the ray crosses each x side
        ty = (self.ys - y) / np.where(uy == 0, TINY, uy)
        enter = np.maximum(np.maximum(np.minimum(tx[:n], tx[n:]), np.minimum(ty[:n], ty[n:])), 0.0)
        leave = np.minimum(np.maximum(tx[:n], tx[n:]), np.maximum(ty[:n], ty[n:]))
        hit: np.ndarray = np.where(enter <= leave, enter, math.inf).min(axis=0, initial=math.inf)
        return hit

    def _circle_hit(self, x: float, y: float, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """Per unit ray: the distance at which it first meets a circle (0 from inside one), or ∞."""
        fx, fy = x - self.centres_x, y - self.centres_y  # (circles, 1): from each centre to the start
        c = fx * fx + fy * fy - self.radii_sq
        if (c <= 0).any():  # the start is inside a circle: every ray meets it at once
            return np.zeros(np.shape(ux))
        b = fx * ux + fy * uy
        disc = b * b - c  # ≥ 0: the ray's line meets the circle, at t = −b ± √disc, ahead of the start if b < 0
        out = np.full(np.shape(ux), math.inf)
        meets = (disc >= 0) & (b <= 0)
        if meets.any():
            circle, ray = np.nonzero(meets)
            np.minimum.at(out, ray, -b[circle, ray] - np.sqrt(disc[circle, ray]))
        return out


def _is_box(vertices: list[pymunk.Vec2d]) -> bool:
    """Four corners whose edges run along x and y."""
    edges = [vertices[k] - vertices[k - 1] for k in range(len(vertices))]
    return len(vertices) == 4 and all(e.x * e.y == 0 for e in edges)


def _along_an_axis(a: pymunk.Vec2d, b: pymunk.Vec2d) -> bool:
    return a != b and (a.x == b.x or a.y == b.y)
