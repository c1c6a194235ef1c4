"""`lmid watch` says what it sees: its age, a lost router, admission apart from faults, 80 columns,
and an unknown robot named as such."""

from __future__ import annotations

import pytest
from rich.console import Console

from agents.common.bus import Sample
from agents.common.runtime import StopFlag
from agents.tools.watch import WatchModel, check_robot_exists
from protocol import keys, messages
from protocol.errors import InputError
from tests.support.fakebus import FakeNetwork

INTO_Q16 = [["q2", "i"], ["q3", "i"], ["q14", "i"], ["q17", "i"]]


def mu(robot: str, n: int) -> Sample:
    fields = {"robot": robot, "plant": "pioneer-2at", "seq": n, "t": 0.0, "states": ["q0"], "mu": [0.2841]}
    payload = messages.encode("mu", {**fields, "mu_supervised": [0.3], "policy": 2, "n_events": n})
    return Sample(keys.estimate(keys.Robot(robot), "mu"), payload)


def policy(robot: str, disabled: list[list[str]]) -> Sample:
    fields = {"robot": robot, "version": 2, "t": 0.0, "disabled": disabled, "based_on": 10_000}
    return Sample(keys.policy(robot), messages.encode("policy", fields))


def diagnostics(robot: str, agent: str, counts: dict[str, int], reason: str, t: float) -> Sample:
    fields = {"robot": robot, "agent": agent, "t": t, "counts": counts, "reason": reason, "detail": ""}
    return Sample(keys.diagnostics(robot, agent), messages.encode("diagnostics", fields))


def rendered(model: WatchModel, now: float | None = None, router_up: bool = True) -> list[str]:
    console = Console(record=True, width=80)
    console.print(model.overview(now, router_up))
    return console.export_text().splitlines()


def test_every_robot_is_one_line_at_80_columns_with_its_disabled_pairs_counted():
    model = WatchModel()
    for robot in ("r1", "robot-with-a-long-name-7"):
        model.take(mu(robot, 123_456))
        model.take(policy(robot, INTO_Q16))
        model.take(diagnostics(robot, "estimator", {"drift": 3, "seq_not_increasing": 12}, "drift", 5.0))
    lines = rendered(model)
    assert all(len(line) <= 80 for line in lines)
    rows = [line for line in lines if line.startswith("│ r") and "│" in line[1:]]
    assert len(rows) == 2  # one line each: nothing wraps
    assert "q2:i q3:i +2" in rows[0] and "15 drift" in rows[0]


def test_admission_is_not_a_fault():
    model = WatchModel()
    model.take(diagnostics("r1", "estimator", {"unverified_robot": 4}, "unverified_robot", 1.0))
    assert "admitting" in next(line for line in rendered(model) if "│ r1" in line)
    model.take(mu("r1", 50))
    row = next(line for line in rendered(model) if "│ r1" in line)
    assert "admitting" not in row and row.rstrip(" │").endswith("0")
    model.take(diagnostics("r1", "supervisor", {"bad_field": 1}, "bad_field", 2.0))
    assert "1 bad_field" in next(line for line in rendered(model) if "│ r1" in line)


def test_a_stale_view_says_how_old_it_is_and_that_the_router_is_gone():
    model = WatchModel()
    assert "nothing heard yet" in rendered(model, now=5.0)[0]
    model.take(mu("r1", 50), now=10.0)
    assert "newest message 2.5 s ago" in rendered(model, now=12.5)[0]
    title = " ".join(rendered(model, now=40.0, router_up=False)[:2])
    assert "no router" in title and "30.0 s ago" in title


def test_an_unknown_robot_is_an_error_naming_the_robots_there_are():
    network = FakeNetwork()
    bus, other = network.bus(), network.bus()
    other.token(keys.alive("r1", "eventgen"))
    other.token(keys.alive("r2", "robot"))
    model = WatchModel()
    with pytest.raises(InputError, match=r"no robot 'nosuch' on this network; robots: r1, r2"):
        check_robot_exists(bus, "nosuch", model, StopFlag(), grace_s=0.05)
    check_robot_exists(bus, "r2", model, StopFlag(), grace_s=0.05)  # known by its token: no error


def test_a_large_fleets_overview_shows_at_most_so_many_rows_faults_first():
    model = WatchModel()
    for k in range(1, 51):
        robot = f"r{k}"
        mu = {"robot": robot, "plant": "p", "seq": 1, "t": 1.0, "states": ["q0"], "mu": [0.5], "mu_supervised": [0.5],
              "policy": 0, "n_events": 10}  # fmt: skip
        model.take(Sample(f"lmid/{robot}/estimate/mu", messages.encode("mu", mu)))
    bad = {"robot": "r37", "agent": "estimator", "t": 1.0, "counts": {"gap": 2}, "reason": "gap", "detail": "x"}
    model.take(Sample("lmid/r37/diagnostics/estimator", messages.encode("diagnostics", bad)))
    table = model.overview(most=5)
    assert table.row_count == 5 and "45 more robots (1 with faults; 500 events counted)" in table.caption
    assert list(table.columns[0].cells) == ["r37", "r1", "r10", "r11", "r12"]
    assert model.overview().row_count == 50  # lmid watch: every robot
