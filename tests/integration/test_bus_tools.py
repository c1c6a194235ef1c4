"""`lmid topics`, `echo`, `hz` and `watch --robot` against a running `lmid up`, as a user types them."""

from __future__ import annotations

import json
import re
import subprocess

import pytest

from tests.integration.processes import LMID, free_endpoint


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    """`lmid up` with two robots; its endpoint once r1's estimates flow."""
    state = tmp_path_factory.mktemp("up")
    endpoint = free_endpoint()
    up = subprocess.Popen(
        (*LMID, "up", "--robots", "2", "--listen", endpoint, "--state-dir", str(state / "s")),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        first = tool("echo", "lmid/r1/estimate/mu", "--once", "--timeout-s", "120", "--connect", endpoint)
        assert first.returncode == 0, first.stderr
        yield endpoint
    finally:
        up.terminate()
        up.wait(60)


def tool(*argv: str, timeout_s: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run((*LMID, *argv), capture_output=True, text=True, timeout=timeout_s)


def test_topics_lists_the_live_keys_with_their_publishers(running):
    result = tool("topics", "--duration-s", "3", "--json", "--connect", running)
    assert result.returncode == 0, result.stderr
    rows = {row["key"]: row for row in map(json.loads, result.stdout.splitlines())}
    for robot in ("r1", "r2"):
        events, mu = rows[f"lmid/{robot}/events"], rows[f"lmid/{robot}/estimate/mu"]
        assert events["kind"] == "event" and events["publisher"] == "eventgen" and events["publisher_alive"]
        assert mu["publisher"] == "estimator" and mu["publisher_alive"] and mu["messages"] > 0
        assert rows[f"lmid/{robot}/raw"]["publisher"] == "robot"
        assert events["rate_hz"] and events["rate_hz"] > 1.0


def test_echo_decodes_events_and_raw_reports_to_json_lines(running):
    result = tool("echo", "lmid/r2/events", "--count", "5", "--connect", running)
    assert result.returncode == 0, result.stderr
    events = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(events) == 5 and all(e["kind"] == "event" and e["robot"] == "r2" for e in events)
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    raw = tool("echo", "lmid/*/raw", "--once", "--connect", running)
    (report,) = [json.loads(line) for line in raw.stdout.splitlines()]
    assert report["kind"] == "raw" and {"epoch", "rseq", "floor"} <= report.keys()


def test_echo_refuses_a_key_that_is_not_lmids_in_one_line(running):
    result = tool("echo", "robots/r1", "--once", "--connect", running)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "lmid/" in result.stderr


def test_hz_gives_the_rate_of_a_robots_events(running):
    result = tool("hz", "lmid/r1/events", "--duration-s", "3", "--json", "--connect", running)
    assert result.returncode == 0, result.stderr
    last = json.loads(result.stdout.splitlines()[-1])
    assert last["messages"] > 10 and last["rate_hz"] > 1.0
    assert last["min_s"] <= 1 / last["rate_hz"] <= last["max_s"]


def test_watch_of_an_unknown_robot_names_the_robots_there_are(running):
    result = tool("watch", "--robot", "nosuch", "--once", "--timeout-s", "30", "--connect", running)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert "no robot 'nosuch' on this network; robots: r1, r2" in result.stderr


def test_watch_once_says_how_old_its_snapshot_is(running):
    result = tool("watch", "--once", "--timeout-s", "60", "--connect", running)
    assert result.returncode == 0, result.stderr
    assert re.search(r"newest message \d+\.\d s ago", result.stdout), result.stdout[:500]


def test_a_replay_into_a_running_system_is_refused_unless_renamed(running, tmp_path):
    recording = tmp_path / "run.mcap"
    made = tool("record", str(recording), "--robots", "r1", "--duration-s", "3", "--connect", running)
    assert made.returncode == 0, made.stderr
    refused = tool("replay", str(recording), "--speed", "inf", "--connect", running)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stderr
    assert "r1 is live on this network" in refused.stderr and "--as PREFIX" in refused.stderr
    copy = subprocess.Popen(
        (*LMID, "replay", str(recording), "--as", "copy-", "--linger-s", "30", "--connect", running),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        heard = tool("echo", "lmid/copy-r1/events", "--count", "3", "--timeout-s", "60", "--connect", running)
        assert heard.returncode == 0, heard.stderr
        assert {json.loads(line)["robot"] for line in heard.stdout.splitlines()} == {"copy-r1"}
    finally:
        copy.terminate()
        copy.wait(30)
