"""A supervisor's policy as the robot applies it: the set of (state, event) pairs it must not execute."""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol.errors import InputError
from protocol.plant import Plant


def disabled_pairs(plant: Plant, disabled: list[Any]) -> frozenset[tuple[str, str]]:
    """Check a policy's `disabled` list against the plant. Raises `InputError` with a reason word."""
    pairs = set()
    for pair in disabled:
        if not (isinstance(pair, list) and len(pair) == 2):
            raise InputError(f"bad_pair: {pair!r}")
        state, event = pair
        if state not in plant.state_index or event not in plant.event_index:
            raise InputError(f"unknown_pair: ({state}, {event}) is not in the plant")
        if not plant.events[plant.event_index[event]].controllable:
            raise InputError(f"uncontrollable: {event!r} cannot be disabled")
        pairs.add((state, event))
    return frozenset(pairs)


def enabled_matrix(plant: Plant, pairs: frozenset[tuple[str, str]]) -> np.ndarray:
    enabled = np.ones(plant.delta.shape, dtype=bool)
    for state, event in pairs:
        enabled[plant.state_index[state], plant.event_index[event]] = False
    return enabled
