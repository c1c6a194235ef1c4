"""A targeted anytime test of the sign of each state's optimal measure μ*_j.

The supervisor needs one bit per state q_j that a controllable event enters: is μ*_j < 0 (disable
the events into q_j) or μ*_j ≥ 0 (keep them)? Bounding the whole of Π̃ first and taking the worst
plant of the box answers it, but it adds every row's error with the sign that hurts; the sampling
error of the estimate μ̂*_j adds the rows in quadrature, weighted by how much μ*_j depends on each.
This module tests the sign directly, from the evidence (the counts of each row's current segment).

**Estimate and variance (delta method).** μ̂*_j is the Fu–Ray–Lagoa optimum at the rows'
maximum-likelihood point. By the envelope theorem the optimal policy may be held fixed when a row
moves, so

    ∂μ*_j/∂π̃_ie = R_{j,i}·v_ie,    R = (I − Π_π*)⁻¹,    v_ie = μ*_δ(i,e), or 0 if e is disabled,

and with N_i visits of row i, p_i its normalised row (π̃_i = (1 − θ_i)·p_i), the variance is

    V_j = Σ_i (1 − θ_i)²·R_{j,i}²·Var_{p_i}(v_i) / N_i.

The variance takes p_i with log(1/α_j) added to each count (the rule's level, below): an event seen
never, or a few times, keeps in it the mass its upper confidence bound allows (after N visits with
none, e^(−pN) ≤ α_j gives p ≤ log(1/α_j)/N). With ½ added instead, an unseen event vanished from
the variance while the estimate stood where the event's absence put it: on a plant whose state q_j
is worth 0 only through a rare event (probability 0.01 or 0.002) into a good chain, the estimate
sat at −0.15 with a standard deviation too small by half, and 8 % of the streams disabled into q_j
at α = 0.01 (`tests/attack/test_decide_attack.py`). A frequent event's count dwarfs the added mass,
so the test's speed elsewhere is kept. A row of one event is known exactly and adds nothing.

μ*_j has a kink where it is 0: disabling the events into q_j changes the plant's own loops (on
the shipped plant, the slope of μ*(q16) in its self-loop is −1.85 with `i` enabled and −0.84
without). The gradient is taken on the side where μ̂ lies, and that is the side a test against
the other sign needs: μ̂ < 0 only where the estimate is on the negative side, and there its error
is the negative side's.

**Rows without evidence.** Any row of two or more events that q_j can reach (along defined
events, under any policy), with fewer than MIN_VISITS visits in its segment, makes V_j infinite:
nothing is decided on q_j, the worst case. The gradient alone would not do: at the point estimate
the optimal policy may cut such a row off (a row seen never, or a few times, can look bad), and
the estimate would then ignore the row it knows least. Below about 100 visits the Gaussian limit
of a row's counts is not to be trusted anyway (an event of 5 % is then expected 5 times).

**Boundary (time-uniform).** In information time I = 1/V, μ̂·I behaves as a Brownian motion with
drift μ*. Robbins' normal mixture, with the drift's mixing law N(0, 1/ρ), gives a boundary that the
path under μ*_j ≥ 0 crosses downwards, ever, with probability at most α_j:

    μ̂ < 0  and  μ̂²·I ≥ (1 + ρ/I)·(2 log(1/α_j) + log(1 + I/ρ)),

and the same with μ̂ > 0 against μ*_j < 0. For one true plant only one of the two nulls holds, so
both share α_j. The boundary is tightest where a margin of about 1/√ρ is crossed; we take
ρ = 1/MARGIN², MARGIN = 0.02: the measures of a mission plant are of order 0.1–1, and a margin much
below a few hundredths takes more visits than a run has (the crossing needs I ≈ 2 log(1/α_j)/μ*²),
while a much larger one is decided early either way, where log(1 + I/ρ) costs little.

**Budget.** α is shared equally by the tested states, and within each by the combination of
segment numbers in force: the evidence of rows in segments (r_i) is tested at the weight
Π_i w(r_i), w(1) = 1 − ε, w(r) = ε/((r − 1)r) for r ≥ 2, over the rows of two or more events. The
weights of all combinations sum to 1, and a row still in its first segment costs only 1 − ε.

**What it assumes.** The test is asymptotic, not finite-sample: the delta method and the Gaussian
limit of the counts, for a plant that is stationary within each segment (then a segment's visits
are independent draws of its row, whatever the policy did to the others). It holds at the boundary
plants of `tests/unit/test_targeted.py`, from 50 events on, and at an outside attacker's plant whose
state is worth exactly 0 through a rare event (`tests/attack/test_decide_attack.py`): the visits the
Gaussian limit needs grow as the rarest event that matters gets rarer, and the count added to the
variance is what covers that, not MIN_VISITS. A finite-sample route (universal
inference over the null {μ*_j ≥ 0}) pays a mixture's regret in every free parameter of every row;
we did not build it.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr

from protocol.errors import InputError
from protocol.plant import Plant
from supervisor.optimal import TIE_TOL
from supervisor.robust import Box, box_of

MARGIN = 0.05  # the |μ*| at which the mixture boundary is tightest: ρ = 1/MARGIN²
RHO = 1.0 / MARGIN**2
EPSILON = 0.1  # the budget's share for rows past their first segment
SMOOTHING = 0.5  # added to each count for the variance, by default (`decide` adds log(1/α_j))
MIN_VISITS = 100  # a row of two or more events with fewer visits in its segment is not known at all


def log_inverse_alphas(plant: Plant, segments: np.ndarray, alpha: float) -> np.ndarray:
    """(...,) log(1/α_j), the same for every tested state: α over the tested states and over the
    combination of segment numbers in force (`segments` (..., n))."""
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha must lie in (0, 1), got {alpha}")
    r = np.asarray(segments, dtype=float)[..., plant.defined.sum(axis=1) >= 2]
    log_weights = np.where(r <= 1, np.log1p(-EPSILON), np.log(EPSILON) - np.log(np.maximum((r - 1) * r, 1)))
    levels: np.ndarray = np.log(int(box_of(plant).entered.sum()) / alpha) - log_weights.sum(axis=-1)
    return levels


def statistic(plant: Plant, point: np.ndarray, spread: np.ndarray, visits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(μ̂*, V), each (..., n): the optimal measure at the normalised rows `point` (..., n, m) and its
    delta-method variance, from the rows `spread` (..., n, m) with `visits` (..., n) each (np.inf:
    a row known exactly). V is infinite for the states no controllable event enters (untested) and
    for those a thin row leaves undecided; μ̂* is NaN, not computed, where every tested state is so."""
    box = box_of(plant)
    tested = np.flatnonzero(box.entered)  # only these rows of R are wanted
    shape = np.shape(point)[:-1]
    point, spread = (np.asarray(x, dtype=float).reshape(-1, *plant.delta.shape) for x in (point, spread))
    visits = np.broadcast_to(np.asarray(visits, dtype=float), shape).reshape(-1, plant.n_states)
    thin = (box.depends[tested] & ((plant.defined.sum(axis=1) >= 2) & (visits < MIN_VISITS))[:, None, :]).any(-1)
    mu, variance = np.full(visits.shape, np.nan), np.full(visits.shape, np.inf)
    live = np.flatnonzero(~thin.all(axis=-1))  # members with a state to decide
    if live.size:
        mu[live], terms = _delta_method(box, point[live], spread[live], visits[live], tested)
        variance[live[:, None], tested] = np.where(thin[live], np.inf, terms)
    return mu.reshape(shape), variance.reshape(shape)


def _delta_method(
    box: Box, point: np.ndarray, spread: np.ndarray, visits: np.ndarray, tested: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(μ̂* (b, n), V (b, tested)) for a flat batch b, by the formulas of the module's docstring."""
    plant = box.plant
    mu, reach = box.optimal_with_reach(box.compact(point * (1.0 - plant.theta)[:, None]))
    values = box.values(mu)
    p = box.compact(spread)
    spread_i = np.maximum((p * values**2).sum(axis=-1) - (p * values).sum(axis=-1) ** 2, 0.0)
    weight = reach[:, tested, :] ** 2 * (spread_i * (1.0 - plant.theta) ** 2)[:, None, :]
    # a row with no visits here is either thin (its states are undecided anyway) or of one event (weight 0)
    return mu, (weight / np.where(visits > 0, visits, np.inf)[:, None, :]).sum(axis=-1)


def from_evidence(
    plant: Plant, evidence: np.ndarray, added: float | np.ndarray = SMOOTHING
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, spread, visits) of counts (..., n, m): the maximum-likelihood rows (uniform over the
    defined events where there are no visits), the rows with `added` (a number, or one per member
    (...,)) added to each count, the visits."""
    counts = np.asarray(evidence, dtype=float)
    visits = counts.sum(axis=-1)
    defined = plant.defined.astype(float)
    uniform = defined / np.maximum(defined.sum(axis=1, keepdims=True), 1.0)
    point = np.where(visits[..., None] > 0, counts / np.maximum(visits, 1.0)[..., None], uniform)
    smoothed = counts + np.asarray(added, dtype=float)[..., None, None] * defined
    spread = smoothed / np.maximum(smoothed.sum(axis=-1, keepdims=True), 1e-300)
    return point, spread, visits


def log_mixture(mu: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """log of the one-sided normal mixture against μ* ≥ 0, at the estimate μ̂ with variance V (> 0).

    In information time I = 1/V the score S = μ̂·I is a Brownian motion with drift μ*, and
    exp(λS − λ²I/2) has mean at most 1 for every λ < 0 when μ* ≥ 0. Mixed over λ with twice the
    density of N(0, 1/ρ) on λ < 0:

        M = 2·(1 + I/ρ)^(−½)·exp(S²/(2(I + ρ)))·Φ(−S/√(I + ρ)),

    a nonnegative supermartingale under the null, so it ever reaches 1/α_j with probability ≤ α_j."""
    scaled = variance * (1.0 + RHO * variance)  # (I + ρ)/I², so that S²/(I + ρ) = μ̂²/scaled
    log_m: np.ndarray = (
        np.log(2.0) - 0.5 * np.log1p(1.0 / (RHO * variance)) + mu**2 / (2.0 * scaled) + log_ndtr(-mu / np.sqrt(scaled))
    )
    return log_m


def verdicts(mu: np.ndarray, variance: np.ndarray, log_inverse_alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sure_negative, sure_nonnegative), each (..., n): the states whose mixture against μ*_j ≥ 0
    (and, mirrored, against μ*_j < 0) has reached 1/α_j. With V = 0 the sign is known exactly (ties
    count as ≥ 0); with V = ∞ nothing is known."""
    level = np.asarray(log_inverse_alpha, dtype=float)[..., None]
    uncertain = np.isfinite(variance) & (variance > 0)
    v = np.where(uncertain, variance, 1.0)
    negative = np.where(uncertain, log_mixture(mu, v) >= level, (variance == 0) & (mu < -TIE_TOL))
    nonnegative = np.where(uncertain, log_mixture(-mu, v) >= level, (variance == 0) & (mu >= -TIE_TOL))
    return negative, nonnegative
