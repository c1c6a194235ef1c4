"""Helpers for real multi-process tests: free loopback ports, agents as subprocesses, waiting on conditions.

No process a test starts outlives the test process, however that dies (a CI timeout's SIGKILL
included): start each with `child_env()`, which names this process in $LMID_PARENT_PID. Every `lmid`
command follows it (`agents.common.runtime.follow_parent`): the kernel sends the command SIGTERM
when its parent dies (PR_SET_PDEATHSIG), and `lmid up` and `lmid launch` pass their own pid on to
their children in the same way. The parent is the *thread* that started the child, so start
processes from the test's own thread, never from a thread that ends before the test does.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from agents.common.runtime import PARENT_ENV

LMID = (sys.executable, "-m", "agents.cli")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class TimedOut(AssertionError):
    """A wait passed its deadline. In a test it fails the test; in a benchmark it fails the row
    (`tests.benchmarks.harness.run_section`), never a figure made of what had arrived by then."""


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a process this test process starts: ours, with $LMID_PARENT_PID naming us."""
    return {**os.environ, PARENT_ENV: str(os.getpid()), **extra}


def wait_until(
    condition: Callable[[], object],
    timeout_s: float,
    what: str,
    poll_s: float = 0.05,
    explain: Callable[[], str] | None = None,
) -> object:
    """Poll `condition` until it is truthy; fail with `what` after `timeout_s`, and with what `explain`
    says of the last look (what was still missing)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    detail = f": {explain()}" if explain is not None else ""
    raise TimedOut(f"timed out after {timeout_s} s waiting for {what}{detail}")


class Agents:
    """Started agent processes, each with its output in a log file; all stopped at the end."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        with open(self.log_dir / f"{name}.log", "ab") as log:
            process = subprocess.Popen(
                (*LMID, *args), stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=child_env()
            )
        self.processes[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def kill9(self, name: str) -> None:
        process = self.processes.pop(name)
        os.kill(process.pid, signal.SIGKILL)
        process.wait(10)

    def stop(self, name: str, timeout_s: float = 15.0) -> int:
        """SIGTERM and wait; a process that does not stop in time is killed and reported as -1."""
        process = self.processes.pop(name)
        process.terminate()
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(process.pid, signal.SIGUSR1)  # agents dump every thread's stack into their log
            time.sleep(1.0)  # not a synchronisation: only gives the dump time to be written before the kill
            process.kill()
            process.wait()
            return -1

    def stop_all(self) -> dict[str, int]:
        codes = {}
        for name in [n for n in self.processes if n != "router"] + [n for n in self.processes if n == "router"]:
            codes[name] = self.stop(name)
        return codes
