"""`lmid echo KEYEXPR`: every message on the matching lmid keys, decoded, one JSON object per line.

Like `ros2 topic echo`: `lmid echo 'lmid/r1/events'`, `lmid echo 'lmid/*/estimate/mu' --once`,
`lmid echo 'lmid/r1/**' --count 20`. Every payload is decoded through `protocol.inbound`, as an agent
would decode it, so events, raw reports, heads, receipts, estimates, policies, sensors and
diagnostics all print as their fields; an array of events (or raw reports) prints one line per item.
A robot's events, raw reports and receipts print on its own keys whether they came there or in its
generator's batch (`lmid/eventgen/<gen>/...`, one message a tick for all the generator's robots).
A payload an agent would refuse is not printed: one line on stderr says which key and why.
`--history` first prints the latest message of keys that keep one (estimates, policies, heads).
`--timeout-s` ends the wait when nothing more comes (exit 1 if nothing came at all).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TextIO

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, positive_int, seconds
from agents.common.runtime import StopFlag, add_zenoh_flags, open_bus, zenoh_settings
from agents.tools.traffic import EVERY_BATCH, json_lines, kind_name, robot_samples
from protocol import keys
from protocol.errors import InputError, Rejected

POLL_S = 0.1


@dataclass(frozen=True)
class EchoConfig:
    key_expr: str
    count: int | None = None  # lines to print, then stop (`--once` is 1)
    timeout_s: float | None = None  # stop after this long with nothing new
    history: bool = False

    def __post_init__(self) -> None:
        check_key_expr(self.key_expr)


def check_key_expr(key_expr: str) -> str:
    """An lmid key expression: `lmid/` and then chunks of an id's alphabet, `*`, `**` or `$*`."""
    chunks = key_expr.split("/")
    if chunks[0] != keys.ROOT or len(chunks) < 2:
        raise InputError(f"{key_expr!r} is not an lmid key expression: it starts with 'lmid/' (e.g. lmid/r1/events)")
    if any(not c for c in chunks):
        raise InputError(f"{key_expr!r} has an empty chunk (two slashes, or one at an end)")
    for chunk in chunks[1:]:
        if chunk not in ("*", "**") and not all(ch.isalnum() or ch in "_-*$@" for ch in chunk):
            raise InputError(f"{key_expr!r}: the chunk {chunk!r} is neither a name nor a wildcard")
        if chunk == "$*":
            raise InputError(f"{key_expr!r}: a chunk of only '$*' is written '*'")
    for first, second in itertools.pairwise(chunks):
        if first == "**" and second in ("*", "**"):
            raise InputError(f"{key_expr!r}: write '**/{second}' as '{'*/**' if second == '*' else '**'}'")
    if "*" not in key_expr and kind_name(key_expr) is None:  # a concrete key must be one lmid puts on
        raise InputError(
            f"{key_expr!r} is no key lmid publishes (a typo? e.g. lmid/r1/events, lmid/r1/estimate/mu; "
            "`lmid topics` lists the live ones)"
        )
    return key_expr


def subscriptions(key_expr: str) -> list[str]:
    """What to subscribe to for `key_expr`: it, and the generators' batches too unless it takes them
    already (a robot's events, raw reports and receipts may come batched; twice would print twice)."""
    batch_keys = [keys.generator_key("g", *kind.split("/")) for kind in keys.BATCH_KINDS]
    return [key_expr] if any(keys.matches(key_expr, k) for k in batch_keys) else [key_expr, EVERY_BATCH]


def wanted(key_expr: str, sample: Sample) -> list[Sample]:
    """The samples a sample stands for (a batch: one per robot) that `key_expr` asks for: a robot's
    own key it matches, or the batch's own key (then every robot's entry)."""
    samples = robot_samples(sample)
    if keys.matches(key_expr, sample.key):
        return samples
    return [s for s in samples if keys.matches(key_expr, s.key)]


@dataclass
class Printer:
    """Prints samples as JSON lines until `count` lines are out; says on `errors` what it refused."""

    out: TextIO
    errors: TextIO
    count: int | None = None
    printed: int = 0
    refused: int = 0

    @property
    def done(self) -> bool:
        return self.count is not None and self.printed >= self.count

    def take(self, sample: Sample, key_expr: str) -> None:
        """Print what the sample says on the keys `key_expr` asks for, a generator's batch robot by robot."""
        try:
            samples = wanted(key_expr, sample)
        except Rejected as exc:
            samples = []
            self.refuse(sample.key, exc)
        for one in samples:
            try:
                lines = json_lines(one.key, one.payload)
            except Rejected as exc:
                self.refuse(one.key, exc)
                continue
            for line in lines:
                if self.done:
                    return
                print(json.dumps(line), file=self.out, flush=True)
                self.printed += 1

    def refuse(self, key: str, exc: Rejected) -> None:
        self.refused += 1
        print(f"lmid echo: refused a message on {key}: {exc.reason}: {exc.detail}", file=self.errors)


def run(
    config: EchoConfig, bus: Bus, stop: StopFlag, printer: Printer, clock: Callable[[], float] = time.monotonic
) -> int:
    """Print until `count` lines, `timeout_s` of quiet, or a stop; the exit code (1: nothing came)."""
    for key in subscriptions(config.key_expr):
        bus.subscribe(key, history=config.history and key == config.key_expr, stream=True)
    quiet_since = now = clock()
    while not stop.is_set() and not printer.done:
        if config.timeout_s is not None and now - quiet_since >= config.timeout_s:
            break
        sample = bus.poll(POLL_S)
        while sample is not None and not printer.done:
            printed = printer.printed
            printer.take(sample, config.key_expr)
            if printer.printed > printed:  # quiet means nothing printed: batches of other robots come on
                quiet_since = clock()
            sample = bus.poll(0)
        now = clock()
    return 0 if printer.printed else 1


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid echo", description=__doc__.splitlines()[0])
    parser.add_argument("key_expr", metavar="KEYEXPR", help="an lmid key or key expression, e.g. 'lmid/r1/events'")
    parser.add_argument("--once", action="store_true", help="print one message and exit")
    parser.add_argument("--count", type=positive_int, help="print this many messages (lines) and exit")
    parser.add_argument("--timeout-s", type=seconds, help="exit after this long without a new message")
    parser.add_argument("--history", action="store_true", help="first the latest message of keys that keep one")
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.once and args.count:
        raise InputError("--once and --count say the same thing: give one of them")
    config = EchoConfig(args.key_expr, 1 if args.once else args.count, args.timeout_s, args.history)
    stop = StopFlag().install()
    with open_bus(zenoh_settings(args), stop) as bus:
        return run(config, bus, stop, Printer(sys.stdout, sys.stderr, config.count))
