"""The supervisor as a service: from each robot's Π̃ estimate to a versioned policy.

`on_estimate` synthesises the optimal policy for the estimate and returns a new policy message
only when the disabled set changes; versions rise by one per robot from 1 (0 means "no policy").

Identify first, then supervise: until an estimate rests on `min_events` events (by default the
paper's N_stop = Integer(n/η) of stopping rule 2), the policy disables nothing. Acting on a handful
of events is worse than it looks: an event disabled on noise is never observed again at that
state, so the estimate that disabled it can never correct itself.

It does not flap: with `confidence` c > 0 and an estimate that carries its posterior concentration,
a decision changes only when the posterior is sure of it (`supervisor.confident`): P(μ_j < 0) ≥ c
to disable an event into q_j, P(μ_j ≥ 0) ≥ c to enable it again. `confidence=0` is the plain
Fu–Ray–Lagoa optimum of the point estimate.
A restarted supervisor continues from the latest version it is told of (`resume`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.stopping import StoppingConfig, perron_frobenius_n_stop
from estimator.uncertainty import dirichlet_draws
from protocol.errors import InputError, Reason, Rejected
from protocol.plant import Plant
from supervisor.confident import confident_policy
from supervisor.optimal import synthesize

POSTERIOR_DRAWS = 64


@dataclass
class RobotPolicy:
    version: int = 0
    disabled: frozenset[tuple[str, str]] = frozenset()


class SupervisorCore:
    """Optimal policies for the robots of one plant."""

    def __init__(self, plant: Plant, min_events: int | None = None, confidence: float = 0.95, seed: int = 0) -> None:
        if not 0.0 <= confidence < 1.0:
            raise InputError(f"confidence must lie in [0, 1), got {confidence}")
        self.plant = plant
        self.confidence = confidence
        self.rng = np.random.default_rng(seed)
        self.min_events = (
            perron_frobenius_n_stop(plant.n_states, StoppingConfig()) if min_events is None else min_events
        )
        self.robots: dict[str, RobotPolicy] = {}

    def resume(self, robot: str, version: int, disabled: list[list[str]]) -> None:
        current = self.robots.setdefault(robot, RobotPolicy())
        if version > current.version:
            self.robots[robot] = RobotPolicy(version, frozenset((s, e) for s, e in disabled))

    def on_estimate(self, estimate: dict[str, Any], now: float) -> dict[str, Any] | None:
        """A pi_tilde estimate message → a new policy message, or None if the policy stands."""
        pi_tilde = self._pi_tilde(estimate)
        if estimate["n_events"] < self.min_events:
            disabled: frozenset[tuple[str, str]] = frozenset()
        else:
            disabled = self._decide(estimate, pi_tilde, self.robots.get(estimate["robot"], RobotPolicy()).disabled)
        robot = estimate["robot"]
        current = self.robots.setdefault(robot, RobotPolicy())
        if disabled == current.disabled and current.version > 0:
            return None
        self.robots[robot] = RobotPolicy(current.version + 1, disabled)
        return {
            "robot": robot,
            "version": current.version + 1,
            "t": now,
            "disabled": [list(pair) for pair in sorted(disabled)],
            "based_on": int(estimate["n_events"]),
        }

    def _decide(
        self, estimate: dict[str, Any], pi_tilde: np.ndarray, current: frozenset[tuple[str, str]]
    ) -> frozenset[tuple[str, str]]:
        concentration = estimate.get("concentration")
        if not self.confidence or not isinstance(concentration, list) or len(concentration) != self.plant.n_states:
            return frozenset(synthesize(self.plant, pi_tilde).disabled_pairs(self.plant))
        previous = np.zeros(self.plant.delta.shape, dtype=bool)
        for state, event in current:
            previous[self.plant.state_index[state], self.plant.event_index[event]] = True
        draws = dirichlet_draws(self.plant, pi_tilde, np.array(concentration, dtype=float), self.rng, POSTERIOR_DRAWS)
        disabled, _ = confident_policy(self.plant, pi_tilde, draws, previous, self.confidence)
        rows, cols = np.nonzero(disabled)
        return frozenset(
            (self.plant.state_names[i], self.plant.event_names[j]) for i, j in zip(rows, cols, strict=True)
        )

    def _pi_tilde(self, estimate: dict[str, Any]) -> np.ndarray:
        plant = self.plant
        if estimate["states"] != list(plant.state_names) or estimate["events"] != list(plant.event_names):
            raise Rejected(Reason.PLANT_MISMATCH, "the estimate's states or events differ from the supervisor's plant")
        try:
            pi = np.array(estimate["pi_tilde"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise Rejected(Reason.BAD_FIELD, f"pi_tilde is not a numeric matrix ({exc})") from None
        if pi.shape != plant.delta.shape or (pi < 0).any() or (pi[~plant.defined] != 0).any():
            raise Rejected(Reason.BAD_FIELD, f"pi_tilde of shape {pi.shape} does not fit the plant")
        if not np.isfinite(pi).all() or (pi.sum(axis=1) >= 1.0).any():
            raise Rejected(Reason.BAD_FIELD, "a row of pi_tilde sums to 1 or more")
        return pi
