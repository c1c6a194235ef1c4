"""The whole loop offline, for tests and benchmarks: a drifting Markov robot, an estimator mode, and the
supervisor re-synthesising every few events with hysteresis. No zenoh: the same cores the agents run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.modes import make_mode
from protocol.plant_io import load_plant
from robot_sim.markov import MarkovRobot
from robot_sim.scenario import Scenario
from supervisor.confident import confident_policy
from supervisor.optimal import synthesize

INTO_Q16 = {("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")}


@dataclass(frozen=True)
class LoopResult:
    true_change: int | None  # first event at which the true optimum disables the i's into q16
    swap: int | None  # first event after it at which the policy does
    policy_changes: int


def q16_ramp(plant, start: int, end: int) -> Scenario:
    return Scenario.from_mapping(
        plant,
        {
            "changes": [
                {"from": "q16", "event": "X", "kind": "ramp", "start": start, "end": end, "to": 0.70, "compensate": "s"}
            ]
        },
    )


def run_q16_drift(
    mode: str, seed: int, events: int = 30_000, every: int = 50, draws: int = 64, min_events: int = 1700
) -> LoopResult:
    plant = load_plant("pioneer-2at")
    scenario = q16_ramp(plant, events // 5, 4 * events // 5)
    robot = MarkovRobot(plant, scenario.pi_tilde(0), np.random.default_rng(seed), restart_when_blocked=True)
    estimator = make_mode(mode, plant)
    posterior_rng = np.random.default_rng(seed + 2)
    disabled = np.zeros(plant.delta.shape, dtype=bool)
    true_change = swap = None
    changes = 0
    for k in range(0, events, every):
        truth = scenario.pi_tilde(k)
        robot.set_pi_tilde(truth)
        enabled = ~disabled
        states, evs = robot.run(every)
        for s, e in zip(states.tolist(), evs.tolist(), strict=True):
            estimator.observe(s, e, enabled[s])
        if true_change is None and set(synthesize(plant, truth).disabled_pairs(plant)) >= INTO_Q16:
            true_change = k
        if k + every < min_events:
            continue
        proposal, _ = confident_policy(
            plant, estimator.pi_tilde(), estimator.sample_pi_tilde(posterior_rng, draws), disabled
        )
        if not np.array_equal(proposal, disabled):
            changes += 1
            disabled = proposal
            robot.set_enabled(~disabled)
        in_force = {(plant.state_names[i], plant.event_names[j]) for i, j in np.argwhere(disabled)}
        if true_change is not None and swap is None and in_force >= INTO_Q16:
            swap = k + every
    return LoopResult(true_change, swap, changes)
