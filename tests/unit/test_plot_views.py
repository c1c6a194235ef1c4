"""`lmid plot` improvements: the convergence curves (band, nothing before a first visit, log spacing)
and the world's grabs drawn where the objects lay."""

from __future__ import annotations

import numpy as np

from agents.cli import main
from agents.offline.plot import POINTS, convergence_curves, grab_watcher
from protocol import messages
from robot_sim.eventlog import EventLog
from robot_sim.mission import Mission
from robot_sim.pilot import MissionConfig
from tests.support.events import events_from

PNG = b"\x89PNG\r\n\x1a\n"
GRAB_BY_S = 13.0  # seed 2 grabs its first object at 11 s


def test_curves_start_at_the_first_visit_and_the_band_holds_the_estimate(pioneer):
    events = events_from(pioneer, "r1", np.random.default_rng(5), 5000)
    n, curves = convergence_curves(pioneer, events, [("q1", "X"), ("q4", "c")])
    first_q4 = next(k for k, e in enumerate(events, start=1) if e["state"] == "q4")
    estimate, low, high = curves[("q4", "c")]
    assert np.isnan(estimate[n < first_q4]).all() and np.isfinite(estimate[n >= first_q4]).all()
    seen = np.isfinite(estimate)
    assert (low[seen] <= estimate[seen] + 1e-12).all() and (estimate[seen] <= high[seen] + 1e-12).all()
    width = (high - low)[seen]
    assert width[-1] < 0.5 * width.max()  # it narrows as events come
    assert len(n) <= POINTS and n[-1] == len(events)
    log_n, _ = convergence_curves(pioneer, events, [("q1", "X")], log_x=True)
    assert (log_n < 50).sum() > (n < 50).sum()  # log spacing puts points early


def test_convergence_with_a_log_axis_draws(tmp_path, pioneer, capsys):
    log = EventLog(tmp_path / "r1.events", "r1")
    log.append([{"v": messages.SCHEMA_VERSION, **e} for e in events_from(pioneer, "r1", np.random.default_rng(6), 800)])
    log.close()
    out = tmp_path / "conv.png"
    argv = ["plot", "convergence", str(out), "--log", str(tmp_path / "r1.events"), "--log-x", "--elements", "q1:X"]
    assert main(argv) == 0
    assert out.read_bytes()[:8] == PNG and "800 events" in capsys.readouterr().out


def test_grabbed_objects_are_noted_where_they_lay(pioneer):
    mission = Mission(pioneer, MissionConfig(), 2)
    grabs: list[tuple[str, float, float]] = []
    record = mission.run(GRAB_BY_S, grab_watcher(mission, grabs))
    grab_count = sum(1 for _, _, e, _ in record.events if e == "q")
    assert grab_count >= 1 and len(grabs) == grab_count
    for (kind, x, y), (t, _, _, _) in zip(grabs, [e for e in record.events if e[2] == "q"], strict=True):
        step = min(round(t / 0.1) - 1, len(record.path) - 1)
        assert kind in ("object1", "object2")
        assert np.hypot(x - record.path[step][0], y - record.path[step][1]) < 1.0  # within the gripper's reach
