"""The robot side: the durable event log and the seq authority."""

import pytest

from robot_sim.eventgen import EventGenerator, Rejected
from robot_sim.eventlog import EventLog


def raw(state, event, nxt, policy=0):
    return {"robot": "r1", "t": 0.0, "state": state, "event": event, "next": nxt, "policy": policy}


def test_seq_rises_from_one_and_survives_a_restart(pioneer, tmp_path):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events"))
    out = [gen.feed_raw(raw("q0", "s", "q1"), 1.0), gen.feed_raw(raw("q1", "X", "q2"), 2.0)]
    gen.log.commit(2.0)
    assert [e["seq"] for e in out] == [1, 2] and gen.state == pioneer.state_index["q2"]
    gen.log.close()
    again = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events"))
    assert again.seq == 2 and again.state == pioneer.state_index["q2"]
    assert again.feed_raw(raw("q2", "a", "q4"), 3.0)["seq"] == 3


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (raw("q0", "X", "q2"), "no_transition"),
        (raw("q0", "s", "q9"), "no_transition"),
        (raw("q99", "s", "q1"), "unknown_name"),
        (raw("q0", "zz", "q1"), "unknown_name"),
    ],
)
def test_invalid_transitions_are_refused(pioneer, tmp_path, bad, reason):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events"))
    with pytest.raises(Rejected) as info:
        gen.feed_raw(bad, 0.0)
    assert info.value.reason == reason and gen.seq == 0


def test_a_robot_that_jumped_is_followed_and_counted_as_resync(pioneer, tmp_path):
    gen = EventGenerator(pioneer, "r1", EventLog(tmp_path / "r1.events"))
    gen.feed_raw(raw("q9", "A", "q1"), 0.0)
    assert gen.resyncs == 1 and gen.state == pioneer.state_index["q1"]


def test_log_replays_and_cuts_a_torn_record(pioneer, tmp_path):
    path = tmp_path / "r1.events"
    gen = EventGenerator(pioneer, "r1", EventLog(path))
    for _ in range(5):
        gen.feed_raw(raw("q9", "o", "q9"), 0.0)
    gen.log.commit(0.0)
    assert [e["seq"] for e in gen.log.read_after(2, 10)] == [3, 4, 5]
    assert [e["seq"] for e in gen.log.read_after(0, 2)] == [1, 2]
    assert gen.log.read_after(5, 10) == []
    gen.log.close()
    intact = path.stat().st_size
    with open(path, "ab") as f:
        f.write(b"\x87\xa1v")  # a record cut off mid-write
    log = EventLog(path)
    assert log.last_seq == 5 and path.stat().st_size == intact
    log.append([{**log.last_event, "seq": 6}])
    log.commit(0.0)
    assert [e["seq"] for e in log.read_after(4, 10)] == [5, 6]
