"""μ of many robots at once: one stacked LAPACK call for every robot with new counts.

A shard publishes μ for each robot whose counts changed, every tick. Solved one by one, each μ
pays numpy's and LAPACK's fixed cost per call; stacked, R robots cost one call on an R×n×n array,
a few µs per robot for the Pioneer plant. The results are the same bits as the per-robot solve:
- Π is built by `np.bincount` over the plant's defined (state, event) pairs in the same order for
  every robot, so each cell adds the same numbers in the same order. A pair a policy disables is
  added as 0.0 instead of being left out, and x + 0.0 is x exactly;
- `np.linalg.solve` on a stack solves each matrix on its own with the same LAPACK routine (gesv).
`EstimatorCore` uses this for its single-robot and fleet estimates too, so that a replay and a
batched shard publish the same μ; `tests/unit/test_batch.py` compares them with
`estimator.measure.measure_of` bit for bit.

The batched open-loop π̃ (`plain_pi_tilde`) covers the common case, a row never censored, where
the estimate is the frequency n_ij / N_i scaled by 1 − θ_i: the same elementwise operations as
`EstimatorCore._estimate`, on a stack. Rows observed under a policy that disabled some of their
events need the iterative MLE of `estimator.censored`, one robot at a time.

The other way round, a shard counts each robot's events of one tick, mostly one or two: below
`SMALL_BATCH` events the counts, the stopping rules and the drift detector take them one by one in
Python, since numpy's fixed cost per call (a microsecond or more, tens of calls) is then the larger.
Both paths give the same state, whatever the batching (`tests/unit/test_stopping.py`, `test_drift.py`, `test_shard.py`).
"""

from __future__ import annotations

import numpy as np

from estimator.measure import BATCH_MAX_STATES, measure_of
from protocol.errors import SolverError
from protocol.plant import Plant

SMALL_BATCH = 8  # batches of at most this many events are taken element by element


def stacked_measures(plant: Plant, pi_tildes: np.ndarray, enabled: np.ndarray | None = None) -> np.ndarray:
    """μ of each of `pi_tildes` (R×n×m) → R×n; `enabled` (R×n×m, optional) masks off, per robot, the
    pairs its policy disables. Above `BATCH_MAX_STATES` states, each is solved by `measure_of`."""
    n, count = plant.n_states, len(pi_tildes)
    if n > BATCH_MAX_STATES:
        masks = [None] * count if enabled is None else list(enabled)
        return np.array([measure_of(plant, p, mask) for p, mask in zip(pi_tildes, masks, strict=True)])
    rows, events = np.nonzero(plant.defined)
    weights = pi_tildes[:, rows, events]
    if enabled is not None:
        weights = np.where(enabled[:, rows, events], weights, 0.0)
    cells = (np.arange(count)[:, None] * (n * n) + (rows * n + plant.delta[rows, events])[None, :]).ravel()
    pi = np.bincount(cells, weights=weights.ravel(), minlength=count * n * n).reshape(count, n, n)
    if count and float(pi.sum(axis=2).max()) >= 1.0:
        raise SolverError("a row of Π sums to 1 or more (θ > 0 is needed); the measure does not exist")
    chi = np.broadcast_to(np.asarray(plant.chi, dtype=float)[None, :, None], (count, n, 1))
    return np.linalg.solve(np.eye(n)[None] - pi, chi)[..., 0]


def plain_pi_tilde(plant: Plant, counts: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """π̃ of robots none of whose rows was ever censored, from their counts (R×n×m): frequencies
    scaled by 1 − θ, the prior in rows never visited. A visited row is divided by its visits as
    `EstimatorCore._estimate` divides it (an unvisited one by 1, then replaced): the same bits."""
    visits = counts.sum(axis=2)
    pi_tilde = counts / np.maximum(visits, 1)[..., None]
    pi_tilde *= (1.0 - plant.theta)[None, :, None]
    robots, states = np.nonzero(visits == 0)
    pi_tilde[robots, states] = prior[states]
    return pi_tilde
