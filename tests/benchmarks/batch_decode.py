"""The estimator's decoding cost per event, a batch of many robots against one message per robot.

`python -m tests.benchmarks.batch_decode [--robots 100] [--events 1 10] [--repeat 300]` times, in
this process, what the estimator does with one tick's events of `--robots` robots, `--events` each:
- one message per robot: each robot's event array through the column parser (`EventDecoder`);
- one batch: the batch read (`inbound.batch`), its entries sorted by owner (`protocol.owners`), and
  each robot's array through the same parser.
Only the decoding is timed, not the transport (see `tests.benchmarks.eventgen_cpu` for the processes)
nor the counting, which is the same either way. The parser is $LMID_EVENT_PARSER's (default: compiled).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from protocol import inbound, keys, messages
from protocol.event_columns import EventDecoder
from protocol.owners import Owners
from protocol.plant_io import load_plant
from tests.support.events import events_from


def timed(run, repeat: int) -> float:
    """The best of 5 rounds of `repeat` runs, in seconds per run."""
    best = float("inf")
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(repeat):
            run()
        best = min(best, (time.perf_counter() - started) / repeat)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.batch_decode", description=__doc__)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--events", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--repeat", type=int, default=300)
    args = parser.parse_args(argv)
    plant = load_plant("pioneer-2at")
    decoder, rng = EventDecoder(plant), np.random.default_rng(1)
    robots = [f"r{k}" for k in range(args.robots)]
    owners = Owners()
    owners.learn([keys.alive_generator(r, "g1") for r in robots], robots)
    for n in args.events:
        arrays = {r: messages.encode_array("event", events_from(plant, r, rng, n)) for r in robots}
        (batch,) = messages.encode_batches("event_batch", "g1", 0.0, arrays)

        def per_robot(arrays=arrays) -> None:
            for robot, payload in arrays.items():
                decoder.decode([payload], robot)

        def batched(batch=batch) -> None:
            read = inbound.batch("g1", "events", batch)
            for robot, payload in owners.sort("g1", read.entries, 0.0).counted:
                decoder.decode([payload], robot)

        total = n * len(robots)
        one, many = timed(per_robot, args.repeat) / total * 1e6, timed(batched, args.repeat) / total * 1e6
        print(f"{len(robots)} robots × {n} events, parser {decoder.parser}: one message per robot {one:.2f} µs/event, "
              f"one batch {many:.2f} µs/event ({len(batch)} bytes)", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
