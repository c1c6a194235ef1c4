"""The supervisor as a service: from each robot's Π̃ estimate to a versioned policy.

`on_estimate` decides the policy for each new estimate and returns a new policy message only when
the disabled set or the probes in force change; versions rise by one per robot from 1 (0 means
"no policy").

Identify first, then supervise: until an estimate rests on `min_events` events (by default the
paper's N_stop = Integer(n/η) of stopping rule 2), the policy disables nothing.

The rule, named in every policy message (`rule`, `confidence`, `unidentified`):
- "anytime" (`confidence` c > 0, and an estimate that carries its evidence): the anytime-valid
  rule of `supervisor.anytime`. With probability at least c, no decision of the whole run is
  wrong, however often estimates arrive. An element the data cannot identify counts with its
  whole range ("worst_case"), so it never causes a disable, nor keeps one.
- "point_estimate" (`confidence=0`, or an estimate without evidence, as from a publisher other
  than lmid's estimator): the plain Fu–Ray–Lagoa optimum of the point estimate, which fills an
  unidentified split with the plant's nominal π̃ ("nominal_prior"). It carries no guarantee.
With an `ExploreConfig`, the anytime rule also probes its disabled states now and then
(`supervisor.explore`); the events a probe enables again are listed in `exploring`, which lists
only the probes in force. A probe that ends, or whose events the rule itself enables again (the
probe has become the decision), goes out as a new version with an empty `exploring`: otherwise the
last message would go on saying "probing" for a decision, and an observer could not tell them apart.
A restarted supervisor continues from the latest version it is told of (`resume`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.anytime import check_evidence
from estimator.stopping import StoppingConfig, perron_frobenius_n_stop
from protocol.errors import InputError, Reason, Rejected
from protocol.inbound import PiTildeEstimate
from protocol.plant import Plant
from supervisor.anytime import decide
from supervisor.explore import ExploreConfig, Explorer
from supervisor.optimal import synthesize

DEFAULT_CONFIDENCE = 0.99  # the whole run's, unless told otherwise: `lmid supervisor`, `lmid up`, a fleet file
RESEND_S = 2.0  # a policy the robot has not acknowledged within this long is published again
RESEND_MOST = 100  # policies published again at one look, at most


@dataclass
class RobotPolicy:
    version: int = 0
    disabled: frozenset[tuple[str, str]] = frozenset()  # as published
    exploring: frozenset[tuple[str, str]] = frozenset()  # the probes in force, as published
    message: dict[str, Any] | None = field(default=None, repr=False)  # the latest policy published
    sent_at: float = 0.0  # when it was last published
    acknowledged: int = 0  # the latest version the robot says it runs
    decided: np.ndarray | None = None  # the rule's disabled mask, before any probe
    segments: np.ndarray | None = None  # the evidence's segment numbers at the last decision
    explorer: Explorer | None = field(default=None, repr=False)


class SupervisorCore:
    """Policies for the robots of one plant."""

    def __init__(
        self,
        plant: Plant,
        min_events: int | None = None,
        confidence: float = DEFAULT_CONFIDENCE,
        seed: int = 0,
        explore: ExploreConfig | None = None,
    ) -> None:
        if not 0.0 <= confidence < 1.0:
            raise InputError(f"confidence must lie in [0, 1), got {confidence}")
        self.plant = plant
        self.confidence = confidence
        self.explore = explore
        self.seed = seed
        self.min_events = (
            perron_frobenius_n_stop(plant.n_states, StoppingConfig()) if min_events is None else min_events
        )
        self.robots: dict[str, RobotPolicy] = {}

    def resume(self, robot: str, version: int, disabled: list[list[str]]) -> None:
        current = self.robots.setdefault(robot, RobotPolicy())
        if version > current.version:
            self.robots[robot] = RobotPolicy(version, frozenset((s, e) for s, e in disabled), acknowledged=version)

    def acknowledged(self, robot: str, version: int) -> None:
        """The robot says it runs policy `version` (its `policy/active`)."""
        current = self.robots.get(robot)
        if current is not None:
            current.acknowledged = max(current.acknowledged, version)

    def resends(self, now: float) -> list[dict[str, Any]]:
        """The policies to publish again: a put is lost for good when it falls in a network partition
        (a subscriber is told nothing it missed), so until the robot acknowledges its latest version,
        that policy goes out again every `RESEND_S` (the robot ignores a version it already runs)."""
        out = []
        for current in self.robots.values():
            if len(out) >= RESEND_MOST:
                break
            stale = current.message is not None and current.acknowledged < current.version
            if stale and now - current.sent_at >= RESEND_S:
                current.sent_at = now
                out.append(current.message)
        return out

    def on_estimate(self, estimate: PiTildeEstimate, now: float) -> dict[str, Any] | None:
        """A robot's pi_tilde estimate, as `protocol.inbound` reads it → a new policy message, or None if
        the policy stands. Raises `Rejected` for an estimate that does not fit the plant."""
        pi_tilde = self._pi_tilde(estimate)
        robot = estimate.target.label
        current = self.robots.setdefault(robot, RobotPolicy())
        evidence = self._evidence(estimate)
        rule = "anytime" if evidence is not None else "point_estimate"
        none = np.zeros(self.plant.delta.shape, dtype=bool)
        if estimate.n_events < self.min_events:
            decided = none
        elif evidence is None:
            decided = synthesize(self.plant, pi_tilde).disabled
        else:
            decided = self._anytime(current, *evidence)
        current.decided = decided
        probing = none if evidence is None else self._probe(robot, current, estimate.n_events, decided, evidence[0])
        disabled, exploring = self._pairs(decided & ~probing), self._pairs(probing)
        if (disabled, exploring) == (current.disabled, current.exploring) and current.version > 0:
            return None
        current.version, current.disabled, current.exploring = current.version + 1, disabled, exploring
        current.sent_at = now
        current.message = {
            "robot": robot,
            "version": current.version,
            "t": now,
            "disabled": [list(pair) for pair in sorted(disabled)],
            "based_on": estimate.n_events,
            "rule": rule,
            "confidence": self.confidence if rule == "anytime" else 0.0,
            "unidentified": "worst_case" if rule == "anytime" else "nominal_prior",
            "exploring": [list(pair) for pair in sorted(exploring)],
        }
        return current.message

    def _evidence(self, estimate: PiTildeEstimate) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimate's evidence and segments, checked, if the anytime rule applies to it."""
        if not self.confidence or estimate.evidence is None or estimate.segments is None:
            return None
        if (estimate.evidence > estimate.counts).any() or estimate.counts.sum() != estimate.n_events:
            raise Rejected(Reason.BAD_FIELD, "evidence exceeds the counts, or the counts do not sum to n_events")
        return check_evidence(self.plant, estimate.evidence, estimate.segments)

    def _anytime(self, current: RobotPolicy, counts: np.ndarray, segments: np.ndarray) -> np.ndarray:
        # A restarted supervisor inherits no decision (`resume` knows only what the robot runs, which
        # another rule may have chosen): it decides again from the evidence, which keeps what it proves.
        previous = current.decided if current.decided is not None else np.zeros(self.plant.delta.shape, dtype=bool)
        decided = decide(self.plant, counts, segments, previous, current.segments, 1.0 - self.confidence)
        current.segments = segments
        return decided

    def _probe(
        self, robot: str, current: RobotPolicy, n_events: int, decided: np.ndarray, evidence: np.ndarray
    ) -> np.ndarray:
        """The events an exploration probe enables now (none without `explore`)."""
        if self.explore is None:
            return np.zeros(self.plant.delta.shape, dtype=bool)
        if current.explorer is None:
            seed = np.random.SeedSequence([self.seed, *robot.encode()])
            current.explorer = Explorer(self.plant, self.explore, np.random.default_rng(seed), start_events=n_events)
        return current.explorer.step(n_events, decided, evidence)

    def _pairs(self, mask: np.ndarray) -> frozenset[tuple[str, str]]:
        rows, cols = np.nonzero(mask)
        return frozenset(
            (self.plant.state_names[i], self.plant.event_names[j]) for i, j in zip(rows, cols, strict=True)
        )

    def _pi_tilde(self, estimate: PiTildeEstimate) -> np.ndarray:
        """The estimate's π̃ (shapes and finiteness `protocol.inbound` has checked), if it fits the plant."""
        plant, pi = self.plant, estimate.pi_tilde
        if estimate.states != plant.state_names or estimate.events != plant.event_names:
            raise Rejected(Reason.PLANT_MISMATCH, "the estimate's states or events differ from the supervisor's plant")
        if (pi < 0).any() or (pi[~plant.defined] != 0).any():
            raise Rejected(Reason.BAD_FIELD, "pi_tilde is negative, or nonzero off the plant's transitions")
        if (pi.sum(axis=1) >= 1.0).any():
            raise Rejected(Reason.BAD_FIELD, "a row of pi_tilde sums to 1 or more")
        return pi
