"""A shard's outgoing side through the in-memory bus, on a clock passed in: one batch per tick whatever the
number of robots with news, every robot's rule input in the batches at least once a second at 1200
robots, per-robot μ at the shard's budget and complete on exit, and a supervisor that decides
from the batches and refuses an entry for a robot that is not the publishing shard's."""

import msgpack
import numpy as np
import pytest

from agents.common.bus import Sample
from agents.processes.estimator import EstimatorAgent, EstimatorConfig
from agents.processes.supervisor import SupervisorAgent, SupervisorConfig
from estimator.cadence import robot_mu_interval_s
from estimator.service import EstimatorCore
from protocol import batches, inbound, keys, messages
from tests.support.events import events_from, ingest
from tests.support.fakebus import FakeNetwork


def _shard(pioneer, tmp_path, robots, shard="a"):
    network = FakeNetwork()
    config = EstimatorConfig(None, tmp_path, publish_interval_s=0.0, shard=shard)
    estimator = EstimatorAgent(config, network.bus(), pioneer)
    for robot in robots:
        estimator.admitted.add(robot)
        estimator.core.track(robot)
    return network, estimator


def _batches(network, shard="a"):
    return [inbound.read(s.key, s.payload) for s in network.on(keys.shard_batch(shard))]


@pytest.mark.parametrize("n_robots", [1, 40, 400])
def test_one_batch_per_tick_carries_every_robot_with_news(pioneer, tmp_path, rng, n_robots):
    robots = [f"r{k}" for k in range(n_robots)]
    network, estimator = _shard(pioneer, tmp_path, robots)
    streams = {r: iter(events_from(pioneer, r, rng, 4)) for r in robots}
    for step in range(4):
        now = 1000.0 + 0.01 * step
        news = robots[step % 2 :: 2] if step else robots  # all, then every other robot
        before = len(network.on(keys.shard_batch("a")))
        for robot in news:
            payload = messages.encode_many("event", [next(streams[robot])])
            estimator.handle(Sample(keys.events(robot), payload), now)
        estimator.tick(now)
        out = _batches(network)[before:]
        assert len(out) == (1 if news else 0) and set(out[0].robots if out else ()) == set(news)


def test_every_robots_rule_input_rides_in_the_batches_at_least_once_a_second(pioneer, tmp_path):
    """1200 robots at 10 events/s each (past DECIDE_MOST, which holds back some at the first tick) for
    3 simulated seconds, ticks of 20 ms: the largest gap between two rule inputs of any robot stays
    under a second, and each robot's own μ goes out at the shard's budget, no more and no less often."""
    robots = [f"r{k}" for k in range(1200)]
    network, estimator = _shard(pioneer, tmp_path, robots)
    rng = np.random.default_rng(5)
    duration_s, dt = 3.0, 0.02
    payloads = {  # each robot an event every 5th tick: 10 ev/s
        r: [msgpack.packb({"v": messages.SCHEMA_VERSION, **e}) for e in events_from(pioneer, r, rng, 31)]
        for r in robots
    }
    heard: dict[str, list[float]] = {r: [] for r in robots}
    seen = 0
    for step in range(round(duration_s / dt) + 1):
        now = 1000.0 + dt * step
        for k, robot in enumerate(robots):
            if step % 5 == k % 5:
                estimator.handle(Sample(keys.events(robot), payloads[robot][step // 5]), now)
        estimator.tick(now)
        published = network.on(keys.shard_batch("a"))
        for sample in published[seen:]:
            for estimate in inbound.read(sample.key, sample.payload).decisions():
                heard[estimate.target.id].append(now)
        seen = len(published)
    gaps = [max(np.diff([1000.0, *times, 1000.0 + duration_s])) for times in heard.values()]
    assert max(gaps) < 1.0, f"a robot went {max(gaps):.2f} s without its rule input reaching the batches"
    every = robot_mu_interval_s(len(robots), 0.0)
    for robot in robots:
        times = [float(messages.decode("mu", s.payload)["t"]) for s in network.on(keys.estimate(robot, "mu"))]
        assert min(np.diff(times)) >= every / 2 - 1e-9 and max(np.diff([*times, 1000.0 + duration_s])) <= every + 0.1
        assert len(times) <= duration_s / every + 1  # once per interval on average (`Spacing`)


def test_on_exit_every_robots_own_mu_counts_all_its_events(pioneer, tmp_path, rng):
    robots = [f"r{k}" for k in range(60)]  # 0.12 s between a robot's own μ messages: the second waits
    network, estimator = _shard(pioneer, tmp_path, robots)
    for step, now in enumerate((1000.0, 1000.01)):
        for robot in robots:
            (event,) = events_from(pioneer, robot, rng, 1, start_seq=step + 1)
            estimator.handle(Sample(keys.events(robot), messages.encode_many("event", [event])), now)
        estimator.tick(now)
    estimator.close(1000.02)
    for robot in robots:
        last = network.on(keys.estimate(robot, "mu"))[-1]
        assert messages.decode("mu", last.payload)["n_events"] == 2


def _batch_payload(pioneer, rng, shard, robots, now=5.0):
    core = EstimatorCore(pioneer)
    for robot in robots:
        ingest(core, events_from(pioneer, robot, rng, 3000))
    seqs = [int(now * 1000)] * len(robots)
    (batch,) = core.estimate_batches(shard, robots, seqs, set(robots), now)
    return Sample(keys.shard_batch(shard), batches.encode(batch)), batch


def _policies(network, robot):
    return [messages.decode("policy", s.payload) for s in network.on(keys.policy(robot)) if s.key == keys.policy(robot)]


def test_the_supervisor_decides_every_robot_of_a_batch_from_its_evidence(pioneer, rng):
    network = FakeNetwork()
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0), network.bus(), pioneer)
    sample, batch = _batch_payload(pioneer, rng, "a", ["r1", "r2", "r3"])
    network.bus().publish(sample.key, sample.payload)
    while (got := agent.bus.poll(0)) is not None:
        agent.handle(got, 5.0)
    agent.tick(5.0)
    assert not network.on("lmid/r1/estimate")  # nothing but the batch said anything
    for k, robot in enumerate(batch.robots):
        (policy,) = _policies(network, robot)
        assert policy["rule"] == "anytime" and policy["based_on"] == int(batch.n_events[k])


def test_the_supervisor_refuses_an_entry_of_a_robot_not_the_shards(pioneer, rng):
    """With the fleet file's table, a robot only from its shard; without one, from the first shard to
    speak for it. Each refusal is counted as wrong_robot on the robot's diagnostics, and decides nothing."""
    network = FakeNetwork()
    table = SupervisorAgent(SupervisorConfig(None, min_events=0, shards=(("a", ("r1",)),)), network.bus(), pioneer)
    learning = SupervisorAgent(SupervisorConfig(None, min_events=0), network.bus(), pioneer)
    rogue, _ = _batch_payload(pioneer, rng, "b", ["r1"])
    own, _ = _batch_payload(pioneer, rng, "a", ["r1"], now=6.0)
    table.handle(rogue, 5.0)
    learning.handle(own, 5.0)
    learning.handle(rogue, 5.5)
    for agent in (table, learning):
        agent.tick(6.0)
        assert agent.diagnostics.counts["r1"] == {"wrong_robot": 1}
    assert table.pending == {} and not table.core.robots  # the table's supervisor decided nothing
    assert learning.freshness.robots["r1"].newest == 6000  # the learner kept shard a's entry only


def test_a_mixed_fleet_is_decided_from_batches_and_from_robots_own_estimates(pioneer, rng):
    """r1 comes in a shard's batch, r2 only on its own key from an estimator without evidence (the
    point-estimate rule, as before); r1's own Π̃ of the same seq after its batch entry is nothing new."""
    network = FakeNetwork()
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0), network.bus(), pioneer)
    sample, _ = _batch_payload(pioneer, rng, "a", ["r1"])
    core = EstimatorCore(pioneer)
    ingest(core, events_from(pioneer, "r2", rng, 3000))
    ingest(core, events_from(pioneer, "r1", rng, 3000))
    old = {
        k: v
        for k, v in core.messages(keys.Robot("r2"), 5000, 5.0)["pi_tilde"].items()
        if k not in ("evidence", "segments")
    }
    same_seq = core.messages(keys.Robot("r1"), 5000, 5.0)["pi_tilde"]
    agent.handle(sample, 5.0)
    agent.handle(Sample(keys.estimate("r2", "pi_tilde"), messages.encode("pi_tilde", old)), 5.0)
    agent.handle(Sample(keys.estimate("r1", "pi_tilde"), messages.encode("pi_tilde", same_seq)), 5.0)
    assert agent.pending["r1"].groups == ()  # still the batch's entry, which carries no groups
    agent.tick(5.0)
    assert [p["rule"] for p in _policies(network, "r1")] == ["anytime"]
    assert [p["rule"] for p in _policies(network, "r2")] == ["point_estimate"]
