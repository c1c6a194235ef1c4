"""μ = (I − Π)⁻¹χ: hand-computed cases, eq. 9, and agreement of every solver."""

import numpy as np
import pytest
import scipy.sparse as sp

from estimator.measure import SOLVERS, language_measure, transition_cost_matrix
from protocol import Event, Plant, State
from protocol.errors import SolverError
from protocol.random_plant import random_plant


def two_state_plant() -> Plant:
    # a --x--> b (0.3), a --y--> b (0.2), a --z--> a (0.4); b --x--> a (0.8)
    return Plant.build(
        "two",
        [State("a", 0.2), State("b", -0.5)],
        [Event("x", True), Event("y", False), Event("z", False)],
        "a",
        [("a", "x", "b", 0.3), ("a", "y", "b", 0.2), ("a", "z", "a", 0.4), ("b", "x", "a", 0.8)],
        theta={"a": 0.1, "b": 0.2},
    )


def test_events_into_one_target_add_in_pi():
    plant = two_state_plant()
    pi = transition_cost_matrix(plant, plant.nominal_pi_tilde()).toarray()
    np.testing.assert_allclose(pi, [[0.4, 0.5], [0.8, 0.0]])


def test_two_state_measure_by_hand():
    # μa = 0.2 + 0.4 μa + 0.5 μb and μb = -0.5 + 0.8 μa, so μa (0.6 - 0.4) = 0.2 - 0.25
    plant = two_state_plant()
    mu = language_measure(transition_cost_matrix(plant, plant.nominal_pi_tilde()), plant.chi)
    assert mu == pytest.approx([-0.25, -0.7])


def test_single_state_geometric_series():
    pi = sp.csr_matrix([[0.9]])
    assert language_measure(pi, np.array([1.0])) == pytest.approx([10.0])


def test_disabled_transitions_leave_their_row():
    plant = two_state_plant()
    enabled = np.ones((2, 3), dtype=bool)
    enabled[0, 0] = False
    pi = transition_cost_matrix(plant, plant.nominal_pi_tilde(), enabled).toarray()
    np.testing.assert_allclose(pi, [[0.4, 0.2], [0.8, 0.0]])


@pytest.mark.parametrize("n", [5, 200, 3000])
def test_every_solver_agrees(n, rng):
    plant = random_plant(n, rng)
    pi = transition_cost_matrix(plant, plant.nominal_pi_tilde())
    reference = np.linalg.solve(np.eye(n) - pi.toarray(), plant.chi)
    for method in SOLVERS:
        mu = language_measure(pi, plant.chi, method=method, tol=1e-11)
        np.testing.assert_allclose(mu, reference, atol=1e-10, rtol=0, err_msg=method)


def test_warm_start_after_a_small_change_meets_the_tolerance(rng):
    plant = random_plant(5000, rng)
    pi_tilde = plant.nominal_pi_tilde().copy()
    mu = language_measure(transition_cost_matrix(plant, pi_tilde), plant.chi, method="krylov")
    pi_tilde[:10] *= 0.9
    changed = transition_cost_matrix(plant, pi_tilde)
    warm = language_measure(changed, plant.chi, method="krylov", x0=mu, tol=1e-10)
    exact = language_measure(changed, plant.chi, method="direct")
    assert np.abs(warm - exact).max() <= 1e-10
    assert np.abs(warm - mu).max() > 1e-6  # the change mattered


def test_krylov_breakdown_falls_back_to_a_contraction():
    # A nilpotent-like Π whose Krylov space breaks down at once still gets an exact answer.
    pi = sp.csr_matrix(np.diag([0.5, 0.5]))
    mu = language_measure(pi, np.array([1.0, -1.0]), method="krylov", tol=1e-12)
    assert mu == pytest.approx([2.0, -2.0], abs=1e-11)


def test_unknown_solver_lists_the_known_ones():
    with pytest.raises(SolverError, match=r"'lu' is not a measure solver; choose one of \['auto'"):
        language_measure(sp.csr_matrix([[0.5]]), np.array([1.0]), method="lu")


def test_a_row_sum_of_one_has_no_measure():
    with pytest.raises(SolverError, match="does not exist"):
        language_measure(sp.csr_matrix([[1.0]]), np.array([1.0]))


@pytest.mark.parametrize("n", [17, 200, 250])  # batched dense up to 200 states, one solve per draw above
def test_measures_of_many_draws_match_one_by_one(n, rng):
    from estimator.measure import measures

    plant = random_plant(n, rng)
    base = plant.nominal_pi_tilde()
    draws = base[None] * rng.uniform(0.5, 1.0, (6, *base.shape))
    enabled = rng.random(base.shape) > 0.2
    for mask in (None, enabled):
        expected = [language_measure(transition_cost_matrix(plant, d, mask), plant.chi) for d in draws]
        np.testing.assert_allclose(measures(plant, draws, mask), expected, atol=1e-9, rtol=0)
