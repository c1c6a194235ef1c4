"""The robot's behaviour layer: the mission of the seed's §4, one velocity command per step.

It knows the DFSA state its C/D generator last reported, and acts on it:
- q0, q7, q8, q10, q13: decide the next command (s, or h after a delivery) and go on searching;
  after h the robot first drives home;
- q1 (searching): a random search — forward with a randomly wandering turn rate — with a reflex that
  turns away from anything close ahead; while carrying an object the search leans towards where the
  robot knows the goal to be (it must still see the goal to find it);
- q9 (avoiding an obstacle): turn in place towards the more open side, the same way throughout,
  until the generator says it is clear;
- q2, q14, q17, q3 (found something): stop and choose among the enabled controllable events (a:
  approach, i: ignore) by the robot's own seeded preference;
- q4 (approaching): steer to the latest camera detection of the target's kind;
- q6 / q5: command g / d; q12 / q11: work the gripper once and wait for its outcome;
- q16 (ignoring): turn away for `ignore_s`, then command s.
A controllable event the policy disables in the current state is never executed; if every
command of a decision state is disabled the robot goes on with its search (and says so in
`blocked`), so that it does not stand still forever.
A command not answered by a state change within `retry_s` is issued again (it may have been lost).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.errors import InputError
from protocol.plant import Plant
from robot_sim.physics.env import Command
from robot_sim.physics.world import bearing

CRUISE_MM_S = 250.0
TURN_DEG_S = 60.0
REFLEX_M = 0.7
WANDER_DEG_S = 12.0  # gentle turns: long sweeps cover the arena; tight ones circle in place
GOAL_LEAN_DEG_S = 20.0
HOME_REACHED_M = 0.5
FOUND_STATES = {"q2": "object2", "q14": "object1", "q17": "goal", "q3": ""}


@dataclass(frozen=True)
class BehaviourConfig:
    """`approach`: probability of approaching (a) rather than ignoring (i) what was found, per state."""

    approach: dict[str, float] = field(default_factory=lambda: {"q2": 0.5, "q14": 0.7, "q17": 0.9})
    home_after_delivery: float = 0.2
    ignore_s: float = 2.5
    wander_change_s: float = 3.0
    retry_s: float = 1.0

    def __post_init__(self) -> None:
        unknown = set(self.approach) - {"q2", "q14", "q17"}
        if unknown:
            raise InputError(f"approach preferences exist for q2, q14, q17 only, not {sorted(unknown)}")
        if not all(0 <= p <= 1 for p in (*self.approach.values(), self.home_after_delivery)):
            raise InputError("preferences are probabilities in [0, 1]")
        if min(self.ignore_s, self.wander_change_s, self.retry_s) <= 0:
            raise InputError("behaviour durations must be positive")


Enabled = Callable[[str, str], bool]


class Behaviour:
    def __init__(
        self,
        plant: Plant,
        config: BehaviourConfig,
        rng: np.random.Generator,
        home: tuple[float, float],
        goal: tuple[float, float],
    ) -> None:
        self.plant = plant
        self.home = home
        self.goal = goal
        self.config = config
        self.rng = rng
        self.state = ""  # the DFSA state last reported
        self.entered = 0.0
        self.commanded: tuple[str, float] | None = None  # (event, when) in the current state
        self.acted = False  # the gripper has been worked in the current state
        self.wander_deg_s = 0.0
        self.next_wander = 0.0
        self.going_home = False
        self.target_kind = ""
        self.target_bearing = 0.0
        self.blocked = False
        self.avoid_turn = 0.0  # +1 / −1: the way the robot turns while avoiding, kept for the whole manoeuvre

    def observe_state(self, state: str, now: float) -> None:
        """The DFSA state reported by the C/D generator."""
        if state != self.state:
            if FOUND_STATES.get(state):
                self.target_kind = FOUND_STATES[state]
            self.state, self.entered, self.commanded, self.acted = state, now, None, False
            self.avoid_turn = 0.0

    def step(self, now: float, sensed: dict[str, Any], enabled: Enabled) -> tuple[Command, str]:
        """This step's velocity command and the controllable event executed now ("" for none).

        `sensed` holds the latest reading of each sensor; `enabled(state, event)` is the policy.
        """
        state, event = self.state, ""
        self.blocked = False
        if state in ("q0", "q7", "q8", "q10", "q13"):
            event = self._decide_after(state, now, sensed, enabled)
            return self._search(now, sensed) if not self.going_home else self._home(sensed), event
        if state == "q1":
            return self._search(now, sensed), ""
        if state == "q9":
            if not self.avoid_turn:
                self.avoid_turn = _open_side(sensed)
            return Command(0.0, TURN_DEG_S * self.avoid_turn), ""
        if state in FOUND_STATES:
            event = self._choose(now, self._choices(state), enabled)
            if self.blocked:  # the policy allows nothing here: go on searching (q3 then loses the object)
                return self._search(now, sensed), ""
            return Command(), event
        if state == "q4":
            return self._approach(sensed), ""
        if state in ("q6", "q5"):
            return Command(), self._once(now, "g" if state == "q6" else "d", enabled)
        if state in ("q12", "q11"):
            if not self.acted:
                self.acted = True
                return Command(gripper="grab" if state == "q12" else "drop"), ""
            return Command(), ""
        if state == "q16":
            if now - self.entered < self.config.ignore_s:
                return Command(100.0, TURN_DEG_S * 1.2), ""
            return self._search(now, sensed), self._once(now, "s", enabled)
        return Command(), ""  # no state reported yet

    # -- decisions -----------------------------------------------------------------------------
    def _choices(self, state: str) -> dict[str, float]:
        if state == "q3":
            return {"i": 1.0}
        p = self.config.approach[state]
        return {"a": p, "i": 1.0 - p}

    def _decide_after(self, state: str, now: float, sensed: dict[str, Any], enabled: Enabled) -> str:
        if state == "q0":
            odo = sensed["odometry"]
            if self.going_home and math.dist(self.home, (odo["x_m"], odo["y_m"])) > HOME_REACHED_M:
                return ""
            self.going_home = False
            return self._once(now, "s", enabled)
        weights = {"s": 1.0}
        if state == "q7":
            weights = {"h": self.config.home_after_delivery, "s": 1.0 - self.config.home_after_delivery}
        event = self._choose(now, weights, enabled)
        if event == "h":
            self.going_home = True
        return event

    def _choose(self, now: float, weights: dict[str, float], enabled: Enabled) -> str:
        if self.commanded is not None and now - self.commanded[1] < self.config.retry_s:
            return ""
        if self.commanded is not None:  # not answered: issue the same command again
            self.commanded = (self.commanded[0], now)
            return self.commanded[0]
        allowed = {e: w for e, w in weights.items() if self._defined(e) and enabled(self.state, e)}
        if not allowed:
            self.blocked = True
            return ""
        names = sorted(allowed)
        p = np.array([allowed[e] for e in names]) + 1e-12
        event = names[int(self.rng.choice(len(names), p=p / p.sum()))]
        self.commanded = (event, now)
        return event

    def _once(self, now: float, event: str, enabled: Enabled) -> str:
        return self._choose(now, {event: 1.0}, enabled)

    def _defined(self, event: str) -> bool:
        s, e = self.plant.state_index[self.state], self.plant.event_index[event]
        return bool(self.plant.delta[s, e] >= 0)

    # -- motion --------------------------------------------------------------------------------
    def _search(self, now: float, sensed: dict[str, Any]) -> Command:
        if now >= self.next_wander:
            self.wander_deg_s = float(self.rng.uniform(-WANDER_DEG_S, WANDER_DEG_S))
            self.next_wander = now + float(self.rng.exponential(self.config.wander_change_s))
        reflex = _reflex(sensed)
        if reflex is not None:
            return reflex
        turn = self.wander_deg_s
        if sensed.get("gripper", {}).get("holding"):  # carrying: the search leans towards where the goal is
            turn += float(
                np.clip(math.degrees(_bearing_to(self.goal, sensed)) * 0.5, -GOAL_LEAN_DEG_S, GOAL_LEAN_DEG_S)
            )
        return Command(CRUISE_MM_S, turn)

    def _approach(self, sensed: dict[str, Any]) -> Command:
        camera = sensed.get("camera", {"detections": []})
        seen = [d for d in camera["detections"] if d["kind"] == self.target_kind]
        if seen:
            nearest = min(seen, key=lambda d: abs(d["bearing_rad"] - self.target_bearing))
            self.target_bearing, range_m = nearest["bearing_rad"], nearest["range_m"]
            speed = float(np.clip(600.0 * (range_m - 0.25), 0.0, CRUISE_MM_S))
        else:
            speed = 60.0
        turn = float(np.clip(math.degrees(self.target_bearing) * 2.0, -TURN_DEG_S, TURN_DEG_S))
        return Command(speed * max(0.0, math.cos(self.target_bearing)), turn)

    def _home(self, sensed: dict[str, Any]) -> Command:
        angle = _bearing_to(self.home, sensed)
        reflex = _reflex(sensed)
        if reflex is not None:
            return reflex
        turn = float(np.clip(math.degrees(angle) * 2.0, -TURN_DEG_S, TURN_DEG_S))
        return Command(CRUISE_MM_S * max(0.0, math.cos(angle)), turn)


def _bearing_to(point: tuple[float, float], sensed: dict[str, Any]) -> float:
    """The bearing of a known place from the robot's odometry pose, in (−π, π]."""
    odo = sensed["odometry"]
    return bearing((odo["x_m"], odo["y_m"], odo["heading_rad"]), *point)


def _front(sensed: dict[str, Any]) -> float:
    sonar = sensed.get("sonar")
    if sonar is None:
        return math.inf
    return min(
        (r for a, r in zip(sonar["angles_rad"], sonar["ranges_m"], strict=True) if abs(a) < 0.6), default=math.inf
    )


def _open_side(sensed: dict[str, Any]) -> float:
    """+1 to turn left (counter-clockwise), −1 to turn right: towards the larger sonar ranges."""
    sonar = sensed.get("sonar")
    if sonar is None:
        return 1.0
    left = sum(r for a, r in zip(sonar["angles_rad"], sonar["ranges_m"], strict=True) if 0 < a < 1.6)
    right = sum(r for a, r in zip(sonar["angles_rad"], sonar["ranges_m"], strict=True) if -1.6 < a < 0)
    return 1.0 if left >= right else -1.0


def _reflex(sensed: dict[str, Any]) -> Command | None:
    if _front(sensed) < REFLEX_M:
        return Command(40.0, TURN_DEG_S * _open_side(sensed))
    return None
