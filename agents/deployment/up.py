"""`lmid up`: the main job. An embedded router and every agent for N robots, as separate processes.

The plan (`plan_processes`) is data: one router; robot and event-generator processes hosting up to
`--robots-per-process` robots each (by default `default_grouping`: at most four of each kind; every
robot keeps its own keys); one estimator; one supervisor
(with `--explore`, its probes, within `--explore-budget`). Before anything starts, every child's
arguments are checked by that agent's own parser and config, the state dir is locked (one `lmid up`
per state dir), and the listen endpoint must be free: `up` never attaches to a router that is
already running there unless asked to with `--connect ENDPOINT` (then it starts no router of its
own). Each child is started with `subprocess` in a session of its own, with its output in
`<state-dir>/logs/`, and dies with `up` however `up` dies (the kernel's parent-death signal, see
`agents.common.runtime`). Live progress shows events and policies per robot. Ctrl-C, SIGTERM or
`--duration-s` stop the agents first (so they write their checkpoints), then the router, waiting on
each and killing what does not stop; a summary follows. A child that fails is named with the last
line of its log. State (event logs, checkpoints) persists in `--state-dir` across runs, unless
`--fresh`.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.live import Live

from agents.common.parsing import Parser, seconds, seed_value
from agents.common.runtime import DEFAULT_ENDPOINT, Interrupted, StopFlag, ZenohSettings, open_bus
from agents.deployment.children import ChildFailed, Children, ProcessSpec, tcp_address
from agents.tools.watch import WatchModel, subscribe_all
from protocol.durable import DirectoryLock, Locked
from protocol.errors import InputError, LmidError
from protocol.plant_io import load_plant
from robot_sim.cd.generator import check_plant
from robot_sim.scenario import Scenario
from supervisor.explore import ExploreConfig


@dataclass(frozen=True)
class UpConfig:
    robots: int = 2
    sim: str = "markov"
    plant: str = "pioneer-2at"
    rate_hz: float = 100.0
    listen: str = DEFAULT_ENDPOINT
    state_dir: Path = Path("lmid-state")
    robots_per_process: int | None = None  # None: `default_grouping`
    duration_s: float | None = None
    seed: int = 0
    fresh: bool = False
    publish_interval_s: float = 0.005
    mode: str = "cumulative"
    scenario: Path | None = None
    speed: float = 20.0
    connect: str | None = None  # attach to this running router instead of starting one
    explore: ExploreConfig | None = None  # the supervisor's probes (`lmid supervisor --explore`), or none

    def __post_init__(self) -> None:
        if not 1 <= self.robots <= 1000:
            raise InputError(f"--robots must lie in [1, 1000], got {self.robots}")
        if self.robots_per_process is not None and self.robots_per_process < 1:
            raise InputError("--robots-per-process must be at least 1")
        if self.duration_s is not None and self.duration_s <= 0:
            raise InputError("--duration-s must be positive")
        for endpoint in (self.listen, self.connect):
            if endpoint is not None:
                tcp_address(endpoint)

    @property
    def endpoint(self) -> str:
        """The router every agent connects to."""
        return self.connect or self.listen


UP_ROWS = 20  # robots the live table shows at most (those with faults first); `lmid watch` shows them all
PROCESSES_PER_KIND = 4  # robot and event-generator processes each, by default, however many robots
LEAST_PER_PROCESS = 8


def default_grouping(robots: int) -> int:
    """How many robot (and event-generator) processes host `robots` when `--robots-per-process` is not
    given: at most PROCESSES_PER_KIND, each with at least LEAST_PER_PROCESS robots (one for fewer), the
    robots split evenly between them. A process batches its robots' messages (one per tick for all of
    them) and costs a Python interpreter, a zenoh session and its threads whatever it hosts: 1000
    robots in 125 processes of 8 were 253 processes on two cores, most of the CPU their fixed costs; in
    4 processes of 250 each one sends 2500 events a second in 100 messages."""
    return max(1, min(PROCESSES_PER_KIND, robots // LEAST_PER_PROCESS))


def groups_of(ids: list[str], per_process: int | None) -> list[list[str]]:
    """The robots of each process: `per_process` at a time, or (None) `default_grouping` processes of
    sizes that differ by one at most."""
    if per_process is not None:
        return [ids[k : k + per_process] for k in range(0, len(ids), per_process)]
    count = default_grouping(len(ids))
    size, extra = divmod(len(ids), count)
    bounds = [k * size + min(k, extra) for k in range(count + 1)]
    return [ids[bounds[k] : bounds[k + 1]] for k in range(count)]


def robot_ids(n: int) -> list[str]:
    return [f"r{k}" for k in range(1, n + 1)]


def plan_processes(config: UpConfig) -> list[ProcessSpec]:
    """Every child of `lmid up`, router first (none when attaching to a running one)."""
    lmid = (sys.executable, "-m", "agents.cli")
    connect = ("--connect", config.endpoint)
    plant = ("--plant", config.plant)
    ids = robot_ids(config.robots)
    groups = groups_of(ids, config.robots_per_process)
    specs = [] if config.connect else [ProcessSpec("router", (*lmid, "router", "--listen", config.listen))]
    # on its own router every robot is ours: '*' is one subscription per kind (a feed each, no Python on zenoh's
    # threads per head) and one liveliness get to admit them all; attached to a router of others, the list.
    # The estimator starts first and is ready before any robot runs (`start_all`'s `ready_first`): it admits
    # each robot at its first events, so catching up is a few seconds of log, not the whole start-up's
    selection = ",".join(ids) if config.connect else "*"
    estimator = (
        "estimator", "--robots", selection, *plant, "--state-dir", str(config.state_dir),
        "--publish-interval-s", str(config.publish_interval_s), "--mode", config.mode,
    )  # fmt: skip
    specs.append(ProcessSpec("estimator", (*lmid, *estimator, *connect)))
    explore = ("--explore", "--explore-budget", str(config.explore.budget)) if config.explore else ()
    supervisor = ("supervisor", "--robots", selection, *plant, *explore)
    specs.append(ProcessSpec("supervisor", (*lmid, *supervisor, *connect)))
    specs.append(ProcessSpec("pool", (*lmid, "pool", "--robots", selection, *plant, *connect)))
    for k, group in enumerate(groups, start=1):
        robots = ",".join(group)
        eventgen = ("eventgen", "--id", robots, *plant, "--sim", config.sim, "--seed", str(config.seed + k))
        specs.append(
            ProcessSpec(f"eventgen-{k}", (*lmid, *eventgen, "--log-dir", str(config.state_dir / "events"), *connect))
        )
        robot = (
            "robot", "--id", robots, "--sim", config.sim, *plant, "--rate-hz", str(config.rate_hz),
            "--speed", str(config.speed), "--seed", str(config.seed + k),
            "--state-dir", str(config.state_dir / "robots"),
            *(("--scenario", str(config.scenario)) if config.scenario else ()),
        )  # fmt: skip
        specs.append(ProcessSpec(f"robot-{k}", (*lmid, *robot, *connect)))
    return specs


def check_plan(specs: list[ProcessSpec]) -> None:
    """Parse every child's arguments with its own agent's parser and config, before anything starts."""
    from agents.cli import AGENTS

    for spec in specs:
        module = importlib.import_module(AGENTS[spec.agent][0])
        if hasattr(module, "config_from"):
            try:
                module.config_from(module.build_parser().parse_args(list(spec.argv[4:])))
            except SystemExit:
                raise InputError(f"{spec.name}: its arguments do not parse: {' '.join(spec.argv[3:])}") from None
            except LmidError as exc:
                raise InputError(f"{spec.name}: {exc}") from None


def check_free(endpoint: str) -> None:
    """Refuse an endpoint something already listens on (another router, or any server)."""
    if _answers(endpoint, "--listen", 0.5):
        raise InputError(
            f"something already listens on {endpoint} (another lmid up or router?): "
            f"pick a free --listen, or attach to that router with --connect {endpoint}"
        )


def _answers(endpoint: str, flag: str, timeout_s: float) -> bool:
    """Whether something accepts a TCP connection at `endpoint`; an address that is no address here
    (a host that does not resolve, 256.0.0.1) is the user's mistake, said naming `flag`."""
    host, port = tcp_address(endpoint)
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
            probe.settimeout(timeout_s)
            return probe.connect_ex((host, port)) == 0
    except (socket.gaierror, UnicodeError, OverflowError) as exc:
        raise InputError(f"{flag} {endpoint}: {host!r} is not an address here ({exc})") from None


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
    parser.add_argument("--duration-s", "--duration", type=seconds, help="stop after this many seconds")
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    parser.add_argument(
        "--connect", metavar="ENDPOINT", help="start no router: attach every agent to the one running there"
    )
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=Path("lmid-state"),
        help="event logs, checkpoints and agent logs (default ./lmid-state)",
    )
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="empty --state-dir first (only a state dir of lmid up, with nothing running on it)",
    )
    parser.add_argument(
        "--robots-per-process",
        type=int,
        help=f"robots hosted by each robot and event-generator process (default: the robots split evenly over at "
        f"most {PROCESSES_PER_KIND} processes of each kind, at least {LEAST_PER_PROCESS} robots each)",
    )
    parser.add_argument("--publish-interval-s", type=float, default=0.005, help="estimator publish interval")
    parser.add_argument("--seed", type=seed_value, default=0)
    parser.add_argument(
        "--explore",
        action="store_true",
        help="the supervisor now and then re-enables a disabled event, so that a state the policy froze is "
        "seen again (off by default; `lmid supervisor --explore`)",
    )
    parser.add_argument(
        "--explore-budget",
        type=float,
        default=ExploreConfig.budget,
        help="with --explore: the largest share of events spent with a disabled event enabled again",
    )
    return parser


def config_from(args: argparse.Namespace) -> UpConfig:
    return UpConfig(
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
        args.connect,
        ExploreConfig(budget=args.explore_budget) if args.explore else None,
    )


def check_listening(endpoint: str) -> None:
    """`--connect`: something must listen there (whether it is a zenoh router shows when agents connect)."""
    if not _answers(endpoint, "--connect", 2.0):
        raise InputError(f"no zenoh router answered at {endpoint}: start one there, or drop --connect")


def lock_state_dir(config: UpConfig) -> DirectoryLock:
    """One `lmid up` per state dir; `--fresh` empties it only once the lock is ours (`empty`)."""
    state = config.state_dir
    if config.fresh and state.is_dir():
        foreign_entries(state)  # before up.lock is made in a directory that is not lmid's
    try:
        state.mkdir(parents=True, exist_ok=True)
        lock = DirectoryLock(state / "up.lock", f"state dir {state}")
    except Locked as exc:
        raise InputError(f"{exc}: another lmid up runs on it") from None
    except OSError as exc:
        raise InputError(f"cannot use state dir {state}: {exc.strerror or exc}") from None
    if config.fresh:
        try:
            empty(state)
        except InputError:
            lock.close()
            raise
    try:
        (state / "logs").mkdir(parents=True, exist_ok=True)
        probe = state / "logs" / ".writable"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        lock.close()
        raise InputError(f"cannot write in state dir {state}: {exc.strerror or exc}") from None
    return lock


MADE_BY_UP = ("up.lock", "logs", "events", "robots")  # and the estimator's files, named estimator*


def foreign_entries(state_dir: Path) -> None:
    """Refuse `--fresh` on a directory holding anything `lmid up` does not make there: it may be a
    user's folder, given by mistake (or one a plain `lmid up` was once run on)."""
    foreign = sorted(
        e.name for e in state_dir.iterdir() if e.name not in MADE_BY_UP and not e.name.startswith("estimator")
    )
    if foreign:
        listed = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise InputError(
            f"--fresh empties only what lmid up made, and {state_dir} also holds {listed}: empty it yourself"
        )


def empty(state_dir: Path) -> None:
    """`--fresh`: delete what an earlier `lmid up` left in `state_dir`, once every lock in it is ours: an
    event generator or an estimator still running on it keeps its files open, and deleting them would
    lose what it writes from then on. Everything is checked before anything is deleted; a link is
    removed, never followed (nor is a lock behind one taken: its target is not lmid's)."""
    foreign_entries(state_dir)
    entries = [e for e in state_dir.iterdir() if e.name != "up.lock"]
    held = []
    try:
        for path in sorted(state_dir.rglob("*.lock")):
            if path.is_symlink() or path == state_dir / "up.lock":
                continue
            try:
                held.append(DirectoryLock(path, str(path)))
            except Locked as exc:
                raise InputError(f"--fresh: {exc}; stop it first") from None
        for entry in entries:  # a link goes, not what it points to
            shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    except OSError as exc:
        raise InputError(f"--fresh cannot empty {state_dir}: {exc.strerror or exc}") from None
    finally:
        for lock in held:
            lock.close()


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    plant = load_plant(config.plant)
    if config.sim == "physics":
        check_plant(plant)
    if config.scenario is not None:
        Scenario.load(plant, config.scenario)
    specs = plan_processes(config)
    check_plan(specs)
    if config.connect:
        check_listening(config.connect)
    else:
        check_free(config.listen)
    lock = lock_state_dir(config)
    try:
        return _run(config, specs)
    finally:
        lock.close()


def _run(config: UpConfig, specs: list[ProcessSpec]) -> int:
    console = Console()
    stop = StopFlag().install()
    children = Children(config.state_dir / "logs")
    started = time.monotonic()
    model = WatchModel()
    failures: list[str] = []
    interrupted = False
    try:
        children.start_all(specs, tcp_address(config.listen), stop, ready_first=("estimator",))
        console.print(f"lmid up: {config.robots} robot(s), router on {config.endpoint}, state in {config.state_dir}")
        with open_bus(ZenohSettings((config.endpoint,)), stop) as bus:
            subscribe_all(bus, None)
            with Live(model.overview(most=UP_ROWS), console=console, refresh_per_second=2, transient=False) as live:
                while not stop.is_set() and not (config.duration_s and time.monotonic() - started >= config.duration_s):
                    sample = bus.poll(0.25)
                    while sample is not None:
                        model.take(sample)
                        sample = bus.poll(0)
                    live.update(model.overview(most=UP_ROWS))
                    failures = children.failed()
                    if failures:
                        break
    except Interrupted:
        interrupted = True
    except ChildFailed as exc:
        failures = [str(exc)]
    finally:
        problems = children.stop()
    _summary(console, model, time.monotonic() - started, failures + problems, config, interrupted)
    if failures and all(": lmid " in f and " error: " in f for f in failures):
        print(f"lmid up: error: {failures[0]}", file=sys.stderr)
        return 2
    return 1 if failures or problems else 0


def _summary(
    console: Console, model: WatchModel, elapsed: float, problems: list[str], config: UpConfig, interrupted: bool
) -> None:
    console.line()
    total = sum(int(getattr(v.get("estimate/mu"), "n_events", 0)) for v in model.latest.values())
    how = "interrupted while starting" if interrupted else "stopped"
    console.print(
        f"lmid up: {how} after {elapsed:.1f} s; {total} events counted over "
        f"{len(model.latest)} robot(s); logs in {config.state_dir / 'logs'}"
    )
    for problem in problems:
        console.print(f"lmid up: problem: {problem}", style="red")
