"""The `lmid` command line: outputs in their documented shape, and one-line errors with exit code 2."""

import json

import numpy as np
import pytest

from agents.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_solve_json_has_exactly_the_documented_keys(capsys):
    code, out, _ = run(capsys, "solve", "pioneer-2at", "--json")
    report = json.loads(out)
    assert code == 0
    assert list(report) == ["states", "mu", "policy", "mu_supervised", "iterations"]
    assert list(report["policy"]) == ["disabled"] and report["policy"]["disabled"] == []
    assert report["mu"][report["states"].index("q16")] == pytest.approx(0.047035, abs=1e-6)


def test_solve_takes_an_estimate_from_identify(capsys, tmp_path):
    code, out, _ = run(capsys, "identify", "pioneer-2at", "--events", "20000", "--seed", "3", "--json")
    assert code == 0
    path = tmp_path / "estimate.json"
    path.write_text(out)
    code, out, _ = run(capsys, "solve", "pioneer-2at", "--pi-tilde", str(path), "--json")
    assert code == 0 and len(json.loads(out)["mu"]) == 17


def test_solve_with_a_drifted_matrix_disables_events_into_q16(capsys, tmp_path, pioneer):
    pi = pioneer.nominal_pi_tilde().copy()
    q16 = pioneer.state_index["q16"]
    pi[q16, pioneer.event_index["X"]], pi[q16, pioneer.event_index["s"]] = 0.66, 0.29
    path = tmp_path / "pi.yaml"
    path.write_text(json.dumps(pi.tolist()))
    _, out, _ = run(capsys, "solve", "pioneer-2at", "--pi-tilde", str(path), "--json")
    assert sorted(map(tuple, json.loads(out)["policy"]["disabled"])) == [
        ("q14", "i"),
        ("q17", "i"),
        ("q2", "i"),
        ("q3", "i"),
    ]


def test_identify_json_report(capsys, pioneer):
    code, out, _ = run(capsys, "identify", "pioneer-2at", "--events", "50000", "--seed", "1", "--json")
    report = json.loads(out)
    assert code == 0 and report["n_events"] == 50000
    for key in ("states", "events", "pi_tilde_true", "pi_tilde_hat", "counts", "max_abs_error", "stopping"):
        assert key in report
    assert np.array(report["counts"]).sum() == 50000
    assert np.array(report["pi_tilde_hat"]).shape == (17, 22)
    assert report["events"] == list(pioneer.event_names)
    gaussian = report["stopping"]["gaussian"]
    assert gaussian["n_required"] == 385
    q1 = gaussian["per_state"][1]
    assert q1["state"] == "q1" and q1["visits"] > 385 and 385 <= q1["met_at"] <= 50000
    q13 = gaussian["per_state"][pioneer.state_index["q13"]]
    assert q13 == {"state": "q13", "visits": 0, "plugin_bound": None, "met_at": None}
    assert report["never_visited"] == ["q13"]
    assert report["stopping"]["perron_frobenius"]["n_stop"] == 1700
    assert report["max_abs_error"] < 0.05


def test_identify_is_reproducible(capsys):
    outs = [json.loads(run(capsys, "identify", "pioneer-2at", "--events", "3000", "--json")[1]) for _ in range(2)]
    assert outs[0]["counts"] == outs[1]["counts"]


def test_tables_for_people(capsys):
    code, out, _ = run(capsys, "identify", "pioneer-2at", "--events", "5000")
    assert code == 0 and "never visited" in out and "rule 2" in out
    code, out, _ = run(capsys, "solve", "pioneer-2at")
    assert code == 0 and "0.047035" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["solve", "no-such-plant"], "no plant file 'no-such-plant'"),
        (["identify", "pioneer-2at", "--events", "0"], "expected a number in 1..10000000"),
        (["identify", "pioneer-2at", "--events", "ten"], "expected a whole number"),
        (["identify", "pioneer-2at", "--events", "9", "--epsilon", "2"], r"in \(0, 1\)"),
        (["solve", "pioneer-2at", "--pi-tilde", "/nonexistent.json"], "cannot read"),
        # agents refuse bad options before they open a session (which would wait for a router)
        (["estimator", "--mode", "kalman"], "'kalman' is not an estimator mode"),
        (["supervisor", "--confidence", "1.5"], r"--confidence must lie in \[0, 1\)"),
        (["robot", "--id", "r1", "--scenario", "/nonexistent.yaml"], "cannot read"),
        (["robot", "--id", "bad/id"], "invalid robot id"),
        (["robot", "--id", "r1", "--sim", "gazebo"], "'gazebo' is not a robot simulation"),
        (["eventgen", "--id", "r1", "--sim", "gazebo"], "'gazebo' is not a robot simulation"),
        (["robot", "--id", "r1", "--sim", "physics", "--speed", "0"], "--speed must lie in"),
        (["robot", "--id", "r1", "--sim", "physics", "--friction-noise", "2"], "friction_noise must lie in"),
    ],
)
def test_user_mistakes_are_one_line_and_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        code = main(argv)
        raise SystemExit(code)
    _, err = capsys.readouterr()
    assert exit_info.value.code == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert __import__("re").search(message, err)


def test_bad_pi_tilde_matrix(capsys, tmp_path):
    path = tmp_path / "pi.json"
    path.write_text(json.dumps([[0.5] * 22] * 17))
    code, _, err = run(capsys, "solve", "pioneer-2at", "--pi-tilde", str(path))
    assert code == 2 and "has no such transition" in err


@pytest.mark.parametrize(
    "command",
    [
        [],
        ["solve"],
        ["identify"],
        ["plants"],
        ["up"],
        ["router"],
        ["robot"],
        ["eventgen"],
        ["estimator"],
        ["supervisor"],
        ["watch"],
        ["plot"],
        ["plot", "world"],
        ["plot", "convergence"],
    ],
)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0 and "usage: lmid" in capsys.readouterr().out
