"""A shard's robots as columns: the state every event touches, one array across robots per field.

A shard counts some ten thousand events a second, one or two per robot per tick. Kept per robot in
Python objects, each event paid for a dozen attribute look-ups and numpy element updates; kept
here, one tick of every robot's events is a few array operations (`estimator.lane`). What lives
here, one row (a *slot*) per robot:
- `total`: the counts over every policy version (slots × n × m);
- `current`, `version`, `used`: the counts under the robot's newest policy version, that version,
  and whether it has any (older versions' counts, rare, stay in the robot's `RobotTrack`);
- `seq`: the last seq counted and the head seq known (`estimator.sequence`);
- `visits`, `gaussian_met_at`, `row_met_at`, `imbalance`, `monitor` (events seen, rule 2 met at):
  the stopping rules' progress (`estimator.stopping`);
- `open_events`, `open_len`, `seen`: each state's open chunk of the drift detector and the events it
  has seen (`estimator.drift`);
- `lane`, `censored`: whether the robot's events of its newest policy version may be counted by the
  tick's array path (`estimator.lane`), and the rows where that version disables events (the drift
  detector leaves their visits out). Not when events are held back, its plant is not ours, its
  mode tracks drift, or the version is not known: each of those needs the per-robot path.

The per-robot objects (`Sequence`, `StoppingMonitor`, `DriftDetector`, `RobotTrack`) read and write
their fields through views of their slot, so both paths change one state and a checkpoint reads
one state. Created alone (a test, `lmid identify`), each object owns a private row of the same
shape; `bind` moves it into a slot. When the columns grow they are copied into arrays twice the size
and every track is bound again (`Bindable.bind`).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from protocol.plant import Plant

FIRST_CAPACITY = 64


class Cell:
    """An int attribute kept in element `index` of the object's array attribute `store` (its private row,
    or a view of its slot), so the per-robot objects read and write the columns as plain attributes."""

    def __init__(self, store: str, index: int) -> None:
        self.store, self.index = store, index

    def __get__(self, obj: Any, owner: type | None = None) -> int:
        return int(getattr(obj, self.store)[self.index])

    def __set__(self, obj: Any, value: int) -> None:
        getattr(obj, self.store)[self.index] = value


class Bindable(Protocol):
    def bind(self, columns: Columns, slot: int) -> None: ...


class Columns:
    """The slots of one plant's robots; `add` gives a track its slot."""

    def __init__(self, plant: Plant, check_every: int, capacity: int = FIRST_CAPACITY) -> None:
        self.plant = plant
        self.check_every = check_every
        self.owners: list[Bindable] = []
        self._allocate(capacity)

    def _allocate(self, capacity: int) -> None:
        n, m = self.plant.delta.shape
        old = {name: getattr(self, name) for name in self._fields()} if self.owners else {}
        self.capacity = capacity
        self.total = np.zeros((capacity, n, m), dtype=np.int64)
        self.current = np.zeros((capacity, n, m), dtype=np.int64)
        self.version = np.zeros(capacity, dtype=np.int64)
        self.used = np.zeros(capacity, dtype=bool)
        self.seq = np.zeros((capacity, 2), dtype=np.int64)  # last counted, head known
        self.visits = np.zeros((capacity, n), dtype=np.int64)
        self.gaussian_met_at = np.zeros((capacity, n), dtype=np.int64)
        self.row_met_at = np.zeros((capacity, n), dtype=np.int64)
        self.imbalance = np.zeros((capacity, n), dtype=np.int64)
        self.monitor = np.zeros((capacity, 2), dtype=np.int64)  # events seen, rule 2 met at
        self.open_events = np.zeros((capacity, n, self.check_every), dtype=np.uint8)
        self.open_len = np.zeros((capacity, n), dtype=np.int64)
        self.seen = np.zeros((capacity, 1), dtype=np.int64)
        self.lane = np.zeros(capacity, dtype=bool)
        self.censored = np.zeros((capacity, n), dtype=bool)  # the rows policy `version` disables events in
        for name, values in old.items():
            getattr(self, name)[: len(values)] = values

    @staticmethod
    def _fields() -> tuple[str, ...]:
        return (
            "total", "current", "version", "used", "seq", "visits", "gaussian_met_at", "row_met_at", "imbalance",
            "monitor", "open_events", "open_len", "seen", "lane", "censored",
        )  # fmt: skip

    def add(self, owner: Bindable) -> int:
        """A slot for `owner`, which is bound to it (and every owner bound again if the columns grew)."""
        slot = len(self.owners)
        self.owners.append(owner)
        if slot >= self.capacity:
            self._allocate(2 * self.capacity)
            for k, each in enumerate(self.owners[:-1]):
                each.bind(self, k)
        owner.bind(self, slot)
        return slot
