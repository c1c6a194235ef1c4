"""The benchmark table: each figure beside a baseline measured in the same run, and their ratio.

A row's `ratio` says how many times better lmid is than its baseline (a speed-up for times, a
quotient for rates); a baseline that cannot finish is run under a time limit in a spawned child
and reported as such, never guessed.

A section that waits for what it measures (events counted, replies, acknowledgements) and passes its
deadline raises `TimedOut`: a rate or a percentile of whatever had arrived by then would be the
figure of another, unstated experiment. `run_section` turns it into one failing row, printed as
TIMED OUT, and `run_sections` then has `python -m tests.benchmarks` exit 1 after printing the table.
"""

from __future__ import annotations

import math
import multiprocessing
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from rich.console import Console
from rich.table import Table

from tests.integration.processes import TimedOut


def p50_p99(samples: list[float]) -> tuple[float, float]:
    """The median and the 99th percentile by nearest rank: the smallest sample that at least 99 % of
    the samples do not exceed (of 1000 latencies the 990th; of 100 the 99th, not the largest)."""
    ordered = sorted(samples)
    return statistics.median(ordered), ordered[max(0, math.ceil(0.99 * len(ordered)) - 1)]


@dataclass(frozen=True)
class Measured:
    """One figure: a value in `unit`, or why there is none."""

    value: float | None
    unit: str
    note: str = ""

    def text(self) -> str:
        if self.value is None:
            return self.note
        return f"{_si(self.value)}{self.unit}" + (f" ({self.note})" if self.note else "")


@dataclass(frozen=True)
class Row:
    figure: str
    lmid: Measured
    baseline_name: str
    baseline: Measured
    target: str = ""
    met: bool | None = None
    higher_is_better: bool = False
    timed_out: bool = False

    @property
    def ratio(self) -> str:
        if self.lmid.value is None or self.baseline.value is None or not self.lmid.value:
            return "—"
        r = self.lmid.value / self.baseline.value if self.higher_is_better else self.baseline.value / self.lmid.value
        return f"{r:.3g}×"


def time_median(fn: Callable[[], Any], repeat: int = 5, warmup: bool = True) -> float:
    """Median wall time of `fn` in seconds, after one warm-up call unless `warmup` is false."""
    if warmup:
        fn()
    samples = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - started)
    return statistics.median(samples)


def time_with_limit(target: Callable[..., float], args: tuple[Any, ...], limit_s: float) -> Measured:
    """Run `target(*args) -> seconds` in a spawned child; stop it after `limit_s`."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(1) as pool:
        pending = pool.apply_async(target, args)
        try:
            return Measured(pending.get(timeout=limit_s), "s")
        except multiprocessing.TimeoutError:
            pool.terminate()
            return Measured(None, "s", f"stopped after {limit_s:g} s")


def run_section(name: str, rows: Callable[[], list[Row]]) -> list[Row]:
    """The rows of one section; a section that timed out gives one failing row that says what it waited for."""
    try:
        return rows()
    except TimedOut as exc:
        return [Row(f"{name}: timed out", Measured(None, "", str(exc)), "—", Measured(None, "", "—"), "", False,
                    timed_out=True)]  # fmt: skip


def run_sections(sections: dict[str, Callable[[], list[Row]]], names: Iterable[str], console: Console) -> int:
    """Run the sections `names` in order and print their table; the exit code of `python -m tests.benchmarks`."""
    rows: list[Row] = []
    for name in names:
        with console.status(f"benchmark: {name}"):
            rows += run_section(name, sections[name])
    print_table(rows, console)
    return exit_code(rows)


def exit_code(rows: list[Row]) -> int:
    """1 when a row timed out, else 0 (a target missed is a measured result, printed as NO)."""
    return 1 if any(row.timed_out for row in rows) else 0


def print_table(rows: list[Row], console: Console) -> None:
    table = Table(title="lmid benchmarks (each baseline measured in this run)")
    for column in ("figure", "lmid", "baseline", "baseline value", "ratio", "target", "met"):
        table.add_column(column, justify="right" if column in ("lmid", "baseline value", "ratio") else "left")
    for row in rows:
        met = "TIMED OUT" if row.timed_out else "—" if row.met is None else ("yes" if row.met else "NO")
        table.add_row(row.figure, row.lmid.text(), row.baseline_name, row.baseline.text(), row.ratio, row.target, met)
    console.print(table)


def _si(value: float) -> str:
    for scale, prefix in ((1e9, " G"), (1e6, " M"), (1e3, " k"), (1.0, " "), (1e-3, " m"), (1e-6, " µ")):
        if abs(value) >= scale:
            return f"{value / scale:.3g}{prefix}"
    return f"{value:.3g} "
