"""`lmid plot`: the world picture of a physics run and the convergence picture from an event log."""

import pytest

from agents.cli import main
from robot_sim.eventlog import EventLog
from robot_sim.mission import Mission
from robot_sim.pilot import MissionConfig

PNG = b"\x89PNG\r\n\x1a\n"


def test_plot_world_draws_a_run(tmp_path, capsys):
    out = tmp_path / "world.png"
    assert main(["plot", "world", str(out), "--duration-s", "60", "--seed", "2"]) == 0
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 20_000
    assert "events" in capsys.readouterr().out


def test_plot_convergence_reads_an_event_log(tmp_path, pioneer, capsys):
    record = Mission(pioneer, MissionConfig(), seed=4).run(300.0)
    log = EventLog(tmp_path / "r1.events")
    log.append(
        [
            {"v": 1, "robot": "r1", "seq": k, "t": t, "state": s, "event": e, "next": n, "policy": 0}
            for k, (t, s, e, n) in enumerate(record.events, start=1)
        ]
    )
    log.close()
    out = tmp_path / "conv.png"
    assert main(["plot", "convergence", str(out), "--log", str(tmp_path / "r1.events")]) == 0
    assert out.read_bytes()[:8] == PNG
    assert f"{len(record.events)} events" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plot", "convergence", "x.png", "--log", "/nonexistent.events"], "no event log"),
        (["plot", "convergence", "x.png", "--log", "/dev/null", "--elements", "q1:Z"], "not a transition"),
        (["plot", "world", "x.png", "--duration-s", "0"], "--duration-s must lie in"),
    ],
)
def test_plot_mistakes_are_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as info:
        raise SystemExit(main(argv))
    assert info.value.code == 2 and message in capsys.readouterr().err
