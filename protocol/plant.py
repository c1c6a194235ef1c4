"""The DFSA plant model, held as arrays so that 10⁵-state plants stay cheap.

A `Plant` has n states and m events. Its partial transition function δ is the n×m integer array
`delta`, with -1 where δ(q, σ) is undefined. The optional nominal event costs π̃ are the n×m
array `pi_nominal`, NaN where unknown and 0 where δ is undefined. θ is one value per state.

Construct plants through `Plant.build`, which validates everything and names the offending
entry in its `PlantError`; the file format lives in `protocol.plant_io`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from protocol.errors import PlantError, PlantWarning

# Table 3 of the seed prints rows summing to 0.9501 with θ = 0.05: allow that much rounding.
ROW_SUM_TOLERANCE = 1e-3


@dataclass(frozen=True)
class State:
    name: str
    chi: float
    description: str = ""


@dataclass(frozen=True)
class Event:
    name: str
    controllable: bool
    description: str = ""


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


class Plant:
    """A validated DFSA with χ, θ, controllability and optional nominal π̃. Immutable."""

    def __init__(
        self,
        name: str,
        states: tuple[State, ...],
        events: tuple[Event, ...],
        initial: int,
        delta: np.ndarray,
        theta: np.ndarray,
        pi_nominal: np.ndarray,
        description: str = "",
    ) -> None:
        self.name = name
        self.states = states
        self.events = events
        self.initial = initial
        self.delta = _frozen(delta)
        self.theta = _frozen(theta)
        self.pi_nominal = _frozen(pi_nominal)
        self.description = description

    @classmethod
    def build(
        cls,
        name: str,
        states: Sequence[State],
        events: Sequence[Event],
        initial: str,
        transitions: Sequence[tuple[str, str, str, float | None]],
        theta: float | dict[str, float],
        description: str = "",
    ) -> Plant:
        """Validate and assemble a plant; transitions are (from, event, to, π̃ or None)."""
        state_index = _index(states, "state")
        event_index = _index(events, "event")
        for s in states:
            if not np.isfinite(s.chi) or not -1.0 <= s.chi <= 1.0:
                raise PlantError(f"state {s.name!r}: chi must lie in [-1, 1], got {s.chi}")
        if initial not in state_index:
            raise PlantError(f"initial state {initial!r} is not a declared state")
        n, m = len(states), len(events)
        delta = np.full((n, m), -1, dtype=np.int64)
        pi = np.zeros((n, m))
        for k, (src, ev, dst, cost) in enumerate(transitions):
            where = f"transition {k} ({src} --{ev}--> {dst})"
            for label, value, table in (
                ("state", src, state_index),
                ("event", ev, event_index),
                ("state", dst, state_index),
            ):
                if value not in table:
                    raise PlantError(f"{where}: unknown {label} {value!r}")
            i, j = state_index[src], event_index[ev]
            if delta[i, j] >= 0:
                raise PlantError(f"{where}: ({src}, {ev}) is already defined; a DFSA is deterministic")
            delta[i, j] = state_index[dst]
            if cost is None:
                pi[i, j] = np.nan
            elif not np.isfinite(cost) or cost < 0:
                raise PlantError(f"{where}: pi must be a finite number >= 0, got {cost}")
            else:
                pi[i, j] = cost
        theta_arr = _theta_array(theta, states, state_index)
        _check_row_sums(pi, theta_arr, states)
        plant = cls(name, tuple(states), tuple(events), state_index[initial], delta, theta_arr, pi, description)
        plant.warn_unreachable()
        return plant

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_events(self) -> int:
        return len(self.events)

    @cached_property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @cached_property
    def event_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.events)

    @cached_property
    def state_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.state_names)}

    @cached_property
    def event_index(self) -> dict[str, int]:
        return {name: j for j, name in enumerate(self.event_names)}

    @cached_property
    def chi(self) -> np.ndarray:
        return _frozen(np.array([s.chi for s in self.states], dtype=float))

    @cached_property
    def controllable(self) -> np.ndarray:
        return _frozen(np.array([e.controllable for e in self.events], dtype=bool))

    @cached_property
    def defined(self) -> np.ndarray:
        """n×m mask of the (state, event) pairs where δ is defined."""
        return _frozen(self.delta >= 0)

    @property
    def has_nominal(self) -> bool:
        return not bool(np.isnan(self.pi_nominal).any())

    def nominal_pi_tilde(self) -> np.ndarray:
        """The nominal π̃ matrix; a `PlantError` if any transition lacks one."""
        missing = np.argwhere(np.isnan(self.pi_nominal))
        if len(missing):
            i, j = missing[0]
            raise PlantError(
                f"plant {self.name!r} has no nominal pi for ({self.states[i].name}, "
                f"{self.events[j].name}) and {len(missing) - 1} more transitions; give pi for "
                "every transition, or pass an estimated pi_tilde"
            )
        return self.pi_nominal

    def reachable(self) -> np.ndarray:
        """Boolean mask of the states reachable from the initial state: a breadth-first search, one
        numpy step per level (every agent checks its plant at start, and scipy's graph search would
        cost each of them its import)."""
        mask = np.zeros(self.n_states, dtype=bool)
        mask[self.initial] = True
        frontier = np.array([self.initial])
        while frontier.size:
            ahead = self.delta[frontier][self.defined[frontier]]
            frontier = np.unique(ahead[~mask[ahead]])
            mask[frontier] = True
        return mask

    def warn_unreachable(self) -> None:
        unreachable = np.flatnonzero(~self.reachable())
        if len(unreachable):
            names = ", ".join(self.states[i].name for i in unreachable[:10])
            more = f" and {len(unreachable) - 10} more" if len(unreachable) > 10 else ""
            warnings.warn(
                f"plant {self.name!r}: unreachable from {self.states[self.initial].name}: {names}{more}",
                PlantWarning,
                stacklevel=3,
            )

    def __repr__(self) -> str:
        return f"Plant({self.name!r}, {self.n_states} states, {self.n_events} events)"


def _index(entries: Sequence[State | Event], kind: str) -> dict[str, int]:
    index: dict[str, int] = {}
    for k, entry in enumerate(entries):
        if not isinstance(entry.name, str) or not entry.name:
            raise PlantError(f"{kind} {k}: name must be a non-empty string, got {entry.name!r}")
        if entry.name in index:
            raise PlantError(f"{kind} {entry.name!r} is declared twice (entries {index[entry.name]} and {k})")
        index[entry.name] = k
    if not index:
        raise PlantError(f"a plant needs at least one {kind}")
    return index


def _theta_array(theta: float | dict[str, float], states: Sequence[State], state_index: dict[str, int]) -> np.ndarray:
    if isinstance(theta, dict):
        unknown = sorted(set(theta) - set(state_index))
        missing = [s.name for s in states if s.name not in theta]
        if unknown or missing:
            raise PlantError(f"theta per state: unknown states {unknown}, missing states {missing}")
        values = np.array([theta[s.name] for s in states], dtype=float)
    else:
        values = np.full(len(states), theta, dtype=float)
    bad = np.flatnonzero(~((values > 0) & (values < 1)))
    if len(bad):
        raise PlantError(f"theta of state {states[bad[0]].name!r} must lie in (0, 1), got {values[bad[0]]}")
    return values


def _check_row_sums(pi: np.ndarray, theta: np.ndarray, states: Sequence[State]) -> None:
    sums = np.nansum(pi, axis=1)
    over = np.flatnonzero(sums > 1.0 - theta + ROW_SUM_TOLERANCE)
    if len(over):
        i = over[0]
        raise PlantError(
            f"state {states[i].name!r}: its pi values sum to {sums[i]:.6g}, more than 1 - theta = {1 - theta[i]:.6g}"
        )
