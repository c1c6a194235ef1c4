"""Attack on claim 5: ZenohBus subscriptions and Python threads (an in-process zenoh peer, no router)."""

import tempfile
import threading
import time
from pathlib import Path
from unittest import mock

import pytest

import agents.common.bus as busmod
from agents.common.bus import BusError


def _poll_keys(bus, n, timeout=5.0):
    got, deadline = set(), time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        s = bus.poll(0.1)
        if s:
            got.add(s.key)
    return got


def test_callback_subscriptions_start_no_thread_and_deliver(bus):
    before = threading.active_count()
    for k in range(500):
        bus.subscribe(f"lmid/r{k}/policy")
        bus.serve(f"lmid/r{k}/plant", lambda key, p: [(key, b"x")])
    assert threading.active_count() == before
    for k in range(500):
        bus.publish(f"lmid/r{k}/policy", b"p")
    assert len(_poll_keys(bus, 500)) == 500


def test_a_failing_callback_reaches_poll_as_bus_error(bus, monkeypatch):
    bus.subscribe("lmid/r1/policy")
    monkeypatch.setattr(busmod, "_converted", lambda sample: (_ for _ in ()).throw(RuntimeError("boom")))
    bus.publish("lmid/r1/policy", b"x")
    with pytest.raises(BusError):
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            bus.poll(0.1)


def test_stream_subscriptions_still_start_a_thread_each(bus):
    """`stream=True` (a Feed) starts a waiter thread per subscription: `lmid record --robots` of 100
    robots subscribes 7 keys per robot that way, and made 702 Python threads. Past MAX_FEEDS a stream
    key is a callback: the threads stay bounded however many robots."""
    from agents.common.bus import MAX_FEEDS
    from agents.interop import record

    before = threading.active_count()
    config = record.RecordConfig(Path(tempfile.mkdtemp()) / "x.mcap", tuple(f"r{k}" for k in range(100)))
    record.Recorder(config, bus, mock.MagicMock(), say=lambda s: None)
    started = threading.active_count() - before
    assert started <= MAX_FEEDS + 2, f"{started} Python threads for one recorder of 100 robots"
