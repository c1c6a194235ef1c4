"""One robot's sequence: exactly once, in order, bounded holds that no flood can freeze, declared gaps."""

import numpy as np

from estimator.sequence import MAX_AHEAD, MAX_HELD, Sequence
from protocol.event_columns import EventColumns


def rows(seqs, state=1, event=2, policy=0):
    return EventColumns.of_rows([(int(s), state, event, policy) for s in seqs])


def counted_seqs(taken):
    return taken.counted.seq.tolist()


def test_in_order_events_pass_straight_through():
    seq = Sequence()
    assert counted_seqs(seq.take(rows(range(1, 101)))) == list(range(1, 101))
    assert seq.last_seq == 100 and not seq.behind


def test_events_after_a_gap_wait_and_are_counted_when_it_fills():
    seq = Sequence()
    seq.take(rows(range(1, 11)))
    assert counted_seqs(seq.take(rows(range(21, 31)))) == [] and seq.behind
    assert counted_seqs(seq.take(rows(range(11, 21)))) == list(range(11, 31))
    assert not seq.held and seq.last_seq == 30


def test_a_flood_far_past_every_bound_never_stops_the_next_event(rng):
    """Ten times the hold and ten times the distance bound of far-future seqs: the hold stays bounded,
    and the next in-order event (and the ones after it) are still counted."""
    seq = Sequence(max_held=1_000, max_ahead=10_000)
    seq.take(rows(range(1, 6)))
    flood = rng.integers(7, 100_000, size=10 * 10_000)
    taken = seq.take(rows(flood))
    assert len(seq.held) <= 1_000 and taken.too_far > 0 and taken.dropped > 0
    assert counted_seqs(seq.take(rows([6]))) and seq.last_seq >= 6
    assert seq.head_seq <= seq.last_seq + 10_000  # untrusted seqs never make it chase beyond the bound


def test_the_default_bounds_hold_against_a_flood_twice_their_size():
    seq = Sequence()
    seq.take(rows([1]))
    seq.take(rows(np.arange(3, 3 + 2 * MAX_HELD)))  # all within reach, twice what may be held
    seq.take(rows([MAX_AHEAD + 10, 10 * MAX_AHEAD]))  # beyond reach
    assert len(seq.held) <= MAX_HELD
    assert seq.take(rows([2])).counted.size >= 1 and seq.last_seq >= 2


def test_what_the_log_says_replaces_what_a_live_message_claimed():
    seq = Sequence()
    seq.take(rows([1]))
    seq.take(rows([3], state=5))  # a live claim about seq 3, held
    taken = seq.take(EventColumns.of_rows([(2, 1, 2, 0), (3, 7, 2, 0)]), trusted=True)  # the log's 2 and 3
    assert taken.counted.state.tolist() == [1, 7]


def test_a_declared_gap_is_known_missing_and_what_was_held_inside_it_counts():
    seq = Sequence()
    seq.take(rows(range(1, 101)))
    seq.take(rows([150, 151, 260]))  # live events inside the gap-to-be, and one after it
    taken = seq.declare(101, 250, "unlogged")
    assert counted_seqs(taken) == [150, 151] and seq.last_seq == 250
    assert seq.missing == 150 - 2 and taken.gaps[0].counted == 2
    assert counted_seqs(seq.take(rows(range(251, 261)))) == list(range(251, 261))
    assert seq.declare(101, 250, "unlogged").gaps == []  # told again: nothing new
    assert 260 - seq.missing == 100 + 2 + 10  # counted = last seq − known missing


def test_a_gap_over_seqs_already_counted_misses_nothing():
    seq = Sequence()
    seq.take(rows(range(1, 51)))
    seq.declare(41, 50, "unlogged")  # the log lost events the estimator had counted
    assert seq.missing == 0 and seq.gaps[0].counted == 10 and seq.last_seq == 50


def test_a_gap_ahead_waits_in_line():
    seq = Sequence()
    seq.take(rows(range(1, 11)))
    assert counted_seqs(seq.declare(21, 30, "corrupt")) == []
    taken = seq.take(rows([*range(11, 21), 31]))
    assert counted_seqs(taken) == [*range(11, 21), 31] and seq.missing == 10


def test_state_round_trips():
    seq = Sequence()
    seq.take(rows(range(1, 11)))
    seq.declare(11, 20, "unlogged")
    seq.note_head(40)
    again = Sequence()
    again.restore(seq.state())
    assert (again.last_seq, again.head_seq, again.missing) == (20, 40, 10) and again.behind


def test_the_latest_head_not_the_highest_says_whether_the_generator_stands_by_it():
    seq = Sequence()
    seq.take(rows(range(1, 11)))
    seq.note_head(10**9)  # a forged head, far ahead
    assert seq.claimed and seq.behind
    seq.note_head(10)  # the generator's own: nothing more than was counted
    assert not seq.claimed and seq.behind and seq.head_seq == 10 + MAX_AHEAD
    assert seq.forget_head() == 10 + MAX_AHEAD and not seq.behind
    seq.note_head(12)
    assert seq.claimed and seq.head_seq == 12
