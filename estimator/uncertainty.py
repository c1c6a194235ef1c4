"""Uncertainty on Π̃ and μ from a posterior summarised per row as a Dirichlet (mean p̂_i, total Σα_i).

Every estimator mode reduces to that summary: Σα is the row's effective number of visits plus the
prior's α₀·m_i, so that the Beta marginal's spread is the estimate's sampling spread (the cumulative
mode's is N_i, the forgetting and particle modes' the effective sample size of their weighted
averages, `Mode.concentration`). From it:
- per-element intervals on π̃: the Jeffreys interval of the element, the quantiles of
  Beta(x + ½, N − x + ½) with N the effective visits and x = p̂·N its effective count, whose
  coverage is close to its level for every p (Brown, Cai & DasGupta 2001); with Brown et al.'s
  correction at the edges, an event never observed has lower end 0 (so a transition of π̃ = 0 is
  covered) and an event observed at every visit upper end 1;
- intervals on μ, from μ of `draws` Dirichlet draws of Π̃ (seeded);
- the draws themselves, which the confidence-aware supervisor uses.
"""

from __future__ import annotations

import numpy as np
from scipy.special import betaincinv  # Beta quantiles: the ufunc, without scipy.stats' overhead

from estimator.measure import measures
from estimator.modes import PRIOR
from protocol.plant import Plant


def dirichlet_draws(
    plant: Plant, mean_pi_tilde: np.ndarray, concentration: np.ndarray, rng: np.random.Generator, draws: int
) -> np.ndarray:
    """draws×n×m samples of π̃: per row a Dirichlet with the estimate as mean and Σα = concentration,
    drawn as normalised Gammas, every row in one call (row by row it cost 2–3 ms, on the hot path)."""
    scale = (1.0 - plant.theta)[:, None]
    p = mean_pi_tilde / scale
    rows, cols = np.nonzero(plant.defined & (p > 0))
    out = np.zeros((draws, *plant.delta.shape))
    alpha = np.maximum(p[rows, cols] * np.maximum(concentration[rows], 1e-3), 1e-6)
    gammas = rng.gamma(alpha, size=(draws, len(rows)))
    row_of = np.zeros((len(rows), plant.n_states))
    row_of[np.arange(len(rows)), rows] = 1.0
    totals = gammas @ row_of  # draws × n: each row's sum
    out[:, rows, cols] = gammas / np.maximum(totals[:, rows], 1e-300)
    return out * scale[None]


def pi_tilde_intervals(
    plant: Plant, mean_pi_tilde: np.ndarray, concentration: np.ndarray, level: float, observed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-element Jeffreys intervals on π̃ from the row summaries; `observed` (n×m) marks the events
    seen at least once (default: every one with p̂ > 0). An event never seen has lower end 0, an
    event that is the only one seen in its row upper end 1 − θ, and a row's only event is exact."""
    scale = (1.0 - plant.theta)[:, None]
    rows, cols = np.nonzero(plant.defined)  # only defined elements: the inverse Beta is the costly part
    p = np.clip(mean_pi_tilde[rows, cols] / scale[rows, 0], 0.0, 1.0)
    visits = np.maximum(concentration[rows] - PRIOR * plant.defined.sum(axis=1)[rows], 0.0)
    x = p * visits
    a, b = x + PRIOR, visits - x + PRIOR
    seen = np.where(plant.defined, mean_pi_tilde > 0, False) if observed is None else np.asarray(observed, dtype=bool)
    seen = seen & plant.defined
    alone = seen[rows, cols] & (seen.sum(axis=1)[rows] == 1)  # the only event seen at its state
    only = plant.defined.sum(axis=1)[rows] == 1
    lower = np.where(seen[rows, cols], betaincinv(a, b, (1 - level) / 2), 0.0)
    upper = np.where(alone, 1.0, betaincinv(a, b, (1 + level) / 2))
    lo, hi = np.zeros(plant.delta.shape), np.zeros(plant.delta.shape)
    lo[rows, cols] = np.where(only, 1.0, lower) * scale[rows, 0]
    hi[rows, cols] = np.where(only, 1.0, upper) * scale[rows, 0]
    return lo, hi


def mu_intervals(
    plant: Plant, draws: np.ndarray, level: float, enabled: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    mus = measures(plant, draws, enabled)
    return np.quantile(mus, (1 - level) / 2, axis=0), np.quantile(mus, (1 + level) / 2, axis=0)
