"""The benchmark table's own arithmetic (what a figure called p99 is) and how a timed-out section is reported."""

import pytest
from rich.console import Console

from tests.benchmarks.harness import Measured, Row, exit_code, p50_p99, print_table, run_section, run_sections
from tests.integration.processes import TimedOut, wait_until


@pytest.mark.parametrize(
    ("n", "p99"), [(1, 1), (2, 2), (99, 99), (100, 99), (101, 100), (1000, 990), (270_000, 267_300)]
)
def test_p99_is_the_nearest_rank_of_the_samples(n, p99):
    """Of the samples 1..n, shuffled: at least 99 % of them are ≤ the p99, and no smaller sample has that."""
    samples = [float((k * 7919) % n + 1) for k in range(n)]  # a permutation of 1..n (7919 is prime)
    assert sorted(samples) == [float(k) for k in range(1, n + 1)]
    median, found = p50_p99(samples)
    assert found == p99
    assert sum(s <= found for s in samples) >= 0.99 * n > sum(s <= found - 1 for s in samples)
    assert median == (n + 1) / 2


def test_a_section_that_times_out_is_one_failing_row_and_the_run_exits_1():
    """Nothing measured from what arrived by the deadline: the row says what was waited for, fails, and
    the run's exit code says so; a missed target alone is a result (NO), not a failure of the run."""
    measured = Row("rate", Measured(5.0, "ev/s"), "raw", Measured(10.0, "msg/s"), "≥ 0.9×", False)

    def waits() -> list[Row]:
        wait_until(lambda: False, 0.05, "the estimator to count 100 of 100 events", poll_s=0.01)
        return [measured]

    (row,) = run_section("ingest", waits)
    assert row.timed_out and row.met is False and row.lmid.value is None
    assert row.lmid.note == "timed out after 0.05 s waiting for the estimator to count 100 of 100 events"
    assert run_section("ingest", lambda: [measured]) == [measured]
    assert exit_code([measured]) == 0
    assert exit_code([measured, row]) == 1


def times_out() -> list[Row]:
    raise TimedOut("raw pub/sub delivered 9 of 10 messages in 60 s")


def test_a_timed_out_row_is_printed_as_such():
    (row,) = run_section("latency", times_out)
    console = Console(width=200, record=True)
    print_table([row], console)
    text = console.export_text()
    assert "TIMED OUT" in text and "raw pub/sub delivered 9 of 10 messages in 60 s" in text


def test_the_benchmarks_exit_non_zero_when_a_section_times_out():
    """What `python -m tests.benchmarks` returns (its main is `run_sections` over every section)."""
    solved = Row("solve", Measured(1.0, "s"), "b", Measured(2.0, "s"), "≤ 0.5 s", False)  # missed: still exit 0
    sections = {"solve": lambda: [solved], "ingest": times_out}
    console = Console(width=200, record=True)
    assert run_sections(sections, ["solve"], console) == 0
    assert run_sections(sections, ["solve", "ingest"], console) == 1
    assert "raw pub/sub delivered 9 of 10 messages" in console.export_text()
