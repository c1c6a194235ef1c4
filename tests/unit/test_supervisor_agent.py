"""The supervisor agent's new options reach its core: `--confidence` (whole run), `--explore`."""

import itertools

import numpy as np
import pytest

from agents.common.bus import Sample
from agents.processes.supervisor import SupervisorAgent, SupervisorConfig, build_parser
from estimator.service import EstimatorCore
from protocol import messages
from protocol.errors import InputError
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from robot_sim import MarkovRobot
from supervisor.explore import ExploreConfig
from tests.support.fakebus import FakeNetwork


def test_the_flags_default_to_a_whole_run_confidence_and_no_exploration():
    args = build_parser().parse_args([])
    assert args.confidence == 0.99 and not args.explore and args.explore_budget == ExploreConfig().budget
    with pytest.raises(InputError, match="budget must lie"):
        ExploreConfig(budget=1.5)


def test_the_agent_publishes_the_rule_it_used_and_what_it_explores(pioneer):
    network = FakeNetwork()
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0, explore=ExploreConfig()), network.bus(), pioneer)
    assert agent.core.explore == ExploreConfig()
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(4)).run(2000)
    estimator = EstimatorCore(pioneer)
    estimator.ingest("r1", EventColumns(np.arange(1, 2001), states, events, np.zeros(2000, dtype=np.int64)))
    estimate = estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"]
    agent.handle(Sample("lmid/r1/estimate/pi_tilde", messages.encode("pi_tilde", estimate)), 0.0)
    agent.tick(0.0)
    published = [s for s in network.published if s.key == "lmid/r1/policy"]
    policy = messages.decode("policy", published[-1].payload)
    assert policy["rule"] == "anytime" and policy["confidence"] == 0.99 and policy["exploring"] == []


def test_a_policy_is_published_again_until_the_robot_acknowledges_it(pioneer):
    """A put that falls in a network partition is lost for good: over a whole minute of ticks, the
    latest policy goes out again every RESEND_S while the robot's `policy/active` is behind it, and
    never once it has acknowledged it (an older acknowledgement does not count)."""
    from supervisor.service import RESEND_S

    network = FakeNetwork()
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0), network.bus(), pioneer)
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(4)).run(2000)
    estimator = EstimatorCore(pioneer)
    estimator.ingest("r1", EventColumns(np.arange(1, 2001), states, events, np.zeros(2000, dtype=np.int64)))
    estimate = estimator.messages(Robot("r1"), 1, 0.0)["pi_tilde"]

    def ack(version, now):
        fields = {"robot": "r1", "version": version, "t": now, "disabled": []}
        agent.handle(Sample("lmid/r1/policy/active", messages.encode("policy_active", fields)), now)

    now, times = 0.0, []
    agent.handle(Sample("lmid/r1/estimate/pi_tilde", messages.encode("pi_tilde", estimate)), now)
    while now < 60.0:
        if round(now, 1) == 30.0:
            ack(0, now)  # an acknowledgement of an older version changes nothing
        if round(now, 1) == 40.0:
            ack(1, now)
        agent.tick(now)
        times += [now] * (len(network.published) - len(times))
        now = round(now + 0.1, 1)
    sends = [t for t, s in zip(times, network.published, strict=True) if s.key == "lmid/r1/policy"]
    assert sends[0] == 0.0 and all(b - a == pytest.approx(RESEND_S) for a, b in itertools.pairwise(sends))
    assert {messages.decode("policy", s.payload)["version"] for s in network.on("lmid/r1/policy")} == {1}
    assert max(sends) < 40.0 and len(sends) == int(40.0 / RESEND_S)  # every 2 s until the ack at 40 s, then none
