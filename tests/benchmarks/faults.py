"""Fault injection at full length: what the test suite runs shortened (tests/integration/test_faults.py).

Each row is one scenario on real processes at 200 events/s per robot: the time from the end of the
fault until the estimator is back in step (every robot's counted events plus its known-missing seqs
equal its generator's head), beside the length of the fault itself as the baseline (the ratio says
how many times shorter the catch-up is than the outage). The note gives the books afterwards:
events in the logs, events counted, executed events lost, events counted twice, seqs declared lost.
"Lost" is judged over what each cleanly stopped robot said it executed: a robot killed -9 takes its
unreceipted reports (well under a second of events) with it, and says nothing on exit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from tempfile import TemporaryDirectory

from tests.benchmarks.harness import Measured, Row
from tests.support import faults
from tests.support.faults import Outcome, System

RATE_HZ = 200.0


def _row(name: str, fault_s: float, run: Callable[[System], float], robots: int = 3) -> Row:
    with TemporaryDirectory() as folder, System(Path(folder), robots, RATE_HZ) as system:
        if name != "late start":
            system.start_estimator()
            system.wait_in_step(300, "the estimator to count")
        catch_up = run(system)
        executed = system.stop_robot()
        system.wait_in_step(300, "the last events to be counted", outboxes=False)
        lost = system.lost(executed)
        outcome = system.books(Outcome(name))
    note = (
        f"log {outcome.in_log}, counted {outcome.counted}, lost {lost}, double {outcome.double}, "
        f"declared {outcome.gaps}"
        + (f", {system.unreceipted_at_kill} unreceipted when killed" if name.startswith("robot") else "")
    )
    return Row(
        f"{name} ({robots} × {RATE_HZ:g} ev/s): back in step after",
        Measured(catch_up, " s", note),
        "the fault's length",
        Measured(fault_s, " s"),
        "0 lost, 0 double",
        lost == 0 and outcome.double == 0,
    )


def fault_rows() -> list[Row]:
    return [
        _row("late start", 100.0, lambda s: faults.late_start(s, 20_000), robots=1),
        _row("estimator SIGSTOP 30 s", 30.0, lambda s: faults.pause(s, "estimator", 30.0)),
        _row("generator SIGSTOP 30 s", 30.0, lambda s: faults.pause(s, "eventgen", 30.0)),
        _row("router down 30 s", 30.0, lambda s: faults.kill9(s, "router", s.start_router, down_s=30.0)),
        _row("generator kill -9, down 30 s", 30.0, lambda s: faults.kill9(s, "eventgen", s.start_eventgen, 30.0)),
        _row("estimator kill -9, down 30 s", 30.0, lambda s: faults.kill9(s, "estimator", s.start_estimator, 30.0)),
        _row("robot kill -9, down 30 s", 30.0, lambda s: faults.kill9(s, "robot", s.start_robot, 30.0)),
    ]
