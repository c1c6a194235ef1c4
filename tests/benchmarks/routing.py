"""Benchmark of zenoh's routing of events on a wildcard subscription, with and without `Bus.expect`.

A shard of every robot subscribes to `lmid/*/events` and declares, for each of its 1000 robots, three
estimate publishers with their latest-estimate queryables and a liveliness token. zenoh routes a
sample whose key it has no resource for by matching the key against every resource declared: a walk
over the robots, per event, in the receiving session. `Bus.expect` declares each admitted robot's
event key, whose resource then keeps its route. The row puts the same events, 1 per message over
1000 robot keys, through a router to such a session twice, the keys undeclared (zenoh's default, the
baseline) and declared, and reports the receiving process's CPU per event and the share delivered.

    python -m tests.benchmarks.routing receive ENDPOINT MODE     (the receiving session, run by the row)
    python -m tests.benchmarks.routing send ENDPOINT             (the publisher, run by the row)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import zenoh

from agents.common.bus import ZenohBus
from agents.common.runtime import PARENT_ENV, ZenohSettings, client_config, follow_parent
from agents.deployment.children import Children, ProcessSpec
from protocol import keys, messages
from tests.benchmarks.harness import Measured, Row
from tests.benchmarks.shard import PLANT, cpu_s
from tests.integration.processes import LMID, TimedOut, free_endpoint
from tests.support.events import events_from

ROBOTS = 1000
EVENTS = 30_000
QUIET_S = 3.0  # the receiver stops this long after the last event it got


def robots() -> list[str]:
    return [f"b{k}" for k in range(ROBOTS)]


def receive(endpoint: str, mode: str) -> None:
    """Declare what a shard of ROBOTS robots declares, then take events until they stop coming; print
    the CPU they cost and how many came."""
    follow_parent()
    with zenoh.open(client_config(ZenohSettings((endpoint,), connect_timeout_s=30))) as session:
        bus = ZenohBus(session)
        for robot in robots():
            for kind in ("mu", "pi_tilde", "status"):
                bus.declare(keys.estimate(keys.Robot(robot), kind), latest=True)
            bus.token(keys.alive(robot, "estimator"))
            if mode == "expected":
                bus.expect(keys.events(robot))
        bus.subscribe("lmid/*/events", stream=True)
        print("ready", flush=True)
        got, cpu0 = 0, None
        while got < EVENTS:
            batch = bus.drain(4096)
            if not batch:
                sample = bus.poll(QUIET_S)
                if sample is None:
                    break
                batch = [sample]
            if cpu0 is None:
                cpu0 = cpu_s(os.getpid())
            got += len(batch)
        print(json.dumps({"got": got, "cpu_s": cpu_s(os.getpid()) - (cpu0 or 0.0)}), flush=True)
        bus.close()


def send(endpoint: str) -> None:
    """Put EVENTS pre-made events, one per message, round the robots' event keys."""
    follow_parent()
    names = robots()
    payloads = [messages.encode_many("event", [e]) for e in events_from(PLANT, "b0", np.random.default_rng(1), 10)]
    with zenoh.open(client_config(ZenohSettings((endpoint,), connect_timeout_s=30))) as session:
        block = zenoh.CongestionControl.BLOCK
        publishers = [session.declare_publisher(keys.events(r), congestion_control=block) for r in names]
        for k in range(EVENTS):
            publishers[k % ROBOTS].put(payloads[k % len(payloads)])
        time.sleep(1.0)  # not a synchronisation: lets the last batches leave before the session closes
        for publisher in publishers:
            publisher.undeclare()


def _round(endpoint: str, mode: str) -> dict:
    env = {**os.environ, PARENT_ENV: str(os.getpid())}
    module = [sys.executable, "-m", "tests.benchmarks.routing"]
    receiver = subprocess.Popen([*module, "receive", endpoint, mode], stdout=subprocess.PIPE, text=True, env=env)
    try:
        if receiver.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the receiving session did not start ({mode})")
        subprocess.run([*module, "send", endpoint], check=True, env=env, timeout=600)
        result: dict = json.loads(receiver.stdout.readline())
    finally:
        receiver.wait(60)
    if result["got"] < EVENTS:  # a cost per event of the events that came would hide the loss
        raise TimedOut(f"{mode}: the receiver got {result['got']} of {EVENTS} events, then none for {QUIET_S:g} s")
    return result


def routing_rows() -> list[Row]:
    with TemporaryDirectory() as folder:
        endpoint = free_endpoint()
        children = Children(Path(folder))
        try:
            children.start(ProcessSpec("router", (*LMID, "router", "--listen", endpoint)))
            plain, expected = _round(endpoint, "plain"), _round(endpoint, "expected")
        finally:
            children.stop()

    def per_event(result: dict) -> Measured:
        return Measured(result["cpu_s"] / result["got"], "s", f"{result['got']} events")

    return [
        Row(
            f"events on lmid/*/events beside {ROBOTS} robots' declared estimates: receiving CPU per event",
            per_event(expected),
            "the same, event keys not declared (zenoh's default)",
            per_event(plain),
            "cost reported",
            None,
        )
    ]


if __name__ == "__main__":
    {"receive": lambda: receive(sys.argv[2], sys.argv[3]), "send": lambda: send(sys.argv[2])}[sys.argv[1]]()
