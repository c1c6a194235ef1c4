"""The physics robot's whole loop offline: mission, estimator and supervisor, as the agents run it.

`run_physics` runs one mission of the physics robot. With `supervised`, a `LiveSupervisor` drives it:
an estimator (censored by the policy in force, as the live estimator is) identifies Π̃ from the
mission's own events, and the confidence-aware supervisor re-synthesises every `every` events once
`min_events` are in, swapping the policy the robot obeys. A `LiveSupervisor` can also take over a
mission that has run unsupervised: it counts the events already in the record first. The plant is
the shipped Pioneer DFSA with χ(q16) set to `chi_q16`: a mission designer who values ignoring an
object below −0.108 makes the optimal policy forbid it, so the supervisor has something to decide.
Mission performance is measured two ways: the χ collected per event (the mean χ of the states the
events enter) and objects delivered per simulated minute.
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


class LiveSupervisor:
    """A mission's `policy_for`: estimator and confident supervisor, fed the record's new events at every call."""

    def __init__(self, plant: Plant, seed: int, min_events: int, every: int = 25, draws: int = 64) -> None:
        self.plant = plant
        self.min_events, self.every, self.draws = min_events, every, draws
        self.estimator = make_mode("cumulative", plant)
        self.posterior_rng = np.random.default_rng(seed + 2)
        self.disabled = np.zeros(plant.delta.shape, dtype=bool)
        self.in_force: frozenset[tuple[str, str]] = frozenset()
        self.seen = 0
        self.changes: list[int] = []  # how many events the record held at each change of policy
        self.violations = 0  # events the robot executed that the policy in force disabled

    def __call__(self, record: MissionRecord) -> frozenset[tuple[str, str]]:
        plant = self.plant
        for _, s, e, _ in record.events[self.seen :]:
            self.violations += (s, e) in self.in_force
            i = plant.state_index[s]
            self.estimator.observe(i, plant.event_index[e], ~self.disabled[i])
        self.seen = n = len(record.events)
        if n >= self.min_events and n % self.every == 0:
            proposal, _ = confident_policy(
                plant,
                self.estimator.pi_tilde(),
                self.estimator.sample_pi_tilde(self.posterior_rng, self.draws),
                self.disabled,
            )
            if not np.array_equal(proposal, self.disabled):
                self.changes.append(n)
                self.disabled = proposal
                rows, cols = np.nonzero(proposal)
                self.in_force = frozenset(
                    (plant.state_names[r], plant.event_names[c]) for r, c in zip(rows, cols, strict=True)
                )
        return self.in_force


def unsupervised_record(seed: int, duration_s: float) -> MissionRecord:
    """An unsupervised mission of the shipped Pioneer plant: a pure function of its seed, so it can run anywhere,
    in another process too."""
    return Mission(load_plant("pioneer-2at"), MissionConfig(), seed).run(duration_s)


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
    supervisor = LiveSupervisor(plant, seed, min_events, every, draws)
    record = mission.run(duration_s, policy_for=supervisor if supervised else None)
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
        supervisor.in_force,
        len(supervisor.changes),
        supervisor.violations,
        counts_at,
    )
