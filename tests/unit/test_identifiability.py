"""Identifiability, stated: what the estimator cannot identify under supervision is flagged with its
reason, gets its whole feasible range, is filled with the nominal prior, and the supervisor treats it
as its worst case."""

import numpy as np
import pytest

from estimator.service import EstimatorCore
from protocol import Event, Plant, State
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from robot_sim import MarkovRobot
from supervisor.service import SupervisorCore
from tests.support.wire import received_estimate


def run(plant, core, robot, enabled, n, seed, policy, start, state=None):
    sim = MarkovRobot(plant, plant.nominal_pi_tilde(), np.random.default_rng(seed))
    if state is not None:
        sim.state = state
    sim.set_enabled(enabled)
    states, events = sim.run(n)
    core.ingest(robot, EventColumns(np.arange(start, start + n), states, events, np.full(n, policy)))
    return start + n, sim.state


def test_an_event_disabled_throughout_is_flagged_with_its_whole_range_and_the_nominal_split(pioneer):
    core = EstimatorCore(pioneer)
    core.note_policy("r1", 1, [["q2", "i"]])
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    q2, a, i = pioneer.state_index["q2"], pioneer.event_index["a"], pioneer.event_index["i"]
    enabled[q2, i] = False
    run(pioneer, core, "r1", enabled, 20_000, seed=3, policy=1, start=1)
    messages = core.messages(Robot("r1"), 1, 0.0)
    status, estimate = messages["status"], messages["pi_tilde"]
    assert ["q2", "i", "disabled_throughout"] in status["unidentified"]
    assert ["q2", "a", "disconnected"] in status["unidentified"]
    assert len(status["unidentified"]) == 2
    intervals = status["intervals"]
    for j in (a, i):
        assert intervals["pi_tilde_lo"][q2][j] == 0.0 and intervals["pi_tilde_hi"][q2][j] == pytest.approx(0.95)
    np.testing.assert_allclose(estimate["pi_tilde"][q2], pioneer.nominal_pi_tilde()[q2])  # not 0 and 0.95
    assert sum(estimate["evidence"][q2]) == 0  # every visit of q2 was censored: no evidence of its row
    policy = SupervisorCore(pioneer, min_events=0).on_estimate(received_estimate(estimate), 0.0)
    assert policy["unidentified"] == "worst_case" and policy["disabled"] == []


def four_way():
    return Plant.build(
        "four",
        [State("x", 0.2), State("y", -0.1)],
        [Event("a", True), Event("b", True), Event("c", True), Event("d", True), Event("back", False)],
        "x",
        [
            ("x", "a", "x", 0.2),
            ("x", "b", "y", 0.3),
            ("x", "c", "x", 0.25),
            ("x", "d", "y", 0.2),
            ("y", "back", "x", 0.95),
        ],
        theta=0.05,
    )


def test_a_row_seen_under_disjoint_enabled_sets_is_flagged_disconnected():
    plant = four_way()
    core = EstimatorCore(plant)
    core.note_policy("r1", 1, [["x", "c"], ["x", "d"]])
    core.note_policy("r1", 2, [["x", "a"], ["x", "b"]])
    first = np.ones(plant.delta.shape, dtype=bool)
    first[0, [2, 3]] = False
    second = np.ones(plant.delta.shape, dtype=bool)
    second[0, [0, 1]] = False
    seq, state = run(plant, core, "r1", first, 4000, seed=1, policy=1, start=1)
    run(plant, core, "r1", second, 4000, seed=2, policy=2, start=seq, state=state)
    status = core.messages(Robot("r1"), 1, 0.0)["status"]
    assert sorted(status["unidentified"]) == [["x", e, "disconnected"] for e in "abcd"]
    assert all(status["intervals"]["pi_tilde_lo"][0][j] == 0.0 for j in range(4))
    estimate = np.array(core.pi_tilde(["r1"])[0])
    nominal = plant.nominal_pi_tilde()[0]
    assert estimate[:2].sum() == pytest.approx(nominal[:2].sum()) and estimate[2:4].sum() == pytest.approx(
        nominal[2:4].sum()
    )
    assert estimate[1] / estimate[0] == pytest.approx(1.5, rel=0.1)  # the ratio within a part is identified


def test_a_censored_row_with_open_loop_visits_is_identified(pioneer):
    core = EstimatorCore(pioneer)
    core.note_policy("r1", 1, [["q2", "i"]])
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    seq, state = run(pioneer, core, "r1", enabled, 10_000, seed=4, policy=0, start=1)
    enabled[pioneer.state_index["q2"], pioneer.event_index["i"]] = False
    run(pioneer, core, "r1", enabled, 10_000, seed=5, policy=1, start=seq, state=state)
    messages = core.messages(Robot("r1"), 1, 0.0)
    assert messages["status"]["unidentified"] == []
    q2 = pioneer.state_index["q2"]
    counts = np.array(messages["pi_tilde"]["counts"])
    evidence = np.array(messages["pi_tilde"]["evidence"])
    assert evidence[q2].sum() < counts[q2].sum()  # only the open-loop visits are evidence of the full row
    assert messages["pi_tilde"]["concentration"][q2] == pytest.approx(evidence[q2].sum() + 1.0)


def test_a_remembered_row_is_the_same_bits_as_one_computed_again_and_is_never_shared(pioneer, rng):
    """`RowMemory` answers only for the very inputs it computed from: the same p and reasons as
    `identify_row`, a copy the caller may change, and with its size bounded (least recently used out)."""
    from estimator.censored import RowMemory, identify_row

    memory = RowMemory(size=8)
    row = int(np.flatnonzero(pioneer.defined.sum(axis=1) >= 3)[0])
    defined, prior = pioneer.defined[row], pioneer.pi_nominal[row]
    cases = []
    for _ in range(20):
        enabled = np.vstack([defined, defined & (rng.random(defined.size) < 0.6)])
        counts = rng.integers(0, 40, size=enabled.shape) * enabled
        cases.append((enabled, counts))
    for enabled, counts in cases + cases[::-1]:
        p, reasons = memory.identify(enabled, counts, defined, prior)
        want_p, want_reasons = identify_row(enabled, counts, defined, prior)
        assert p.tobytes() == want_p.tobytes() and reasons == want_reasons
        p[:] = -1.0  # the caller's copy: the memory's answer is untouched
        reasons.append("x")
    assert len(memory.answers) == 8
    again, _ = memory.identify(*cases[0], defined, prior)
    assert again.tobytes() == identify_row(*cases[0], defined, prior)[0].tobytes()
