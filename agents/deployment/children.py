"""Child processes of `lmid up` (and of `lmid launch`): started, watched, and stopped in order.

Each child is started with `subprocess` in a session of its own, its output in a log file, and
$LMID_PARENT_PID set, so it dies with its parent however the parent dies (`agents.common.runtime`).
`stop` sends SIGTERM to the agents first, so they write their checkpoints, then to the routers,
and kills what has not stopped within `STOP_GRACE_S`. A child that fails is named with the last
line of its log, where its one-line error is.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from agents.common.runtime import PARENT_ENV, Interrupted, StopFlag
from protocol.errors import InputError, LmidError

STOP_GRACE_S = 10.0
AGENT_READY_S = 60.0  # an agent that must be up before the others (lmid up's estimator) has this long
ROUTER_READY_S = 60.0  # a bound to catch a router that never listens; a loaded machine can take 15 s to start one


class ChildFailed(LmidError):
    """A child process exited before `up` was done with it."""


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    argv: tuple[str, ...]

    @property
    def agent(self) -> str:
        """The `lmid` subcommand this process runs."""
        return self.argv[3]


def tcp_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of a `tcp/HOST:PORT` endpoint; `InputError` for anything else."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"endpoint {endpoint!r} is not tcp/HOST:PORT (lmid up runs on plain TCP)")
    return host.strip("[]"), int(port)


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

    def last_line(self, spec: ProcessSpec) -> str:
        try:
            lines = (self.log_dir / f"{spec.name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def failed(self) -> list[str]:
        return [
            f"{spec.name} exited with code {p.returncode}: {self.last_line(spec)}"
            for spec, p in self.running
            if p.poll() is not None
        ]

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

    def start_all(
        self, specs: list[ProcessSpec], router: tuple[str, int], stop: StopFlag, ready_first: tuple[str, ...] = ()
    ) -> None:
        """Start `specs` in order, waiting after the one named "router" until it listens on `router`, and
        after those named in `ready_first` until each says it is ready."""
        for spec in specs:
            self.start(spec)
            if spec.name == "router":
                self.wait_listening(spec, router, stop)
            elif spec.name in ready_first:
                self.wait_ready(spec, stop)

    def wait_ready(self, spec: ProcessSpec, stop: StopFlag) -> None:
        """Wait until the agent's log says `lmid <agent>: ready`; `ChildFailed` if it exits first or takes
        longer than AGENT_READY_S."""
        deadline = time.monotonic() + AGENT_READY_S
        process = next(p for s, p in self.running if s is spec)
        path = self.log_dir / f"{spec.name}.log"
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise ChildFailed(f"{spec.name} exited with code {process.returncode}: {self.last_line(spec)}")
            if stop.is_set():
                raise Interrupted(f"stopped while {spec.name} started")
            try:
                if f"lmid {spec.agent}: ready" in path.read_text(errors="replace"):
                    return
            except OSError:
                pass
            stop.wait(0.05)
        raise ChildFailed(f"{spec.name} did not say it was ready within {AGENT_READY_S:g} s: {self.last_line(spec)}")

    def wait_listening(self, spec: ProcessSpec, address: tuple[str, int], stop: StopFlag) -> None:
        """Wait until the router accepts connections on (host, port); `ChildFailed` if it exits first."""
        host, port = address
        endpoint = f"{host}:{port}"
        deadline = time.monotonic() + ROUTER_READY_S
        process = next(p for s, p in self.running if s is spec)
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise ChildFailed(f"the router exited with code {process.returncode}: {self.last_line(spec)}")
            if stop.is_set():
                raise Interrupted("stopped while the router started")
            with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
                probe.settimeout(0.2)
                if probe.connect_ex((host, port)) == 0:
                    return
            stop.wait(0.05)
        raise ChildFailed(f"the router did not listen on {endpoint} within {ROUTER_READY_S:g} s")
