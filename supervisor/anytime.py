"""The anytime-valid supervisor: a policy whose every act of disabling or re-enabling is right, at once
over the whole run, with probability at least the confidence asked for (asymptotically; see below).

For each state q_j that a controllable event enters, `supervisor.targeted` tests the sign of the
optimal measure μ*_j on the estimator's evidence, with a boundary that holds at every look of the
run. The rule, per such state and for every controllable event into it:
- **disable** once the test says μ*_j < 0;
- **re-enable** once it says μ*_j ≥ 0;
- otherwise keep the decision in force, except when the evidence has been **renewed**: a drift
  alarm restarted q_j's own row, so its old visits no longer describe it. Then a disable into q_j
  stands only while the fresh evidence still makes it sure. (An alarm on another row does not
  drop it: the test takes the other row's fresh evidence anyway, and re-enables once it is sure.)
Nothing is disabled without evidence: like the initial policy, "enabled" is the state of not
knowing, and a row that matters to μ*_j but has no visits in its segment makes the test undecided.

The guarantee, and its scope: if the plant is stationary within each segment of the drift
detector, then with probability at least 1 − α (in the Gaussian limit the test rests on) no
disable and no re-enable of the run is wrong. It counts acts, not time: a disable that was right
when made can stay in force after the plant drifts back until the evidence (or a probe) shows it,
and a drop on renewal returns to not knowing, claiming nothing. Within a segment that spans a
drift the visits mix two plants, and the guarantee says nothing there.

`anytime_policy` is the rule from any two verdicts per state; `decide` feeds it two tests, α split
between them (a union bound, so the guarantee holds for both at once):
- the targeted test, at (1 − BOX_SHARE)·α: it decides a small margin sooner, since the rows'
  errors add in quadrature, but not before every row a state reaches has 100 visits;
- the finite-sample box of `estimator.anytime` (`supervisor.robust.box_verdicts`, the rule of
  before), at BOX_SHARE·α: it decides sooner where the evidence is thin and the margin wide, as in a
  short physics mission whose q16 is very bad (`tests/unit/test_physics.py`), where the targeted
  test is still waiting for its rows' visits. On the q16 ramp it never decided first.
The box is asked only of the states the targeted test is waiting on (a row they reach has fewer
than 100 visits): everywhere else the targeted test decides first, and the box's guarantee, which
holds at every look at once, is not weakened by asking it at some looks only.
"""

from __future__ import annotations

import numpy as np

from estimator.anytime import row_bounds
from protocol.plant import Plant
from supervisor.robust import box_of, box_verdicts
from supervisor.targeted import from_evidence, log_inverse_alphas, statistic, verdicts

BOX_SHARE = 0.1  # of α, for the finite-sample box; the targeted test has the rest


def anytime_policy(
    plant: Plant,
    sure_negative: np.ndarray,
    sure_nonnegative: np.ndarray,
    previous: np.ndarray,
    renewed: np.ndarray | bool = False,
) -> np.ndarray:
    """The disabled mask (..., n, m) that the rule above keeps, from the states (..., n) proved bad and
    proved good, the mask in force and the states whose rows were renewed since it ((..., n), or one
    bool for all)."""
    candidates = plant.defined & plant.controllable[None, :]
    targets = np.where(plant.defined, plant.delta, 0)
    previous = np.asarray(previous, dtype=bool) & candidates
    bad = np.asarray(sure_negative, dtype=bool)[..., targets] & candidates
    disabled = (previous | bad) & ~np.asarray(sure_nonnegative, dtype=bool)[..., targets]
    renewed = np.broadcast_to(np.asarray(renewed, dtype=bool), (*previous.shape[:-2], plant.n_states))
    return np.where(renewed[..., targets] & candidates, disabled & bad, disabled)


def held_states(plant: Plant, previous: np.ndarray) -> np.ndarray:
    """(..., n): the states that a disable in force (`previous`, (..., n, m)) keeps the robot out of."""
    into = np.where(plant.defined, plant.delta, 0)[..., None] == np.arange(plant.n_states)
    held: np.ndarray = (np.asarray(previous, dtype=bool)[..., None] & into).any(axis=(-3, -2))
    return held


def decide(
    plant: Plant,
    evidence: np.ndarray,
    segments: np.ndarray,
    previous: np.ndarray,
    previous_segments: np.ndarray | None,
    alpha: float,
) -> np.ndarray:
    """The rule from the estimator's evidence (..., n, m) and segment numbers (..., n): the targeted
    test and the box, together at level 1 − α, then `anytime_policy`, with the rows renewed whose
    segment number rose since `previous_segments` (those of the decision that gave `previous`)."""
    level = log_inverse_alphas(plant, segments, (1.0 - BOX_SHARE) * alpha)
    mu, variance = statistic(plant, *from_evidence(plant, evidence, added=level))
    negative, nonnegative = verdicts(mu, variance, level)
    waiting = np.isinf(variance) & box_of(plant).entered  # the targeted test waits for some row's visits
    if waiting.any():
        lo, hi = row_bounds(plant, evidence, segments, BOX_SHARE * alpha)
        box_negative, box_nonnegative = box_verdicts(plant, lo, hi, held_states(plant, previous) & waiting)
        negative, nonnegative = negative | (box_negative & waiting), nonnegative | (box_nonnegative & waiting)
    renewed = False if previous_segments is None else np.asarray(segments) > previous_segments
    return anytime_policy(plant, negative, nonnegative, previous, renewed)
