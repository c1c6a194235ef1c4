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

The view says how fresh it is: its title gives the age of the newest message, and "no router" once
the session has lost its router (what is shown is then what came before). The estimator's admission
of a robot (its events wait, reported as `unverified_robot`, until it has checked the robot's
generator and plant) is how every robot starts, so the diagnostics column counts it apart from
faults ("admitting" until the robot's first estimate). The overview fits 80 columns: a robot's
disabled pairs are counted there and listed in `--robot R`'s detail. `--robot R` naming a robot that
nothing on the network knows (no liveliness token, no message) is an error once connected, naming
the robots that exist.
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
from agents.tools.traffic import EVERY_TOKEN
from protocol import inbound, keys, recording
from protocol.errors import InputError, Rejected

KINDS = ("estimate/pi_tilde", "estimate/mu", "estimate/status", "policy", "policy/active", "diagnostics/*")


ADMISSION = frozenset({"unverified_robot"})  # diagnostics of a robot's admission: how every robot starts
UNKNOWN_GRACE_S = 3.0  # how long `--robot R` waits for a sign of R before calling it unknown
DISABLED_SHOWN = 2  # disabled pairs the overview lists; more are counted
# the overview's columns and their widest cells: seven columns and their borders fit 80 characters
COLUMNS = (("robot", 12), ("events", 9), ("rule 1", 7), ("μ(init)", 7), ("policy", 9), ("disabled", 14), ("faults", 16))


@dataclass
class WatchModel:
    """The latest message of each kind, per robot (diagnostics: per agent), as typed values, and when
    the newest came (`now` as the caller's monotonic clock gives it)."""

    latest: dict[str, dict[str, Any]] = field(default_factory=dict)
    refused: int = 0  # samples that did not decode (shown, never fatal)
    newest_at: float | None = None

    def take(self, sample: Sample, now: float = 0.0) -> None:
        try:
            message = inbound.read(sample.key, sample.payload)
        except Rejected:
            self.refused += 1
            return
        route = keys.route(sample.key)
        if isinstance(route.target, keys.Robot):
            self.latest.setdefault(route.target.id, {})[route.kind] = message
            self.newest_at = now

    def title(self, now: float | None, router_up: bool = True) -> str:
        """What the view is: its age, and whether the router is still there."""
        if now is None:
            return "lmid: robots"
        if self.newest_at is None:
            return "lmid: robots (no router)" if not router_up else "lmid: robots (nothing heard yet)"
        age = f"newest message {max(0.0, now - self.newest_at):.1f} s ago"
        return f"lmid: robots (no router; {age})" if not router_up else f"lmid: robots ({age})"

    def overview(self, now: float | None = None, router_up: bool = True, most: int | None = None) -> Table:
        """One row per robot; with `most`, at most that many, those with faults first, and a caption that
        counts the rest (a table of a thousand rows, redrawn twice a second, took a fifth of a core)."""
        table = Table(title=self.title(now, router_up))
        for column, widest in COLUMNS:
            table.add_column(column, no_wrap=True, overflow="ellipsis", max_width=widest)
        robots = sorted(self.latest.items())
        if most is not None and len(robots) > most:
            cells = {r: faults_cell(latest, "estimate/mu" in latest) for r, latest in robots}
            rank = {r: 2 if cell == "0" else 1 if cell == "admitting" else 0 for r, cell in cells.items()}
            faulty = sum(rank[r] == 0 for r in rank)
            counted = sum(latest["estimate/mu"].n_events for _, latest in robots if "estimate/mu" in latest)
            table.caption = f"… and {len(robots) - most} more robots ({faulty} with faults; {counted} events counted)"
            robots = sorted(robots, key=lambda item: rank[item[0]])[:most]  # stable: by id within each rank
        for robot, latest in robots:
            status, mu = latest.get("estimate/status"), latest.get("estimate/mu")
            per_state = status.gaussian.get("per_state", []) if status else []
            met = sum(1 for s in per_state if isinstance(s, dict) and s.get("met_at"))
            visited = sum(1 for s in per_state if isinstance(s, dict) and s.get("visits"))
            policy, active = latest.get("policy"), latest.get("policy/active")
            n_events = mu.n_events if mu else status.n_events if status else "—"
            table.add_row(
                robot,
                str(n_events),
                f"{met}/{visited}" if per_state else "—",
                f"{mu.mu[0]:.4f}" if mu is not None and mu.mu.size else "—",
                f"{policy.version if policy else '—'} ({active.version if active else '—'})",
                disabled_cell(policy.disabled if policy else ()),
                faults_cell(latest, estimated=mu is not None),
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

    def view(self, robot: str | None, now: float | None = None, router_up: bool = True) -> Group:
        return Group(self.overview(now, router_up), *([self.detail(robot)] if robot else []))


def disabled_cell(disabled: Any) -> str:
    """The first pairs a policy disables, and how many more."""
    pairs = [f"{s}:{e}" for s, e in disabled]
    if len(pairs) <= DISABLED_SHOWN:
        return " ".join(pairs) or "—"
    return f"{' '.join(pairs[:DISABLED_SHOWN])} +{len(pairs) - DISABLED_SHOWN}"


def faults_cell(latest: dict[str, Any], estimated: bool) -> str:
    """Refused inputs and alarms counted on the robot's diagnostics, with the newest reason (which agent
    counted it is in `--json`); the
    admission's own reports are not faults (while they are all there is, and no estimate came yet,
    the robot is being admitted)."""
    diagnostics = [m for kind, m in latest.items() if kind.startswith("diagnostics/")]
    faults = sum(n for d in diagnostics for reason, n in d.counts.items() if reason not in ADMISSION)
    if not faults:
        return "admitting" if not estimated and diagnostics else "0"
    newest = max((d for d in diagnostics if d.reason not in ADMISSION), key=lambda d: d.t, default=None)
    return f"{faults} {newest.reason}" if newest else str(faults)


def unknown_robot(robot: str, tokens: list[str], model: WatchModel) -> str | None:
    """Why `--robot robot` shows nothing, naming the robots that exist; None if something knows it."""
    known = sorted({key.split("/")[1] for key in tokens} | set(model.latest))
    if robot in known:
        return None
    return f"no robot {robot!r} on this network; robots: {', '.join(known) if known else 'none'}"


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
    if args.robot is not None:  # `--robot ''` too: not every robot, an invalid id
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
    show: Callable[[Sample], None] = lambda sample: model.take(sample, time.monotonic())  # noqa: E731
    if args.json:
        show = lambda sample: print_json(model, sample)  # noqa: E731 - one line is clearer
    with open_bus(settings, stop) as bus:
        subscribe_all(bus, args.robot)
        if args.robot:
            check_robot_exists(bus, args.robot, model, stop)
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
            if not args.json:  # its title says how old the newest message is, as the live view's does
                console.print(model.view(args.robot, time.monotonic(), bus.router_up()))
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
                    model.take(sample, time.monotonic())
                    sample = bus.poll(0)
                live.update(model.view(args.robot, time.monotonic(), bus.router_up()))
    return 0


def check_robot_exists(
    bus: Bus, robot: str, model: WatchModel, stop: StopFlag, grace_s: float = UNKNOWN_GRACE_S
) -> None:
    """Once connected: `InputError` naming the robots that exist if nothing knows `robot` within
    `grace_s` (no liveliness token of any of its agents, no message about it)."""
    deadline = time.monotonic() + grace_s
    while not stop.is_set():
        tokens: list[list[str]] = []
        bus.alive_keys_request(EVERY_TOKEN, tokens.append)
        while not tokens and time.monotonic() < deadline + 2.0:
            sample = bus.poll(0.05)
            if sample is not None:
                model.take(sample, time.monotonic())
        why = unknown_robot(robot, tokens[0] if tokens else [], model)
        if why is None:
            return
        if time.monotonic() >= deadline:
            raise InputError(why)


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
