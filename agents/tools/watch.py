"""`lmid watch`: a live terminal view of what a user subscribes to.

One row per robot, its columns:
- **events**: the events the estimator has counted for the robot (each seq exactly once), from its
  latest μ estimate;
- **rule 1 met**: the states whose visits reached stopping rule 1's conservative bound (eq. 23), out
  of the states visited so far;
- **μ(initial)**: the language measure of the robot's first state (the plant's initial state in
  every shipped plant), from the latest estimate;
- **policy (active)**: the version of the supervisor's latest policy, and in brackets the version
  the robot acknowledged it applies (they differ while a new policy travels);
- **disabled**: the state:event pairs that policy disables;
- **diagnostics**: inputs refused (or alarms, such as drift) counted on the robot's diagnostics keys,
  with the agent and reason of the newest.
With `--robot R`, also that robot's Π̃ rows (each event's estimate and count) and μ per state, open
loop and under the policy. It subscribes with history, so it shows the latest estimates at once.
`--once` prints one snapshot as soon as an estimate is in (or after `--timeout-s`) and exits.
`--json` prints, instead of tables, every message as it arrives, one JSON object per line: its key
and kind, then its fields as they travel (the same JSON as in a recording of `lmid record`).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser
from agents.common.runtime import StopFlag, add_zenoh_flags, open_bus, zenoh_settings
from protocol import inbound, keys, recording
from protocol.errors import InputError, Rejected

KINDS = ("estimate/pi_tilde", "estimate/mu", "estimate/status", "policy", "policy/active", "diagnostics/*")


@dataclass
class WatchModel:
    """The latest message of each kind, per robot (diagnostics: per agent), as typed values."""

    latest: dict[str, dict[str, Any]] = field(default_factory=dict)
    refused: int = 0  # samples that did not decode (shown, never fatal)

    def take(self, sample: Sample) -> None:
        try:
            message = inbound.read(sample.key, sample.payload)
        except Rejected:
            self.refused += 1
            return
        route = keys.route(sample.key)
        if isinstance(route.target, keys.Robot):
            self.latest.setdefault(route.target.id, {})[route.kind] = message

    def overview(self) -> Table:
        table = Table(title="lmid: robots")
        for column in ("robot", "events", "rule 1 met", "μ(initial)", "policy (active)", "disabled", "diagnostics"):
            table.add_column(column)
        for robot, latest in sorted(self.latest.items()):
            status, mu = latest.get("estimate/status"), latest.get("estimate/mu")
            per_state = status.gaussian.get("per_state", []) if status else []
            met = sum(1 for s in per_state if isinstance(s, dict) and s.get("met_at"))
            visited = sum(1 for s in per_state if isinstance(s, dict) and s.get("visits"))
            policy, active = latest.get("policy"), latest.get("policy/active")
            diagnostics = [m for kind, m in latest.items() if kind.startswith("diagnostics/")]
            rejects = sum(sum(d.counts.values()) for d in diagnostics)
            newest = max(diagnostics, key=lambda d: d.t) if diagnostics else None
            last = f" (last: {newest.agent} {newest.reason})" if rejects and newest else ""
            n_events = mu.n_events if mu else status.n_events if status else "—"
            table.add_row(
                robot,
                str(n_events),
                f"{met}/{visited} visited" if per_state else "—",
                f"{mu.mu[0]:.4f}" if mu is not None and mu.mu.size else "—",
                f"{policy.version if policy else '—'} ({active.version if active else '—'})",
                " ".join(f"{s}:{e}" for s, e in (policy.disabled if policy else ())) or "—",
                f"{rejects}{last}",
            )
        return table

    def detail(self, robot: str) -> Table:
        latest = self.latest.get(robot, {})
        pi, mu = latest.get("estimate/pi_tilde"), latest.get("estimate/mu")
        table = Table(title=f"{robot}: Π̃ rows and μ")
        for column in ("state", "μ", "μ supervised", "Π̃ row (event: estimate, count)"):
            table.add_column(column)
        if pi is None or mu is None or len(mu.mu) != len(pi.states):
            return table
        for i, state in enumerate(pi.states):
            row = ", ".join(
                f"{e}: {pi.pi_tilde[i][j]:.3f} ({pi.counts[i][j]})"
                for j, e in enumerate(pi.events)
                if pi.counts[i][j] or pi.pi_tilde[i][j]
            )
            table.add_row(state, f"{mu.mu[i]:.4f}", f"{mu.mu_supervised[i]:.4f}", row or "—")
        return table

    def view(self, robot: str | None) -> Group:
        return Group(self.overview(), *([self.detail(robot)] if robot else []))


def subscribe_all(bus: Bus, robot: str | None) -> None:
    for kind in KINDS:
        for key in keys.robot_pattern([robot] if robot else None, *kind.split("/")):
            bus.subscribe(key, history=True)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lmid watch",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robot", help="show this robot in detail (default: every robot, in one table)")
    parser.add_argument("--once", action="store_true", help="print one snapshot and exit")
    parser.add_argument("--json", action="store_true", help="print each message as one JSON object per line")
    parser.add_argument(
        "--timeout-s", type=float, default=10.0, help="with --once: how long to wait for data, connecting included"
    )
    add_zenoh_flags(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.robot:
        keys.check_id(args.robot)
    if not 0.0 < args.timeout_s <= 86_400:  # also refuses nan
        raise InputError(f"--timeout-s must lie in (0, 86400], got {args.timeout_s}")
    model = WatchModel()
    stop = StopFlag().install()
    console = Console()
    deadline = time.monotonic() + args.timeout_s
    settings = zenoh_settings(args)
    if args.once:  # --timeout-s bounds the whole wait, connecting included
        settings = replace(settings, connect_timeout_s=min(settings.connect_timeout_s, args.timeout_s))
    show: Callable[[Sample], None] = model.take
    if args.json:
        show = lambda sample: print_json(model, sample)  # noqa: E731 - one line is clearer
    with open_bus(settings, stop) as bus:
        subscribe_all(bus, args.robot)
        if args.once:
            while (
                time.monotonic() < deadline
                and not stop.is_set()
                and not any("estimate/mu" in v for v in model.latest.values())
            ):
                sample = bus.poll(0.1)
                while sample is not None:
                    show(sample)
                    sample = bus.poll(0)
            if not args.json:
                console.print(model.view(args.robot))
            return 0 if model.latest else 1
        if args.json:
            while not stop.is_set():
                sample = bus.poll(0.25)
                while sample is not None:
                    show(sample)
                    sample = bus.poll(0)
            return 0
        with Live(model.view(args.robot), console=console, refresh_per_second=4) as live:
            while not stop.is_set():
                sample = bus.poll(0.25)
                while sample is not None:
                    model.take(sample)
                    sample = bus.poll(0)
                live.update(model.view(args.robot))
    return 0


def print_json(model: WatchModel, sample: Sample) -> None:
    """One line per message: {"key", "kind", then its fields}; what an agent would refuse is counted, not shown."""
    model.take(sample)
    try:
        kind = recording.kind_of(sample.key)
        maps = recording.message_maps(sample.key, sample.payload)
    except Rejected:
        return
    for fields in maps:
        print(json.dumps({"key": sample.key, "kind": kind, **fields}), flush=True)
