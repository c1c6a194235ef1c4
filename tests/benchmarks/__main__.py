"""Run the benchmarks: `python -m tests.benchmarks [--only SECTION ...]`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from rich.console import Console

from tests.benchmarks import (
    decisions,
    distributed,
    ecosystem,
    faults,
    numerics,
    physics,
    routing,
    shard,
    tracking,
    up_scale,
)
from tests.benchmarks.harness import Row, run_sections

SECTIONS: dict[str, Callable[[], list[Row]]] = {
    "solve": numerics.solve_rows,
    "synthesis": numerics.synthesis_rows,
    "identification": numerics.identification_rows,
    "ingest": distributed.ingest_rows,
    "latency": distributed.latency_rows,
    "policy-swap": distributed.policy_swap_rows,
    "fleet": distributed.fleet_rows,
    "tls-acl": shard.tls_acl_rows,
    "shard": shard.shard_rows,
    "shard-floor": shard.floor_rows,
    "up": up_scale.up_rows,
    "routing": routing.routing_rows,
    "tracking": tracking.tracking_rows,
    "swap-events": decisions.swap_rows,
    "reach": decisions.reach_rows,
    "boundary": decisions.validity_rows,
    "decisions": decisions.false_disable_rows,
    "drift-alarms": decisions.drift_alarm_rows,
    "intervals": decisions.interval_rows,
    "rowwise": decisions.rowwise_rows,
    "explore": decisions.explore_rows,
    "censored-split": decisions.censored_split_rows,
    "physics-speed": physics.speed_rows,
    "physics-tracking": physics.tracking_rows,
    "physics-mission": physics.mission_rows,
    "faults": faults.fault_rows,
    "recording": ecosystem.recording_rows,
    "spec-synthesis": ecosystem.spec_rows,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks", description=__doc__)
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), help="run only these sections")
    args = parser.parse_args(argv)
    console = Console(width=160) if not sys.stdout.isatty() else Console()
    return run_sections(SECTIONS, args.only or SECTIONS, console)


if __name__ == "__main__":
    sys.exit(main())
