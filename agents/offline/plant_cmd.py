"""`lmid plant`: plants out to, and in from, the DES tools; and a picture of a plant.

- `lmid plant export PLANT FILE.gen`: the DFSA as a libFAUDES System (states, events, which are
  controllable, δ, the initial state; every state marked), and χ, θ, π̃ and the descriptions in
  the sidecar `FILE.lmid.yaml` beside it (`protocol.gen_format`).
- `lmid plant import FILE.gen [--chi FILE] [--pi FILE] [--output PLANT.yaml]`: a plant file from a
  `.gen` file, χ and θ from `--chi` (default: the sidecar beside it), π̃ from `--pi` (default: the χ
  file's own); validated as plant files are. It prints the plant file unless `--output` is given.
- `lmid plant draw PLANT [--policy FILE] [--spec SPEC.gen] [--color-by chi|mu] [--label event|pi]
  OUT.svg|OUT.png|OUT.dot`: the DFSA drawn with graphviz (its `dot` program: `apt install graphviz`);
  `.dot` writes the graph's source and needs no program, for any graphviz tool or viewer. States are
  coloured by χ or by μ (red negative, white 0, green positive), the initial state has an arrow from
  "start"; controllable events are thick blue arrows with a bar at their tail and their names in
  bold, uncontrollable ones thin, dashed and grey; events the policy disables are red and struck
  out. `--label pi` writes each event's π̃ beside its name (the nominal, or `--pi-tilde FILE`).
  `--policy` takes `lmid solve --json`'s output, a policy message (`{"disabled": [[state, event],
  ...]}`), or `lmid/<robot>/policy` as `lmid watch --json` prints it. With `--spec SPEC.gen` it draws
  what `lmid solve PLANT --spec SPEC.gen` supervises: the product of the plant with the spec's
  supremal controllable sublanguage, states `q|s` (the title counts the events the spec removes), and
  `--policy` then takes that command's `--json` output (its `optimal.disabled` triples).
"""

from __future__ import annotations

import argparse
import html
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agents.offline.reports import load_pi_tilde
from estimator.measure import language_measure, transition_cost_matrix
from protocol.errors import InputError
from protocol.gen_format import gen_text, load_gen_plant, sidecar, sidecar_path
from protocol.plant import Plant
from protocol.plant_io import load_plant, plant_to_mapping, read_structured_file

FORMATS = ("svg", "png", "dot")
NEGATIVE, ZERO, POSITIVE = (215, 48, 39), (255, 255, 255), (26, 152, 80)


def add_parser(sub: Any, plant_help: str) -> None:
    """The `plant` command and its three subcommands, on the CLI's subparsers."""
    plant = sub.add_parser(
        "plant", help="export to / import from libFAUDES .gen files; draw a plant", description=__doc__.split("\n\n")[0]
    )
    what = plant.add_subparsers(dest="plant_command", required=True, parser_class=type(plant))
    export = what.add_parser("export", help="a plant as a libFAUDES .gen file, with chi/theta/pi in a sidecar")
    export.add_argument("plant", help=plant_help)
    export.add_argument("file", type=Path, help="the .gen file to write (FILE.lmid.yaml is written beside it)")
    export.set_defaults(handler=export_plant)
    imports = what.add_parser("import", help="a plant file from a libFAUDES .gen file and chi/theta/pi values")
    imports.add_argument("file", type=Path, help="a .gen file")
    imports.add_argument("--chi", type=Path, metavar="FILE", help="chi and theta (default: FILE.lmid.yaml beside it)")
    imports.add_argument("--pi", type=Path, metavar="FILE", help="pi per (state, event) (default: the chi file's)")
    imports.add_argument("--output", type=Path, metavar="PLANT.yaml", help="write the plant file here (default: print)")
    imports.set_defaults(handler=import_plant)
    draw = what.add_parser("draw", help="draw a plant's DFSA with graphviz (SVG, PNG or DOT source)")
    draw.add_argument("plant", help=plant_help)
    draw.add_argument(
        "file", type=Path, help="OUT.svg, OUT.png or OUT.dot (the graph's source: no graphviz program needed)"
    )
    draw.add_argument("--policy", type=Path, metavar="FILE", help="strike out the events this policy disables")
    draw.add_argument(
        "--spec", type=Path, metavar="SPEC.gen", help="draw the product with this spec, as `lmid solve --spec` solves"
    )
    draw.add_argument("--color-by", choices=("chi", "mu"), default="chi", help="colour states by χ (default) or μ")
    draw.add_argument("--label", choices=("event", "pi"), default="event", help="edges: event names, or with π̃")
    draw.add_argument("--pi-tilde", type=Path, metavar="FILE", help="π̃ instead of the nominal (for μ and --label pi)")
    draw.set_defaults(handler=draw_plant)


def export_plant(args: argparse.Namespace) -> int:
    plant = load_plant(args.plant)
    if args.file.suffix.lower() != ".gen":
        raise InputError(f"{args.file}: a libFAUDES generator file is named FILE.gen")
    text = gen_text(plant)
    values = yaml.safe_dump(sidecar(plant), sort_keys=False, allow_unicode=True)
    _write(args.file, text)
    _write(sidecar_path(args.file), values)
    transitions = int(plant.defined.sum())
    print(
        f"lmid plant: wrote {args.file} ({plant.n_states} states, {plant.n_events} events, {transitions} transitions) "
        f"and {sidecar_path(args.file).name}"
    )
    return 0


def import_plant(args: argparse.Namespace) -> int:
    plant = load_gen_plant(args.file, args.chi, args.pi)
    text = yaml.safe_dump(plant_to_mapping(plant), sort_keys=False, allow_unicode=True)
    if args.output is None:
        sys.stdout.write(text)
        return 0
    _write(args.output, text)
    print(f"lmid plant: wrote {args.output} ({plant.n_states} states, {plant.n_events} events)", file=sys.stderr)
    return 0


def draw_plant(args: argparse.Namespace) -> int:
    plant = load_plant(args.plant)
    fmt = args.file.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise InputError(f"{args.file}: draw writes {' or '.join(f'.{f}' for f in FORMATS)}")
    pi = load_pi_tilde(args.pi_tilde, plant) if args.pi_tilde else plant.nominal_pi_tilde()
    removed = np.zeros(plant.delta.shape, dtype=bool)
    if args.spec:
        plant, pi, removed = spec_product(plant, pi, args.spec)
    disabled = read_policy(args.policy, plant, bool(args.spec)) if args.policy else np.zeros(plant.delta.shape, bool)
    if args.color_by == "mu":
        values = language_measure(transition_cost_matrix(plant, pi, ~(disabled | removed)), plant.chi)
    else:
        values = plant.chi
    edge_pi = pi if args.label == "pi" else None
    source = dot_source(plant, disabled, values, "μ" if args.color_by == "mu" else "χ", removed, edge_pi)
    _write_bytes(args.file, source.encode() if fmt == "dot" else render(source, fmt))
    spec = f", {int(removed.sum())} removed by the spec (not drawn)" if args.spec else ""
    print(f"lmid plant: drew {args.file} ({plant.n_states} states, {int(disabled.sum())} events disabled{spec})")
    return 0


def spec_product(plant: Plant, pi_tilde: np.ndarray, spec_file: Path) -> tuple[Plant, np.ndarray, np.ndarray]:
    """The product `lmid solve --spec` supervises (its DFSA, π̃, and the events the spec removes)."""
    from protocol.gen_format import read_gen
    from supervisor.spec import solve_with_spec, spec_from_generator  # libFAUDES, only with --spec

    try:
        text = spec_file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--spec: cannot read {spec_file}: {exc}") from None
    solution = solve_with_spec(
        plant, pi_tilde, spec_from_generator(read_gen(text, str(spec_file)), plant, str(spec_file))
    )
    return solution.product, solution.pi_tilde, solution.spec_disabled


def read_policy(path: Path, plant: Plant, product: bool = False) -> np.ndarray:
    """The n×m disabled mask of a policy file; every pair must be a controllable transition. A
    product's policy (`lmid solve --spec --json`: [plant state, spec state, event] triples) names
    the product's states `q|s`, and needs `product` (the drawing's --spec)."""
    data = read_structured_file(path)
    if isinstance(data, dict) and isinstance(data.get("optimal"), dict) and "spec" in data:
        if not product:
            raise InputError(f"{path}: a policy of the product with spec {data['spec']!r}: pass --spec SPEC.gen")
        triples = data["optimal"].get("disabled")
        if not isinstance(triples, list) or not all(isinstance(x, list) and len(x) == 3 for x in triples):
            raise InputError(f"{path}: expected 'optimal': {{'disabled': [[state, spec state, event], ...]}}")
        data = {"disabled": [[f"{q}|{s}", e] for q, s, e in triples]}
    elif isinstance(data, dict) and isinstance(data.get("policy"), dict):
        data = data["policy"]
    pairs = data.get("disabled") if isinstance(data, dict) else None
    if not isinstance(pairs, list):
        raise InputError(f"{path}: expected a policy with 'disabled': [[state, event], ...]")
    mask = np.zeros(plant.delta.shape, dtype=bool)
    for pair in pairs:
        if not (isinstance(pair, list) and len(pair) == 2):
            raise InputError(f"{path}: {pair!r:.60} is not a [state, event] pair")
        i, j = plant.state_index.get(str(pair[0])), plant.event_index.get(str(pair[1]))
        if i is None or j is None or plant.delta[i, j] < 0:
            raise InputError(f"{path}: {pair[0]} --{pair[1]}--> is not a transition of plant {plant.name!r}")
        if not plant.controllable[j]:
            raise InputError(f"{path}: {pair[1]} is uncontrollable: no policy can disable it")
        mask[i, j] = True
    return mask


def colour(value: float, scale: float) -> str:
    """Red below 0, white at 0, green above, saturated at ±scale."""
    t = max(-1.0, min(1.0, value / scale)) if scale > 0 else 0.0
    end = POSITIVE if t > 0 else NEGATIVE
    rgb = [round(z + abs(t) * (e - z)) for z, e in zip(ZERO, end, strict=True)]
    return "#" + "".join(f"{c:02x}" for c in rgb)


def dot_source(
    plant: Plant,
    disabled: np.ndarray,
    values: np.ndarray,
    label: str,
    removed: np.ndarray | None = None,
    pi_tilde: np.ndarray | None = None,
) -> str:
    """The plant as a graphviz digraph: one node per state, one edge per (from, to, kind) of event;
    `removed`: events a spec removes (they lead nowhere in a product: counted in the title, not drawn);
    `pi_tilde`: written beside each event's name."""
    scale = float(np.abs(values).max()) if label == "μ" else 1.0
    removed = np.zeros(plant.delta.shape, dtype=bool) if removed is None else removed
    legend = (
        "controllable events thick and blue with a bar, uncontrollable thin and dashed, disabled red and struck out"
    )
    lines = [
        f'digraph "{_quote(plant.name)}" {{',
        "  rankdir=LR; node [shape=circle, style=filled, fontname=Helvetica]; edge [fontname=Helvetica];",
        f'  labelloc=t; label="{_quote(plant.name)}: states coloured by {label} (red < 0 < green); {legend}'
        + (f'; the {int(removed.sum())} events the spec removes are not drawn";' if removed.any() else '";'),
        "  start [shape=point, width=0.1];",
    ]
    for i, state in enumerate(plant.states):
        text = f"{_quote(state.name)}\\n{label}={values[i]:.3g}"
        lines.append(f'  s{i} [label="{text}", fillcolor="{colour(float(values[i]), scale)}"];')
    lines.append(f"  start -> s{plant.initial};")
    groups: dict[tuple[int, int, str], list[str]] = {}
    for i, j in np.argwhere(plant.defined).tolist():
        kind = "disabled" if disabled[i, j] else "controllable" if plant.controllable[j] else "uncontrollable"
        name = html.escape(_struck(plant.event_names[j]) if kind == "disabled" else plant.event_names[j])
        if kind == "controllable":
            name = f"<B>{name}</B>"
        if pi_tilde is not None:
            name += f" {pi_tilde[i, j]:.3g}"
        groups.setdefault((i, int(plant.delta[i, j]), kind), []).append(name)
    for (i, k, kind), names in groups.items():
        words = "<BR/>".join(names)
        text = f"<S>{words}</S>" if kind == "disabled" else words
        lines.append(f"  s{i} -> s{k} [label=<{text}>, {EDGE_STYLES[kind]}];")
    lines.append("}")
    return "\n".join(lines) + "\n"


EDGE_STYLES = {  # legible at the default size: the controllable mark is a thick bar on a thick blue arrow
    "controllable": "color=royalblue3, fontcolor=royalblue4, penwidth=2.2, dir=both, arrowtail=tee, arrowsize=1.1",
    "uncontrollable": "style=dashed, color=gray45, fontcolor=gray25",
    "disabled": "color=red, fontcolor=red, style=dotted, penwidth=2.2, dir=both, arrowtail=tee",
}


def render(source: str, fmt: str) -> bytes:
    import graphviz  # only to draw

    try:
        image: bytes = graphviz.Source(source).pipe(format=fmt)  # graphviz has no type hints
        return image
    except graphviz.ExecutableNotFound:
        raise InputError("drawing needs graphviz's dot program: apt install graphviz") from None
    except graphviz.CalledProcessError as exc:
        raise InputError(f"dot failed: {exc.stderr.decode(errors='replace')[:300] if exc.stderr else exc}") from None


def _struck(name: str) -> str:
    """The name with a stroke through every character (U+0336), which every renderer draws; the label
    is also marked <S> (strike-through), which SVG viewers draw too."""
    return "".join(c + "\u0336" for c in name)


def _quote(text: str) -> str:
    return text.replace("\\", "\\\\").replace('"', '\\"')


def _write(path: Path, text: str) -> None:
    _write_bytes(path, text.encode())


def _write_bytes(path: Path, data: bytes) -> None:
    try:
        path.write_bytes(data)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
