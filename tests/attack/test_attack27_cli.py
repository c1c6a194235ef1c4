"""attack27: `lmid echo` on documented keys it cannot print, and user mistakes that get a traceback.

Echo is driven through `agents.tools.echo.run` on the in-memory bus; the CLI mistakes run
`python -m agents.cli` as a user types it (each fails before any process is started).
"""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from agents.common.runtime import StopFlag
from agents.tools import echo
from protocol import keys, messages
from protocol.plant_io import plant_to_mapping
from tests.support.fakebus import FakeNetwork

LMID = (sys.executable, "-m", "agents.cli")


def echo_lines(key_expr, publish):
    network = FakeNetwork()
    robot, viewer = network.bus(), network.bus()
    out, err = io.StringIO(), io.StringIO()
    printer = echo.Printer(out, err, count=1)
    config = echo.EchoConfig(key_expr, count=1, timeout_s=0.05, history=True)
    publish(robot)
    code = echo.run(config, viewer, StopFlag(), printer)
    return code, out.getvalue(), err.getvalue()


def test_echo_prints_the_robots_outbox_key():
    """`lmid/<robot>/raw/outbox` is in the README's key table, and `lmid topics` lists it (kind
    '—'). `lmid echo lmid/r1/raw/outbox` prints one 'refused ... carries no message lmid records'
    line per message and exits 1 (seen against a running `lmid up`)."""
    status = {"robot": "r1", "epoch": 1, "executed": 10, "unacknowledged": 2, "dropped": 0, "t": 1.8e9}
    code, out, err = echo_lines(
        keys.raw_outbox("r1"),
        lambda bus: bus.publish(keys.raw_outbox("r1"), messages.encode("outbox", status), latest=True),
    )
    assert err == "" and code == 0, err
    assert '"unacknowledged": 2' in out


def test_echo_prints_the_plant_key(pioneer):
    """`lmid/<robot>/plant` (queryable, `{robot, plant}`) is in the key table; `lmid echo
    lmid/r1/plant --history` refuses it the same way."""
    payload = messages.encode("plant", {"robot": "r1", "plant": plant_to_mapping(pioneer)})
    code, out, err = echo_lines(
        keys.plant("r1"), lambda bus: bus.serve(keys.plant("r1"), lambda key, _: [(key, payload)])
    )
    assert err == "" and code == 0, err
    assert "pioneer-2at" in out


def test_echo_of_a_key_no_lmid_agent_publishes_is_a_one_line_mistake():
    """`lmid echo lmid/r1/event` (a typo for events) is taken and waits for ever, silently; with
    `--timeout-s` it exits 1 with nothing said. The key names no lmid kind (`keys.route` refuses it)."""
    with pytest.raises(Exception, match="event"):
        echo.EchoConfig("lmid/r1/event")


@pytest.mark.parametrize(
    "argv",
    [
        ("up", "--listen", "tcp/256.0.0.1:7447"),
        ("up", "--listen", "tcp/example.invalid:7447"),
        ("up", "--connect", "tcp/256.0.0.1:1"),
    ],
)
def test_an_unresolvable_endpoint_for_lmid_up_is_one_line_and_exit_2(tmp_path, argv):
    """`lmid up --listen tcp/256.0.0.1:7447` printed a 16-line traceback (socket.gaierror from
    `check_free`) and exited 1; `lmid router --listen` with the same endpoint says it in one line."""
    result = subprocess.run(
        (*LMID, *argv, "--state-dir", str(tmp_path / "state"), "--duration-s", "1"),
        capture_output=True, text=True, timeout=50,
    )  # fmt: skip
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
