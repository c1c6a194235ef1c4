"""The anytime-valid supervisor: a policy whose every disable is right, at once over the whole run, with
probability at least the confidence asked for.

Its input is the box of `estimator.anytime`: bounds on π̃ that hold at every event of the run
together with probability 1 − α, read as often as one likes. Over that box, `supervisor.robust`
gives the range [μ*_lo, μ*_hi] of the optimal measure. The rule, per state q_j and for every
controllable event into it:
- **disable** once μ*_hi_j < 0: every plant in the box makes q_j bad;
- **re-enable** once μ*_lo_j ≥ 0: every plant in the box makes q_j good;
- otherwise keep the decision in force, except when the evidence has been **renewed**: a drift
  alarm restarted q_j's own row, so its old visits no longer describe it. Then a disable into q_j
  stands only while the fresh evidence still makes it sure. (An alarm on another row does not
  drop it: the rule's bounds take the other row's fresh evidence anyway, and re-enable once
  they are sure of it.)
Nothing is disabled without evidence: like the initial policy, "enabled" is the state of not
knowing, and an element the data cannot identify (disabled throughout, or a row seen only under
disjoint enabled sets) enters with its whole range, the worst case.

So if the true Π̃ stays in the box, which it does with probability 1 − α over the run, no disable
is ever wrong, and neither is a re-enable made because μ*_lo_j ≥ 0: the guarantee is for the
sequence of decisions, not for one look. A disable dropped on renewal returns to not knowing; it
claims nothing. We chose this over an e-process on the sign of each μ_j and over α-spending across
looks: μ_j depends on every row, so a test per state would need its own budget and a model of the
others, and spending α over looks shrinks each look's share as the run grows, where a confidence
sequence pays only log log of the visits. The box also answers every state's question at once.
"""

from __future__ import annotations

import numpy as np

from estimator.anytime import row_bounds
from protocol.plant import Plant
from supervisor.optimal import TIE_TOL
from supervisor.robust import lower_bound, upper_bound


def anytime_policy(
    plant: Plant, lo: np.ndarray, hi: np.ndarray, previous: np.ndarray, renewed: np.ndarray | bool = False
) -> np.ndarray:
    """The disabled mask (..., n, m) that the rule above keeps, from the boxes [lo, hi] of π̃ (..., n, m),
    the mask in force and the states whose rows were renewed since it ((..., n), or one bool for all)."""
    candidates = plant.defined & plant.controllable[None, :]
    targets = np.where(plant.defined, plant.delta, 0)
    into = candidates[..., None] & (targets[..., None] == np.arange(plant.n_states))  # (n, m, n): (i, e) leads to j
    previous = np.asarray(previous, dtype=bool) & candidates
    sure_negative = (upper_bound(plant, lo, hi, watch=into.any(axis=(0, 1))) < -TIE_TOL)[..., targets] & candidates
    disabled = previous | sure_negative
    held = (previous[..., None] & into).any(axis=(-3, -2))  # (..., n): states with a disable in force
    if held.any():
        sure_good = (lower_bound(plant, lo, hi, watch=held) >= -TIE_TOL)[..., targets]
        disabled &= ~sure_good
    renewed = np.broadcast_to(np.asarray(renewed, dtype=bool), (*previous.shape[:-2], plant.n_states))
    return np.where(renewed[..., targets] & candidates, disabled & sure_negative, disabled)


def decide(
    plant: Plant,
    evidence: np.ndarray,
    segments: np.ndarray,
    previous: np.ndarray,
    previous_segments: np.ndarray | None,
    alpha: float,
) -> np.ndarray:
    """The rule from the estimator's evidence (..., n, m) and segment numbers (..., n): the boxes at
    level 1 − α, then `anytime_policy`, with the rows renewed whose segment number rose since
    `previous_segments` (those of the decision that gave `previous`)."""
    lo, hi = row_bounds(plant, evidence, segments, alpha)
    renewed = False if previous_segments is None else np.asarray(segments) > previous_segments
    return anytime_policy(plant, lo, hi, previous, renewed)
