"""The offline subcommands of `lmid`: solve, identify, plant and plants, their parser and their tables.

Output for machines is `--json`; output for people is tables. `agents.cli` loads this module only
when one of these commands is asked for; the agents' own subcommands are listed in the parser's
help and parsed by each agent.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping
from importlib.metadata import version
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn
from rich.table import Table

from agents.common.parsing import Parser, fraction, seed_value, simulated_events
from agents.offline import plant_cmd
from agents.offline.reports import identify_from, identify_report, load_pi_tilde, read_source, solve_report, spec_report
from estimator.stopping import StoppingConfig
from protocol.errors import InputError
from protocol.plant_io import load_plant, shipped_plants


def build_parser(agents: Mapping[str, tuple[str, str]]) -> argparse.ArgumentParser:
    """The parser of every subcommand; `agents` (name → (module, summary)) are listed, each parsing its own."""
    parser = Parser(
        prog="lmid",
        description="On-line identification of language-measure parameters and optimal discrete-event supervision.",
    )
    parser.add_argument("--version", action="version", version=f"lmid {version('lmid')}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    plant_help = f"a plant file, or a shipped model's name ({', '.join(shipped_plants())})"

    solve = sub.add_parser(
        "solve",
        help="μ, the optimal policy and the supervised μ of a plant",
        description="Print the open-loop language measure, the Fu–Ray–Lagoa optimal policy and the measure under it.",
    )
    solve.add_argument("plant", help=plant_help)
    solve.add_argument(
        "--pi-tilde",
        type=Path,
        metavar="FILE",
        help="π̃ to use instead of the plant's nominal one: a JSON/YAML n×m matrix, "
        "or the output of `lmid identify --json`",
    )
    solve.add_argument(
        "--spec",
        type=Path,
        metavar="SPEC.gen",
        help="a specification (a libFAUDES .gen automaton over the plant's events): the supremal controllable "
        "sublanguage (libFAUDES SupCon), then the μ-optimal supervisor within it, on plant × spec",
    )
    solve.add_argument("--json", action="store_true", help="print JSON instead of tables")
    solve.set_defaults(handler=_solve)

    identify = sub.add_parser(
        "identify",
        help="identify π̃: of a simulated plant, or offline from a recording or an event log",
        description="Simulate N events from the plant's nominal π̃ (PLANT --events N), or read them from a "
        "recording or an event log (--from FILE), and run the estimator and both stopping rules.",
    )
    identify.add_argument("plant", nargs="?", help=plant_help + "; with --from, overrides the recording's own")
    source = identify.add_mutually_exclusive_group(required=True)
    source.add_argument("--events", type=simulated_events, metavar="N", help="simulate N events (at most 10 000 000)")
    source.add_argument(
        "--from",
        dest="source",
        type=Path,
        metavar="FILE",
        help="a recording (FILE.mcap, from `lmid record`) or an event log (lmid-state/events/R.events)",
    )
    identify.add_argument("--robot", help="with --from: the robot whose events to use (if the file holds several)")
    identify.add_argument("--mode", default="cumulative", help="with --from: the estimator mode (default cumulative)")
    identify.add_argument("--seed", type=seed_value, default=0, help="random seed (default 0)")
    identify.add_argument("--epsilon", type=fraction, default=0.05, help="rule 1 error bound ε")
    identify.add_argument("--lambda", dest="lam", type=fraction, default=0.05, help="rule 1 risk λ: P{|error| ≥ ε} ≤ λ")
    identify.add_argument("--eta", type=fraction, default=0.01, help="rule 2 tolerance η")
    identify.add_argument("--json", action="store_true", help="print JSON instead of tables")
    identify.set_defaults(handler=_identify)

    for name, (_, summary) in agents.items():
        sub.add_parser(name, help=summary, add_help=False)  # parsed by the agent's own parser
    plant_cmd.add_parser(sub, plant_help)
    plants = sub.add_parser("plants", help="list the shipped plant models")
    plants.set_defaults(handler=_plants)
    return parser


def _solve(args: argparse.Namespace) -> int:
    plant = load_plant(args.plant)
    pi = load_pi_tilde(args.pi_tilde, plant) if args.pi_tilde else plant.nominal_pi_tilde()
    if args.spec is not None:
        report = spec_report(plant, pi, args.spec)
        if args.json:
            print(json.dumps(report))
        else:
            _print_spec(report)
        return 0
    report = solve_report(plant, pi)
    if args.json:
        print(json.dumps(report))
        return 0
    table = Table(title=f"{plant.name}: language measure")
    for column in ("state", "χ", "μ open loop", "μ supervised", "disabled here"):
        table.add_column(column, justify="right" if column.startswith(("χ", "μ")) else "left")
    disabled: dict[str, list[str]] = {}
    for state, event in report["policy"]["disabled"]:
        disabled.setdefault(state, []).append(event)
    for i, state in enumerate(plant.states):
        table.add_row(
            state.name,
            f"{state.chi:g}",
            f"{report['mu'][i]:.6f}",
            f"{report['mu_supervised'][i]:.6f}",
            " ".join(disabled.get(state.name, [])),
        )
    console = Console()
    console.print(table)
    count = len(report["policy"]["disabled"])
    console.print(
        f"optimal policy: {count or 'no'} controllable event(s) disabled, {report['iterations']} iteration(s)"
    )
    return 0


def _print_spec(report: dict[str, Any]) -> None:
    console = Console()
    supcon, optimal, free = report["supcon"], report["optimal"], report["unconstrained"]
    console.print(
        f"{report['plant']} under spec {report['spec']!r}: plant × spec restricted to the supremal controllable "
        f"sublanguage has {supcon['states']} states and {supcon['transitions']} transitions"
    )
    table = Table(title="μ at the initial state")
    for column in ("supervisor", "disabled (state, spec state, event)", "μ(initial)"):
        table.add_column(column, justify="right" if column.startswith("μ") else "left")
    table.add_row("none (open loop, ignores the spec)", "—", f"{free['mu_open']:.6f}")
    table.add_row("μ-optimal, no spec (Fu–Ray–Lagoa)", str(len(free["disabled"])), f"{free['mu_optimal']:.6f}")
    table.add_row("supremal controllable (SupCon)", str(len(supcon["disabled"])), f"{supcon['mu_initial']:.6f}")
    table.add_row(
        "μ-optimal within it", f"{len(supcon['disabled'])} + {len(optimal['disabled'])}", f"{optimal['mu_initial']:.6f}"
    )
    console.print(table)
    for name, pairs in (("SupCon disables", supcon["disabled"]), ("and the μ-optimal one also", optimal["disabled"])):
        shown = ", ".join(f"{q}|{s}:{e}" for q, s, e in pairs[:30]) or "nothing"
        console.print(f"{name}: {shown}{' …' if len(pairs) > 30 else ''}")
    console.print(f"closed loop nonblocking: {'yes' if optimal['nonblocking'] else 'NO'}")


def _identify(args: argparse.Namespace) -> int:
    config = StoppingConfig(epsilon=args.epsilon, lam=args.lam, eta=args.eta)
    if args.source is not None:
        source = read_source(args.source, args.robot)
        plant = load_plant(args.plant) if args.plant else source.plant
        if plant is None:
            raise InputError(f"{args.source} does not say its plant: pass PLANT (e.g. {shipped_plants()[0]})")
        with LazyProgress(source.events[-1]["seq"] if source.events else 1, "identifying") as progress:
            report = identify_from(source, plant, config, args.mode, progress.update)
    else:
        if args.plant is None:
            raise InputError("identify --events N needs PLANT")
        plant = load_plant(args.plant)
        with LazyProgress(args.events, "identifying") as progress:
            report = identify_report(plant, args.events, args.seed, config, progress.update)
    if args.json:
        print(json.dumps(report))
        return 0
    _print_identify(report)
    return 0


def _print_identify(report: dict[str, Any]) -> None:
    """The tables of `identify`; with `--from`, "true" is the plant's nominal π̃ (if it has one)."""
    console = Console()
    origin = f" of {report['robot']} in {report['source']}" if "source" in report else ""
    table = Table(title=f"{report['plant']}: π̃ identified from {report['n_events']} events{origin}")
    truth_name = "π̃ nominal" if "source" in report else "π̃ true"
    for column in ("from", "event", "count", truth_name, "π̃ estimate", "|error|"):
        table.add_column(column, justify="left" if column in ("from", "event") else "right")
    truth, hat, counts = report["pi_tilde_true"], report["pi_tilde_hat"], report["counts"]
    for i, state in enumerate(report["states"]):
        for j, event in enumerate(report["events"]):
            known = truth is not None and truth[i][j] > 0
            if known or counts[i][j] > 0:
                table.add_row(
                    state,
                    event,
                    str(counts[i][j]),
                    f"{truth[i][j]:.4f}" if truth is not None else "—",
                    f"{hat[i][j]:.4f}",
                    f"{abs(hat[i][j] - truth[i][j]):.4f}" if truth is not None else "—",
                )
    console.print(table)
    gaussian, pf = report["stopping"]["gaussian"], report["stopping"]["perron_frobenius"]
    rules = Table(
        title=f"rule 1 (ε={gaussian['epsilon']}, λ={gaussian['lambda']}): {gaussian['n_required']} visits per state"
    )
    for column in ("state", "visits", "plug-in bound (eq. 22)", "met at event", "per row: visits", "per row: met at"):
        rules.add_column(column, justify="left" if column == "state" else "right")
    for row, whole in zip(gaussian["per_state"], gaussian["row"]["per_state"], strict=True):
        missing = "not yet" if row["visits"] else "never visited"
        rules.add_row(
            row["state"],
            str(row["visits"]),
            _or_dash(row["plugin_bound"]),
            _or_dash(row["met_at"], missing),
            str(whole["required"]),
            _or_dash(whole["met_at"], missing),
        )
    console.print(rules)
    error = report["max_abs_error"]
    console.print(
        f"max |error| over visited states: {'—' if error is None else f'{error:.4f}'}; never visited: "
        f"{', '.join(report['never_visited']) or 'none'}"
    )
    row = gaussian["row"]
    console.print(f"rule 1 per element ({gaussian['n_required']} visits per state): {_rule_1(gaussian)}")
    console.print(f"rule 1 per row (every element of the row within ε at once): {_rule_1(row)}")
    if gaussian["transient"]:
        console.print(
            f"transient states, visited but not recurring, left out of rule 1: {', '.join(gaussian['transient'])}"
        )
    pf_met = f"met at event {pf['met_at']}" if pf["met_at"] is not None else "not met"
    console.print(f"rule 2 (η={pf['eta']}, N_stop={pf['n_stop']}): {pf_met}, residual {pf['residual']:.2e}")


def _rule_1(section: dict[str, Any]) -> str:
    """How far rule 1 is, over the recurrent states: met at an event, or which states are still short."""
    if section["met_at"] is not None:
        return f"met for every recurrent state at event {section['met_at']}"
    waiting = section["waiting"]
    return f"not met; {len(waiting)} recurrent states still short: {', '.join(waiting)}" if waiting else "not met"


def _or_dash(value: Any, missing: str = "—") -> str:
    return missing if value is None else str(value)


class LazyProgress:
    """A progress bar on stderr that appears only once the work will take over a second."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label = total, label
        self.started = time.perf_counter()
        self.bar: Progress | None = None
        self.task: Any = None

    def __enter__(self) -> LazyProgress:
        return self

    def update(self, done: int) -> None:
        elapsed = time.perf_counter() - self.started
        if self.bar is None and done < self.total and elapsed * self.total / done > 1.0:
            self.bar = Progress(
                *Progress.get_default_columns()[:1],
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self.bar.start()
            self.task = self.bar.add_task(self.label, total=self.total)
        if self.bar is not None:
            self.bar.update(self.task, completed=done)

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()


def _plants(args: argparse.Namespace) -> int:
    for name in shipped_plants():
        print(name)
    return 0
