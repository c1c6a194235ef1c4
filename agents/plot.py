"""`lmid plot`: pictures of a physics run and of identification, as PNG files.

- `lmid plot world FILE.png [--duration-s S] [--seed N]`: runs the physics robot's mission (in this
  process, no zenoh) and draws the arena, its obstacles, objects, goal and home, the robot's path, and
  where it grabbed and delivered objects: the seed's Fig. 4.
- `lmid plot convergence FILE.png --log EVENTS [--plant P] [--elements q1:X,q1:o,...]`: reads a
  recorded event log (an event generator's `lmid-state/events/<robot>.events`, read without touching
  it, so a live one works) and draws selected Π̃ elements against the number of events: Figs. 6–7.
  The default elements are those of Fig. 6.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
from matplotlib.patches import Circle, Rectangle

from agents.parsing import Parser
from estimator.frequency import FrequencyEstimator
from protocol.errors import InputError
from protocol.plant import Plant
from protocol.plant_io import load_plant
from robot_sim.eventlog import LogError, scan
from robot_sim.mission import Mission, MissionRecord
from robot_sim.physics.velocity_model import DT_S
from robot_sim.pilot import MissionConfig

FIG6 = "q1:X,q1:o,q1:T,q4:c,q4:w,q4:l"
CHUNK_S = 30.0
COLOURS = {"object1": "hotpink", "object2": "limegreen"}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid plot", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True, parser_class=Parser)
    world = sub.add_parser("world", help="the arena and the robot's path in one mission (Fig. 4)")
    world.add_argument("file", type=Path, help="PNG file to write")
    world.add_argument("--duration-s", type=float, default=600.0, help="simulated seconds (default 600)")
    world.add_argument("--seed", type=int, default=0)
    world.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    conv = sub.add_parser("convergence", help="Π̃ elements against the number of events (Figs. 6-7)")
    conv.add_argument("file", type=Path, help="PNG file to write")
    conv.add_argument("--log", type=Path, required=True, help="an event log, e.g. lmid-state/events/r1.events")
    conv.add_argument("--plant", default="pioneer-2at", help="plant file or shipped model name")
    conv.add_argument("--elements", default=FIG6, help=f"state:event pairs (default {FIG6})")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    plant = load_plant(args.plant)
    if not args.file.parent.is_dir():
        raise InputError(f"cannot write {args.file}: no folder {args.file.parent}")
    if args.what == "world":
        if not 0 < args.duration_s <= 1e6:
            raise InputError(f"--duration-s must lie in (0, 1e6], got {args.duration_s}")
        mission = Mission(plant, MissionConfig(), args.seed)
        record = _run_with_progress(mission, args.duration_s)
        draw_world(mission, record, args.file)
        print(f"lmid plot: {args.file}: {len(record.events)} events, {len(record.delivered)} deliveries")
    else:
        elements = parse_elements(plant, args.elements)
        n = draw_convergence(plant, args.log, elements, args.file)
        print(f"lmid plot: {args.file}: {n} events from {args.log}")
    return 0


def _run_with_progress(mission: Mission, duration_s: float) -> MissionRecord:
    from agents.cli import LazyProgress

    chunks = max(1, round(duration_s / CHUNK_S))
    with LazyProgress(chunks, "simulating") as progress:
        for k in range(chunks):
            record = mission.run(duration_s / chunks)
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


def draw_world(mission: Mission, record: MissionRecord, file: Path) -> None:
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
    xs, ys = zip(*record.path, strict=True)
    ax.plot(xs, ys, lw=0.6, color="steelblue", label="path")
    last = len(record.path) - 1
    for event, marker, label in (("q", "^", "grabbed"), ("p", "*", "delivered")):
        # the path holds the pose after each step; an event at time t happened at step t / DT_S
        points = [record.path[min(max(round(t / DT_S) - 1, 0), last)] for t, _, e, _ in record.events if e == event]
        if points:
            xs_, ys_ = zip(*points, strict=True)
            ax.scatter(xs_, ys_, marker=marker, s=90, zorder=3, label=label)
    ax.set(xlim=(0, cfg.width_m), ylim=(0, cfg.height_m), aspect="equal", xlabel="x (m)", ylabel="y (m)")
    ax.set_title(f"{record.sim_s:.0f} s simulated: {len(record.events)} events, {len(record.delivered)} deliveries")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, file, bbox_inches="tight")


def draw_convergence(plant: Plant, log: Path, elements: list[tuple[str, str]], file: Path) -> int:
    if not log.is_file():
        raise InputError(f"--log: no event log at {log}")
    estimator = FrequencyEstimator(plant)
    n_events: list[int] = []
    curves: dict[tuple[str, str], list[float]] = {pair: [] for pair in elements}
    try:
        records = [r.fields for r in scan(log) if r.kind == "event"]
    except (LogError, OSError) as exc:
        raise InputError(f"--log {log}: {exc}") from None
    for event in records:
        s, e = plant.state_index.get(str(event.get("state"))), plant.event_index.get(str(event.get("event")))
        if s is None or e is None:
            raise InputError(f"{log}: event {event.get('seq')} is not of plant {plant.name!r}; pass its --plant")
        estimator.update(s, e)
        n_events.append(estimator.n_events)
        pi = estimator.pi_tilde()
        for state, ev in elements:
            curves[(state, ev)].append(pi[plant.state_index[state], plant.event_index[ev]])
    if not n_events:
        raise InputError(f"{log} holds no events (is it an lmid event log?)")
    columns = min(3, len(elements))
    rows = -(-len(elements) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    for ax, (state, ev) in zip(axes.ravel(), elements, strict=False):
        ax.plot(n_events, curves[(state, ev)], lw=1)
        ax.set(title=f"{ev} at {state}", xlabel="number of events", ylabel="π̃", ylim=(0, 1))
    for ax in axes.ravel()[len(elements) :]:
        ax.set_visible(False)
    fig.tight_layout()
    _save(fig, file)
    return len(n_events)


def _save(fig: plt.Figure, file: Path, **options: str) -> None:
    try:
        fig.savefig(file, dpi=120, **options)
    except OSError as exc:
        raise InputError(f"cannot write {file}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
