"""The robot side: the seq authority, in the robot's report order."""

import pytest

from protocol.errors import Rejected
from protocol.inbound import RawReport
from robot_sim.eventgen import EventGenerator
from robot_sim.eventlog import EventLog


def raw(state, event, nxt, rseq=1, policy=0, epoch=1, floor=None):
    return RawReport("r1", 0.0, state, event, nxt, policy, epoch, rseq, 1 if floor is None else floor)


def test_seq_rises_from_one_and_survives_a_restart(pioneer, tmp_path):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1"))
    out = [gen.feed_raw(raw("q0", "s", "q1", 1), 1.0), gen.feed_raw(raw("q1", "X", "q2", 2), 2.0)]
    assert [e["seq"] for e in out] == [1, 2] and gen.state == pioneer.state_index["q2"]
    gen.log.close()
    again = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1"))
    assert again.seq == 2 and again.state == pioneer.state_index["q2"]
    assert (again.order.epoch, again.order.logged) == (1, 2)  # where the robot's numbering stood
    assert again.feed_raw(raw("q2", "a", "q4", 3), 3.0)["seq"] == 3
    again.log.close()


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (raw("q0", "X", "q2"), "no_transition"),
        (raw("q0", "s", "q9"), "no_transition"),
        (raw("q99", "s", "q1"), "unknown_state"),
        (raw("q0", "zz", "q1"), "unknown_event"),
    ],
)
def test_invalid_transitions_are_refused(pioneer, tmp_path, bad, reason):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1"))
    with pytest.raises(Rejected) as info:
        gen.feed_raw(bad, 0.0)
    assert info.value.reason == reason and gen.seq == 0
    gen.log.close()


def test_a_robot_that_jumped_is_followed_and_counted_as_resync(pioneer, tmp_path):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1"))
    gen.feed_raw(raw("q9", "A", "q1"), 0.0)
    assert gen.resyncs == 1 and gen.state == pioneer.state_index["q1"]
    gen.log.close()


def test_reports_are_logged_in_the_robots_order_once_with_lost_ones_declared(pioneer, tmp_path):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events", "r1"))
    reports = [raw("q9", "o", "q9", k) for k in (1, 3, 2, 2, 1)]  # out of order, with resends
    ordered = gen.order_reports(reports)
    assert [r.rseq for _, r in ordered.reports] == [1, 2, 3] and ordered.duplicates == 2
    lost = gen.order_reports([raw("q9", "o", "q9", 9, floor=7)]).reports  # 4-6 gone from the outbox, 7-8 late
    assert lost == [] and gen.order.lost == 3
    late = gen.order_reports([raw("q9", "o", "q9", 8, floor=7), raw("q9", "o", "q9", 7, floor=7)]).reports
    assert [(n, r.rseq) for n, r in late] == [(3, 7), (0, 8), (0, 9)]
    made_up = gen.order_reports([raw("q9", "o", "q9", 5, epoch=10**9, floor=5)]).reports  # a forged epoch ...
    assert [r.rseq for _, r in made_up] == [5]  # ... is ordered on its own, and declares nothing lost
    assert [r.rseq for _, r in gen.order_reports([raw("q9", "o", "q9", 10)]).reports] == [10]  # the real one runs on
    gen.log.close()
