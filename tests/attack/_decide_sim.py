"""Independent closed-loop simulator for attacking supervisor.anytime.decide.

Walks S Markov chains event by event (not row-by-row multinomials), under the policy in force,
counts each row's uncensored visits (no defined event of the row disabled at that visit) as the
evidence, calls `decide` every `every` events, installs its decision at once, and records wrong
acts against an independently computed optimum (brute force over all disable sets).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from protocol.plant import Event, Plant, State


def measure(plant: Plant, pi_tilde: np.ndarray, disabled: np.ndarray) -> np.ndarray:
    """μ = (I − Π)⁻¹ χ with the disabled (state, event) pairs removed from Π (their mass lost)."""
    n = plant.n_states
    big = np.zeros((n, n))
    for i in range(n):
        for e in range(plant.n_events):
            if plant.defined[i, e] and not disabled[i, e]:
                big[i, plant.delta[i, e]] += pi_tilde[i, e]
    return np.linalg.solve(np.eye(n) - big, plant.chi)


def brute_optimum(plant: Plant, pi_tilde: np.ndarray) -> np.ndarray:
    """μ* by enumerating every subset of the controllable defined pairs (small plants only).
    The optimum is the elementwise max (Fu–Ray–Lagoa: one policy attains it at every state)."""
    pairs = [
        (i, e)
        for i in range(plant.n_states)
        for e in range(plant.n_events)
        if plant.defined[i, e] and plant.controllable[e]
    ]
    best = None
    for bits in itertools.product([False, True], repeat=len(pairs)):
        mask = np.zeros(plant.delta.shape, dtype=bool)
        for b, (i, e) in zip(bits, pairs, strict=True):
            mask[i, e] = b
        mu = measure(plant, pi_tilde, mask)
        best = mu if best is None else np.maximum(best, mu)
    assert best is not None
    return best


def optimum_by_states(plant: Plant, pi_tilde: np.ndarray, iters: int = 200) -> np.ndarray:
    """μ* by policy iteration on 'disable every controllable event into q_j iff μ_j < 0'."""
    targets = np.where(plant.defined, plant.delta, 0)
    cand = plant.defined & plant.controllable[None, :]
    mask = np.zeros(plant.delta.shape, dtype=bool)
    for _ in range(iters):
        mu = measure(plant, pi_tilde, mask)
        new = cand & (mu[targets] < 0)
        if (new == mask).all():
            break
        mask = new
    return measure(plant, pi_tilde, mask)


@dataclass
class Result:
    first_wrong: np.ndarray  # event index of the first wrong act, -1 if none
    disables: np.ndarray
    enables: np.ndarray
    visits_at_wrong: np.ndarray


def run_streams(
    plant: Plant,
    pi_tilde: np.ndarray,
    mu_star: np.ndarray,
    seed: int,
    streams: int,
    events: int,
    every: int,
    alpha: float,
    rule=None,
    tie: float = 1e-12,
) -> Result:
    if rule is None:
        from supervisor.anytime import decide as rule
    rng = np.random.default_rng(seed)
    n, m = plant.delta.shape
    good = mu_star >= -tie
    targets = np.where(plant.defined, plant.delta, 0)
    defined = plant.defined
    delta = np.where(defined, plant.delta, 0)
    disabled = np.zeros((streams, n, m), dtype=bool)
    counts = np.zeros((streams, n, m))
    state = np.full(streams, plant.initial)
    first_wrong = np.full(streams, -1)
    visits_at_wrong = np.full(streams, -1)
    disables = np.zeros(streams, dtype=int)
    enables = np.zeros(streams, dtype=int)
    ones = np.ones((streams, n))
    idx = np.arange(streams)
    for k in range(1, events + 1):
        rowdis = disabled[idx, state]  # (S, m)
        w = np.where(defined[state] & ~rowdis, pi_tilde[state], 0.0)
        tot = w.sum(axis=1)
        blocked = tot <= 0
        cum = np.cumsum(w, axis=1) / np.where(blocked, 1.0, tot)[:, None]
        u = rng.random(streams)
        ev = (u[:, None] >= cum).sum(axis=1)
        ev = np.minimum(ev, m - 1)
        uncensored = ~(rowdis & defined[state]).any(axis=1) & ~blocked
        counts[idx[uncensored], state[uncensored], ev[uncensored]] += 1
        nxt = delta[state, ev]
        state = np.where(blocked, plant.initial, nxt)
        if k % every == 0:
            new = rule(plant, counts, ones, disabled, ones, alpha)
            added, dropped = new & ~disabled, disabled & ~new
            wrong = (added & good[targets]).any(axis=(1, 2)) | (dropped & ~good[targets]).any(axis=(1, 2))
            fresh = wrong & (first_wrong < 0)
            first_wrong = np.where(fresh, k, first_wrong)
            visits_at_wrong = np.where(fresh, counts.sum(axis=(1, 2)).astype(int), visits_at_wrong)
            disables += added.any(axis=(1, 2))
            enables += dropped.any(axis=(1, 2))
            disabled = new
    return Result(first_wrong, disables, enables, visits_at_wrong)


def rare_event_plant(p: float = 0.01, chain: int = 30, offset: float = 0.0) -> tuple[Plant, np.ndarray]:
    """A plant whose one tested state qj has μ*(qj) = offset, carried by a rare uncontrollable event
    r (normalised probability p) into a chain of `chain` single-event states of χ = +1.

    q0 (initial, χ 0): c (controllable) -> qj, π̃ 0.5;  n -> q0, π̃ 0.45
    qj (χ -c0):        r -> g1, π̃ 0.95 p;  u -> q0, π̃ 0.95 (1 - p)
    g1..gK (χ 1):      g -> next (gK -> q0), π̃ 0.95
    c0 is set so that μ*(qj) = offset (offset >= 0 keeps c enabled; μ(q0) then solves exactly)."""
    theta = 0.05
    events = [Event("c", True), Event("n", False), Event("r", False), Event("u", False), Event("g", False)]
    # μ_G1 with μ_q0 = x; μ_q0 = 0.45 μ_q0 + 0.5 μ_j (c enabled when offset >= 0) => μ_q0 = μ_j/0.55 · 0.5
    mu_j = offset
    mu_0 = 0.5 * mu_j / 0.55 if offset >= 0 else 0.0
    mu_g = (1 - 0.95**chain) / 0.05 + 0.95**chain * mu_0
    c0 = -(mu_j - 0.95 * p * mu_g - 0.95 * (1 - p) * mu_0)
    chi = -c0
    states = [State("q0", 0.0), State("qj", chi)] + [State(f"g{k}", 1.0) for k in range(1, chain + 1)]
    tr = [("q0", "c", "qj", 0.5), ("q0", "n", "q0", 0.45)]
    tr += [("qj", "r", "g1", 0.95 * p), ("qj", "u", "q0", 0.95 * (1 - p))]
    for k in range(1, chain + 1):
        tr.append((f"g{k}", "g", f"g{k + 1}" if k < chain else "q0", 0.95))
    plant = Plant.build("rare", states, events, "q0", tr, theta)
    return plant, plant.nominal_pi_tilde()
