"""The whole loop offline, many seeds in lockstep: Markov robots, the drift detectors that hold the
estimator's evidence, and a supervisor deciding every `every` events. No zenoh and no agent stack:
the same cores the agents run, fed as the estimator feeds them (only uncensored visits reach the
detector, as in `EstimatorCore`), so that a run of 100 seeds × 40 000 events takes seconds.

A `Strategy` is the supervisor under test: `Anytime` is lmid's (`supervisor.anytime.decide`,
batched over the seeds, with the explorer of `supervisor.explore` when asked), or with `box_rule`
the rule of before; `KnownRows` the same targeted test with every row but the given ones at its
true value; `Oracle` the true optimum of the plant at each step. Each seed's record (`Run`) lists
every change of the policy in force, the χ collected per step (the χ of the states entered), the
language measure of the policy in force on the true plant (μ of the initial state, what the
Fu–Ray–Lagoa optimum maximises), the detector's tests and alarms, and the probes made.

`wrong_acts` runs many streams of a stationary plant at once, the visits drawn row by row, for the
validity tests at boundary plants.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from estimator.anytime import row_bounds
from estimator.drift import DriftDetector
from estimator.measure import measures
from protocol.plant import Plant
from robot_sim.markov import MarkovRobot
from robot_sim.scenario import Scenario
from supervisor.anytime import anytime_policy, decide, held_states
from supervisor.explore import ExploreConfig, Explorer
from supervisor.optimal import TIE_TOL, synthesize
from supervisor.robust import box_verdicts
from supervisor.targeted import from_evidence, log_inverse_alphas, statistic, verdicts

Rule = Callable[[Plant, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, float], np.ndarray]


@dataclass
class Run:
    """One seed's closed loop."""

    changes: list[tuple[int, frozenset[tuple[str, str]]]] = field(default_factory=list)  # (event, set from then)
    decided: list[tuple[int, frozenset[tuple[str, str]]]] = field(default_factory=list)  # the rule's, before probes
    chi: list[float] = field(default_factory=list)  # χ collected in each step of `every` events
    measure: list[float] = field(default_factory=list)  # μ of the initial state under the policy in force, per step
    tests: int = 0
    alarms: int = 0
    probes: int = 0

    def in_force(self, k: int, decided: bool = False) -> frozenset[tuple[str, str]]:
        """The disabled set in force at event k (the rule's decision, with `decided`)."""
        current: frozenset[tuple[str, str]] = frozenset()
        for at, pairs in self.decided if decided else self.changes:
            if at > k:
                break
            current = pairs
        return current

    def first(
        self, wanted: set[tuple[str, str]], since: int = 0, present: bool = True, decided: bool = False
    ) -> int | None:
        """The first event ≥ `since` from which every pair of `wanted` is disabled (or, with
        `present=False`, none of them is), in force or (`decided`) as the rule decided it."""
        changes = self.decided if decided else self.changes
        for at, pairs in [(since, self.in_force(since, decided)), *[c for c in changes if c[0] > since]]:
            if (wanted <= pairs) if present else not (wanted & pairs):
                return at
        return None


class Strategy(Protocol):
    def observe(self, seed: int, states: np.ndarray, events: np.ndarray, published: np.ndarray) -> None:
        """The events of one seed's step, with the disabled mask they happened under."""

    def decide(
        self, k: int, detectors: list[DriftDetector], uncensored: np.ndarray, published: np.ndarray
    ) -> np.ndarray:
        """The disabled masks (seeds × n × m) to publish after event k; `uncensored`: each seed's
        counts of its uncensored visits (seeds × n × m), as the estimator keeps them."""


class Anytime:
    """lmid's supervisor: the anytime-valid rule on the detectors' evidence, with probes for the seeds
    given an `ExploreConfig` (one for all, or one or None per seed)."""

    def __init__(
        self,
        plant: Plant,
        seeds: int,
        confidence: float = 0.99,
        explore: ExploreConfig | list[ExploreConfig | None] | None = None,
        rule: Rule = decide,
    ) -> None:
        self.plant, self.alpha, self.rule = plant, 1.0 - confidence, rule
        self.decided = np.zeros((seeds, *plant.delta.shape), dtype=bool)
        self.segments: np.ndarray | None = None
        configs = explore if isinstance(explore, list) else [explore] * seeds
        self.explorers = [
            None if config is None else Explorer(plant, config, np.random.default_rng([7, s]))
            for s, config in enumerate(configs)
        ]

    def observe(self, seed: int, states: np.ndarray, events: np.ndarray, published: np.ndarray) -> None:
        pass  # the evidence is all it needs

    def decide(
        self, k: int, detectors: list[DriftDetector], uncensored: np.ndarray, published: np.ndarray
    ) -> np.ndarray:
        evidence = np.stack([d.evidence(u) for d, u in zip(detectors, uncensored, strict=True)])
        segments = np.array([d.segments for d in detectors], dtype=float)
        self.decided = self.rule(self.plant, evidence, segments, self.decided, self.segments, self.alpha)
        self.segments = segments
        out = self.decided.copy()
        for s, explorer in enumerate(self.explorers):
            if explorer is not None:
                out[s] &= ~explorer.step(k, self.decided[s], evidence[s])
        return out

    @property
    def probes(self) -> list[int]:
        return [0 if e is None else e.probes for e in self.explorers]


def box_rule(
    plant: Plant,
    evidence: np.ndarray,
    segments: np.ndarray,
    previous: np.ndarray,
    previous_segments: np.ndarray | None,
    alpha: float,
) -> np.ndarray:
    """The rule of before, with `decide`'s signature: the verdicts of the worst plant of the
    anytime-valid boxes of `estimator.anytime` instead of the targeted test."""
    lo, hi = row_bounds(plant, evidence, segments, alpha)
    negative, nonnegative = box_verdicts(plant, lo, hi, held_states(plant, previous))
    renewed = False if previous_segments is None else np.asarray(segments) > previous_segments
    return anytime_policy(plant, negative, nonnegative, previous, renewed)


class KnownRows(Anytime):
    """The targeted test as an oracle would run it: every row but `unknown` (state names) at its true
    value, known exactly; only the unknown rows' evidence and segments count."""

    def __init__(self, plant: Plant, scenario: Scenario, seeds: int, unknown: set[str], confidence: float = 0.99):
        super().__init__(plant, seeds, confidence)
        self.scenario = scenario
        self.unknown = np.isin(np.array(plant.state_names), sorted(unknown))

    def decide(
        self, k: int, detectors: list[DriftDetector], uncensored: np.ndarray, published: np.ndarray
    ) -> np.ndarray:
        evidence = np.stack([d.evidence(u) for d, u in zip(detectors, uncensored, strict=True)])
        segments = np.where(self.unknown, np.array([d.segments for d in detectors], dtype=float), 1.0)
        truth = self.scenario.pi_tilde(k) / (1.0 - self.plant.theta)[:, None]
        point, spread, visits = from_evidence(self.plant, evidence)
        point, spread = (np.where(self.unknown[:, None], x, truth) for x in (point, spread))
        mu, variance = statistic(self.plant, point, spread, np.where(self.unknown, visits, np.inf))
        negative, nonnegative = verdicts(mu, variance, log_inverse_alphas(self.plant, segments, self.alpha))
        renewed = False if self.segments is None else segments > self.segments
        self.decided = anytime_policy(self.plant, negative, nonnegative, self.decided, renewed)
        self.segments = segments
        return self.decided.copy()


class Oracle:
    """The Fu–Ray–Lagoa optimum of the true plant at each step."""

    def __init__(self, plant: Plant, scenario: Scenario) -> None:
        self.plant, self.scenario = plant, scenario

    def observe(self, seed: int, states: np.ndarray, events: np.ndarray, published: np.ndarray) -> None:
        pass  # it knows the truth

    def decide(
        self, k: int, detectors: list[DriftDetector], uncensored: np.ndarray, published: np.ndarray
    ) -> np.ndarray:
        return np.broadcast_to(synthesize(self.plant, self.scenario.pi_tilde(k)).disabled, published.shape)


def closed_loop(
    plant: Plant,
    scenario: Scenario,
    strategy: Strategy,
    seeds: Sequence[int],
    events: int,
    every: int = 50,
    min_events: int = 1700,
) -> list[Run]:
    """Every seed's `Run` of `events` events under `strategy`, which decides once `min_events` are in."""
    robots = [
        MarkovRobot(plant, scenario.pi_tilde(0), np.random.default_rng(s), restart_when_blocked=True) for s in seeds
    ]
    detectors = [DriftDetector(plant) for _ in seeds]
    runs = [Run() for _ in seeds]
    published = np.zeros((len(robots), *plant.delta.shape), dtype=bool)
    uncensored = np.zeros((len(robots), *plant.delta.shape), dtype=np.int64)
    n, m = plant.delta.shape
    entered_chi = plant.chi[np.where(plant.defined, plant.delta, 0)]
    truth = scenario.pi_tilde(0)
    for k in range(0, events, every):
        now = scenario.pi_tilde(k)
        changed, truth = not np.array_equal(now, truth), now
        draws = np.where(published, 0.0, truth)  # the policy's measure: its disabled events' mass is lost
        for run, value in zip(runs, measures(plant, draws)[:, plant.initial], strict=True):
            run.measure.append(float(value))
        for s, (robot, detector, run) in enumerate(zip(robots, detectors, runs, strict=True)):
            if changed:
                robot.set_pi_tilde(truth)
            states, evs = robot.run(every)
            strategy.observe(s, states, evs, published[s])
            free = ~published[s].any(axis=1)[states]
            run.alarms += len(detector.observe_many(states[free], evs[free]))
            uncensored[s] += np.bincount(states[free] * m + evs[free], minlength=n * m).reshape(n, m)
            run.chi.append(float(entered_chi[states, evs].sum()))
        if k + every < min_events:
            continue
        new = strategy.decide(k + every, detectors, uncensored, published)
        decided = getattr(strategy, "decided", new)
        for seed in np.flatnonzero((new != published).any(axis=(1, 2))).tolist():
            robots[seed].set_enabled(~new[seed])
            runs[seed].changes.append((k + every, _pairs(plant, new[seed])))
        for s, run in enumerate(runs):
            if run.in_force(k + every, decided=True) != (pairs := _pairs(plant, decided[s])):
                run.decided.append((k + every, pairs))
        published = np.array(new, dtype=bool)
    probes = strategy.probes if isinstance(strategy, Anytime) else [0] * len(runs)
    for run, detector, n in zip(runs, detectors, probes, strict=True):
        run.tests, run.probes = detector.tests, n
    return runs


def _pairs(plant: Plant, mask: np.ndarray) -> frozenset[tuple[str, str]]:
    rows, cols = np.nonzero(mask)
    return frozenset((plant.state_names[i], plant.event_names[j]) for i, j in zip(rows, cols, strict=True))


@dataclass(frozen=True)
class Streams:
    """What `wrong_acts` saw in each stream: the first wrong act's event (−1 if none) and the number
    of disables and re-enables made, right or wrong."""

    first_wrong: np.ndarray
    disables: np.ndarray
    enables: np.ndarray

    @property
    def ever_wrong(self) -> np.ndarray:
        return self.first_wrong >= 0


def wrong_acts(
    plant: Plant,
    pi_tilde: np.ndarray,
    seed: int,
    streams: int,
    events: int,
    every: int,
    alpha: float,
    rule: Rule = decide,
) -> Streams:
    """`streams` robots of the stationary plant `pi_tilde` in lockstep, the rule applied to the
    uncensored counts after every `every` events from the first on, its decisions installed at
    once, segments all 1 (no drift detector: the plant does not change). An act is wrong if it
    disables events into a state whose true μ*_j ≥ 0 or re-enables them into one whose μ*_j < 0.

    The visits are drawn row by row, not walked: in each block of `every` events, the states'
    visit counts are multinomial with the chain's stationary visit frequencies under the policy in
    force (`visit_frequencies`), and each row's events multinomial with its enabled events'
    probabilities. Given its visit counts, a row's evidence is then exactly what the chain gives;
    the counts themselves lose the chain's short-range correlation (a q16 self-loop comes in runs)."""
    rng = np.random.default_rng(seed)
    n, m = plant.delta.shape
    good = synthesize(plant, pi_tilde).mu >= -TIE_TOL
    targets = np.where(plant.defined, plant.delta, 0)
    disabled = np.zeros((streams, n, m), dtype=bool)
    counts = np.zeros((streams, n, m))
    first_wrong = np.full(streams, -1)
    disables, enables = np.zeros(streams, dtype=int), np.zeros(streams, dtype=int)
    ones = np.ones((streams, n))
    laws: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    for k in range(every, events + 1, every):
        keys = [mask.tobytes() for mask in disabled]
        for key, mask in zip(keys, disabled, strict=True):
            if key not in laws:
                laws[key] = visit_frequencies(plant, pi_tilde, mask)
        frequencies = np.stack([laws[key][0] for key in keys])
        rows = np.stack([laws[key][1] for key in keys])
        visits = rng.multinomial(every, frequencies)
        uncensored = ~disabled.any(axis=-1)
        counts += rng.multinomial(visits * uncensored, rows)
        new = rule(plant, counts, ones, disabled, ones, alpha)
        added, dropped = new & ~disabled, disabled & ~new
        wrong = (added & good[targets]).any(axis=(1, 2)) | (dropped & ~good[targets]).any(axis=(1, 2))
        first_wrong = np.where(wrong & (first_wrong < 0), k, first_wrong)
        disables += added.any(axis=(1, 2))
        enables += dropped.any(axis=(1, 2))
        disabled = new
    return Streams(first_wrong, disables, enables)


def visit_frequencies(plant: Plant, pi_tilde: np.ndarray, disabled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies (n,), rows (n, m)): the long-run share of events at each state of the chain that
    `MarkovRobot(restart_when_blocked=True)` walks under the disabled mask, and each row's event
    probabilities among its enabled events (a blocked row, never visited, gets its first event).
    A move into a blocked state is a move to the initial state, as the walker restarts there."""
    n, m = plant.delta.shape
    weights = np.where(plant.defined & ~disabled, pi_tilde, 0.0)
    totals = weights.sum(axis=1)
    blocked = totals <= 0
    rows = np.where(blocked[:, None], np.eye(m)[0], weights / np.where(blocked, 1.0, totals)[:, None])
    to = np.where(plant.defined, plant.delta, 0)
    to = np.where(blocked[to], plant.initial, to)
    moves = np.zeros((n, n))
    np.add.at(moves, (np.repeat(np.arange(n), m), to.ravel()), np.where(blocked[:, None], 0.0, rows).ravel())
    system = np.vstack([moves.T - np.eye(n), np.ones((1, n))])
    frequencies = np.linalg.lstsq(system, np.eye(n + 1)[-1], rcond=None)[0]
    frequencies = np.clip(frequencies, 0.0, None) * ~blocked
    return frequencies / frequencies.sum(), rows
