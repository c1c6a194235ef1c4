"""One message per tick for many robots: the batch keys, schemas, their refusals, and whose robot is whose."""

import msgpack
import numpy as np
import pytest

from protocol import inbound, keys, messages
from protocol.errors import Rejected
from protocol.event_columns import EventDecoder
from protocol.owners import Owners
from tests.support.events import events_from

V = messages.SCHEMA_VERSION
KINDS = {"events": ("event_batch", keys.generator_events), "raw": ("raw_batch", keys.generator_raw),
         "raw/ack": ("ack_batch", keys.generator_acks)}  # fmt: skip


def test_batch_keys_name_the_generator_process_and_route_apart_from_robots():
    assert keys.generator_events("eventgen-3") == "lmid/eventgen/eventgen-3/events"
    assert keys.generator_raw("g1") == "lmid/eventgen/g1/raw"
    assert keys.generator_acks("g1") == "lmid/eventgen/g1/raw/ack"
    assert keys.generator_events(None) == "lmid/eventgen/*/events"
    for kind in KINDS:
        route = keys.route(f"lmid/eventgen/g1/{kind}")
        assert route.target == keys.Generator("g1") and route.kind == kind
        with pytest.raises(Rejected, match="bad_key"):
            route.robot  # noqa: B018 - a generator key has no robot
    with pytest.raises(Rejected, match="bad_key"):
        keys.route("lmid/eventgen/g1/events/head")
    assert not keys.matches("lmid/*/events", keys.generator_events("g1"))  # an old estimator never mistakes it
    with pytest.raises(keys.KeyExprError, match="invalid robot id"):
        keys.events(keys.GENERATORS)  # so no robot's keys can be a generator's


def test_a_generator_token_names_its_process_and_the_bare_one_does_not():
    assert keys.alive_generator("r1", "g1") == "lmid/r1/alive/eventgen/g1"
    assert keys.generator_of_token("lmid/r1/alive/eventgen/g1") == ("r1", "g1")
    assert keys.generator_of_token(keys.alive("r1", "eventgen")) == ("r1", None)
    assert keys.matches(keys.generator_tokens("r1"), "lmid/r1/alive/eventgen")
    assert keys.matches(keys.generator_tokens(None), "lmid/r9/alive/eventgen/g2")
    with pytest.raises(keys.KeyExprError):
        keys.generator_of_token("lmid/r1/alive/robot")


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_batch_kind_round_trips_and_each_entry_reads_as_its_robot_key_would(kind):
    schema, key = KINDS[kind]
    one = {
        "events": messages.encode_array("event", [{"robot": "r1", "seq": 1, "t": 0.0, "state": "q0", "event": "s",
                                                   "next": "q1", "policy": 0}]),
        "raw": messages.encode_array("raw", [{"robot": "r1", "t": 0.0, "state": "q0", "event": "s", "next": "q1",
                                              "policy": 0, "epoch": 1, "rseq": 1, "floor": 1}]),
        "raw/ack": messages.encode("raw_ack", {"robot": "r1", "epoch": 1, "rseq": 1, "t": 0.0}),
    }[kind]  # fmt: skip
    (payload,) = messages.encode_batches(schema, "g1", 2.5, {"r1": one})
    batch = inbound.read(key("g1"), payload)
    assert batch == inbound.Batch("g1", kind, 2.5, (("r1", one),))
    entry = inbound.read_entry(kind, "r1", one)
    assert entry == inbound.read(f"lmid/r1/{kind}", one)
    with pytest.raises(Rejected, match="wrong_robot"):
        inbound.read_entry(kind, "r2", one)  # an entry names its robot: another's is refused


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1", "not_msgpack"),
        (msgpack.packb([1]), "not_a_map"),
        (msgpack.packb({"v": V + 1, "gen": "g1", "t": 0.0, "robots": {}}), "version"),
        (msgpack.packb({"v": V, "gen": "g1", "t": 0.0}), "missing_field"),
        (msgpack.packb({"v": V, "gen": "g1", "t": 0.0, "robots": [b""]}), "bad_field"),
        (msgpack.packb({"v": V, "gen": "g2", "t": 0.0, "robots": {}}), "wrong_generator"),
        (msgpack.packb({"v": V, "gen": "g1", "t": float("nan"), "robots": {}}), "nan"),
        (b"\x80" * (messages.MAX_PAYLOAD_BYTES + 1), "oversized"),
    ],
)
def test_a_batch_with_a_fault_of_its_own_is_refused_whole(payload, reason):
    with pytest.raises(Rejected, match=reason):
        inbound.read(keys.generator_events("g1"), payload)


def test_a_batch_of_more_robots_than_any_process_hosts_is_refused_whole():
    robots = {f"r{k}": b"\x90" for k in range(messages.MAX_BATCH_ROBOTS + 1)}
    payload = msgpack.packb({"v": V, "gen": "g1", "t": 0.0, "robots": robots}, use_bin_type=True)
    with pytest.raises(Rejected, match="oversized"):
        inbound.batch("g1", "events", payload)


def test_an_entry_that_is_no_robot_or_not_bytes_is_refused_alone():
    robots = {"r1": b"\x90", "fleet": b"\x90", "eventgen": b"\x90", 7: b"\x90", "r2": "text", "r3": b"\x90"}
    payload = msgpack.packb({"v": V, "gen": "g1", "t": 0.0, "robots": robots}, use_bin_type=True)
    batch = inbound.batch("g1", "events", payload)
    assert [r for r, _ in batch.entries] == ["r1", "r3"]
    assert {r: e.reason for r, e in batch.refused} == {"fleet": "bad_key", "eventgen": "bad_key", "7": "bad_key",
                                                       "r2": "bad_field"}  # fmt: skip


def test_a_backlog_past_the_budget_goes_in_several_batches_and_one_entry_is_never_split():
    big = b"\x90" + b"x" * (messages.BATCH_BUDGET_BYTES // 4)
    entries = {f"r{k}": big for k in range(7)} | {"huge": b"y" * (messages.BATCH_BUDGET_BYTES + 10)}
    payloads = messages.encode_batches("event_batch", "g1", 0.0, entries)
    assert len(payloads) == 4  # 3 + 3 + 1 entries under the budget, then the huge one alone
    assert all(len(p) <= messages.MAX_PAYLOAD_BYTES for p in payloads)
    back = [r for p in payloads for r, _ in inbound.batch("g1", "events", p).entries]
    assert back == list(entries)
    assert messages.encode_batches("event_batch", "g1", 0.0, {}) == []
    with pytest.raises(ValueError, match="not a batch kind"):
        messages.encode_batches("event", "g1", 0.0, entries)


def test_each_robots_event_array_is_what_the_column_parser_reads(pioneer):
    """A batch's entries go to the estimator's column parser as they are, C or Python alike, and a bad
    entry is refused alone."""
    rng = np.random.default_rng(4)
    good = {r: messages.encode_array("event", events_from(pioneer, r, rng, 30)) for r in ("r1", "r2")}
    bad = [{**e, "state": "q99"} for e in events_from(pioneer, "r3", rng, 3)]
    (payload,) = messages.encode_batches("event_batch", "g1", 0.0, good | {"r3": messages.encode_array("event", bad)})
    for parser in ("python", "compiled") if EventDecoder(pioneer).parser == "compiled" else ("python",):
        decoder = EventDecoder(pioneer, parser)
        read = {r: decoder.decode([p], r) for r, p in inbound.batch("g1", "events", payload).entries}
        assert [read[r].columns.size for r in ("r1", "r2", "r3")] == [30, 30, 0]
        assert [e.reason for e in read["r3"].rejected] == ["unknown_state"]
        np.testing.assert_array_equal(read["r1"].columns.seq, np.arange(1, 31))


def test_owners_count_only_the_robots_whose_token_names_the_batchs_generator():
    owners = Owners(recheck_s=1.0)
    tokens = ["lmid/r1/alive/eventgen", "lmid/r1/alive/eventgen/g1", "lmid/r2/alive/eventgen/g2",
              "lmid/r3/alive/eventgen", "lmid/r4/alive/eventgen/g1", "lmid/r4/alive/eventgen/g2",
              "lmid/x/other"]  # fmt: skip
    owners.learn(tokens, ["r1", "r2", "r3", "r4", "r5"])
    assert owners.of == {"r1": "g1", "r2": "g2", "r3": None, "r4": None}  # r4: two processes claim it
    entries = [(r, b"\x90") for r in ("r1", "r2", "r3", "r4", "r5")]
    out = owners.sort("g1", entries, now=10.0)
    assert [r for r, _ in out.counted] == ["r1"]
    assert {r: e.reason for r, e in out.refused} == dict.fromkeys(("r2", "r3", "r4"), "wrong_generator")
    assert out.unknown == ["r5"] and out.look_up == ["r2", "r3", "r4", "r5"]
    assert owners.sort("g1", entries, now=10.5).look_up == []  # asked about half a second ago
    assert owners.sort("g1", entries, now=11.0).look_up == ["r2", "r3", "r4", "r5"]
    owners.learn([], ["r1"])
    assert owners.of["r1"] == "g1"  # no token at all (a generator restarting): what was known stays
    owners.learn(["lmid/r2/alive/eventgen/g1"], ["r2"])
    assert [r for r, _ in owners.sort("g1", entries[:2], now=12.0).counted] == ["r1", "r2"]  # r2 moved to g1


def test_owners_remember_a_bounded_number_of_robots():
    owners = Owners(max_owners=50)
    made_up = [f"r{k}" for k in range(500)]
    owners.learn([keys.alive_generator(r, "g1") for r in made_up], made_up)
    owners.sort("g1", [(r, b"") for r in made_up], now=0.0)
    assert len(owners.of) == 50 and len(owners.asked_at) == 50
    assert "r499" in owners.of and "r0" not in owners.of
