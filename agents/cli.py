"""`lmid`, the one command line: every subcommand, its arguments, and how errors reach the user.

A user's mistake (a missing file, a bad plant, a bad number) is one line on stderr and exit
code 2, never a traceback. An agent (`lmid robot`, `lmid estimator`, ...) imports its own module
and nothing else: every process of a fleet starts through here, and the offline commands
(`agents.offline.commands`: solve, identify, plant, plants) import rich, scipy and the estimator's
reports, which cost an agent that needs none of them most of a second of CPU at every start.
"""

from __future__ import annotations

import signal
import sys


def _interrupted_while_starting(signum: int, frame: object) -> None:
    raise SystemExit(130)  # silently: the modules below take seconds to import on a busy machine


# Until a command is ready to handle Ctrl-C itself (an agent's StopFlag, main's KeyboardInterrupt), a
# SIGINT exits with code 130 and no traceback.
signal.signal(signal.SIGINT, _interrupted_while_starting)

import importlib
import warnings
from collections.abc import Sequence
from typing import Any

from agents.common.parsing import EXIT_USAGE
from protocol.errors import LmidError

AGENTS = {
    "up": ("agents.deployment.up", "the main job: an embedded router and every agent for N robots"),
    "router": ("agents.processes.router", "a zenoh router (router-mode session)"),
    "robot": ("agents.processes.robot", "simulated robot(s) that enforce the current policy"),
    "eventgen": ("agents.processes.eventgen", "the continuous-to-discrete event generator and durable event log"),
    "estimator": ("agents.processes.estimator", "identify Π̃ and μ per robot and publish the estimates"),
    "supervisor": ("agents.processes.supervisor", "synthesise and publish the optimal policy per robot"),
    "deploy": ("agents.deployment.deploy", "a fleet's certificates, zenoh configs, systemd units; check explains it"),
    "launch": ("agents.deployment.launch", "start one host's processes of a fleet until stopped"),
    "pool": ("agents.processes.pool", "the fleet estimate per plant, summed from the shards' per-robot counts"),
    "watch": ("agents.tools.watch", "live terminal view of estimates and policies"),
    "topics": ("agents.tools.topics", "the lmid keys live on the bus: publisher, rate, last seen"),
    "echo": ("agents.tools.echo", "every message on an lmid key expression, decoded, as JSON lines"),
    "hz": ("agents.tools.hz", "the rate of the messages on an lmid key expression, with its gaps"),
    "plot": ("agents.offline.plot", "PNG pictures: a physics run's world and path, Π̃ convergence from an event log"),
    "record": ("agents.interop.record", "record every lmid key into one MCAP file (Foxglove and the mcap CLI read it)"),
    "replay": ("agents.interop.replay", "publish a recording again, standing in for its robots' event generators"),
    "foxglove": ("agents.interop.foxglove", "bridge the lmid keys to a Foxglove live server"),
}
EXIT_FAILURE = 1


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in AGENTS:
        return _run_agent(argv[0], argv[1:])
    from agents.offline.commands import build_parser  # the offline commands' modules, only when one is asked for

    args = build_parser(AGENTS).parse_args(argv)
    handler = args.handler
    signal.signal(signal.SIGINT, signal.default_int_handler)  # from here, KeyboardInterrupt below
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")  # on stderr, so never in the way of --json on stdout
            warnings.showwarning = _show_warning
            return handler(args)
    except LmidError as exc:
        print(f"lmid: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("lmid: interrupted", file=sys.stderr)
        return 130


def _run_agent(name: str, argv: list[str]) -> int:
    """Agents import zenoh, so they load only when asked for; their errors read like ours."""
    module = importlib.import_module(AGENTS[name][0])
    zenoh = importlib.import_module("zenoh")
    runtime = importlib.import_module("agents.common.runtime")
    runtime.follow_parent()
    try:
        return int(module.main(argv))
    except runtime.Interrupted:
        return 130
    except LmidError as exc:
        print(f"lmid {name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except zenoh.ZError as exc:
        print(f"lmid {name}: zenoh error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130


def _show_warning(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> None:
    print(f"lmid: warning: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
