"""`lmid hz KEYEXPR`: the rate of the messages on the matching lmid keys, as `ros2 topic hz` gives it.

Once a second it prints the average rate over the last `--window` gaps between messages, with the
smallest and largest gap and their standard deviation (a robot's events that come in its
generator's batch count as messages on the robot's own key); `--per-key` prints a line per key instead
of one for all keys that match. It stops on Ctrl-C, after `--duration-s`, or with `--json` lines
for a program to read.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, positive_int, seconds
from agents.common.runtime import StopFlag, add_zenoh_flags, open_bus, zenoh_settings
from agents.tools.echo import check_key_expr, subscriptions, wanted
from agents.tools.traffic import DEFAULT_WINDOW, Gaps, Traffic
from protocol.errors import Rejected

REPORT_EVERY_S = 1.0
POLL_S = 0.05


@dataclass(frozen=True)
class HzConfig:
    key_expr: str
    window: int = DEFAULT_WINDOW
    duration_s: float | None = None
    per_key: bool = False
    json: bool = False

    def __post_init__(self) -> None:
        check_key_expr(self.key_expr)


def report(label: str, summary: dict[str, Any]) -> str:
    """One line in ros2's words."""
    if summary["rate_hz"] is None:
        return f"{label}: {summary['messages']} message(s), no rate yet"
    return (
        f"{label}: average rate: {summary['rate_hz']:.3f} Hz\n"
        f"\tmin: {summary['min_s']:.4f}s max: {summary['max_s']:.4f}s std dev: {summary['std_dev_s']:.5f}s "
        f"window: {summary['window']}"
    )


def run(config: HzConfig, bus: Bus, stop: StopFlag, out: TextIO, clock: Callable[[], float] = time.monotonic) -> int:
    """Listen and report once a second; the exit code (1: nothing came)."""
    every, per_key = Gaps(config.window), Traffic(config.window)
    for key in subscriptions(config.key_expr):
        bus.subscribe(key, stream=True)
    start = clock()
    next_report = start + REPORT_EVERY_S
    reported: tuple[int, float] | None = None  # the message count and the time of the last report
    while not stop.is_set() and (config.duration_s is None or clock() - start < config.duration_s):
        sample = bus.poll(POLL_S)
        while sample is not None:
            now = clock()
            for key in matching_keys(config.key_expr, sample):
                every.observe(now)
                per_key.observe(key, now)
            sample = bus.poll(0)
        if clock() >= next_report:
            next_report += REPORT_EVERY_S
            _print(config, every, per_key, out, clock())
            reported = (every.count, clock())
    if reported is None or reported[0] != every.count or clock() - reported[1] > POLL_S:
        _print(config, every, per_key, out, clock())  # the last report, unless the one just before said it
    return 0 if every.count else 1


def matching_keys(key_expr: str, sample: Sample) -> list[str]:
    """The keys, of those the sample stands for (a generator's batch: its robots' own), that match."""
    try:
        return [s.key for s in wanted(key_expr, sample)]
    except Rejected:
        return []


def _print(config: HzConfig, every: Gaps, per_key: Traffic, out: TextIO, now: float) -> None:
    """One report; a key with nothing new for a whole report interval says so, its last rate is no rate."""
    chosen = sorted(per_key.keys.items()) if config.per_key and per_key.keys else [(config.key_expr, every)]
    for label, gaps in chosen:
        summary = gaps.summary()
        quiet_s = now - gaps.last_s if gaps.count else None
        if quiet_s is not None and quiet_s > REPORT_EVERY_S:
            summary = {**summary, "rate_hz": None, "quiet_s": quiet_s}
        if config.json:
            print(json.dumps({"key": label, **summary}), file=out, flush=True)
        elif summary.get("quiet_s") is not None:
            print(f"{label}: no new messages for {summary['quiet_s']:.1f} s", file=out, flush=True)
        else:
            print(report(label, summary), file=out, flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid hz", description=__doc__.splitlines()[0])
    parser.add_argument("key_expr", metavar="KEYEXPR", help="an lmid key or key expression, e.g. 'lmid/r1/events'")
    parser.add_argument(
        "--window", type=positive_int, default=DEFAULT_WINDOW, help="gaps the statistics cover (default 10000)"
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this long (default: at Ctrl-C)")
    parser.add_argument("--per-key", action="store_true", help="a line per matching key instead of one for all")
    parser.add_argument("--json", action="store_true", help="print each report as a JSON object")
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = HzConfig(args.key_expr, args.window, args.duration_s, args.per_key, args.json)
    stop = StopFlag().install()
    with open_bus(zenoh_settings(args), stop) as bus:
        return run(config, bus, stop, sys.stdout)
