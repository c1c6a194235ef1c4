"""Anytime-valid bounds on Π̃: boxes that hold at every event of a run at once, however often they are read.

A supervisor that re-tests its estimate every few events and acts on the first look that clears a
95 % bar is wrong far more often than 5 % over a run: every look is a fresh chance to cross. What it
needs is a **confidence sequence**: bounds that contain the truth at every time simultaneously
with probability 1 − α (Howard, Ramdas, McAuliffe & Sekhon, Ann. Statist. 2021). Reading them after
every event, or stopping on them, costs nothing more. These boxes are finite-sample valid; the
supervisor no longer decides on them (`supervisor.targeted` tests each state's sign directly, 3.8
times sooner on the q16 ramp), and they stay as the benchmarks' baseline. `check_evidence` is what the supervisor
service still uses from here.

Per element we use Robbins' mixture (1970): with k occurrences of event e in N visits and the
Jeffreys prior Beta(½, ½), the ratio

    M_N(p) = B(k + ½, N − k + ½) / B(½, ½) / (p^k (1 − p)^(N − k))

is a nonnegative martingale with mean 1 when p is the truth, so by Ville's inequality it ever
exceeds 1/δ with probability at most δ. The set {p : M_N(p) < 1/δ} is an interval that always
contains k/N; we find its ends by Newton's method from outside, so they only err wide.

The budget α is spent as a sum, so that every bound of a run holds together with probability 1 − α:
- over the rows that have something to estimate (two or more defined events), equally;
- within a row, over its events (Bonferroni); a row of two events needs one bound, since its two
  probabilities are complementary;
- over the row's segments (`estimator.drift`: the visits since its last drift alarm), the r-th
  getting 1/(r(r + 1)) of the row's share, which sums to 1 over every segment there could be.
A segment's visits are independent draws of the row if the plant did not change within it; after
an alarm the row starts again from its fresh visits alone (a visit at a stopping time and after
it are still draws of the row, so the bound of the new segment is valid too). Only uncensored
visits (nothing disabled at that state) count: under a policy an observation says nothing about
the disabled events, and leaving visits out by a rule fixed before they happen keeps the rest
independent draws.

A row without evidence is the whole simplex: every element in [0, 1]. So an event disabled
throughout, or a row seen only under disjoint enabled sets, is bounded by its worst case, never by
a guess.
"""

from __future__ import annotations

import numpy as np
from scipy.special import betaln

from protocol.errors import InputError, Reason, Rejected
from protocol.plant import Plant

PRIOR = 0.5  # Jeffreys: the mixture's Beta(½, ½)
NEWTON_STEPS = 8  # each end to 10⁻¹⁵ (the steps approach it from outside)
ROUNDING = 1e-12  # and then this much wider, so that rounding cannot take an end inside


def log_mixture(successes: np.ndarray, trials: np.ndarray) -> np.ndarray:
    """log of the Beta(½, ½) mixture's marginal likelihood, log B(k + ½, N − k + ½) − log B(½, ½)."""
    return betaln(successes + PRIOR, trials - successes + PRIOR) - betaln(PRIOR, PRIOR)


def bernoulli_bounds(
    successes: np.ndarray, trials: np.ndarray, log_inverse_delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): Robbins' mixture confidence sequence for p at level 1 − δ, elementwise (any shape).

    The set is {p : k log p + (N − k) log(1 − p) > log M(k, N) − log(1/δ)}: a level set of a concave
    log-likelihood with its top at k/N. The upper end for p is one minus the lower end for 1 − p."""
    k, n = np.broadcast_arrays(np.asarray(successes, dtype=float), np.asarray(trials, dtype=float))
    level = log_mixture(k, n) - np.asarray(log_inverse_delta, dtype=float)
    lo, hi = _lower_end(k, n, level), 1.0 - _lower_end(n - k, n, level)
    return np.clip(lo - ROUNDING, 0.0, 1.0), np.clip(hi + ROUNDING, 0.0, 1.0)


def _lower_end(k: np.ndarray, n: np.ndarray, level: np.ndarray) -> np.ndarray:
    """The lower end of {p : k log p + (n − k) log(1 − p) > level}, by Newton's method in u = log p.

    The log-likelihood is concave in u, so from a start below the end every Newton step stays below
    it and approaches it monotonically: whatever the number of steps, the bound is on the safe side.
    The start u₀ = level/k − 1 is below the end, since the log-likelihood is at most k·u there."""
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.minimum(level / k - 1.0, -1e-12)
        for _ in range(NEWTON_STEPS):
            p = np.exp(u)
            loglik = k * u + (n - k) * np.log1p(-p)
            slope = k - (n - k) * p / (1.0 - p)
            u = np.minimum(u + (level - loglik) / slope, np.log(np.maximum(k / n, 1e-300)))
        return np.where(k > 0, np.exp(u), 0.0)


def log_inverse_deltas(plant: Plant, segments: np.ndarray, alpha: float) -> np.ndarray:
    """(..., n) log(1/δ) per row for each element's bound: α shared over the uncertain rows, their
    events and their segments (see the module's docstring)."""
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha must lie in (0, 1), got {alpha}")
    events = plant.defined.sum(axis=1)
    uncertain = int((events >= 2).sum())
    per_row = np.where(events == 2, 1, events).astype(float)  # bounds per row: two complementary events need one
    r = np.asarray(segments, dtype=float)
    return np.log(max(uncertain, 1) * per_row * r * (r + 1.0) / alpha)


def row_bounds(plant: Plant, evidence: np.ndarray, segments: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of π̃, shaped like `evidence` (..., n, m): the boxes that contain the true π̃ at every
    time of the run, all at once, with probability at least 1 − α.

    `evidence` holds the counts of each row's current segment and `segments` their numbers (...,
    n), as `estimator.drift.DriftDetector` keeps them. Undefined elements are [0, 0]; a row with
    one defined event is known exactly. Only the uncertain elements are computed."""
    evidence = np.asarray(evidence, dtype=float)
    events = plant.defined.sum(axis=1)
    rows, cols = np.nonzero(plant.defined & (events >= 2)[:, None])
    visits = evidence.sum(axis=-1)[..., rows]
    log_delta = log_inverse_deltas(plant, segments, alpha)[..., rows]
    lo_p, hi_p = bernoulli_bounds(evidence[..., rows, cols], visits, log_delta)
    scale = 1.0 - plant.theta
    known = np.where(plant.defined & (events == 1)[:, None], scale[:, None], 0.0)
    lo, hi = np.broadcast_to(known, evidence.shape).copy(), np.broadcast_to(known, evidence.shape).copy()
    lo[..., rows, cols], hi[..., rows, cols] = lo_p * scale[rows], hi_p * scale[rows]
    return lo, hi


def check_evidence(plant: Plant, evidence: object, segments: object) -> tuple[np.ndarray, np.ndarray]:
    """Evidence and segments as a message carries them (nested lists), checked: non-negative whole
    counts, zero off δ, segments ≥ 1. Raises `Rejected("bad_field", ...)`."""
    try:
        counts = np.array(evidence, dtype=float)
        numbers = np.array(segments, dtype=float)
    except (TypeError, ValueError) as exc:
        raise Rejected(Reason.BAD_FIELD, f"evidence is not numeric ({exc})") from None
    if counts.shape != plant.delta.shape or numbers.shape != (plant.n_states,):
        raise Rejected(Reason.BAD_FIELD, f"evidence {counts.shape} / segments {numbers.shape} do not fit the plant")
    if not (np.isfinite(counts).all() and (counts >= 0).all() and (counts == np.round(counts)).all()):
        raise Rejected(Reason.BAD_FIELD, "evidence must hold non-negative whole counts")
    if (counts[~plant.defined] != 0).any() or not (numbers >= 1).all() or (numbers != np.round(numbers)).any():
        raise Rejected(Reason.BAD_FIELD, "evidence off the plant's transitions, or a segment number below 1")
    return counts, numbers
