"""One estimator shard holding many robots, on the in-memory bus: what it publishes in batches is what
it would publish robot by robot, and a flood of robots announcing themselves at once is admitted in
a bounded number of ticks, the impostors among them not."""

import numpy as np

from agents.processes.estimator import VERIFY_IN_FLIGHT, EstimatorAgent, EstimatorConfig
from protocol import keys, messages
from protocol.keys import Robot
from protocol.plant_io import plant_to_mapping
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


def pump(agent, now):
    while (sample := agent.bus.poll(0)) is not None:
        agent.handle(sample, now)
    return agent.tick(now)


def latest(network, robot, kind):
    samples = network.on(f"lmid/{robot}/estimate/{kind}")
    return messages.decode(kind, samples[-1].payload) if samples else None


def test_batched_estimates_are_what_each_robot_alone_would_publish(pioneer, tmp_path, rng):
    """30 robots, a third under a policy, a third under one from halfway, fed a few events per tick
    (1 to 10, counted element by element or with numpy): every μ published is the
    per-robot `message_stream`'s μ for the same counts, and on exit every robot's last Π̃ is the one of
    its last μ's counts, value for value."""
    network = FakeNetwork()
    estimator = EstimatorAgent(EstimatorConfig(None, tmp_path, publish_interval_s=0.0), network.bus(), pioneer)
    sender = network.bus()
    robots = [f"r{k}" for k in range(30)]
    disabled = [("q2", "i")]
    mask = np.zeros(pioneer.delta.shape, dtype=bool)
    mask[pioneer.state_index["q2"], pioneer.event_index["i"]] = True
    streams = {}
    for k, robot in enumerate(robots):
        estimator.admitted.add(robot)
        estimator.core.track(robot)
        if k % 3 == 0:
            estimator.core.note_policy(robot, 1, disabled)
            streams[robot] = events_from(pioneer, robot, rng, 200, enabled=~mask, policy=1)
        elif k % 3 == 1:  # uncensored at first, then under a policy that comes later
            first = events_from(pioneer, robot, rng, 100)
            streams[robot] = first + events_from(pioneer, robot, rng, 100, enabled=~mask, policy=2, start_seq=101)
        else:
            streams[robot] = events_from(pioneer, robot, rng, 200)
    now, sent = 1000.0, dict.fromkeys(robots, 0)
    for step in range(40):
        for k, robot in enumerate(robots):
            if k % 3 == 1 and sent[robot] == 100 and 2 not in estimator.core.policies.get(robot, {}):
                estimator.core.note_policy(robot, 2, disabled)  # known a tick before its first event
                continue
            end = 100 if k % 3 == 1 and sent[robot] < 100 else 200  # the events under policy 2 come after it
            chunk = streams[robot][sent[robot] : min(end, sent[robot] + 1 + (k + step) % 10)]
            if chunk:
                sender.publish(keys.events(robot), messages.encode_many("event", chunk))
                sent[robot] += len(chunk)
        mus = len(network.on("lmid/")), pump(estimator, now)
        for robot in robots:  # every μ of this tick, against the robot alone, with the counts of now
            mu = latest(network, robot, "mu")
            if mu is not None and mu["t"] == now:
                assert mu == {
                    "v": messages.SCHEMA_VERSION,
                    **estimator.core.messages(Robot(robot), mu["seq"], now)["mu"],
                }
        now += 0.01
    assert mus[0] > 0 and all(n > 120 for n in sent.values())
    assert all(estimator.core.robots[r].by_version.get(2, np.zeros(1)).sum() > 0 for r in robots[1::3])
    estimator.close(now)
    for robot in robots:
        mu, pi = latest(network, robot, "mu"), latest(network, robot, "pi_tilde")
        assert pi["n_events"] == mu["n_events"] == int(estimator.core.robots[robot].counts.sum())
        assert pi == {
            "v": messages.SCHEMA_VERSION,
            **estimator.core.messages(Robot(robot), pi["seq"], pi["t"])["pi_tilde"],
        }


def test_a_thousand_robots_announcing_at_once_are_admitted_in_a_few_ticks(pioneer, tmp_path):
    """1000 robots with a live generator and our plant, 20 with no generator alive, 10 with another
    plant, all sending their head in the same instant: one liveliness get answers for a window of them, the
    plant is read once, and within 3 ticks every real robot is admitted, the 10 flagged, the 20 not."""
    network = FakeNetwork()
    generator = network.bus()
    estimator = EstimatorAgent(EstimatorConfig(None, tmp_path), network.bus(), pioneer)
    real = [f"b{k}" for k in range(1000)]
    dead = [f"d{k}" for k in range(20)]
    other = [f"o{k}" for k in range(10)]
    changed = plant_to_mapping(pioneer)
    changed["name"] = "another-plant"
    for robot in real + other:
        generator.token(keys.alive(robot, "eventgen"))
        plant = changed if robot in other else plant_to_mapping(pioneer)
        generator.publish(keys.plant(robot), messages.encode("plant", {"robot": robot, "plant": plant}), latest=True)
    wildcard_gets = []
    estimator.bus.alive_keys_request = _counting(estimator.bus.alive_keys_request, wildcard_gets)
    for robot in real + dead + other:
        head = {"robot": robot, "seq": 1, "t": 0.0, "state": pioneer.state_names[pioneer.initial]}
        generator.publish(keys.event_head(robot), messages.encode("head", head))
    now = 1000.0
    for _ in range(3):
        pump(estimator, now)
        now += 0.01
    assert set(real) | set(other) <= estimator.admitted and not set(dead) & estimator.admitted
    assert all(estimator.core.robots[r].mismatch for r in other)
    assert not any(r in estimator.core.robots and estimator.core.robots[r].mismatch for r in real)
    assert len(wildcard_gets) == -(-1030 // VERIFY_IN_FLIGHT) and len(estimator.plants.known) == 2  # one per window
    assert estimator.diagnostics.counter.total("unverified_robot") >= len(dead)


def _counting(method, calls):
    def call(*args, **kwargs):
        calls.append(args[0])
        return method(*args, **kwargs)

    return call
