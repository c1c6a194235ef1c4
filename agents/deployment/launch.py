"""`lmid launch FLEET --host NAME [--deploy-dir DIR]`: start one host's processes of a fleet, and stop them.

It runs what `lmid deploy render` configured for that host: its router first (and waits until it
listens), then the event generators, robots, estimator shards, pools and supervisors placed there,
each with its own zenoh config (`DIR/<process>.json5`) and the arguments `agents.deployment.deploy` gives it.
Like `lmid up`, every child is checked by its own parser before anything starts, logs into
`<state_dir>/logs/<process>.log`, dies with `launch` however it dies, and is stopped in order on
Ctrl-C, SIGTERM or `--duration-s`: agents first, so they write their checkpoints, then the router.
A child that fails stops the host, named with the last line of its log. One `launch` per state dir.

`launch` itself opens no zenoh session: it holds no identity of the fleet.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from agents.common.parsing import Parser, seconds
from agents.common.runtime import Interrupted, StopFlag
from agents.deployment.children import ChildFailed, Children, ProcessSpec
from agents.deployment.deploy import check_plants, process_argv
from agents.deployment.up import check_plan
from protocol.durable import DirectoryLock, Locked
from protocol.errors import InputError
from protocol.fleet import Fleet, load_fleet, tls_address

DEFAULT_DEPLOY_DIR = Path("lmid-deploy")


def plan(fleet: Fleet, host: str, deploy_dir: Path) -> list[ProcessSpec]:
    """The host's processes as children: the router first (named "router", so it is stopped last)."""
    lmid = (sys.executable, "-m", "agents.cli")
    specs = []
    for process in fleet.on_host(host):
        if process.role == "observer":
            continue
        config = deploy_dir / f"{process.name}.json5"
        if not config.is_file():
            raise InputError(f"no config for {process.name} at {config}: run `lmid deploy render` for this fleet")
        name = "router" if process.role == "router" else process.name
        specs.append(ProcessSpec(name, (*lmid, *process_argv(fleet, process, config.resolve()))))
    return specs


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid launch", description=__doc__.split("\n\n")[0])
    parser.add_argument("fleet", type=Path, help="the fleet file")
    parser.add_argument("--host", required=True, help="which host of the fleet this machine is")
    parser.add_argument(
        "--deploy-dir",
        type=Path,
        default=DEFAULT_DEPLOY_DIR,
        help=f"the configs of `lmid deploy render` (default ./{DEFAULT_DEPLOY_DIR})",
    )
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.duration_s is not None and args.duration_s <= 0:
        raise InputError("--duration-s must be positive")
    fleet = load_fleet(args.fleet)
    check_plants(fleet)
    specs = plan(fleet, args.host, args.deploy_dir)
    check_plan(specs)
    state = fleet.host(args.host).state_dir
    try:
        (state / "logs").mkdir(parents=True, exist_ok=True)
        lock = DirectoryLock(state / "launch.lock", f"state dir {state}")
    except Locked as exc:
        raise InputError(f"{exc}: another lmid launch runs on it") from None
    except OSError as exc:
        raise InputError(f"cannot use state dir {state}: {exc.strerror or exc}") from None
    try:
        return _run(fleet, args.host, specs, state, args.duration_s)
    finally:
        lock.close()


def _run(fleet: Fleet, host: str, specs: list[ProcessSpec], state: Path, duration_s: float | None) -> int:
    stop = StopFlag().install()
    children = Children(state / "logs")
    started = time.monotonic()
    failures: list[str] = []
    interrupted = False
    try:
        children.start_all(specs, tls_address(fleet.host(host).endpoint), stop)
        print(f"lmid launch: host {host} of fleet {fleet.name}: {len(specs)} process(es), logs in {state / 'logs'}",
              flush=True)  # fmt: skip
        while not stop.is_set() and not (duration_s and time.monotonic() - started >= duration_s):
            failures = children.failed()
            if failures:
                break
            stop.wait(0.25)
    except Interrupted:
        interrupted = True
    except ChildFailed as exc:
        failures = [str(exc)]
    finally:
        problems = children.stop()
    how = "interrupted while starting" if interrupted else "stopped"
    print(f"lmid launch: host {host} {how} after {time.monotonic() - started:.1f} s", flush=True)
    for problem in failures + problems:
        print(f"lmid launch: problem: {problem}", file=sys.stderr, flush=True)
    return 1 if failures or problems else 0
