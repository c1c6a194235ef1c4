"""The Fu–Ray–Lagoa iteration for the unconstrained optimal supervisor.

1. Start with every event enabled and compute μ = (I − Π)⁻¹χ.
2. Disable every controllable event whose target has μ < 0; enable every one whose target has
   μ ≥ 0 (ties stay enabled, which makes the disabled set the smallest optimal one).
3. Recompute μ with the disabled events' π̃ removed from their rows (no renormalisation) and
   repeat until the disabled set repeats.

μ rises monotonically, so at most n + 1 evaluations happen. A target whose μ is zero up to
`tie_tol` counts as a tie, so floating-point noise cannot make the iteration cycle; the loop also
stops on any repeated set, so it terminates on every plant. Disabling is decided on the DFSA, not on
π̃: a controllable event into a bad state is disabled even if its estimated π̃ is 0, because a robot
that produces it anyway would be hurt by it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.measure import DEFAULT_TOL, language_measure, transition_cost_matrix
from protocol.plant import Plant

TIE_TOL = 1e-8


@dataclass(frozen=True)
class Policy:
    """A synthesised supervisor: its disabled (state, event) pairs and the measures around it."""

    disabled: np.ndarray  # n×m bool
    mu_open: np.ndarray  # μ with nothing disabled
    mu: np.ndarray  # μ under this policy
    iterations: int  # μ evaluations made

    def disabled_pairs(self, plant: Plant) -> list[tuple[str, str]]:
        rows, cols = np.nonzero(self.disabled)
        return [(plant.state_names[i], plant.event_names[j]) for i, j in zip(rows, cols, strict=True)]


def synthesize(
    plant: Plant,
    pi_tilde: np.ndarray,
    *,
    method: str = "auto",
    tie_tol: float = TIE_TOL,
    tol: float = DEFAULT_TOL,
) -> Policy:
    """The optimal state-based supervisor for π̃ (which must respect the plant's θ).

    For decisions on estimates, which must not act on estimation noise, see `supervisor.anytime`.
    """
    candidates = plant.defined & plant.controllable[None, :]
    targets = np.where(plant.defined, plant.delta, 0)
    disabled = np.zeros_like(candidates)
    mu = language_measure(transition_cost_matrix(plant, pi_tilde), plant.chi, method=method, tol=tol)
    mu_open, iterations, seen = mu, 1, {disabled.tobytes()}
    while True:
        proposal = candidates & (mu[targets] < -tie_tol)
        if np.array_equal(proposal, disabled) or proposal.tobytes() in seen:
            break
        seen.add(proposal.tobytes())
        disabled = proposal
        mu = language_measure(
            transition_cost_matrix(plant, pi_tilde, ~disabled), plant.chi, method=method, x0=mu, tol=tol
        )
        iterations += 1
    return Policy(disabled=disabled, mu_open=mu_open, mu=mu, iterations=iterations)
