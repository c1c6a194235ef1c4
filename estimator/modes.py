"""Estimator modes for slowly varying plants, chosen by name: one Dirichlet posterior per row.

Every mode keeps, per state q_i, Dirichlet parameters α_i over the events defined there, with the
prior α₀ = 1/2 per event (Jeffreys). It offers the point estimate p̂_i, the predictive probability
of the next event (for log scores and particle weights), and credible intervals.

- "cumulative": the paper's estimator. p̂ = n/N exactly (eq. 18); its posterior is Dirichlet(n + α₀).
  Best when nothing drifts.
- "forgetting": exponential forgetting as a Dirichlet with stabilised forgetting (Kulhavý):
  α ← λα + (1 − λ)α₀ + e_y at each visit, so memory is about 1/(1 − λ) visits and the posterior
  never collapses below the prior. λ is fixed (`forgetting_rate`, default 0.99).
- "pf": particle-filter smoothing, Rao-Blackwellised, on a fixed set of particles. A particle is a
  drift hypothesis for one row, carrying the exact statistics that hypothesis implies:
  - level particles, one per forgetting rate in `LEVEL_RATES` (1.0 is "no drift", the paper's
    estimator), each a Dirichlet with stabilised forgetting as above;
  - trend particles, one per discount rate in `TREND_RATES`: the row moves along a line, fitted
    by discounted least squares to the row's visits and read one visit ahead. A slow ramp is what
    a level particle can only chase: its lag costs bias, and a shorter memory costs noise. The
    slope is shrunk towards none in proportion to its noise (positive-part James–Stein), so on a
    stationary row a trend particle reads about its discounted mean, not a line through noise.
  At each visit every particle is weighted by its predictive likelihood of the event seen, and the
  log weights are first discounted by `SWITCH`, the chance that the plant switches hypothesis
  (dynamic model averaging, Raftery et al. 2010). The estimate is the weighted mixture. A drift
  detector watches every row (`estimator.drift`); on its alarm the row's level particles restart
  from the prior plus the counts of the alarm's window, as the statistics notes advise, and all
  weights are made equal. The lines stay: in a ramp the detector fires too, and a restarted line
  has lost the slope it needs. Nothing needs tuning per plant, and nothing is random.
  Why a fixed set: the first design resampled 24 particles when their weights degenerated and
  jittered their rates to keep exploring. Its weights were then noisy, and it lost 14 % to the best
  fixed forgetting rate on a ramp. With the switching discount the weights never degenerate, so
  there is nothing to resample, and the exact filter over the set beats a sampled one.

`update` takes events in order, each with the row of events its policy allowed (the forgetting mode
and the particle smoother step every row at once, its t-th visit in the batch at step t, since their
rows are independent: the same numbers as one event at a time, to the last bit). `concentration`
summarises each row as one Dirichlet for `estimator.uncertainty`: the effective number of visits
behind the point estimate plus the prior's ½ per event. A weighted average Σ_t a_t y_t of
independent draws has the sampling variance of an unweighted one of (Σ a_t)² / Σ a_t² draws (Kish's
effective sample size), which for the forgetting mode is (1 + λ)/(1 − λ) visits at steady state,
about twice the Dirichlet's Σα of 1/(1 − λ): the posterior's own spread made its 90 % intervals
cover 98 %. The particle smoother's estimate is a weighted mixture of such averages; its variance is
Σ_kl w_k w_l Σ_t a_kt a_lt, kept by recursions per pair of particles (a trend particle counted as
the discounted average it reads on a still row).

Under supervision an observation only says which enabled event happened. `observe(..., enabled=row)`
then updates the enabled events' proportions and leaves the rest as it was: the split between
enabled and disabled mass, and the split among the disabled events themselves (the agent's
estimator uses the exact censored maximum likelihood of `estimator.censored` for the cumulative
mode).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator

import numpy as np

from estimator.drift import DriftDetector
from protocol.errors import InputError
from protocol.plant import Plant

PRIOR = 0.5
# the particle smoother's particles: level hypotheses (forgetting rates, 1.0 = no drift) and trend
# hypotheses (discount rates of a line through the row's recent visits)
LEVEL_RATES = (1.0, 0.9995, 0.999, 0.998, 0.995, 0.99, 0.98, 0.95, 0.9)
TREND_RATES = (0.999, 0.9995, 0.9998)
SWITCH = 0.9995  # per visit, log weights are discounted so: the chance of a switch of hypothesis
FLOOR = 1e-3  # every particle keeps this much of the uniform row: no event is ever impossible
TREND_MIN_VISITS = 50  # a line needs this much discounted weight before it predicts
TREND_SHRINK = 1.0  # a slope whose square is under this many times its variance is shrunk to none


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

    def visits(self, states: object, events: object) -> tuple[np.ndarray, np.ndarray]:
        """`states` and `events` as int arrays, each pair a transition of the plant; `InputError` if one is
        not (the live estimator's decoder refuses those first; a mode fed one directly must not count it
        as another state's or event's, nor turn its estimate NaN)."""
        s, e = np.asarray(states, dtype=np.int64).ravel(), np.asarray(events, dtype=np.int64).ravel()
        if s.shape != e.shape:
            raise InputError(f"{s.size} states but {e.size} events")
        n, m = self.plant.delta.shape
        inside = (s >= 0) & (s < n) & (e >= 0) & (e < m)
        bad = ~inside
        bad[inside] = ~self.plant.defined[s[inside], e[inside]]
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"visit {k}: event {int(e[k])} is not a transition of state {int(s[k])} in the plant")
        return s, e

    @abstractmethod
    def p_hat(self) -> np.ndarray:
        """The n×m point estimate of p (rows sum to 1 over defined events)."""

    @abstractmethod
    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        """The posterior as (weights k×n, α k×n×m), a mixture of Dirichlets per row."""

    @abstractmethod
    def update(self, states: np.ndarray, events: np.ndarray, enabled: np.ndarray | None = None) -> None:
        """Take events in order; `enabled`, if given, holds each event's row of the events its policy
        allowed (all True where nothing was disabled). The same as `observe` one by one."""

    def pi_tilde(self) -> np.ndarray:
        return self.p_hat() * (1.0 - self.plant.theta)[:, None]

    @abstractmethod
    def concentration(self) -> np.ndarray:
        """Per row, the effective number of visits behind `p_hat` plus the prior's ½ per event."""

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
        self.visits(state, event)
        self.counts[state, event] += 1.0

    def row(self, state: int) -> np.ndarray:
        visits = self.counts[state].sum()
        return self.counts[state] / visits if visits else self.predictive(state)

    def update(self, states: np.ndarray, events: np.ndarray, enabled: np.ndarray | None = None) -> None:
        n, m = self.plant.delta.shape  # a count is a count, whatever the policy allowed
        states, events = self.visits(states, events)
        cells = states * m + events
        self.counts += np.bincount(cells, minlength=n * m).reshape(n, m)

    def p_hat(self) -> np.ndarray:
        visits = self.counts.sum(axis=1, keepdims=True)
        prior = self.prior / np.maximum(self.prior.sum(axis=1, keepdims=True), 1e-300)
        return np.where(visits > 0, self.counts / np.maximum(visits, 1), prior)

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        return np.ones((1, self.plant.n_states)), (self.counts + self.prior)[None]

    def concentration(self) -> np.ndarray:
        return self.counts.sum(axis=1) + self.prior.sum(axis=1)


class Stepped(Mode):
    """A mode whose rows are updated by visits, each on its own: a batch goes in steps (`steps`), each
    step one visit to every state with one left, the same numbers as one visit at a time."""

    def update(self, states: np.ndarray, events: np.ndarray, enabled: np.ndarray | None = None) -> None:
        states, events = self.visits(states, events)
        lines = None if enabled is None else np.asarray(enabled, dtype=bool).reshape(len(states), -1)
        for pick in steps(states):
            self._step(states[pick], events[pick], None if lines is None else lines[pick])

    @abstractmethod
    def _step(self, rows: np.ndarray, events: np.ndarray, enabled: np.ndarray | None) -> None:
        """One visit to each of `rows` (distinct states), with the row of events each one's policy allowed."""


class Forgetting(Stepped):
    name = "forgetting"

    def __init__(self, plant: Plant, forgetting_rate: float = 0.99) -> None:
        super().__init__(plant)
        if not 0.0 < forgetting_rate <= 1.0:
            raise InputError(f"forgetting_rate must lie in (0, 1], got {forgetting_rate}")
        self.rate = forgetting_rate
        self.alpha = self.prior.copy()
        self.reach = np.zeros(plant.n_states)  # per row, Σ λ^age over its visits
        self.overlap = np.zeros(plant.n_states)  # and Σ λ^(2·age)

    def predictive(self, state: int) -> np.ndarray:
        return self.alpha[state] / self.alpha[state].sum()

    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        self.visits(state, event)
        self._step(state, event, None if enabled is None else np.asarray(enabled, dtype=bool))

    def _step(self, rows: int | np.ndarray, events: int | np.ndarray, enabled: np.ndarray | None) -> None:
        """One visit to each of `rows` (distinct states), or to the one state `rows`."""
        forget_and_add(self.alpha, rows, events, self.rate, self.prior, self.plant.defined, enabled)
        self.reach[rows] = self.rate * self.reach[rows] + 1.0
        self.overlap[rows] = self.rate**2 * self.overlap[rows] + 1.0

    def p_hat(self) -> np.ndarray:
        return self.alpha / np.maximum(self.alpha.sum(axis=1, keepdims=True), 1e-300)

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        return np.ones((1, self.plant.n_states)), self.alpha[None]

    def concentration(self) -> np.ndarray:
        """(α₀ + Σλ^age)² / Σλ^(2·age), the Kish effective visits of the shrunk weighted average, plus α₀."""
        prior = self.prior.sum(axis=1)
        effective = np.divide((prior + self.reach) ** 2, self.overlap, out=np.zeros(len(prior)), where=self.overlap > 0)
        return effective + prior


class ParticleSmoother(Stepped):
    """The particles' arrays hold each row's defined events only, in `width` slots (its events in
    order, then padding that stays 0), so a row's work is over its few events, not all m."""

    name = "pf"

    def __init__(self, plant: Plant) -> None:
        super().__init__(plant)
        n = plant.n_states
        self.width = max(int(plant.defined.sum(axis=1).max(initial=0)), 1)
        self.slots = np.zeros((n, self.width), dtype=np.int64)  # slot → event index, per row
        self.used = np.zeros((n, self.width), dtype=bool)
        self.slot_of = np.full(plant.delta.shape, -1, dtype=np.int64)  # event index → slot, per row
        for i in range(n):
            events = np.flatnonzero(plant.defined[i])
            self.slots[i, : len(events)], self.used[i, : len(events)] = events, True
            self.slot_of[i, events] = np.arange(len(events))
        self.slot_prior = np.where(self.used, np.take_along_axis(self.prior, self.slots, axis=1), 0.0)
        self.level_rates = np.array(LEVEL_RATES)
        self.trend_rates = np.array(TREND_RATES)
        self.rates = np.concatenate([self.level_rates, self.trend_rates])
        self.decay = np.outer(self.rates, self.rates)
        self.alpha = np.tile(self.slot_prior[None], (len(LEVEL_RATES), 1, 1))  # level particles: Dirichlet α
        self.moments = np.zeros((len(TREND_RATES), n, 3))  # trend particles: Σw, Σw·age, Σw·age²
        self.y0 = np.zeros((len(TREND_RATES), n, self.width))  # Σw·y
        self.y1 = np.zeros((len(TREND_RATES), n, self.width))  # Σw·age·y
        self.log_weights = np.zeros((len(self.rates), n))
        self.reach = np.zeros((n, len(self.rates)))  # per row and particle, Σ_t c_t: its weights on the visits
        self.overlap = np.zeros((n, len(self.rates), len(self.rates)))  # per row and pair, Σ_t c_kt c_lt
        self.detector = DriftDetector(plant)
        self.restarts = 0
        self._every: tuple[np.ndarray, np.ndarray] | None = None

    def _particle_rows(self, states: np.ndarray | slice) -> np.ndarray:
        """Each particle's predictive rows for some states (k × r × width), floored over defined events."""
        defined = self.used[states]
        a = self.alpha[:, states]
        level = a / np.maximum(a.sum(axis=-1, keepdims=True), 1e-300)
        s0, s1, s2 = (self.moments[:, states, j][..., None] for j in range(3))
        y0, y1 = self.y0[:, states], self.y1[:, states]
        det = s0 * s2 - s1 * s1
        fitted = (s0 >= TREND_MIN_VISITS) & (det > 1e-9 * s0 * s2)
        det = np.where(fitted, det, 1.0)
        now = (s2 * y0 - s1 * y1) / det  # the line's value at age 0
        slope = (s0 * y1 - s1 * y0) / det  # its change per visit into the past
        line = np.clip(now - slope, 0.0, None) * defined  # one visit ahead
        line /= np.maximum(line.sum(axis=-1, keepdims=True), 1e-300)
        smoothed = y0 + self.slot_prior[states]
        mean = smoothed / np.maximum(smoothed.sum(axis=-1, keepdims=True), 1e-300)  # the discounted level
        # positive-part James-Stein: keep the slope in proportion to how far it stands above its noise
        noise = (mean * (1.0 - mean) * defined).sum(axis=-1, keepdims=True) * s0 / det  # Σ var(slope), about
        signal = (slope * slope * defined).sum(axis=-1, keepdims=True)
        keep = np.clip(1.0 - TREND_SHRINK * noise / np.maximum(signal, 1e-300), 0.0, 1.0)
        trend = np.where(fitted, keep * line + (1.0 - keep) * mean, mean)  # the level until a line is fitted
        rows = np.concatenate([level, trend])
        events = np.maximum(defined.sum(axis=-1, keepdims=True), 1)
        return (1.0 - FLOOR) * rows + FLOOR * defined / events

    def _full(self, slotted: np.ndarray) -> np.ndarray:
        """(..., n, width) → (..., n, m): slots back to their events, 0 off δ."""
        rows, slots = np.nonzero(self.used)
        full = np.zeros((*slotted.shape[:-1], self.plant.n_events))
        full[..., rows, self.slots[rows, slots]] = slotted[..., rows, slots]
        return full

    def _weights(self, states: np.ndarray | slice) -> np.ndarray:
        log_w = self.log_weights[:, states]
        w = np.exp(log_w - log_w.max(axis=0))
        return w / w.sum(axis=0)

    def predictive(self, state: int) -> np.ndarray:
        rows = np.array([state])
        slotted = (self._weights(rows)[..., None] * self._particle_rows(rows)).sum(axis=0)[0]
        full = np.zeros(self.plant.n_events)
        full[self.slots[state][self.used[state]]] = slotted[self.used[state]]
        return full

    def observe(self, state: int, event: int, enabled: np.ndarray | None = None) -> None:
        rows, events = self.visits(state, event)
        self._step(rows, events, None if enabled is None else np.asarray(enabled, dtype=bool)[None])

    def _step(self, rows: np.ndarray, events: np.ndarray, enabled: np.ndarray | None) -> None:
        """One visit to each of `rows` (distinct states, so every row's update is independent)."""
        self._every = None
        defined = self.used[rows]
        slot = self.slot_of[rows, events]
        allowed = defined
        if enabled is not None:
            allowed = defined & np.take_along_axis(enabled, self.slots[rows], axis=1)
            allowed[np.arange(len(rows)), slot] = True  # the event seen was allowed, whatever its policy said
        free = ~(defined & ~allowed).any(axis=1)  # rows seen with nothing disabled
        particle_rows = self._particle_rows(rows)
        along = np.arange(len(rows))
        likelihood = particle_rows[:, along, slot] / (particle_rows * allowed).sum(axis=-1)
        log_w = SWITCH * self.log_weights[:, rows] + np.log(likelihood)
        self.log_weights[:, rows] = log_w - log_w.max(axis=0)
        forget_and_add(
            self.alpha, rows, slot, self.level_rates, self.slot_prior, self.used, None if enabled is None else allowed
        )
        self._age(rows, free)
        rows, events, slot = rows[free], events[free], slot[free]
        if not len(rows):
            return
        lam = self.trend_rates[:, None]
        s0, s1, s2 = (self.moments[:, rows, j] for j in range(3))
        self.moments[:, rows] = np.stack([lam * s0 + 1.0, lam * (s1 + s0), lam * (s2 + 2.0 * s1 + s0)], axis=-1)
        self.y1[:, rows] = lam[..., None] * (self.y1[:, rows] + self.y0[:, rows])
        self.y0[:, rows] = lam[..., None] * self.y0[:, rows]
        self.y0[:, rows, slot] += 1.0
        for state, event in zip(rows.tolist(), events.tolist(), strict=True):
            alarm = self.detector.observe(state, event)
            if alarm is not None:  # levels restart; a line through a ramp stays
                self._restart(state, np.array(alarm.window, dtype=float))

    def _age(self, rows: np.ndarray, free: np.ndarray) -> None:
        """One visit in the weights' sums: every particle's weights age by its rate and the visit enters
        with weight 1; the lines skip censored visits (`free` False), and their weights do not age."""
        if free.all():  # the common case: every particle takes the visit
            self.reach[rows] = self.reach[rows] * self.rates + 1.0
            self.overlap[rows] = self.overlap[rows] * self.decay + 1.0
            return
        takes = np.ones((len(rows), len(self.rates)), dtype=bool)
        takes[:, len(LEVEL_RATES) :] = free[:, None]
        factor = np.where(takes, self.rates, 1.0)
        self.reach[rows] = factor * self.reach[rows] + takes
        both = takes[:, :, None] & takes[:, None, :]
        self.overlap[rows] = factor[:, :, None] * factor[:, None, :] * self.overlap[rows] + both

    def _restart(self, state: int, window: np.ndarray) -> None:
        """The row's level particles start again from the prior plus the alarm's window, all weights equal."""
        levels = len(LEVEL_RATES)
        self.alpha[:, state] = self.slot_prior[state] + np.where(self.used[state], window[self.slots[state]], 0.0)
        self.log_weights[:, state] = 0.0
        visits = window.sum()
        self.reach[state, :levels] = visits
        self.overlap[state, :levels, :levels] = visits
        lines = (1.0 - self.trend_rates**visits) / (1.0 - self.trend_rates)  # Σ of a line's weights on the window
        self.overlap[state, :levels, levels:] = lines[None]
        self.overlap[state, levels:, :levels] = lines[:, None]
        self.restarts += 1

    def _every_row(self) -> tuple[np.ndarray, np.ndarray]:
        """Weights (k × n) and slotted rows (k × n × width) of every state; kept until the next visit,
        since a publication asks for them twice (the estimate, then its concentration)."""
        if self._every is None:
            self._every = self._weights(slice(None)), self._particle_rows(slice(None))
        return self._every

    def p_hat(self) -> np.ndarray:
        return self._full(np.einsum("kn,knm->nm", *self._every_row()))

    def alphas(self) -> tuple[np.ndarray, np.ndarray]:
        """Level particles as they are; a trend particle as a Dirichlet on its line with Σα = Σw / 4 (a
        line's end point rests on about a quarter of the data its weights span)."""
        weights, rows = self._every_row()
        trend_total = np.maximum(self.moments[:, :, 0] / 4.0, self.prior.sum(axis=1))[..., None]
        return weights, self._full(np.concatenate([self.alpha, rows[len(LEVEL_RATES) :] * trend_total]))

    def concentration(self) -> np.ndarray:
        """The effective visits of the mixture, plus α₀. Its variance is, by the law of total variance,
        the particles' sampling variance with the weights held fixed, p(1 − p) Σ_kl w_k w_l Σ_t a_kt a_lt
        (a_kt = c_kt / (α₀ + Σ_t c_kt), particle k's normalised weight on visit t), plus the spread of
        the particles' rows about the mixture, Σ_k w_k (p_k − p)², which the data-driven weights turn
        into error (without it the 90 % intervals covered 88 %)."""
        weights, rows = self._every_row()
        prior = self.prior.sum(axis=1)
        scaled = weights.T / (self.reach + prior[:, None])  # n × k: w_k / (α₀ + Σ_t c_kt)
        within = np.einsum("nk,nl,nkl->n", scaled, scaled, self.overlap)
        mean = np.einsum("kn,knm->nm", weights, rows)
        spread = np.einsum("kn,knm->n", weights, (rows - mean[None]) ** 2)
        binomial = (mean * (1.0 - mean) * self.used).sum(axis=1)
        share = within + np.divide(spread, binomial, out=np.zeros(len(prior)), where=binomial > 0)
        return np.divide(1.0, share, out=np.zeros(len(prior)), where=within > 0) + prior


def steps(states: np.ndarray) -> Iterator[np.ndarray]:
    """A batch of visits as steps of distinct states, by position in the batch: step t holds every
    state's t-th visit in the batch, so rows that are independent can be updated together, each in
    its own order."""
    states = np.asarray(states, dtype=np.int64)
    order = np.argsort(states, kind="stable")
    ordered = states[order]
    starts = np.searchsorted(ordered, ordered, side="left")
    rank = np.empty(len(states), dtype=np.int64)
    rank[order] = np.arange(len(states)) - starts
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[by_rank], np.arange(rank.max(initial=-1) + 2))
    for t in range(len(bounds) - 1):
        yield by_rank[bounds[t] : bounds[t + 1]]


def forget_and_add(
    alpha: np.ndarray,
    rows: int | np.ndarray,
    events: int | np.ndarray,
    rate: float | np.ndarray,
    prior: np.ndarray,
    defined: np.ndarray,
    enabled: np.ndarray | None,
) -> None:
    """One visit to each of `rows` (distinct, or one state) with its event, in place: stabilised
    forgetting α ← λα + (1 − λ)α₀, then α_event += 1.

    `alpha` is n × m, or a stack of them (k × n × m) with a rate each (k values). Under a policy
    (`enabled`, one line per row) a visit says nothing about the events it disabled, so for those
    rows the update leaves the split between enabled and disabled mass as it was, and the split
    among the disabled events too (forgetting would otherwise pull them towards the prior's even
    split, and keep only their total). The event seen counts as allowed whatever its line says: a
    robot that breaks its policy must not make a row's enabled mass zero (the particle smoother's
    likelihoods then went to NaN, for good).
    """
    lam = np.asarray(rate, dtype=float).reshape(-1, 1, 1) if np.ndim(rate) else float(rate)
    a = alpha[..., rows, :]
    defined = defined[rows]
    seen = (..., events) if np.ndim(rows) == 0 else (..., np.arange(np.size(rows)), events)
    if enabled is not None:
        enabled = np.array(enabled, dtype=bool)
        enabled[seen] = True  # the event seen was allowed, whatever its policy said
    if enabled is None or not (defined & ~enabled).any():
        a = lam * a + (1.0 - lam) * prior[rows]
        a[seen] += 1.0
        alpha[..., rows, :] = a
        return
    allowed, blocked = defined & enabled, defined & ~enabled
    share = (a * allowed).sum(axis=-1) / np.maximum((a * defined).sum(axis=-1), 1e-300)
    within = a * blocked / np.maximum((a * blocked).sum(axis=-1, keepdims=True), 1e-300)
    a = lam * a + (1.0 - lam) * prior[rows]
    a[seen] += 1.0
    total = (a * defined).sum(axis=-1)
    enabled_part = a * (share * total / np.maximum((a * allowed).sum(axis=-1), 1e-300))[..., None]
    a = np.where(allowed, enabled_part, np.where(blocked, within * ((1.0 - share) * total)[..., None], a))
    alpha[..., rows, :] = a


MODES = ("cumulative", "forgetting", "pf")


def make_mode(name: str, plant: Plant, forgetting_rate: float = 0.99) -> Mode:
    """The estimator mode called `name`; an unknown name lists the ones that exist."""
    if name == "cumulative":
        return Cumulative(plant)
    if name == "forgetting":
        return Forgetting(plant, forgetting_rate)
    if name == "pf":
        return ParticleSmoother(plant)
    raise InputError(f"{name!r} is not an estimator mode; choose one of {MODES}")
