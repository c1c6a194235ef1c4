"""The generator, the robot process and the estimator through the fake bus, one message per tick for many robots."""

import numpy as np
import pytest

from agents.processes.estimator import EstimatorAgent, EstimatorConfig
from agents.processes.eventgen import BATCH_INTERVAL_S, REPLAY_CHUNK, EventGenAgent, EventGenConfig
from agents.processes.robot import ALIVE_CHECK_S, ASKS_PER_CHECK, RobotAgent, RobotConfig
from protocol import inbound, keys, messages
from protocol.plant_io import plant_to_mapping
from robot_sim.eventlog import EventLog, scan
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


def log_counts(plant, path):
    counts = np.zeros(plant.delta.shape, dtype=np.int64)
    for record in scan(path):
        if record.kind == "event":
            counts[plant.state_index[record.fields["state"]], plant.event_index[record.fields["event"]]] += 1
    return counts


class Fleet:
    """Generators and robot processes of some robots each, and one estimator, each on a bus of its own."""

    def __init__(self, plant, tmp_path, groups, rate_hz=50.0, robots=None, old=(), publish_interval_s=0.0):
        """`groups`: the robots of each generator/robot process pair; `old`: the groups whose generator is
        one from before batches (events on each robot's key, and no token naming its process)."""
        self.plant, self.tmp_path, self.network, self.now = plant, tmp_path, FakeNetwork(), 1000.0
        self.agents, self.generators = [], []
        for k, group in enumerate(groups):
            config = EventGenConfig(tuple(group), tmp_path / "events", per_robot_events=k in old)
            (tmp_path / "events").mkdir(exist_ok=True)  # logs that sync rarely: a test of 120 robots stays fast
            logs = {r: EventLog(tmp_path / "events" / f"{r}.events", r, fsync_interval_s=60.0) for r in group}
            generator = EventGenAgent(config, self.network.bus(), plant, logs)
            if k in old:
                generator.bus.tokens = [t for t in generator.bus.tokens if keys.generator_of_token(t)[1] is None]
            self.generators.append(generator)
            robot = RobotAgent(RobotConfig(tuple(group), rate_hz=rate_hz), self.network.bus(), plant)
            self.agents += [generator, robot]
        state = tmp_path / "state"
        config = EstimatorConfig(robots, state, publish_interval_s=publish_interval_s)
        self.estimator = EstimatorAgent(config, self.network.bus(), plant)
        self.agents.append(self.estimator)
        self.ticks: list[list] = []  # what was published in each tick

    def step(self, seconds, dt=0.01):
        for _ in range(round(seconds / dt)):
            self.now += dt
            before = len(self.network.published)
            for agent in self.agents:
                while (sample := agent.bus.poll(0)) is not None:
                    agent.handle(sample, self.now)
                agent.tick(self.now)
            self.ticks.append(self.network.published[before:])

    def assert_counted_exactly_once(self, robots):
        for robot in robots:
            generator = next(g for g in self.generators if robot in g.generators)
            track = self.estimator.core.robots[robot]
            assert generator.generators[robot].seq > 20
            assert track.last_seq == generator.generators[robot].seq, robot
            logged = log_counts(self.plant, self.tmp_path / "events" / f"{robot}.events")
            np.testing.assert_array_equal(track.counts, logged)


@pytest.mark.parametrize("n", [1, 40])
def test_each_process_sends_one_message_per_tick_whatever_its_number_of_robots(pioneer, tmp_path, n):
    """40 robots: past MAX_FEEDS (16), where an estimator's robots share callbacks, and five times the 8 robots
    `lmid up` puts in one process."""
    robots = [f"r{k}" for k in range(n)]
    fleet = Fleet(pioneer, tmp_path, [robots], rate_hz=40.0, publish_interval_s=1.0)  # few μ: a fast test
    fleet.step(1.2)
    gen = fleet.generators[0].gen
    batch_keys = {
        "events": keys.generator_events(gen),
        "raw": keys.generator_raw(gen),
        "acks": keys.generator_acks(gen),
    }
    per_tick = {what: [sum(s.key == key for s in tick) for tick in fleet.ticks] for what, key in batch_keys.items()}
    for what, counts in per_tick.items():
        assert max(counts) == 1, what
        assert sum(counts) >= 30, what  # a publish every other tick or so: 10 ms apart at least, ticks are 10 ms
    one_robot = [s.key for tick in fleet.ticks for s in tick if s.key.split("/")[-1] in ("events", "raw", "ack")]
    assert set(one_robot) <= set(batch_keys.values())
    fleet.step(0.5)
    fleet.assert_counted_exactly_once(robots)


def test_the_generator_publishes_at_most_once_per_its_tick_and_the_first_event_at_once(pioneer, tmp_path):
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2"]], rate_hz=400.0)
    fleet.step(1.0, dt=0.001)  # ticks ten times as often as the generator publishes
    gen = fleet.generators[0].gen
    times = [fleet.now - 1.0 + 0.001 * (k + 1) for k, tick in enumerate(fleet.ticks)
             if any(s.key == keys.generator_events(gen) for s in tick)]  # fmt: skip
    gaps = np.diff(times)
    assert len(times) > 50 and gaps.min() >= BATCH_INTERVAL_S - 1e-6
    assert gaps.min() < BATCH_INTERVAL_S + 0.002  # and not much less often, at 800 events/s


def test_exactly_once_through_batches_one_robot_messages_and_log_replays(pioneer, tmp_path):
    """The estimator cut off for a while (replays from the log), and every event a second time on its
    robot's own key, from a recording: each seq is counted once."""
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2"], ["r3"]])
    fleet.step(1.0)
    fleet.estimator.bus.connected = False
    fleet.step(1.0)
    fleet.estimator.bus.connected = True
    fleet.step(1.0)
    echo = fleet.network.bus()
    for robot in ("r1", "r2", "r3"):
        logged = [r.fields for r in scan(tmp_path / "events" / f"{robot}.events") if r.kind == "event"]
        body = [{k: e[k] for k in ("robot", "seq", "t", "state", "event", "next", "policy")} for e in logged]
        for k in range(0, len(body), 7):
            echo.publish(keys.events(robot), messages.encode_array("event", body[k : k + 7]))
    fleet.step(1.5)
    fleet.assert_counted_exactly_once(["r1", "r2", "r3"])


def test_a_mixed_fleet_counts_an_old_generators_robots_from_their_own_keys(pioneer, tmp_path):
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2"], ["r3"]], old={1})
    fleet.step(3.0)
    fleet.assert_counted_exactly_once(["r1", "r2", "r3"])
    published = {s.key for s in fleet.network.published}
    assert keys.events("r3") in published and keys.raw("r3") in published and keys.raw_ack("r3") in published
    assert not {keys.events("r1"), keys.raw("r1"), keys.raw_ack("r1")} & published
    assert fleet.estimator.owners.of == {"r1": "r1", "r2": "r1", "r3": None}


def test_a_shard_of_named_robots_learns_their_generators_and_reads_only_those_batches(pioneer, tmp_path):
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2"], ["r3", "r4"]], robots=("r1", "r3"))
    fleet.step(3.0)
    fleet.assert_counted_exactly_once(["r1", "r3"])
    assert set(fleet.estimator.core.robots) == {"r1", "r3"}
    batches = {k for k in fleet.estimator.bus.subscriptions if k.startswith("lmid/eventgen/")}
    assert batches == {keys.generator_events("r1"), keys.generator_events("r3")}
    assert "r2" not in fleet.estimator.diagnostics.counts  # another shard's robot in the batch: not ours, no refusal


class HandGenerator:
    """A generator's side by hand: its tokens and plants, and batches built by the test."""

    def __init__(self, network, plant, gen, robots):
        self.bus, self.gen = network.bus(), gen
        for robot in robots:
            self.bus.token(keys.alive(robot, "eventgen"))
            self.bus.token(keys.alive_generator(robot, gen))
            reply = messages.encode("plant", {"robot": robot, "plant": plant_to_mapping(plant)})
            self.bus.serve(keys.plant(robot), lambda key, params, reply=reply: [(key, reply)])

    def send(self, entries):
        for payload in messages.encode_batches("event_batch", self.gen, 0.0, entries):
            self.bus.publish(keys.generator_events(self.gen), payload)


def test_the_estimator_refuses_another_generators_robot_and_a_bad_entry_alone(pioneer, tmp_path):
    network, rng = FakeNetwork(), np.random.default_rng(7)
    estimator = EstimatorAgent(EstimatorConfig(None, tmp_path, publish_interval_s=0.0), network.bus(), pioneer)
    g1 = HandGenerator(network, pioneer, "g1", ["r1", "r2"])
    g2 = HandGenerator(network, pioneer, "g2", ["r3"])
    body = {r: events_from(pioneer, r, rng, 40) for r in ("r1", "r2", "r3")}

    def run(seconds, now=[0.0]):  # noqa: B006 - the clock of this test
        for _ in range(round(seconds / 0.01)):
            now[0] += 0.01
            while (sample := estimator.bus.poll(0)) is not None:
                estimator.handle(sample, now[0])
            estimator.tick(now[0])

    g1.send({r: messages.encode_array("event", body[r][:1]) for r in ("r1", "r2")})
    g2.send({"r3": messages.encode_array("event", body["r3"][:1])})
    run(0.5)  # admitted, their owners learned from the tokens (these first events wait in a log, here none)
    bad = [{**e, "next": "q0"} for e in body["r2"][:20]]
    g1.send({"r1": messages.encode_array("event", body["r1"][:20]), "r2": messages.encode_array("event", bad),
             "r3": messages.encode_array("event", body["r3"][:20])})  # fmt: skip
    run(0.2)
    robots = estimator.core.robots
    assert robots["r1"].last_seq == 20  # the good entry counted
    assert robots["r2"].last_seq == 0 and robots["r3"].last_seq == 0
    counts = estimator.diagnostics.counts
    assert counts["r2"]["no_transition"] == 1 and counts["r3"]["wrong_generator"] == 1
    assert "wrong_generator" not in counts.get("r1", {})
    g2.send({"r3": messages.encode_array("event", body["r3"][:20])})  # from its own generator: counted
    run(0.2)
    assert robots["r3"].last_seq == 20
    g1.bus.publish(keys.generator_events("g1"), b"\xc1")  # not msgpack: the whole batch, on no robot's count
    run(0.3)
    assert estimator.diagnostics.counts["unknown"]["not_msgpack"] == 1


def test_every_event_of_a_batch_is_in_its_robots_log_on_disk_before_the_batch_goes_out(pioneer, tmp_path):
    """The log-before-publish order: at each publish, the file (flushed to the OS) holds every event of it."""
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2", "r3"]], rate_hz=200.0)
    generator, seen = fleet.generators[0], []
    publish = generator.bus.publish

    def checked(key, payload, **kwargs):
        if key == keys.generator_events(generator.gen):
            for robot, events in inbound.batch(generator.gen, "events", payload).entries:
                on_disk = max(
                    r.fields["seq"] for r in scan(tmp_path / "events" / f"{robot}.events") if r.kind == "event"
                )
                newest = max(e["seq"] for e in inbound.read_entry("events", robot, events).events)
                assert newest <= on_disk, f"{robot}: seq {newest} published, the log on disk ends at {on_disk}"
            seen.append(key)
        publish(key, payload, **kwargs)

    generator.bus.publish = checked
    fleet.step(1.0)
    assert len(seen) > 20


def test_a_backlog_goes_out_in_arrays_of_a_replay_chunk_over_several_messages_in_order(pioneer, tmp_path):
    fleet = Fleet(pioneer, tmp_path, [["r1", "r2"]], rate_hz=25_000.0)
    fleet.step(0.2, dt=0.1)  # 2500 events per robot in a tick: past REPLAY_CHUNK (2000) in one publish
    fleet.step(0.1, dt=0.05)
    gen = fleet.generators[0].gen
    per_tick = [[s.payload for s in tick if s.key == keys.generator_events(gen)] for tick in fleet.ticks]
    assert max(map(len, per_tick)) >= 2
    for payloads in per_tick:
        for payload in payloads:
            for robot, events in inbound.batch(gen, "events", payload).entries:
                assert len(inbound.read_entry("events", robot, events).events) <= REPLAY_CHUNK
    fleet.assert_counted_exactly_once(["r1", "r2"])
    assert not any("seq_not_increasing" in c for c in fleet.estimator.diagnostics.counts.values())


def test_a_process_of_many_robots_asks_about_their_generator_in_turns_and_starts_them_all(pioneer):
    network, robots = FakeNetwork(), [f"r{k}" for k in range(150)]  # past ASKS_PER_CHECK (64)
    agent = RobotAgent(RobotConfig(tuple(robots), rate_hz=10.0), network.bus(), pioneer)
    asked, request = [], agent.bus.alive_keys_request
    agent.bus.alive_keys_request = lambda key, done, *a: (asked.append(key), request(key, done, *a))
    now, per_round = 0.0, []
    for _ in range(10):  # 2 s with no generator: a round of at most ASKS_PER_CHECK, each robot in turn
        now += ALIVE_CHECK_S
        before = len(asked)
        agent.bus.poll(0)
        agent.tick(now)
        per_round.append(len(asked) - before)
    assert max(per_round) == ASKS_PER_CHECK and {keys.generator_tokens(r) for r in robots} <= set(asked)
    HandGenerator(network, pioneer, "g1", robots)
    for _ in range(4):
        now += ALIVE_CHECK_S
        agent.bus.poll(0)
        agent.tick(now)
    assert all(host.start is not None for host in agent.robots.values())
    assert set(agent.generator_of.values()) == {"g1"}
