"""One tick of a shard's live events, counted for every robot at once, as array operations.

`EstimatorCore.ingest_tick` hands over each robot's events of the tick. Those of a robot in the
lane (`estimator.columns`: nothing held, its plant ours, the cumulative mode, its newest policy
version known) whose seqs follow its last one, all of that version, at most `SMALL_BATCH` of them,
are taken here; every other robot's go the per-robot way (`EstimatorCore.ingest`), which gives the
same state event by event. A robot with more events in one tick (one robot's burst, a backlog) is
counted faster there, with numpy over its own events: the lane's rounds cost a dozen array
operations each, however few robots they hold.

The tick is a few array operations over all its robots, in *rounds*: round t holds each robot's
t-th event of the tick (one or two per robot at 10 ev/s, so a round or two), so that within a round
every (robot, state) cell is touched once and fancy-indexed updates never collide. In each round:
- the counts, the seq position, rule 1's visits and the events at which they reach their bounds,
  and rule 2's imbalance and the event at which its residual first meets η/n (the norm taken again
  after each round: integers, so the same as kept step by step), as `StoppingMonitor.observe_few`;
- the drift detector's open chunks: a visit joins its (robot, state) chunk, and only a chunk that
  is full, one visit in `CHECK_EVERY`, goes to Python, to `DriftDetector._close_chunk`. Visits to a
  row the policy disables events in are left out, as `EstimatorCore._follow` leaves them out.
`tests/unit/test_lane.py` checks that the state after any tick is the per-robot path's, bit for bit,
over random batchings, policies and robots.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimator.columns import Columns
from estimator.drift import Alarm
from estimator.stopping import StoppingConfig, conservative_bound, perron_frobenius_n_stop, row_bounds
from protocol.plant import Plant

CloseChunk = Callable[[int, int, bytes, int], Alarm | None]  # (slot, state, chunk, events seen) → an alarm


@dataclass(frozen=True)
class Rules:
    """The stopping rules' constants, the same for every robot of a shard."""

    n_required: int
    row_required: np.ndarray
    n_stop: int
    threshold: float

    @classmethod
    def of(cls, plant: Plant, config: StoppingConfig) -> Rules:
        threshold = config.eta / plant.n_states + 1e-15  # as `StoppingMonitor` compares it
        return cls(
            conservative_bound(config), row_bounds(plant, config), perron_frobenius_n_stop(plant.n_states, config),
            threshold,
        )  # fmt: skip


@dataclass
class Tick:
    """One tick's events of several robots (each once), in arrival order, joined: item k is `slots[k]`'s
    `sizes[k]` events (at least one)."""

    slots: np.ndarray
    sizes: np.ndarray
    seq: np.ndarray
    state: np.ndarray
    event: np.ndarray
    policy: np.ndarray

    @functools.cached_property
    def starts(self) -> np.ndarray:
        """Where each item's events begin."""
        starts: np.ndarray = np.cumsum(self.sizes) - self.sizes
        return starts

    @functools.cached_property
    def slot(self) -> np.ndarray:
        """Each event's slot."""
        slot: np.ndarray = np.repeat(self.slots, self.sizes)
        return slot

    @functools.cached_property
    def rank(self) -> np.ndarray:
        """Each event's place among its item's events (0 for the first)."""
        rank: np.ndarray = np.arange(len(self.slot)) - np.repeat(self.starts, self.sizes)
        return rank


def eligible(columns: Columns, tick: Tick) -> np.ndarray:
    """Per item, whether the lane may take it: the robot in the lane, and every event of its newest
    policy version, with the seq that follows the one before."""
    if not len(tick.slots):
        return np.zeros(0, dtype=bool)
    slot = tick.slot
    ok = (
        columns.lane[slot] & (tick.policy == columns.version[slot]) & (tick.seq == columns.seq[slot, 0] + tick.rank + 1)
    )
    return np.logical_and.reduceat(ok, tick.starts)


def count(columns: Columns, plant: Plant, rules: Rules, tick: Tick, close: CloseChunk) -> list[tuple[int, Alarm]]:
    """Count every item of `tick` (all `eligible`); the drift alarms raised, as (item, alarm), each
    item's in the order of its events."""
    sizes, slots = tick.sizes, tick.slots
    slot, state, event, rank = tick.slot, tick.state, tick.event, tick.rank
    item = np.repeat(np.arange(len(slots)), sizes)
    np.add.at(columns.total, (slot, state, event), 1)
    np.add.at(columns.current, (slot, state, event), 1)
    columns.used[slots] = True
    ends = np.cumsum(sizes) - 1
    columns.seq[slots, 0] = tick.seq[ends]
    columns.seq[slots, 1] = np.maximum(columns.seq[slots, 1], columns.seq[slots, 0])
    alarms: list[tuple[int, Alarm]] = []
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(int(rank.max()) + 2))
    for t in range(len(bounds) - 1):
        pick = order[bounds[t] : bounds[t + 1]]
        _stopping(columns, plant, rules, slot[pick], state[pick], event[pick])
        alarms += _drift(columns, slot[pick], state[pick], event[pick], item[pick], close)
    return alarms


def _stopping(
    columns: Columns, plant: Plant, rules: Rules, slot: np.ndarray, state: np.ndarray, event: np.ndarray
) -> None:
    """One round (distinct robots) of both rules' progress."""
    index = columns.monitor[slot, 0] + 1
    seen = columns.visits[slot, state] + 1
    columns.visits[slot, state] = seen
    met = seen == rules.n_required
    columns.gaussian_met_at[slot[met], state[met]] = index[met]
    met = seen == rules.row_required[state]
    columns.row_met_at[slot[met], state[met]] = index[met]
    target = plant.delta[state, event]
    moves = state != target  # a self-loop departs and arrives: it changes nothing
    columns.imbalance[slot[moves], state[moves]] += 1
    columns.imbalance[slot[moves], target[moves]] -= 1
    waiting = (columns.monitor[slot, 1] == 0) & (index >= rules.n_stop)
    if waiting.any():
        norm = np.abs(columns.imbalance[slot[waiting]]).sum(axis=1)
        met = norm / index[waiting] <= rules.threshold
        columns.monitor[slot[waiting][met], 1] = index[waiting][met]
    columns.monitor[slot, 0] = index


def _drift(
    columns: Columns, slot: np.ndarray, state: np.ndarray, event: np.ndarray, item: np.ndarray, close: CloseChunk
) -> list[tuple[int, Alarm]]:
    """One round of the drift detectors: each visit joins its open chunk; full chunks are closed."""
    kept = ~columns.censored[slot, state]
    slot, state, event, item = slot[kept], state[kept], event[kept], item[kept]
    size = columns.open_len[slot, state]
    columns.open_events[slot, state, size] = event
    seen = columns.seen[slot, 0] + 1
    columns.seen[slot, 0] = seen
    size += 1
    full = size == columns.check_every
    columns.open_len[slot, state] = np.where(full, 0, size)
    alarms = []
    for k in np.flatnonzero(full).tolist():
        s, q = int(slot[k]), int(state[k])
        alarm = close(s, q, columns.open_events[s, q].tobytes(), int(seen[k]))
        if alarm is not None:
            alarms.append((int(item[k]), alarm))
    return alarms
