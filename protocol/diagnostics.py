"""Diagnostics: refused inputs and alarms, counted per robot and reason, published at a bounded rate.

An agent counts every refusal (`count`); what goes on the wire is one message per robot at most
every `interval_s`, carrying the running counts by reason and the latest reason and detail
(`due`). A flood of bad input thus costs a dict update per input, never a message per input: 1108
payloads of old events once produced 2.2 million diagnostics messages. The number of robots
counted is bounded too; inputs naming robots beyond it are counted under `OVERFLOW`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from protocol.errors import Reason, Rejected

INTERVAL_S = 0.25
MAX_ROBOTS = 10_000
OVERFLOW = "unknown"  # the robot id counted for inputs that name no usable robot, or one past MAX_ROBOTS
DETAIL_CHARS = 500


@dataclass
class _Robot:
    counts: dict[str, int] = field(default_factory=dict)
    reason: str = ""
    detail: str = ""
    sent_at: float = float("-inf")


class DiagnosticCounter:
    """Counts of one agent's refusals per robot and reason, and the messages due for them."""

    def __init__(self, agent: str, interval_s: float = INTERVAL_S, max_robots: int = MAX_ROBOTS) -> None:
        self.agent = agent
        self.interval_s = interval_s
        self.max_robots = max_robots
        self.robots: dict[str, _Robot] = {}
        self.fresh: dict[str, None] = {}  # robots whose counts changed since their last message, in order

    def count(self, robot: str, reason: Reason | str, detail: str, now: float) -> None:
        """One refusal (or alarm) of `robot`'s input; `robot` may be any string a key held."""
        entry = self.robots.get(robot)
        if entry is None:
            if len(self.robots) >= self.max_robots:
                robot = OVERFLOW
            entry = self.robots.setdefault(robot, _Robot())
        entry.counts[reason] = entry.counts.get(reason, 0) + 1
        entry.reason, entry.detail = str(reason), detail[:DETAIL_CHARS]
        self.fresh[robot] = None

    def rejected(self, robot: str, exc: Rejected, now: float) -> None:
        self.count(robot, exc.reason, exc.detail, now)

    def due(self, now: float) -> list[dict[str, Any]]:
        """The diagnostics messages to publish now: robots with news whose last message is old enough."""
        out = []
        for robot in [r for r in self.fresh if now - self.robots[r].sent_at >= self.interval_s]:
            entry = self.robots[robot]
            entry.sent_at = now
            del self.fresh[robot]
            out.append(
                {
                    "robot": robot,
                    "agent": self.agent,
                    "t": now,
                    "counts": dict(entry.counts),
                    "reason": entry.reason,
                    "detail": entry.detail,
                }
            )
        return out

    def next_due_s(self, now: float) -> float:
        """Seconds until some news may go out (inf when there is none)."""
        waits = [max(0.0, self.robots[r].sent_at + self.interval_s - now) for r in self.fresh]
        return min(waits, default=float("inf"))

    def total(self, reason: Reason | str | None = None) -> int:
        """Refusals counted, of every reason or of one."""
        return sum(sum(e.counts.values()) if reason is None else e.counts.get(reason, 0) for e in self.robots.values())
