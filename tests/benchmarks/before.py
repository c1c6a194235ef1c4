"""The procedures of lmid as it was at commit 1d5d350, kept as the baselines of the decision benchmarks.

Each is the code of that commit, renamed, so that `python -m tests.benchmarks --only decisions ...`
prints today's figure beside the old one from the same run, on the same events:
- `OldDriftDetector`: the windowed G test of the last 300 visits against the reference's
  frequencies taken as exact, re-armed with the window that fired as the new reference, quiet for
  four windows' worth of events;
- `PerLook`: the confident supervisor, P(μ_j < 0) ≥ 0.95 under the proposal at every look (every
  50 events), on the mode's posterior (`confident_policy`, which was lmid's `supervisor.confident`
  until the physics loop too ran the anytime rule); in the cumulative mode on the censored MLE with
  Σα = N + ½m, as the service deployed it (the old swap benchmark used the naive frequency instead);
- `old_forget_and_add`: stabilised forgetting under censoring that keeps only the enabled/disabled
  split, so the disabled events relax towards the prior's even split;
- `old_concentration` and `old_intervals`: the posterior's Σα (moment-matched; the pf's particles'
  weighted Σα) and its equal-tailed Beta quantiles;
- rule 1 read per element only, "overall" over every visited state.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.special import betaincinv
from scipy.stats import chi2

from estimator.censored import open_loop_row
from estimator.drift import DriftDetector
from estimator.measure import measures
from estimator.modes import PRIOR, Mode, make_mode
from estimator.uncertainty import dirichlet_draws
from protocol.errors import InputError
from protocol.plant import Plant
from supervisor.optimal import synthesize


@dataclass(frozen=True)
class OldAlarm:
    state: int
    event_index: int
    statistic: float
    threshold: float


class OldDriftDetector:
    """The window moves in chunks of `check_every` visits, the spacing of the tests: a visit only
    joins its state's open chunk, and a full chunk enters the window, pushing the oldest one into
    the reference. At every test this is exactly the last `window` visits, and `observe_many`, the
    estimator's hot path, does Python work per state and per chunk, not per event (the counts are
    plain Python lists: a numpy element update costs more than the arithmetic it does)."""

    def __init__(self, plant: Plant, window: int = 300, alpha: float = 1e-4, check_every: int = 25) -> None:
        if window <= 0 or check_every <= 0 or window % check_every:
            raise InputError(f"drift window {window} must be a positive multiple of check_every {check_every}")
        self.plant, self.window, self.alpha, self.check_every = plant, window, alpha, check_every
        n, m = plant.delta.shape
        self.open_chunks: list[list[int]] = [[] for _ in range(n)]  # each state's visits since its last test
        self.chunks = [deque[list[int]]() for _ in range(n)]  # per-event counts of the window's chunks
        self.window_rows = [[0] * m for _ in range(n)]
        self.reference_rows = [[0] * m for _ in range(n)]
        self.reference_totals = [0] * n
        self.quiet_until = [0] * n
        self.support = [np.flatnonzero(row).tolist() for row in plant.defined]
        self.thresholds = chi2.ppf(1 - alpha, np.maximum(plant.defined.sum(axis=1) - 1, 1)).tolist()  # once
        self.seen = 0
        self.tests = 0

    def window_counts(self, state: int) -> np.ndarray:
        """The counts of the state's last `window` visits up to its latest test, per event."""
        return np.array(self.window_rows[state], dtype=float)

    def observe(self, state: int, event: int) -> OldAlarm | None:
        """Take one event; return an alarm if this state's recent behaviour left its reference (the
        per-event callers' form: the pf mode's restarts; `observe_many` is the same for a batch)."""
        chunk = self.open_chunks[state]
        chunk.append(event)
        self.seen += 1
        if len(chunk) < self.check_every:
            return None
        self.open_chunks[state] = []
        return self._close_chunk(state, chunk, self.seen)

    def observe_many(self, states: np.ndarray, events: np.ndarray) -> list[OldAlarm]:
        """Take events (int arrays) in order; the alarms they raise, in order.

        The batch is grouped by state with one stable sort, so the Python work is per state visited
        and per chunk closed, not per event; within a state, visits keep their order."""
        states, events = np.asarray(states, dtype=np.int64), np.asarray(events, dtype=np.int64)
        order = states.argsort(kind="stable")
        sorted_states = states[order]
        changes = ((sorted_states[1:] != sorted_states[:-1]).nonzero()[0] + 1).tolist()
        bounds = [0, *changes, states.size] if states.size else []  # each state's run in the sorted batch
        grouped_events, positions = events[order].tolist(), order.tolist()
        alarms = []
        size = self.check_every
        for start, stop in itertools.pairwise(bounds):
            state = int(sorted_states[start])
            earlier = self.open_chunks[state]  # visits of the open chunk, from earlier batches
            pending = earlier + grouped_events[start:stop]
            full = len(pending) - len(pending) % size
            for end in range(size, full + 1, size):  # visit `end - 1` of `pending` closes a chunk
                position = positions[start + end - 1 - len(earlier)]
                alarm = self._close_chunk(state, pending[end - size : end], self.seen + position + 1)
                if alarm is not None:
                    alarms.append(alarm)
            self.open_chunks[state] = pending[full:]
        self.seen += states.size
        alarms.sort(key=lambda alarm: alarm.event_index)
        return alarms

    def _close_chunk(self, state: int, chunk: list[int], seen: int) -> OldAlarm | None:
        """Slide the state's window by one chunk, then test it (`seen`: events observed so far)."""
        support = self.support[state]
        counts = [chunk.count(j) for j in support]  # per defined event: only those can occur
        window, chunks = self.window_rows[state], self.chunks[state]
        chunks.append(counts)
        for j, c in zip(support, counts, strict=True):
            window[j] += c
        if len(chunks) * self.check_every > self.window:
            reference = self.reference_rows[state]
            for j, c in zip(support, chunks.popleft(), strict=True):
                window[j] -= c
                reference[j] += c
            self.reference_totals[state] += self.check_every
        if len(chunks) * self.check_every < self.window:
            return None
        if seen < self.quiet_until[state] or self.reference_totals[state] < self.window:
            return None
        self.tests += 1  # the one line added to the old code: its tests, counted as lmid's are
        statistic, threshold = self._g(state), self.thresholds[state]
        if statistic <= threshold:
            return None
        self.quiet_until[state] = seen + self.window * 4
        self.reference_rows[state] = list(window)  # the new behaviour becomes the reference
        self.reference_totals[state] = self.window
        return OldAlarm(state, seen, statistic, threshold)

    def _g(self, state: int) -> float:
        """G over the state's defined events, the reference smoothed by ½ per event (a few of
        them: plain floats beat numpy here)."""
        support, observed, reference = self.support[state], self.window_rows[state], self.reference_rows[state]
        scale = sum(observed[j] for j in support) / (sum(reference[j] for j in support) + 0.5 * len(support))
        statistic = 0.0
        for j in support:
            if observed[j]:
                statistic += observed[j] * math.log(observed[j] / ((reference[j] + 0.5) * scale))
        return 2.0 * statistic


def old_forget_and_add(
    alpha: np.ndarray, event: int, rate: float, prior: np.ndarray, defined: np.ndarray, enabled: np.ndarray | None
) -> None:
    """One visit to one row, in place, as commit 1d5d350 did it."""
    censored = enabled is not None and bool((defined & ~enabled).any())
    if censored and enabled is not None:
        allowed, blocked = defined & enabled, defined & ~enabled
        share = alpha[..., allowed].sum(axis=-1) / np.maximum(alpha[..., defined].sum(axis=-1), 1e-300)
    alpha *= rate
    alpha += (1.0 - rate) * prior
    alpha[..., event] += 1.0
    if censored:
        total = alpha[..., defined].sum(axis=-1)
        for mask, part in ((allowed, share), (blocked, 1.0 - share)):
            scale = part * total / np.maximum(alpha[..., mask].sum(axis=-1), 1e-300)
            alpha[..., mask] *= np.asarray(scale)[..., None]


def old_concentration(mode: Mode) -> np.ndarray:
    """The Σα the old modes published: the forgetting Dirichlet's own, the pf's particles' weighted;
    the cumulative service's N + ½m."""
    weights, alpha = mode.alphas()
    return np.einsum("kn,kn->n", weights, alpha.sum(axis=2))


def old_intervals(
    plant: Plant, mean_pi_tilde: np.ndarray, concentration: np.ndarray, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """The old equal-tailed Beta(p·Σα, (1 − p)·Σα) quantiles."""
    scale = (1.0 - plant.theta)[:, None]
    rows, cols = np.nonzero(plant.defined)
    p = np.clip(mean_pi_tilde[rows, cols] / scale[rows, 0], 0.0, 1.0)
    c = np.maximum(concentration[rows], 1e-3)
    a, b = np.maximum(p * c, 1e-9), np.maximum((1 - p) * c, 1e-9)
    lo, hi = np.zeros(plant.delta.shape), np.zeros(plant.delta.shape)
    lo[rows, cols] = betaincinv(a, b, (1 - level) / 2) * scale[rows, 0]
    hi[rows, cols] = betaincinv(a, b, (1 + level) / 2) * scale[rows, 0]
    return lo, hi


def confident_policy(
    plant: Plant, mean_pi_tilde: np.ndarray, draws: np.ndarray, previous: np.ndarray, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """(disabled mask, P(μ < 0) per state under the proposal) from the posterior mean and draws (S×n×m).

    `synthesize` on the posterior mean proposes a policy; each decision that differs from the one in
    force is then checked against the posterior: with μ computed under the proposal for each draw,
    disabling an event into q_j needs P(μ_j < 0) ≥ `confidence`, re-enabling one P(μ_j ≥ 0) ≥
    `confidence`; unsure decisions keep their value. It bounds each look's error, not the run's."""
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


class PerLook:
    """Today's supervisor for the lockstep loop of `tests.support.closed_loop`: per seed, the mode's
    estimate and Σα (as the estimate message carried them), 64 Dirichlet draws and
    `confident_policy` at every look. Draws are made only when the point estimate's optimum differs
    from the policy in force, the only case in which `confident_policy` looks at them."""

    def __init__(self, plant: Plant, mode: str, seeds: int, confidence: float = 0.95, draws: int = 64) -> None:
        self.plant, self.mode, self.confidence, self.draws = plant, mode, confidence, draws
        self.modes = [make_mode(mode, plant) for _ in range(seeds)] if mode != "cumulative" else []
        self.groups: list[dict[bytes, tuple[np.ndarray, np.ndarray]]] = [{} for _ in range(seeds)]
        self.rngs = [np.random.default_rng([2, s]) for s in range(seeds)]
        self.decided = np.zeros((seeds, *plant.delta.shape), dtype=bool)
        self.visits = np.zeros((seeds, plant.n_states))

    def observe(self, seed: int, states: np.ndarray, events: np.ndarray, published: np.ndarray) -> None:
        n, m = self.plant.delta.shape
        self.visits[seed] += np.bincount(states, minlength=n)
        if not self.modes:
            counts = self.groups[seed].setdefault(published.tobytes(), (published.copy(), np.zeros((n, m))))[1]
            counts += np.bincount(states * m + events, minlength=n * m).reshape(n, m)
            return
        mode, censored = self.modes[seed], published.any(axis=1)[states]
        mode.update(states[~censored], events[~censored])
        for state, event in zip(states[censored].tolist(), events[censored].tolist(), strict=True):
            mode.observe(state, event, ~published[state])

    def decide(
        self, k: int, detectors: list[DriftDetector], uncensored: np.ndarray, published: np.ndarray
    ) -> np.ndarray:
        plant = self.plant
        for seed in range(len(self.decided)):
            pi_tilde, concentration = self._estimate(seed)
            if np.array_equal(synthesize(plant, pi_tilde).disabled, self.decided[seed]):
                continue
            draws = dirichlet_draws(plant, pi_tilde, concentration, self.rngs[seed], self.draws)
            self.decided[seed], _ = confident_policy(plant, pi_tilde, draws, self.decided[seed], self.confidence)
        return self.decided.copy()

    def _estimate(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        plant = self.plant
        prior = plant.nominal_pi_tilde()
        unvisited = self.visits[seed] == 0
        if self.modes:
            mode = self.modes[seed]
            pi_tilde = mode.pi_tilde()
            concentration = old_concentration(mode)
        else:
            groups = list(self.groups[seed].values())
            total = sum(c for _, c in groups)
            visits = total.sum(axis=1)
            p = np.divide(total, visits[:, None], out=np.zeros(total.shape), where=visits[:, None] > 0)
            for i in range(plant.n_states):
                if any((mask[i] & plant.defined[i]).any() and counts[i].sum() for mask, counts in groups):
                    enabled = np.array([plant.defined[i] & ~mask[i] for mask, _ in groups])
                    p[i] = open_loop_row(enabled, np.array([counts[i] for _, counts in groups]))[0]
            pi_tilde = p * (1.0 - plant.theta)[:, None]
            concentration = visits + PRIOR * plant.defined.sum(axis=1)
        pi_tilde[unvisited] = prior[unvisited]
        return pi_tilde, concentration
