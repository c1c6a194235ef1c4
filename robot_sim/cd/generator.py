"""`CDGenerator`: sensor readings and robot commands in, events of the Pioneer DFSA out.

It tracks the DFSA state and emits only transitions of the plant:
- from the trackers (found when `confirmed` turns on, lost when it turns off):
  q1 --W/X--> q14/q2 (object 1/2 found, gripper empty), q1 --T--> q17 (goal found, carrying),
  q1 --C--> q3 (object found, carrying), q4 --l--> q10 (approached target lost),
  q17 --x--> q10 (goal lost before the robot decided), q3 --l--> q10 (the object seen while full is
  out of sight, when the policy kept the robot from ignoring it), q16 --X--> q16 (a new object 2
  while ignoring);
- from the approached target's estimated range: q4 --w--> q6 (reached an object, empty),
  q4 --c--> q5 (reached the goal, carrying);
- from the obstacle filter: q1 --o--> q9, q9 --A--> q1 when clear, q9 --o--> q9 while still blocked
  after `avoid_repeat_s`;
- from the gripper's outcomes: q12 --q/Q--> q8/q13, q11 --p/P--> q7/q13;
- from the robot's commands (the controllable events a d g h i s v), checked by `command`: a
  command decided in a state the generator has left is stale and refused.
A target the robot chose to ignore is remembered where it was (its estimate, placed in the world by
odometry) for `ignore_memory_s`: a sighting of that kind within `ignore_radius_m` of the place is not
found again, so the robot does not loop on the same object. The DFSA's y (losing a carried object)
is never produced: the simulated gripper does not slip.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.errors import InputError, PlantError, Reason, Rejected
from protocol.plant import Plant
from robot_sim.cd import readings
from robot_sim.cd.obstacle import ObstacleConfig, ObstacleFilter
from robot_sim.cd.threshold import ThresholdTracker
from robot_sim.cd.tracker import TargetTracker, TrackerConfig

TRACKED = ("object1", "object2", "goal")
TRACKING = ("particle", "threshold")
FIND = {"object1": "W", "object2": "X"}
NEEDED = (  # every transition the generator emits or the behaviour commands
    ("q0", "s"), ("q2", "a"), ("q2", "i"), ("q3", "i"), ("q5", "d"), ("q6", "g"), ("q7", "s"), ("q7", "h"),
    ("q8", "s"), ("q10", "s"), ("q13", "s"), ("q14", "a"), ("q14", "i"), ("q17", "a"), ("q17", "i"), ("q16", "s"),
    ("q1", "W"), ("q1", "X"), ("q1", "T"), ("q1", "C"), ("q1", "o"), ("q9", "A"), ("q9", "o"),
    ("q3", "l"), ("q4", "l"), ("q4", "w"), ("q4", "c"), ("q17", "x"), ("q16", "X"),
    ("q12", "q"), ("q12", "Q"), ("q11", "p"), ("q11", "P"),
)  # fmt: skip


@dataclass(frozen=True)
class CDConfig:
    tracking: str = "particle"
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    obstacle: ObstacleConfig = field(default_factory=ObstacleConfig)
    reach_object_m: float = 0.45
    reach_goal_m: float = 0.3
    avoid_repeat_s: float = 2.0
    ignore_memory_s: float = 60.0
    ignore_radius_m: float = 1.0

    def __post_init__(self) -> None:
        if self.tracking not in TRACKING:
            raise InputError(f"{self.tracking!r} is not a tracking method; choose one of {TRACKING}")
        sizes = (
            self.reach_object_m,
            self.reach_goal_m,
            self.avoid_repeat_s,
            self.ignore_memory_s,
            self.ignore_radius_m,
        )
        if min(sizes) <= 0:
            raise InputError("reach distances, avoid_repeat_s and the ignore memory must be positive")


def check_plant(plant: Plant) -> Plant:
    """The plant, if it has every transition the physics robot produces; else `PlantError`."""
    missing = [f"{s} --{e}-->" for s, e in NEEDED if not _has(plant, s, e)]
    if missing:
        raise PlantError(f"plant {plant.name!r} lacks transitions the physics robot produces: {', '.join(missing)}")
    return plant


class CDGenerator:
    def __init__(self, plant: Plant, config: CDConfig, rng: np.random.Generator, state: int | None = None) -> None:
        check_plant(plant)
        self.plant = plant
        self.config = config
        self.state = plant.initial if state is None else state
        self.tracker: TargetTracker | ThresholdTracker = (
            TargetTracker(config.tracker, TRACKED, rng) if config.tracking == "particle" else ThresholdTracker(TRACKED)
        )
        self.was_confirmed = dict.fromkeys(TRACKED, False)
        self.obstacle = ObstacleFilter(config.obstacle)
        self.pose: tuple[float, float, float] | None = None  # latest odometry
        self.frame_pose: tuple[float, float, float] | None = None  # odometry at the last camera frame
        self.holding = ""
        self.results = 0
        self.approach = ""  # the kind being approached
        self.ignored: list[tuple[str, float, float, float]] = []  # (kind, x, y, until)
        self.avoid_since = 0.0
        self.now = 0.0

    @property
    def state_name(self) -> str:
        return self.plant.state_names[self.state]

    # -- inputs --------------------------------------------------------------------------------
    def feed(self, sensor: str, reading: dict[str, Any]) -> list[tuple[int, int]]:
        """One sensor reading → the events it causes, as (state, event) indices, in order. An absurd
        reading is `Rejected` before any filter sees it (`robot_sim.cd.readings`)."""
        readings.check(sensor, reading)
        self.now = float(reading["t"])
        out: list[tuple[int, int]] = []
        if sensor == "odometry":
            self.pose = (reading["x_m"], reading["y_m"], reading["heading_rad"])
        elif sensor == "camera":
            self._camera(reading["detections"])
        elif sensor in ("laser", "sonar"):
            angles = reading["angles_rad"] if sensor == "sonar" else _laser_angles(reading)
            self.obstacle.step(self.now, self.obstacle.front_range(angles, reading["ranges_m"]))
        elif sensor == "gripper":
            self.holding = reading["holding"]
            if reading["results"] > self.results:
                self.results = reading["results"]
                self._gripper(reading["result"], out)
        self._observe(out)
        return out

    def command(self, state: str, event: str) -> tuple[int, int]:
        """A controllable event the robot executed in `state`. Raises `Rejected` if it cannot be."""
        plant = self.plant
        if state not in plant.state_index:
            raise Rejected(Reason.UNKNOWN_STATE, f"{state[:64]!r} in a command")
        if event not in plant.event_index:
            raise Rejected(Reason.UNKNOWN_EVENT, f"{event[:64]!r} in a command")
        e = plant.event_index[event]
        if not plant.events[e].controllable:
            raise Rejected(Reason.UNCONTROLLABLE, f"{event!r} is not a command")
        if plant.state_index[state] != self.state:
            raise Rejected(Reason.STALE_COMMAND, f"{event!r} decided in {state}, but the robot is in {self.state_name}")
        if plant.delta[self.state, e] < 0:
            raise Rejected(Reason.NO_TRANSITION, f"{state} --{event}--> is not in the plant")
        if event == "i":
            until = self.now + self.config.ignore_memory_s
            self.ignored += [(k, *self._place(k), until) for k in TRACKED if self.tracker.confirmed[k]]
        if event == "a" and state == "q17":
            self.approach = "goal"
        out: list[tuple[int, int]] = []
        self._fire(event, out)
        return out[0]

    # -- event rules ---------------------------------------------------------------------------
    def _camera(self, detections: list[dict[str, Any]]) -> None:
        motion = (0.0, 0.0, 0.0)
        if self.pose is not None and self.frame_pose is not None:
            motion = relative_motion(self.frame_pose, self.pose)
        self.frame_pose = self.pose
        seen: dict[str, list[tuple[float, float]]] = {kind: [] for kind in TRACKED}
        for d in detections:
            if d["kind"] in seen:
                seen[d["kind"]].append((d["bearing_rad"], d["range_m"]))
        self.was_confirmed = dict(self.tracker.confirmed)
        self.tracker.step(motion, seen)
        self.ignored = [entry for entry in self.ignored if entry[3] > self.now]

    def _gripper(self, result: str, out: list[tuple[int, int]]) -> None:
        outcome = {("q12", "grabbed"): "q", ("q12", "grab_failed"): "Q", ("q11", "dropped"): "p",
                   ("q11", "drop_failed"): "P"}.get((self.state_name, result))  # fmt: skip
        if outcome:
            self._fire(outcome, out)

    def _observe(self, out: list[tuple[int, int]]) -> None:
        state = self.state_name
        if state == "q1":
            if self.obstacle.blocked:
                self.avoid_since = self.now
                self._fire("o", out)
                return
            live = self._live()
            if self.holding and "goal" in live:
                self.approach = "goal"
                self._fire("T", out)
            elif self.holding and live & {"object1", "object2"}:
                self._fire("C", out)
            elif not self.holding:
                for kind in ("object1", "object2"):
                    if kind in live:
                        self.approach = kind
                        self._fire(FIND[kind], out)
                        break
        elif state == "q9":
            if not self.obstacle.blocked:
                self._fire("A", out)
            elif self.now - self.avoid_since >= self.config.avoid_repeat_s:
                self.avoid_since = self.now
                self._fire("o", out)
        elif state == "q4":
            if not self.tracker.confirmed[self.approach]:
                self._fire("l", out)
            else:
                reach = self.config.reach_goal_m if self.approach == "goal" else self.config.reach_object_m
                if self.tracker.estimate(self.approach)[1] <= reach:
                    self._fire("c" if self.approach == "goal" else "w", out)
        elif state == "q17" and not self.tracker.confirmed["goal"]:
            self._fire("x", out)
        elif state == "q3" and not self._live() & {"object1", "object2"}:
            self._fire("l", out)
        elif state == "q16" and not self.was_confirmed["object2"] and "object2" in self._live():
            self.was_confirmed["object2"] = True  # one X per new sighting
            self._fire("X", out)

    def _live(self) -> set[str]:
        """The kinds confirmed now whose target the robot has not chosen to ignore."""
        return {k for k, on in self.tracker.confirmed.items() if on and not self._is_ignored(k)}

    def _place(self, kind: str) -> tuple[float, float]:
        """Where the tracker of `kind` puts its target, in world coordinates."""
        bearing, range_m = self.tracker.estimate(kind)
        x, y, heading = self.pose or (0.0, 0.0, 0.0)
        return x + range_m * math.cos(heading + bearing), y + range_m * math.sin(heading + bearing)

    def _is_ignored(self, kind: str) -> bool:
        if not self.ignored:
            return False
        x, y = self._place(kind)
        radius = self.config.ignore_radius_m
        return any(k == kind and (x - ix) ** 2 + (y - iy) ** 2 <= radius**2 for k, ix, iy, _ in self.ignored)

    def _fire(self, event: str, out: list[tuple[int, int]]) -> None:
        e = self.plant.event_index[event]
        out.append((self.state, e))
        self.state = int(self.plant.delta[self.state, e])


def _has(plant: Plant, state: str, event: str) -> bool:
    s, e = plant.state_index.get(state), plant.event_index.get(event)
    return s is not None and e is not None and plant.delta[s, e] >= 0


def _laser_angles(scan: dict[str, Any]) -> tuple[float, ...]:
    return _beam_angles(float(scan["angle_min_rad"]), float(scan["angle_increment_rad"]), len(scan["ranges_m"]))


@functools.lru_cache(maxsize=8)
def _beam_angles(angle_min_rad: float, increment_rad: float, beams: int) -> tuple[float, ...]:
    """A scanner's beam angles: the same for every scan, so computed once."""
    return tuple(angle_min_rad + k * increment_rad for k in range(beams))


Pose = tuple[float, float, float]


def relative_motion(before: Pose, after: Pose) -> Pose:
    """The motion from pose `before` to pose `after`, in the frame of `before`: (dx, dy, dθ)."""
    x0, y0, h0 = before
    x1, y1, h1 = after
    c, s = math.cos(h0), math.sin(h0)
    dx, dy = x1 - x0, y1 - y0
    return c * dx + s * dy, -s * dx + c * dy, (h1 - h0 + math.pi) % (2 * math.pi) - math.pi
