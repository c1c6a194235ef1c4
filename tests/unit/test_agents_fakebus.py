"""The real agents, driven through the in-memory bus with a fake clock."""

import gc

import msgpack
import numpy as np
import pytest

from agents.common.bus import Sample
from agents.processes.estimator import EstimatorAgent, EstimatorConfig
from agents.processes.eventgen import EventGenAgent, EventGenConfig
from agents.processes.pool import PoolAgent, PoolConfig
from agents.processes.robot import RobotAgent, RobotConfig
from agents.processes.supervisor import SupervisorAgent, SupervisorConfig
from protocol import keys, messages, plant_from_mapping, plant_to_mapping
from robot_sim.eventlog import scan
from robot_sim.scenario import Scenario
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


class System:
    """Robot, event generator, estimator and supervisor for `robots`, each on its own fake bus."""

    def __init__(self, plant, tmp_path, robots=("r1",), rate_hz=200.0, min_events=None, named=False):
        """`named`: estimator, supervisor and pool are given the robots, as a deployment names them,
        rather than serving every robot ('*')."""
        self.plant, self.tmp_path, self.robots = plant, tmp_path, robots
        self.selection = robots if named else None
        self.network = FakeNetwork()
        self.now = 1000.0
        self.eventgen = self._add(EventGenAgent(EventGenConfig(robots, tmp_path / "events"), self.network.bus(), plant))
        self.robot = self._add(RobotAgent(RobotConfig(robots, rate_hz=rate_hz), self.network.bus(), plant))
        self.estimator = self.start_estimator()
        shards = (("default", robots),) if named else None  # a deployment names each shard's robots
        self.supervisor = self._add(
            SupervisorAgent(
                SupervisorConfig(self.selection, min_events=min_events, shards=shards), self.network.bus(), plant
            )
        )
        self.pool = self._add(PoolAgent(PoolConfig(self.selection), self.network.bus(), plant))

    def _add(self, agent):
        self.agents = [*getattr(self, "agents", []), agent]
        return agent

    def start_estimator(self):
        bus = self.network.bus()
        config = EstimatorConfig(self.selection, self.tmp_path / "state", publish_interval_s=0.0)
        agent = EstimatorAgent(config, bus, self.plant)
        return self._add(agent)

    def step(self, seconds, dt=0.01):
        for _ in range(round(seconds / dt)):
            self.now += dt
            pump(list(self.agents), self.now)

    def logged(self, robot="r1"):
        return self.eventgen.generators[robot].seq

    def latest(self, key, kind):
        samples = [s for s in self.network.published if s.key == key]
        return messages.decode(kind, samples[-1].payload) if samples else None


V = messages.SCHEMA_VERSION


def logged_events(path):
    return [r.fields for r in scan(path) if r.kind == "event"]


def log_counts(plant, path):
    counts = np.zeros(plant.delta.shape, dtype=np.int64)
    for e in logged_events(path):
        counts[plant.state_index[e["state"]], plant.event_index[e["event"]]] += 1
    return counts


def pump(agents, now):
    for agent in agents:
        while (sample := agent.bus.poll(0)) is not None:
            agent.handle(sample, now)
        agent.tick(now)


def test_the_pipeline_counts_every_generated_event_once(pioneer, tmp_path):
    system = System(pioneer, tmp_path, robots=("r1", "r2"))
    system.step(3.0)
    for robot in ("r1", "r2"):
        assert system.logged(robot) > 400
        track = system.estimator.core.robots[robot]
        assert track.last_seq == system.logged(robot)
        np.testing.assert_array_equal(track.counts, log_counts(pioneer, tmp_path / "events" / f"{robot}.events"))
        mu = system.latest(keys.estimate(robot, "mu"), "mu")
        assert mu["n_events"] == system.logged(robot) and len(mu["mu"]) == 17 and mu["plant"] == "pioneer-2at"
        assert system.latest(keys.policy_active(robot), "policy_active")["version"] >= 1
    fleet = system.latest(keys.fleet_estimate("pioneer-2at", "pi_tilde"), "pi_tilde")
    assert 0 < fleet["n_events"] <= system.logged("r1") + system.logged("r2")


def test_a_disabled_event_is_never_executed_and_events_carry_the_policy(pioneer, tmp_path):
    system = System(pioneer, tmp_path, min_events=0)
    drifted = pioneer.nominal_pi_tilde().copy()
    q16 = pioneer.state_index["q16"]
    drifted[q16, pioneer.event_index["X"]], drifted[q16, pioneer.event_index["s"]] = 0.70, 0.25
    estimate = {
        "robot": "r1",
        "plant": "pioneer-2at",
        "seq": 10**6,
        "t": 0.0,
        "theta": [0.05] * 17,
        "states": list(pioneer.state_names),
        "events": list(pioneer.event_names),
        "pi_tilde": drifted.tolist(),
        "counts": [[0] * 22] * 17,
        "n_events": 5,
        "concentration": [1e6] * 17,
        "mode": "cumulative",
    }
    system.estimator.bus.subscriptions.clear()  # no live estimates: the drifted one decides
    system.supervisor.handle(Sample("lmid/r1/estimate/pi_tilde", messages.encode("pi_tilde", estimate)), system.now)
    system.step(3.0)
    policy = system.latest(keys.policy("r1"), "policy")
    assert sorted(map(tuple, policy["disabled"])) == [("q14", "i"), ("q17", "i"), ("q2", "i"), ("q3", "i")]
    assert system.latest(keys.policy_active("r1"), "policy_active")["version"] == policy["version"]
    log = logged_events(tmp_path / "events" / "r1.events")
    after = [e for e in log if e["policy"] == policy["version"]]
    assert len(after) > 200
    assert not [e for e in after if e["event"] == "i" and e["state"] in ("q2", "q3", "q14", "q17")]


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        ("lmid/r1/events", b"\xc1", "not_msgpack"),
        ("lmid/r1/events", msgpack.packb({"v": 7}), "version"),
        ("lmid/r1/events", msgpack.packb({"v": V, "robot": "r1"}), "missing_field"),
        (
            "lmid/r1/events",
            messages.encode_many(
                "event",
                [{"robot": "r1", "seq": 10**9, "t": 0.0, "state": "q0", "event": "X", "next": "q2", "policy": 0}],
            ),
            "no_transition",
        ),
        (
            "lmid/r1/events",
            msgpack.packb(
                {
                    "v": V,
                    "robot": "r1",
                    "seq": 1,
                    "t": float("nan"),
                    "state": "q0",
                    "event": "s",
                    "next": "q1",
                    "policy": 0,
                }
            ),
            "nan",
        ),
        ("lmid/r1/events", b"\x00" * (messages.MAX_PAYLOAD_BYTES + 1), "oversized"),
        (
            "lmid/r1/policy",
            msgpack.packb({"v": V, "robot": "r1", "version": 1, "t": 0.0, "disabled": [["q0", "zz"]], "based_on": 0}),
            "unknown_event",
        ),
        ("lmid/r1/events/head", b"not msgpack at all \xc1", "not_msgpack"),
        (
            "lmid/r1/events",
            messages.encode_many(
                "event", [{"robot": "r2", "seq": 1, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}]
            ),
            "wrong_robot",
        ),
    ],
)
def test_malformed_input_to_the_estimator_is_counted_and_changes_nothing(pioneer, tmp_path, key, payload, reason):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    before = system.estimator.core.robots["r1"].counts.copy()
    system.estimator.handle(Sample(key, payload), system.now)
    system.estimator.tick(system.now)
    assert system.estimator.diagnostics.counts["r1"][reason] == 1
    np.testing.assert_array_equal(system.estimator.core.robots["r1"].counts, before)
    report = messages.decode("diagnostics", system.network.on(keys.diagnostics("r1", "estimator"))[-1].payload)
    assert report["counts"][reason] == 1 and report["agent"] == "estimator"
    system.step(1.0)  # and it keeps running
    assert system.estimator.core.robots["r1"].last_seq == system.logged()


def test_in_one_burst_a_bad_payload_is_refused_alone_and_the_good_ones_count(pioneer, tmp_path):
    estimator = EstimatorAgent(EstimatorConfig(("r1",), tmp_path), FakeNetwork().bus(), pioneer)
    estimator.admitted.add("r1")  # no robot answers the plant query here
    estimator.core.track("r1")
    events = events_from(pioneer, "r1", np.random.default_rng(0), 5)
    one, two, _, four, five = (messages.encode_many("event", [e]) for e in events)
    three = messages.encode_many("event", [{**events[2], "note": "a field the parser leaves to the reference"}])
    stranger = messages.encode_many("event", [{**events_from(pioneer, "r2", np.random.default_rng(0), 1)[0]}])
    for payload in (one, two, b"\xc1 not msgpack", three, stranger, four, five):  # drained together: one tick
        estimator.handle(Sample("lmid/r1/events", payload), 1000.0)
    estimator.tick(1000.0)
    assert estimator.core.robots["r1"].last_seq == 5
    assert estimator.core.robots["r1"].counts.sum() == 5
    assert estimator.diagnostics.counts["r1"] == {"not_msgpack": 1, "wrong_robot": 1}


def test_a_status_on_its_timer_does_not_hold_back_the_next_events_estimate(pioneer, tmp_path):
    network = FakeNetwork()
    estimator = EstimatorAgent(EstimatorConfig(("r1",), tmp_path, publish_interval_s=0.005), network.bus(), pioneer)
    estimator.admitted.add("r1")
    estimator.core.track("r1")
    sender = network.bus()
    events = events_from(pioneer, "r1", np.random.default_rng(0), 3)
    for event, now in zip(events, (1000.0, 1000.05, 1000.101), strict=True):
        sender.publish("lmid/r1/events", messages.encode_many("event", [event]))
        while (sample := estimator.bus.poll(0)) is not None:
            estimator.handle(sample, now)
        estimator.tick(now)
        if event["seq"] == 2:
            estimator.tick(1000.1)  # the status's timer: μ goes out again, with no news
    counted = [
        messages.decode("mu", s.payload)["n_events"] for s in network.published if s.key == "lmid/r1/estimate/mu"
    ]
    assert counted[-1] == 3  # published at once, 1 ms after the status, not 5 ms later


def test_mu_goes_out_first_and_the_rest_of_its_estimate_at_the_next_tick_before_new_counts(pioneer, tmp_path):
    network = FakeNetwork()
    estimator = EstimatorAgent(EstimatorConfig(("r1",), tmp_path), network.bus(), pioneer)
    estimator.admitted.add("r1")
    estimator.core.track("r1")
    first, second = (
        messages.encode_many("event", [e]) for e in events_from(pioneer, "r1", np.random.default_rng(0), 2)
    )

    def published(kind: str) -> list[int]:
        return [messages.decode(kind, s.payload)["n_events"] for s in network.on(f"lmid/r1/estimate/{kind}")]

    estimator.handle(Sample("lmid/r1/events", first), 1000.0)
    wait = estimator.tick(1000.0)
    assert (published("mu"), published("pi_tilde")) == ([1], []) and wait <= 0.001
    estimator.handle(Sample("lmid/r1/events", second), 1000.01)
    estimator.tick(1000.01)  # the rest of the first estimate, then the second event and its μ
    assert (published("mu"), published("pi_tilde"), published("status")) == ([1, 2], [1], [1])
    estimator.close(1000.02)  # nothing is left unpublished
    assert published("pi_tilde") == [1, 2]


def test_an_empty_array_of_events_counts_nothing_and_the_estimator_runs_on(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    before = system.estimator.core.robots["r1"].counts.copy()
    system.estimator.handle(Sample("lmid/r1/events", msgpack.packb([])), system.now)
    system.estimator.tick(system.now)
    np.testing.assert_array_equal(system.estimator.core.robots["r1"].counts, before)
    system.step(1.0)
    assert system.estimator.core.robots["r1"].last_seq == system.logged()


@pytest.mark.parametrize(
    ("agent", "key", "reason"),
    [
        ("robot", "lmid/r1/policy", "not_msgpack"),
        ("supervisor", "lmid/r1/estimate/pi_tilde", "not_msgpack"),
        ("eventgen", "lmid/r1/raw", "not_msgpack"),
    ],
)
def test_every_agent_survives_garbage(pioneer, tmp_path, agent, key, reason):
    system = System(pioneer, tmp_path)
    target = getattr(system, agent)
    target.handle(Sample(key, b"\xc1garbage"), system.now)
    assert target.diagnostics.counts["r1"][reason] == 1
    system.step(1.0)
    assert system.estimator.core.robots["r1"].last_seq == system.logged() > 0


@pytest.mark.parametrize(
    ("disabled", "reason"),
    [([["q1", "X"]], "uncontrollable"), ([["q0", "s"]], "policy_blocks"), ([["qq", "s"]], "unknown_state")],
)
def test_a_robot_refuses_a_policy_it_cannot_run_and_keeps_running(pioneer, tmp_path, disabled, reason):
    """Disabling an uncontrollable event, or the initial state's only event (which would stop the robot
    for good), is refused with a diagnostic; the robot process runs on under its old policy."""
    system = System(pioneer, tmp_path)
    bad = messages.encode("policy", {"robot": "r1", "version": 99, "t": 0.0, "disabled": disabled, "based_on": 0})
    system.robot.handle(Sample("lmid/r1/policy", bad), system.now)
    assert system.robot.diagnostics.counts["r1"][reason] == 1
    assert system.robot.robots["r1"].policy == 0
    before = system.logged()
    system.step(1.0)
    assert system.logged() > before


def test_a_policy_that_blocks_a_later_state_restarts_the_mission(pioneer, tmp_path):
    """q3's only event with π̃ > 0 is `i`: disabling it leaves q3 nothing to do, and the Markov robot
    aborts its mission there and starts again at q0, as documented; nothing crashes."""
    system = System(pioneer, tmp_path)
    blocks = messages.encode(
        "policy", {"robot": "r1", "version": 50, "t": 0.0, "disabled": [["q3", "i"]], "based_on": 0}
    )
    system.robot.handle(Sample("lmid/r1/policy", blocks), system.now)
    system.step(4.0)
    assert system.robot.robots["r1"].policy == 50 and system.robot.robots["r1"].sim.restarts >= 1


def test_estimator_restarts_from_its_checkpoint_and_replays_the_rest(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.5)
    system.estimator.tick(system.now + 10)  # force a checkpoint
    system.agents.remove(system.estimator)
    system.network.buses.remove(system.estimator.bus)  # "kill -9": no close(), no final checkpoint
    system.step(1.0)  # events go on while it is down
    system.estimator = system.start_estimator()
    system.step(1.0)
    track = system.estimator.core.robots["r1"]
    assert track.last_seq == system.logged()
    np.testing.assert_array_equal(track.counts, log_counts(pioneer, tmp_path / "events" / "r1.events"))


def test_an_outage_loses_nothing(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    system.estimator.bus.connected = False  # its link is down: what is published meanwhile never arrives
    system.step(1.0)
    system.estimator.bus.connected = True
    system.step(1.0)
    assert system.estimator.core.robots["r1"].last_seq == system.logged()
    np.testing.assert_array_equal(
        system.estimator.core.robots["r1"].counts, log_counts(pioneer, tmp_path / "events" / "r1.events")
    )


def test_a_late_estimator_counts_from_seq_1(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.agents.remove(system.estimator)
    system.network.buses.remove(system.estimator.bus)
    system.step(1.0)
    system.estimator = system.start_estimator()
    system.step(1.0)
    assert system.estimator.core.robots["r1"].last_seq == system.logged() > 150


def test_a_robot_with_another_plant_is_reported_and_not_counted(pioneer, tmp_path):
    data = plant_to_mapping(pioneer)
    data["states"][0]["chi"] = 0.5
    other = plant_from_mapping(data)
    system = System(pioneer, tmp_path)
    system.robot.plant = other
    system.network.buses.remove(system.robot.bus)
    robot = RobotAgent(RobotConfig(("r1",)), system.network.bus(), other)
    system.agents[system.agents.index(system.robot)] = robot
    system.step(1.0)
    assert system.estimator.core.robots["r1"].counts.sum() == 0
    assert system.estimator.diagnostics.counts["r1"]["plant_mismatch"] >= 1


def test_late_subscribers_get_the_latest_estimate_and_policy(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    late = system.network.bus()
    late.subscribe("lmid/r1/estimate/mu", history=True)
    late.subscribe("lmid/r1/policy", history=True)
    got = {s.key for s in late.inbox}
    assert got == {"lmid/r1/estimate/mu", "lmid/r1/policy"}


def test_a_robot_waits_for_its_event_generator_then_starts(pioneer, tmp_path):
    network = FakeNetwork()
    robot = RobotAgent(RobotConfig(("r1",), rate_hz=100.0), network.bus(), pioneer)
    now = 0.0
    for _ in range(50):  # a second with no generator: nothing is sent, so nothing is lost
        now += 0.02
        pump([robot], now)
    assert not network.on("lmid/r1/raw")
    eventgen = EventGenAgent(EventGenConfig(("r1",), tmp_path / "events"), network.bus(), pioneer)
    for _ in range(50):
        now += 0.02
        pump([robot, eventgen], now)
    assert network.on("lmid/r1/raw") and robot.robots["r1"].start is not None


def test_a_generator_outage_ten_times_the_resend_delay_loses_no_executed_event(pioneer, tmp_path):
    """The robot never waits: it executes through 10 s without its generator, keeps every report in its
    outbox, and the generator logs them all, once each, when it is back."""
    system = System(pioneer, tmp_path)
    system.step(1.0)
    system.eventgen.bus.connected = False
    system.step(10.0)
    executed_while_out = system.robot.robots["r1"].emitted
    system.eventgen.bus.connected = True
    system.step(3.0)
    host = system.robot.robots["r1"]
    assert host.emitted > executed_while_out and host.outbox.resent > 0
    system.agents.remove(system.robot)  # the robot stops; what it sent last reaches the generator
    system.step(1.0)
    events = logged_events(tmp_path / "events" / "r1.events")
    assert len(events) == host.emitted and [e["raw_rseq"] for e in events] == list(range(1, host.emitted + 1))
    assert system.estimator.core.robots["r1"].last_seq == len(events)


def test_a_restarted_robot_draws_a_fresh_stream_and_the_generator_follows_its_epoch(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    first = [(e["state"], e["event"]) for e in logged_events(tmp_path / "events" / "r1.events")]
    system.network.buses.remove(system.robot.bus)  # the robot process dies ...
    system.agents.remove(system.robot)
    system.robot = system._add(
        RobotAgent(RobotConfig(("r1",), rate_hz=200.0), system.network.bus(), pioneer, {"r1": 2})
    )
    system.step(1.0)  # ... and starts again, as its second epoch
    events = logged_events(tmp_path / "events" / "r1.events")
    second = [(e["state"], e["event"]) for e in events if e["raw_epoch"] == 2]
    assert len(second) > 100 and second[: len(first)] != first[: len(second)]
    assert system.estimator.core.robots["r1"].last_seq == len(events)


def test_a_drifting_robot_raises_a_drift_alarm_and_estimates_carry_intervals(pioneer, tmp_path):
    scenario = tmp_path / "step.yaml"
    scenario.write_text("changes:\n  - {from: q1, event: X, kind: step, start: 1500, to: 0.15, compensate: o}\n")
    network = FakeNetwork()
    agents = [
        EventGenAgent(EventGenConfig(("r1",), tmp_path / "events"), network.bus(), pioneer),
        RobotAgent(
            RobotConfig(("r1",), rate_hz=500.0), network.bus(), pioneer, scenario=Scenario.load(pioneer, scenario)
        ),
        EstimatorAgent(
            EstimatorConfig(("r1",), tmp_path / "state", publish_interval_s=0.0, mode="forgetting"),
            network.bus(),
            pioneer,
        ),
    ]
    now = 0.0
    for _ in range(1000):  # 10 s at 500 events/s
        now += 0.01
        for agent in agents:
            while (sample := agent.bus.poll(0)) is not None:
                agent.handle(sample, now)
            agent.tick(now)
    estimator = agents[2]
    assert estimator.diagnostics.counts["r1"].get("drift", 0) >= 1
    reports = [messages.decode("diagnostics", s.payload) for s in network.on("lmid/r1/diagnostics/estimator")]
    assert any(r["reason"] == "drift" and "q1" in r["detail"] for r in reports)
    estimate = [s for s in network.published if s.key == "lmid/r1/estimate/pi_tilde"][-1]
    pi = messages.decode("pi_tilde", estimate.payload)
    q1, x = pioneer.state_index["q1"], pioneer.event_index["X"]
    assert pi["mode"] == "forgetting" and pi["pi_tilde"][q1][x] == pytest.approx(0.15, abs=0.06)
    assert len(pi["concentration"]) == 17
    status = messages.decode("status", [s for s in network.published if s.key == "lmid/r1/estimate/status"][-1].payload)
    intervals = status["intervals"]
    assert intervals["pi_tilde_lo"][q1][x] <= pi["pi_tilde"][q1][x] <= intervals["pi_tilde_hi"][q1][x]
    assert all(lo <= hi for lo, hi in zip(intervals["mu_lo"], intervals["mu_hi"], strict=True))


def test_watch_shows_what_a_user_subscribes_to(pioneer, tmp_path):
    from rich.console import Console

    from agents.tools.watch import WatchModel

    system = System(pioneer, tmp_path)
    system.step(2.0)
    model = WatchModel()
    for sample in system.network.published:
        model.take(sample)
    model.take(Sample("lmid/r1/estimate/mu", b"\xc1"))  # garbage is ignored, not fatal
    console = Console(record=True, width=200)
    console.print(model.view("r1"))
    text = console.export_text()
    events = system.latest(keys.estimate("r1", "mu"), "mu")["n_events"]
    row = next(line for line in text.splitlines() if line.startswith("│ r1 "))
    cells = [c.strip() for c in row.strip("│").split("│")]
    assert cells[0] == "r1" and cells[1] == str(events) and cells[4] == "1 (1)"  # events; policy 1, acked
    assert "q16" in text and "X: " in text  # the detail view lists Π̃ rows


def test_the_physics_robot_and_its_cd_generator_talk_through_the_bus(pioneer, tmp_path):
    network = FakeNetwork()
    agents = [
        EventGenAgent(EventGenConfig(("r1",), tmp_path / "events", sim="physics"), network.bus(), pioneer),
        RobotAgent(RobotConfig(("r1",), sim="physics", speed=200.0), network.bus(), pioneer),
    ]
    now = 1000.0
    # 1.25 s of wall clock, 250 s simulated: enough with margin, since s, o and A have all come by 50 s
    # and 81 events by 250 s (28 by 50 s), where the test asks for more than 30
    for _ in range(1250):
        now += 0.001
        for agent in agents:
            while (sample := agent.bus.poll(0)) is not None:
                agent.handle(sample, now)
            agent.tick(now)
    sensors = {s.key.rsplit("/", 1)[1] for s in network.on("lmid/r1/sensors/")}
    assert sensors == set(messages.SENSORS)
    events = [e for s in network.on("lmid/r1/events") if s.key == keys.events("r1")
              for e in messages.decode_many("event", s.payload)]  # fmt: skip
    assert len(events) > 30 and [e["seq"] for e in events] == list(range(1, len(events) + 1))
    state = pioneer.state_names[pioneer.initial]
    for e in events:  # one DFSA path from the initial state
        assert e["state"] == state
        state = pioneer.state_names[pioneer.delta[pioneer.state_index[e["state"]], pioneer.event_index[e["event"]]]]
    assert {e["event"] for e in events} >= {"s", "o", "A"}


def test_the_physics_event_generator_refuses_bad_readings_and_stale_commands(pioneer, tmp_path):
    network = FakeNetwork()
    eventgen = EventGenAgent(EventGenConfig(("r1",), tmp_path / "events", sim="physics"), network.bus(), pioneer)
    sender = network.bus()
    good = {"v": V, "robot": "r1", "t": 0.1, "lighting": 1.0, "detections": []}
    stale = {"robot": "r1", "t": 0.1, "state": "q2", "event": "a", "next": "q4", "policy": 0}
    numbered = {"epoch": 1, "floor": 1}
    inputs = [
        (keys.sensor("r1", "camera"), b"\xc1", "not_msgpack"),
        (keys.sensor("r1", "camera"), msgpack.packb({**good, "detections": [{"kind": "goal"}]}), "bad_field"),
        (keys.sensor("r1", "camera"), msgpack.packb({**good, "lighting": float("nan")}), "nan"),
        (keys.sensor("r1", "radar"), msgpack.packb(good), "bad_key"),
        (keys.raw("r1"), messages.encode("raw", {**stale, **numbered, "rseq": 1}), "stale_command"),
    ]
    for key, payload, reason in inputs:
        before = eventgen.diagnostics.counts.get("r1", {}).get(reason, 0)
        sender.publish(key, payload)
        while (sample := eventgen.bus.poll(0)) is not None:
            eventgen.handle(sample, 1.0)
        assert eventgen.diagnostics.counts["r1"][reason] == before + 1
    assert eventgen.generators["r1"].seq == 0  # nothing counted, and the generator is still in q0
    command = {**stale, **numbered, "rseq": 2, "state": "q0", "event": "s", "next": "q1"}
    sender.publish(keys.raw("r1"), messages.encode("raw", command))
    while (sample := eventgen.bus.poll(0)) is not None:
        eventgen.handle(sample, 1.0)
    assert eventgen.generators["r1"].seq == 1 and eventgen.cd["r1"].state_name == "q1"


def test_an_outage_longer_than_the_outbox_becomes_a_declared_gap_and_nothing_else_is_lost(pioneer, tmp_path):
    """With room for 100 reports and 10 s of outage at 200 events/s, 1900 executed events cannot be
    kept: the generator declares them lost, the estimator records them known-missing, and every
    other event is logged and counted once."""
    system = System(pioneer, tmp_path)
    system.agents.remove(system.robot)
    system.network.buses.remove(system.robot.bus)
    config = RobotConfig(("r1",), rate_hz=200.0, outbox_events=100)
    system.robot = system._add(RobotAgent(config, system.network.bus(), pioneer))
    system.step(1.0)
    system.eventgen.bus.connected = False
    system.step(10.0)
    system.eventgen.bus.connected = True
    system.step(3.0)
    system.agents.remove(system.robot)  # the robot stops; what it sent last reaches the generator
    system.step(1.0)
    records = list(scan(tmp_path / "events" / "r1.events"))
    lost = sum(r.fields["last"] - r.fields["first"] + 1 for r in records if r.fields.get("reason") == "outbox_overflow")
    events = [r for r in records if r.kind == "event"]
    assert lost > 1500 and len(events) + lost == system.robot.robots["r1"].emitted  # each executed: logged or declared
    track = system.estimator.core.robots["r1"]
    assert track.sequence.missing == lost and track.last_seq == system.logged()
    np.testing.assert_array_equal(track.counts, log_counts(pioneer, tmp_path / "events" / "r1.events"))
    assert system.estimator.diagnostics.counts["r1"]["gap"] >= 1


def test_a_damaged_checkpoint_is_said_moved_aside_and_recounted_from_the_log(pioneer, tmp_path):
    from agents.processes.estimator import open_state

    system = System(pioneer, tmp_path)
    system.step(1.5)
    system.agents.remove(system.estimator)
    system.estimator.close(system.now)
    system.network.buses.remove(system.estimator.bus)
    path = tmp_path / "state" / "estimator-pioneer-2at.ckpt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    said = []
    config = EstimatorConfig(None, tmp_path / "state", publish_interval_s=0.0)
    lock, saved, why = open_state(config, pioneer, said.append)
    assert saved is None and len(said) == 1 and "recounting from the event logs" in said[0]
    assert not path.exists() and list((tmp_path / "state").glob("*.bad-*"))
    estimator = system._add(EstimatorAgent(config, system.network.bus(), pioneer, saved, why))
    system.step(1.0)
    assert estimator.core.robots["r1"].last_seq == system.logged()
    np.testing.assert_array_equal(
        estimator.core.robots["r1"].counts, log_counts(pioneer, tmp_path / "events" / "r1.events")
    )
    assert estimator.diagnostics.counts["r1"]["checkpoint"] == 1
    lock.close()


def test_every_key_an_agent_touches_is_within_its_roles_rights(pioneer, tmp_path):
    """The access table (`protocol.fleet.rights`) against what the real agents do: every put, get,
    subscription, queryable and liveliness token of a run with an outage and a drift, for two robots."""
    from protocol.fleet import Process, rights

    system = System(pioneer, tmp_path, robots=("r1", "r2"), min_events=0, named=True)
    touched = {id(agent.bus): {"put": set(), "read": set(), "watch": set()} for agent in system.agents}
    for agent in system.agents:
        bus, seen = agent.bus, touched[id(agent.bus)]
        bus.publish = _recording(bus.publish, seen["put"])
        bus.get = _recording(bus.get, seen["read"])
        for name in ("alive", "alive_request", "alive_keys_request"):
            setattr(bus, name, _recording(getattr(bus, name), seen["watch"]))
    system.step(2.0)
    system.network.buses[0].connected = False  # the event generator away: replays, waits, liveliness asks
    system.step(2.0)
    system.network.buses[0].connected = True
    system.step(3.0)
    roles = {"EventGenAgent": "eventgen", "RobotAgent": "robot", "EstimatorAgent": "estimator",
             "SupervisorAgent": "supervisor", "PoolAgent": "pool"}  # fmt: skip
    for agent in system.agents:
        role = roles[type(agent).__name__]
        gen = system.eventgen.gen  # a fleet names the generator process and tells its robots and shards
        options = {
            "robot": (("generator", gen),),
            "estimator": (("shard", "default"), ("generators", (gen,))),
            "supervisor": (("shards", (("default", ("r1", "r2")),)),),
        }.get(role, ())
        name = gen if role == "eventgen" else role
        allowed = rights(Process(name, role, "h", ("r1", "r2"), "pioneer-2at", options))
        bus, seen = agent.bus, touched[id(agent.bus)]
        puts = seen["put"] - set(bus.tokens)
        assert puts, role
        checks = [("put", k) for k in puts] + [("serve", k) for k, _ in bus.handlers]
        checks += [("read", k.partition("?")[0]) for k in seen["read"] | set(bus.subscriptions)]
        checks += [("tokens", k) for k in bus.tokens] + [("watch", k) for k in seen["watch"]]
        for what, key in checks:
            patterns = allowed.put + allowed.serve if what == "serve" else getattr(allowed, what)
            if what == "read" and key.endswith("/alive/*"):
                patterns = allowed.watch
            assert any(keys.matches(p, key) or p == key for p in patterns), f"{role} may not {what} {key}"


def _recording(method, into):
    def record(key, *args, **kwargs):
        into.add(key)
        return method(key, *args, **kwargs)

    return record


def test_the_estimator_declares_the_keys_of_the_robots_it_admits_and_of_no_other(pioneer, tmp_path):
    """`Bus.expect` spares zenoh a walk over every declared resource per event; a flood of made-up ids
    must not grow what is declared, and a restart declares its restored robots before any event."""
    system = System(pioneer, tmp_path, robots=("r1", "r2"))
    rogue = system.network.bus()
    fake = messages.encode_many("event", events_from(pioneer, "r9", np.random.default_rng(3), 5))
    for k in range(50):
        system.step(0.1)
        rogue.publish(keys.events(f"r9x{k}"), fake)
    wanted = {key for r in ("r1", "r2") for key in (keys.events(r), keys.event_head(r))}
    estimates = {keys.estimate(keys.Robot(r), kind) for r in ("r1", "r2") for kind in ("mu", "pi_tilde", "status")}
    estimates.add(keys.shard_batch("default"))  # the shard's own batch key, declared at start
    assert system.estimator.core.robots["r1"].last_seq > 0 and system.estimator.core.robots["r2"].last_seq > 0
    batch = keys.generator_events(system.eventgen.gen)  # the batches of their generator, once its token is read
    assert system.estimator.bus.expected == wanted | {batch}
    assert system.estimator.bus.declared == estimates
    saved = system.estimator.core.state()
    restarted = EstimatorAgent(system.estimator.config, system.network.bus(), pioneer, saved)
    assert (restarted.bus.expected, restarted.bus.declared) == (wanted, estimates)
    restarted.bus.poll(0)  # the answer about its restored robots' tokens
    assert restarted.bus.expected == wanted | {batch}


def test_the_estimator_leaves_the_process_garbage_collector_alone(pioneer, tmp_path):
    """It once froze every object of the process (`gc.freeze`) to keep its tracks out of full
    collections; the tracks now give the collector little to walk (`tests/unit/test_drift.py`), and
    nothing else in the process is frozen with them."""
    gc.unfreeze()
    system = System(pioneer, tmp_path, robots=("r1", "r2"))
    system.step(2.0)
    assert system.estimator.core.robots["r1"].last_seq > 100 and gc.get_freeze_count() == 0
