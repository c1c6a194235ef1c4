"""Attack on claim 4: TickPace in EstimatorAgent.tick."""

import itertools

import numpy as np

from agents.processes.estimator import EstimatorAgent, EstimatorConfig
from protocol import keys, messages
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork

INTERVAL = 0.05


def _setup(pioneer, tmp_path, robots):
    network = FakeNetwork()
    agent = EstimatorAgent(EstimatorConfig(None, tmp_path, publish_interval_s=INTERVAL), network.bus(), pioneer)
    works = []
    real = agent._work
    agent._work = lambda now: (works.append(now), real(now))[1]
    for robot in robots:
        agent.admitted.add(robot)
        agent.core.track(robot)
    agent.wanted.clear()
    return network, agent, works


def _pump(agent, now):
    while (sample := agent.bus.poll(0)) is not None:
        agent.handle(sample, now)
    return agent.tick(now)


def _batches(network, agent):
    from protocol import inbound

    return [inbound.read(agent.batch_key, s.payload) for s in network.on("lmid/shard/")]


def test_pace(pioneer, tmp_path):
    rng = np.random.default_rng(1)
    robots = ["r1", "r2"]
    network, agent, works = _setup(pioneer, tmp_path, robots)
    sender = network.bus()
    streams = {r: events_from(pioneer, r, rng, 400) for r in robots}
    sent = dict.fromkeys(robots, 0)
    now = 1000.0
    _pump(agent, now)
    # events every 7 ms for r1, a head wake-up every 1 ms: work at once on events, else at the pace
    event_ticks, head_ticks = [], []
    for step in range(1, 1200):
        now = 1000.0 + step * 0.001
        events = step % 70 == 0
        if events:
            r = robots[(step // 70) % 2]
            sender.publish(keys.events(r), messages.encode_many("event", streams[r][sent[r] : sent[r] + 2]))
            sent[r] += 2
        else:
            head = {"robot": "r1", "seq": sent["r1"], "t": now, "state": "q0"}
            sender.publish(keys.event_head("r1"), messages.encode("head", head))
        before, held = len(works), agent.pace.wake <= now  # held-back news due: work is owed now
        _pump(agent, now)
        (event_ticks if events else head_ticks).append((now, len(works) > before and not held))
    assert all(worked for _, worked in event_ticks), "an event tick did not work at once"
    idle = [t for t, worked in head_ticks if worked]  # works a head alone set off
    assert len(idle) > 10
    np.array(works[1:])
    assert len(agent.incoming) == 0
    gaps_between_idle = [b - a for a, b in itertools.pairwise(works) if b in idle]
    assert min(gaps_between_idle) >= INTERVAL - 1e-9, min(gaps_between_idle)
    # everything counted goes out: follow the waits the agent returns until quiet, then check
    for _ in range(200):
        wait = _pump(agent, now)
        now += max(wait, 1e-4)
    last = {}
    for b in _batches(network, agent):
        for k, r in enumerate(b.robots):
            last[r] = int(b.n_events[k])
    assert last == sent, (last, sent)
    for r in robots:
        pi = network.on(f"lmid/{r}/estimate/pi_tilde")
        assert pi and messages.decode("pi_tilde", pi[-1].payload)["n_events"] == sent[r]
    assert (tmp_path / f"estimator-{pioneer.name}.ckpt").exists()


def test_close_publishes_events_that_came_after_a_skipped_tick(pioneer, tmp_path):
    rng = np.random.default_rng(2)
    network, agent, _works = _setup(pioneer, tmp_path, ["r1"])
    sender = network.bus()
    stream = events_from(pioneer, "r1", rng, 50)
    now = 1000.0
    sender.publish(keys.events("r1"), messages.encode_many("event", stream[:10]))
    _pump(agent, now)
    sender.publish(keys.events("r1"), messages.encode_many("event", stream[10:20]))
    _pump(agent, now + 0.001)  # events: counted; μ not yet due (publish interval)
    head = {"robot": "r1", "seq": 30, "t": now, "state": "q0"}
    sender.publish(keys.event_head("r1"), messages.encode("head", head))
    sender.publish(keys.events("r1"), messages.encode_many("event", stream[20:30]))
    while (sample := agent.bus.poll(0)) is not None:
        agent.handle(sample, now + 0.002)  # handled, not ticked
    agent.close(now + 0.003)
    mu = messages.decode("mu", network.on("lmid/r1/estimate/mu")[-1].payload)
    pi = messages.decode("pi_tilde", network.on("lmid/r1/estimate/pi_tilde")[-1].payload)
    assert mu["n_events"] == pi["n_events"] == 30


def test_wall_clock_step_back(pioneer, tmp_path):
    """Not a TickPace bug as such: run_loop's clock is time.time(); after a step back, no tick without
    events does its work until the clock passes the old time again."""
    _network, agent, _works = _setup(pioneer, tmp_path, ["r1"])
    _pump(agent, 1000.0)
    wait = _pump(agent, 900.0)
    print("wait after stepping the clock back 100 s:", wait)
