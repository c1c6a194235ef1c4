"""`lmid plot`: pictures of a physics run and of identification, as PNG files.

- `lmid plot world FILE.png [--duration-s S] [--seed N]`: runs the physics robot's mission (in this
  process, no zenoh) and draws the arena, its obstacles, objects (a legend says which kind is which
  colour), goal and home, the robot's path from its start to its end marker, and where it grabbed
  objects (each drawn where it lay when grabbed) and delivered them: the seed's Fig. 4.
- `lmid plot convergence FILE.png --log EVENTS [--plant P] [--elements q1:X,q1:o,...] [--log-x]`:
  reads a recorded event log (an event generator's `lmid-state/events/<robot>.events`, read without
  touching it, so a live one works) and draws selected Π̃ elements against the number of events:
  Figs. 6–7. Each panel has the estimate, its 90 % interval as a band (the Beta marginal of the
  posterior the estimator publishes), and the plant's nominal value as a dashed line; nothing is
  drawn before the state's first visit, when there is no estimate. `--log-x`: a log-scale event axis.
  The default elements are those of Fig. 6.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from agents.common.parsing import Parser, seconds, seed_value
from estimator.frequency import FrequencyEstimator
from estimator.modes import PRIOR
from estimator.service import INTERVAL_LEVEL
from estimator.uncertainty import pi_tilde_intervals
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.eventlog import LogError, scan
from robot_sim.mission import Mission, MissionRecord, PolicyFor
from robot_sim.physics.velocity_model import DT_S
from robot_sim.pilot import Disabled, MissionConfig

FIG6 = "q1:X,q1:o,q1:T,q4:c,q4:w,q4:l"
CHUNK_S = 30.0
COLOURS = {"object1": "hotpink", "object2": "limegreen"}
GRAB, DELIVER = "q", "p"
POINTS = 400  # event counts at which the curves are evaluated (and the intervals computed)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid plot", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True, parser_class=Parser)
    world = sub.add_parser("world", help="the arena and the robot's path in one mission (Fig. 4)")
    world.add_argument("file", type=Path, help="PNG file to write")
    world.add_argument("--duration-s", type=seconds, default=600.0, help="simulated seconds (default 600)")
    world.add_argument("--seed", type=seed_value, default=0)
    world.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    conv = sub.add_parser("convergence", help="Π̃ elements against the number of events (Figs. 6-7)")
    conv.add_argument("file", type=Path, help="PNG file to write")
    conv.add_argument("--log", type=Path, required=True, help="an event log, e.g. lmid-state/events/r1.events")
    conv.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    conv.add_argument("--elements", default=FIG6, help=f"state:event pairs (default {FIG6})")
    conv.add_argument("--log-x", action="store_true", help="a log-scale axis for the number of events")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    plant = load_plant(args.plant)
    if not args.file.parent.is_dir():
        raise InputError(f"cannot write {args.file}: no folder {args.file.parent}")
    if args.file.is_dir():
        raise InputError(f"cannot write {args.file}: it is a folder")
    formats = plt.figure().canvas.get_supported_filetypes()  # checked before a mission runs minutes for nothing
    plt.close("all")
    if args.file.suffix.lower().lstrip(".") not in formats:
        raise InputError(f"{args.file}: plot writes {', '.join(f'.{f}' for f in sorted(formats))}")
    if args.what == "world":
        if not DT_S <= args.duration_s <= 1e6:
            raise InputError(
                f"--duration-s must lie in [{DT_S:g}, 1e6] (a step of the robot at least), got {args.duration_s}"
            )
        mission = Mission(plant, MissionConfig(), args.seed)
        grabs: list[tuple[str, float, float]] = []
        record = _run_with_progress(mission, args.duration_s, grab_watcher(mission, grabs))
        draw_world(mission, record, grabs, args.file)
        print(f"lmid plot: {args.file}: {len(record.events)} events, {len(record.delivered)} deliveries")
    else:
        elements = parse_elements(plant, args.elements)
        n = draw_convergence(plant, args.log, elements, args.file, log_x=args.log_x)
        print(f"lmid plot: {args.file}: {n} events from {args.log}")
    return 0


def grab_watcher(mission: Mission, grabs: list[tuple[str, float, float]]) -> PolicyFor:
    """A `policy_for` that keeps the robot's policy as it is and notes, at each grab ("q"), the kind of
    the object now carried and where it lay."""

    def policy_for(record: MissionRecord) -> Disabled:
        if record.events[-1][2] == GRAB:
            grabs.extend((t.kind, t.x, t.y) for t in mission.pilot.world.targets if not t.present)
        return mission.pilot.disabled

    return policy_for


def _run_with_progress(mission: Mission, duration_s: float, policy_for: PolicyFor) -> MissionRecord:
    from agents.offline.commands import LazyProgress

    chunks = max(1, round(duration_s / CHUNK_S))
    with LazyProgress(chunks, "simulating") as progress:
        for k in range(chunks):
            record = mission.run(duration_s / chunks, policy_for)
            progress.update(k + 1)
    return record


def parse_elements(plant: Plant, text: str) -> list[tuple[str, str]]:
    pairs = []
    for item in (t for t in text.split(",") if t):
        state, _, event = item.partition(":")
        s, e = plant.state_index.get(state), plant.event_index.get(event)
        if s is None or e is None or plant.delta[s, e] < 0:
            raise InputError(f"--elements: {item!r} is not a transition (state:event) of plant {plant.name!r}")
        pairs.append((state, event))
    if not pairs:
        raise InputError("--elements names no transition")
    return pairs


def draw_world(mission: Mission, record: MissionRecord, grabs: list[tuple[str, float, float]], file: Path) -> None:
    world = mission.pilot.world
    cfg = world.config
    fig, ax = plt.subplots(figsize=(8, 8 * cfg.height_m / cfg.width_m))
    ax.add_patch(Rectangle((0, 0), cfg.width_m, cfg.height_m, fill=False, lw=2))
    for x0, y0, x1, y1 in cfg.obstacles:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="dimgray"))
    for name, (x, y), colour in (("goal", cfg.goal, "gold"), ("home", cfg.home, "lightskyblue")):
        ax.add_patch(Circle((x, y), 0.3, color=colour, alpha=0.6))
        ax.annotate(name, (x, y), ha="center", va="center")
    for target in world.targets:
        if target.present:
            ax.add_patch(Circle((target.x, target.y), 0.12, color=COLOURS[target.kind]))
    for kind, x, y in grabs:  # where each grabbed object lay, ringed
        ax.add_patch(Circle((x, y), 0.12, facecolor=COLOURS[kind], edgecolor="black", lw=1.2, alpha=0.8))
    xs, ys = zip(*record.path, strict=True)
    ax.plot(xs, ys, lw=0.6, color="steelblue", label="path")
    ax.scatter([xs[0]], [ys[0]], marker="o", s=80, color="green", edgecolor="black", zorder=4, label="start")
    ax.scatter([xs[-1]], [ys[-1]], marker="s", s=80, color="red", edgecolor="black", zorder=4, label="end")
    last = len(record.path) - 1
    points = [record.path[min(max(round(t / DT_S) - 1, 0), last)] for t, _, e, _ in record.events if e == DELIVER]
    if points:  # the path holds the pose after each step; an event at time t happened at step t / DT_S
        xs_, ys_ = zip(*points, strict=True)
        ax.scatter(xs_, ys_, marker="*", s=90, zorder=3, label="delivered (robot)")
    handles, labels = ax.get_legend_handles_labels()
    for kind, colour in COLOURS.items():
        handles.append(Circle((0, 0), 0.1, color=colour))
        labels.append(kind)
    handles.append(Circle((0, 0), 0.1, facecolor="white", edgecolor="black", lw=1.2))
    labels.append("grabbed here (ringed)")
    ax.set(xlim=(0, cfg.width_m), ylim=(0, cfg.height_m), aspect="equal", xlabel="x (m)", ylabel="y (m)")
    ax.set_title(
        f"{record.sim_s:.0f} s simulated: {len(record.events)} events, {len(grabs)} grabs, "
        f"{len(record.delivered)} deliveries"
    )
    ax.legend(handles, labels, loc="upper right", fontsize=7, framealpha=0.85)
    _save(fig, file, bbox_inches="tight")


def convergence_curves(
    plant: Plant,
    events: list[dict[str, Any]],
    elements: list[tuple[str, str]],
    points: int = POINTS,
    log_x: bool = False,
) -> tuple[np.ndarray, dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """The estimate and its 90 % interval of each element, at up to `points` event counts (evenly or
    log-spaced); NaN before the element's state is first visited."""
    estimator = FrequencyEstimator(plant)
    total = len(events)
    spaced = np.geomspace(1, total, points) if log_x else np.linspace(1, total, points)
    at = set(np.unique(np.round(spaced).astype(int)).tolist())
    n_events: list[int] = []
    cells = [(plant.state_index[s], plant.event_index[e]) for s, e in elements]
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for k, event in enumerate(events, start=1):
        estimator.update(plant.state_index[event["state"]], plant.event_index[event["event"]])
        if k not in at:
            continue
        pi, counts = estimator.pi_tilde(), estimator.counts
        concentration = counts.sum(axis=1) + PRIOR * plant.defined.sum(axis=1)
        lo, hi = pi_tilde_intervals(plant, pi, concentration, INTERVAL_LEVEL)
        visited = counts.sum(axis=1) > 0
        pick = tuple(np.array(c) for c in zip(*cells, strict=True))
        mask = np.where(visited[pick[0]], 1.0, np.nan)
        rows.append((pi[pick] * mask, lo[pick] * mask, hi[pick] * mask))
        n_events.append(k)
    estimate, low, high = (np.array([r[i] for r in rows]) for i in range(3))
    return np.array(n_events), {pair: (estimate[:, k], low[:, k], high[:, k]) for k, pair in enumerate(elements)}


def draw_convergence(plant: Plant, log: Path, elements: list[tuple[str, str]], file: Path, log_x: bool = False) -> int:
    if not log.is_file():
        raise InputError(f"--log: no event log at {log}")
    try:
        records = [r.fields for r in scan(log) if r.kind == "event"]
    except (LogError, OSError) as exc:
        raise InputError(f"--log {log}: {exc}") from None
    for event in records:
        if str(event.get("state")) not in plant.state_index or str(event.get("event")) not in plant.event_index:
            raise InputError(f"{log}: event {event.get('seq')} is not of plant {plant.name!r}; pass its --plant")
    if not records:
        raise InputError(f"{log} holds no events (is it an lmid event log?)")
    n_events, curves = convergence_curves(plant, records, elements, log_x=log_x)
    columns = min(3, len(elements))
    rows = -(-len(elements) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    for ax, (state, ev) in zip(axes.ravel(), elements, strict=False):
        estimate, low, high = curves[(state, ev)]
        ax.fill_between(n_events, low, high, color="steelblue", alpha=0.25, lw=0, label="90 % interval")
        ax.plot(n_events, estimate, lw=1, color="steelblue", label="estimate")
        nominal = plant.pi_nominal[plant.state_index[state], plant.event_index[ev]]
        if np.isfinite(nominal):
            ax.axhline(nominal, color="black", ls="--", lw=0.8, label="nominal")
        ax.set(title=f"{ev} at {state}", xlabel="number of events", ylabel="π̃", ylim=(0, 1))
        if log_x:
            ax.set_xscale("log")
    axes.ravel()[0].legend(fontsize=7, loc="upper right")
    for ax in axes.ravel()[len(elements) :]:
        ax.set_visible(False)
    fig.tight_layout()
    _save(fig, file)
    return len(records)


def _save(fig: Figure, file: Path, bbox_inches: str | None = None) -> None:
    try:
        fig.savefig(file, dpi=120, bbox_inches=bbox_inches)  # None: matplotlib's default
    except OSError as exc:
        raise InputError(f"cannot write {file}: {exc.strerror or exc}") from None
    except RuntimeError as exc:  # a format whose backend needs a program this machine lacks (.pgf: xelatex)
        raise InputError(f"cannot write {file}: {exc}") from None
    finally:
        plt.close(fig)
