"""Agents that survive anything on the wire: mutated payloads on every key each agent reads, and
malformed selectors on every queryable, over real zenoh. Afterwards every agent is alive (its
liveliness token stands), the estimator still counts, and the refusals are counted by reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np

from agents.common.runtime import ZenohSettings, open_bus
from protocol import inbound, keys, messages
from tests.integration.processes import free_endpoint, wait_until
from tests.integration.test_processes import Client
from tests.unit.test_protocol_wire import EXAMPLES

V = messages.SCHEMA_VERSION
PER_KEY = 150
STRANGE = [None, True, -1, 0, 2**63, 2**64 - 1, 1e308, -math.inf, "", "q99", "x" * 5000, [], {}, [[1, [2]]], b"\xff"]

# what each agent reads, with a valid payload of it to mutate
TARGETS = {
    "lmid/r1/events": ("estimator", "event"),
    "lmid/r1/events/head": ("estimator", "head"),
    "lmid/r1/policy": ("robot", "policy"),
    "lmid/r1/raw": ("eventgen", "raw"),
    "lmid/r1/raw/ack": ("robot", "raw_ack"),
    "lmid/r1/policy/active": ("eventgen", "policy_active"),
    "lmid/r1/estimate/pi_tilde": ("supervisor", "pi_tilde"),
    # a physics robot's generator (p1) reads its sensors and its commands
    **{f"lmid/p1/sensors/{name}": ("eventgen", name) for name in messages.SENSORS},
    "lmid/p1/raw": ("eventgen", "raw"),
}
QUERIES = [
    "lmid/r1/events/log?after=abc",
    "lmid/r1/events/log?after=-5;limit=10",
    "lmid/r1/events/log?limit=0",
    "lmid/r1/events/log?after=99999999999999999999999",
    "lmid/r1/events/log?after=1;after=2;limit=3",
    "lmid/r1/events/log?drop=table",
    "lmid/r1/events/log?" + "a" * 3000,
    "lmid/r1/events/log?after=\u0661",
    "lmid/*/events/log?after=0;limit=1",
    "lmid/**",
    "lmid/r1/plant?x=1",
    "lmid/*/plant",
    "lmid/r1/estimate/*?after=1",
]


def mutated(kind: str, rng: np.random.Generator, robot: str = "r1") -> bytes:
    valid = {"v": V, **EXAMPLES[kind], "robot": robot}
    payload = msgpack.packb(valid)
    choice = int(rng.integers(7))
    if choice == 0:
        at = int(rng.integers(len(payload)))
        return payload[:at] + bytes([int(rng.integers(256))]) + payload[at + 1 :]
    if choice == 1:
        return payload[: int(rng.integers(len(payload)))]
    if choice == 2:
        field = list(valid)[int(rng.integers(len(valid)))]
        return msgpack.packb({**valid, field: STRANGE[int(rng.integers(len(STRANGE)))]})
    if choice == 3:
        return b"\x91" * 3000 + b"\x90"  # nested far deeper than anything lmid sends
    if choice == 4:
        return msgpack.packb({**valid, "robot": "r2"})
    if choice == 5:
        return msgpack.packb([valid] * int(rng.integers(2, 50)))
    return bytes(rng.integers(0, 256, int(rng.integers(1, 300))).astype(np.uint8))


def test_every_agent_survives_mutated_payloads_and_malformed_queries(agents, tmp_path):
    endpoint = free_endpoint()
    connect = ("--connect", endpoint)
    agents.start("router", "router", "--listen", endpoint)
    agents.start("eventgen", "eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), *connect)
    physics = ("eventgen", "--id", "p1", "--sim", "physics", "--log-dir", str(tmp_path / "physics"), *connect)
    agents.start("physics-eventgen", *physics)
    agents.start("robot", "robot", "--id", "r1", "--rate-hz", "100", "--state-dir", str(tmp_path / "robots"), *connect)
    agents.start("estimator", "estimator", "--robots", "*", "--state-dir", str(tmp_path / "state"), *connect)
    agents.start("supervisor", "supervisor", "--robots", "*", *connect)
    rng = np.random.default_rng(20261216)
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=90)) as bus:  # a loaded machine starts slowly
        client = Client(bus)
        mu = keys.estimate("r1", "mu")
        bus.subscribe(mu)
        bus.subscribe("lmid/*/diagnostics/*")
        wait_until(lambda: (client.value(mu, "mu") or {}).get("n_events", 0) > 100, 60, "the estimator to count")
        wait_until(lambda: bus.alive(keys.alive("p1", "eventgen")), 60, "the physics generator")
        for key, (_, kind) in TARGETS.items():
            for _ in range(PER_KEY):
                bus.publish(key, mutated(kind, rng, keys.robot_of(key)))
        bus.publish("lmid/not a valid id/events/head", msgpack.packb({"v": V, **EXAMPLES["head"]}))
        for selector in QUERIES:
            bus.get(selector, timeout_s=2.0)
        seen: dict[str, dict[str, int]] = {}

        by_robot: dict[tuple[str, str], int] = {}

        def counted_everywhere() -> bool:
            client.pump()
            seen.clear()
            for sample_key, payload in list(client.latest.items()):
                if "/diagnostics/" in sample_key:
                    report = inbound.read(sample_key, payload)
                    by_robot[report.robot, report.agent] = sum(report.counts.values())
                    for reason, count in report.counts.items():
                        seen.setdefault(report.agent, {})[reason] = seen.get(report.agent, {}).get(reason, 0) + count
            physics = by_robot.get(("p1", "eventgen"), 0) >= len(messages.SENSORS) * PER_KEY // 3
            return physics and all(sum(seen.get(agent, {}).values()) >= PER_KEY // 3 for agent, _ in TARGETS.values())

        wait_until(counted_everywhere, 60, "every agent to count most refusals on diagnostics")
        for agent in ("robot", "eventgen", "estimator", "supervisor"):
            assert agents.processes[agent].poll() is None, f"{agent} died"
            assert bus.alive(keys.alive("r1", agent)), f"{agent}'s liveliness token is gone"
        assert agents.processes["physics-eventgen"].poll() is None and bus.alive(keys.alive("p1", "eventgen"))
        after = client.value(mu, "mu")["n_events"]
        wait_until(lambda: client.value(mu, "mu")["n_events"] > after + 100, 60, "the estimator to count on")
    for agent in ("estimator", "supervisor", "robot", "eventgen"):
        assert {"not_msgpack", "wrong_robot"} <= set(seen[agent]), (agent, seen)
    assert "bad_query" in seen["eventgen"] and "bad_key" in seen["estimator"]
    for agent in ("robot", "eventgen", "physics-eventgen", "estimator", "supervisor"):
        assert agents.stop(agent) == 0
