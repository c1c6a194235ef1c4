"""Exploration: re-enable a disabled event now and then, so that a state the policy froze is seen again.

Once the supervisor disables every event into q_j, q_j may never be visited again (the Pioneer's q16
is entered only through `i`), so its estimate freezes, and a plant that drifts back would never
be seen to. An explorer spends a bounded share of the run on **probes**: for `probe_events`
events it enables again the controllable events into one disabled state, so that the robot
visits it and the estimator, and its drift detector, see how that row behaves now. What the
probe shows enters the evidence like any other visit; the decision itself stays with the
anytime-valid rule (`supervisor.anytime`), which drops the disable once a drift alarm has renewed
the row and the fresh evidence no longer makes the disable sure.

Which state, and when:
- the **budget**: a probe starts only if the events spent probing, this one included, stay
  within `budget` of the events seen since this explorer began (a restarted supervisor does not
  spend the budget of the events before it again); and at most one probe opportunity comes every
  `probe_events` events;
- the **choice**: at an opportunity, the probability that each disable is wrong, P(μ*_j ≥ 0),
  is estimated from `draws` draws of a posterior that forgets in time: per row, the Jeffreys
  Dirichlet of the estimator's evidence (its uncensored visits), every count weighed down by
  exp(−age / memory_events), its age in events (stabilised forgetting in time, where the
  forgetting mode forgets per visit). A row the policy froze thus drifts back to the prior, and
  the visits a probe brings count in full. `memory_events` is 20 000 by default: the anytime rule
  disables `i` some 17 000 events into the q16 ramp, and a row forgotten within 5000 events was
  probed again and again while the plant still stood where its evidence said, spending the budget
  that the plant's return then needed (on the reversed ramp, 3 seeds: with 5000, no run had
  re-enabled `i` by event 140 000; with 20 000, every run within 21 000 events of the return).
  The disabled state most likely wrong is probed with that probability: a fresh, sure disable is
  almost never probed, a stale one more and more often, and one whose probe disagreed with it
  again soon.
A probe ends at its length, or as soon as the rule enables its events itself (the probe has become
the decision); `supervisor.service` publishes each start and each end as a policy version, so that
the message's `exploring` lists only the probes in force. Seeded: the draws and the coin come from
the `Generator` it is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.modes import PRIOR
from estimator.uncertainty import dirichlet_draws
from protocol.errors import InputError
from protocol.plant import Plant
from supervisor.optimal import TIE_TOL
from supervisor.robust import box_of


@dataclass(frozen=True)
class ExploreConfig:
    """How much of a run may go to probes, how long each lasts, and how fast a frozen row relaxes."""

    budget: float = 0.05
    probe_events: int = 1000
    memory_events: int = 20_000
    draws: int = 64

    def __post_init__(self) -> None:
        if not 0.0 < self.budget < 1.0:
            raise InputError(f"explore budget must lie in (0, 1), got {self.budget}")
        for name in ("probe_events", "memory_events", "draws"):
            if getattr(self, name) < 1:
                raise InputError(f"explore {name} must be at least 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class Probe:
    target: int  # the state probed
    until: int  # the event count at which it ends
    pairs: np.ndarray  # n×m: the disabled events it enables again


class Explorer:
    """One robot's probes: `step` is called with every estimate and returns the events to enable now."""

    def __init__(self, plant: Plant, config: ExploreConfig, rng: np.random.Generator, start_events: int = 0) -> None:
        """`start_events`: the robot's event count when this explorer begins (a supervisor restarted on a
        long run passes it), from which its budget counts."""
        self.plant, self.config, self.rng = plant, config, rng
        self.targets = np.where(plant.defined, plant.delta, 0)
        self.spent = 0  # events spent probing
        self.probe: Probe | None = None
        self.next_opportunity = 0
        self.memory = np.zeros(plant.delta.shape)  # the evidence, forgotten in time
        self.evidence = np.zeros(plant.delta.shape)  # as last seen
        self.last_events = self.start_events = start_events
        self.probes = 0

    def step(self, n_events: int, disabled: np.ndarray, evidence: np.ndarray) -> np.ndarray:
        """The n×m events to enable for a probe now (all False: none), from the decided policy and the
        estimator's evidence (n×m counts of uncensored visits; a row whose counts fall began a segment)."""
        evidence = np.asarray(evidence, dtype=float)
        restarted = (evidence < self.evidence).any(axis=1, keepdims=True)
        fresh = np.where(restarted, evidence, evidence - self.evidence)
        elapsed = max(n_events - self.last_events, 0)
        self.memory = self.memory * np.exp(-elapsed / self.config.memory_events) + fresh
        self.evidence = evidence
        if self.probe is not None:
            self.spent += elapsed
        self.last_events = n_events
        probe = self.probe
        if probe is not None and (n_events >= probe.until or not (disabled & probe.pairs).any()):
            self.probe = probe = None
        if probe is None and disabled.any() and self._opportunity(n_events):
            probe = self.probe = self._choose(n_events, disabled)
        return np.zeros(disabled.shape, dtype=bool) if probe is None else disabled & probe.pairs

    def _opportunity(self, n_events: int) -> bool:
        """Whether the budget allows a probe now (and one opportunity per probe length has not been used)."""
        seen = n_events - self.start_events
        if n_events < self.next_opportunity or self.spent + self.config.probe_events > self.config.budget * seen:
            return False
        self.next_opportunity = n_events + self.config.probe_events
        return True

    def _choose(self, n_events: int, disabled: np.ndarray) -> Probe | None:
        """The disabled state most likely wrong, probed with the probability that it is."""
        wrong = self.wrong(disabled)
        target = int(np.argmax(wrong))
        if self.rng.random() >= wrong[target]:
            return None
        self.probes += 1
        pairs = disabled & (self.targets == target) & self.plant.defined
        return Probe(target, n_events + self.config.probe_events, pairs)

    def wrong(self, disabled: np.ndarray) -> np.ndarray:
        """Per state, the posterior probability that μ*_j ≥ 0 although events into it are disabled (0 elsewhere)."""
        held = np.zeros(self.plant.n_states, dtype=bool)
        held[self.targets[disabled & self.plant.defined]] = True
        alpha = self.memory + PRIOR * self.plant.defined
        total = alpha.sum(axis=1)
        mean = alpha / np.maximum(total, 1e-300)[:, None] * (1.0 - self.plant.theta)[:, None]
        draws = dirichlet_draws(self.plant, mean, total, self.rng, self.config.draws)
        box = box_of(self.plant)
        mus = box.optimal(box.compact(draws))
        return np.where(held, (mus >= -TIE_TOL).mean(axis=0), 0.0)
