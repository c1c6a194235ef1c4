"""The offline commands, `lmid solve` and `lmid identify` (also `--from` a recording or an event log):
plain functions from arguments to reports.

Each builds a JSON-ready dict; `agents.cli` prints it as JSON or as tables. Nothing here touches
zenoh.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimator.frequency import FrequencyEstimator
from estimator.service import EstimatorCore
from estimator.stopping import StoppingConfig, StoppingMonitor, stopping_report
from protocol import messages
from protocol.errors import InputError, Rejected
from protocol.event_columns import EventDecoder
from protocol.gen_format import read_gen
from protocol.keys import Robot
from protocol.plant import ROW_SUM_TOLERANCE, Plant
from protocol.plant_io import read_structured_file
from protocol.recording import GAP_KIND, Recording
from robot_sim.eventgen import PUBLISHED
from robot_sim.eventlog import LogError, scan
from robot_sim.markov import MarkovRobot
from supervisor.optimal import synthesize

CHUNK_EVENTS = 1 << 16

Progress = Callable[[int], None]


def solve_report(plant: Plant, pi_tilde: np.ndarray) -> dict[str, Any]:
    """μ open-loop, the optimal policy and μ under it, in the shape `lmid solve --json` prints."""
    policy = synthesize(plant, pi_tilde)
    return {
        "states": list(plant.state_names),
        "mu": policy.mu_open.tolist(),
        "policy": {"disabled": [list(pair) for pair in policy.disabled_pairs(plant)]},
        "mu_supervised": policy.mu.tolist(),
        "iterations": policy.iterations,
    }


def load_pi_tilde(path: Path, plant: Plant) -> np.ndarray:
    """Read an n×m π̃ from JSON/YAML: a bare matrix, or a map with `pi_tilde` or `pi_tilde_hat`
    (so the output of `lmid identify --json` can be fed back). Labels, if present, must match."""
    data = read_structured_file(path)
    if isinstance(data, dict):
        for key, expected in (("states", plant.state_names), ("events", plant.event_names)):
            if key in data and list(data[key]) != list(expected):
                raise InputError(f"{path}: its {key} {data[key]} differ from plant {plant.name!r}'s")
        matrix = data.get("pi_tilde", data.get("pi_tilde_hat"))
        if matrix is None:
            raise InputError(f"{path}: expected a key 'pi_tilde' or 'pi_tilde_hat'")
    else:
        matrix = data
    return check_pi_tilde(matrix, plant, str(path))


def check_pi_tilde(matrix: Any, plant: Plant, source: str) -> np.ndarray:
    """Validate a π̃ matrix against a plant: shape, finite, ≥ 0, zero off δ, rows ≤ 1 − θ."""
    try:
        pi = np.array(matrix, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source}: pi_tilde is not a numeric matrix: {exc}") from exc
    shape = (plant.n_states, plant.n_events)
    if pi.shape != shape:
        raise InputError(f"{source}: pi_tilde has shape {pi.shape}, plant {plant.name!r} needs {shape}")
    if not np.isfinite(pi).all() or (pi < 0).any():
        raise InputError(f"{source}: pi_tilde must be finite and >= 0")
    off = np.argwhere(~plant.defined & (pi != 0))
    if len(off):
        i, j = off[0]
        raise InputError(
            f"{source}: pi_tilde[{plant.state_names[i]}][{plant.event_names[j]}] = "
            f"{pi[i, j]} but the plant has no such transition"
        )
    over = np.flatnonzero(pi.sum(axis=1) > 1.0 - plant.theta + ROW_SUM_TOLERANCE)
    if len(over):
        i = over[0]
        raise InputError(f"{source}: row {plant.state_names[i]} sums to {pi[i].sum():.6g} > 1 - theta")
    return pi


def identify_report(
    plant: Plant, n_events: int, seed: int, config: StoppingConfig, progress: Progress | None = None
) -> dict[str, Any]:
    """Simulate `n_events` from the nominal π̃ and identify it; the `lmid identify --json` report."""
    if n_events < 1:
        raise InputError(f"--events must be at least 1, got {n_events}")
    truth = plant.nominal_pi_tilde()
    robot = MarkovRobot(plant, truth, np.random.default_rng(seed))
    estimator = FrequencyEstimator(plant)
    monitor = StoppingMonitor(plant, config)
    started = time.perf_counter()
    done = 0
    while done < n_events:
        states, events = robot.run(min(CHUNK_EVENTS, n_events - done))
        estimator.update_batch(states, events)
        monitor.observe(states, events)
        done += len(states)
        if progress is not None:
            progress(done)
    return _identify_dict(plant, truth, estimator, monitor, seed, time.perf_counter() - started)


def _identify_dict(
    plant: Plant, truth: np.ndarray, estimator: FrequencyEstimator, monitor: StoppingMonitor, seed: int, seconds: float
) -> dict[str, Any]:
    estimate = estimator.pi_tilde()
    errors = np.abs(estimate - truth)[estimator.visited]
    stopping = stopping_report(monitor, estimate, estimator.counts)
    return {
        "plant": plant.name,
        "seed": seed,
        "n_events": estimator.n_events,
        "seconds": seconds,
        "states": list(plant.state_names),
        "events": list(plant.event_names),
        "pi_tilde_true": truth.tolist(),
        "pi_tilde_hat": estimate.tolist(),
        "counts": estimator.counts.tolist(),
        "max_abs_error": float(errors.max()) if errors.size else None,
        "never_visited": stopping["gaussian"]["never_visited"],
        "stopping": stopping,
    }


# -- identify --from: the estimator, offline, on a recording or an event log ----------------------

NOT_IN_SOURCE = "not_in_source"
FROM_CHUNK_EVENTS = 10_000


@dataclass(frozen=True)
class EventSource:
    """One robot's events, declared gaps and acknowledged policies, as a recording or a log holds them."""

    path: Path
    robot: str
    plant: Plant | None  # the plant the source names (a recording's attachment), if any
    events: list[dict[str, Any]]  # in seq order, each seq once, the fields published on the wire
    gaps: list[dict[str, Any]]
    policies: dict[int, list[tuple[str, str]]]  # version → its disabled pairs


def read_source(path: Path, robot: str | None) -> EventSource:
    """The events of `robot` (or of the one robot the file holds) in an MCAP recording or an event log."""
    if not path.is_file():
        raise InputError(f"--from: no file {path}")
    if path.suffix.lower() == ".mcap":
        return _recording_source(path, robot)
    return _log_source(path, robot)


def _recording_source(path: Path, robot: str | None) -> EventSource:
    recording = Recording.open(path)
    with_events = sorted({k.split("/")[1] for k in recording.topics if k.endswith("/events")} - {"fleet"})
    robot = _one_robot(path, robot, with_events)
    events, gaps, policies = [], [], {}
    for entry in recording.entries([robot], ("event", GAP_KIND, "policy", "policy_active")):
        if entry.kind == "event":
            events.append(entry.fields)
        elif entry.kind == GAP_KIND:
            gaps.append(entry.fields)
        elif entry.fields["version"] > 0:
            policies[entry.fields["version"]] = [(s, e) for s, e in entry.fields["disabled"]]
    return EventSource(path, robot, recording.plants.get(robot), _in_order(events), gaps, policies)


def _log_source(path: Path, robot: str | None) -> EventSource:
    events, gaps, policies = [], [], {}
    try:
        for record in scan(path):
            if record.kind == "event":
                events.append(record.fields)
            elif record.kind == "gap":
                gaps.append(record.fields)
            elif record.kind == "policy":
                policies[int(record.fields["version"])] = [(s, e) for s, e in record.fields["disabled"]]
    except (LogError, OSError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"--from {path}: not an lmid event log or a recording (.mcap): {exc}") from None
    if not events:
        raise InputError(f"--from {path}: not an lmid event log or a recording (.mcap): it holds no events")
    robot = _one_robot(path, robot, sorted({str(e.get("robot")) for e in events}))
    return EventSource(path, robot, None, _in_order([e for e in events if e.get("robot") == robot]), gaps, policies)


def _one_robot(path: Path, robot: str | None, found: list[str]) -> str:
    if robot is not None:
        if robot not in found:
            raise InputError(f"{path} holds no events of {robot!r} (it holds: {', '.join(found) or 'none'})")
        return robot
    if len(found) != 1:
        raise InputError(f"{path} holds the events of {', '.join(found) or 'no robot'}: choose one with --robot")
    return found[0]


def _in_order(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_seq: dict[int, dict[str, Any]] = {}
    for event in events:
        by_seq.setdefault(event["seq"], {k: event[k] for k in PUBLISHED if k in event})
    return [by_seq[seq] for seq in sorted(by_seq)]


def identify_from(
    source: EventSource,
    plant: Plant,
    config: StoppingConfig,
    mode: str = "cumulative",
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the estimator's core over a source, in seq order, exactly as the live estimator counts a
    robot: the same event parser, the same censored estimate under every acknowledged policy, the
    declared gaps known-missing. Seqs the source lacks with no gap declared are declared a gap here
    ("not_in_source"): they are not events. The report is `identify`'s, plus the three estimate
    messages the estimator would publish after the last event."""
    if not source.events:
        raise InputError(f"{source.path} holds no events of {source.robot!r}")
    core = EstimatorCore(plant, config, mode)
    robot = source.robot
    for version, disabled in sorted(source.policies.items()):
        try:
            core.note_policy(robot, version, disabled)
        except Rejected as exc:
            raise InputError(f"{source.path}: policy {version} is not of plant {plant.name!r}: {exc}") from None
    decoder = EventDecoder(plant)
    for kind, item in _timeline(source):
        if kind == "gap":
            core.declare_gap(robot, item["first"], item["last"], item["reason"])
            continue
        decoded = decoder.decode([messages.encode_array("event", item)], robot)
        if decoded.rejected:
            raise InputError(
                f"{source.path}: events of {robot} are not of plant {plant.name!r} "
                f"({decoded.rejected[0]}); pass its plant"
            )
        core.ingest(robot, decoded.columns, trusted=True)
        if progress is not None:
            progress(core.robots[robot].last_seq)
    estimate = core.messages(Robot(robot), 1, float(source.events[-1]["t"]))
    return _from_dict(source, plant, core, estimate)


def _timeline(source: EventSource) -> list[tuple[str, Any]]:
    """Runs of events (up to FROM_CHUNK_EVENTS, the fields without "v") and gaps, in seq order; seqs
    in neither become gaps."""
    gaps = sorted(source.gaps, key=lambda g: g["first"])
    out: list[tuple[str, Any]] = []
    run: list[dict[str, Any]] = []
    expected, g = 1, 0
    for event in source.events:
        seq = event["seq"]
        while g < len(gaps) and gaps[g]["first"] <= seq:
            if run:
                out.append(("events", run))
                run = []
            out.append(("gap", gaps[g]))
            expected = max(expected, gaps[g]["last"] + 1)
            g += 1
        if seq > expected:
            if run:
                out.append(("events", run))
                run = []
            out.append(("gap", {"first": expected, "last": seq - 1, "reason": NOT_IN_SOURCE}))
        run.append(event)
        expected = max(expected, seq + 1)
        if len(run) >= FROM_CHUNK_EVENTS:
            out.append(("events", run))
            run = []
    if run:
        out.append(("events", run))
    out += [("gap", gap) for gap in gaps[g:]]
    return out


def _from_dict(
    source: EventSource, plant: Plant, core: EstimatorCore, estimate: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    pi, mu, status = estimate["pi_tilde"], estimate["mu"], estimate["status"]
    hat = np.array(pi["pi_tilde"])
    truth = plant.pi_nominal if plant.has_nominal else None
    visited = np.array(pi["counts"]).sum(axis=1) > 0
    errors = np.abs(hat - truth)[visited] if truth is not None else np.zeros(0)
    return {
        "source": str(source.path),
        "robot": source.robot,
        "plant": plant.name,
        "n_events": pi["n_events"],
        "mode": core.mode,
        "states": pi["states"],
        "events": pi["events"],
        "pi_tilde_true": truth.tolist() if truth is not None else None,
        "pi_tilde_hat": pi["pi_tilde"],
        "counts": pi["counts"],
        "max_abs_error": float(errors.max()) if errors.size else None,
        "never_visited": status["gaussian"]["never_visited"],
        "stopping": {"gaussian": status["gaussian"], "perron_frobenius": status["perron_frobenius"]},
        "policies": sorted(source.policies),
        "gaps": status["gaps"],
        "mu": mu["mu"],
        "mu_supervised": mu["mu_supervised"],
        "estimate": estimate,
    }


def spec_report(plant: Plant, pi_tilde: np.ndarray, spec_file: Path) -> dict[str, Any]:
    """`lmid solve PLANT --spec SPEC.gen`: the supremal controllable sublanguage (libFAUDES SupCon) and
    the μ-optimal supervisor within it (`supervisor.spec`), beside the unconstrained optimum."""
    from supervisor.spec import solve_with_spec, spec_from_generator  # loads libFAUDES when solved

    try:
        text = spec_file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--spec: cannot read {spec_file}: {exc}") from None
    spec = spec_from_generator(read_gen(text, str(spec_file)), plant, str(spec_file))
    solution = solve_with_spec(plant, pi_tilde, spec)
    free = synthesize(plant, pi_tilde)
    product, pairs = solution.product, solution.pairs

    def triples(mask: np.ndarray) -> list[list[str]]:
        return [
            [plant.state_names[pairs[i, 0]], spec.states[pairs[i, 1]], plant.event_names[j]]
            for i, j in np.argwhere(mask).tolist()
        ]

    return {
        "plant": plant.name,
        "spec": spec.name or spec_file.stem,
        "supcon": {
            "states": product.n_states,
            "transitions": int(product.defined.sum()),
            "disabled": triples(solution.spec_disabled),
            "mu_initial": solution.mu_supcon,
        },
        "optimal": {
            "disabled": triples(solution.policy.disabled),
            "mu_initial": solution.mu_optimal,
            "nonblocking": solution.nonblocking,
            "iterations": solution.policy.iterations,
        },
        "unconstrained": {
            "mu_open": float(free.mu_open[plant.initial]),
            "mu_optimal": float(free.mu[plant.initial]),
            "disabled": [list(p) for p in free.disabled_pairs(plant)],
        },
        "states": list(product.state_names),
        "mu": solution.policy.mu.tolist(),
        "seconds": solution.seconds,
    }
