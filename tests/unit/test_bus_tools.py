"""`lmid topics`, `echo` and `hz` through the in-memory bus, on a clock the test moves."""

from __future__ import annotations

import io
import json
import math

import pytest

from agents.common.bus import Sample
from agents.common.runtime import StopFlag
from agents.tools import echo, hz, topics
from agents.tools.traffic import PUBLISHERS, Gaps, Traffic, publisher_of
from protocol import keys, messages
from protocol.errors import InputError
from tests.support.events import events_from
from tests.support.fakebus import FakeNetwork


class World:
    """A clock that moves `step_s` at each reading and publishes what is scheduled up to the new time."""

    def __init__(self, bus, step_s: float = 0.01) -> None:
        self.bus, self.step_s, self.now = bus, step_s, 0.0
        self.schedule: list[tuple[float, str, bytes]] = []

    def at(self, t: float, key: str, payload: bytes) -> None:
        self.schedule.append((t, key, payload))
        self.schedule.sort(key=lambda item: item[0])

    def __call__(self) -> float:
        self.now += self.step_s
        while self.schedule and self.schedule[0][0] <= self.now:
            _, key, payload = self.schedule.pop(0)
            self.bus.publish(key, payload)
        return self.now


def mu_payload(robot: str, seq: int) -> bytes:
    fields = {"robot": robot, "plant": "p", "seq": seq, "t": 0.0, "states": ["a"], "mu": [0.5]}
    return messages.encode("mu", {**fields, "mu_supervised": [0.5], "policy": 0, "n_events": seq})


def test_gaps_give_the_rate_and_the_spread_of_the_last_window():
    gaps = Gaps(window=4)
    for t in (0.0, 0.1, 0.3, 0.4, 0.5, 0.7):  # gaps 0.1 0.2 0.1 0.1 0.2: the window keeps the last four
        gaps.observe(t)
    summary = gaps.summary()
    assert summary["window"] == 4 and summary["messages"] == 6
    assert summary["rate_hz"] == pytest.approx(1 / 0.15)
    assert (summary["min_s"], summary["max_s"]) == pytest.approx((0.1, 0.2))
    assert summary["std_dev_s"] == pytest.approx(math.sqrt(((0.05**2) * 4) / 4))


def test_a_flood_of_keys_past_the_bound_is_counted_not_kept():
    traffic = Traffic(window=10, max_keys=100)
    for k in range(1000):  # 10× the bound
        traffic.observe(f"lmid/r{k}/events", float(k))
    assert len(traffic.keys) == 100 and traffic.dropped_keys == 900
    long = Gaps(window=10)
    for k in range(100):
        long.observe(float(k))
    assert len(long.recent) == 10


def test_every_kind_names_its_publisher():
    for kind, agent in PUBLISHERS.items():
        assert publisher_of(f"lmid/r1/{kind}") == agent
    assert publisher_of("lmid/r1/sensors/laser") == "robot"
    assert publisher_of("lmid/r1/diagnostics/estimator") == "estimator"
    assert publisher_of("lmid/fleet/estimate/pioneer-2at/mu") == "pool"
    assert publisher_of("elsewhere/r1/events") is None


def test_echo_prints_every_event_of_an_array_and_says_what_it_refused(pioneer, rng):
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source)
    world.at(0.05, keys.events("r1"), messages.encode_array("event", events_from(pioneer, "r1", rng, 3)))
    world.at(0.10, keys.events("r1"), b"\xc1 not msgpack")
    world.at(0.15, keys.estimate(keys.Robot("r1"), "mu"), mu_payload("r1", 7))
    out, errors = io.StringIO(), io.StringIO()
    config = echo.EchoConfig("lmid/r1/**", timeout_s=1.0)
    code = echo.run(config, bus, StopFlag(), echo.Printer(out, errors), clock=world)
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    assert code == 0
    assert [line["kind"] for line in lines] == ["event", "event", "event", "mu"]
    assert [line["seq"] for line in lines] == [1, 2, 3, 7]
    assert "refused a message on lmid/r1/events" in errors.getvalue()


def test_echo_count_stops_at_exactly_n_lines_and_nothing_is_exit_1(pioneer, rng):
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source)
    world.at(0.05, keys.events("r1"), messages.encode_array("event", events_from(pioneer, "r1", rng, 50)))
    out = io.StringIO()
    code = echo.run(echo.EchoConfig("lmid/r1/events", count=7), bus, StopFlag(), echo.Printer(out, out, 7), world)
    assert code == 0 and len(out.getvalue().splitlines()) == 7
    quiet = echo.run(echo.EchoConfig("lmid/r2/events", timeout_s=0.5), bus, StopFlag(), echo.Printer(out, out), world)
    assert quiet == 1


@pytest.mark.parametrize("expr", ["r1/events", "lmid", "lmid//events", "lmid/r 1/events", "/lmid/r1"])
def test_echo_refuses_what_is_not_an_lmid_key_expression(expr):
    with pytest.raises(InputError, match="lmid"):
        echo.EchoConfig(expr)


def test_hz_reports_the_rate_it_hears():
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source, step_s=0.005)
    for k in range(1, 101):  # 20 Hz for 5 s
        world.at(k * 0.05, keys.estimate(keys.Robot("r1"), "mu"), mu_payload("r1", k))
    out = io.StringIO()
    code = hz.run(hz.HzConfig("lmid/*/estimate/mu", duration_s=5.2, json=True), bus, StopFlag(), out, world)
    reports = [json.loads(line) for line in out.getvalue().splitlines()]
    assert code == 0 and len(reports) >= 5  # once a simulated second, and once at the end
    assert reports[-1]["messages"] == 100
    assert reports[-1]["rate_hz"] == pytest.approx(20.0, rel=0.05)


def test_topics_lists_each_key_with_its_publisher_and_whether_it_is_alive():
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    source.token(keys.alive("r1", "estimator"))
    world = World(source)
    for k in range(1, 11):
        world.at(k * 0.1, keys.estimate(keys.Robot("r1"), "mu"), mu_payload("r1", k))
        world.at(k * 0.1, keys.estimate(keys.Robot("r2"), "mu"), mu_payload("r2", k))
    rows = {row["key"]: row for row in topics.run(topics.TopicsConfig(duration_s=1.5), bus, StopFlag(), world)}
    r1, r2 = rows["lmid/r1/estimate/mu"], rows["lmid/r2/estimate/mu"]
    assert r1["kind"] == "mu" and r1["publisher"] == "estimator" and r1["messages"] == 10
    assert r1["publisher_alive"] is True and r2["publisher_alive"] is False
    assert r1["rate_hz"] == pytest.approx(10.0, rel=0.1)
    assert "lmid/r1/estimate/mu" in topics.table(list(rows.values()))


def test_echo_and_hz_read_a_robots_events_out_of_its_generators_batch(pioneer, rng):
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source)
    for k in range(1, 21):  # a batching generator: every 0.05 s one message for both of its robots
        entries = {
            r: messages.encode_array("event", events_from(pioneer, r, rng, 2, start_seq=2 * k - 1))
            for r in ("r1", "r2")
        }
        batch = messages.encode("event_batch", {"gen": "g1", "t": 0.0, "robots": entries})
        world.at(k * 0.05, keys.generator_events("g1"), batch)
    world.at(1.2, keys.generator_events("g1"), b"\xc1")  # a batch refused whole: named, not fatal
    out, errors = io.StringIO(), io.StringIO()
    echo.run(
        echo.EchoConfig("lmid/r1/events", timeout_s=0.5),
        bus,
        StopFlag(),
        echo.Printer(out, errors),
        world,
    )
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [line["seq"] for line in lines] == list(range(1, 41)) and {line["robot"] for line in lines} == {"r1"}
    assert {line["key"] for line in lines} == {"lmid/r1/events"} and "lmid/eventgen/g1/events" in errors.getvalue()
    world2 = World(source, step_s=0.005)
    for k in range(1, 41):
        entries = {"r2": messages.encode_array("event", events_from(pioneer, "r2", rng, 1, start_seq=k))}
        world2.at(
            k * 0.05,
            keys.generator_events("g1"),
            messages.encode("event_batch", {"gen": "g1", "t": 0.0, "robots": entries}),
        )
    report = io.StringIO()
    hz.run(hz.HzConfig("lmid/r2/events", duration_s=2.1, json=True), network.bus(), StopFlag(), report, world2)
    last = json.loads(report.getvalue().splitlines()[-1])
    assert last["messages"] == 40 and last["rate_hz"] == pytest.approx(20.0, rel=0.05)


def batch_of(pioneer, rng, robots: tuple[str, ...], seq: int) -> bytes:
    entries = {r: messages.encode_array("event", events_from(pioneer, r, rng, 1, start_seq=seq)) for r in robots}
    return messages.encode("event_batch", {"gen": "g1", "t": 0.0, "robots": entries})


def test_echo_times_out_on_a_quiet_key_while_other_robots_batches_flow(pioneer, rng):
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source)
    for k in range(1, 200):  # r2's events every 10 ms for 2 s: nothing for r1
        world.at(k * 0.01, keys.generator_events("g1"), batch_of(pioneer, rng, ("r2",), k))
    out = io.StringIO()
    code = echo.run(echo.EchoConfig("lmid/r1/events", timeout_s=0.5), bus, StopFlag(), echo.Printer(out, out), world)
    assert code == 1 and out.getvalue() == "" and world.now < 0.7


def test_a_batch_is_taken_once_and_its_own_key_asks_for_all_its_robots(pioneer, rng):
    assert echo.subscriptions("lmid/**") == ["lmid/**"]  # it takes the batches already: twice would print twice
    assert echo.subscriptions("lmid/eventgen/*/events") == ["lmid/eventgen/*/events"]
    assert echo.subscriptions("lmid/r1/events") == ["lmid/r1/events", "lmid/eventgen/*/**"]
    batch = Sample(keys.generator_events("g1"), batch_of(pioneer, rng, ("r1", "r2"), 1))
    assert [s.key for s in echo.wanted("lmid/eventgen/g1/events", batch)] == ["lmid/r1/events", "lmid/r2/events"]
    assert [s.key for s in echo.wanted("lmid/r2/events", batch)] == ["lmid/r2/events"]


@pytest.mark.parametrize(
    ("expr", "error"),
    [("lmid/**/**", "write '\\*\\*/\\*\\*' as"), ("lmid/**/*", "as '\\*/\\*\\*'"), ("lmid/r1/$*", "written '\\*'"),
     ("lmid//r1", "empty chunk"), ("lmid/r1/events/", "empty chunk")],
)  # fmt: skip
def test_a_key_expression_zenoh_would_refuse_is_refused_first_in_words(expr, error):
    with pytest.raises(InputError, match=error):
        echo.EchoConfig(expr)


def test_hz_says_when_a_key_went_quiet_instead_of_its_last_rate():
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source, step_s=0.005)
    for k in range(1, 41):  # 20 Hz for 2 s, then nothing for 3 s
        world.at(k * 0.05, keys.estimate(keys.Robot("r1"), "mu"), mu_payload("r1", k))
    out = io.StringIO()
    hz.run(hz.HzConfig("lmid/r1/estimate/mu", duration_s=5.0, json=True), bus, StopFlag(), out, world)
    reports = [json.loads(line) for line in out.getvalue().splitlines()]
    assert reports[1]["rate_hz"] == pytest.approx(20.0, rel=0.1)
    assert reports[-1]["rate_hz"] is None and reports[-1]["quiet_s"] > 2.5 and reports[-1]["messages"] == 40


def test_topics_lists_a_quiet_key_its_publisher_keeps_a_latest_value_of():
    network = FakeNetwork()
    bus, supervisor = network.bus(), network.bus()
    policy = {"robot": "r1", "version": 3, "t": 0.0, "disabled": [], "based_on": 10}
    supervisor.publish(keys.policy("r1"), messages.encode("policy", policy), latest=True)  # before topics listens
    rows = {row["key"]: row for row in topics.run(topics.TopicsConfig(duration_s=0.5), bus, StopFlag(), World(bus))}
    row = rows["lmid/r1/policy"]
    assert row["messages"] == 0 and row["last_seen_s"] is None and row["publisher"] == "supervisor"
    assert row["publisher_alive"] is False  # no supervisor token: a kept value of a publisher gone
    assert "kept" in topics.table(list(rows.values()))


def test_hz_ending_on_a_report_does_not_print_it_twice():
    """A run that ends right after its once-a-second report printed the same report again."""
    network = FakeNetwork()
    bus, source = network.bus(), network.bus()
    world = World(source, step_s=0.005)
    for k in range(1, 41):
        world.at(k * 0.05, keys.estimate(keys.Robot("r1"), "mu"), mu_payload("r1", k))
    out = io.StringIO()
    hz.run(hz.HzConfig("lmid/r1/estimate/mu", duration_s=2.05), bus, StopFlag(), out, world)
    lines = out.getvalue().splitlines()
    reports = [line for line in lines if line.startswith("lmid/r1")]
    assert len(reports) == 2, lines  # at 1 s and at 2 s; the end, 0.05 s later, adds nothing
