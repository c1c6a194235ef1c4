"""The zenoh bus on one in-process session: feeds keep order, share turns, and wake an idle poll."""

import threading
import time

import pytest

from agents.common.bus import FEED_BURST, BusError, ZenohBus
from tests.integration.processes import wait_until


def drain(bus, count, timeout_s=5.0):
    got = []
    while len(got) < count:
        sample = bus.poll(timeout_s)
        assert sample is not None, f"only {len(got)} of {count} samples arrived"
        got.append(sample)
    return got


def test_a_busy_feed_keeps_its_order_and_cannot_starve_another(bus):
    bus.subscribe("t/busy", stream=True)
    bus.subscribe("t/quiet", stream=True)
    for k in range(5 * FEED_BURST):
        bus.publish("t/busy", str(k).encode())
    bus.publish("t/quiet", b"q")
    got = drain(bus, 5 * FEED_BURST + 1)
    busy = [int(s.payload) for s in got if s.key == "t/busy"]
    assert busy == list(range(5 * FEED_BURST))
    quiet_at = next(k for k, s in enumerate(got) if s.key == "t/quiet")
    assert quiet_at <= FEED_BURST + 1  # its turn came after one burst of the busy feed, not after all of it
    assert bus.poll(0.05) is None


def test_an_idle_poll_wakes_on_a_sample_and_order_survives_the_hand_off(bus):
    bus.subscribe("t/a", stream=True)
    assert bus.poll(0.05) is None  # the feed is now lent to its waiter
    sent = threading.Event()

    def publish_later():
        sent.wait(5)
        for k in range(200):
            bus.publish("t/a", str(k).encode())

    thread = threading.Thread(target=publish_later)
    thread.start()
    sent.set()
    got = drain(bus, 200)
    thread.join(5)
    assert [int(s.payload) for s in got] == list(range(200))


def test_queries_are_answered_while_a_feed_is_busy(bus):
    bus.subscribe("t/busy", stream=True)
    bus.serve("t/ask", lambda key, parameters: [(key, b"answer")])
    for k in range(3 * FEED_BURST):
        bus.publish("t/busy", str(k).encode())
    replies = []
    asker = threading.Thread(target=lambda: replies.extend(bus.get("t/ask", timeout_s=5.0)))
    asker.start()
    drain(bus, 3 * FEED_BURST)
    while asker.is_alive():  # the reply is sent from inside poll
        bus.poll(0.05)
    assert [r.payload for r in replies] == [b"answer"]


def test_a_callback_subscription_and_a_feed_both_deliver(bus):
    bus.subscribe("t/feed", stream=True)
    bus.subscribe("t/callback")
    bus.publish("t/feed", b"f")
    bus.publish("t/callback", b"c")
    assert sorted(s.payload for s in drain(bus, 2)) == [b"c", b"f"]


def test_drain_takes_what_is_ready_up_to_its_limit_in_turns_and_never_waits(bus):
    bus.subscribe("t/busy", stream=True)
    bus.subscribe("t/quiet", stream=True)
    assert bus.drain(10) == []  # nothing there: it returns at once
    for k in range(3 * FEED_BURST):
        bus.publish("t/busy", str(k).encode())
    bus.publish("t/quiet", b"q")
    got = [bus.poll(5.0)]
    deadline = time.monotonic() + 5.0
    while len(got) < 3 * FEED_BURST + 1 and time.monotonic() < deadline:
        batch = bus.drain(50)
        assert len(batch) <= 50
        got += batch
    assert [int(s.payload) for s in got if s.key == "t/busy"] == list(range(3 * FEED_BURST))
    assert next(k for k, s in enumerate(got) if s.key == "t/quiet") <= FEED_BURST
    assert bus.drain(10) == []


def test_a_callback_error_is_raised_after_the_samples_that_came_before_it(bus):
    bus.subscribe("t/callback")
    bus.publish("t/callback", b"first")
    assert bus.poll(5.0).payload == b"first"
    bus.publish("t/callback", b"second")
    wait_until(lambda: bus._inbox, 5.0, "the second sample in the inbox")
    bus._deliver(RuntimeError("boom"))  # what a failing callback queues, behind it
    assert [s.payload for s in bus.drain(10)] == [b"second"]
    with pytest.raises(BusError, match="boom"):
        bus.drain(10)


def answer_in_the_background(bus, until):
    """Poll on another thread so that queries get answered while the test thread waits in a get."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            bus.poll(0.02)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        return until()
    finally:
        stop.set()
        thread.join()


def test_a_get_delivers_every_reply_on_one_key_not_only_the_last(bus):
    """A replay answers in chunks on one key; zenoh's default consolidation would keep only the last."""
    bus.serve("t/log", lambda key, parameters: [(key, str(k).encode()) for k in range(30)])
    other = ZenohBus(bus.session)
    replies = answer_in_the_background(bus, lambda: other.get("t/log?after=0", timeout_s=5.0))
    assert [r.payload for r in replies] == [str(k).encode() for k in range(30)]


def test_a_request_never_waits_and_its_callback_runs_on_the_polling_thread(bus):
    bus.serve("t/plant", lambda key, parameters: [(key, b"plant"), (key, b"again")])
    answers = []
    bus.request("t/plant", lambda replies: answers.append((threading.get_ident(), [r.payload for r in replies])))
    bus.request("t/nobody", lambda replies: answers.append((threading.get_ident(), [r.payload for r in replies])))
    assert answers == []  # nothing ran yet: requests return at once
    wait_until(lambda: bus.poll(0.05) is None and len(answers) == 2, 10, "both requests to finish")
    assert sorted(payloads for _, payloads in answers) == [[], [b"plant", b"again"]]
    assert {ident for ident, _ in answers} == {threading.get_ident()}


def test_a_wildcard_query_reaches_each_queryable_with_its_own_key(bus):
    """`lmid/*/plant` reaches every robot's queryable, each called with the key it was declared for."""
    seen = []
    for robot in ("r1", "r2"):
        bus.serve(f"lmid/{robot}/plant", lambda key, parameters: seen.append(key) or [(key, key.encode())])
    other = ZenohBus(bus.session)
    replies = answer_in_the_background(bus, lambda: other.get("lmid/*/plant", timeout_s=5.0))
    assert sorted(seen) == ["lmid/r1/plant", "lmid/r2/plant"]
    assert sorted(r.payload for r in replies) == [b"lmid/r1/plant", b"lmid/r2/plant"]


def test_liveliness_is_asked_without_waiting(bus):
    bus.token("t/alive/one")
    answers = []
    bus.alive_request("t/alive/*", answers.append)
    bus.alive_request("t/dead/*", answers.append)
    wait_until(lambda: bus.poll(0.05) is None and len(answers) == 2, 10, "both liveliness requests")
    assert sorted(answers) == [False, True]


def test_an_expected_key_still_arrives_on_a_wildcard_feed_with_its_own_key(bus):
    bus.subscribe("t/*/events", stream=True)
    bus.expect("t/a/events")
    bus.expect("t/a/events")  # twice: declared once
    assert list(bus._expected) == ["t/a/events"]
    for k in range(10):
        bus.publish("t/a/events", str(k).encode())
        bus.publish("t/b/events", str(k).encode())
    got = drain(bus, 20)
    assert [int(s.payload) for s in got if s.key == "t/a/events"] == list(range(10))
    assert [int(s.payload) for s in got if s.key == "t/b/events"] == list(range(10))


def test_a_key_declared_ahead_answers_gets_only_once_it_has_a_payload(bus):
    def ask():  # the queryable answers inside poll/drain, as the agent's loop runs them
        answers = []
        bus.request("t/est", answers.append, timeout_s=5.0)
        wait_until(lambda: bus.poll(0.01) is None and answers, 10, "the get to complete")
        return [s.payload for s in answers[0]]

    bus.declare("t/est", latest=True)
    assert ask() == []
    bus.publish("t/est", b"one", latest=True)
    bus.publish("t/est", b"two", latest=True)
    assert ask() == [b"two"]


def test_a_runs_feed_hands_over_each_run_of_a_key_whole_in_order_and_counts_payloads_against_the_limit(bus):
    """10× a feed's turn of one key and two keys interleaved on a wildcard: every payload once, in order,
    each `Sample` one key's run; `drain(limit)` counts payloads, not samples."""
    bus.subscribe("r/one", stream=True, runs=True)
    bus.subscribe("w/*", stream=True, runs=True)
    sent = 10 * FEED_BURST
    for k in range(sent):
        bus.publish("r/one", str(k).encode())
        bus.publish(f"w/{'ab'[k % 3 == 0]}", str(k).encode())
    got = [bus.poll(5.0)]
    deadline = time.monotonic() + 5.0
    while sum(1 + len(s.more) for s in got) < 2 * sent and time.monotonic() < deadline:
        batch = bus.drain(100)
        assert sum(1 + len(s.more) for s in batch) <= 100
        got += batch
    one = [int(p) for s in got if s.key == "r/one" for p in s.payloads()]
    assert one == list(range(sent))
    assert any(len(s.more) >= FEED_BURST - 1 for s in got if s.key == "r/one")  # runs, not one sample each
    wild = [(s.key, int(p)) for s in got if s.key.startswith("w/") for p in s.payloads()]
    assert wild == [(f"w/{'ab'[k % 3 == 0]}", k) for k in range(sent)]  # the keys' order kept across runs
    assert bus.drain(10) == []
