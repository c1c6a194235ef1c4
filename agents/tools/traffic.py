"""What the bus carries, counted per key: the pure part of `lmid topics`, `lmid echo` and `lmid hz`.

Nothing here opens a session: the commands feed it samples and the time they took them (`now`, a
monotonic clock in seconds), so the rates and gaps are unit-tested with made-up times.

- `Gaps` keeps the gaps between a key's messages the way `ros2 topic hz` reports them: over the last
  `window` gaps, their mean (whose inverse is the rate), min, max and standard deviation.
- `Traffic` keeps one `Gaps` per key seen, at most `MAX_KEYS` of them (a flood of made-up keys is
  counted in `dropped_keys`, never stored), and says for each key which agent publishes that kind of
  message (`publisher_of`), so `lmid topics` can say whether that agent's liveliness token is up.
- `json_lines` decodes any lmid payload through `protocol.inbound`, as an agent would, into the
  JSON-ready maps `lmid echo` prints: an array of events or raw reports gives one map per item.
- `robot_samples` splits a generator's batch (one message per tick for all its robots, on
  `lmid/eventgen/<gen>/...`) into the samples of each robot's own key that it stands for, so that
  `lmid echo lmid/r1/events` shows r1's events whichever way its generator sends them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from agents.common.bus import Sample
from protocol import inbound, keys, recording
from protocol.errors import Rejected

EVERY_TOKEN = f"{keys.ROOT}/*/alive/*"  # every agent's liveliness token
MAX_KEYS = 100_000  # keys `Traffic` keeps; more are counted, not kept
DEFAULT_WINDOW = 10_000  # gaps a rate is computed over, as ros2 topic hz's default window

# Which agent puts each kind of key (the part of the key after the robot id); diagnostics/<agent> name theirs.
PUBLISHERS = {
    "events": "eventgen",
    "events/head": "eventgen",
    "raw": "robot",
    "raw/ack": "eventgen",
    "raw/outbox": "robot",
    "estimate/pi_tilde": "estimator",
    "estimate/mu": "estimator",
    "estimate/status": "estimator",
    "policy": "supervisor",
    "policy/active": "robot",
}


EVERY_BATCH = keys.generator_key(None, "**")  # the generators' batches, which carry robots' events, raw, receipts


def publisher_of(key: str) -> str | None:
    """The agent kind that publishes on `key` (None for keys lmid does not name; fleet keys: `lmid pool`)."""
    try:
        route = keys.route(key)
    except Rejected:
        return None
    if isinstance(route.target, keys.Generator):
        return "robot" if route.kind == "raw" else "eventgen"
    if isinstance(route.target, keys.Shard):
        return "estimator"
    if not isinstance(route.target, keys.Robot):
        return "pool"
    if route.kind.startswith("sensors/"):
        return "robot"
    if route.kind.startswith("diagnostics/"):
        return route.kind.removeprefix("diagnostics/")
    return PUBLISHERS.get(route.kind)


@dataclass
class Gaps:
    """The gaps between one key's messages: count, first and last time, and the last `window` gaps."""

    window: int = DEFAULT_WINDOW
    count: int = 0
    first_s: float = 0.0
    last_s: float = 0.0
    recent: deque[float] = field(default_factory=deque)

    def observe(self, now: float) -> None:
        if self.count:
            self.recent.append(max(0.0, now - self.last_s))
            if len(self.recent) > self.window:
                self.recent.popleft()
        else:
            self.first_s = now
        self.count += 1
        self.last_s = now

    def rate_hz(self) -> float | None:
        """Messages per second over the window's gaps; None before two messages (or if they came at once)."""
        mean = self.mean_gap_s()
        return None if mean is None or mean == 0.0 else 1.0 / mean

    def mean_gap_s(self) -> float | None:
        return sum(self.recent) / len(self.recent) if self.recent else None

    def summary(self) -> dict[str, Any]:
        """The window's statistics, as ros2 topic hz prints them (seconds; rate in Hz)."""
        gaps = self.recent
        if not gaps:
            return {"messages": self.count, "rate_hz": None, "min_s": None, "max_s": None, "std_dev_s": None}
        mean = sum(gaps) / len(gaps)
        spread = math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))
        return {
            "messages": self.count,
            "rate_hz": None if mean == 0.0 else 1.0 / mean,
            "min_s": min(gaps),
            "max_s": max(gaps),
            "std_dev_s": spread,
            "window": len(gaps),
        }


@dataclass
class Traffic:
    """Per key, its `Gaps`, bounded to `max_keys` keys."""

    window: int = DEFAULT_WINDOW
    max_keys: int = MAX_KEYS
    keys: dict[str, Gaps] = field(default_factory=dict)
    dropped_keys: int = 0  # samples on keys past `max_keys`
    held: set[str] = field(default_factory=set)  # keys whose publisher keeps a latest value, quiet meanwhile

    def observe(self, key: str, now: float) -> None:
        gaps = self.keys.get(key)
        if gaps is None:
            if len(self.keys) >= self.max_keys:
                self.dropped_keys += 1
                return
            gaps = self.keys[key] = Gaps(self.window)
        gaps.observe(now)

    def rows(self, now: float, alive: set[str]) -> list[dict[str, Any]]:
        """One row per key, sorted: its kind, publisher (and whether its liveliness token is up, from the
        `lmid/<robot>/alive/<agent>` keys in `alive`), messages, rate, and seconds since the last one; a
        key that only answered for its latest value (`held`) has no messages and no last time."""
        out = []
        quiet = {key: Gaps(self.window) for key in self.held - set(self.keys)}
        for key, gaps in sorted({**self.keys, **quiet}.items()):
            publisher = publisher_of(key)
            robot = key.split("/")[1] if key.count("/") >= 2 else ""
            token = f"{keys.ROOT}/{robot}/alive/{publisher}" if publisher and keys.is_id(robot) else None
            out.append(
                {
                    "key": key,
                    "kind": kind_name(key),
                    "publisher": publisher,
                    "publisher_alive": None if token is None or publisher == "pool" else token in alive,
                    "messages": gaps.count,
                    "rate_hz": gaps.rate_hz(),
                    "last_seen_s": max(0.0, now - gaps.last_s) if gaps.count else None,  # None: a latest value
                }
            )
        return out


# keys whose messages recordings leave out (a robot's outbox state, queryables' answers), and their kinds
UNRECORDED_KINDS = {"raw/outbox": "outbox", "plant": "plant", "events/log": "event_log"}


def kind_name(key: str) -> str | None:
    """The message kind a key carries (`lmid.<kind>` in recordings, or a batch's), None if lmid knows none."""
    try:
        route = keys.route(key)
        if isinstance(route.target, keys.Generator):
            return {"events": "event_batch", "raw": "raw_batch", "raw/ack": "ack_batch"}[route.kind]
        if isinstance(route.target, keys.Shard):
            return "estimate_batch"
        return message_kind(key)
    except Rejected:
        return None


def message_kind(key: str) -> str:
    """The kind of a robot's or the fleet's key, recorded or not; `Rejected` for a key lmid puts nothing on."""
    try:
        return recording.kind_of(key)
    except Rejected:
        kind = UNRECORDED_KINDS.get(keys.route(key).kind)
        if kind is None:
            raise
        return kind


def robot_samples(sample: Sample) -> list[Sample]:
    """The sample as the robots' own keys carry it: a generator's batch split into one sample per robot
    (its entry, on `lmid/<robot>/events`, `raw` or `raw/ack`), any other sample as it is; `Rejected`
    for a batch refused whole."""
    return [Sample(key, payload) for key, payload in inbound.per_robot(sample.key, sample.payload)]


def robot_samples_or_none(sample: Sample) -> list[Sample]:
    """`robot_samples`, with nothing for a batch refused whole (for counting, not for showing)."""
    try:
        return robot_samples(sample)
    except Rejected:
        return []


def json_lines(key: str, payload: bytes) -> list[dict[str, Any]]:
    """The payload's messages as JSON-ready maps, each with its key and kind first; `Rejected` if an
    lmid agent would refuse it (the reason says why)."""
    kind = message_kind(key)
    return [{"key": key, "kind": kind, **fields} for fields in recording.message_maps(key, payload)]
