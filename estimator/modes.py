"""Estimator modes for slowly varying plants, chosen by name: one Dirichlet posterior per row.

Every mode keeps, per state q_i, Dirichlet parameters α_i over the events defined there, with the
prior α₀ = 1/2 per event (Jeffreys). It offers the point estimate p̂_i, the predictive probability
of the next event (for log scores and particle weights), and credible intervals.

- "cumulative": the paper's estimator. p̂ = n/N exactly (eq. 18); its posterior is Dirichlet(n + α₀).
  Best when nothing drifts.
- "forgetting": exponential forgetting as a Dirichlet with stabilised forgetting (Kulhavý):
  α ← λα + (1 − λ)α₀ + e_y at each visit, so memory is about 1/(1 − λ) visits and the posterior
  never collapses below the prior. λ is fixed (`forgetting_rate`, default 0.99).
- "pf": particle-filter smoothing, Rao-Blackwellised. Each row carries K particles; a particle is a
  drift hypothesis (its own forgetting rate λ_k) with the exact Dirichlet statistics that
  hypothesis implies. At each visit the particles are weighted by their predictive likelihood of the
  event seen, the weights are mixed with a little of the uniform (fixed share, so a hypothesis that
  lost during a calm spell can win again when the plant starts to move), and when the effective
  sample size falls below K/2 the particles are resampled systematically from a seeded generator
  and their log(1 − λ) jittered, so the set keeps exploring rates. The estimate is the weighted
  mixture. A change detector watches every row (`estimator.drift`); on its alarm the row's memory
  is shrunk: every particle restarts from the prior plus the counts of the alarm's window, as the
  statistics notes advise. Nothing needs tuning per plant.

`update` takes events in order. `concentration` summarises each row's posterior as one Dirichlet,
from which `estimator.uncertainty` derives intervals.

Under supervision an observation only says which enabled event happened. `observe(..., enabled=row)`
then updates the enabled events' proportions and leaves the split between enabled and disabled
mass as it was (a moment-preserving approximation of the censored posterior; the agent's estimator
uses the exact censored maximum likelihood of `estimator.censored` for the cumulative mode).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from estimator.drift import DriftDetector
from protocol.errors import InputError
from protocol.plant import Plant

PRIOR = 0.5


class Mode(ABC):
    """One Dirichlet row estimator per state of a plant."""

    name = ""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.prior = np.where(plant.defined, PRIOR, 0.0)

    @abstractmethod
    def predictive(self, state: int) -> np.ndarray:
        """P(next event | state) over the m events, before seeing it."""

    def row(self, state: int) -> np.ndarray:
        """The point estimate p̂ of one row."""
        return self.predictive(state)

    @abstractmethod
    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        """Take one event σ_event seen at q_state, with `enabled` the events the policy allowed there."""

    @abstractmethod
    def p_hat(self) -> np.ndarray:
        """The n×m point estimate of p (rows sum to 1 over defined events)."""

    @abstractmethod
    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        """The posterior as (weights k×n, α k×n×m), a mixture of Dirichlets per row."""

    def update(self, states: np.ndarray, events: np.ndarray) -> None:
        for s, e in zip(np.asarray(states).tolist(), np.asarray(events).tolist(), strict=True):
            self.observe(s, e)

    def pi_tilde(self) -> np.ndarray:
        return self.p_hat() * (1.0 - self.plant.theta)[:, None]

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        weights, alpha = self.alphas()
        totals = alpha.sum(axis=2, keepdims=True)
        means = alpha / np.maximum(totals, 1e-300)
        second = alpha * (alpha + 1) / np.maximum(totals * (totals + 1), 1e-300)
        mean = np.einsum("kn,knm->nm", weights, means)
        return mean, np.maximum(np.einsum("kn,knm->nm", weights, second) - mean**2, 0.0)

    def concentration(self) -> np.ndarray:
        """Per row, the Σα of the Dirichlet that matches the posterior's variance (the data it rests on)."""
        mean, var = self._moments()
        ratio = np.where(var > 0, mean * (1 - mean) / np.maximum(var, 1e-300) - 1.0, np.nan)
        ratio = np.where(self.plant.defined & (mean > 0), ratio, np.nan)
        empty = np.isnan(ratio).all(axis=1)  # rows without data: the prior's own concentration
        ratio[empty, 0] = PRIOR * np.maximum(self.plant.defined[empty].sum(axis=1), 1)
        return np.nanmedian(ratio, axis=1)

    def sample_pi_tilde(self, rng: np.random.Generator, draws: int) -> np.ndarray:
        """draws×n×m samples of π̃ from the posterior (for intervals on μ)."""
        weights, alpha = self.alphas()
        n, m = self.plant.delta.shape
        out = np.zeros((draws, n, m))
        for i in range(n):
            support = np.flatnonzero(self.plant.defined[i])
            if len(support) == 0:
                continue
            picks = rng.choice(len(weights), size=draws, p=weights[:, i] / weights[:, i].sum())
            gammas = rng.gamma(alpha[picks][:, i][:, support])
            out[:, i, support] = gammas / gammas.sum(axis=1, keepdims=True)
        return out * (1.0 - self.plant.theta)[None, :, None]


class Cumulative(Mode):
    name = "cumulative"

    def __init__(self, plant: Plant) -> None:
        super().__init__(plant)
        self.counts = np.zeros(plant.delta.shape)

    def predictive(self, state: int) -> np.ndarray:
        a = self.counts[state] + self.prior[state]
        return a / a.sum()

    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        self.counts[state, event] += 1.0

    def row(self, state: int) -> np.ndarray:
        visits = self.counts[state].sum()
        return self.counts[state] / visits if visits else self.predictive(state)

    def update(self, states: np.ndarray, events: np.ndarray) -> None:
        n, m = self.plant.delta.shape
        self.counts += np.bincount(np.asarray(states) * m + np.asarray(events), minlength=n * m).reshape(n, m)

    def p_hat(self) -> np.ndarray:
        visits = self.counts.sum(axis=1, keepdims=True)
        prior = self.prior / np.maximum(self.prior.sum(axis=1, keepdims=True), 1e-300)
        return np.where(visits > 0, self.counts / np.maximum(visits, 1), prior)

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        return np.ones((1, self.plant.n_states)), (self.counts + self.prior)[None]


class Forgetting(Mode):
    name = "forgetting"

    def __init__(self, plant: Plant, forgetting_rate: float = 0.99) -> None:
        super().__init__(plant)
        if not 0.0 < forgetting_rate <= 1.0:
            raise InputError(f"forgetting_rate must lie in (0, 1], got {forgetting_rate}")
        self.rate = forgetting_rate
        self.alpha = self.prior.copy()

    def predictive(self, state: int) -> np.ndarray:
        return self.alpha[state] / self.alpha[state].sum()

    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        forget_and_add(self.alpha[state], event, self.rate, self.prior[state], self.plant.defined[state], enabled)

    def p_hat(self) -> np.ndarray:
        return self.alpha / np.maximum(self.alpha.sum(axis=1, keepdims=True), 1e-300)

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        return np.ones((1, self.plant.n_states)), self.alpha[None]


class ParticleSmoother(Mode):
    name = "pf"

    def __init__(
        self, plant: Plant, rng: np.random.Generator, particles: int = 24, share: float = 1e-3, jitter: float = 0.15
    ) -> None:
        super().__init__(plant)
        self.rng = rng
        self.k, self.share, self.jitter = particles, share, jitter
        n = plant.n_states
        # log(1 − λ) spread over memories from 5 to 20 000 visits, the same for every row at first
        grid = np.linspace(np.log(1 / 20_000), np.log(1 / 5), particles)
        self.log_leak = np.tile(grid[:, None], (1, n))
        self.alpha = np.tile(self.prior[None], (particles, 1, 1))
        self.weights = np.full((particles, n), 1.0 / particles)
        self.detector = DriftDetector(plant)
        self.restarts = 0

    def predictive(self, state: int) -> np.ndarray:
        a = self.alpha[:, state]
        return self.weights[:, state] @ (a / a.sum(axis=1, keepdims=True))

    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        a = self.alpha[:, state]
        allowed = self.plant.defined[state] if enabled is None else self.plant.defined[state] & enabled
        likelihood = a[:, event] / (a * allowed).sum(axis=1)
        w = self.weights[:, state] * likelihood
        w = (1.0 - self.share) * w / w.sum() + self.share / self.k
        if 1.0 / float(w @ w) < self.k / 2:
            picks = systematic_resample(w, self.rng)
            a = a[picks]
            self.log_leak[:, state] = np.clip(
                self.log_leak[picks, state] + self.jitter * self.rng.standard_normal(self.k), np.log(1e-5), np.log(0.5)
            )
            w = np.full(self.k, 1.0 / self.k)
        rate = 1.0 - np.exp(self.log_leak[:, state])
        for particle, r in zip(a, rate, strict=True):
            forget_and_add(particle, event, float(r), self.prior[state], self.plant.defined[state], enabled)
        self.alpha[:, state] = a
        self.weights[:, state] = w
        if enabled is None and self.detector.observe(state, event) is not None:
            self.alpha[:, state] = self.prior[state] + self.detector.window_counts[state]
            self.weights[:, state] = 1.0 / self.k
            self.restarts += 1

    def p_hat(self) -> np.ndarray:
        means = self.alpha / self.alpha.sum(axis=2, keepdims=True).clip(1e-300)
        return np.einsum("kn,knm->nm", self.weights, means)

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        return self.weights, self.alpha

    def concentration(self) -> np.ndarray:
        """The particles' Σα, weighted: moment-matching the whole mixture would inflate its tails."""
        return np.einsum("kn,kn->n", self.weights, self.alpha.sum(axis=2))


def forget_and_add(
    alpha: np.ndarray, event: int, rate: float, prior: np.ndarray, defined: np.ndarray, enabled: np.ndarray | None
) -> None:
    """One visit, in place: stabilised forgetting α ← λα + (1 − λ)α₀, then α_event += 1.

    Under a policy (some defined events disabled) the visit says nothing about how the mass splits
    between enabled and disabled events, so both steps keep that split as it was.
    """
    censored = enabled is not None and bool((defined & ~enabled).any())
    if censored and enabled is not None:
        allowed, blocked = defined & enabled, defined & ~enabled
        share = alpha[allowed].sum() / max(alpha[defined].sum(), 1e-300)
    alpha *= rate
    alpha += (1.0 - rate) * prior
    alpha[event] += 1.0
    if censored:
        total = alpha[defined].sum()
        alpha[allowed] *= share * total / max(alpha[allowed].sum(), 1e-300)
        alpha[blocked] *= (1.0 - share) * total / max(alpha[blocked].sum(), 1e-300)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling, vectorised, from a seeded generator; safe when the cumsum ends below 1."""
    k = len(weights)
    positions = (rng.random() + np.arange(k)) / k
    cumulative = np.cumsum(weights)
    cumulative /= cumulative[-1]
    return np.minimum(np.searchsorted(cumulative, positions, side="right"), k - 1)


MODES = ("cumulative", "forgetting", "pf")


def make_mode(name: str, plant: Plant, rng: np.random.Generator, forgetting_rate: float = 0.99) -> Mode:
    """The estimator mode called `name`; an unknown name lists the ones that exist."""
    if name == "cumulative":
        return Cumulative(plant)
    if name == "forgetting":
        return Forgetting(plant, forgetting_rate)
    if name == "pf":
        return ParticleSmoother(plant, rng)
    raise InputError(f"{name!r} is not an estimator mode; choose one of {MODES}")
