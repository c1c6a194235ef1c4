"""The supervisor agent's options reach its core: `--confidence` (whole run, one default everywhere), `--explore`
(from `lmid up` too)."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from agents.common.bus import Sample
from agents.processes.supervisor import SupervisorAgent, SupervisorConfig, build_parser
from estimator.service import EstimatorCore
from protocol import messages
from protocol.errors import InputError
from protocol.event_columns import EventColumns
from protocol.fleet import fleet_from_mapping
from protocol.keys import Robot
from robot_sim import MarkovRobot
from supervisor.explore import ExploreConfig
from supervisor.service import DEFAULT_CONFIDENCE, SupervisorCore
from tests.support.fakebus import FakeNetwork


def test_the_flags_default_to_a_whole_run_confidence_and_no_exploration():
    args = build_parser().parse_args([])
    assert args.confidence == DEFAULT_CONFIDENCE and not args.explore and args.explore_budget == ExploreConfig().budget
    with pytest.raises(InputError, match="budget must lie"):
        ExploreConfig(budget=1.5)


def test_one_default_confidence_for_the_core_the_agent_lmid_up_and_a_fleet_file(pioneer):
    """A fleet file had supervised at 0.95 where `lmid supervisor` and `lmid up` used 0.99. Now one
    constant: every way of starting a supervisor that names no confidence runs at it, and a fleet file
    that names one passes it on."""
    from agents.deployment.deploy import process_argv
    from agents.deployment.up import UpConfig, plan_processes

    assert DEFAULT_CONFIDENCE == 0.99  # the number the README and docs/decisions.md give
    assert SupervisorCore(pioneer).confidence == SupervisorConfig(None).confidence == DEFAULT_CONFIDENCE
    up = next(spec for spec in plan_processes(UpConfig()) if spec.name == "supervisor")
    assert build_parser().parse_args(list(up.argv[4:])).confidence == DEFAULT_CONFIDENCE
    fleet = {
        "fleet": "lab",
        "hosts": [{"name": "edge", "listen": ["tls/10.0.0.5:7447"]}],
        "robots": [{"id": "r1", "host": "edge"}],
        "estimators": [{"name": "a", "host": "edge", "robots": ["r1"]}],
    }
    for supervisor, expected in (({"host": "edge"}, DEFAULT_CONFIDENCE), ({"host": "edge", "confidence": 0.9}, 0.9)):
        deployed = fleet_from_mapping({**fleet, "supervisor": supervisor})
        process = next(p for p in deployed.processes() if p.role == "supervisor")
        argv = process_argv(deployed, process, Path("supervisor.json5"))
        assert argv[0] == "supervisor" and build_parser().parse_args(argv[1:]).confidence == expected


@pytest.mark.parametrize(
    ("argv", "explore"),
    [([], None), (["--explore"], ExploreConfig()), (["--explore", "--explore-budget", "0.125"], ExploreConfig(0.125))],
)
def test_lmid_up_passes_explore_and_its_budget_to_the_supervisor_it_starts(argv, explore):
    from agents.deployment import up

    config = up.config_from(up.build_parser().parse_args(argv))
    assert config.explore == explore
    spec = next(spec for spec in up.plan_processes(config) if spec.name == "supervisor")
    args = build_parser().parse_args(list(spec.argv[4:]))  # as the supervisor started by `up` reads them
    assert args.explore is (explore is not None)
    assert args.explore_budget == (explore or ExploreConfig()).budget


def test_lmid_up_refuses_an_explore_budget_out_of_range_before_starting_anything():
    from agents.deployment import up

    for budget in ("0", "1.5"):
        with pytest.raises(InputError, match="budget must lie in"):
            up.config_from(up.build_parser().parse_args(["--explore", "--explore-budget", budget]))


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
