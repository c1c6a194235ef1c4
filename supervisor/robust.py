"""The optimal measure over a box of Π̃: the lowest and highest μ* that any Π̃ in the box can give.

The Fu–Ray–Lagoa supervisor's measure μ* is the fixed point of the Bellman equation

    μ_i = χ_i + Σ_e π̃_ie g_e(μ_δ(i,e)),    g_e(x) = max(x, 0) if e is controllable, else x,

since disabling a controllable event into a state of negative measure removes its term. Let every
row of Π̃ range over a box ∩ {Σ_e π̃_ie = 1 − θ_i} (the boxes of `estimator.anytime`). Taking the
best row in each state gives an operator that is monotone and contracts by 1 − θ_min, as the
equation does; its fixed point μ_hi bounds μ* of every Π̃ in the box from above, by induction on
the iterates. The worst row gives μ_lo, a bound from below, and both are attained by some Π̃ of
the box (the rows' choices are independent, "rectangular", so the worst row of each state is a
consistent worst plant). So if the true Π̃ lies in the box, μ*_j ∈ [μ_lo_j, μ_hi_j] for every j.

Both are computed exactly, by policy iteration on finitely many choices: a row's best (or worst)
point in a box is a vertex, found greedily by filling the events of the highest (lowest) value
first, and each evaluation is one linear solve.
- μ_hi: the supervisor and the row both maximise; policy iteration raises μ until the choices
  repeat.
- μ_lo: the row minimises and the supervisor maximises (a game); Hoffman–Karp iteration fixes the
  rows, answers with the optimal supervisor for them (the Fu–Ray–Lagoa iteration), and lets the
  rows answer that, lowering μ until it stops.
Everything takes a leading batch axis, so that many boxes (seeds, robots) cost one pass.
"""

from __future__ import annotations

import functools

import numpy as np

from protocol.errors import SolverError
from protocol.plant import Plant
from supervisor.optimal import TIE_TOL

MAX_ROUNDS = 200  # policy-iteration rounds; each strictly improves, and there are finitely many choices
STALL = 1e-13  # a round that moves μ by less than this has converged


class Box:
    """A plant's structure, as arrays the iterations reuse. A row's defined events sit in its first
    `width` slots (the rest are padding, whose bounds are [0, 0]), so a row's work is over its few
    events, not all m."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        n = plant.n_states
        self.width = max(int(plant.defined.sum(axis=1).max(initial=0)), 1)
        self.slots = np.zeros((n, self.width), dtype=np.int64)  # per row, its events' indices, padded with 0
        self.used = np.zeros((n, self.width), dtype=bool)
        for i in range(n):
            events = np.flatnonzero(plant.defined[i])
            self.slots[i, : len(events)], self.used[i, : len(events)] = events, True
        rows = np.arange(n)[:, None]
        self.targets = np.where(self.used, plant.delta[rows, self.slots], 0)
        self.controllable = self.used & plant.controllable[self.slots]
        self.cells = (rows * n + self.targets).ravel()  # where each slot's π̃ lands in the flat Π
        self.total = np.where(plant.defined.any(axis=1), 1.0 - plant.theta, 0.0)  # each row's mass

    @property
    def entered(self) -> np.ndarray:
        """(n,) bool: the states that some controllable event enters."""
        return np.bincount(self.targets[self.controllable], minlength=self.plant.n_states) > 0

    def compact(self, full: np.ndarray) -> np.ndarray:
        """(..., n, m) → (..., n, width): the row's defined events only, padding 0."""
        return np.where(
            self.used,
            np.take_along_axis(full, np.broadcast_to(self.slots, (*full.shape[:-1], self.width)), axis=-1),
            0.0,
        )

    def disabled_by(self, mu: np.ndarray) -> np.ndarray:
        """(..., n, width): the controllable events whose target's measure is negative."""
        return self.controllable & (mu[..., self.targets] < -TIE_TOL)

    def values(self, mu: np.ndarray) -> np.ndarray:
        """(..., n, width): what each event is worth to its row, the target's μ, or 0 if the supervisor disables it."""
        return np.where(self.disabled_by(mu) | ~self.used, 0.0, mu[..., self.targets])

    def vertex(self, lo: np.ndarray, hi: np.ndarray, values: np.ndarray, best: bool) -> np.ndarray:
        """Per row, the point of the box with the row's mass that maximises (or minimises) Σ π̃·value:
        every event at its lower end, then the rest of the mass to the events in order of value."""
        order = np.argsort(-values if best else values, axis=-1, kind="stable")
        room = np.maximum(self.total - lo.sum(axis=-1), 0.0)[..., None]
        cap = np.take_along_axis(hi - lo, order, axis=-1)
        before = np.cumsum(cap, axis=-1) - cap
        point = lo.copy()
        np.put_along_axis(
            point, order, np.take_along_axis(lo, order, axis=-1) + np.clip(room - before, 0.0, cap), axis=-1
        )
        return point

    def system(self, pi_tilde: np.ndarray, disabled: np.ndarray) -> np.ndarray:
        """I − Π (..., n, n) for each compact Π̃ of the batch under its disabled set."""
        n = self.plant.n_states
        kept = np.where(disabled, 0.0, pi_tilde).reshape(-1, self.cells.size)
        batch = kept.shape[0]
        cells = (np.arange(batch)[:, None] * (n * n) + self.cells[None, :]).ravel()
        flat = np.bincount(cells, weights=kept.ravel(), minlength=batch * n * n)  # events into one target add
        return (np.eye(n) - flat.reshape(batch, n, n)).reshape(*pi_tilde.shape[:-2], n, n)

    def solve(self, pi_tilde: np.ndarray, disabled: np.ndarray) -> np.ndarray:
        """μ = (I − Π)⁻¹χ for each compact Π̃ of the batch under its disabled set."""
        system = self.system(pi_tilde, disabled)
        chi = np.broadcast_to(self.plant.chi, system.shape[:-1])[..., None]
        try:
            return np.linalg.solve(system, chi)[..., 0]
        except np.linalg.LinAlgError as exc:
            raise SolverError(f"I − Π is singular for a Π̃ of the box: {exc}") from exc

    def optimal(self, pi_tilde: np.ndarray) -> np.ndarray:
        """μ* of each compact Π̃ of the batch (see `optimal_with_reach`)."""
        return self.optimal_with_reach(pi_tilde)[0]

    def optimal_with_reach(self, pi_tilde: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(μ*, R) of each compact Π̃ of the batch, R = (I − Π_π*)⁻¹ (..., n, n) under the optimal
        policy: the Fu–Ray–Lagoa iteration, from nothing disabled, each round inverting I − Π once
        and applying it to χ, for the members of the batch whose disabled set still changes. It
        settles in n + 1 rounds, except where a state's μ sits at the tie tolerance and its own
        controllable self-loop flips in and out (μ then moves by less than the tolerance); as
        `synthesize` stops on a repeated set, this stops after 2n + 4 rounds."""
        n = self.plant.n_states
        flat = pi_tilde.reshape(-1, *pi_tilde.shape[-2:])
        mu, reach = np.empty((flat.shape[0], n)), np.empty((flat.shape[0], n, n))
        active, disabled = np.arange(flat.shape[0]), np.zeros(flat.shape, dtype=bool)
        for _ in range(2 * n + 4):
            try:
                reach[active] = np.linalg.inv(self.system(flat[active], disabled))
            except np.linalg.LinAlgError as exc:
                raise SolverError(f"I − Π is singular for a Π̃ of the box: {exc}") from exc
            mu[active] = reach[active] @ self.plant.chi
            proposal = self.disabled_by(mu[active])
            moving = (proposal != disabled).any(axis=(1, 2))
            if not moving.any():
                break
            active, disabled = active[moving], proposal[moving]
        return mu.reshape(*pi_tilde.shape[:-2], n), reach.reshape(*pi_tilde.shape[:-2], n, n)

    @functools.cached_property
    def depends(self) -> np.ndarray:
        """(n, n) bool: [j, i] if q_i can be reached from q_j along defined events (q_j itself too),
        so that μ_j may depend on row i under some policy."""
        step = np.zeros((self.plant.n_states,) * 2, dtype=bool)
        step[np.nonzero(self.used)[0], self.targets[self.used]] = True
        closure = step | np.eye(self.plant.n_states, dtype=bool)
        while not np.array_equal(more := closure | (closure.astype(int) @ closure.astype(int) > 0), closure):
            closure = more
        return closure


@functools.lru_cache(maxsize=16)
def box_of(plant: Plant) -> Box:
    """The plant's `Box`, built once (plants are immutable)."""
    return Box(plant)


def measure_bounds(plant: Plant, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(μ*_lo, μ*_hi), each (..., n): the optimal measure's range over the boxes [lo, hi] of π̃ (..., n, m)."""
    return lower_bound(plant, lo, hi), upper_bound(plant, lo, hi)


def box_verdicts(
    plant: Plant, lo: np.ndarray, hi: np.ndarray, held: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(sure_negative, sure_nonnegative), each (..., n), for `supervisor.anytime.anytime_policy`: the
    states that a controllable event enters whose μ*_hi < 0 (every plant of the boxes makes them
    bad), and those whose μ*_lo ≥ 0, asked only of the states `held` (..., n) if given (those with a
    disable in force; the others' answer changes nothing)."""
    entered = box_of(plant).entered
    negative = (upper_bound(plant, lo, hi, watch=entered) < -TIE_TOL) & entered
    watch = entered if held is None else np.asarray(held, dtype=bool) & entered
    if not watch.any():
        return negative, np.zeros_like(negative)
    asked = np.asarray(watch.reshape(-1, plant.n_states).any(axis=0))  # (n,): watched in some member
    return negative, (lower_bound(plant, lo, hi, watch=asked) >= -TIE_TOL) & watch


def upper_bound(plant: Plant, lo: np.ndarray, hi: np.ndarray, watch: np.ndarray | None = None) -> np.ndarray:
    """μ*_hi (..., n). With `watch` (a mask of states, (n,) or like the result), only whether the
    watched states are surely negative is wanted: the iteration stops once each is seen to be ≥ 0,
    and what it returns is still a lower bound of μ*_hi, so never wrongly sure."""
    box, lo, hi = _compact(plant, lo, hi)
    return _highest(box, lo, hi, _start(box, lo, hi), watch)


def lower_bound(plant: Plant, lo: np.ndarray, hi: np.ndarray, watch: np.ndarray | None = None) -> np.ndarray:
    """μ*_lo (..., n); with `watch`, it stops once each watched state is seen to be < 0 (an upper
    bound of μ*_lo, so never wrongly sure either)."""
    box, lo, hi = _compact(plant, lo, hi)
    return _lowest(box, lo, hi, _start(box, lo, hi), watch)


def _compact(plant: Plant, lo: np.ndarray, hi: np.ndarray) -> tuple[Box, np.ndarray, np.ndarray]:
    box = box_of(plant)
    return box, box.compact(np.asarray(lo, dtype=float)), box.compact(np.asarray(hi, dtype=float))


def _start(box: Box, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """μ* at a point of the box: where both iterations begin."""
    return box.optimal(box.vertex(lo, hi, np.zeros(lo.shape), best=True))


def _highest(box: Box, lo: np.ndarray, hi: np.ndarray, mu: np.ndarray, watch: np.ndarray | None) -> np.ndarray:
    """Policy iteration with the row and the supervisor both maximising: μ rises until it stops, or
    until every watched state is at least 0 (then none is surely negative)."""
    for _ in range(MAX_ROUNDS):
        if watch is not None and (mu >= -TIE_TOL)[..., watch].all():
            return mu
        rows = box.vertex(lo, hi, box.values(mu), best=True)
        new = box.solve(rows, box.disabled_by(mu))
        if (new - mu).max(initial=0.0) <= STALL:
            return np.maximum(new, mu)
        mu = new
    raise SolverError("the upper bound of μ* did not converge")


def _lowest(box: Box, lo: np.ndarray, hi: np.ndarray, mu: np.ndarray, watch: np.ndarray | None) -> np.ndarray:
    """Hoffman–Karp: the rows minimise against the optimal supervisor's answer, until μ stops falling,
    or until every watched state is below 0 (then none is surely non-negative)."""
    for _ in range(MAX_ROUNDS):
        if watch is not None and (mu < -TIE_TOL)[..., watch].all():
            return mu
        new = box.optimal(box.vertex(lo, hi, box.values(mu), best=False))
        if (mu - new).max(initial=0.0) <= STALL:
            return np.minimum(new, mu)
        mu = new
    raise SolverError("the lower bound of μ* did not converge")
