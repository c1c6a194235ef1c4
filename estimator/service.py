"""The estimator as a service: many robots, exactly-once counting, open-loop estimates.

`EstimatorCore.ingest(robot, columns)` takes one robot's events as columns (`protocol.event_columns`
has checked each against the plant), and counts them with numpy:
- each robot's `estimator.sequence.Sequence` decides what to count: every seq exactly once, in
  order, repeats dropped (which makes replays safe), seqs ahead of a gap held back (bounded) until
  the agent has fetched the missing ones from the robot's durable log, declared gaps known-missing;
- counts are kept per policy version, so the published Π̃ is the open-loop estimate
  (`estimator.censored`), not the closed-loop frequencies;
- a state never visited has no data: its row carries the prior, the plant's nominal π̃ (or π̃
  spread evenly over its events), never zeros, since a zero row would tell the supervisor that
  the state ends every string. Such rows are listed in the status as `prior_rows`.
What goes out is built here: `message_stream` (one robot's or the fleet's estimate, μ first),
`rest_stream` (its Π̃ and status), and `estimate_batches` (one tick of a shard, the typed
`protocol.inbound.EstimateBatch` that `protocol.batches` encodes), all from the same π̃ and μ code.
`state()`/`restore()` give everything a checkpoint needs, checked when it is read
(`estimator.checkpoint.check_state`): counts, seq position, policies, and the drift detector's
segments, so that the evidence and its segment numbers go on across a restart. Held-back events
are not in it, since they are fetched again from the log, nor are the detector's test windows.
Estimates are about a `Target`: a `Robot`, or the `Fleet` of every robot of the plant.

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

from estimator.batch import SMALL_BATCH, plain_pi_tilde, stacked_measures
from estimator.catchup import AskAlive, CatchUp, Stalled
from estimator.censored import RowMemory
from estimator.columns import Columns
from estimator.drift import CHECK_EVERY, Alarm, DriftDetector
from estimator.lane import Rules, Tick, count, eligible
from estimator.modes import PRIOR, Mode, make_mode
from estimator.sequence import DeclaredGap, Sequence
from estimator.stopping import StoppingConfig, StoppingMonitor, stopping_report
from estimator.uncertainty import dirichlet_draws, mu_intervals, pi_tilde_intervals
from protocol.errors import Reason, Rejected, SolverError
from protocol.event_columns import EventColumns
from protocol.inbound import EstimateBatch
from protocol.keys import Fleet, Robot, Target
from protocol.plant import Plant

INTERVAL_LEVEL = 0.9
INTERVAL_DRAWS = 64
INTERVAL_REFRESH_S = 1.0  # μ intervals take 64 solves: refresh them at most this often per robot
BATCH_ROBOTS = 2000  # robots in one estimate batch: about 1 KB each at most, well below the payload bound


@dataclass
class Ingested:
    """What one `ingest` (or `declare_gap`) call did for one robot."""

    accepted: int = 0
    repeats: int = 0  # seqs already counted (replays overlap by design)
    refused: list[Rejected] = field(default_factory=list)
    behind: bool = False  # seqs are known that are not counted yet: fetch them from the log
    alarms: list[Alarm] = field(default_factory=list)
    gaps: list[DeclaredGap] = field(default_factory=list)  # gaps opened

    @property
    def eventful(self) -> bool:
        """Whether a caller has more to do than publish the news: refusals, repeats, gaps, alarms, or behind."""
        return bool(self.refused or self.repeats or self.gaps or self.alarms or self.behind)


class RobotTrack:
    """One robot's counts, seq position and stopping-rule progress, kept in its slot of the shard's
    `estimator.columns.Columns` (the counts of policy versions older than its newest in `older`)."""

    def __init__(self, plant: Plant, config: StoppingConfig, mode: Mode | None, columns: Columns) -> None:
        self.plant = plant
        self.mode = mode
        self.drift = DriftDetector(plant)
        self.sequence = Sequence()
        self.monitor = StoppingMonitor(plant, config)
        self.older: dict[int, np.ndarray] = {}
        self._mismatch = ""
        self.columns = columns
        self.total: np.ndarray  # views of the slot, set by `bind`
        self.current: np.ndarray
        self.slot = columns.add(self)

    def bind(self, columns: Columns, slot: int) -> None:
        """Keep this track in slot `slot` of `columns` (again, after they grew)."""
        self.columns, self.slot = columns, slot
        self.total = columns.total[slot]  # the sum over every version, kept as it grows
        self.current = columns.current[slot]  # the counts under version `columns.version[slot]`
        self.sequence.bind(columns.seq[slot])
        self.monitor.bind(columns, slot)
        self.drift.bind(columns, slot)

    @property
    def mismatch(self) -> str:
        """Why this robot is not counted (its plant is not ours), or empty."""
        return self._mismatch

    @mismatch.setter
    def mismatch(self, detail: str) -> None:
        self._mismatch = detail
        if detail:
            self.columns.lane[self.slot] = False

    @property
    def last_seq(self) -> int:
        return self.sequence.last_seq

    @property
    def counts(self) -> np.ndarray:
        """Every counted event per (state, event), over all policy versions (a copy)."""
        return self.total.copy()

    @property
    def version(self) -> int:
        """The newest policy version counted under (0 before any)."""
        return int(self.columns.version[self.slot])

    @property
    def by_version(self) -> dict[int, np.ndarray]:
        """The counts per policy version counted under (the newest one a view of the slot)."""
        if not self.columns.used[self.slot]:
            return dict(self.older)
        return {**self.older, self.version: self.current}

    def count(self, columns: EventColumns, versions: list[int]) -> None:
        """Add counted events to the counts of their policy versions (`versions`: those in `columns`)
        and to the stopping rules."""
        s, e, v = columns.state, columns.event, columns.policy
        n, m = self.plant.n_states, self.plant.n_events
        for version in versions:
            pick = slice(None) if len(versions) == 1 else v == version
            flat = np.bincount(s[pick] * m + e[pick], minlength=n * m).reshape(n, m)
            self._of_version(version)[...] += flat
            self.total += flat
        self.monitor.observe(s, e)

    def count_few(self, states: list[int], events: list[int], version: int) -> None:
        """The same for a few events of one policy version, as lists, element by element: numpy's
        fixed cost per call is the larger there."""
        counts, total = self._of_version(version), self.total
        for state, event in zip(states, events, strict=True):
            counts[state, event] += 1
            total[state, event] += 1
        self.monitor.observe_few(states, events)

    def _of_version(self, version: int) -> np.ndarray:
        """The counts under policy `version`, created empty the first time. A version newer than the
        slot's takes the slot (the one before moves to `older`), so live events count in the slot."""
        columns, slot = self.columns, self.slot
        newest = int(columns.version[slot])
        if version == newest:
            columns.used[slot] = True
            return self.current
        if version > newest:
            if columns.used[slot]:
                self.older[newest] = self.current.copy()
            self.current[...] = self.older.pop(version, 0)
            columns.version[slot], columns.used[slot] = version, True
            return self.current
        counts = self.older.get(version)
        if counts is None:
            counts = self.older[version] = np.zeros(self.plant.delta.shape, dtype=np.int64)
        return counts

    def state(self) -> dict[str, Any]:
        return {
            **self.sequence.state(),
            "by_version": {str(k): v.ravel().tolist() for k, v in sorted(self.by_version.items())},
            "monitor": self.monitor.state(),
            "drift": self.drift.state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.sequence.restore(state)
        shape = self.plant.delta.shape
        versions = {int(k): np.array(v, dtype=np.int64).reshape(shape) for k, v in state["by_version"].items()}
        newest = max(versions, default=0)
        columns, slot = self.columns, self.slot
        self.current[...] = versions.pop(newest, 0)
        columns.version[slot], columns.used[slot] = newest, bool(state["by_version"])
        self.older = versions
        self.total[...] = sum(versions.values(), self.current.copy())
        self.monitor.restore(state["monitor"])
        self.drift.restore(state["drift"])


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
        self.policies: dict[str, dict[int, np.ndarray]] = {}
        self.active_policy: dict[str, int] = {}
        self.interval_cache: dict[Target, tuple[float, dict[str, Any]]] = {}
        self.changed: dict[str, None] = {}  # robots whose estimate has news since the caller last took it
        self.censored_rows: dict[str, dict[int, np.ndarray | None]] = {}  # `_censored_rows`, remembered
        self.plain: dict[str, bool] = {}  # `_uncensored`, remembered until it may change
        self.catchup = CatchUp()  # robots behind their head: paging their logs, and for how long
        self.columns = Columns(plant, CHECK_EVERY)  # every track's hot state, a slot each
        self.by_slot: list[RobotTrack] = []
        self.rules = Rules.of(plant, self.config)
        self.rows = RowMemory()  # the censored rows' MLEs, by their inputs
        self.cells = np.argwhere(plant.defined)  # the plant's transitions: what the wire carries of an n×m matrix

    def track(self, robot: str) -> RobotTrack:
        track = self.robots.get(robot)
        if track is None:
            mode = None if self.mode == "cumulative" else make_mode(self.mode, self.plant, self.forgetting_rate)
            track = self.robots[robot] = RobotTrack(self.plant, self.config, mode, self.columns)
            self.by_slot.append(track)
            self._relane(robot)
        return track

    def _relane(self, robot: str) -> None:
        """Whether the robot's next live events may take the tick's array path (`estimator.lane`), and
        where its newest policy version disables events: looked at again whenever either may change."""
        track = self.robots[robot]
        slot, version = track.slot, track.version
        known = version == 0 or version in self.policies.get(robot, {})
        self.columns.lane[slot] = known and not track.mismatch and track.mode is None and not track.sequence.held
        rows = self._censored_rows(robot, version) if known else None
        self.columns.censored[slot] = False if rows is None else rows

    def take_news(self) -> list[str]:
        """The robots whose estimate has news since the last call (a plant mismatch has none), in the order
        their news came; from now on news is gathered afresh."""
        news, self.changed = self.changed, {}
        return [robot for robot in news if not self.robots[robot].mismatch]

    def keep_news(self, robots: dict[str, None]) -> None:
        """Put back news the caller took and could not publish yet: the next `take_news` gives it again."""
        self.changed.update(robots)

    def ingest_tick(self, items: list[tuple[str, EventColumns]]) -> dict[str, Ingested]:
        """Count one tick's live events of several robots (a robot's items are joined in order): those the lane can
        take all at once (`estimator.lane`), the others robot by robot (`ingest`), to the same state.
        Returns what a caller must act on: each robot's `Ingested` if it has refusals, repeats, gaps,
        alarms, or is behind (the others counted their events and have news)."""
        if len({robot for robot, _ in items}) < len(items):  # a robot twice: its events as one item, in order
            merged: dict[str, list[EventColumns]] = {}
            for robot, events in items:
                merged.setdefault(robot, []).append(events)
            items = [(robot, EventColumns.joined(parts)) for robot, parts in merged.items()]
        if len(items) == 1:  # nothing to do at once: the per-robot path, without the lane's set-up
            robot, events = items[0]
            result = self.ingest(robot, events)
            return {robot: result} if result.eventful else {}
        tracks = [self.track(robot) for robot, _ in items]
        columns = self.columns
        sizes = np.array([c.size for _, c in items], dtype=np.int64)
        joined = EventColumns.joined([c for _, c in items])
        slots = np.array([t.slot for t in tracks], dtype=np.int64)
        tick = Tick(slots, sizes, *joined)
        ok = eligible(columns, tick) & (sizes <= SMALL_BATCH) if sizes.all() else np.zeros(len(items), dtype=bool)
        results: dict[str, Ingested] = {}
        for k in np.flatnonzero(~ok).tolist():
            robot, events = items[k]
            result = self.ingest(robot, events)
            if result.eventful:
                results[robot] = result
        if not ok.any():
            return results
        if not ok.all():
            picked = np.repeat(ok, sizes)
            tick = Tick(slots[ok], sizes[ok], *(c[picked] for c in joined))
        lane = [items[k][0] for k in np.flatnonzero(ok).tolist()]
        for k, alarm in count(columns, self.plant, self.rules, tick, self._close_chunk):
            robot = lane[k]
            results.setdefault(robot, Ingested(accepted=int(tick.sizes[k]))).alarms.append(alarm)
        censored = columns.censored[tick.slots].any(axis=1)
        behind = columns.seq[tick.slots, 1] > columns.seq[tick.slots, 0]
        for k in np.flatnonzero(censored | behind).tolist():
            robot = lane[k]
            if censored[k]:
                self.plain.pop(robot, None)  # counts under a policy that disables events: look again
            if behind[k]:
                results.setdefault(robot, Ingested(accepted=int(tick.sizes[k]))).behind = True
        self.changed.update(dict.fromkeys(lane))
        return results

    def _close_chunk(self, slot: int, state: int, chunk: bytes, seen: int) -> Alarm | None:
        return self.by_slot[slot].drift._close_chunk(state, chunk, seen)

    def ingest(self, robot: str, columns: EventColumns, trusted: bool = False) -> Ingested:
        """Count one robot's events (valid events of the plant, as `protocol.event_columns` gives
        them); `trusted`: they come from the robot's durable log."""
        track = self.track(robot)
        if track.mismatch:
            return Ingested(refused=[Rejected(Reason.PLANT_MISMATCH, track.mismatch)] if columns.size else [])
        taken = track.sequence.take(columns, trusted)
        result = Ingested(repeats=taken.repeats)
        if taken.too_far:
            last = track.last_seq
            result.refused.append(Rejected(Reason.SEQ_TOO_FAR, f"{taken.too_far} events beyond seq {last + 1}"))
        self._count(robot, taken.counted, result)
        return result

    def declare_gap(self, robot: str, first: int, last: int, reason: str) -> Ingested:
        """Seqs `first`..`last` of `robot` name no event anyone can give: known-missing from now on."""
        track = self.track(robot)
        taken = track.sequence.declare(first, last, reason)
        result = Ingested(gaps=taken.gaps)
        self._count(robot, taken.counted, result)
        if taken.gaps:
            self.changed[robot] = None
        return result

    def _count(self, robot: str, counted: EventColumns, result: Ingested) -> None:
        track = self.robots[robot]
        if counted.size:
            v = counted.policy
            versions = [int(v[0])] if len(v) == 1 or (v == v[0]).all() else np.unique(v).tolist()  # mostly one
            censoring: dict[int, np.ndarray] = {  # per version, per state: does the policy disable events there?
                x: rows for x in versions if (rows := self._censored_rows(robot, x)) is not None
            }
            if self.plain.get(robot) and (
                censoring or any(x and x not in self.policies.get(robot, {}) for x in versions)
            ):
                del self.plain[robot]  # counts under a policy that disables events, or unknown: look again
            if counted.size <= SMALL_BATCH and len(versions) == 1 and not censoring and track.mode is None:
                states, events = counted.state.tolist(), counted.event.tolist()  # the shard's usual batch
                track.count_few(states, events, versions[0])
                result.alarms += track.drift.observe_few(states, events)
            else:
                track.count(counted, versions)
                self._follow(robot, counted, censoring, result)
            self.changed[robot] = None
            result.accepted = counted.size
        result.behind = track.sequence.behind
        self._relane(robot)

    def _follow(self, robot: str, counted: EventColumns, censoring: dict[int, np.ndarray], result: Ingested) -> None:
        """Feed the drift detector and the tracking mode, in seq order, with each event's policy
        (`censoring`: per version seen that disables events, the states where it does)."""
        track = self.robots[robot]
        known = self.policies.get(robot, {})
        states, events, versions = counted.state, counted.event, counted.policy
        if censoring:  # a censored state's mix may move: that is no drift
            censored = np.zeros(states.size, dtype=bool)
            for v, rows in censoring.items():
                censored |= (versions == v) & rows[states]
            alarms = track.drift.observe_many(states[~censored], events[~censored])
        else:
            alarms = track.drift.observe_many(states, events)
        result.alarms += alarms
        if track.mode is not None:
            enabled = None
            if censoring:  # each censored event with the row its policy allowed; the rest allowed everything
                enabled = np.ones((states.size, self.plant.n_events), dtype=bool)
                for v, rows in censoring.items():
                    pick = np.flatnonzero((versions == v) & rows[states])
                    enabled[pick] = ~known[v][states[pick]]
            track.mode.update(states, events, enabled)

    def _censored_rows(self, robot: str, version: int) -> np.ndarray | None:
        """Per state, whether policy `version` of `robot` disables events there; None if it disables
        nothing or is not known (remembered per robot until its next policy)."""
        rows = self.censored_rows.setdefault(robot, {})
        if version not in rows:
            mask = self.policies.get(robot, {}).get(version)
            rows[version] = mask.any(axis=1) if mask is not None and mask.any() else None
        return rows[version]

    def note_head(self, robot: str, seq: int) -> bool:
        """The generator's latest seq; whether events are known that are not counted yet."""
        track = self.track(robot)
        track.sequence.note_head(seq)
        return not track.mismatch and track.sequence.behind

    def drop_head(self, robot: str) -> int:
        """Forget a head the log does not bear out (`estimator.catchup` decided); its status says so.
        Returns the head dropped."""
        self.changed[robot] = None
        return self.robots[robot].sequence.forget_head()

    def sweep_behind(self, now: float) -> list[Stalled | AskAlive]:
        """`CatchUp.sweep` over the tracks; a stalled robot's estimate goes out again, with `behind_s`."""
        effects = self.catchup.sweep(now, lambda robot: self.robots[robot].sequence.behind)
        for effect in effects:
            if isinstance(effect, Stalled):
                self.changed[effect.robot] = None
        return effects

    def note_policy(self, robot: str, version: int, disabled: tuple[tuple[str, str], ...] | list) -> None:
        """Remember which events policy `version` disables; `Rejected` for pairs the plant lacks."""
        mask = np.zeros(self.plant.delta.shape, dtype=bool)
        for state, event in disabled:
            if state not in self.plant.state_index:
                raise Rejected(Reason.UNKNOWN_STATE, f"{state!r:.64} in policy {version}")
            if event not in self.plant.event_index:
                raise Rejected(Reason.UNKNOWN_EVENT, f"{event!r:.64} in policy {version}")
            mask[self.plant.state_index[state], self.plant.event_index[event]] = True
        self.policies.setdefault(robot, {})[version] = mask
        self.censored_rows.pop(robot, None)
        self.plain.pop(robot, None)
        self.active_policy[robot] = max(version, self.active_policy.get(robot, 0))
        self.track(robot)
        self._relane(robot)
        self.changed[robot] = None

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

    def _wire_groups(self, robots: list[str]) -> list[list[Any]]:
        """The counts behind the estimate, one group per disabled set observed under (versions with the
        same set merged): what a pool of several estimators adds up to estimate a fleet exactly."""
        merged: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        for mask, counts in self._groups(robots):
            key = mask.tobytes()
            if key in merged:
                merged[key] = (mask, merged[key][1] + counts)
            else:
                merged[key] = (mask, counts.copy())
        names, events = self.plant.state_names, self.plant.event_names
        return [
            [[[names[i], events[j]] for i, j in np.argwhere(mask).tolist()], counts.tolist()]
            for mask, counts in merged.values()
        ]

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
            p[i], reasons = self.rows.identify(enabled, row_counts, plant.defined[i], prior[i])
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
        return self._visit_concentration(counts, counts if uncensored is None else uncensored)

    def _visit_concentration(self, counts: np.ndarray, uncensored: np.ndarray) -> np.ndarray:
        """The cumulative mode's `concentration` of (a stack of) counts n×m and their uncensored part: the
        uncensored visits of a row where it has any, else all its visits, plus the prior's ½ per event."""
        visits = counts.sum(axis=-1).astype(float)
        seen = uncensored.sum(axis=-1)
        out: np.ndarray = np.where(seen > 0, seen, visits) + PRIOR * self.plant.defined.sum(axis=1)
        return out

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

    def messages(self, target: Target, seq: int, now: float, status: bool = True) -> dict[str, dict[str, Any]]:
        """The estimate messages of a robot or of the fleet, by kind."""
        return dict(self.message_stream(target, seq, now, status))

    def message_stream(self, target: Target, seq: int, now: float, status: bool = True) -> Iterator[tuple[str, dict]]:
        """The same, built lazily in the order to publish them: μ first, since the supervisor waits on
        it, then Π̃, then (if `status`) the stopping rules and intervals, which cost the most. A caller
        that publishes each as it comes puts μ on the wire before the status is computed."""
        robots = self._members(target)
        pi_tilde = self._estimate(robots)[0]
        n_events = sum(int(self.robots[r].counts.sum()) for r in robots)
        yield "mu", self._mu_fields([target], [seq], now, pi_tilde[None], [n_events])[0]
        yield from self.rest_stream(target, seq, now, status)

    def estimate_batches(
        self, shard: str, robots: list[str], seqs: list[int], decide: set[str], now: float
    ) -> list[EstimateBatch]:
        """One tick of a shard as typed batches (`protocol.batches` encodes them), at most BATCH_ROBOTS
        robots each: μ of `robots` (with these seqs; bit for bit `message_stream`'s μ of each), and for those in
        `decide` what the supervisor's rule reads, as their `estimate/pi_tilde` would carry it."""
        return [
            self._estimate_batch(shard, robots[k : k + BATCH_ROBOTS], seqs[k : k + BATCH_ROBOTS], decide, now)
            for k in range(0, len(robots), BATCH_ROBOTS)
        ]

    def _estimate_batch(
        self, shard: str, robots: list[str], seqs: list[int], decide: set[str], now: float
    ) -> EstimateBatch:
        plant = self.plant
        tracks = [self.robots[r] for r in robots]
        counts, pi_tildes, uncensored = self._stack(robots, tracks)
        mus, supervised = self._measures([self._policy_mask(r) for r in robots], pi_tildes)
        picks = [k for k, r in enumerate(robots) if r in decide]
        seen = counts[picks]  # the rule's input of a few robots a tick (each at most every 0.5 s)
        for j, k in enumerate(picks):
            if k in uncensored:  # a robot never censored: every count is uncensored
                seen[j] = uncensored[k]
        evidence = np.empty_like(seen)
        segments = np.empty((len(picks), plant.n_states), dtype=np.int64)
        for j, k in enumerate(picks):
            drift = tracks[k].drift
            evidence[j], segments[j] = drift.evidence(seen[j]), drift.segments
        concentration = self._concentrations([tracks[k] for k in picks], counts[picks], seen)
        policy = self.active_policy
        return EstimateBatch(
            shard, plant.name, now, plant.state_names, plant.event_names, plant.theta, self.mode,
            self.cells, tuple(robots), np.array(seqs, dtype=np.int64), counts.sum(axis=(1, 2)),
            np.array([policy.get(r, 0) for r in robots], dtype=np.int64), mus, supervised,
            np.array(picks, dtype=np.int64), pi_tildes[picks], counts[picks], evidence, segments, concentration,
        )  # fmt: skip

    def _concentrations(self, tracks: list[RobotTrack], counts: np.ndarray, uncensored: np.ndarray) -> np.ndarray:
        """`concentration` of each of these robots (a stack), the cumulative ones at once."""
        out = self._visit_concentration(counts, uncensored)
        for j, track in enumerate(tracks):
            if track.mode is not None:
                out[j] = track.mode.concentration()
        return out

    def _stack(
        self, robots: list[str], tracks: list[RobotTrack]
    ) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
        """(counts R×n×m, π̃ R×n×m, the uncensored counts of the robots that are not plain, by index):
        π̃ of the rows never censored as one stack (`plain_pi_tilde`), the others by `_estimate`."""
        slots = np.fromiter((t.slot for t in tracks), dtype=np.int64, count=len(tracks))
        counts = self.columns.total[slots]
        plain = [k for k, r in enumerate(robots) if self._uncensored(r)]
        uncensored: dict[int, np.ndarray] = {}
        if len(plain) == len(robots):  # the usual case: no fancy indexing
            return counts, plain_pi_tilde(self.plant, counts, self.prior), uncensored
        pi_tildes = np.empty(counts.shape)
        if plain:
            pi_tildes[plain] = plain_pi_tilde(self.plant, counts[plain], self.prior)
        for k in sorted(set(range(len(robots))) - set(plain)):
            pi_tildes[k], _, uncensored[k] = self._estimate([robots[k]])
        return counts, pi_tildes, uncensored

    def _measures(self, disabled: list[np.ndarray | None], pi_tildes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """μ of each π̃ of a stack, and μ under the pairs its policy disables (μ itself where none).
        `SolverError` if a μ is not finite, so that the messages need no check value by value."""
        mus = stacked_measures(self.plant, pi_tildes)
        supervised = mus.copy()
        policed = [(k, d) for k, d in enumerate(disabled) if d is not None and d.any()]
        if policed:
            picks = [k for k, _ in policed]
            supervised[picks] = stacked_measures(self.plant, pi_tildes[picks], ~np.stack([d for _, d in policed]))
        if not (np.isfinite(mus).all() and np.isfinite(supervised).all()):
            raise SolverError("a language measure is not finite")
        return mus, supervised

    def _mu_fields(
        self, targets: list[Target], seqs: list[int], now: float, pi_tildes: np.ndarray, n_events: list[int]
    ) -> list[dict[str, Any]]:
        """The μ message of each target from its π̃ (a stack): μ and, under a policy, μ supervised."""
        mus, supervised = self._measures([self._disabled(t) for t in targets], pi_tildes)
        states, name = list(self.plant.state_names), self.plant.name
        policy = self.active_policy
        return [
            {
                "robot": target.label,
                "plant": name,
                "seq": seq,
                "t": now,
                "states": states,
                "mu": mu,
                "mu_supervised": sup,
                "policy": policy.get(target.id, 0) if isinstance(target, Robot) else 0,
                "n_events": count,
            }
            for target, seq, mu, sup, count in zip(
                targets, seqs, mus.tolist(), supervised.tolist(), n_events, strict=True
            )
        ]

    def _members(self, target: Target) -> list[str]:
        """The robots an estimate is about: one, or the fleet's (all but those of another plant)."""
        if isinstance(target, Fleet) and target.plant != self.plant.name:
            raise ValueError(f"the fleet of {target.plant!r} is not this estimator's ({self.plant.name!r})")
        return [target.id] if isinstance(target, Robot) else [r for r, t in self.robots.items() if not t.mismatch]

    def _disabled(self, target: Target) -> np.ndarray | None:
        """The pairs the policy in force disables, for a robot; None for the fleet or no policy."""
        return self._policy_mask(target.id) if isinstance(target, Robot) else None

    def _policy_mask(self, robot: str) -> np.ndarray | None:
        """The pairs the policy in force on `robot` disables; None before any policy."""
        known = self.policies.get(robot)
        return None if known is None else known.get(self.active_policy.get(robot, 0))

    def _uncensored(self, robot: str) -> bool:
        """Whether `_estimate` of this robot is the plain frequency: the cumulative mode, every counted
        policy version known, and no row visited under a version that disabled some of its events."""
        plain = self.plain.get(robot)
        if plain is None:
            plain = self.plain[robot] = self._look_uncensored(robot)
        return plain

    def _look_uncensored(self, robot: str) -> bool:
        track = self.robots[robot]
        if track.mode is not None:
            return False
        known = self.policies.get(robot, {})
        for version, counts in track.by_version.items():
            mask = known.get(version)
            if mask is None:
                if version != 0:
                    return False  # `_groups` leaves such counts out: the slow path knows how
                continue
            rows = (mask & self.plant.defined).any(axis=1)
            if (rows & (counts.sum(axis=1) > 0)).any():
                return False
        return True

    def rest_stream(self, target: Target, seq: int, now: float, status: bool = True) -> Iterator[tuple[str, dict]]:
        """Π̃ and (if `status`) the status of an estimate, the part after μ; lazily, in that order."""
        robots = self._members(target)
        robot = target.id if isinstance(target, Robot) else None
        pi_tilde, unidentified, uncensored = self._estimate(robots)
        counts = sum((self.robots[r].counts for r in robots), np.zeros(self.plant.delta.shape, dtype=np.int64))
        n_events = int(counts.sum())
        disabled = self._disabled(target)
        head = {"robot": target.label, "plant": self.plant.name, "seq": seq, "t": now}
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
                "mode": self.mode if robot is not None else "cumulative",
                "groups": self._wire_groups(robots),
                **self._evidence(robot, uncensored),
            },
        )
        if status:
            report = stopping_report(self.robots[robot].monitor, pi_tilde, counts) if robot is not None else {}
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
                    "intervals": self._intervals(target, now, pi_tilde, concentration, disabled, counts, unidentified),
                    "gaps": self._gaps(robots),
                    "behind_s": max((self.catchup.behind_s(r, now) for r in robots), default=0.0),
                    "dropped_heads": sum(self.catchup.dropped.get(r, 0) for r in robots),
                },
            )

    def _gaps(self, robots: list[str]) -> dict[str, Any]:
        """The declared gaps of these robots: seqs known-missing, never counted, never waited for."""
        gaps = [(r, g) for r in robots for g in self.robots[r].sequence.gaps]
        return {
            "missing": sum(g.missing for _, g in gaps),
            "declared": [[r, g.first, g.last, g.reason, g.counted] for r, g in gaps[-100:]],
        }

    def _evidence(self, robot: str | None, uncensored: np.ndarray) -> dict[str, Any]:
        """What the anytime-valid supervisor rests on: per row, the counts of its uncensored visits since
        its last drift alarm, and that segment's number (`estimator.drift`). A robot's estimate only."""
        if robot is None:
            return {}
        drift = self.robots[robot].drift
        return {"evidence": drift.evidence(uncensored).tolist(), "segments": list(drift.segments)}

    def _intervals(
        self,
        name: Target,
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
        self.plain.clear()
        self.censored_rows.clear()
        for robot in self.robots:
            self._relane(robot)
