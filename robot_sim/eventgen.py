"""The continuous-to-discrete event generator's core, for robots that report DFSA events directly.

The generator is the single authority over a robot's event sequence: it checks each executed
event against the DFSA, tracks the state, assigns seq 1, 2, 3, ..., stamps the policy version
the robot reported, and writes the event to the durable log (`robot_sim.eventlog`); the agent
commits the log before it publishes. The robot's raw reports are put back in order first
(`robot_sim.outbox.RawOrder`: resends dropped, reports the robot's outbox lost declared as a gap),
and each logged event remembers the report it came from, so a restarted generator knows where the
robot's numbering stood. A robot whose reported state differs from the tracked one (its earlier
reports were lost) is followed, and the jump is counted as a resync; every event that leaves the
generator is a transition of the plant. Sensor-driven generators (the physics robot) feed the same
`emit`.
"""

from __future__ import annotations

from typing import Any

from protocol.errors import Reason, Rejected
from protocol.messages import SCHEMA_VERSION
from protocol.plant import Plant
from robot_sim.eventlog import EventLog
from robot_sim.outbox import Ordered, RawOrder

PUBLISHED = ("robot", "seq", "t", "state", "event", "next", "policy")  # an event's fields on the wire


def published(record: dict[str, Any]) -> dict[str, Any]:
    """The event as it goes on the wire (a log record also keeps the raw report it came from)."""
    return {k: record[k] for k in PUBLISHED}


class EventGenerator:
    """Seq authority and DFSA tracker for one robot."""

    def __init__(self, plant: Plant, robot: str, log: EventLog) -> None:
        self.plant = plant
        self.robot = robot
        self.log = log
        self.resyncs = 0  # times the robot's reported state differed from the tracked one
        last = log.last_event
        self.state = plant.state_index.get(str(last["next"]), plant.initial) if last else plant.initial
        epoch, rseq = log.last_origin if log.last_origin else (-1, 0)
        self.order = RawOrder(epoch, rseq)

    @property
    def seq(self) -> int:
        return self.log.last_seq

    @property
    def logged_state(self) -> int:
        """The DFSA state after the last seq written to the log (`EventLog.logged_seq`): a head's state."""
        last = self.log.logged_event
        return self.plant.state_index.get(str(last["next"]), self.plant.initial) if last else self.plant.initial

    def order_reports(self, reports: list[Any]) -> Ordered:
        """The robot's raw reports in its order, each with the count of reports lost before it."""
        return self.order.take(reports)

    def declare_lost(self, count: int, reason: str, now: float) -> dict[str, Any]:
        """`count` executed events that no report will ever bring: a declared gap of as many seqs."""
        return self.log.declare_gap(self.seq + 1, self.seq + count, reason, now)

    def feed_raw(self, report: Any, now: float) -> dict[str, Any]:
        """One executed event as the robot reported it → the event, logged. Raises `Rejected`."""
        state = self.plant.state_index.get(report.state)
        if state is None:
            raise Rejected(Reason.UNKNOWN_STATE, f"{report.state[:64]!r} in a raw report")
        event = self.plant.event_index.get(report.event)
        if event is None:
            raise Rejected(Reason.UNKNOWN_EVENT, f"{report.event[:64]!r} in a raw report")
        target = self.plant.delta[state, event]
        if target < 0 or self.plant.state_names[target] != report.next:
            raise Rejected(Reason.NO_TRANSITION, f"{report.state} --{report.event}--> {report.next[:64]}")
        if state != self.state:
            self.resyncs += 1
        return self.emit(state, event, report.policy, now, (report.epoch, report.rseq))

    def emit(self, state: int, event: int, policy: int, now: float, origin: tuple[int, int] | None = None) -> dict:
        """Log the event σ_event at q_state (under `policy`); `origin`: the raw report it came from."""
        nxt = int(self.plant.delta[state, event])
        record: dict[str, Any] = {
            "v": SCHEMA_VERSION,
            "robot": self.robot,
            "seq": self.seq + 1,
            "t": now,
            "state": self.plant.state_names[state],
            "event": self.plant.event_names[event],
            "next": self.plant.state_names[nxt],
            "policy": policy,
        }
        if origin is not None:
            record["raw_epoch"], record["raw_rseq"] = origin
        self.log.append([record])
        self.state = nxt
        return record

    def note_policy(self, version: int, disabled: list[list[str]], now: float) -> bool:
        """Keep what policy `version` disables in the log (once); whether it was new."""
        return self.log.record_policy(version, disabled, now)
