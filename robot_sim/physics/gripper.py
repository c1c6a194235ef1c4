"""The gripper: a grab or a drop succeeds or fails depending on how well the robot is aligned.

Grab: the nearest object within `reach_m` of the robot's centre is taken with probability
p_max · (1 − |bearing| / max_bearing), zero beyond the reach or the bearing. Drop: the carried
object is delivered with probability p_max · (1 − d / goal_radius_m), d the distance to the goal;
a delivered object reappears elsewhere. A failed drop keeps the object in the gripper. Every
reading says what is held and the outcome of the latest action, numbered so that a reader counts
each outcome once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import InputError
from robot_sim.physics.world import OBJECT_KINDS, Target, World, bearing

ACTIONS = ("grab", "drop")


@dataclass(frozen=True)
class GripperConfig:
    rate_hz: float = 10.0
    reach_m: float = 0.55
    max_bearing_deg: float = 45.0
    goal_radius_m: float = 1.2
    p_max: float = 0.95

    def __post_init__(self) -> None:
        if min(self.reach_m, self.max_bearing_deg, self.goal_radius_m) <= 0 or not 0 < self.p_max <= 1:
            raise InputError("gripper reach, bearing and goal radius must be positive, p_max in (0, 1]")


class Gripper:
    def __init__(self, config: GripperConfig) -> None:
        self.config = config
        self.holding = ""
        self.result = ""  # grabbed, grab_failed, dropped, drop_failed
        self.results = 0
        self.delivered: list[str] = []
        self._carried: Target | None = None

    def act(self, action: str, world: World, rng: np.random.Generator) -> None:
        if action not in ACTIONS:
            raise InputError(f"gripper action must be one of {ACTIONS}, got {action!r}")
        cfg = self.config
        x, y, heading = world.pose
        if action == "grab":
            target = None if self.holding else world.nearest_target(x, y, OBJECT_KINDS)
            p = 0.0
            if target is not None and math.dist((x, y), (target.x, target.y)) <= cfg.reach_m:
                off = bearing((x, y, heading), target.x, target.y)
                p = cfg.p_max * max(0.0, 1.0 - abs(off) / math.radians(cfg.max_bearing_deg))
            ok = target is not None and rng.random() < p
            if ok and target is not None:
                target.present = False
                self.holding = target.kind
                self._carried = target
            self.result = "grabbed" if ok else "grab_failed"
        else:
            d = math.dist((x, y), world.config.goal)
            ok = self._carried is not None and rng.random() < cfg.p_max * max(0.0, 1.0 - d / cfg.goal_radius_m)
            if ok and self._carried is not None:
                self.delivered.append(self.holding)
                world.respawn(self._carried)
                self._carried = None
                self.holding = ""
            self.result = "dropped" if ok else "drop_failed"
        self.results += 1

    def read(self, world: World, now: float, rng: np.random.Generator) -> dict[str, Any]:
        return {"t": now, "holding": self.holding, "result": self.result, "results": self.results}
