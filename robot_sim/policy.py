"""A supervisor's policy as the robot applies it: the set of (state, event) pairs it must not execute."""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol.errors import Reason, Rejected
from protocol.plant import Plant


def disabled_pairs(plant: Plant, disabled: list[Any]) -> frozenset[tuple[str, str]]:
    """Check a policy's disabled (state, event) pairs against the plant; `Rejected` names the first bad one."""
    pairs = set()
    for pair in disabled:
        if not (isinstance(pair, list | tuple) and len(pair) == 2):
            raise Rejected(Reason.BAD_FIELD, f"{pair!r:.60} is not a (state, event) pair")
        state, event = pair
        if state not in plant.state_index:
            raise Rejected(Reason.UNKNOWN_STATE, f"{state!r:.64} in a policy")
        if event not in plant.event_index:
            raise Rejected(Reason.UNKNOWN_EVENT, f"{event!r:.64} in a policy")
        if not plant.events[plant.event_index[event]].controllable:
            raise Rejected(Reason.UNCONTROLLABLE, f"{event!r} cannot be disabled")
        pairs.add((state, event))
    return frozenset(pairs)


def enabled_matrix(plant: Plant, pairs: frozenset[tuple[str, str]]) -> np.ndarray:
    enabled = np.ones(plant.delta.shape, dtype=bool)
    for state, event in pairs:
        enabled[plant.state_index[state], plant.event_index[event]] = False
    return enabled


def blocks_start(plant: Plant, pi_tilde: np.ndarray, enabled: np.ndarray) -> bool:
    """Whether, under `enabled`, the initial state has no event the robot can execute (π̃ > 0): a robot
    that restarts its mission whenever a state leaves it nothing to do would then never move."""
    i = plant.initial
    return not bool((plant.defined[i] & enabled[i] & (pi_tilde[i] > 0)).any())
