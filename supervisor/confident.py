"""The per-look supervisor of before: change a decision only when the estimate is sure of it, at this look.

It bounds each look's error, not the run's: re-tested every few events, it disables on noise
(`python -m tests.benchmarks --only decisions` counts how often). The service runs
`supervisor.anytime` instead; this rule stays for the physics loop and as the benchmarks' baseline.

`synthesize` on the posterior-mean Π̃ proposes a policy. Every decision that differs from the one in
force is then checked against the posterior: with μ computed under the proposal for each draw of
Π̃ from the estimator's posterior, disabling an event into q_j needs P(μ_j < 0) ≥ `confidence`, and
re-enabling one needs P(μ_j ≥ 0) ≥ `confidence`. Unsure decisions keep their current value. While
μ_j sits near 0 its posterior straddles 0, so nothing changes; once the estimate has moved clearly
past the boundary, the swap happens.
"""

from __future__ import annotations

import numpy as np

from estimator.measure import measures
from protocol.plant import Plant
from supervisor.optimal import synthesize


def confident_policy(
    plant: Plant, mean_pi_tilde: np.ndarray, draws: np.ndarray, previous: np.ndarray, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """(disabled mask, P(μ < 0) per state under the proposal) from the posterior mean and draws (S×n×m)."""
    proposal = synthesize(plant, mean_pi_tilde).disabled
    changed = proposal != previous
    if not changed.any():
        return previous, np.zeros(plant.n_states)
    mus = measures(plant, draws, ~proposal)
    p_negative = (mus < 0).mean(axis=0)
    targets = np.where(plant.defined, plant.delta, 0)
    disabled = previous.copy()
    disabled[changed & proposal & (p_negative[targets] >= confidence)] = True
    disabled[changed & ~proposal & (1.0 - p_negative[targets] >= confidence)] = False
    return disabled, p_negative
