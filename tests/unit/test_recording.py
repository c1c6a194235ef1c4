"""Recordings without processes: the recorder over the in-memory bus (holes fetched from the log,
estimates kept once an interval and always the last, plants attached, refusals counted), the file
read back (JSON Schemas per kind, topics), the seq tracker, and the log a replay serves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from agents.interop.record import RecordConfig, Recorder
from protocol import keys, messages
from protocol.errors import InputError
from protocol.plant_io import plant_to_mapping
from protocol.recording import MCAP_MAGIC, LogView, Recording, RecordingWriter, SeqTracker
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


def test_recorder_fills_holes_from_the_log_thins_estimates_and_attaches_plants(tmp_path, pioneer):
    network = FakeNetwork()
    robot_side, recorder_bus = network.bus(), network.bus()
    events = [
        {"v": 2, **e, "t": 1.8e9 + e["seq"] / 100} for e in events_from(pioneer, "r1", np.random.default_rng(3), 30)
    ]
    body = [{k: v for k, v in e.items() if k != "v"} for e in events]
    robot_side.serve(keys.event_log("r1"), lambda key, p: [(key, messages.encode_array("event", [
        e for e in body if int(p["after"]) < e["seq"] <= int(p["after"]) + int(p["limit"])]))])  # fmt: skip
    plant = messages.encode("plant", {"robot": "r1", "plant": plant_to_mapping(pioneer)})
    robot_side.serve(keys.plant("r1"), lambda key, _: [(key, plant)])
    path = tmp_path / "run.mcap"
    writer = RecordingWriter(path, "test")
    clock = iter(range(10**6))
    recorder = Recorder(
        RecordConfig(path, None, estimate_interval_s=1.0, overwrite=True),
        recorder_bus,
        writer,
        lambda: next(clock),
        say=lambda _: None,
    )
    deliver = lambda now: [recorder.handle(s, now) for s in recorder_bus.drain(1000)]  # noqa: E731
    robot_side.publish(keys.events("r1"), messages.encode_many("event", body[:10]))
    batch = messages.encode_batches("event_batch", "g1", 0.0, {"r1": messages.encode_array("event", body[20:])})
    robot_side.publish(keys.generator_events("g1"), batch[0])  # from a generator's batch; seqs 11..20 missed live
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
    recorded = list(recording.entries(["r1"], ["event"]))
    # in the order they happened (their own t), the history fetched from the log after 21..30 included
    assert [e.fields["seq"] for e in recorded] == list(range(1, 31))
    assert all(e.log_time_ns == int(e.fields["t"] * 1e9) for e in recorded)
    received = {e.fields["seq"]: e.received_ns for e in recorded}  # and when the recorder got each one
    assert min(received[s] for s in range(11, 21)) > max(received[s] for s in range(21, 31))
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
    history = SeqTracker()  # from seq 1: what came before the first seq heard is a hole
    assert history.take(5) and history.holes == [[1, 4]]
    history.expect_upto(8)  # a head said 8: 6..8 are a hole too
    assert history.holes == [[1, 4], [6, 8]] and history.next_seq == 9
    tracker = SeqTracker(0)  # from the first seq heard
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


def test_a_recorder_started_late_pages_through_the_whole_history_ten_pages_deep(tmp_path, pioneer, monkeypatch):
    import agents.interop.record

    monkeypatch.setattr(agents.interop.record, "MAX_REPLAY_LIMIT", 3)  # 30 events of history: ten pages
    network = FakeNetwork()
    robot_side, recorder_bus = network.bus(), network.bus()
    body = [{k: v for k, v in e.items() if k != "v"} for e in events_from(pioneer, "r1", np.random.default_rng(4), 40)]
    asked = []

    def log(key, p):
        asked.append(int(p["limit"]))
        chosen = [e for e in body if int(p["after"]) < e["seq"] <= int(p["after"]) + int(p["limit"])]
        return [(key, messages.encode_array("event", chosen))]

    robot_side.serve(keys.event_log("r1"), log)
    path = tmp_path / "late.mcap"
    config = RecordConfig(path, None)
    recorder = Recorder(config, recorder_bus, RecordingWriter(path, "test"), lambda: 0, say=lambda _: None)
    robot_side.publish(keys.events("r1"), messages.encode_many("event", body[30:]))  # heard from seq 31 on
    for _ in range(20):
        for sample in recorder_bus.drain(1000):
            recorder.handle(sample, 0.0)
    recorder.close(1.0)
    seqs = [e.fields["seq"] for e in Recording.open(path).entries(["r1"], ["event"])]
    assert sorted(seqs) == list(range(1, 41)) and len(seqs) == 40
    assert max(asked) <= 3 and len(asked) >= 10


def test_record_never_replaces_a_file_unless_told(tmp_path):
    from protocol.errors import InputError

    path = tmp_path / "keep.mcap"
    path.write_bytes(b"a recording worth keeping")
    with pytest.raises(InputError, match="--overwrite"):
        RecordConfig(path, None)
    assert path.read_bytes() == b"a recording worth keeping"
    RecordConfig(path, None, overwrite=True)


def test_every_truncation_of_a_recording_is_a_named_error(tmp_path, pioneer):
    """A recorder killed mid-file, or a copy cut short: `InputError` (one line at the CLI), never
    another exception, at every length of a real recording."""
    from protocol.errors import InputError

    path = tmp_path / "whole.mcap"
    writer = RecordingWriter(path, "test")
    writer.attach_plant("r1", pioneer, 0)
    for e in events_from(pioneer, "r1", np.random.default_rng(5), 50):
        writer.log_item("r1", {"v": 2, **e}, e["seq"])
    writer.close()
    whole = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    named = 0
    for length in range(0, len(whole), max(1, len(whole) // 300)):
        cut.write_bytes(whole[:length])
        try:
            recording = Recording.open(cut)
            list(recording.entries())
        except InputError:
            named += 1
    assert named >= 290  # every cut short of the whole file lacks its summary or breaks a record


def test_a_replay_refuses_a_live_robot_and_publishes_nothing(tmp_path, pioneer):
    from agents.interop.replay import refuse_live, renamed
    from protocol.recording import Entry

    network = FakeNetwork()
    live, bus = network.bus(), network.bus()
    live.token(keys.alive("r1", "eventgen"))
    entries = [Entry("lmid/r1/events", "event", 1, {"robot": "r1", "seq": 1}), Entry("lmid/r2/raw", "raw", 2, {})]
    with pytest.raises(InputError, match=r"^r1 is live on this network .* --as PREFIX"):
        refuse_live(bus, entries)
    assert network.published == []
    live.token(keys.alive("r2", "robot"))  # a robot process counts as live too
    with pytest.raises(InputError, match=r"^r1, r2 are live"):
        refuse_live(bus, entries)
    copies, plants = renamed("copy-", [*entries, Entry("lmid/fleet/estimate/p/mu", "mu", 3, {})], {"r2": pioneer})
    assert [e.key for e in copies] == ["lmid/copy-r1/events", "lmid/copy-r2/raw"]  # fleet estimates left out
    assert copies[0].fields["robot"] == "copy-r1" and plants == {"copy-r2": pioneer}
    refuse_live(bus, copies)  # nothing live answers to the new ids
    with pytest.raises(InputError, match="--as"):
        renamed("x" * 64, entries, {})


def test_a_recording_cut_by_a_kill_is_recovered_up_to_its_last_whole_chunk(tmp_path, pioneer):
    """A recorder killed mid-run leaves its whole chunks on disk: `--recover` keeps every message in
    them, in order, with the plant; at every length the file was cut to, it keeps a prefix or says why."""
    from agents.interop.record import recover

    path = tmp_path / "killed.mcap"
    writer = RecordingWriter(path, "test", chunk_bytes=32 * 1024)
    writer.attach_plant("r1", pioneer, 1)
    events = events_from(pioneer, "r1", np.random.default_rng(9), 3000)  # about 15 chunks of 32 kB
    for e in events:
        writer.log_item("r1", {"v": 2, **e}, e["seq"])
    writer._file.flush()  # what a SIGKILL leaves: the chunks written so far, no summary
    killed = path.read_bytes()
    with pytest.raises(InputError):
        Recording.open(path)
    line = recover(path)
    kept = [e.fields for e in Recording.open(path).entries(["r1"], ["event"])]
    assert 2500 <= len(kept) < 3000 and f"recovered {len(kept)} messages" in line
    assert [{k: v for k, v in e.items() if k != "v"} for e in kept] == events[: len(kept)]
    assert Recording.open(path).plants["r1"].name == pioneer.name
    assert (tmp_path / "killed.mcap.cut").read_bytes() == killed
    whole = path.read_bytes()
    with pytest.raises(InputError, match="is a whole recording"):
        recover(path)  # the recovered file reads: nothing to do, nothing changed
    assert path.read_bytes() == whole
    again = tmp_path / "again.mcap"
    again.write_bytes(killed)
    (tmp_path / "again.mcap.cut").write_bytes(b"an earlier cut file")
    with pytest.raises(InputError, match="exists"):
        recover(again)  # never overwrites an earlier cut file
    assert (tmp_path / "again.mcap.cut").read_bytes() == b"an earlier cut file"
    assert killed.startswith(MCAP_MAGIC)
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello\n")
    with pytest.raises(InputError, match="not an MCAP recording"):
        recover(not_mcap)  # said, not "recovered 0 messages"; the file is left as it was
    assert not_mcap.read_text() == "hello\n" and not (tmp_path / "notes.mcap.cut").exists()
    for length in range(0, len(killed), len(killed) // 40):
        cut = tmp_path / f"cut{length}.mcap"
        cut.write_bytes(killed[:length])
        try:
            recover(cut)
        except InputError:
            continue
        prefix = [e.fields["seq"] for e in Recording.open(cut).entries(["r1"], ["event"])]
        assert prefix == list(range(1, len(prefix) + 1))


def test_replay_with_robots_naming_none_is_a_mistake(tmp_path):
    from agents.interop.replay import ReplayConfig

    with pytest.raises(InputError, match="--robots names no robot"):
        ReplayConfig(tmp_path / "x.mcap", robots=())
