"""Every user-facing error through the real CLI: one line on stderr, exit code 2, in bounded time.

Each command must end within HANG_S, a bound generous on purpose (the suite must pass on a loaded
machine, where starting Python and numpy alone can take tens of seconds): it catches a hang, as a
connect that never gave up once did for ten minutes, not a slow machine.

And processes that are always interruptible: SIGINT and SIGTERM stop a process while it connects,
`--timeout-s` and `--duration-s` hold, and children die with `lmid up` even when it is SIGKILLed.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from tests.integration.processes import LMID, Agents, child_env, free_endpoint, wait_until
from tests.integration.test_processes import children_of


@pytest.fixture(scope="module")
def silent_server():
    """A TCP server that accepts and never speaks: not a zenoh router."""
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(64)
    held: list = []

    def accept():
        while True:
            try:
                held.append(server.accept())
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    yield Silent(f"tcp/127.0.0.1:{server.getsockname()[1]}", held)
    server.close()


class Silent(str):
    """The server's endpoint, which also knows how many connections it accepted."""

    def __new__(cls, endpoint: str, held: list) -> Silent:
        made = super().__new__(cls, endpoint)
        made.held = held
        return made


HANG_S = 90.0


def run(*args: str, timeout_s: float = 2 * HANG_S, cwd: Path | None = None) -> tuple[int, str, float]:
    started = time.monotonic()
    done = subprocess.run((*LMID, *args), capture_output=True, text=True, timeout=timeout_s, cwd=cwd, env=child_env())
    return done.returncode, done.stderr, time.monotonic() - started


def one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


def bad_plant(tmp_path: Path) -> str:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\n  theta: 0.1\n")
    return str(path)


CASES = {
    "watch, no router": (
        ["watch", "--once", "--connect", "{dead}", "--timeout-s", "2"],
        "no zenoh router answered",
    ),
    "watch, not a router": (["watch", "--once", "--connect", "{silent}", "--timeout-s", "2"], "no zenoh router"),
    "estimator, no router": (
        ["estimator", "--robots", "r1", "--state-dir", "{tmp}/e", "--connect", "{dead}", "--connect-timeout-s", "1"],
        "no zenoh router answered",
    ),
    "up, unknown sim": (["up", "--sim", "gazebo", "--state-dir", "{tmp}/u"], "not a robot simulation"),
    "up, unknown mode": (["up", "--mode", "fast", "--state-dir", "{tmp}/u"], "not an estimator mode"),
    "up, port taken": (["up", "--listen", "{silent}", "--state-dir", "{tmp}/u"], "already listens"),
    "up, state dir a file": (["up", "--listen", "{free}", "--state-dir", "{tmp}/a-file"], "state dir"),
    "up, bad plant": (["up", "--plant", "{badplant}", "--state-dir", "{tmp}/u"], "bad.yaml:2:8"),
    "up, dead router to attach to": (
        ["up", "--connect", "{dead}", "--state-dir", "{tmp}/u", "--duration-s", "5"],
        "no zenoh router answered",
    ),
    "robot, bad rate": (["robot", "--id", "r1", "--rate-hz", "-1"], "--rate-hz"),
    "estimator, bad id": (["estimator", "--robots", "a/b"], "invalid robot id"),
    "eventgen, no id": (["eventgen", "--id", ","], "names no robot"),
    "any agent, missing config": (["supervisor", "--config", "{tmp}/nothing.json5"], "no zenoh config file"),
    "solve, bad yaml": (["solve", "{badplant}"], "bad.yaml:2:8: not valid YAML"),
    "plot world, no folder": (["plot", "world", "/nonexistent/x.png"], "cannot write"),
    "plot convergence, not a log": (["plot", "convergence", "x.png", "--log", "README.md"], "holds no events"),
    "agent, endpoint unparseable": (
        ["estimator", "--connect", "garbage", "--state-dir", "{tmp}/e", "--duration-s", "3"],
        "not a zenoh endpoint",
    ),
    "router, endpoint unparseable": (["router", "--listen", "bogus", "--duration-s", "1"], "not a zenoh endpoint"),
    "router, port taken": (["router", "--listen", "{silent}", "--duration-s", "1"], "cannot listen on"),
    "watch, timeout not a number": (["watch", "--once", "--timeout-s", "nan"], "--timeout-s must lie"),
    "watch, timeout zero": (["watch", "--once", "--timeout-s", "0"], "--timeout-s must lie"),
    "watch, an empty robot id": (["watch", "--robot", "", "--connect", "{dead}"], "invalid robot id ''"),
    "identify, more events than fit": (
        ["identify", "pioneer-2at", "--events", "10000000000000"],
        "a number in 1..10000000",
    ),
    "identify, negative seed": (["identify", "pioneer-2at", "--events", "10", "--seed", "-1"], "a seed >= 0"),
    "eventgen, negative seed": (["eventgen", "--id", "r1", "--sim", "physics", "--seed", "-1"], "a seed >= 0"),
    "plot world, negative seed": (["plot", "world", "--seed", "-1", "{tmp}/w.png"], "a seed >= 0"),
    "plot world, unknown format": (["plot", "world", "--duration-s", "10", "{tmp}/w.txt"], "plot writes .avif"),
    "plot world, a folder": (["plot", "world", "{tmp}"], "it is a folder"),
    "plot world, shorter than a step": (["plot", "world", "--duration-s", "1e-12", "{tmp}/w.png"], "a step of the"),
    "router, negative duration": (["router", "--duration-s", "-1"], "positive, finite number of seconds"),
    "up, duration not a number": (["up", "--duration-s", "nan", "--state-dir", "{tmp}/u"], "finite number of"),
    "estimator, checkpoint interval nan": (
        ["estimator", "--checkpoint-interval-s", "nan", "--state-dir", "{tmp}/e", "--duration-s", "1"],
        "--checkpoint-interval-s > 0",
    ),
    "deploy certs, out a file": (
        ["deploy", "certs", "deploy/fleet.example.yaml", "--out", "{tmp}/a-file"],
        "is a file, not a folder",
    ),
    "deploy certs, out unmakeable": (
        ["deploy", "certs", "deploy/fleet.example.yaml", "--out", "{tmp}/a-file/certs"],
        "cannot write in",
    ),
    "deploy certs, damaged CA": (
        ["deploy", "certs", "deploy/fleet.example.yaml", "--out", "{damaged}"],
        "are not a PEM key and certificate",
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_users_mistake_is_one_line_and_exit_code_2(name, tmp_path, silent_server):
    argv, message = CASES[name]
    (tmp_path / "a-file").write_text("not a folder")
    (tmp_path / "damaged").mkdir()
    for name in ("ca.key", "ca.pem"):  # a CA damaged on disk: refused, and never overwritten
        (tmp_path / "damaged" / name).write_text("corrupt\n")
    fields = {
        "dead": free_endpoint(),
        "silent": silent_server,
        "free": free_endpoint(),
        "tmp": str(tmp_path),
        "badplant": bad_plant(tmp_path),
        "damaged": str(tmp_path / "damaged"),
    }
    code, stderr, took = run(*(a.format(**fields) for a in argv), cwd=Path(__file__).resolve().parents[2])
    line = one_line(stderr)
    assert code == 2 and message in line, (code, line)
    assert took < HANG_S, f"took {took:.1f} s"
    assert not (tmp_path / "u" / "logs").exists() or not list((tmp_path / "u" / "logs").iterdir())  # nothing started


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_a_process_that_is_still_connecting(sig, silent_server):
    argv = (*LMID, "watch", "--connect", silent_server, "--connect-timeout-s", "300")
    accepted = len(silent_server.held)
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    wait_until(lambda: len(silent_server.held) > accepted, 60, "the process to be connecting")
    process.send_signal(sig)
    _, stderr = process.communicate(timeout=HANG_S)  # its connect timeout is 300 s: the signal ended it
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr


SIGINT_AT_IMPORT = """
import os, runpy, signal, sys

MODULE = sys.argv[1]

class SignalAt:  # a finder that sends SIGINT the moment MODULE is first imported, then steps aside
    def find_spec(self, name, path, target=None):
        if name == MODULE:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)

sys.meta_path.insert(0, SignalAt())
sys.argv = ["lmid", *sys.argv[2:]]
runpy.run_module("agents.cli", run_name="__main__")
"""


@pytest.mark.parametrize("module", ["rich", "numpy", "agents.offline.reports", "zenoh"])
def test_a_sigint_while_the_command_still_imports_is_exit_130_and_no_traceback(module, tmp_path):
    """Python and numpy take seconds to import on a busy machine: Ctrl-C then must not print a trace.
    The signal comes exactly when `module` is first imported, for a command and for an agent."""
    command = ["estimator", "--robots", "r1", "--connect", free_endpoint()] if module == "zenoh" else ["plants"]
    argv = (LMID[0], "-c", SIGINT_AT_IMPORT, module, *command)
    done = subprocess.run(argv, capture_output=True, text=True, timeout=HANG_S, cwd=tmp_path, env=child_env())
    assert done.returncode == 130 and "Traceback" not in done.stderr, done.stderr


def test_duration_holds_even_while_waiting_for_a_router(silent_server, tmp_path):
    argv = ["estimator", "--robots", "r1", "--state-dir", str(tmp_path), "--connect", silent_server]
    code, stderr, took = run(*argv, "--connect-timeout-s", "300", "--duration-s", "2")
    assert code == 2 and took < HANG_S and "within 2 s" in one_line(stderr)  # not the 300 s connect timeout


def test_a_second_copy_of_each_process_refuses_to_start(tmp_path):
    """A second generator of a robot, a second estimator on a state dir, a second `lmid up` on a state
    dir: each refuses in one line with exit code 2, and the first runs on."""
    endpoint = free_endpoint()
    connect = ("--connect", endpoint)
    agents = Agents(tmp_path)
    try:
        agents.start("router", "router", "--listen", endpoint)
        agents.start("eventgen", "eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), *connect)
        agents.start("estimator", "estimator", "--robots", "r1", "--state-dir", str(tmp_path / "state"), *connect)
        wait_until(lambda: "ready" in agents.log("eventgen") and "ready" in agents.log("estimator"), 60, "both ready")
        same_log = ("eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), *connect)
        code, stderr, _ = run(*same_log)
        assert code == 2 and "in use by pid" in one_line(stderr)
        other_log = ("eventgen", "--id", "r1", "--log-dir", str(tmp_path / "elsewhere"), *connect)
        code, stderr, _ = run(*other_log)  # no shared file: the network says one is running
        assert code == 2 and "already running" in one_line(stderr)
        code, stderr, _ = run("estimator", "--robots", "r1", "--state-dir", str(tmp_path / "state"), *connect)
        assert code == 2 and "only one estimator" in one_line(stderr)
        assert agents.processes["eventgen"].poll() is None and agents.processes["estimator"].poll() is None
    finally:
        agents.stop_all()
    up_dir = tmp_path / "up"
    first = subprocess.Popen((*LMID, "up", "--listen", free_endpoint(), "--state-dir", str(up_dir)), text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=child_env())  # fmt: skip
    said: list[str] = []  # its output, read all along so that it never blocks on a full pipe
    threading.Thread(target=lambda: said.extend(first.stdout), daemon=True).start()
    try:  # it says "router on" once every process is started (before, a log could still be on its way)
        wait_until(lambda: any("router on" in line for line in said), 90, "the first up to start everything")
        before = sorted(p.name for p in (up_dir / "logs").iterdir())
        code, stderr, _ = run("up", "--listen", free_endpoint(), "--state-dir", str(up_dir))
        assert code == 2 and "another lmid up" in one_line(stderr)
        assert sorted(p.name for p in (up_dir / "logs").iterdir()) == before  # it started nothing
    finally:
        first.terminate()
        first.wait(60)


def test_children_die_with_up_even_when_up_is_killed(tmp_path):
    endpoint = free_endpoint()
    up = subprocess.Popen((*LMID, "up", "--listen", endpoint, "--state-dir", str(tmp_path)),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env())  # fmt: skip
    wait_until(lambda: len(children_of(up.pid)) >= 5, 60, "every child of up to run")
    os.kill(up.pid, signal.SIGKILL)
    up.wait(10)
    wait_until(lambda: children_of(up.pid) == [], 30, "every child to stop after up was killed")
