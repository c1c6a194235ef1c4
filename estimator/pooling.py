"""The fleet estimate of one plant, from the exact per-robot counts that estimator shards publish.

Every `lmid/<robot>/estimate/pi_tilde` carries `groups`: that robot's counts, one n×m matrix per
disabled set they were observed under. Counts add exactly, so a pool that keeps the latest groups
of every robot (`PoolCore.take`, the newest seq wins) and adds those with the same disabled set
holds what one estimator counting every robot would hold, however many shards, on however many
hosts, counted them. From the merged groups it computes the same estimate as the estimator:
`censored_pi_tilde` is the open-loop maximum-likelihood Π̃ of the censored multinomial
(`estimator.censored`), the plain n/N where no policy disabled anything, the plant's prior on rows
never visited.

Pure: no zenoh. `agents.processes.pool` subscribes, decodes (`protocol.inbound`) and publishes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.censored import open_loop_row
from estimator.measure import measure_of
from estimator.modes import PRIOR
from estimator.uncertainty import dirichlet_draws, mu_intervals, pi_tilde_intervals
from protocol.errors import Reason, Rejected
from protocol.inbound import PiTildeEstimate, StatusEstimate
from protocol.keys import Fleet
from protocol.plant import Plant

Group = tuple[np.ndarray, np.ndarray]  # (disabled mask n×m, counts n×m)
INTERVAL_LEVEL = 0.9
INTERVAL_DRAWS = 64


def prior_pi_tilde(plant: Plant) -> np.ndarray:
    """π̃ for rows without data: the nominal one, or (1 − θ) spread evenly over the defined events."""
    if plant.has_nominal:
        return plant.pi_nominal
    per_row = plant.defined.sum(axis=1, keepdims=True)
    return np.divide(
        plant.defined * (1.0 - plant.theta)[:, None], per_row, out=np.zeros(plant.delta.shape), where=per_row > 0
    )


def censored_pi_tilde(plant: Plant, groups: list[Group]) -> np.ndarray:
    """The open-loop π̃̂ from counts grouped by the disabled set they were seen under."""
    total = sum((c for _, c in groups), np.zeros(plant.delta.shape, dtype=np.int64))
    visits = total.sum(axis=1)
    p = np.divide(total, visits[:, None], out=np.zeros(total.shape), where=visits[:, None] > 0)
    censored = np.zeros(plant.n_states, dtype=bool)
    for mask, counts in groups:
        censored |= (mask & plant.defined).any(axis=1) & (counts.sum(axis=1) > 0)
    for i in np.flatnonzero(censored):
        enabled = np.array([plant.defined[i] & ~mask[i] for mask, _ in groups])
        p[i] = open_loop_row(enabled, np.array([counts[i] for _, counts in groups]))[0]
    pi_tilde = p * (1.0 - plant.theta)[:, None]
    unvisited = visits == 0
    pi_tilde[unvisited] = prior_pi_tilde(plant)[unvisited]
    return pi_tilde


def merge(groups: list[Group]) -> list[Group]:
    """Groups with the same disabled set added up (their order of first appearance kept)."""
    merged: dict[bytes, Group] = {}
    for mask, counts in groups:
        key = mask.tobytes()
        merged[key] = (mask, merged[key][1] + counts) if key in merged else (mask, counts.copy())
    return list(merged.values())


@dataclass
class RobotCounts:
    seq: int
    groups: list[Group]
    n_events: int


@dataclass
class PoolCore:
    """The latest counts of every robot of one plant, the fleet estimate they add up to, and when it is
    due: `due(now)` gives the messages to publish, at most every `interval_s` and only after a change."""

    plant: Plant
    seed: int = 0
    interval_s: float = 1.0
    robots: dict[str, RobotCounts] = field(default_factory=dict)
    gaps: dict[str, tuple[int, list[Any]]] = field(default_factory=dict)  # robot → (missing, declared)
    changed: bool = False
    next_at: float = -math.inf  # when the next estimate may go out
    seq: int = 0  # the latest estimate's: the clock in ms, or one more than the last

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def take(self, estimate: PiTildeEstimate) -> bool:
        """Keep a robot's counts if they are newer than those held; `Rejected` if they do not fit."""
        robot = estimate.target.label
        plant = self.plant
        if estimate.plant != plant.name or estimate.states != plant.state_names or estimate.events != plant.event_names:
            detail = f"estimate of plant {estimate.plant[:64]!r}, this pool's is {plant.name!r}"
            raise Rejected(Reason.PLANT_MISMATCH, detail)
        held = self.robots.get(robot)
        if held is not None and estimate.seq <= held.seq:
            return False
        groups = [(self._mask(pairs), counts) for pairs, counts in estimate.groups]
        total = sum((c for _, c in groups), np.zeros(plant.delta.shape, dtype=np.int64))
        if not np.array_equal(total, estimate.counts):
            raise Rejected(Reason.BAD_FIELD, "pi_tilde.groups do not add up to its counts")
        if (total[~plant.defined] > 0).any():
            raise Rejected(Reason.NO_TRANSITION, "counts on transitions the plant lacks")
        self.robots[robot] = RobotCounts(estimate.seq, groups, int(total.sum()))
        self.changed = True
        return True

    def take_status(self, status: StatusEstimate) -> None:
        """A robot's declared gaps, summed into the fleet's status."""
        missing = status.gaps.get("missing", 0)
        declared = status.gaps.get("declared", [])
        if missing.__class__ is not int or missing < 0 or not isinstance(declared, list):
            raise Rejected(Reason.BAD_FIELD, "status.gaps must hold missing (a whole number) and declared (a list)")
        if self.gaps.get(status.target.label, (0, []))[0] != missing:
            self.changed = True
        self.gaps[status.target.label] = (missing, declared[-100:])

    def _mask(self, pairs: tuple[tuple[str, str], ...]) -> np.ndarray:
        plant = self.plant
        mask = np.zeros(plant.delta.shape, dtype=bool)
        for state, event in pairs:
            if state not in plant.state_index:
                raise Rejected(Reason.UNKNOWN_STATE, f"{state!r:.64} in pi_tilde.groups")
            if event not in plant.event_index:
                raise Rejected(Reason.UNKNOWN_EVENT, f"{event!r:.64} in pi_tilde.groups")
            mask[plant.state_index[state], plant.event_index[event]] = True
        return mask

    def due(self, now: float) -> list[tuple[str, dict[str, Any]]]:
        """The fleet's messages to publish now (`message_stream`, with a seq above the last), or none: nothing
        changed since the last, or the last went out less than `interval_s` ago."""
        if not self.changed or now < self.next_at:
            return []
        self.seq = max(self.seq + 1, int(now * 1000))
        self.changed = False
        self.next_at = now + self.interval_s
        return list(self.message_stream(self.seq, now))

    def next_due_s(self, now: float) -> float | None:
        """Seconds until `due` may give messages; None while nothing changed."""
        return max(0.0, self.next_at - now) if self.changed else None

    def groups(self) -> list[Group]:
        return merge([g for counts in self.robots.values() for g in counts.groups])

    @property
    def counts(self) -> np.ndarray:
        return sum((c for _, c in self.groups()), np.zeros(self.plant.delta.shape, dtype=np.int64))

    def message_stream(self, seq: int, now: float) -> Iterator[tuple[str, dict[str, Any]]]:
        """The fleet's mu, pi_tilde and status messages, in the order to publish them."""
        plant, groups = self.plant, self.groups()
        pi_tilde = censored_pi_tilde(plant, groups)
        counts = sum((c for _, c in groups), np.zeros(plant.delta.shape, dtype=np.int64))
        n_events = int(counts.sum())
        mu = measure_of(plant, pi_tilde)
        head = {"robot": Fleet(plant.name).label, "plant": plant.name, "seq": seq, "t": now}
        states, events = list(plant.state_names), list(plant.event_names)
        yield "mu", {**head, "states": states, "mu": mu.tolist(), "mu_supervised": mu.tolist(), "policy": 0,
                     "n_events": n_events}  # fmt: skip
        concentration = counts.sum(axis=1) + PRIOR * plant.defined.sum(axis=1)
        names = plant.state_names, plant.event_names
        wire = [[[[names[0][i], names[1][j]] for i, j in np.argwhere(m).tolist()], c.tolist()] for m, c in groups]
        yield "pi_tilde", {**head, "theta": plant.theta.tolist(), "states": states, "events": events,
                           "pi_tilde": pi_tilde.tolist(), "counts": counts.tolist(), "n_events": n_events,
                           "concentration": concentration.tolist(), "mode": "cumulative", "groups": wire}  # fmt: skip
        lo, hi = pi_tilde_intervals(plant, pi_tilde, concentration, INTERVAL_LEVEL)
        mu_lo, mu_hi = mu_intervals(plant, dirichlet_draws(plant, pi_tilde, concentration, self.rng, INTERVAL_DRAWS),
                                    INTERVAL_LEVEL)  # fmt: skip
        intervals = {"level": INTERVAL_LEVEL, "pi_tilde_lo": lo.tolist(), "pi_tilde_hi": hi.tolist(),
                     "mu_lo": mu_lo.tolist(), "mu_hi": mu_hi.tolist(), "mu_at": now}  # fmt: skip
        gaps = {"missing": sum(m for m, _ in self.gaps.values()),
                "declared": [d for _, ds in self.gaps.values() for d in ds][-100:]}  # fmt: skip
        prior_rows = [plant.state_names[i] for i in np.flatnonzero(counts.sum(axis=1) == 0)]
        yield "status", {**head, "n_events": n_events, "gaussian": {}, "perron_frobenius": {},
                         "prior_rows": prior_rows, "intervals": intervals, "gaps": gaps}  # fmt: skip
