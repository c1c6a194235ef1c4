"""Spec-constrained μ-optimal synthesis against brute force: every state-feedback policy on
plant × spec that keeps the plant inside the spec, and the best μ among them."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from estimator.measure import language_measure, transition_cost_matrix
from protocol.gen_format import read_gen
from protocol.plant import Plant
from protocol.plant_io import load_plant
from protocol.random_plant import random_plant
from supervisor.optimal import synthesize
from supervisor.spec import Spec, SpecError, solve_with_spec, spec_from_generator


def random_spec(plant: Plant, rng: np.random.Generator, n_states: int = 2) -> Spec:
    """A spec over a random part of the plant's alphabet, every (state, event) defined with prob. 0.7."""
    named = [e for e in plant.event_names if rng.random() < 0.6] or [plant.event_names[0]]
    delta = {(s, e): int(rng.integers(n_states)) for s in range(n_states) for e in named if rng.random() < 0.7}
    states = tuple(f"s{k}" for k in range(n_states))
    return Spec("random", states, frozenset(named), delta, 0, frozenset(range(n_states)))


def full_product(plant: Plant, spec: Spec):
    """Every (q, s) reachable in the open loop without leaving L(G), with its transitions: inside the
    spec (to a product state) or out of it (None)."""
    start = (plant.initial, spec.initial)
    index, order, edges = {start: 0}, [start], []
    k = 0
    while k < len(order):
        q, s = order[k]
        for j in np.flatnonzero(plant.defined[q]):
            nxt = spec.step(s, plant.event_names[j])
            target = None if nxt is None else (int(plant.delta[q, j]), nxt)
            if target is not None and target not in index:
                index[target] = len(order)
                order.append(target)
            edges.append((k, int(j), None if target is None else index[target]))
        k += 1
    return order, edges


def best_by_brute_force(plant: Plant, spec: Spec, pi: np.ndarray):
    """The best μ at (q0, s0) over every admissible disabled set, and the pairs any admissible one reaches."""
    order, edges = full_product(plant, spec)
    choices = [e for e in edges if plant.controllable[e[1]]]
    best, reached_by_some = None, set()
    for picked in itertools.product((False, True), repeat=len(choices)):
        disabled = {(i, j) for (i, j, _), off in zip(choices, picked, strict=True) if off}
        enabled = [(i, j, t) for i, j, t in edges if (i, j) not in disabled]
        reach, frontier = {0}, [0]
        while frontier:
            i = frontier.pop()
            for a, _, t in enabled:
                if a == i:
                    if t is None:
                        reach = None
                        break
                    if t not in reach:
                        reach.add(t)
                        frontier.append(t)
            if reach is None:
                break
        if reach is None:  # the closed loop leaves the spec: not admissible
            continue
        n = len(order)
        big_pi = np.zeros((n, n))
        for i, j, t in enabled:
            big_pi[i, t] += pi[order[i][0], j]
        chi = np.array([plant.chi[q] for q, _ in order])
        mu0 = np.linalg.solve(np.eye(n) - big_pi, chi)[0]
        best = mu0 if best is None else max(best, mu0)
        reached_by_some |= {order[i] for i in reach}
    return best, reached_by_some


@pytest.mark.parametrize("seed", range(30))
def test_restricted_frl_is_the_best_admissible_policy(seed):
    rng = np.random.default_rng(seed)
    plant = random_plant(3, rng, n_events=3, events_per_state=2, controllable_fraction=0.6, chi_zero_fraction=0.2)
    spec = random_spec(plant, rng)
    pi = plant.nominal_pi_tilde()
    best, reached = best_by_brute_force(plant, spec, pi)
    if best is None:
        with pytest.raises(SpecError, match="admits no supervisor"):
            solve_with_spec(plant, pi, spec)
        return
    solution = solve_with_spec(plant, pi, spec)
    assert solution.mu_optimal == pytest.approx(best, abs=1e-9)
    assert reached <= {tuple(p) for p in solution.pairs.tolist()}  # every admissible loop stays in sup C
    assert solution.mu_supcon <= solution.mu_optimal + 1e-12
    unconstrained = synthesize(plant, pi).mu[plant.initial]
    assert solution.mu_optimal <= unconstrained + 1e-9
    assert solution.nonblocking  # every spec state is marked: nothing can block


def test_a_spec_that_forbids_an_uncontrollable_event_at_the_start_admits_nothing(rng):
    plant = random_plant(5, rng, controllable_fraction=0.0)
    first = plant.event_names[int(np.flatnonzero(plant.defined[plant.initial])[0])]
    spec = Spec("never", ("a",), frozenset({first}), {}, 0, frozenset({0}))
    with pytest.raises(SpecError, match="admits no supervisor"):
        solve_with_spec(plant, plant.nominal_pi_tilde(), spec)


def test_pioneer_under_at_most_one_grab_read_from_gen():
    """A spec from a .gen file: 'i' (controllable) at most once. The product holds each plant state
    before and after it, χ carried over; K removes 'i' exactly where it would be the second."""
    plant = load_plant("pioneer-2at")
    text = """<Generator name="once">
    % a comment, as libFAUDES writes them
    <Alphabet> i +C+ </Alphabet>
    <States> before after </States>
    <TransRel> before i after </TransRel>
    <InitStates> before </InitStates>
    <MarkedStates> before after </MarkedStates>
    </Generator>"""
    spec = spec_from_generator(read_gen(text, "once.gen"), plant, "once.gen")
    solution = solve_with_spec(plant, plant.nominal_pi_tilde(), spec)
    product, i = solution.product, plant.event_index["i"]
    assert np.array_equal(product.chi, plant.chi[solution.pairs[:, 0]])
    second = (
        np.array([name.endswith("|after") for name in product.state_names]) & plant.defined[solution.pairs[:, 0], i]
    )
    assert second.any() and np.array_equal(solution.spec_disabled[:, i], second)
    assert not np.delete(solution.spec_disabled, i, axis=1).any()
    mu = language_measure(transition_cost_matrix(product, solution.pi_tilde), product.chi)
    assert solution.mu_supcon == pytest.approx(mu[0], abs=1e-9)
    assert solution.mu_supcon <= solution.mu_optimal <= synthesize(plant, plant.nominal_pi_tilde()).mu[plant.initial]
