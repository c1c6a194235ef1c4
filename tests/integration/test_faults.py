"""Fault injection on real processes: after each fault the estimator is back in step, and at the end its
counts equal the logs entry by entry: 0 lost, 0 double-counted, every declared gap accounted for.

The outages here are shortened (the rates are not) to keep the suite fast; the benchmark
(`python -m tests.benchmarks --only faults`) runs them at full length. A gap 10× the replay chunk
(2000 events) is tested at full size: the late start after 20 000 events per robot.
"""

from __future__ import annotations

import pytest

from tests.support import faults
from tests.support.faults import Outcome, System


@pytest.fixture
def folder(tmp_path):
    yield tmp_path
    for log in sorted(tmp_path.glob("*.log")):  # shown by pytest when the test failed
        print(f"--- {log.name}\n{log.read_text(errors='replace')[-3000:]}")


@pytest.mark.timeout(600)
def test_a_late_start_ten_chunks_behind_then_a_flipped_checkpoint_then_kill9(folder):
    """The flipped checkpoint comes right after the late start: the recount then pages through a log
    already past 10 chunks, but not through the events a kill -9 first would have let the robot add
    at 2000 a second (the recount's time grows with the log; a restart from a checkpoint's does not)."""
    with System(folder, robots=1, rate_hz=2000.0) as system:
        faults.late_start(system, 20_000)
        faults.flipped_checkpoint(system)
        assert "recounting from the event logs" in system.agents.log("estimator")
        faults.kill9(system, "estimator", system.start_estimator)
        executed = system.stop_robot()
        system.wait_in_step(120, "the last events to be counted", outboxes=False)
        lost = system.lost(executed)
        outcome = system.books(Outcome("estimator faults"))
    assert outcome.counted == outcome.in_log > 20_000
    assert (lost, outcome.double, outcome.gaps) == (0, 0, 0)


@pytest.mark.timeout(600)
def test_pauses_outages_and_kills_of_every_process_at_200_events_per_second(folder):
    with System(folder, robots=3, rate_hz=200.0) as system:
        system.start_estimator()
        system.wait_in_step(120, "the estimator to count")
        faults.pause(system, "estimator", 5.0)
        faults.pause(system, "eventgen", 5.0)  # the robots keep executing into their outboxes
        faults.kill9(system, "router", system.start_router, down_s=4.0)
        faults.kill9(system, "eventgen", system.start_eventgen, down_s=2.0)
        faults.kill9(system, "robot", system.start_robot, down_s=1.0)
        executed = system.stop_robot()
        system.wait_in_step(120, "the events before the cut to be counted", outboxes=False)
        lost = system.lost(executed)  # before the cut, which takes executed events with it on purpose
        system.start_robot()
        faults.truncated_log(system, "r2", records=40)
        system.stop_robot()
        system.wait_in_step(120, "the last events to be counted", outboxes=False)
        outcome = system.books(Outcome("process faults"))
    assert lost == 0 and outcome.double == 0
    assert outcome.in_log < outcome.counted <= outcome.in_log + 41  # the cut events stay counted, once
    assert outcome.gaps > 0  # the reservations of the unclean generator stops, and the cut, are declared
