"""Open-loop event probabilities from events observed under changing policies.

Under a policy that disables the events D at state q_i, an enabled event e is seen with
probability p_e / Σ_{f∉D} p_f: the open-loop row, conditioned on "not disabled". Counting those
events naively biases Π̃ toward the enabled ones, and the policy built on it can oscillate.

With observations grouped by the enabled set S_k they happened under (counts n_ke), the
log-likelihood Σ_k Σ_{e∈S_k} n_ke log(p_e / Σ_{f∈S_k} p_f) is a Luce choice model. Its maximum is
reached by the minorise–maximise iteration (Hunter 2004, Ann. Statist. 32)

    p_e ← W_e / Σ_k N_k [e ∈ S_k] / Σ_{f∈S_k} p_f,    W_e = Σ_k n_ke,  N_k = Σ_e n_ke,

which raises the likelihood at every step. A row seen under one enabled set only is the plain
frequency n/N, so the paper's estimator is the special case with no supervision. An event that
was disabled in every group with data cannot be identified: it keeps probability 0 and is
reported in `unidentified`.
"""

from __future__ import annotations

import numpy as np

MAX_ITERATIONS = 500
TOLERANCE = 1e-12


def open_loop_row(enabled: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MLE of one row. `enabled` and `counts` are k×m (one line per group); returns (p, unidentified)."""
    enabled = np.asarray(enabled, dtype=bool)
    counts = np.asarray(counts, dtype=float)
    totals = counts.sum(axis=1)
    keep = totals > 0
    enabled, counts, totals = enabled[keep], counts[keep], totals[keep]
    m = counts.shape[1]
    if len(counts) == 0:
        return np.zeros(m), np.zeros(m, dtype=bool)
    seen_enabled = enabled.any(axis=0)
    wins = counts.sum(axis=0)
    if len(counts) == 1 or (enabled == enabled[0]).all():
        return wins / wins.sum(), np.logical_not(seen_enabled)
    p = np.where(seen_enabled, (wins + 1.0) / (wins + 1.0).sum(), 0.0)
    for _ in range(MAX_ITERATIONS):
        mass = (enabled * p).sum(axis=1)
        exposure = (enabled * (totals / mass)[:, None]).sum(axis=0)
        new = np.divide(wins, exposure, out=np.zeros(m), where=exposure > 0)
        new /= new.sum()
        if np.abs(new - p).max() < TOLERANCE:
            p = new
            break
        p = new
    return p, np.logical_not(seen_enabled)
