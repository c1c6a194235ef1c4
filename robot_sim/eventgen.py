"""The continuous-to-discrete event generator's core, for robots that report DFSA events directly.

The generator is the single authority over a robot's event sequence: it checks each executed
event against the DFSA, tracks the state, assigns seq 1, 2, 3, ..., stamps the policy version
the robot reported, and writes the event to the durable log; the agent commits the log before it publishes. A robot
whose reported state differs from the tracked one (its earlier reports were lost) is followed,
and the jump is reported as a resync; every event that leaves the generator is a transition of
the plant. Sensor-driven generators (the physics robot) feed the same `emit`.
"""

from __future__ import annotations

from typing import Any

from protocol.errors import LmidError
from protocol.plant import Plant
from robot_sim.eventlog import EventLog


class Rejected(LmidError):
    """An input the generator refuses; `reason` is a stable word for diagnostics."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class EventGenerator:
    """Seq authority and DFSA tracker for one robot."""

    def __init__(self, plant: Plant, robot: str, log: EventLog) -> None:
        self.plant = plant
        self.robot = robot
        self.log = log
        self.resyncs = 0  # times the robot's reported state differed from the tracked one
        last = log.last_event
        self.state = plant.state_index[last["next"]] if last else plant.initial

    @property
    def seq(self) -> int:
        return self.log.last_seq

    def feed_raw(self, raw: dict[str, Any], now: float) -> dict[str, Any]:
        """One executed event as the robot reported it → the event, logged. Raises `Rejected`."""
        if raw["robot"] != self.robot:
            raise Rejected("wrong_robot", f"raw event for {raw['robot']!r} at generator of {self.robot!r}")
        try:
            state = self.plant.state_index[raw["state"]]
            event = self.plant.event_index[raw["event"]]
        except KeyError as exc:
            raise Rejected("unknown_name", f"unknown state or event {exc}") from None
        if self.plant.delta[state, event] < 0 or self.plant.state_names[self.plant.delta[state, event]] != raw["next"]:
            raise Rejected("no_transition", f"{raw['state']} --{raw['event']}--> {raw['next']} is not in the plant")
        if state != self.state:
            self.resyncs += 1
        return self.emit(state, event, raw["policy"], now)

    def emit(self, state: int, event: int, policy: int, now: float) -> dict[str, Any]:
        nxt = int(self.plant.delta[state, event])
        record = {
            "v": 1,
            "robot": self.robot,
            "seq": self.seq + 1,
            "t": now,
            "state": self.plant.state_names[state],
            "event": self.plant.event_names[event],
            "next": self.plant.state_names[nxt],
            "policy": policy,
        }
        self.log.append([record])
        self.state = nxt
        return record
