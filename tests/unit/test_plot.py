"""`lmid plot`: the world picture of a physics run and the convergence picture from an event log."""

import numpy as np
import pytest

from agents.cli import main
from protocol import messages
from robot_sim.eventlog import EventLog
from tests.support.events import events_from

PNG = b"\x89PNG\r\n\x1a\n"


def test_plot_world_draws_a_run(tmp_path, capsys):
    out = tmp_path / "world.png"
    assert main(["plot", "world", str(out), "--duration-s", "60", "--seed", "2"]) == 0
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 20_000
    assert "events" in capsys.readouterr().out


def test_plot_convergence_reads_an_event_log(tmp_path, pioneer, capsys):
    events = events_from(pioneer, "r1", np.random.default_rng(4), 3000)
    log = EventLog(tmp_path / "r1.events", "r1")
    log.append([{"v": messages.SCHEMA_VERSION, **e} for e in events])
    log.close()
    out = tmp_path / "conv.png"
    assert main(["plot", "convergence", str(out), "--log", str(tmp_path / "r1.events")]) == 0
    assert out.read_bytes()[:8] == PNG
    assert f"{len(events)} events" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plot", "convergence", "x.png", "--log", "/nonexistent.events"], "no event log"),
        (["plot", "convergence", "x.png", "--log", "/dev/null", "--elements", "q1:Z"], "not a transition"),
        (["plot", "world", "x.png", "--duration-s", "0"], "a positive, finite number of seconds"),
        (["plot", "world", "x.png", "--duration-s", "2e6"], "--duration-s must lie in"),
        (["plot", "world", "/nonexistent/x.png", "--duration-s", "1"], "cannot write"),
        (["plot", "convergence", "x.png", "--log", "README.md"], "holds no events"),
    ],
)
def test_plot_mistakes_are_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as info:
        raise SystemExit(main(argv))
    assert info.value.code == 2 and message in capsys.readouterr().err


def test_a_format_whose_backend_cannot_run_here_is_one_error(tmp_path, monkeypatch):
    """Matplotlib raises RuntimeError for a format whose program is missing (.pgf without xelatex)."""
    import matplotlib.figure

    from agents.offline.plot import _save
    from protocol.errors import InputError

    def missing_program(self, *args, **kwargs):
        raise RuntimeError("'xelatex' not found")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", missing_program)
    with pytest.raises(InputError, match=r"cannot write .*w\.pgf: 'xelatex' not found"):
        _save(matplotlib.figure.Figure(), tmp_path / "w.pgf")
