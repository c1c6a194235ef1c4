"""CPU per event of one event-generator process hosting many robots, read from /proc.

`python -m tests.benchmarks.eventgen_cpu [--robots 100] [--rate-hz 10] [--measure-s 30] [--rounds 2]
[--code DIR]` starts a router, one `lmid robot` process and one `lmid eventgen` process for all the
robots, and one plain zenoh subscriber of `lmid/**` (so every message has a reader, as an estimator
would be), waits until every robot has started, and then reads the CPU seconds of each process over
`--measure-s` against the events the generator logged meanwhile (its logs, scanned). `--code DIR`
runs another checkout's lmid (e.g. `git archive main | tar -x -C DIR`), for a before-and-after in the
same conditions; the logs are read with this checkout's reader (the format is the same).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from robot_sim.eventlog import scan
from tests.benchmarks.shard import cpu_s
from tests.integration.processes import LMID, free_endpoint, wait_until

SUBSCRIBER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", '["%s"]')
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as session:
    sub = session.declare_subscriber("lmid/**", lambda sample: None)
    print("subscribed", flush=True)
    sys.stdin.read()
"""


def logged(folder: Path) -> int:
    return sum(sum(r.kind == "event" for r in scan(path)) for path in folder.glob("*.events"))


def one_round(robots: int, rate_hz: float, measure_s: float, code: Path | None) -> dict[str, float]:
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    endpoint = free_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        ids = ",".join(f"r{k}" for k in range(robots))
        connect = ("--connect", endpoint)
        cwd = str(code) if code is not None else None
        started = []

        def start(name: str, *argv: str, **kwargs) -> subprocess.Popen:
            out = open(folder / f"{name}.out", "w")  # noqa: SIM115 - closed with the process
            process = subprocess.Popen([*argv], env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, **kwargs)
            started.append(process)
            return process

        def said(name: str) -> str:
            return (folder / f"{name}.out").read_text(errors="replace")

        try:
            router = start("router", *LMID, "router", "--listen", endpoint)
            wait_until(lambda: "listening" in said("router"), 30, "the router")
            sub = start("subscriber", sys.executable, "-c", SUBSCRIBER % endpoint, stdin=subprocess.PIPE)
            gen = start("eventgen", *LMID, "eventgen", "--id", ids, "--log-dir", str(folder / "events"), *connect)
            wait_until(lambda: "ready" in said("eventgen"), 60, "the event generator")
            robot = start("robot", *LMID, "robot", "--id", ids, "--rate-hz", f"{rate_hz:g}", "--state-dir",
                          str(folder / "robots"), *connect)  # fmt: skip
            wait_until(lambda: said("robot").count(" started: ") >= robots, 120, "every robot")
            time.sleep(3.0)
            pids = {"eventgen": gen.pid, "robot": robot.pid, "router": router.pid, "subscriber": sub.pid}
            before = {name: cpu_s(pid) for name, pid in pids.items()}
            events_before = logged(folder / "events")
            time.sleep(measure_s)
            after = {name: cpu_s(pid) for name, pid in pids.items()}
            events = logged(folder / "events") - events_before
        finally:
            for process in reversed(started):
                process.terminate()
            for process in started:
                try:
                    process.wait(15)
                except subprocess.TimeoutExpired:
                    process.kill()
        return {"events": events, **{name: (after[name] - before[name]) / events * 1e6 for name in pids}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.eventgen_cpu", description=__doc__)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--measure-s", type=float, default=30.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--code", type=Path, help="another checkout to run (PYTHONPATH), e.g. main's")
    args = parser.parse_args(argv)
    for k in range(args.rounds):
        row = one_round(args.robots, args.rate_hz, args.measure_s, args.code)
        load = os.getloadavg()[0]
        cells = " ".join(f"{name} {value:.1f} µs/event" for name, value in row.items() if name != "events")
        rate = row["events"] / args.measure_s
        print(f"round {k + 1}: {row['events']} events in {args.measure_s:g} s ({rate:.0f}/s of "
              f"{args.robots * args.rate_hz:g}/s executed); {cells}; load {load:.1f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
