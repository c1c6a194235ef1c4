"""What Python's cyclic garbage collector costs over a shard's robot tracks.

    python -m tests.benchmarks.gc_tracks [--robots 1000] [--events 2000] [--freeze]

Builds an `EstimatorCore` of `--robots` robots and counts `--events` events into each (batches of
10, as a shard's ticks bring them, round robin). Prints the objects the collector tracks because of
the tracks, and the CPU time of one full collection (`gc.collect()`, best of 5): the pause a shard
takes whenever the interpreter collects its oldest generation. CPU time, not wall time, so that a
shared machine's load does not count. `--freeze` calls `gc.freeze()` first, as the estimator agent
did (process-wide), to compare.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from estimator.service import EstimatorCore
from protocol.event_columns import EventColumns
from protocol.plant_io import load_plant
from tests.support.events import events_from


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.gc_tracks", description=__doc__)
    parser.add_argument("--robots", type=int, default=1000)
    parser.add_argument("--events", type=int, default=2000, help="per robot")
    parser.add_argument("--freeze", action="store_true", help="gc.freeze() before the collections timed")
    args = parser.parse_args(argv)
    plant = load_plant("pioneer-2at")
    core = EstimatorCore(plant)
    robots = [f"r{k}" for k in range(args.robots)]
    stream = events_from(plant, "r0", np.random.default_rng(1), args.events)
    rows = [(seq, plant.state_index[e["state"]], plant.event_index[e["event"]], 0) for seq, e in enumerate(stream, 1)]
    batches = [EventColumns.of_rows(rows[k : k + 10]) for k in range(0, len(rows), 10)]
    gc.collect()
    before = len(gc.get_objects())
    for batch in batches:
        for robot in robots:
            core.ingest(robot, batch)
    gc.collect()
    tracked = len(gc.get_objects()) - before
    if args.freeze:
        gc.freeze()
    full = min(_cpu(gc.collect) for _ in range(5))
    print(f"robots {args.robots}, {args.events} events each, gc.freeze() {args.freeze}")
    print(f"objects tracked because of the tracks: {tracked} ({tracked / args.robots:.0f} per robot)")
    print(f"one full collection: {full * 1000:.1f} ms of CPU")


def _cpu(call) -> float:
    clock = time.process_time()
    call()
    return time.process_time() - clock


if __name__ == "__main__":
    main()
