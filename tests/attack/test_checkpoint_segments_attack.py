"""Attack on claim 5: restarts keep the drift segments (checkpoint format 3, now 4: the same state
and, repeated, the fields nothing else in it can vouch for)."""

import msgpack
import numpy as np
import pytest

from estimator import checkpoint
from estimator.service import EstimatorCore
from protocol.durable import seal
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from protocol.plant_io import load_plant, plant_fingerprint
from robot_sim import MarkovRobot
from tests.support.events import events_from, ingest


def _evidence(core):
    m = core.messages(Robot("r1"), 1, 0.0, status=False)["pi_tilde"]
    return m["evidence"], m["segments"]


def _stepped_chunks(seed=11):
    p = load_plant("pioneer-2at")
    q16 = p.state_index["q16"]
    rising = p.nominal_pi_tilde().copy()
    rising[q16, p.event_index["X"]], rising[q16, p.event_index["s"]] = 0.70, 0.25
    robot = MarkovRobot(p, p.nominal_pi_tilde(), np.random.default_rng(seed))
    chunks = [robot.run(1000) for _ in range(20)]
    robot.set_pi_tilde(rising)
    chunks += [robot.run(1000) for _ in range(30)]
    cols, seq = [], 1
    for st, e in chunks:
        cols.append(EventColumns(np.arange(seq, seq + st.size), st, e, np.zeros(st.size, np.int64)))
        seq += st.size
    return p, q16, cols


@pytest.mark.parametrize("version, drop_drift", [(2, True), (2, False), (3, False), (3, True), (4, True), (5, False)])
def test_other_formats_and_a_current_one_without_segments_are_refused(tmp_path, version, drop_drift):
    p = load_plant("pioneer-2at")
    core = EstimatorCore(p)
    ingest(core, events_from(p, "r1", np.random.default_rng(1), 500))
    state = core.state()
    if drop_drift:
        del state["robots"]["r1"]["drift"]
    path = tmp_path / "c"
    path.write_bytes(seal(b"lmidckpt", version, msgpack.packb({"plant": plant_fingerprint(p), "state": state})))
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load(path, p, plant_fingerprint(p))


def test_state_restore_round_trip_is_exact_at_every_chunk(tmp_path):
    """state() -> save -> load -> restore after every chunk of a stepped run: the restored estimator's
    evidence and segments equal those of the one it was saved from. Holds."""
    p, q16, cols = _stepped_chunks()
    path, fp = tmp_path / "e.ckpt", plant_fingerprint(p)
    core = EstimatorCore(p)
    for c in cols:
        core.ingest("r1", c)
        checkpoint.save(path, fp, core.state())
        restored = EstimatorCore(p)
        restored.restore(checkpoint.load(path, p, fp))
        assert _evidence(restored) == _evidence(core)
    assert _evidence(core)[1][q16] >= 2


def test_restarts_more_often_than_a_window_fills_blind_the_detector(tmp_path):
    """Documented limit ("a change can be seen later"), measured at its extreme: restarted after every
    1000 events, the estimator never re-fills a reference and window for q16, so the 0.60 -> 0.70 step that
    the never-stopped estimator detects is never detected; the evidence then mixes both plants in
    segment 1, outside the guarantee's scope. Later, in this case, means never."""
    p, q16, cols = _stepped_chunks()
    path, fp = tmp_path / "e.ckpt", plant_fingerprint(p)
    core, restored = EstimatorCore(p), EstimatorCore(p)
    for c in cols:
        core.ingest("r1", c)
        restored.ingest("r1", c)
        checkpoint.save(path, fp, restored.state())
        restored = EstimatorCore(p)
        restored.restore(checkpoint.load(path, p, fp))
    assert _evidence(core)[1][q16] >= 2 and _evidence(restored)[1][q16] == 1


@pytest.mark.xfail(
    strict=True,
    reason="a pending segment start resolves at the first message built after it, "
    "so a restart that catches up before publishing gives the new segment other evidence",
)
def test_a_restart_with_a_pending_segment_start_and_a_catch_up_gives_the_same_evidence(tmp_path):
    """Checkpoint right after the q16 alarm (its start pending), then the never-stopped estimator
    publishes at once while the restarted one first catches up 5000 events from the log. Measured:
    same segment numbers, but q16's evidence has 1337 visits in the one and 0 in the other (the start is
    resolved at the first `evidence` call, i.e. publish timing, not at the alarm's seq). Conservative
    (less evidence), not a validity break, but 'the same evidence as one that never stopped' fails."""
    p, q16, cols = _stepped_chunks()
    path, fp = tmp_path / "e.ckpt", plant_fingerprint(p)
    core = EstimatorCore(p)
    for k, c in enumerate(cols):  # noqa: B007 (k is used after the loop)
        if any(a.state == q16 for a in core.ingest("r1", c).alarms):
            break
    else:
        pytest.fail("no alarm on q16")
    checkpoint.save(path, fp, core.state())
    again = EstimatorCore(p)
    again.restore(checkpoint.load(path, p, fp))
    _evidence(core)  # the live estimator publishes right after the alarm
    for c in cols[k + 1 : k + 6]:
        core.ingest("r1", c)
        again.ingest("r1", c)
    assert _evidence(again) == _evidence(core)
