"""Catching up with a robot's log (`estimator.catchup`): paging, back-off, when a head may be dropped,
and the behind-timer, over long simulated runs with a fake clock."""

import itertools

import pytest

from estimator import catchup
from estimator.catchup import AskAlive, CatchUp, Stalled, Verdict

EMPTY = {"replies": 0, "brought": 0, "behind": True, "held": False}


def run(watch: CatchUp, seconds: float, *, claimed: bool, heard: bool, held: bool = False, start: float = 0.0):
    """Page robot r1 for `seconds` in steps of 0.1 s: every page comes back empty at once; its
    generator's heads come every 0.5 s when `heard`. Returns (when each page was asked, the
    verdicts, the sweeps' effects with their time)."""
    dt = 0.1
    asked, verdicts, effects = [], [], []
    steps = round(seconds / dt)
    for k in range(steps):
        now = start + k * dt
        if heard and k % round(0.5 / dt) == 0:
            watch.heard("r1", now)
        if watch.page("r1", 100, now) is not None:
            asked.append(now)
            verdicts.append(watch.answered("r1", now, **{**EMPTY, "held": held}, claimed=claimed))
            if verdicts[-1] is Verdict.DROP_HEAD:
                break
        effects += [(now, e) for e in watch.sweep(now, lambda robot: True)]
    return asked, verdicts, effects


def test_empty_pages_back_off_doubling_to_five_seconds_and_go_on_for_ten_minutes_while_the_head_is_claimed():
    watch = CatchUp()
    asked, verdicts, _ = run(watch, 600.0, claimed=True, heard=True)
    assert set(verdicts) == {Verdict.LATER}  # never given up, however long
    gaps = [round(b - a, 1) for a, b in itertools.pairwise(asked)]
    assert gaps[:5] == [0.5, 1.0, 2.0, 4.0, 5.0] and set(gaps[4:]) == {catchup.RETRY_MAX_S}
    assert len(asked) > 600 / catchup.RETRY_MAX_S - 5


def test_a_head_the_generator_does_not_claim_is_dropped_once_pages_brought_nothing_for_ten_seconds():
    watch = CatchUp()
    asked, verdicts, _ = run(watch, 60.0, claimed=False, heard=True)
    assert verdicts[-1] is Verdict.DROP_HEAD and verdicts.count(Verdict.DROP_HEAD) == 1
    assert catchup.DOUBT_S <= asked[-1] - asked[0] < catchup.DOUBT_S + catchup.RETRY_MAX_S
    assert watch.dropped == {"r1": 1} and watch.behind_s("r1", asked[-1]) == 0.0


@pytest.mark.parametrize("held", [True, False])
def test_a_page_that_brings_something_resets_the_doubt_and_held_events_are_never_dropped(held):
    watch = CatchUp()
    now = 0.0
    for _ in range(100):  # 100 rounds of: an empty page, then one that brings something
        assert watch.page("r1", 1, now) is not None
        assert watch.answered("r1", now, **{**EMPTY, "held": held}, claimed=False) is Verdict.LATER
        now += catchup.RETRY_S
        assert watch.page("r1", 1, now) is not None
        assert watch.answered("r1", now, replies=1, brought=5, behind=True, held=held, claimed=False) is Verdict.NEXT
        assert watch.page("r1", 6, now) is not None  # the next page at once
        assert watch.answered("r1", now, replies=1, brought=5, behind=True, held=held, claimed=False) is Verdict.NEXT
        now += 1.0
    if held:
        _, verdicts, _ = run(watch, 120.0, claimed=False, heard=False, held=True, start=now)
        assert Verdict.DROP_HEAD not in verdicts  # the log itself said these seqs exist


def test_one_page_in_flight_per_robot_asked_again_when_its_answer_never_comes():
    watch = CatchUp()
    assert watch.page("r1", 7, 0.0) == catchup.Page("r1", 7, catchup.PAGE_EVENTS)
    assert watch.page("r1", 7, catchup.ASK_TIMEOUT_S - 0.01) is None
    assert watch.page("r1", 7, catchup.ASK_TIMEOUT_S) is not None


def test_at_most_so_many_robots_are_paged_at_once_and_a_lost_answer_frees_its_room():
    watch = CatchUp()
    robots = [f"r{k}" for k in range(catchup.PAGES_IN_FLIGHT + 10)]
    assert sum(watch.page(r, 0, 0.0) is not None for r in robots) == catchup.PAGES_IN_FLIGHT
    late = robots[-1]
    assert watch.page(late, 0, 1.0) is None
    watch.answered(robots[0], 1.0, **EMPTY, claimed=True)
    assert watch.page(late, 0, 1.0) is not None
    assert watch.sweep(catchup.ASK_TIMEOUT_S + 1.0, lambda robot: True) == []  # answers lost: rooms freed
    assert watch.page(robots[-2], 0, catchup.ASK_TIMEOUT_S + 1.0) is not None


def test_behind_for_more_than_ten_seconds_while_the_generator_answers_is_said_every_ten_seconds():
    watch = CatchUp()
    _, _, effects = run(watch, 125.0, claimed=True, heard=True)
    told = [t for t, e in effects if isinstance(e, Stalled)]
    assert told and catchup.STALL_S < told[0] <= catchup.STALL_S + catchup.SWEEP_S + 0.1
    assert [round(b - a) for a, b in itertools.pairwise(told)] == [10] * (len(told) - 1)
    assert len(told) == 12 and not any(isinstance(e, AskAlive) for _, e in effects)
    last = next(e for _, e in reversed(effects) if isinstance(e, Stalled))
    assert last.behind_s == pytest.approx(told[-1]) and last.heard_s <= 0.5
    assert watch.behind_s("r1", 125.0) == pytest.approx(125.0)


def test_a_generator_not_heard_from_is_asked_about_and_said_stalled_once_its_token_answers():
    watch = CatchUp()
    _, _, effects = run(watch, 60.0, claimed=True, heard=False)
    assert not any(isinstance(e, Stalled) for _, e in effects)  # a partition: nothing to say yet
    asks = [t for t, e in effects if isinstance(e, AskAlive)]
    assert asks[0] == pytest.approx(catchup.STALL_S + catchup.SWEEP_S, abs=0.11)
    assert [round(b - a) for a, b in itertools.pairwise(asks)] == [5] * (len(asks) - 1)
    watch.alive("r1", False, 60.0)
    assert not any(isinstance(e, Stalled) for e in watch.sweep(61.0, lambda robot: True))
    watch.alive("r1", True, 61.5)
    assert [type(e) for e in watch.sweep(62.0, lambda robot: True)] == [Stalled]


def test_a_robot_back_in_step_is_forgotten_its_status_says_zero_and_a_new_lag_starts_from_zero():
    watch = CatchUp()
    run(watch, 30.0, claimed=True, heard=True)
    assert watch.behind_s("r1", 30.0) == pytest.approx(30.0)
    watch.sweep(40.0, lambda robot: False)  # the live stream filled the hole
    assert watch.behind_s("r1", 40.0) == 0.0 and watch.behind == {}
    assert watch.page("r1", 500, 41.0) is not None
    assert watch.answered("r1", 41.0, replies=3, brought=10, behind=False, held=False, claimed=False) is (
        Verdict.CAUGHT_UP
    )
    assert watch.behind_s("r1", 50.0) == 0.0 and watch.sweep(50.0, lambda robot: True) == []


def test_a_page_that_got_no_reply_is_asked_again_half_as_large_and_grows_back_as_pages_bring_events():
    watch, now, limits = CatchUp(), 0.0, []
    for replies in [0] * 6 + [1] * 6:
        now += catchup.RETRY_MAX_S
        page = watch.page("r1", 0, now)
        limits.append(page.limit)
        watch.answered("r1", now, replies=replies, brought=replies * 100, behind=True, held=False, claimed=True)
    assert limits == [20_000, 10_000, 5_000, 2_500, 2_000, 2_000, 2_000, 4_000, 8_000, 16_000, 20_000, 20_000]
    assert watch.page("r2", 0, now).limit == catchup.PAGE_EVENTS  # per robot
