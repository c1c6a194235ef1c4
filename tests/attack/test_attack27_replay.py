"""attack27: `lmid replay` speaking on keys of a running network it should leave alone.

Each test drives `agents.interop.replay.main` on a recording written here, with `open_bus`
replaced by an in-memory bus (tests/support/fakebus.py) on which a live fleet's liveliness tokens
are declared. Seeded, no sleeps, no processes.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from agents.interop import replay
from protocol import keys
from protocol.errors import InputError
from protocol.recording import RecordingWriter
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork

T0 = 1.8e9


def write_recording(path, pioneer, robots, fleet=False):
    """A small finished recording: 20 events and three μ estimates per robot, plants attached;
    with `fleet`, a fleet μ of the plant too (as `lmid record` keeps from a live `lmid pool`)."""
    writer = RecordingWriter(path, "attack27")
    rng = np.random.default_rng(27)
    mu = {"plant": pioneer.name, "states": list(pioneer.state_names), "mu": [0.1] * 17,
          "mu_supervised": [0.1] * 17, "policy": 0}  # fmt: skip
    for r, robot in enumerate(robots):
        writer.attach_plant(robot, pioneer, int(T0 * 1e9))
        for e in events_from(pioneer, robot, rng, 20):
            e = {"v": 2, **e, "t": T0 + e["seq"] / 100 + r / 1000}
            writer.write(keys.events(robot), "event", e, int(e["t"] * 1e9))
        for k in range(1, 4):
            fields = {"v": 2, "robot": robot, **mu, "seq": k, "t": T0 + 0.3 + k, "n_events": 20}
            writer.write(keys.estimate(robot, "mu"), "mu", fields, int(fields["t"] * 1e9))
    if fleet:
        fields = {"v": 2, "robot": keys.FLEET, **mu, "seq": 1, "t": T0 + 0.31, "n_events": 20 * len(robots)}
        writer.write(f"lmid/fleet/estimate/{pioneer.name}/mu", "mu", fields, int(fields["t"] * 1e9))
    writer.close()


@pytest.fixture
def network(monkeypatch):
    """A network whose `lmid up` runs r1: its robot, generator, estimator, supervisor and pool alive."""
    net = FakeNetwork()
    live = net.bus()
    for agent in ("robot", "eventgen", "estimator", "supervisor"):
        live.token(keys.alive("r1", agent))
    replay_bus = net.bus()

    @contextlib.contextmanager
    def fake_open_bus(settings, stop=None):
        yield replay_bus

    monkeypatch.setattr(replay, "open_bus", fake_open_bus)
    monkeypatch.setattr(replay, "run_loop", lambda bus, agent, stop, clock=time.monotonic: _drive(agent))
    return net


def _drive(agent):
    """As `run_loop` does: what the bus has ready (answers to the replay's requests), then a tick."""
    now = 0.0
    while not agent.stop.is_set() and now < 1000:
        for sample in agent.bus.drain(512):
            agent.handle(sample, now)
        agent.tick(now)
        now += 1.0
    agent.close(now)


def test_replaying_a_robot_that_is_not_live_is_not_refused_because_another_robot_of_the_file_is(
    tmp_path, pioneer, network
):
    """`--robots r3` replays only r3, which nothing live answers to. Refusing it because r1 (not
    replayed) is live names robots the replay would not touch (seen: 'r1, r2 are live' for
    `lmid replay rec.mcap --robots r3` into a 2-robot `lmid up`)."""
    path = tmp_path / "rec.mcap"
    write_recording(path, pioneer, ["r1", "r3"])
    try:
        replay.main([str(path), "--robots", "r3", "--speed", "inf", "--linger-s", "0"])
    except InputError as exc:
        pytest.fail(f"refused a replay of r3 alone: {exc}")
    assert network.on("lmid/r1/") == []
    assert network.on("lmid/r3/events")


def test_a_replay_never_publishes_on_the_live_fleet_keys_of_a_running_up(tmp_path, pioneer, network):
    """A recording of r3 (not live) holds the fleet estimate of its plant. Replayed into a running
    `lmid up` whose pool publishes that same fleet key (r1 is live, same plant), the recorded
    fleet μ goes out on `lmid/fleet/estimate/pioneer-2at/mu`: a live key receives a recorded
    message (seen live: 15 stale fleet messages, n_events of the old fleet, on the up's fleet key)."""
    path = tmp_path / "rec.mcap"
    write_recording(path, pioneer, ["r3"], fleet=True)
    with contextlib.suppress(InputError):  # refusing is fine too
        replay.main([str(path), "--kinds", "estimates", "--speed", "inf", "--linger-s", "0"])
    assert network.on("lmid/fleet/") == [], "recorded fleet estimates published onto a live fleet key"


def test_a_robot_that_comes_alive_during_a_replay_gets_nothing_more(tmp_path, pioneer, network):
    """The live check was made once, before the first message. A robot that comes alive while the
    replay runs (its `lmid up` started after the replay) then received the recorded messages on its
    keys (seen live: 28 of 65 `lmid/r1/estimate/mu` messages a subscriber got were replayed ones). Now
    the replay looks before each tick's messages: after the look that sees r2, nothing more for r2."""
    path = tmp_path / "rec.mcap"
    write_recording(path, pioneer, ["r2"])
    newcomer = network.bus()
    published_when_alive = []
    real_send = replay.ReplayAgent._send

    def send(self, key, kind, items):
        real_send(self, key, kind, items)
        if not newcomer.tokens:  # r2's up comes alive right after the first message
            newcomer.token(keys.alive("r2", "robot"))
            newcomer.token(keys.alive("r2", "eventgen"))
            published_when_alive.append(len(network.on("lmid/r2/")))

    replay.ReplayAgent._send = send
    try:
        replay.main([str(path), "--kinds", "estimates", "--speed", "1", "--linger-s", "0"])
    finally:
        replay.ReplayAgent._send = real_send
    assert published_when_alive == [1]
    assert len(network.on("lmid/r2/")) == 1, "messages published for r2 after it came alive"


def test_replay_under_an_id_nothing_live_answers_to_feeds_a_running_up(tmp_path, pioneer, network):
    """Decided, against the attacker's strict reading: a recording of a robot id the running up does
    not run (r3) is replayed into it, the replay standing in for r3's generator, so the up's estimator
    counts r3 as it would live (what a replay is for); no live robot's key receives anything."""
    path = tmp_path / "rec.mcap"
    write_recording(path, pioneer, ["r3"])
    replay.main([str(path), "--speed", "inf", "--linger-s", "0"])
    assert network.on("lmid/r3/events") and network.on("lmid/r1/") == []
    assert not network.on("lmid/r3/policy")  # no policy unless asked by --kinds


def test_replay_refuses_in_one_line_for_the_live_robot(tmp_path, pioneer, network):
    """What holds: a recording of r1, live, is refused before anything is published."""
    path = tmp_path / "rec.mcap"
    write_recording(path, pioneer, ["r1"])
    for kinds in ("events", "estimates", "events,estimates"):
        with pytest.raises(InputError, match=r"^r1 is live on this network") as info:
            replay.main([str(path), "--kinds", kinds, "--speed", "inf", "--linger-s", "0"])
        assert "\n" not in str(info.value)
    assert network.published == []
