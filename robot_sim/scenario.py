"""Scheduled changes of π̃, for robots whose plant drifts: steps, ramps and sinusoids per transition.

A scenario file (YAML or JSON) lists changes; time is the robot's event count k, so a scenario
replays exactly:

    changes:
      - {from: q16, event: X, kind: ramp, start: 10000, end: 30000, to: 0.70, compensate: s}
      - {from: q1,  event: X, kind: step, start: 20000, to: 0.2087, compensate: o}
      - {from: q4,  event: c, kind: sinusoid, amplitude: 0.1, period: 5000, compensate: w}

`compensate` names the event of the same state whose π̃ moves the other way, so the row keeps its
sum. A change that would push any π̃ below 0 is an error, caught when the scenario is loaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import read_structured_file

KINDS = ("step", "ramp", "sinusoid")
_KEYS = {"from", "event", "kind", "start", "end", "to", "amplitude", "period", "compensate"}


@dataclass(frozen=True)
class Change:
    state: int
    event: int
    compensate: int
    kind: str
    start: int = 0
    end: int = 0
    to: float = 0.0
    amplitude: float = 0.0
    period: int = 1

    def delta(self, base: float, k: int) -> float:
        """How much this transition's π̃ has moved from `base` at event k."""
        if self.kind == "step":
            return self.to - base if k >= self.start else 0.0
        if self.kind == "ramp":
            share = np.clip((k - self.start) / max(self.end - self.start, 1), 0.0, 1.0)
            return float(share * (self.to - base))
        return float(self.amplitude * np.sin(2 * np.pi * max(k - self.start, 0) / self.period))


class Scenario:
    """π̃ as a function of the event count."""

    def __init__(self, plant: Plant, base: np.ndarray, changes: list[Change]) -> None:
        self.plant, self.base, self.changes = plant, base, changes
        for k in self._probe_points():
            pi = self.pi_tilde(k)
            if (pi < -1e-12).any():
                i, j = np.argwhere(pi < -1e-12)[0]
                raise InputError(
                    f"scenario: pi({plant.state_names[i]}, {plant.event_names[j]}) goes negative at event {k}"
                )

    def _probe_points(self) -> list[int]:
        points = {0}
        for c in self.changes:
            points |= {c.start, c.end, c.start + c.period // 4, c.start + 3 * c.period // 4}
        return sorted(points)

    def pi_tilde(self, k: int) -> np.ndarray:
        pi = self.base.copy()
        for c in self.changes:
            d = c.delta(self.base[c.state, c.event], k)
            pi[c.state, c.event] += d
            pi[c.state, c.compensate] -= d
        return pi

    @classmethod
    def from_mapping(cls, plant: Plant, data: Any) -> Scenario:
        if not isinstance(data, dict) or set(data) != {"changes"} or not isinstance(data["changes"], list):
            raise InputError("scenario: expected a mapping with one key, 'changes', holding a list")
        return cls(plant, plant.nominal_pi_tilde(), [_change(plant, e, k) for k, e in enumerate(data["changes"])])

    @classmethod
    def load(cls, plant: Plant, path: Path) -> Scenario:
        return cls.from_mapping(plant, read_structured_file(path))


def _change(plant: Plant, entry: Any, k: int) -> Change:
    where = f"scenario change {k}"
    if not isinstance(entry, dict) or set(entry) - _KEYS:
        raise InputError(f"{where}: expected a mapping with keys among {sorted(_KEYS)}")
    try:
        state = plant.state_index[entry["from"]]
        event, compensate = plant.event_index[entry["event"]], plant.event_index[entry["compensate"]]
    except KeyError as exc:
        raise InputError(f"{where}: unknown or missing state/event {exc}") from None
    if entry.get("kind") not in KINDS:
        raise InputError(f"{where}: kind must be one of {KINDS}")
    if plant.delta[state, event] < 0 or plant.delta[state, compensate] < 0 or event == compensate:
        raise InputError(f"{where}: event and compensate must be two transitions of {entry['from']}")
    numbers = {key: entry[key] for key in ("start", "end", "to", "amplitude", "period") if key in entry}
    return Change(state, event, compensate, entry["kind"], **numbers)
