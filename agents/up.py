"""`lmid up`: the main job. An embedded router and every agent for N robots, as separate processes.

The plan (`plan_processes`) is data: one router; robot and event-generator processes hosting up
to `--robots-per-process` robots each (every robot keeps its own keys); one estimator; one
supervisor. Each child is started with `subprocess` in a session of its own, with its output in
`<state-dir>/logs/`, and knows up's pid, so it stops by itself if up dies. Live progress shows
events and policies per robot. Ctrl-C, SIGTERM or `--duration-s` stop the agents first (so they
write their checkpoints), then the router, waiting on each and killing what does not stop; a
summary follows. State (event logs, checkpoints) persists in `--state-dir` across runs, unless
`--fresh`.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.live import Live

from agents.parsing import Parser
from agents.runtime import DEFAULT_ENDPOINT, PARENT_ENV, StopFlag, ZenohSettings, open_bus
from agents.watch import WatchModel, subscribe_all
from protocol.errors import InputError

STOP_GRACE_S = 10.0


@dataclass(frozen=True)
class UpConfig:
    robots: int = 2
    sim: str = "markov"
    plant: str = "pioneer-2at"
    rate_hz: float = 100.0
    listen: str = DEFAULT_ENDPOINT
    state_dir: Path = Path("lmid-state")
    robots_per_process: int = 8
    duration_s: float | None = None
    seed: int = 0
    fresh: bool = False
    publish_interval_s: float = 0.005
    mode: str = "cumulative"
    scenario: Path | None = None
    speed: float = 20.0

    def __post_init__(self) -> None:
        if not 1 <= self.robots <= 1000:
            raise InputError(f"--robots must lie in [1, 1000], got {self.robots}")
        if self.robots_per_process < 1:
            raise InputError("--robots-per-process must be at least 1")
        if self.duration_s is not None and self.duration_s <= 0:
            raise InputError("--duration-s must be positive")


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    argv: tuple[str, ...]


def robot_ids(n: int) -> list[str]:
    return [f"r{k}" for k in range(1, n + 1)]


def plan_processes(config: UpConfig) -> list[ProcessSpec]:
    """Every child of `lmid up`, router first."""
    lmid = (sys.executable, "-m", "agents.cli")
    connect = ("--connect", config.listen)
    plant = ("--plant", config.plant)
    ids = robot_ids(config.robots)
    groups = [ids[k : k + config.robots_per_process] for k in range(0, len(ids), config.robots_per_process)]
    specs = [ProcessSpec("router", (*lmid, "router", "--listen", config.listen))]
    for k, group in enumerate(groups, start=1):
        robots = ",".join(group)
        specs.append(
            ProcessSpec(
                f"eventgen-{k}",
                (
                    *lmid,
                    "eventgen",
                    "--id",
                    robots,
                    *plant,
                    "--sim",
                    config.sim,
                    "--seed",
                    str(config.seed + k),
                    "--log-dir",
                    str(config.state_dir / "events"),
                    *connect,
                ),
            )
        )
        specs.append(
            ProcessSpec(
                f"robot-{k}",
                (
                    *lmid,
                    "robot",
                    "--id",
                    robots,
                    "--sim",
                    config.sim,
                    *plant,
                    "--rate-hz",
                    str(config.rate_hz),
                    "--speed",
                    str(config.speed),
                    "--seed",
                    str(config.seed + k),
                    *(("--scenario", str(config.scenario)) if config.scenario else ()),
                    *connect,
                ),
            )
        )
    specs.append(
        ProcessSpec(
            "estimator",
            (
                *lmid,
                "estimator",
                "--robots",
                ",".join(ids),
                *plant,
                "--state-dir",
                str(config.state_dir),
                "--publish-interval-s",
                str(config.publish_interval_s),
                "--mode",
                config.mode,
                *connect,
            ),
        )
    )
    specs.append(ProcessSpec("supervisor", (*lmid, "supervisor", "--robots", ",".join(ids), *plant, *connect)))
    return specs


class Children:
    """The running children: start, check, stop in order."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.running: list[tuple[ProcessSpec, subprocess.Popen[bytes]]] = []

    def start(self, spec: ProcessSpec) -> None:
        log = open(self.log_dir / f"{spec.name}.log", "wb")  # noqa: SIM115 - handed to the child
        env = {**os.environ, PARENT_ENV: str(os.getpid())}
        process = subprocess.Popen(spec.argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        log.close()
        self.running.append((spec, process))

    def failed(self) -> list[str]:
        return [f"{spec.name} exited with code {p.returncode}" for spec, p in self.running if p.poll() is not None]

    def stop(self) -> list[str]:
        """SIGTERM the agents, then the router; kill whatever outlives the grace period."""
        problems = []
        agents = [(s, p) for s, p in self.running if s.name != "router"]
        routers = [(s, p) for s, p in self.running if s.name == "router"]
        for batch in (agents, routers):
            for _, process in batch:
                if process.poll() is None:
                    process.terminate()
            deadline = time.monotonic() + STOP_GRACE_S
            for spec, process in batch:
                try:
                    process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
                    problems.append(f"{spec.name} did not stop within {STOP_GRACE_S:g} s and was killed")
        return problems


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid up", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=2, help="number of robots (default 2)")
    parser.add_argument("--sim", default="markov", help="robot simulation backend: markov or physics (default markov)")
    parser.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="Markov robot: events per second per robot")
    parser.add_argument(
        "--speed", type=float, default=20.0, help="physics robot: simulated seconds per wall second (default 20)"
    )
    parser.add_argument("--mode", default="cumulative", help="estimator mode: cumulative, forgetting or pf")
    parser.add_argument("--scenario", type=Path, metavar="FILE", help="scheduled changes of pi for every robot")
    parser.add_argument("--duration-s", "--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=Path("lmid-state"),
        help="event logs, checkpoints and agent logs (default ./lmid-state)",
    )
    parser.add_argument("--fresh", action="store_true", help="delete --state-dir first")
    parser.add_argument("--robots-per-process", type=int, default=8)
    parser.add_argument("--publish-interval-s", type=float, default=0.005, help="estimator publish interval")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = UpConfig(
        args.robots,
        args.sim,
        args.plant,
        args.rate_hz,
        args.listen,
        args.state_dir,
        args.robots_per_process,
        args.duration_s,
        args.seed,
        args.fresh,
        args.publish_interval_s,
        args.mode,
        args.scenario,
        args.speed,
    )
    if config.fresh and config.state_dir.exists():
        shutil.rmtree(config.state_dir)
    (config.state_dir / "logs").mkdir(parents=True, exist_ok=True)
    console = Console()
    stop = StopFlag().install()
    children = Children(config.state_dir / "logs")
    started = time.monotonic()
    model = WatchModel()
    failures: list[str] = []
    try:
        for spec in plan_processes(config):
            children.start(spec)
        console.print(f"lmid up: {config.robots} robot(s), router on {config.listen}, state in {config.state_dir}")
        with open_bus(ZenohSettings((config.listen,))) as bus:
            subscribe_all(bus, None)
            with Live(model.overview(), console=console, refresh_per_second=2, transient=False) as live:
                while not stop.is_set() and not (config.duration_s and time.monotonic() - started >= config.duration_s):
                    sample = bus.poll(0.25)
                    while sample is not None:
                        model.take(sample)
                        sample = bus.poll(0)
                    live.update(model.overview())
                    failures = children.failed()
                    if failures:
                        break
    finally:
        problems = children.stop()
    _summary(console, model, time.monotonic() - started, failures + problems, config)
    return 1 if failures or problems else 0


def _summary(console: Console, model: WatchModel, elapsed: float, problems: list[str], config: UpConfig) -> None:
    console.line()
    total = sum(int(v.get("estimate/mu", {}).get("n_events", 0)) for v in model.latest.values())
    console.print(
        f"lmid up: stopped after {elapsed:.1f} s; {total} events counted over "
        f"{len(model.latest)} robot(s); logs in {config.state_dir / 'logs'}"
    )
    for problem in problems:
        console.print(f"lmid up: problem: {problem}", style="red")
