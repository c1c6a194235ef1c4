"""`lmid identify --from` an event log: deterministic, gaps never counted as events, the live core's
numbers; and the one-line mistakes of record, replay, foxglove and identify --from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.cli import main
from estimator.service import EstimatorCore
from protocol import messages
from protocol.event_columns import EventDecoder
from protocol.keys import Robot
from robot_sim.eventlog import EventLog, frame
from tests.support.events import events_from


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def log_with_a_gap_and_a_policy(tmp_path, pioneer):
    """1200 events; seqs 401–420 declared lost; 421.. under policy 1, which disables q2:i; seqs 1101–1110 are
    missing with no gap declared (a log does not do that, a file cut by hand might)."""
    events = [{"v": messages.SCHEMA_VERSION, **e} for e in events_from(pioneer, "r1", np.random.default_rng(9), 1200)]
    for e in events[420:]:
        e["policy"] = 1
    log = EventLog(tmp_path / "r1.events", "r1")
    log.append(events[:400])
    log.declare_gap(401, 420, "corrupt", 0.0)
    log.record_policy(1, [["q2", "i"]], 0.0)
    log.append(events[420:1100])
    log.close()
    with open(tmp_path / "r1.events", "ab") as f:  # the rest after a hole: framed records written directly
        for e in events[1110:]:
            f.write(frame(e))
    return tmp_path / "r1.events", events


def test_identify_from_a_log_is_the_live_core_and_deterministic(capsys, pioneer, log_with_a_gap_and_a_policy):
    path, events = log_with_a_gap_and_a_policy
    code, out, _ = run(capsys, "identify", "pioneer-2at", "--from", path, "--json")
    again = run(capsys, "identify", "pioneer-2at", "--from", path, "--json")[1]
    report = json.loads(out)
    assert code == 0 and out == again
    kept = events[:400] + events[420:1100] + events[1110:]
    assert report["n_events"] == len(kept) == int(np.array(report["counts"]).sum())
    assert report["gaps"]["missing"] == 30 and {g[3] for g in report["gaps"]["declared"]} == {
        "corrupt",
        "not_in_source",
    }
    assert report["policies"] == [1]
    core = EstimatorCore(pioneer)  # the live estimator's core, fed the same by hand
    core.note_policy("r1", 1, [("q2", "i")])
    decoder = EventDecoder(pioneer)
    core.ingest("r1", decoder.decode([messages.encode_array("event", events[:400])], "r1").columns, True)
    core.declare_gap("r1", 401, 420, "corrupt")
    core.ingest("r1", decoder.decode([messages.encode_array("event", events[420:1100])], "r1").columns, True)
    core.declare_gap("r1", 1101, 1110, "x")
    core.ingest("r1", decoder.decode([messages.encode_array("event", events[1110:])], "r1").columns, True)
    live = core.messages(Robot("r1"), 1, 0.0)
    assert report["pi_tilde_hat"] == live["pi_tilde"]["pi_tilde"] and report["mu"] == live["mu"]["mu"]
    assert report["estimate"]["pi_tilde"]["groups"] == json.loads(json.dumps(live["pi_tilde"]["groups"]))


def test_identify_from_tables(capsys, log_with_a_gap_and_a_policy):
    code, out, _ = run(capsys, "identify", "pioneer-2at", "--from", log_with_a_gap_and_a_policy[0])
    assert code == 0 and "π̃ nominal" in out and "of r1 in" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["identify", "--from", "/nonexistent.mcap"], "no file"),
        (["identify", "--from", "README.md"], "not an lmid event log"),
        (["identify", "--events", "10"], "needs PLANT"),
        (["record", "run.txt"], "name it FILE.mcap"),
        (["record", "/nonexistent/run.mcap"], "no folder"),
        (["replay", "/nonexistent.mcap"], "cannot read"),
        (["replay", "README.md"], "not an MCAP recording"),
        (["replay", "x.mcap", "--kinds", "events,bogus"], "unknown ['bogus']"),
        (["replay", "x.mcap", "--speed", "0"], "--speed must be positive"),
        (["foxglove", "--port", "70000"], "--port must lie in"),
        (["plant", "draw", "pioneer-2at", "out.pdf"], "draw writes .svg or .png or .dot"),
    ],
)
def test_mistakes_are_one_line(capsys, argv, message):
    code, _, err = run(capsys, *argv)
    assert code == 2 and message in err and err.count("\n") == 1


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.startswith("lmid 0.")
