"""The optimal supervisor against brute force over every state-based supervisor."""

import itertools

import numpy as np
import pytest

from estimator.measure import language_measure, transition_cost_matrix
from protocol import Event, Plant, State
from protocol.random_plant import random_plant
from supervisor import synthesize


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
