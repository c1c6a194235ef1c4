"""The cadence of Π̃ and the status (`estimator.cadence`): at most once per interval per robot, at most
`per_s` per second over the shard, every robot in its turn; and the pace of a shard's ticks."""

import math

import numpy as np
import pytest

from estimator.cadence import NewsCadence, RestCadence, Spacing, TickPace


def test_a_robots_first_rest_goes_at_once_and_the_next_one_interval_later():
    cadence = RestCadence(interval_s=1.0, per_s=100.0, burst=10)
    cadence.stale("r1")
    assert cadence.due(0.0) == ["r1"]
    cadence.stale("r1")
    assert cadence.due(0.5) == [] and cadence.due(0.999) == []
    assert cadence.due(1.0) == ["r1"] and cadence.next_due_s() is None


def test_the_budget_bounds_rests_per_second_and_every_robot_gets_its_turn():
    cadence = RestCadence(interval_s=1.0, per_s=50.0, burst=20)
    robots = [f"r{k}" for k in range(1000)]
    sent: list[str] = []
    now = 0.0
    for _ in range(2000):  # 20 s in ticks of 10 ms, every robot with news at every tick
        for robot in robots:
            cadence.stale(robot)
        sent += cadence.due(now)
        now += 0.01
    assert len(sent) <= 20 + 50 * 20
    assert len(sent) >= 50 * 20 - 1 and len(set(sent)) == len(robots)  # round robin: each one in 20 s
    assert sent[:1000] == robots  # in the order they went stale


def test_a_robot_with_news_not_yet_published_waits_and_take_all_empties_the_queue():
    cadence = RestCadence()
    cadence.stale("r1")
    cadence.stale("r2")
    assert cadence.due(0.0, skip={"r1": None}) == ["r2"]
    assert cadence.take_all() == ["r1"] and cadence.due(5.0) == []


def test_costly_rests_take_at_most_their_share_of_the_time_over_the_whole_run():
    """Each rest costs 4 ms of CPU (a status on a loaded machine) or 100 ms (a large plant's): over
    60 s the rests' CPU stays within `share` of the time, plus one burst of credit, at every moment,
    and after the first second no tick's rests take more than 15 ms (or one rest)."""
    for cost_s in (0.004, 0.1):
        cadence = RestCadence(interval_s=0.1, per_s=50.0, burst=20, share=0.1)
        robots = [f"r{k}" for k in range(1000)]
        spent, now, sent = 0.0, 0.0, 0
        for _ in range(6000):  # 60 s in ticks of 10 ms, every robot with news at every tick
            for robot in robots:
                cadence.stale(robot)
            out = cadence.due(now)
            cadence.spent(cost_s * len(out))
            spent, sent = spent + cost_s * len(out), sent + len(out)
            assert spent <= 0.1 * now + 0.1 + cost_s * 20  # at most one burst beyond the share, all along
            # once the cost is known, no burst of rests holds back the μ of the next tick for long
            assert now < 1.0 or len(out) * cost_s <= max(cost_s, 0.015)
            now += 0.01
        assert spent >= 0.1 * 60 * 0.9  # and the budget is used: rests are not starved either
        assert sent <= 50 * 60 + 20


def test_after_a_quiet_spell_the_rests_saved_up_hold_back_the_next_mu_by_a_burst_of_credit_at_most():
    """However long the shard was quiet, the credit it saved up pays for one short burst (10 ms, a fifth
    of the 50 ms event → μ target, or one rest), not for a burst of every robot waiting."""
    for cost_s in (0.0005, 0.004, 0.03):
        cadence = RestCadence(interval_s=0.1, per_s=50.0, burst=20, share=0.1)
        cadence.stale("r0")
        cadence.spent(cost_s * len(cadence.due(0.0)))  # the cost of a rest is known from now on
        for k in range(1000):
            cadence.stale(f"r{k}")
        for quiet_s in (1.0, 10.0, 600.0):
            out = cadence.due(quiet_s)
            cadence.spent(cost_s * len(out))
            assert out and len(out) * cost_s <= max(0.010, cost_s) + 1e-12


def test_cheap_rests_keep_a_small_shards_interval():
    cadence = RestCadence(interval_s=0.1, per_s=50.0, burst=20, share=0.1)
    sent, now = [], 0.0
    for _ in range(1000):  # 10 s, 3 robots with news every 10 ms, each rest costing 0.5 ms
        for robot in ("r1", "r2", "r3"):
            cadence.stale(robot)
        out = cadence.due(now)
        cadence.spent(0.0005 * len(out))
        sent += out
        now += 0.01
    assert all(
        sent.count(r) >= 85 for r in ("r1", "r2", "r3")
    )  # about every 0.1 s each (ticks of 10 ms): not throttled


def test_news_goes_out_once_per_interval_on_average_per_robot_and_none_is_dropped():
    """A seeded stream of news for 50 robots over 20 s on a 10 ms clock, at most 7 sent a tick: no robot
    twice within half the interval nor more often than once per interval over the run, every robot's
    news out within the interval plus the waits the cap makes, the longest allowed first; and on exit
    whatever waits goes out."""
    rng = np.random.default_rng(3)
    robots = [f"r{k}" for k in range(50)]
    cadence, interval, most = NewsCadence(), 0.25, 7
    sent: dict[str, list[float]] = {r: [] for r in robots}
    news_at: dict[str, float] = {}
    worst_wait = 0.0
    for step in range(2000):
        now = step * 0.01
        news = [r for r in robots if rng.random() < 0.3]
        cadence.news(news)
        for robot in news:
            news_at.setdefault(robot, now)
        out = cadence.due(now, interval, most)
        assert len(out) <= most
        for robot in out:
            sent[robot].append(now)
            worst_wait = max(worst_wait, now - news_at.pop(robot))
        wait = cadence.next_due_s(now)
        assert (wait is None) == (not news_at) and (wait is None or wait >= 0.0)
    for times in sent.values():
        assert len(times) > 20 and min(np.diff(times)) >= interval / 2 - 1e-9
        for k in range(len(times)):  # from any send on, at most one per interval: the average holds throughout
            later = [t for t in times[k:] if t < times[k] + 4 * interval - 1e-9]
            assert len(later) <= 4 + 1
    assert worst_wait <= interval + 50 / most * 0.01 + 1e-9  # a turn of the queue at `most` a tick
    assert sorted(cadence.take_all()) == sorted(news_at) and cadence.take_all() == []


def test_a_tick_without_events_waits_for_the_pace_and_one_with_events_does_not():
    pace = TickPace(0.005)
    assert pace.wait_s(10.0, events=False) == 0.0  # the first tick works
    assert pace.wait_s(10.001, events=False) == pytest.approx(0.004)  # a head woke it: nothing to do yet
    assert pace.wait_s(10.002, events=True) == 0.0  # events: counted at once, whatever the pace
    assert pace.wait_s(10.006, events=False) == pytest.approx(0.001)  # the pace counts from that work
    assert pace.wait_s(10.0071, events=False) == 0.0
    wakes = 11.0 + np.arange(10_000) * 1e-4  # 10 000 wake-ups in 1 s
    works = [now for now in wakes.tolist() if pace.wait_s(now, events=False) == 0.0]
    assert min(np.diff(works)) >= 0.005 - 1e-9 and 190 <= len(works) <= 200  # once per interval, no more
    with pytest.raises(ValueError):
        TickPace(float("nan"))


def test_a_clock_that_steps_back_does_not_hold_the_tick_for_the_step():
    pace = TickPace(0.005)
    assert pace.wait_s(1000.0, events=False) == 0.0
    assert pace.wait_s(900.0, events=False) == 0.0  # 100 s back: work now, not in 100 s
    assert pace.wait_s(900.001, events=False) == pytest.approx(0.004)


def test_news_held_back_by_its_interval_is_worked_at_its_due_time_not_a_whole_interval_later():
    """Events every 10 ms, one robot, publish interval 5 ms: a μ once held back (its event came 4 ms
    after its last μ) goes out at its due time. Waiting for the next paced tick instead had put each μ
    ~5 ms late, and each next one as late again, for the rest of the run (p99 7 ms where 2 was due)."""
    pace = TickPace(0.005)
    assert pace.wait_s(0.000, events=True) == 0.0  # an event: counted, its μ out at 0.000
    assert pace.wait_s(0.004, events=True) == 0.0  # an event 4 ms later: counted, its μ held to 0.005
    pace.wake_at(0.005)
    assert pace.wait_s(0.0045, events=False) == pytest.approx(0.0005)  # a head: not yet
    assert pace.wait_s(0.005, events=False) == 0.0  # due: worked now (the pace alone said 0.009)
    assert pace.wait_s(0.006, events=False) == pytest.approx(0.004)  # then the pace as before
    assert pace.wake == math.inf  # the wake-up is used once


def test_spacing_lets_an_early_send_through_after_a_quiet_spell_and_holds_a_flood_to_its_rate():
    spacing = Spacing()
    assert spacing.at("r1") == -math.inf
    spacing.sent("r1", 0.0, 0.005)
    assert spacing.at("r1") == pytest.approx(0.0025)  # 4 ms later is allowed: a steady stream's jitter
    spacing.sent("r1", 0.004, 0.005)
    assert spacing.at("r1") == pytest.approx(0.0075)
    sends, now = [], 1.0  # a flood: a send whenever allowed, for 1 s
    while now < 2.0:
        now = max(now, spacing.at("r1"))
        sends.append(now)
        spacing.sent("r1", now, 0.005)
    assert 200 <= len(sends) <= 202 and min(np.diff(sends)) >= 0.0025 - 1e-12
