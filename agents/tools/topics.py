"""`lmid topics`: the lmid keys live on the bus, as `ros2 topic list -v` lists topics.

It listens to `lmid/**` for `--duration-s` (default 2 s), asks which liveliness tokens are up, and
prints one row per key that carried a message: its message kind, the agent that publishes it and
whether that agent's token for the robot is up (a generator's batch is listed, and so is each robot's
events key it carries), how many messages came, their rate and how long ago
the last one came. A key whose publisher keeps its latest value (policies, acknowledgements, estimates,
heads, diagnostics) is listed even if it was quiet meanwhile, its last time "kept"; queryables (a
plant, a log) are not traffic and are not listed. `--json` prints one JSON object per key instead of the table.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from agents.common.bus import Bus
from agents.common.parsing import Parser, seconds
from agents.common.runtime import StopFlag, add_zenoh_flags, open_bus, zenoh_settings
from agents.tools.traffic import EVERY_TOKEN, Traffic, robot_samples_or_none
from protocol import keys

EVERY_KEY = f"{keys.ROOT}/**"
LATEST_VALUES = ("policy", "policy/active", "estimate/*", "events/head", "diagnostics/*")  # kept, answer gets
POLL_S = 0.05


@dataclass(frozen=True)
class TopicsConfig:
    duration_s: float = 2.0
    json: bool = False


def listen(bus: Bus, traffic: Traffic, stop: StopFlag, duration_s: float, clock: Callable[[], float]) -> None:
    """Count every sample on the keys subscribed to, for `duration_s` of `clock` or until stopped."""
    deadline = clock() + duration_s
    while not stop.is_set() and clock() < deadline:
        sample = bus.poll(min(POLL_S, max(0.0, deadline - clock())))
        while sample is not None:
            now = clock()
            traffic.observe(sample.key, now)
            for one in robot_samples_or_none(sample):
                if one.key != sample.key:
                    traffic.observe(one.key, now)  # a robot's events in its generator's batch
            sample = bus.poll(0)


def run(
    config: TopicsConfig, bus: Bus, stop: StopFlag, clock: Callable[[], float] = time.monotonic
) -> list[dict[str, Any]]:
    """Listen, then the rows `lmid topics` prints."""
    traffic = Traffic()
    tokens: list[list[str]] = []
    bus.subscribe(EVERY_KEY, stream=True)
    listen(bus, traffic, stop, config.duration_s, clock)
    for kind in LATEST_VALUES:  # quiet keys that are live all the same: their publishers answer for them
        traffic.held.update(s.key for s in bus.get(f"{keys.ROOT}/*/{kind}", timeout_s=1.0))
    bus.alive_keys_request(EVERY_TOKEN, tokens.append)
    deadline = clock() + 2.0
    while not tokens and clock() < deadline:  # the token get's answer comes through poll
        sample = bus.poll(POLL_S)
        if sample is not None:
            traffic.observe(sample.key, clock())
    return traffic.rows(clock(), set(tokens[0]) if tokens else set())


def table(rows: list[dict[str, Any]]) -> str:
    """The rows as a plain text table, one key per line."""
    if not rows:
        return "no lmid traffic heard"
    lines = [f"{'key':<44} {'kind':<14} {'publisher':<16} {'msgs':>7} {'rate_hz':>9} {'last_s':>7}"]
    for row in rows:
        alive = {True: "", False: " (gone)", None: ""}[row["publisher_alive"]]
        rate = "—" if row["rate_hz"] is None else f"{row['rate_hz']:.1f}"
        last = "kept" if row["last_seen_s"] is None else f"{row['last_seen_s']:.1f}"
        lines.append(
            f"{row['key']:<44} {row['kind'] or '—':<14} {(row['publisher'] or '?') + alive:<16} "
            f"{row['messages']:>7} {rate:>9} {last:>7}"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid topics", description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=seconds, default=2.0, help="how long to listen (default 2)")
    parser.add_argument("--json", action="store_true", help="one JSON object per key instead of the table")
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = TopicsConfig(args.duration_s, args.json)
    stop = StopFlag().install()
    with open_bus(zenoh_settings(args), stop) as bus:
        rows = run(config, bus, stop)
    if config.json:
        for row in rows:
            print(json.dumps(row), flush=True)
    else:
        print(table(rows), flush=True)
    return 0
