"""The optimal supervisor against brute force over every state-based supervisor."""

import itertools

import numpy as np
import pytest

from estimator.measure import language_measure, transition_cost_matrix
from protocol import Event, Plant, State
from protocol.keys import Robot
from protocol.random_plant import random_plant
from supervisor import synthesize
from tests.support.wire import received_estimate


def measure_under(plant: Plant, disabled: np.ndarray) -> np.ndarray:
    pi = transition_cost_matrix(plant, plant.nominal_pi_tilde(), ~disabled)
    return language_measure(pi, plant.chi, method="dense")


def every_supervisor(plant: Plant):
    candidates = np.argwhere(plant.defined & plant.controllable[None, :])
    for chosen in itertools.product([False, True], repeat=len(candidates)):
        disabled = np.zeros(plant.delta.shape, dtype=bool)
        rows = candidates[np.array(chosen, dtype=bool)]
        disabled[rows[:, 0], rows[:, 1]] = True
        yield disabled, measure_under(plant, disabled)


def small_plant(seed: int) -> Plant:
    """A random plant with at most 11 controllable transitions (2¹¹ supervisors to enumerate)."""
    rng = np.random.default_rng(seed)
    while True:
        plant = random_plant(
            int(rng.integers(3, 7)),
            rng,
            n_events=4,
            events_per_state=int(rng.integers(1, 4)),
            controllable_fraction=0.6,
        )
        if (plant.defined & plant.controllable[None, :]).sum() <= 11:
            return plant


@pytest.mark.parametrize("seed", range(60))
def test_optimal_dominates_every_supervisor_and_is_minimal(seed):
    plant = small_plant(seed)
    policy = synthesize(plant, plant.nominal_pi_tilde())
    assert policy.iterations <= plant.n_states + 1
    np.testing.assert_allclose(policy.mu, measure_under(plant, policy.disabled), atol=1e-12)
    best = None
    for disabled, mu in every_supervisor(plant):
        assert (policy.mu >= mu - 1e-9).all()
        best = mu if best is None else np.maximum(best, mu)
        if np.allclose(mu, policy.mu, atol=1e-9, rtol=0):
            assert not (policy.disabled & ~disabled).any(), "an optimal supervisor disables less"
    np.testing.assert_allclose(policy.mu, best, atol=1e-9)


def test_the_brute_force_set_exercises_disabling():
    disabled = [synthesize(p, p.nominal_pi_tilde()).disabled.sum() for p in map(small_plant, range(60))]
    assert sum(d > 0 for d in disabled) >= 15


def tie_plant(chi_c: float) -> Plant:
    # a --go--> c, where c only loops on itself: μ(c) = χ(c) / (1 − 0.9)
    return Plant.build(
        "tie",
        [State("a", 0.5), State("c", chi_c)],
        [Event("go", True), Event("stay", False)],
        "a",
        [("a", "go", "c", 0.9), ("c", "stay", "c", 0.9)],
        theta=0.1,
    )


@pytest.mark.parametrize(("chi_c", "disabled"), [(0.0, False), (-1e-12, False), (1e-12, False), (-1e-3, True)])
def test_ties_stay_enabled_and_rounding_noise_is_a_tie(chi_c, disabled):
    policy = synthesize(tie_plant(chi_c), tie_plant(chi_c).nominal_pi_tilde())
    assert bool(policy.disabled[0, 0]) is disabled


def test_uncontrollable_events_are_never_disabled(rng):
    for _ in range(20):
        plant = random_plant(30, rng, controllable_fraction=0.3)
        policy = synthesize(plant, plant.nominal_pi_tilde())
        assert not (policy.disabled & ~plant.controllable[None, :]).any()
        assert not (policy.disabled & ~plant.defined).any()


def test_large_sparse_plant_terminates_with_a_fixed_point(rng):
    plant = random_plant(3000, rng)
    policy = synthesize(plant, plant.nominal_pi_tilde())
    targets = np.where(plant.defined, plant.delta, 0)
    expected = plant.defined & plant.controllable[None, :] & (policy.mu[targets] < -1e-8)
    np.testing.assert_array_equal(policy.disabled, expected)
    assert (policy.mu >= policy.mu_open - 1e-9).all()


# --- the supervisor as a service: its rules, named in every policy message ---------------------------


def columns_of(states, events, policy=0, start=1):
    from protocol.event_columns import EventColumns

    n = len(states)
    return EventColumns(np.arange(start, start + n), np.asarray(states), np.asarray(events), np.full(n, policy))


def drifted_plant_events(plant, n, self_loop=0.70, seed=5):
    from robot_sim import MarkovRobot

    pi = plant.nominal_pi_tilde().copy()
    q16 = plant.state_index["q16"]
    pi[q16, plant.event_index["X"]], pi[q16, plant.event_index["s"]] = self_loop, 0.95 - self_loop
    return MarkovRobot(plant, pi, np.random.default_rng(seed)).run(n)


def test_the_anytime_rule_acts_on_evidence_and_says_so(pioneer):
    from estimator.service import EstimatorCore
    from supervisor.service import SupervisorCore

    estimator, supervisor = EstimatorCore(pioneer), SupervisorCore(pioneer)
    states, events = drifted_plant_events(pioneer, 150_000)
    estimator.ingest("r1", columns_of(states[:5000], events[:5000]))
    early = supervisor.on_estimate(received_estimate(estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"]), 0.0)
    assert early["disabled"] == [] and early["rule"] == "anytime" and early["confidence"] == 0.99
    assert early["unidentified"] == "worst_case" and early["exploring"] == []
    estimate = estimator.messages(Robot("r1"), 2, 1.0)["pi_tilde"]
    assert synthesize(pioneer, np.array(estimate["pi_tilde"])).disabled.any()  # the point estimate would act
    estimator.ingest("r1", columns_of(states[5000:], events[5000:], start=5001))
    late = supervisor.on_estimate(received_estimate(estimator.messages(Robot("r1"), 3, 2.0)["pi_tilde"]), 2.0)
    assert sorted(map(tuple, late["disabled"])) == [("q14", "i"), ("q17", "i"), ("q2", "i"), ("q3", "i")]
    assert late["version"] == 2 and late["rule"] == "anytime"


def test_an_estimate_without_evidence_is_acted_on_as_a_point_estimate_and_says_so(pioneer):
    from estimator.service import EstimatorCore
    from supervisor.service import SupervisorCore

    estimator = EstimatorCore(pioneer)
    states, events = drifted_plant_events(pioneer, 5000)
    estimator.ingest("r1", columns_of(states, events))
    message = estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"]
    del message["evidence"], message["segments"]  # as another publisher than lmid's estimator sends it
    policy = SupervisorCore(pioneer).on_estimate(received_estimate(message), 0.0)
    assert (
        policy["rule"] == "point_estimate" and policy["unidentified"] == "nominal_prior" and policy["confidence"] == 0
    )


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"evidence": [[1] * 22] * 17}, "bad_field"),  # counts off the plant's transitions
        ({"segments": [0] * 17}, "bad_field"),  # segments number from 1
        ({"evidence": [[0.5] * 22] * 17}, "bad_field"),  # not whole counts (refused on reading)
        ({"segments": [1] * 3}, "bad_field"),
        ({"evidence": "counts × 1000"}, "bad_field"),  # more uncensored visits than visits: made up
        ({"events": ["x"] * 22}, "plant_mismatch"),
    ],
)
def test_bad_evidence_is_refused_with_a_reason(pioneer, change, reason):
    from estimator.service import EstimatorCore
    from protocol.errors import Rejected
    from supervisor.service import SupervisorCore

    estimator = EstimatorCore(pioneer)
    states, events = drifted_plant_events(pioneer, 5000)
    estimator.ingest("r1", columns_of(states, events))
    message = {**estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"], **change}
    if message["evidence"] == "counts × 1000":
        message["evidence"] = (np.array(message["counts"]) * 1000).tolist()
    with pytest.raises(Rejected) as info:
        SupervisorCore(pioneer).on_estimate(received_estimate(message), 0.0)
    assert info.value.reason == reason


def test_a_restarted_supervisor_inherits_no_decision_it_cannot_prove(pioneer):
    """`resume` tells a restarted supervisor what the robot runs, perhaps a disable of another rule;
    the anytime rule decides again from the evidence, and the stationary plant's evidence proves no
    disable, so it enables the events again."""
    from estimator.service import EstimatorCore
    from robot_sim import MarkovRobot
    from supervisor.service import SupervisorCore

    estimator = EstimatorCore(pioneer)
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(8)).run(20_000)
    estimator.ingest("r1", columns_of(states, events))
    supervisor = SupervisorCore(pioneer, min_events=0)
    supervisor.resume("r1", 7, [["q2", "i"], ["q3", "i"]])
    policy = supervisor.on_estimate(received_estimate(estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"]), 0.0)
    assert policy is not None and policy["version"] == 8 and policy["disabled"] == [] and policy["rule"] == "anytime"
