"""The estimator as a service: many robots, exactly-once counting, open-loop estimates.

`EstimatorCore.ingest(events)` takes decoded event maps from any robot of one plant, and
`ingest_columns(robot, columns)` one robot's events as columns (`protocol.event_columns`, the
agent's hot path, where every event is known to be valid). Counting is numpy on columns either way:
- each event map is checked against the plant (names, transition, `next`); a bad one is rejected
  with a reason and changes nothing;
- seq must rise by one per robot. A seq at or below the last counted one is rejected
  ("seq_not_increasing"), which is also what makes replays safe: nothing is counted twice. A seq
  further ahead is held back and the gap is reported, so the agent can fetch the missing events
  from the robot's durable log; held events are counted once the gap is filled;
- counts are kept per policy version, so the published Π̃ is the open-loop estimate
  (`estimator.censored`), not the closed-loop frequencies;
- a state never visited has no data: its row carries the prior, the plant's nominal π̃ (or π̃
  spread evenly over its events), never zeros, since a zero row would tell the supervisor that
  the state ends every string. Such rows are listed in the status as `prior_rows`.
`state()`/`restore()` give everything a checkpoint needs; held-back events are not in it, since
they are fetched again from the log.

Modes (`estimator.modes`): "cumulative" (default) publishes the exact censored MLE above; "forgetting"
and "pf" track drifting plants, fed every counted event in seq order with the enabled events of its
policy. Counts, and so exactly-once, are the same in every mode; a restarted forgetting/pf estimator
re-learns its drift state from the prior. Every robot also has a drift detector (`estimator.drift`);
its alarms come back in `Ingested.alarms`. The status carries 90 % intervals on Π̃ and μ, and the
Π̃ message the per-row posterior concentration, from which the supervisor draws posterior samples.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.censored import identify_row
from estimator.drift import Alarm, DriftDetector
from estimator.measure import measure_of
from estimator.modes import PRIOR, Mode, make_mode
from estimator.stopping import StoppingConfig, StoppingMonitor, stopping_report
from estimator.uncertainty import dirichlet_draws, mu_intervals, pi_tilde_intervals
from protocol.event_columns import EventColumns
from protocol.keys import KeyExprError, check_id
from protocol.plant import Plant

MAX_HELD_EVENTS = 1_000_000
INTERVAL_LEVEL = 0.9
INTERVAL_DRAWS = 64
INTERVAL_REFRESH_S = 1.0  # μ intervals take 64 solves: refresh them at most this often per robot


@dataclass
class Ingested:
    """What one `ingest` call did."""

    accepted: int = 0
    rejected: list[tuple[str, str, str]] = field(default_factory=list)  # (robot, reason, detail)
    gaps: dict[str, int] = field(default_factory=dict)  # robot → last counted seq
    alarms: list[tuple[str, Alarm]] = field(default_factory=list)  # (robot, drift alarm)


class RobotTrack:
    """One robot's counts, seq position and stopping-rule progress."""

    def __init__(self, plant: Plant, config: StoppingConfig, mode: Mode | None) -> None:
        self.plant = plant
        self.mode = mode
        self.drift = DriftDetector(plant)
        self.last_seq = 0
        self.by_version: dict[int, np.ndarray] = {}
        self.held: dict[int, tuple[int, int, int]] = {}
        self.monitor = StoppingMonitor(plant, config)
        self.head_seq = 0
        self.mismatch = ""
        self.changed = False

    @property
    def counts(self) -> np.ndarray:
        total = np.zeros(self.plant.delta.shape, dtype=np.int64)
        for counts in self.by_version.values():
            total += counts
        return total

    def count(self, columns: EventColumns, versions: list[int]) -> None:
        """Add counted events to the counts of their policy versions (`versions`: those in `columns`)
        and to the stopping rules."""
        s, e, v = columns.state, columns.event, columns.policy
        n, m = self.plant.n_states, self.plant.n_events
        for version in versions:
            pick = slice(None) if len(versions) == 1 else v == version
            flat = np.bincount(s[pick] * m + e[pick], minlength=n * m).reshape(n, m)
            if version in self.by_version:
                self.by_version[version] += flat
            else:
                self.by_version[version] = flat
        self.monitor.observe(s, e)
        self.changed = True

    def state(self) -> dict[str, Any]:
        return {
            "last_seq": self.last_seq,
            "head_seq": self.head_seq,
            "by_version": {str(k): v.ravel().tolist() for k, v in self.by_version.items()},
            "monitor": self.monitor.state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.last_seq = int(state["last_seq"])
        self.head_seq = int(state["head_seq"])
        shape = self.plant.delta.shape
        self.by_version = {int(k): np.array(v, dtype=np.int64).reshape(shape) for k, v in state["by_version"].items()}
        self.monitor.restore(state["monitor"])


class EstimatorCore:
    """Identification for every robot of one plant, plus the pooled fleet estimate."""

    def __init__(
        self,
        plant: Plant,
        config: StoppingConfig | None = None,
        mode: str = "cumulative",
        forgetting_rate: float = 0.99,
        seed: int = 0,
    ) -> None:
        self.plant = plant
        self.config = config or StoppingConfig()
        self.mode = mode
        self.forgetting_rate = forgetting_rate
        self.rng = np.random.default_rng(seed)
        make_mode(mode, plant, forgetting_rate)  # an unknown mode fails here, listing the known ones
        self.robots: dict[str, RobotTrack] = {}
        self.checked_ids: set[str] = set()  # robot ids that passed check_id (a regex: not per event)
        self.policies: dict[str, dict[int, np.ndarray]] = {}
        self.active_policy: dict[str, int] = {}
        self.interval_cache: dict[str, tuple[float, dict[str, Any]]] = {}

    def track(self, robot: str) -> RobotTrack:
        if robot not in self.robots:
            mode = None if self.mode == "cumulative" else make_mode(self.mode, self.plant, self.forgetting_rate)
            self.robots[robot] = RobotTrack(self.plant, self.config, mode)
        return self.robots[robot]

    def ingest(self, events: list[dict[str, Any]], robot: str | None = None) -> Ingested:
        """Count decoded event maps, each checked against the plant. `robot`: the caller has checked
        that every event names this robot (the agent checks each against its key)."""
        result = Ingested()
        by_robot: dict[str, list[dict[str, Any]]] = {robot: events} if robot is not None and events else {}
        if robot is None:
            for event in events:
                by_robot.setdefault(str(event["robot"]), []).append(event)
        for name, group in by_robot.items():
            if self._known(name, len(group), result):
                self._count(name, self._columns(name, group, result), result)
        return result

    def ingest_columns(self, robot: str, columns: EventColumns) -> Ingested:
        """Count one robot's events, already checked against the plant (`protocol.event_columns`)."""
        result = Ingested()
        if columns.size and self._known(robot, columns.size, result):
            self._count(robot, columns, result)
        return result

    def _known(self, robot: str, n_events: int, result: Ingested) -> bool:
        """Whether `robot` is a valid id (checked once per robot: it is a regex); its events are refused if not."""
        if robot not in self.checked_ids:
            try:
                check_id(robot)
            except KeyExprError as exc:
                result.rejected += [(robot, "bad_robot", str(exc))] * n_events
                return False
            self.checked_ids.add(robot)
            self.track(robot)
        return True

    def _columns(self, robot: str, events: list[dict[str, Any]], result: Ingested) -> EventColumns:
        """The events that the plant allows, as columns; each other one is rejected with its reason."""
        rows = []
        for event in events:
            try:
                rows.append((int(event["seq"]), *self._transition(event), int(event["policy"])))
            except ValueError as exc:
                reason, _, detail = str(exc).partition(": ")
                result.rejected.append((robot, reason, detail))
        return EventColumns.of_rows(rows)

    def _count(self, robot: str, columns: EventColumns, result: Ingested) -> None:
        """Count valid events exactly once, in seq order, holding back those after a gap."""
        track = self.robots[robot]
        if track.mismatch:
            result.rejected += [(robot, "plant_mismatch", track.mismatch)] * columns.size
            return
        seq = columns.seq
        if not columns.size:
            return
        if not track.held and seq[0] == track.last_seq + 1 and (seq[1:] - seq[:-1] == 1).all():  # the common case
            counted = columns
            track.last_seq = int(seq[-1])
            result.accepted += counted.size
        else:
            counted = self._one_by_one(robot, columns, result)
        track.head_seq = max(track.head_seq, track.last_seq)
        if counted.size:
            v = counted.policy
            versions = [int(v[0])] if (v == v[0]).all() else np.unique(v).tolist()  # mostly one
            track.count(counted, versions)
            self._follow(robot, counted, versions, result)
        if track.held:
            result.gaps[robot] = track.last_seq

    def _one_by_one(self, robot: str, columns: EventColumns, result: Ingested) -> EventColumns:
        """Each event on its own: refused as a repeat, held back for a gap, or counted; what is counted, in order."""
        counted = []
        track = self.robots[robot]
        for seq, state, event, policy in zip(*(c.tolist() for c in columns), strict=True):
            if seq <= track.last_seq or seq in track.held:
                result.rejected.append((robot, "seq_not_increasing", f"seq {seq} after {track.last_seq}"))
                continue
            if len(track.held) >= MAX_HELD_EVENTS:
                result.rejected.append((robot, "backlog_full", f"{len(track.held)} events wait for a gap"))
                continue
            track.head_seq = max(track.head_seq, seq)
            track.held[seq] = (state, event, policy)
            while track.last_seq + 1 in track.held:
                track.last_seq += 1
                counted.append((track.last_seq, *track.held.pop(track.last_seq)))
        result.accepted += len(counted)
        return EventColumns.of_rows(counted)

    def _follow(self, robot: str, counted: EventColumns, versions_seen: list[int], result: Ingested) -> None:
        """Feed the drift detector and the tracking mode, in seq order, with each event's policy."""
        track = self.robots[robot]
        known = self.policies.get(robot, {})
        states, events, versions = counted.state, counted.event, counted.policy
        censoring: dict[int, np.ndarray] = {  # per version seen, per state: does the policy disable events there?
            v: np.asarray(known[v].any(axis=1)) for v in versions_seen if v in known and known[v].any()
        }
        if censoring:  # a censored state's mix may move: that is no drift
            censored = np.zeros(states.size, dtype=bool)
            for v, rows in censoring.items():
                censored |= (versions == v) & rows[states]
            alarms = track.drift.observe_many(states[~censored], events[~censored])
        else:
            alarms = track.drift.observe_many(states, events)
        result.alarms += [(robot, alarm) for alarm in alarms]
        if track.mode is not None:
            for s, e, v in zip(states.tolist(), events.tolist(), versions.tolist(), strict=True):
                track.mode.observe(s, e, ~known[v][s] if v in censoring and censoring[v][s] else None)

    def _transition(self, event: dict[str, Any]) -> tuple[int, int]:
        plant = self.plant
        if event["state"] not in plant.state_index:
            raise ValueError(f"unknown_state: {event['state']!r}")
        if event["event"] not in plant.event_index:
            raise ValueError(f"unknown_event: {event['event']!r}")
        state, ev = plant.state_index[event["state"]], plant.event_index[event["event"]]
        target = plant.delta[state, ev]
        if target < 0 or plant.state_names[target] != event["next"]:
            raise ValueError(f"no_transition: {event['state']} --{event['event']}--> {event['next']}")
        if event["seq"] < 1 or event["policy"] < 0:
            raise ValueError(f"bad_field: seq {event['seq']} / policy {event['policy']} out of range")
        return state, ev

    def note_head(self, robot: str, seq: int) -> int | None:
        """The generator's latest seq; returns the last counted seq if events are missing."""
        track = self.track(robot)
        track.head_seq = max(track.head_seq, seq)
        return track.last_seq if not track.mismatch and track.head_seq > track.last_seq else None

    def note_policy(self, robot: str, version: int, disabled: list[list[str]]) -> None:
        """Remember which events policy `version` disables; raises ValueError on unknown pairs."""
        mask = np.zeros(self.plant.delta.shape, dtype=bool)
        for pair in disabled:
            if len(pair) != 2 or pair[0] not in self.plant.state_index or pair[1] not in self.plant.event_index:
                raise ValueError(f"unknown_pair: {pair!r} is not a (state, event) of the plant")
            mask[self.plant.state_index[pair[0]], self.plant.event_index[pair[1]]] = True
        self.policies.setdefault(robot, {})[version] = mask
        self.active_policy[robot] = max(version, self.active_policy.get(robot, 0))
        self.track(robot).changed = True

    def _groups(self, robots: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
        groups = []
        for robot in robots:
            known = self.policies.get(robot, {})
            for version, counts in self.robots[robot].by_version.items():
                mask = (
                    known.get(version, np.zeros(self.plant.delta.shape, dtype=bool))
                    if version == 0
                    else known.get(version)
                )
                if mask is not None:
                    groups.append((mask, counts))
        return groups

    def pi_tilde(self, robots: list[str]) -> np.ndarray:
        """The open-loop π̃̂ from these robots' events (pooled, and cumulative, when several)."""
        return self._estimate(robots)[0]

    def _estimate(self, robots: list[str]) -> tuple[np.ndarray, dict[tuple[int, int], str], np.ndarray]:
        """(π̃̂, the elements the data do not identify with their reason, each row's uncensored counts).

        Identifiability comes from the enabled sets the rows were seen under (`estimator.censored`):
        what the data leave open is filled with the prior, the plant's nominal π̃, as a row never
        visited is, and flagged; the tracking modes keep their own estimate but get the same flags."""
        groups = self._groups(robots)
        plant = self.plant
        total = sum((c for _, c in groups), np.zeros(plant.delta.shape, dtype=np.int64))
        visits = total.sum(axis=1)
        p = np.divide(total, visits[:, None], out=np.zeros(total.shape), where=visits[:, None] > 0)
        censored = np.zeros(plant.n_states, dtype=bool)
        uncensored = np.zeros(plant.delta.shape, dtype=np.int64)
        for mask, counts in groups:
            rows = (mask & plant.defined).any(axis=1)
            censored |= rows & (counts.sum(axis=1) > 0)
            uncensored += np.where(rows[:, None], 0, counts)
        unidentified: dict[tuple[int, int], str] = {}
        prior = self.prior
        for i in np.flatnonzero(censored):
            enabled = np.array([plant.defined[i] & ~mask[i] for mask, _ in groups])
            row_counts = np.array([counts[i] for _, counts in groups])
            p[i], reasons = identify_row(enabled, row_counts, plant.defined[i], prior[i])
            unidentified.update({(int(i), j): reason for j, reason in enumerate(reasons) if reason})
        mode = self.robots[robots[0]].mode if len(robots) == 1 else None
        if mode is None:
            pi_tilde, unvisited = p * (1.0 - plant.theta)[:, None], visits == 0
        else:
            pi_tilde, unvisited = mode.pi_tilde(), self.robots[robots[0]].counts.sum(axis=1) == 0
        pi_tilde[unvisited] = prior[unvisited]
        return pi_tilde, unidentified, uncensored

    def concentration(self, robots: list[str], counts: np.ndarray, uncensored: np.ndarray | None = None) -> np.ndarray:
        """Per row, the Σα of the posterior summary (see `estimator.uncertainty`). In the cumulative
        mode it rests on the row's uncensored visits, when it has any: a censored visit says nothing
        of the disabled events, so counting it would make the intervals too sure."""
        mode = self.robots[robots[0]].mode if len(robots) == 1 else None
        if mode is not None:
            return mode.concentration()
        visits = counts.sum(axis=1).astype(float)
        if uncensored is not None:
            visits = np.where(uncensored.sum(axis=1) > 0, uncensored.sum(axis=1), visits)
        return visits + PRIOR * self.plant.defined.sum(axis=1)

    @property
    def prior(self) -> np.ndarray:
        """π̃ for rows without data: the nominal one, or (1 − θ) spread evenly over the defined events."""
        plant = self.plant
        if plant.has_nominal:
            return plant.pi_nominal
        per_row = plant.defined.sum(axis=1, keepdims=True)
        return np.divide(
            plant.defined * (1.0 - plant.theta)[:, None], per_row, out=np.zeros(plant.delta.shape), where=per_row > 0
        )

    def messages(self, robot: str, seq: int, now: float, status: bool = True) -> dict[str, dict[str, Any]]:
        """The estimate messages of one robot (`robot` may be a fleet name with all robots), by kind."""
        return dict(self.message_stream(robot, seq, now, status))

    def message_stream(self, robot: str, seq: int, now: float, status: bool = True) -> Iterator[tuple[str, dict]]:
        """The same, built lazily in the order to publish them: μ first, since the supervisor waits on
        it, then Π̃, then (if `status`) the stopping rules and intervals, which cost the most. A caller
        that publishes each as it comes puts μ on the wire before the status is computed."""
        robots = [robot] if robot in self.robots else [r for r, t in self.robots.items() if not t.mismatch]
        pi_tilde, unidentified, uncensored = self._estimate(robots)
        counts = sum((self.robots[r].counts for r in robots), np.zeros(self.plant.delta.shape, dtype=np.int64))
        n_events = int(counts.sum())
        mu = measure_of(self.plant, pi_tilde)
        version = self.active_policy.get(robot, 0)
        disabled = self.policies.get(robot, {}).get(version)
        mu_supervised = (
            mu if disabled is None or not disabled.any() else measure_of(self.plant, pi_tilde, ~disabled, x0=mu)
        )
        head = {"robot": robot, "seq": seq, "t": now}
        yield (
            "mu",
            {
                **head,
                "states": list(self.plant.state_names),
                "mu": mu.tolist(),
                "mu_supervised": mu_supervised.tolist(),
                "policy": version,
                "n_events": n_events,
            },
        )
        concentration = self.concentration(robots, counts, uncensored)
        yield (
            "pi_tilde",
            {
                **head,
                "theta": self.plant.theta.tolist(),
                "states": list(self.plant.state_names),
                "events": list(self.plant.event_names),
                "pi_tilde": pi_tilde.tolist(),
                "counts": counts.tolist(),
                "n_events": n_events,
                "concentration": concentration.tolist(),
                "mode": self.mode if robot in self.robots else "cumulative",
                **self._evidence(robot, uncensored),
            },
        )
        if status:
            report = stopping_report(self.robots[robot].monitor, pi_tilde, counts) if robot in self.robots else {}
            yield (
                "status",
                {
                    **head,
                    "n_events": n_events,
                    "gaussian": report.get("gaussian", {}),
                    "perron_frobenius": report.get("perron_frobenius", {}),
                    "prior_rows": [self.plant.state_names[i] for i in np.flatnonzero(counts.sum(axis=1) == 0)],
                    "unidentified": [
                        [self.plant.state_names[i], self.plant.event_names[j], reason]
                        for (i, j), reason in sorted(unidentified.items())
                    ],
                    "intervals": self._intervals(robot, now, pi_tilde, concentration, disabled, counts, unidentified),
                },
            )

    def _evidence(self, robot: str, uncensored: np.ndarray) -> dict[str, Any]:
        """What the anytime-valid supervisor rests on: per row, the counts of its uncensored visits since
        its last drift alarm, and that segment's number (`estimator.drift`). A robot's estimate only."""
        if robot not in self.robots:
            return {}
        drift = self.robots[robot].drift
        return {"evidence": drift.evidence(uncensored).tolist(), "segments": list(drift.segments)}

    def _intervals(
        self,
        name: str,
        now: float,
        pi_tilde: np.ndarray,
        concentration: np.ndarray,
        disabled: np.ndarray | None,
        counts: np.ndarray,
        unidentified: dict[tuple[int, int], str],
    ) -> dict[str, Any]:
        """Intervals on π̃ (cheap, always fresh) and on μ (64 solves, refreshed every INTERVAL_REFRESH_S).
        An element the data do not identify gets its whole feasible range, [0, 1 − θ]."""
        lo, hi = pi_tilde_intervals(self.plant, pi_tilde, concentration, INTERVAL_LEVEL, observed=counts > 0)
        for i, j in unidentified:
            lo[i, j], hi[i, j] = 0.0, 1.0 - self.plant.theta[i]
        cached = self.interval_cache.get(name)
        if cached is None or now - cached[0] >= INTERVAL_REFRESH_S:
            draws = dirichlet_draws(self.plant, pi_tilde, concentration, self.rng, INTERVAL_DRAWS)
            mu_lo, mu_hi = mu_intervals(self.plant, draws, INTERVAL_LEVEL, None if disabled is None else ~disabled)
            cached = (now, {"mu_lo": mu_lo.tolist(), "mu_hi": mu_hi.tolist(), "mu_at": now})
            self.interval_cache[name] = cached
        return {"level": INTERVAL_LEVEL, "pi_tilde_lo": lo.tolist(), "pi_tilde_hi": hi.tolist(), **cached[1]}

    def state(self) -> dict[str, Any]:
        return {
            "robots": {r: t.state() for r, t in self.robots.items() if not t.mismatch},
            "policies": {r: {str(v): np.argwhere(m).tolist() for v, m in p.items()} for r, p in self.policies.items()},
        }

    def restore(self, state: dict[str, Any]) -> None:
        for robot, data in state["robots"].items():
            self.track(robot).restore(data)
        for robot, versions in state["policies"].items():
            for version, pairs in versions.items():
                mask = np.zeros(self.plant.delta.shape, dtype=bool)
                for i, j in pairs:
                    mask[i, j] = True
                self.policies.setdefault(robot, {})[int(version)] = mask
                self.active_policy[robot] = max(int(version), self.active_policy.get(robot, 0))
