"""Floods that cannot freeze counting, through the real agents on the in-memory bus: far-future events past
every bound, made-up robots, old events replayed by the thousand, a robot nobody answers for."""

import msgpack
import numpy as np

from agents.common.bus import Sample
from agents.processes.estimator import EstimatorAgent, EstimatorConfig
from protocol import keys, messages
from protocol.errors import Reason
from tests.support.events import events_from
from tests.unit.test_agents_fakebus import System, log_counts


def test_a_million_far_future_events_do_not_stop_the_real_ones(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.0)
    rng = np.random.default_rng(1)
    forged = [{"v": messages.SCHEMA_VERSION, **e} for e in events_from(pioneer, "r1", rng, 1000)]
    for k in range(1000):  # 10^6 valid-looking events, seqs spread far past the hold's distance bound
        start = int(rng.integers(10_000, 5_000_000))
        batch = [{**e, "seq": start + j} for j, e in enumerate(forged)]
        system.estimator.handle(Sample("lmid/r1/events", msgpack.packb(batch)), system.now)
        if k % 100 == 0:
            system.estimator.tick(system.now)
    system.step(2.0)
    track = system.estimator.core.robots["r1"]
    assert len(track.sequence.held) <= track.sequence.max_held
    assert track.last_seq == system.logged() and system.logged() > 500  # the real events are all counted
    np.testing.assert_array_equal(track.counts, log_counts(pioneer, tmp_path / "events" / "r1.events"))
    assert system.estimator.diagnostics.counts["r1"]["seq_too_far"] >= 1


def test_made_up_robots_are_neither_counted_nor_pooled(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    estimator = EstimatorAgent(EstimatorConfig(None, tmp_path / "star"), system.network.bus(), pioneer)
    system.agents.append(estimator)
    rng = np.random.default_rng(2)
    for k in range(300):  # events of robots that do not exist: no generator alive, no plant answered
        fake = f"ghost{k}"
        system.network.buses[0].publish(
            keys.events(fake), messages.encode_many("event", events_from(pioneer, fake, rng, 50))
        )
    system.step(2.0)
    assert set(estimator.core.robots) == {"r1"} and estimator.admitted == {"r1"}
    fleet = [s for s in system.network.published if s.key == keys.fleet_estimate("pioneer-2at", "pi_tilde")]
    assert messages.decode("pi_tilde", fleet[-1].payload)["n_events"] <= system.logged()
    assert sum(c.get("unverified_robot", 0) for c in estimator.diagnostics.counts.values()) >= 300


def test_old_events_by_the_thousand_cost_a_few_diagnostics_messages(pioneer, tmp_path):
    system = System(pioneer, tmp_path)
    system.step(1.5)  # past REPLAY_OVERLAP_S after the replay from seq 1 that follows admission
    old = messages.encode_many("event", events_from(pioneer, "r1", np.random.default_rng(3), 100))
    published_before = len(system.network.on("lmid/r1/diagnostics/"))
    for _ in range(100):  # ten seconds in which 1108 payloads of old events arrive every 0.1 s
        for _ in range(1108 // 100 + 1):
            system.estimator.handle(Sample("lmid/r1/events", old), system.now)
        system.step(0.1)
    sent = len(system.network.on("lmid/r1/diagnostics/")) - published_before
    assert system.estimator.diagnostics.counts["r1"]["seq_not_increasing"] >= 100
    assert sent <= 10 / 0.25 + 2  # at most every 0.25 s, however much comes
    assert system.estimator.core.robots["r1"].last_seq == system.logged()


def test_a_robot_nobody_answers_for_stalls_no_other_robot(pioneer, tmp_path):
    """A robot whose plant query is never answered waits alone; the others go on being counted."""
    system = System(pioneer, tmp_path)
    estimator = EstimatorAgent(EstimatorConfig(None, tmp_path / "star"), system.network.bus(), pioneer)
    silent = system.network.buses[0]
    silent.token(keys.alive("mute", "eventgen"))  # alive, but nothing serves its plant
    system.agents.append(estimator)
    for _ in range(20):
        silent.publish(
            keys.event_head("mute"), messages.encode("head", {"robot": "mute", "seq": 9, "t": 0.0, "state": "q0"})
        )
        system.step(0.1)
    assert "mute" not in estimator.admitted
    assert estimator.core.robots["r1"].last_seq == system.logged() > 100


def test_a_flood_of_made_up_robots_ten_times_the_bound_keeps_the_estimators_memory_bounded(
    pioneer, tmp_path, monkeypatch
):
    import agents.processes.estimator

    monkeypatch.setattr(agents.processes.estimator, "MAX_REFUSED", 40)
    system = System(pioneer, tmp_path)
    rng = np.random.default_rng(4)
    for k in range(400):  # 10× the bound, a few per tick, so that every one is asked about and refused
        fake = f"ghost{k}"
        system.network.buses[0].publish(
            keys.events(fake), messages.encode_many("event", events_from(pioneer, fake, rng, 5))
        )
        if k % 20 == 19:
            system.step(0.1)
    system.step(1.0)
    admission = system.estimator.admission
    assert len(admission.retry_at) <= 40 and len(admission.backoff) <= 40
    assert system.estimator.diagnostics.counter.total(Reason.UNVERIFIED_ROBOT) >= 400 - 64
    assert system.estimator.core.robots["r1"].last_seq == system.logged() > 100


def test_estimates_of_ten_times_the_robots_a_supervisor_serves_are_refused_past_the_bound(pioneer, monkeypatch):
    import agents.processes.supervisor
    from agents.processes.supervisor import SupervisorAgent, SupervisorConfig
    from estimator.service import EstimatorCore
    from protocol.event_columns import EventColumns
    from protocol.keys import Robot
    from robot_sim import MarkovRobot
    from tests.support.fakebus import FakeNetwork

    monkeypatch.setattr(agents.processes.supervisor, "MAX_ROBOTS", 20)
    agent = SupervisorAgent(SupervisorConfig(None, min_events=0), FakeNetwork().bus(), pioneer)
    core = EstimatorCore(pioneer)
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(5)).run(500)
    core.ingest("r", EventColumns(np.arange(1, 501), states, events, np.zeros(500, dtype=np.int64)))
    template = core.messages(Robot("r"), 1, 0.0)["pi_tilde"]
    for k in range(200):
        robot = f"r{k}"
        payload = messages.encode("pi_tilde", {**template, "robot": robot})
        agent.handle(Sample(keys.estimate(robot, "pi_tilde"), payload), 1.0)
        agent.tick(1.0)
    assert len(agent.freshness) == 20 and len(agent.core.robots) == 20 and len(agent.tokens) == 20
    assert agent.diagnostics.counter.total(Reason.TOO_MANY_ROBOTS) == 180


def test_diagnostics_of_ten_times_the_robots_it_keeps_are_counted_in_bounded_memory():
    from protocol.diagnostics import OVERFLOW, DiagnosticCounter

    counter = DiagnosticCounter("estimator", max_robots=1000)
    for k in range(10_000):
        counter.count(f"x{k}", Reason.BAD_KEY, "d" * 10_000, float(k))
    assert len(counter.robots) == 1001 and counter.total() == 10_000
    assert counter.robots[OVERFLOW].counts[Reason.BAD_KEY] == 9000
    assert all(len(m["detail"]) <= 500 for m in counter.due(1e9))


def test_a_forged_head_far_ahead_is_forgotten_once_the_log_gives_nothing_past_it(pioneer, tmp_path):
    """A head says 10¹² events exist; the log, asked page after page, gives nothing past what was
    counted, and the generator's own heads say no more. The estimator stops believing it (and says
    so, on diagnostics and in the status), keeps counting, and saves no such head."""
    system = System(pioneer, tmp_path)
    system.step(1.0)
    forged = messages.encode("head", {"robot": "r1", "seq": 10**12, "t": 0.0, "state": "q0"})
    system.network.buses[0].publish(keys.event_head("r1"), forged)
    system.step(0.5)
    sequence = system.estimator.core.robots["r1"].sequence
    assert sequence.head_seq > sequence.last_seq + 1000  # believed at first: it could be a true outage
    system.step(20.0)
    assert sequence.head_seq <= system.logged() and sequence.last_seq == system.logged()
    assert system.estimator.diagnostics.counts["r1"].get(Reason.HEAD_NOT_IN_LOG, 0) >= 1
    assert system.latest(keys.estimate("r1", "status"), "status")["dropped_heads"] >= 1
    np.testing.assert_array_equal(
        system.estimator.core.robots["r1"].counts, log_counts(pioneer, tmp_path / "events" / "r1.events")
    )
