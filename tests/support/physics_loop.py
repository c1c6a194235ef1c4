"""The physics robot's whole loop offline: mission, estimator and supervisor, as the agents run it.

`run_physics` runs one mission of the physics robot. With `supervised`, an estimator (censored by
the policy in force, as the live estimator is) identifies Π̃ from the mission's own events, and the
confidence-aware supervisor re-synthesises every `every` events once `min_events` are in, swapping
the policy the robot obeys. The plant is the shipped Pioneer DFSA with χ(q16) set to `chi_q16`: a
mission designer who values ignoring an object below −0.108 makes the optimal policy forbid it, so
the supervisor has something to decide. Mission performance is measured two ways: the χ collected
per event (the mean χ of the states the events enter) and objects delivered per simulated minute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.modes import make_mode
from protocol import plant_from_mapping, plant_to_mapping
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.mission import Mission, MissionRecord
from robot_sim.physics.env import SENSORS, PhysicsConfig
from robot_sim.pilot import MissionConfig
from supervisor.confident import confident_policy

SNAPSHOTS = (250, 500, 1000, 2000)


@dataclass(frozen=True)
class PhysicsResult:
    events: int
    delivered: int
    chi_per_event: float
    deliveries_per_min: float
    disabled: frozenset[tuple[str, str]]
    policy_changes: int
    violations: int  # events the robot executed that the policy in force disabled
    counts_at: dict[int, np.ndarray]  # event counts n_ij after the first N events, for N in SNAPSHOTS


def pioneer_with_chi_q16(chi_q16: float) -> Plant:
    data = plant_to_mapping(load_plant("pioneer-2at"))
    next(s for s in data["states"] if s["name"] == "q16")["chi"] = chi_q16
    return plant_from_mapping(data)


def run_physics(
    seed: int,
    duration_s: float,
    supervised: bool,
    chi_q16: float = -0.2,
    min_events: int = 400,
    every: int = 25,
    draws: int = 64,
    sensors: tuple[str, ...] = SENSORS,
) -> PhysicsResult:
    plant = pioneer_with_chi_q16(chi_q16)
    mission = Mission(plant, MissionConfig(physics=PhysicsConfig(sensors=sensors)), seed)
    estimator = make_mode("cumulative", plant)
    posterior_rng = np.random.default_rng(seed + 2)
    disabled = np.zeros(plant.delta.shape, dtype=bool)
    state: dict = {"seen": 0, "changes": 0, "in_force": frozenset(), "violations": 0}

    def supervise(record: MissionRecord) -> frozenset[tuple[str, str]]:
        nonlocal disabled
        for _, s, e, _ in record.events[state["seen"] :]:
            state["violations"] += (s, e) in state["in_force"]
            i = plant.state_index[s]
            estimator.observe(i, plant.event_index[e], ~disabled[i])
        state["seen"] = n = len(record.events)
        if n >= min_events and n % every == 0:
            proposal, _ = confident_policy(
                plant, estimator.pi_tilde(), estimator.sample_pi_tilde(posterior_rng, draws), disabled
            )
            if not np.array_equal(proposal, disabled):
                state["changes"] += 1
                disabled = proposal
                rows, cols = np.nonzero(disabled)
                state["in_force"] = frozenset(
                    (plant.state_names[r], plant.event_names[c]) for r, c in zip(rows, cols, strict=True)
                )
        return state["in_force"]

    record = mission.run(duration_s, policy_for=supervise if supervised else None)
    chi = np.array([plant.chi[plant.state_index[n]] for _, _, _, n in record.events])
    counts = np.zeros(plant.delta.shape, dtype=np.int64)
    counts_at = {}
    for k, (_, s, e, _) in enumerate(record.events, start=1):
        counts[plant.state_index[s], plant.event_index[e]] += 1
        if k in SNAPSHOTS:
            counts_at[k] = counts.copy()
    counts_at[len(record.events)] = counts
    return PhysicsResult(
        len(record.events),
        len(record.delivered),
        float(chi.mean()) if chi.size else 0.0,
        len(record.delivered) / (record.sim_s / 60.0),
        state["in_force"],
        state["changes"],
        state["violations"],
        counts_at,
    )
