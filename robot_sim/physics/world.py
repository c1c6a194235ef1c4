"""The arena: walls, box obstacles, the two kinds of object, the destination (goal) and the home base.

Lengths are metres, angles radians, in a frame with x to the right and y up. Walls and obstacles are
static pymunk shapes that stop the robot and reflect the sonar and laser; objects, the goal and home
are what the camera recognises, and nothing collides with them (the robot drives up to an object to
grab it). A delivered object reappears at a fresh free spot, so the mission repeats.
The sonar's and the laser's rays are cast on arrays of the same shapes (`raycast.StaticGeometry`):
pymunk would spend more on a hundred Python calls a step than numpy takes for all the rays. The
camera's few sight lines, one per landmark in view, stay with pymunk, which is quicker for a handful.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymunk

from protocol.errors import InputError
from robot_sim.physics.raycast import StaticGeometry

ROBOT_RADIUS_M = 0.25
OBJECT_KINDS = ("object1", "object2")  # the seed's pink (χ 0.3) and green (χ 0.1) objects
LANDMARKS = ("goal", "home")
SOLID = 0b1  # collision category of walls and obstacles
ROBOT = 0b10
SOLID_ONLY = pymunk.ShapeFilter(mask=SOLID)
SPAWN_CLEARANCE_M = 0.6
SUBSTEPS = 4  # pymunk steps per drive step: contacts resolve before the held velocity pushes on


def bearing(pose: tuple[float, float, float], x: float, y: float) -> float:
    """The bearing of point (x, y) seen from `pose` (x, y, heading), in [−π, π)."""
    return (math.atan2(y - pose[1], x - pose[0]) - pose[2] + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class WorldConfig:
    """The layout as data. `obstacles` are boxes (x_min, y_min, x_max, y_max); positions are (x, y)."""

    width_m: float = 10.0
    height_m: float = 8.0
    obstacles: tuple[tuple[float, float, float, float], ...] = (
        (2.5, 2.0, 3.3, 2.8),
        (6.0, 5.0, 7.2, 5.6),
        (4.2, 4.0, 4.8, 6.0),
        (7.5, 1.8, 8.1, 3.0),
        (1.5, 4.6, 2.4, 5.2),
    )
    goal: tuple[float, float] = (8.8, 1.0)
    home: tuple[float, float] = (1.0, 7.0)
    objects_per_kind: int = 2

    def __post_init__(self) -> None:
        if self.width_m < 3 or self.height_m < 3:
            raise InputError("the arena must be at least 3 m × 3 m")
        for name, (x, y) in (("goal", self.goal), ("home", self.home)):
            if not (0 < x < self.width_m and 0 < y < self.height_m):
                raise InputError(f"{name} {x, y} lies outside the arena")
        for box in self.obstacles:
            if not (box[0] < box[2] and box[1] < box[3]):
                raise InputError(f"obstacle {box} is not (x_min, y_min, x_max, y_max)")
        if not 1 <= self.objects_per_kind <= 20:
            raise InputError(f"objects_per_kind must lie in [1, 20], got {self.objects_per_kind}")


@dataclass
class Target:
    kind: str
    x: float
    y: float
    present: bool = True  # False while carried


@dataclass
class World:
    """The pymunk space with the robot's body; `rng` places objects."""

    config: WorldConfig
    rng: np.random.Generator
    space: pymunk.Space = field(init=False)
    body: pymunk.Body = field(init=False)
    geometry: StaticGeometry = field(init=False)
    pose: tuple[float, float, float] = field(init=False)  # (x, y, heading) of the body, kept as it moves
    targets: list[Target] = field(init=False)

    def __post_init__(self) -> None:
        cfg = self.config
        self.space = pymunk.Space()
        self.space.collision_slop = 0.005  # pymunk's default (0.1) is meant for pixels; we work in metres
        static = self.space.static_body
        corners = [(0, 0), (cfg.width_m, 0), (cfg.width_m, cfg.height_m), (0, cfg.height_m)]
        shapes: list[pymunk.Shape] = [pymunk.Segment(static, corners[k], corners[(k + 1) % 4], 0.02) for k in range(4)]
        shapes += [pymunk.Poly(static, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]) for x0, y0, x1, y1 in cfg.obstacles]
        for shape in shapes:
            shape.filter = pymunk.ShapeFilter(categories=SOLID)
            shape.friction = 0.0
        self.body = pymunk.Body(20.0, pymunk.moment_for_circle(20.0, 0, ROBOT_RADIUS_M))
        hull = pymunk.Circle(self.body, ROBOT_RADIUS_M)
        hull.filter = pymunk.ShapeFilter(categories=ROBOT, mask=SOLID)
        hull.friction = 0.0
        self.space.add(*shapes, self.body, hull)
        self.geometry = StaticGeometry.of_shapes(shapes)
        self.place_robot(*cfg.home, -math.pi / 4)
        self.targets = [Target(k, *self.free_spot()) for k in OBJECT_KINDS for _ in range(cfg.objects_per_kind)]

    # -- the robot -------------------------------------------------------------------------------
    def place_robot(self, x: float, y: float, heading_rad: float) -> None:
        self.body.position = (x, y)
        self.body.angle = heading_rad
        self.body.velocity = (0, 0)
        self.body.angular_velocity = 0
        self.space.reindex_shapes_for_body(self.body)
        self._read_pose()

    def _read_pose(self) -> None:
        """Copy the body's pose out of pymunk once per move: every sensor reads it, and each read is a C call."""
        x, y = self.body.position
        self.pose = float(x), float(y), float(self.body.angle)

    def drive(self, v_m_s: float, omega_rad_s: float, dt_s: float) -> None:
        """Hold the body's velocity at (v, ω) for `dt_s`; walls and obstacles stop it."""
        for _ in range(SUBSTEPS):
            heading = self.body.angle
            self.body.velocity = (v_m_s * math.cos(heading), v_m_s * math.sin(heading))
            self.body.angular_velocity = omega_rad_s
            self.space.step(dt_s / SUBSTEPS)
        self._read_pose()

    # -- geometry the sensors use -------------------------------------------------------------------
    def ranges(self, x: float, y: float, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
        """Distance along each ray from (x, y) at `angles_rad` to the first wall or obstacle, or `max_range_m`."""
        return self.geometry.ranges(x, y, angles_rad, max_range_m)

    def visible(self, x: float, y: float, tx: float, ty: float) -> bool:
        """No wall or obstacle between (x, y) and (tx, ty)."""
        return self.space.segment_query_first((x, y), (tx, ty), 0.0, SOLID_ONLY) is None

    def landmarks(self) -> list[tuple[str, float, float]]:
        """Everything the camera can recognise: present objects, the goal, home."""
        seen = [(t.kind, t.x, t.y) for t in self.targets if t.present]
        return [*seen, ("goal", *self.config.goal), ("home", *self.config.home)]

    # -- objects ---------------------------------------------------------------------------------
    def free_spot(self) -> tuple[float, float]:
        """A random point clear of walls, obstacles, the goal and home."""
        cfg = self.config
        margin = SPAWN_CLEARANCE_M
        for _ in range(10_000):
            x = float(self.rng.uniform(margin, cfg.width_m - margin))
            y = float(self.rng.uniform(margin, cfg.height_m - margin))
            clear = self.space.point_query_nearest((x, y), margin, SOLID_ONLY) is None
            far = all(math.dist((x, y), p) > 1.5 for p in (cfg.goal, cfg.home))
            if clear and far:
                return x, y
        raise InputError("the arena has no free spot for an object; remove obstacles")

    def nearest_target(self, x: float, y: float, kinds: tuple[str, ...]) -> Target | None:
        candidates = [t for t in self.targets if t.present and t.kind in kinds]
        return min(candidates, key=lambda t: math.dist((x, y), (t.x, t.y)), default=None)

    def respawn(self, target: Target) -> None:
        target.x, target.y = self.free_spot()
        target.present = True
