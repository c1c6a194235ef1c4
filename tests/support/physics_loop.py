"""The physics robot's whole loop offline: mission, estimator and supervisor, as the agents run it.

`run_physics` runs one mission of the physics robot. With `supervised`, a `LiveSupervisor` drives it:
lmid's estimator core (censored by the policy in force, as the live estimator is) identifies Π̃ from
the mission's own events, and every `every` events its estimate goes to lmid's supervisor core, which
runs the shipped rule (the anytime-valid one, at the default confidence) once `min_events` are in;
the robot obeys each new policy at once. A `LiveSupervisor` can also take over a mission that has
run unsupervised: it counts the events already in the record first. The plant is the shipped Pioneer
DFSA with χ(q16) set to `chi_q16`: a mission designer who values ignoring an object below −0.108
makes the optimal policy forbid it, so the supervisor has something to decide. `CHI_Q16` = −1, the
lowest χ there is, gives the rule a margin it is sure of within the robot's first 1150 or so events
(seed 34: event 1145); at −0.5 it was not sure within 1307.
Mission performance is measured two ways: the χ collected per event (the mean χ of the states the
events enter) and objects delivered per simulated minute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.service import EstimatorCore
from protocol import plant_from_mapping, plant_to_mapping
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.mission import Mission, MissionRecord
from robot_sim.physics.env import SENSORS, PhysicsConfig
from robot_sim.pilot import MissionConfig
from supervisor.service import SupervisorCore
from tests.support.wire import received_estimate

SNAPSHOTS = (250, 500, 1000, 2000)
ROBOT = "r1"
CHI_Q16 = -1.0  # χ(q16) of the supervised plant: the optimum forbids ignoring, by a margin the rule can see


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
    """A mission's `policy_for`: lmid's estimator and supervisor cores, fed the record's new events at every
    call, as the agents run them. Every `every` events the estimator's pi_tilde estimate goes over the
    wire format to the supervisor (`tests.support.wire`); a new policy is noted by the estimator (its
    events are then censored by it, as the live estimator's are) and obeyed by the robot at once."""

    def __init__(self, plant: Plant, seed: int, min_events: int, every: int = 25) -> None:
        self.plant, self.every = plant, every
        self.estimator = EstimatorCore(plant, seed=seed)
        self.supervisor = SupervisorCore(plant, min_events=min_events, seed=seed)
        self.version = 0  # the policy in force, which the events carry
        self.in_force: frozenset[tuple[str, str]] = frozenset()
        self.seen = self.looked = 0
        self.changes: list[int] = []  # how many events the record held at each change of the disabled set
        self.violations = 0  # events the robot executed that the policy in force disabled

    def __call__(self, record: MissionRecord) -> frozenset[tuple[str, str]]:
        plant, new = self.plant, record.events[self.seen :]
        if new:
            self.violations += sum((s, e) in self.in_force for _, s, e, _ in new)
            states = np.array([plant.state_index[s] for _, s, _, _ in new], dtype=np.int64)
            events = np.array([plant.event_index[e] for _, _, e, _ in new], dtype=np.int64)
            seqs = np.arange(self.seen + 1, self.seen + 1 + len(new), dtype=np.int64)
            self.estimator.ingest(ROBOT, EventColumns(seqs, states, events, np.full(len(new), self.version)))
        self.seen = n = len(record.events)
        if n - self.looked >= self.every:
            self.looked, now = n, record.events[-1][0]
            estimate = self.estimator.messages(Robot(ROBOT), n, now, status=False)["pi_tilde"]
            policy = self.supervisor.on_estimate(received_estimate(estimate), now)
            if policy is not None:
                self._obey(policy, n)
        return self.in_force

    def _obey(self, policy: dict, n: int) -> None:
        """What the robot and the estimator do with a new policy: run it, acknowledge it, censor by it."""
        self.version = policy["version"]
        self.estimator.note_policy(ROBOT, self.version, policy["disabled"])
        self.supervisor.acknowledged(ROBOT, self.version)
        disabled = frozenset((s, e) for s, e in policy["disabled"])
        if disabled != self.in_force:
            self.changes.append(n)
            self.in_force = disabled


def unsupervised_record(seed: int, duration_s: float) -> MissionRecord:
    """An unsupervised mission of the shipped Pioneer plant: a pure function of its seed, so it can run anywhere,
    in another process too."""
    return Mission(load_plant("pioneer-2at"), MissionConfig(), seed).run(duration_s)


def run_physics(
    seed: int,
    duration_s: float,
    supervised: bool,
    chi_q16: float = CHI_Q16,
    min_events: int = 400,
    every: int = 25,
    sensors: tuple[str, ...] = SENSORS,
) -> PhysicsResult:
    plant = pioneer_with_chi_q16(chi_q16)
    mission = Mission(plant, MissionConfig(physics=PhysicsConfig(sensors=sensors)), seed)
    supervisor = LiveSupervisor(plant, seed, min_events, every)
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
