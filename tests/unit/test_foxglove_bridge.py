"""The Foxglove bridge through the in-memory bus: a robot's plant is asked for until it answers."""

from __future__ import annotations

from agents.interop.foxglove import PLANT_RETRY_S, FoxgloveBridge, FoxgloveConfig
from protocol import keys, messages
from protocol.plant_io import plant_to_mapping
from tests.support.fakebus import FakeNetwork


def test_a_plant_query_that_got_no_answer_is_asked_again_until_the_plant_is_there(pioneer):
    network = FakeNetwork()
    bus, robot = network.bus(), network.bus()
    bridge = FoxgloveBridge(FoxgloveConfig(robots=("r1",)), bus)
    policy = messages.encode("policy", {"robot": "r1", "version": 1, "t": 0.0, "disabled": [], "based_on": 0})
    asked: list[str] = []
    robot.serve(keys.plant("r1"), lambda key, _: asked.append(key) or [])  # a robot too busy to answer
    for k in range(40):  # 20 s of policies, one every 0.5 s
        now = k * 0.5
        robot.publish(keys.policy("r1"), policy)
        for sample in bus.drain(100):
            bridge.handle(sample, now)
    assert len(asked) == 20 / PLANT_RETRY_S and "/r1/plant" not in bridge.latest  # not at every message
    reply = messages.encode("plant", {"robot": "r1", "plant": plant_to_mapping(pioneer)})
    robot.handlers.clear()
    robot.serve(keys.plant("r1"), lambda key, _: [(key, reply)])
    for k in range(40, 80):
        robot.publish(keys.policy("r1"), policy)
        for sample in bus.drain(100):
            bridge.handle(sample, k * 0.5)
    assert bridge.latest["/r1/plant"]["name"] == pioneer.name
    asked_after = len(asked)
    for k in range(80, 120):
        robot.publish(keys.policy("r1"), policy)
        for sample in bus.drain(100):
            bridge.handle(sample, k * 0.5)
    assert len(asked) == asked_after  # answered once: never asked again


def test_a_robots_events_in_its_generators_batch_reach_its_events_channel(pioneer, rng):
    from tests.support.events import events_from

    network = FakeNetwork()
    bus, generator = network.bus(), network.bus()
    bridge = FoxgloveBridge(FoxgloveConfig(robots=("r1",)), bus)
    entries = {r: messages.encode_array("event", events_from(pioneer, r, rng, 3)) for r in ("r1", "r2")}
    generator.publish(
        keys.generator_events("g1"), messages.encode("event_batch", {"gen": "g1", "t": 0.0, "robots": entries})
    )
    for sample in bus.drain(100):
        bridge.handle(sample, 0.0)
    assert "/r1/events" in bridge.channels and "/r2/events" not in bridge.channels  # r2 is not this bridge's
    generator.publish(keys.generator_events("g1"), b"\xc1")
    for sample in bus.drain(100):
        bridge.handle(sample, 1.0)
    assert bridge.refused == 1
