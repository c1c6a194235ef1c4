"""The estimator catching up with a robot's log through the in-memory bus: it never gives a robot up
while the robot's generator answers, and it says so when a robot stays behind (`estimator.catchup`)."""

import msgpack
import pytest

from protocol import inbound, keys, messages
from protocol.errors import Reason
from tests.unit.test_agents_fakebus import System


def said(system: System, robot: str, reason: Reason) -> list[dict]:
    """The estimator's diagnostics of `robot` that name `reason`."""
    found = [messages.decode("diagnostics", s.payload) for s in system.network.on(keys.diagnostics(robot, "estimator"))]
    return [d for d in found if d["reason"] == reason]


def status(system: System, robot: str = "r1") -> dict:
    return system.latest(keys.estimate(robot, "status"), "status")


def counted(system: System, robot: str = "r1") -> int:
    return system.latest(keys.estimate(robot, "mu"), "mu")["n_events"]


def cut(system: System, seconds: float) -> None:
    """The estimator's link down for `seconds`: what is published meanwhile never reaches it."""
    system.estimator.bus.connected = False
    system.step(seconds)
    system.estimator.bus.connected = True


@pytest.mark.parametrize("robot_runs", [True, False])
def test_a_robot_whose_log_does_not_answer_is_said_behind_and_never_given_up_while_its_generator_answers(
    pioneer, tmp_path, robot_runs
):
    """The silent stall of the two-host test: heads come (and live events, held behind the hole, if
    the robot runs), the log's pages come back empty. Nothing said that r1 was not being counted; with
    no live event held, its head was even forgotten after 10 s, though its generator stood by it."""
    system = System(pioneer, tmp_path)
    system.step(1.0)
    generator = system.eventgen.bus
    log = keys.event_log("r1")
    served = list(generator.handlers)
    generator.handlers = [(key, handler) for key, handler in served if key != log]  # the log answers nothing
    system.estimator.bus.connected = False
    system.step(2.0)  # the events of these 2 s are in the log only
    if not robot_runs:
        system.agents.remove(system.robot)  # no more events: the generator's heads alone say r1 is behind
        system.step(0.5)
    system.estimator.bus.connected = True
    system.step(13.0)
    behind = said(system, "r1", Reason.BEHIND)
    assert behind and "its generator answered" in behind[-1]["detail"]
    assert status(system)["behind_s"] > 10.0 and status(system)["dropped_heads"] == 0
    assert not said(system, "r1", Reason.HEAD_NOT_IN_LOG)  # its generator's heads stand by the head
    assert counted(system) < system.logged() - 300
    generator.handlers = served  # the log answers again: caught up at the next page (at most 5 s away)
    system.step(6.0)
    assert counted(system) == system.logged() and status(system)["behind_s"] == 0.0


def test_a_log_answer_too_large_to_arrive_in_time_is_asked_again_smaller(pioneer, tmp_path):
    """On a loaded machine a page's answer can take longer than its get's timeout: modelled here as
    every answer of more than 2500 events lost. The estimator halves the page until it gets through."""
    system = System(pioneer, tmp_path, rate_hz=1000.0)
    system.step(1.0)
    bus = system.estimator.bus
    request = bus.request

    def slow(selector, done, timeout_s=2.0):
        def arrived(replies):
            events = sum(len(msgpack.unpackb(s.payload)) for s in replies if inbound.is_array(s.payload))
            done([] if events > 2500 else replies)

        request(selector, arrived, timeout_s)

    bus.request = slow
    cut(system, 4.0)  # 4000 events to fetch: pages of 20 000, 10 000 and 5000 are lost, 3.5 s of back-off
    system.step(8.0)
    assert counted(system) == system.logged() and status(system)["behind_s"] == 0.0
