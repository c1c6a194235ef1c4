"""Which estimates the supervisor takes: seqs are the estimator's clock, and no other host's clock
is compared with this one's (`supervisor.freshness`)."""

import numpy as np

from agents.common.bus import Sample
from agents.processes.supervisor import SupervisorAgent, SupervisorConfig
from estimator.service import EstimatorCore
from protocol import keys, messages
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from robot_sim import MarkovRobot
from supervisor.freshness import STALE_S, Freshness
from tests.support.fakebus import FakeNetwork


def test_a_seq_above_the_newest_is_news_and_a_source_that_moved_back_is_followed_after_stale_s():
    fresh = Freshness(stale_s=5.0)
    assert fresh.is_news("r1", 1000, now=0.0) and not fresh.is_news("r1", 1000, now=0.1)  # the same seq again
    assert fresh.is_news("r1", 1500, now=0.5)
    for k in range(1, 10):  # lower seqs for 4.5 s: history, older copies
        assert not fresh.is_news("r1", 100 + k, now=0.5 + 0.5 * k)
    assert fresh.is_news("r1", 1600, now=5.2)  # a newer one ends the run
    taken = [t for k in range(30) if fresh.is_news("r1", 200 + k, now=(t := 6.0 + 0.5 * k))]
    assert taken[0] == 11.0 and len(taken) == 20  # once the run has lasted 5 s, followed from its newest on
    assert not fresh.is_news("r1", 205, now=21.0)


def test_a_clock_that_steps_back_during_a_run_restarts_its_wait():
    fresh = Freshness(stale_s=5.0)
    assert fresh.is_news("r1", 9000, now=100.0)
    assert not fresh.is_news("r1", 10, now=101.0)
    assert not fresh.is_news("r1", 11, now=50.0)  # stepped back 51 s: the run begins again here
    assert not fresh.is_news("r1", 12, now=54.0) and fresh.is_news("r1", 13, now=55.0)


def _estimate(plant, pi_tilde, seq, t, seed, segment=None):
    """Π̃ of 200 000 events (the seeds here raise no drift alarm); `segment`: every row's segment
    number, as after an alarm on each (the rule decides again on renewed evidence)."""
    states, events = MarkovRobot(plant, pi_tilde, np.random.default_rng(seed)).run(200_000)
    core = EstimatorCore(plant)
    core.ingest("r1", EventColumns(np.arange(1, states.size + 1), states, events, np.zeros(states.size, np.int64)))
    fields = core.messages(Robot("r1"), seq, t)["pi_tilde"]
    if segment is not None:
        fields["segments"] = [segment] * plant.n_states
    return Sample(keys.estimate("r1", "pi_tilde"), messages.encode("pi_tilde", fields))


def test_an_estimator_whose_clock_is_ten_minutes_off_is_followed_both_ways(pioneer):
    """The supervisor's clock at 1000 s; the estimator's ten minutes ahead, then (restarted, its clock
    set right) ten minutes behind that: its estimates are taken both times. Before, every estimate of a
    clock more than 60 s ahead was refused as 'ahead of this clock', and the supervisor never decided."""
    network = FakeNetwork()
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0), network.bus(), pioneer)
    drifted = pioneer.nominal_pi_tilde().copy()
    q16 = pioneer.state_index["q16"]
    drifted[q16, pioneer.event_index["X"]], drifted[q16, pioneer.event_index["s"]] = 0.70, 0.25
    now = 1000.0
    ahead = _estimate(pioneer, drifted, seq=int((now + 600) * 1000), t=now + 600, seed=3)
    agent.handle(ahead, now)
    agent.tick(now)
    policies = [messages.decode("policy", s.payload) for s in network.on(keys.policy("r1"))]
    assert policies and policies[-1]["disabled"], "an estimate 10 minutes ahead was not taken"
    first = policies[-1]["version"]
    later = 0.0
    while later <= STALE_S + 1.0:  # restarted, its clock right: seqs 10 minutes below the newest taken
        seq = int((now + later) * 1000)
        behind = _estimate(pioneer, pioneer.nominal_pi_tilde(), seq=seq, t=now + later, seed=5, segment=2)
        agent.handle(behind, now + later)
        agent.tick(now + later)
        later += 2.0
    policies = [messages.decode("policy", s.payload) for s in network.on(keys.policy("r1"))]
    assert policies[-1]["version"] > first and not policies[-1]["disabled"]  # followed: the nominal optimum
