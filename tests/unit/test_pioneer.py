"""Regression on the reference plant: the μ of shared/notes/pioneer-2at.md, and its fragile optimum."""

import numpy as np
import pytest

from estimator.measure import language_measure, transition_cost_matrix
from supervisor import synthesize

MU = {
    "q0": 0.323771,
    "q1": 0.340812,
    "q2": 0.410380,
    "q3": 0.044684,
    "q4": 0.651440,
    "q5": 1.014204,
    "q6": 0.653204,
    "q7": 1.123771,
    "q8": 0.723771,
    "q9": 0.308354,
    "q10": 0.123771,
    "q11": 1.067583,
    "q12": 0.687583,
    "q13": -0.676229,
    "q14": 0.616363,
    "q17": 0.358974,
    "q16": 0.047035,
}
INTO_Q16 = [("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")]


def test_open_loop_measure(pioneer):
    mu = language_measure(transition_cost_matrix(pioneer, pioneer.nominal_pi_tilde()), pioneer.chi)
    assert dict(zip(pioneer.state_names, mu, strict=True)) == pytest.approx(MU, abs=5e-7)


def test_optimal_supervisor_disables_nothing(pioneer):
    policy = synthesize(pioneer, pioneer.nominal_pi_tilde())
    assert not policy.disabled.any() and policy.iterations == 1


def drifted(pioneer, self_loop: float) -> np.ndarray:
    pi = pioneer.nominal_pi_tilde().copy()
    q16 = pioneer.state_index["q16"]
    pi[q16, pioneer.event_index["X"]] = self_loop
    pi[q16, pioneer.event_index["s"]] = 0.95 - self_loop
    return pi


@pytest.mark.parametrize(("self_loop", "expected"), [(0.62, []), (0.635, INTO_Q16), (0.70, INTO_Q16)])
def test_growing_q16_self_loop_swaps_the_policy_near_0_628(pioneer, self_loop, expected):
    policy = synthesize(pioneer, drifted(pioneer, self_loop))
    assert sorted(policy.disabled_pairs(pioneer)) == sorted(expected)


def test_lower_chi_of_q16_swaps_the_policy_near_minus_0_108(pioneer):
    from protocol import plant_from_mapping, plant_to_mapping

    for chi, expected in ((-0.105, []), (-0.111, INTO_Q16)):
        data = plant_to_mapping(pioneer)
        next(s for s in data["states"] if s["name"] == "q16")["chi"] = chi
        plant = plant_from_mapping(data)
        assert sorted(synthesize(plant, plant.nominal_pi_tilde()).disabled_pairs(plant)) == sorted(expected)
