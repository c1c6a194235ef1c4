"""The Python client over the in-memory bus: typed values, latest by seq, iterators that demultiplex,
refusals counted; and `lmid watch --json`'s lines."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.interop.client import Client, NoAnswer
from agents.tools.watch import WatchModel, print_json
from protocol import inbound, keys, messages
from protocol.plant_io import plant_to_mapping
from tests.support.fakebus import FakeNetwork


def mu_message(plant, seq: int, n_events: int) -> bytes:
    mu = np.full(plant.n_states, seq / 10)
    fields = {"robot": "r1", "plant": plant.name, "seq": seq, "t": 1.0, "states": list(plant.state_names),
              "mu": mu.tolist(), "mu_supervised": mu.tolist(), "policy": 0, "n_events": n_events}  # fmt: skip
    return messages.encode("mu", fields)


@pytest.fixture
def network():
    return FakeNetwork()


def test_plant_and_latest(network, pioneer):
    robot_side, user = network.bus(), network.bus()
    answer = messages.encode("plant", {"robot": "r1", "plant": plant_to_mapping(pioneer)})
    robot_side.serve(keys.plant("r1"), lambda key, _: [(key, answer)])
    robot_side.publish(keys.estimate("r1", "mu"), mu_message(pioneer, 3, 30), latest=True)
    policy = {"robot": "r1", "version": 2, "t": 1.0, "disabled": [["q2", "i"]], "based_on": 3}
    robot_side.publish(keys.policy("r1"), messages.encode("policy", policy), latest=True)
    client = Client.on(user)
    assert plant_to_mapping(client.plant("r1")) == plant_to_mapping(pioneer)
    latest = client.latest("r1")
    assert isinstance(latest.mu, inbound.MuEstimate) and latest.mu.n_events == 30 and latest.mu.mu[0] == 0.3
    assert latest.policy.disabled == (("q2", "i"),) and latest.pi_tilde is None and latest.active is None
    with pytest.raises(NoAnswer, match="no plant for 'r2'"):
        client.plant("r2")


def test_estimates_and_events_iterate_in_order_and_refusals_are_counted(network, pioneer):
    publisher, user = network.bus(), network.bus()
    client = Client.on(user)
    assert next(client.estimates("r1", timeout_s=0.2), None) is None  # nothing: it ends after its timeout
    stream = client.estimates("r1", timeout_s=0.3)  # subscribed from here on
    events = client.events("r1", timeout_s=0.3)
    publisher.publish(keys.events("r1"), b"\xc1")  # not msgpack: refused, never yielded
    publisher.publish(keys.estimate("r1", "mu"), mu_message(pioneer, 4, 40))
    event = {"robot": "r1", "seq": 1, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}
    publisher.publish(keys.events("r1"), messages.encode_many("event", [event, {**event, "seq": 2}]))
    publisher.publish(keys.estimate("r1", "mu"), mu_message(pioneer, 5, 50))
    assert [e.n_events for e in stream] == [40, 50]  # the events waited for their own iterator
    assert [e["seq"] for e in events] == [1, 2]
    assert client.refused == 1


def test_events_of_a_robot_whose_generator_batches_come_from_its_entry(network):
    publisher, user = network.bus(), network.bus()
    client = Client.on(user)
    events = client.events("r1", timeout_s=0.3)  # subscribed from here on
    event = {"robot": "r1", "seq": 1, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}
    entries = {"r1": messages.encode_array("event", [event, {**event, "seq": 2}]),
               "r2": messages.encode_array("event", [{**event, "robot": "r2"}]), "r3": b"\xc1"}  # fmt: skip
    for payload in messages.encode_batches("event_batch", "g1", 0.0, entries):
        publisher.publish(keys.generator_events("g1"), payload)
    publisher.publish(
        keys.generator_events("g1"), messages.encode_batches("event_batch", "g1", 0.0, {"r1": b"\xc1"})[0]
    )
    publisher.publish(keys.events("r1"), messages.encode_many("event", [{**event, "seq": 3}]))
    assert [e["seq"] for e in events] == [1, 2, 3]  # r2's entry is not r1's; r3's is not looked at
    assert client.refused == 1  # r1's bad entry


def test_watch_json_prints_one_object_per_message(capsys, pioneer):
    model = WatchModel()
    event = {"robot": "r1", "seq": 1, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}
    sample_events = (keys.events("r1"), messages.encode_many("event", [event, {**event, "seq": 2}]))
    for key, payload in (
        sample_events,
        (keys.estimate("r1", "mu"), mu_message(pioneer, 6, 60)),
        (keys.policy("r1"), b"x"),
    ):
        print_json(model, type("S", (), {"key": key, "payload": payload})())
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(line["kind"], line.get("seq")) for line in lines] == [("event", 1), ("event", 2), ("mu", 6)]
    assert lines[2]["key"] == "lmid/r1/estimate/mu" and lines[2]["n_events"] == 60 and lines[2]["v"] == 2
    assert model.refused == 1
