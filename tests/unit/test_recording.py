"""Recordings without processes: the recorder over the in-memory bus (holes fetched from the log,
estimates kept once an interval and always the last, plants attached, refusals counted), the file
read back (JSON Schemas per kind, topics), the seq tracker, and the log a replay serves."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from agents.record import RecordConfig, Recorder
from protocol import keys, messages
from protocol.plant_io import plant_to_mapping
from protocol.recording import LogView, Recording, RecordingWriter, SeqTracker
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


def test_recorder_fills_holes_from_the_log_thins_estimates_and_attaches_plants(tmp_path, pioneer):
    network = FakeNetwork()
    robot_side, recorder_bus = network.bus(), network.bus()
    events = [{"v": 2, **e} for e in events_from(pioneer, "r1", np.random.default_rng(3), 30)]
    body = [{k: v for k, v in e.items() if k != "v"} for e in events]
    robot_side.serve(keys.event_log("r1"), lambda key, p: [(key, messages.encode_array("event", [
        e for e in body if int(p["after"]) < e["seq"] <= int(p["after"]) + int(p["limit"])]))])  # fmt: skip
    plant = messages.encode("plant", {"robot": "r1", "plant": plant_to_mapping(pioneer)})
    robot_side.serve(keys.plant("r1"), lambda key, _: [(key, plant)])
    path = tmp_path / "run.mcap"
    writer = RecordingWriter(path, "test")
    clock = iter(range(10**6))
    recorder = Recorder(
        RecordConfig(path, None, estimate_interval_s=1.0), recorder_bus, writer, lambda: next(clock), say=lambda _: None
    )
    deliver = lambda now: [recorder.handle(s, now) for s in recorder_bus.drain(1000)]  # noqa: E731
    robot_side.publish(keys.events("r1"), messages.encode_many("event", body[:10]))
    robot_side.publish(keys.events("r1"), messages.encode_many("event", body[20:]))  # seqs 11..20 missed live
    robot_side.publish(keys.events("r1"), b"not msgpack")
    mu = {"robot": "r1", "plant": pioneer.name, "t": 0.0, "states": list(pioneer.state_names),
          "mu": [0.0] * 17, "mu_supervised": [0.0] * 17, "policy": 0}  # fmt: skip
    for k in range(1, 6):  # five estimates within one interval: the first and the last are recorded
        robot_side.publish(keys.estimate("r1", "mu"), messages.encode("mu", {**mu, "seq": k, "n_events": k}))
    deliver(0.0)
    deliver(0.5)  # the hole's fetch and the plant's answer come back on this drain
    recorder.tick(0.5)
    recorder.close(0.6)
    recording = Recording.open(path)
    seqs = [e.fields["seq"] for e in recording.entries(["r1"], ["event"])]
    assert sorted(seqs) == list(range(1, 31)) and len(seqs) == 30
    assert [e.fields["n_events"] for e in recording.entries(["r1"], ["mu"])] == [1, 5]
    assert plant_to_mapping(recording.plants["r1"]) == plant_to_mapping(pioneer)
    assert recorder.refused["not_msgpack"] == 1
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert {c.topic for c in summary.channels.values()} == {"/lmid/r1/events", "/lmid/r1/estimate/mu"}
    assert (
        schemas["lmid.event"]["properties"]["seq"] == {"type": "integer"} and "seq" in schemas["lmid.event"]["required"]
    )
    assert all(c.message_encoding == "json" for c in summary.channels.values())


def test_seq_tracker():
    tracker = SeqTracker()
    assert [tracker.take(s) for s in (5, 6, 9, 7, 7, 8, 6)] == [True, True, True, True, False, True, False]
    assert tracker.holes == [] and tracker.next_seq == 10
    tracker.take(15)
    tracker.settle(12, 13)  # the log declared 12..13 lost
    assert tracker.holes == [[10, 11], [14, 14]] and tracker.missing == 3
    tracker.settle(18, 20)  # beyond what was seen: 16..17 become a hole
    assert tracker.holes == [[10, 11], [14, 14], [16, 17]] and tracker.next_seq == 21


def test_log_view_serves_what_was_replayed_and_declares_what_the_recording_lacks():
    events = [{"robot": "r1", "seq": s, "policy": 1 if s > 6 else 0} for s in (3, 4, 5, 6, 7, 8, 12)]
    view = LogView("r1", events, [{"robot": "r1", "first": 9, "last": 10, "reason": "corrupt", "t": 0.0}])
    view.policies[1] = {"robot": "r1", "version": 1, "t": 0.0, "disabled": [["q2", "i"]]}
    view.upto = 8
    kinds = [(k, f.get("seq", f.get("first")), f.get("reason")) for k, f in view.read_after(0, 100)]
    assert kinds == [("policy", None, None), ("gap", 1, "not_recorded")] + [("event", s, None) for s in range(3, 9)]
    view.upto = 13
    tail = [(k, f.get("seq", f.get("first")), f.get("reason")) for k, f in view.read_after(8, 100)]
    assert tail == [
        ("policy", None, None),  # event 12 was under policy 1
        ("gap", 9, "corrupt"),
        ("gap", 11, "not_recorded"),
        ("event", 12, None),
        ("gap", 13, "not_recorded"),
    ]
    assert [f["seq"] for k, f in view.read_after(2, 3) if k == "event"] == [3, 4, 5]
