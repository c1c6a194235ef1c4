"""The language measure μ = (I − Π)⁻¹ χ (seed eq. 12) and the matrix Π it needs (eq. 9).

Π is the n×n state transition cost: π_ij is the sum of π̃ over the events that lead from q_i to
q_j, so events into the same target add. Every row of Π sums to at most 1 − θ_i < 1, hence
‖Π‖∞ = 1 − θ_min and ‖(I − Π)⁻¹‖∞ ≤ 1/θ_min. That bound gives every solver here a rigorous
stopping rule: a residual r = χ − (I − Π)μ̂ guarantees ‖μ̂ − μ‖∞ ≤ ‖r‖∞ / θ_min.

Solvers, chosen by name:
- "dense": LAPACK on the dense matrix; the exact choice for small plants.
- "direct": scipy's sparse LU (SuperLU). Exact, but random sparse graphs fill in badly.
- "krylov": BiCGSTAB with the residual bound above as its stopping rule, warm-startable from a
  previous μ. If it breaks down it finishes by Richardson iteration μ ← Πμ + χ, a contraction
  with rate ‖Π‖∞, so it always returns within `tol`.
- "auto": dense up to `DENSE_MAX_STATES` states, krylov above.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from protocol.errors import SolverError
from protocol.plant import Plant

DENSE_MAX_STATES = 600
BATCH_MAX_STATES = 200  # `measures` batches draws densely up to here (64 × 200² doubles = 20 MB)
DEFAULT_TOL = 1e-10


def transition_cost_matrix(plant: Plant, pi_tilde: np.ndarray, enabled: np.ndarray | None = None) -> sp.csr_matrix:
    """Π from Π̃ by eq. 9, leaving out the (state, event) pairs that `enabled` masks off."""
    mask = plant.defined if enabled is None else plant.defined & enabled
    rows, cols = np.nonzero(mask & (pi_tilde > 0))
    return sp.csr_matrix(
        (pi_tilde[rows, cols], (rows, plant.delta[rows, cols])), shape=(plant.n_states, plant.n_states)
    )


def measures(plant: Plant, draws: np.ndarray, enabled: np.ndarray | None = None) -> np.ndarray:
    """μ for each of `draws` (S×n×m samples of Π̃) → S×n. Small plants solve all draws in one batched
    dense LAPACK call (64 draws of the Pioneer plant: under a millisecond, against 9 ms one by one)."""
    n = plant.n_states
    if n > BATCH_MAX_STATES:
        return np.array([language_measure(transition_cost_matrix(plant, d, enabled), plant.chi) for d in draws])
    mask = plant.defined if enabled is None else plant.defined & enabled
    rows, events = np.nonzero(mask)
    cells = (np.arange(len(draws))[:, None] * (n * n) + (rows * n + plant.delta[rows, events])[None, :]).ravel()
    pi = np.bincount(cells, weights=draws[:, rows, events].ravel(), minlength=len(draws) * n * n)
    pi = pi.reshape(len(draws), n, n)
    if len(draws) and float(pi.sum(axis=2).max()) >= 1.0:
        raise SolverError("a draw of Π has a row summing to 1 or more (θ > 0 is needed); the measure does not exist")
    chi = np.broadcast_to(np.asarray(plant.chi, dtype=float)[None, :, None], (len(draws), n, 1))
    return np.linalg.solve(np.eye(n)[None] - pi, chi)[..., 0]


def measure_of(
    plant: Plant, pi_tilde: np.ndarray, enabled: np.ndarray | None = None, x0: np.ndarray | None = None
) -> np.ndarray:
    """μ of one π̃: batched dense for small plants (no sparse matrix to build), the solvers otherwise."""
    if plant.n_states <= BATCH_MAX_STATES:
        return measures(plant, pi_tilde[None], enabled)[0]
    return language_measure(transition_cost_matrix(plant, pi_tilde, enabled), plant.chi, x0=x0)


def language_measure(
    pi: sp.csr_matrix, chi: np.ndarray, *, method: str = "auto", x0: np.ndarray | None = None, tol: float = DEFAULT_TOL
) -> np.ndarray:
    """μ with ‖μ − (I − Π)⁻¹χ‖∞ ≤ tol (up to rounding for the exact solvers)."""
    try:
        solve = _SOLVERS[method]
    except KeyError:
        raise SolverError(f"{method!r} is not a measure solver; choose one of {sorted(_SOLVERS)}") from None
    contraction = float(abs(pi).sum(axis=1).max()) if pi.nnz else 0.0
    if contraction >= 1.0:
        raise SolverError(
            f"‖Π‖∞ = {contraction:.6g} ≥ 1: every row of Π must sum to less than 1 (θ > 0); the measure does not exist"
        )
    return solve(pi, np.asarray(chi, dtype=float), x0, tol, 1.0 - contraction)


def _dense(pi: sp.csr_matrix, chi: np.ndarray, x0: np.ndarray | None, tol: float, theta: float) -> np.ndarray:
    return np.linalg.solve(np.eye(pi.shape[0]) - pi.toarray(), chi)


def _direct(pi: sp.csr_matrix, chi: np.ndarray, x0: np.ndarray | None, tol: float, theta: float) -> np.ndarray:
    a = (sp.identity(pi.shape[0], format="csc") - pi).tocsc()
    return np.asarray(spla.spsolve(a, chi), dtype=float)


def _auto(pi: sp.csr_matrix, chi: np.ndarray, x0: np.ndarray | None, tol: float, theta: float) -> np.ndarray:
    solver = _dense if pi.shape[0] <= DENSE_MAX_STATES else _krylov
    return solver(pi, chi, x0, tol, theta)


def _krylov(
    pi: sp.csr_matrix, chi: np.ndarray, x0: np.ndarray | None, tol: float, theta: float, max_iter: int = 500
) -> np.ndarray:
    """BiCGSTAB on (I − Π)μ = χ, stopped when ‖r‖∞ ≤ θ·tol; Richardson if it breaks down."""
    bound = theta * tol
    x = np.zeros_like(chi) if x0 is None else np.array(x0, dtype=float)
    r = chi - x + pi @ x
    r_hat = r.copy()
    p = np.zeros_like(chi)
    v = np.zeros_like(chi)
    rho = alpha = omega = 1.0
    for _ in range(max_iter):
        if _inf_norm(r) <= bound:
            return x
        rho_next = float(r_hat @ r)
        if rho_next == 0.0 or omega == 0.0:
            break
        beta = (rho_next / rho) * (alpha / omega)
        rho = rho_next
        p -= omega * v
        p *= beta
        p += r
        v = p - pi @ p
        denominator = float(r_hat @ v)
        if denominator == 0.0:
            break
        alpha = rho / denominator
        x += alpha * p
        r -= alpha * v
        if _inf_norm(r) <= bound:
            return x
        t = r - pi @ r
        tt = float(t @ t)
        omega = float(t @ r) / tt if tt > 0 else 0.0
        x += omega * r
        r -= omega * t
    return _richardson(pi, chi, x, bound, theta)


def _richardson(pi: sp.csr_matrix, chi: np.ndarray, x: np.ndarray, bound: float, theta: float) -> np.ndarray:
    r = chi - x + pi @ x
    steps = int(np.ceil(np.log(max(bound, 1e-300) / max(_inf_norm(r), 1e-300)) / np.log1p(-theta))) + 2
    for _ in range(max(steps, 1)):
        x = pi @ x + chi
    r = chi - x + pi @ x
    if not _inf_norm(r) <= bound * 1.01 + 1e-15:
        raise SolverError(f"measure solve did not reach ‖r‖∞ ≤ {bound:.3g} (got {_inf_norm(r):.3g})")
    return x


def _inf_norm(v: np.ndarray) -> float:
    return max(float(v.max()), -float(v.min())) if v.size else 0.0


_Solver = Callable[[sp.csr_matrix, np.ndarray, "np.ndarray | None", float, float], np.ndarray]
_SOLVERS: dict[str, _Solver] = {"auto": _auto, "dense": _dense, "direct": _direct, "krylov": _krylov}
SOLVERS = tuple(sorted(_SOLVERS))
