"""The robot's outbox and the generator's ordering: nothing executed is lost to an outage that fits."""

from collections import namedtuple

import numpy as np

from robot_sim.outbox import Outbox, RawOrder
from robot_sim.restarts import next_epoch, robot_seed

Report = namedtuple("Report", "epoch rseq floor")


def as_reports(wire):
    return [Report(r["epoch"], r["rseq"], r["floor"]) for r in wire]


def test_an_outage_ten_times_the_resend_delay_loses_nothing():
    """The generator hears nothing for 10 × the resend delay; afterwards every report is logged once."""
    outbox, order, logged, now = Outbox(epoch=3, resend_after_s=1.0), RawOrder(), [], 0.0
    for k in range(3000):  # 30 s at 100 reports/s, the first and last 5 s heard, the 20 s between not
        now = k / 100
        sent = [outbox.add({"n": k}, now), *outbox.due(now)]
        if not 5 <= now < 25:
            ordered = order.take(as_reports(sent))
            logged += [r.rseq for lost, r in ordered.reports if not lost]
            outbox.ack(order.epoch, order.logged, now)
    while outbox.reports:  # the generator is back: resends drain the outbox
        now += 1.0
        logged += [r.rseq for _, r in order.take(as_reports(outbox.due(now))).reports]
        outbox.ack(order.epoch, order.logged, now)
    assert logged == list(range(1, 3001)) and outbox.dropped == 0 and outbox.resent > 0


def test_a_full_outbox_drops_its_oldest_and_the_generator_declares_them_lost():
    outbox, order = Outbox(epoch=1, capacity=100), RawOrder()
    heard = order.take(as_reports([outbox.add({"n": k}, 0.0) for k in range(10)]))  # before the outage
    outbox.ack(1, order.logged, 0.0)
    wire = [outbox.add({"n": k}, 0.0) for k in range(1000)]  # none acknowledged: 900 must go
    ordered = order.take(as_reports(wire[-1:]))  # the generator hears again with the newest report
    assert len(heard.reports) == 10 and outbox.dropped == 900 and ordered.reports == []  # it waits for the rest
    ordered = order.take(as_reports(outbox.due(5.0)))
    assert [(lost, r.rseq) for lost, r in ordered.reports][:2] == [(900, 911), (0, 912)]
    assert order.logged == 1010


def test_each_epoch_is_ordered_on_its_own_and_made_up_ones_freeze_nothing():
    order = RawOrder(max_epochs=4)
    assert len(order.take([Report(1, 1, 1), Report(1, 2, 1)]).reports) == 2
    assert len(order.take([Report(2, 1, 1)]).reports) == 1 and order.epoch == 2  # the robot restarted
    forged = order.take([Report(10**9 + k, 7, 7) for k in range(100)])  # a flood of made-up epochs
    assert all(lost == 0 for lost, _ in forged.reports)  # nothing declared lost for them
    taken = order.take([Report(2, 3, 2), Report(2, 2, 2)])  # the real epoch, forgotten meanwhile, runs on
    assert [r.rseq for _, r in taken.reports] == [2, 3] and all(lost == 0 for lost, _ in taken.reports)


def test_acks_of_another_epoch_or_going_back_change_nothing():
    outbox = Outbox(epoch=2)
    for k in range(5):
        outbox.add({"n": k}, 0.0)
    outbox.ack(1, 5, 0.0)
    outbox.ack(2, 3, 0.0)
    outbox.ack(2, 1, 0.0)
    assert [r["rseq"] for r in outbox.reports] == [4, 5] and outbox.floor == 4


def test_each_start_draws_a_fresh_stream_and_the_same_start_the_same_one(tmp_path):
    epochs = [next_epoch(tmp_path, "r1") for _ in range(2)]
    assert epochs == [1, 2] and next_epoch(tmp_path, "r2") == 1
    draw = lambda epoch: np.random.default_rng(robot_seed(0, "r1", epoch)).random(1000)  # noqa: E731
    assert not np.array_equal(draw(epochs[0]), draw(epochs[1]))
    np.testing.assert_array_equal(draw(epochs[1]), draw(epochs[1]))


def test_a_damaged_start_count_still_gives_a_newer_epoch(tmp_path):
    next_epoch(tmp_path, "r1")
    (tmp_path / "r1.starts").write_bytes(b"garbage")
    assert next_epoch(tmp_path, "r1", clock=1.8e9) > 1.8e9
