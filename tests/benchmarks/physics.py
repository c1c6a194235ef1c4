"""The physics robot: simulation speed, the C/D generator's particle filter, and supervised missions.

- speed: one robot with every sensor on, its behaviour and its C/D generator, on one core, against
  real time (target ≥ 20×);
- tracking: spurious find/lost events of the particle filter against raw thresholding and against
  thresholding that waits for 2 frames in a row (whose detection delay is no shorter than the
  filter's), on the same frames (target ≥ 5× fewer), with each one's delay and spells found;
- mission: deliveries per simulated hour and χ per event, with the supervisor running live and
  without it, on the Pioneer DFSA with χ(q16) = −1 (`tests.support.physics_loop.CHI_Q16`, so that the
  optimum forbids ignoring by a margin the anytime rule can see). The supervisor acts once `MIN_EVENTS`
  are in, its default, so at most the last third of each run is supervised.
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from estimator.frequency import FrequencyEstimator
from protocol.plant_io import load_plant
from robot_sim.mission import Mission
from robot_sim.pilot import MissionConfig
from robot_sim.tracking_trial import summary, tracking_trial
from tests.benchmarks.harness import Measured, Row
from tests.support.physics_loop import CHI_Q16, SNAPSHOTS, PhysicsResult, pioneer_with_chi_q16, run_physics

SPEED_SIM_S = 600.0
TRACKING_SEEDS = (1, 2, 3)
TRACKING_S = 1200.0
MISSION_SEEDS = (31, 32, 33)
MISSION_S = 10_800.0
MIN_EVENTS = 1700  # the supervisor's default: N_stop of rule 2


def speed_rows() -> list[Row]:
    mission = Mission(load_plant("pioneer-2at"), MissionConfig(), seed=0)
    started = time.perf_counter()
    mission.run(SPEED_SIM_S)
    factor = SPEED_SIM_S / (time.perf_counter() - started)
    return [
        Row(
            "physics robot: simulated s per wall s (all sensors, behaviour and C/D generator, 1 core)",
            Measured(factor, "×"),
            "real time",
            Measured(1.0, "×"),
            "≥ 20×",
            factor >= 20,
            higher_is_better=True,
        )
    ]


def tracking_rows() -> list[Row]:
    plant = load_plant("pioneer-2at")
    totals: dict[str, dict[str, float]] = {}
    for seed in TRACKING_SEEDS:
        for method, figures in summary(tracking_trial(plant, seed, TRACKING_S, (1, 2))).items():
            into = totals.setdefault(method, {"spurious": 0.0, "spells": 0.0, "found": 0.0, "delay": 0.0})
            into["spurious"] += figures["spurious"]
            into["spells"] += figures["spells"]
            into["found"] += figures["found"]
            into["delay"] += figures["mean_delay_s"] * figures["found"]

    def measured(method: str) -> Measured:
        t = totals[method]
        note = f"delay {t['delay'] / max(t['found'], 1):.2f} s, found {t['found']:.0f}/{t['spells']:.0f} spells"
        return Measured(t["spurious"], " events", note)

    pf = measured("particle")
    hours = len(TRACKING_SEEDS) * TRACKING_S / 3600

    def delay(method: str) -> float:
        return totals[method]["delay"] / max(totals[method]["found"], 1)

    rows = []
    for method, name in (("threshold-1", "raw thresholding"), ("threshold-2", "thresholding, 2 frames in a row")):
        fewer = totals[method]["spurious"] >= 5 * totals["particle"]["spurious"]
        rows.append(
            Row(
                f"spurious find/lost events, particle filter ({hours:g} h of search)",
                pf,
                name,
                measured(method),
                "≥ 5× fewer at no shorter delay" if method == "threshold-2" else "",
                fewer and delay("particle") <= delay(method) if method == "threshold-2" else None,
            )
        )
    return rows


def mission_rows() -> list[Row]:
    runs = [(seed, supervised) for seed in MISSION_SEEDS for supervised in (True, False)]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_mission, runs))
    arms: dict[bool, list[PhysicsResult]] = {True: [], False: []}
    for (_, supervised), result in zip(runs, results, strict=True):
        arms[supervised].append(result)

    def deliveries(arm: list[PhysicsResult]) -> Measured:
        per_hour = sum(r.delivered for r in arm) / (len(arm) * MISSION_S / 3600)
        chi = sum(r.chi_per_event * r.events for r in arm) / sum(r.events for r in arm)
        return Measured(per_hour, "/h", f"χ per event {chi:+.4f}, {sum(r.events for r in arm)} events")

    sup, unsup = deliveries(arms[True]), deliveries(arms[False])
    rows = [_convergence_row(arms[False])]
    swapped = all(r.policy_changes >= 1 and r.violations == 0 for r in arms[True])
    return [
        *rows,
        Row(
            f"deliveries per simulated hour, supervisor live ({len(MISSION_SEEDS)} × {MISSION_S / 3600:g} h)",
            sup,
            "no supervisor",
            unsup,
            "≥ 1×",
            bool(swapped and sup.value is not None and unsup.value is not None and sup.value >= unsup.value),
            higher_is_better=True,
        ),
    ]


def _convergence_row(runs: list[PhysicsResult]) -> Row:
    """Mean |π̃ − π̃(long run)| over the rows each run visits ≥ 50 times, after N events; the long run
    pools every unsupervised run."""
    plant = pioneer_with_chi_q16(CHI_Q16)
    estimator = FrequencyEstimator(plant)

    def pi_tilde(counts: np.ndarray) -> np.ndarray:
        estimator.counts = counts
        return estimator.pi_tilde()

    reference_counts = np.sum([max(r.counts_at.items())[1] for r in runs], axis=0)
    reference = pi_tilde(reference_counts)
    rows = reference_counts.sum(axis=1) >= 50 * len(runs)
    defined = plant.defined & rows[:, None]

    def error(n: int) -> float:
        return float(np.mean([np.abs(pi_tilde(r.counts_at[n]) - reference)[defined].mean() for r in runs]))

    at = {n: error(n) for n in SNAPSHOTS if all(n in r.counts_at for r in runs)}
    first, last = min(at), max(at)
    return Row(
        f"Π̃ error to its long-run value after {last} events (mean |Δ|, {int(rows.sum())} rows)",
        Measured(at[last], "", ", ".join(f"{n}: {e:.3f}" for n, e in at.items())),
        f"the same after {first} events",
        Measured(at[first], ""),
    )


def _mission(run: tuple[int, bool]) -> PhysicsResult:
    seed, supervised = run
    return run_physics(seed, MISSION_S, supervised, min_events=MIN_EVENTS)
