"""No process a test starts outlives the test process, even when that is killed with SIGKILL.

A pytest run of a small test file starts a router and an event generator through `Agents`, the
integration tests' helper, and `lmid up` with `child_env()`, whose own children are grandchildren of
the test; once they run, the pytest process is killed with SIGKILL. Every process below it must then
die (`tests/integration/processes.py` says how).

Under xdist (`-n 2`, as CI runs) the test process is a worker. A worker whose controller dies (a CI
timeout) ends by itself: execnet, on losing the controller, sends the worker SIGINT after 5 s, so that
the tests' teardowns run, and calls `os._exit` 10 s later; the worker's agents then follow it as here.
"""

import os
import signal
import subprocess
from pathlib import Path

import pytest

from tests.integration.processes import LMID, child_env, wait_until

ROOT = Path(__file__).resolve().parents[2]

INNER = """
import os, subprocess, threading
from pathlib import Path

from agents.common.runtime import follow_parent
from tests.integration.processes import LMID, Agents, child_env, free_endpoint, wait_until
from tests.integration.test_processes import children_of


def test_agents_run_until_killed(tmp_path):
    follow_parent()  # this run, too, dies with the test that started it (it was given child_env())
    agents, endpoint = Agents(tmp_path), free_endpoint()
    agents.start("router", "router", "--listen", endpoint)
    agents.start("eventgen", "eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), "--connect", endpoint)
    up = subprocess.Popen([*LMID, "up", "--robots", "1", "--listen", free_endpoint(), "--state-dir",
                           str(tmp_path / "up")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env())
    wait_until(lambda: "ready" in agents.log("eventgen"), 120, "the event generator")
    wait_until(lambda: len(children_of(up.pid)) >= 5, 120, "every child of lmid up")
    Path(os.environ["LEAK_READY"]).write_text("up")
    threading.Event().wait()  # until this run is killed
"""


def descendants(pid: int) -> set[int]:
    """Every living process below `pid`, from each process's parent in /proc."""
    parents: dict[int, int] = {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(entry)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def command_of(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120]
    except OSError:
        return "(gone)"


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.timeout(400)
def test_a_pytest_run_killed_with_sigkill_leaves_no_process_behind(tmp_path):
    (tmp_path / "test_inner.py").write_text(INNER)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # this folder's own, empty: not the project's addopts
    ready = tmp_path / "ready"
    argv = [*LMID[:1], "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider"]
    env = child_env(PYTHONPATH=str(ROOT), LEAK_READY=str(ready))
    run = subprocess.Popen([*argv, str(tmp_path / "test_inner.py")], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        wait_until(lambda: ready.exists() or run.poll() is not None, 240, "the inner run's agents")
        if not ready.exists():
            pytest.fail(f"the inner run ended before its agents were up:\n{run.communicate()[0][-3000:]}")
        started = descendants(run.pid)
        assert len(started) >= 2 + 1 + 5, started  # the router and the event generator, up and its children
    finally:
        run.send_signal(signal.SIGKILL)  # as a CI timeout does; nothing if the run ended
        run.wait(30)
    wait_until(
        lambda: not any(alive(pid) for pid in started),
        60,
        "every process of the killed run to die",
        explain=lambda: "; ".join(f"{pid} {command_of(pid)}" for pid in started if alive(pid)),
    )
