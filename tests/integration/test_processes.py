"""Real processes on loopback: nothing lost through kill -9, a late start and a router restart; clean shutdown."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np

from agents.common.runtime import ZenohSettings, open_bus
from estimator import checkpoint
from protocol import keys, messages
from protocol.plant_io import load_plant, plant_fingerprint
from robot_sim.eventlog import scan
from tests.integration.processes import LMID, child_env, free_endpoint, wait_until


class Client:
    """A test-side zenoh client that keeps the latest message of each key it subscribed to."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.latest: dict[str, bytes] = {}

    def pump(self) -> None:
        while (sample := self.bus.poll(0)) is not None:
            self.latest[sample.key] = sample.payload

    def value(self, key: str, kind: str):
        self.pump()
        return messages.decode(kind, self.latest[key]) if key in self.latest else None

    def head(self, robot: str) -> int:
        replies = self.bus.get(keys.event_head(robot), timeout_s=1.0)
        return max((messages.decode("head", s.payload)["seq"] for s in replies), default=0)


def log_counts(path: Path) -> np.ndarray:
    plant = load_plant("pioneer-2at")
    counts = np.zeros(plant.delta.shape, dtype=np.int64)
    for record in scan(path):
        if record.kind == "event":
            e = record.fields
            counts[plant.state_index[e["state"]], plant.event_index[e["event"]]] += 1
    return counts


def log_last_seq(path: Path) -> int:
    return max((r.fields.get("seq", r.fields.get("last", 0)) for r in scan(path) if r.kind != "policy"), default=0)


def test_nothing_lost_through_kill9_late_start_and_router_restart(agents, tmp_path):
    endpoint = free_endpoint()
    connect = ("--connect", endpoint)
    agents.start("router", "router", "--listen", endpoint)
    agents.start("eventgen", "eventgen", "--id", "r1", "--log-dir", str(tmp_path / "events"), *connect)
    agents.start("robot", "robot", "--id", "r1", "--rate-hz", "300", "--state-dir", str(tmp_path / "robots"), *connect)
    estimator = (
        "estimator",
        "--robots",
        "r1",
        "--state-dir",
        str(tmp_path / "state"),
        "--checkpoint-interval-s",
        "0.2",
        *connect,
    )
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=90)) as bus:  # a loaded machine starts slowly
        client = Client(bus)
        mu_key = keys.estimate("r1", "mu")
        bus.subscribe(mu_key)
        wait_until(lambda: client.head("r1") > 300, 30, "events before the estimator starts")  # a late start
        agents.start("estimator", *estimator)
        wait_until(lambda: (client.value(mu_key, "mu") or {}).get("n_events", 0) > 600, 30, "first estimates")

        agents.kill9("estimator")
        at_kill = client.head("r1")
        wait_until(lambda: client.head("r1") > at_kill + 300, 30, "events while the estimator is dead")
        agents.start("estimator", *estimator)

        agents.kill9("router")
        agents.start("router", "router", "--listen", endpoint)
        at_restart = wait_until(lambda: client.head("r1"), 30, "the client to reconnect through the new router")
        wait_until(lambda: client.head("r1") > at_restart + 300, 30, "events after the router restart")

        assert agents.stop("robot") == 0

        def caught_up() -> bool:  # the head is re-announced every 0.5 s, so this settles
            return (client.value(mu_key, "mu") or {}).get("n_events") == client.head("r1") > 0

        wait_until(caught_up, 30, "the estimator to count every event")
    assert agents.stop("estimator") == 0
    assert agents.stop("eventgen") == 0
    plant = load_plant("pioneer-2at")
    saved = checkpoint.load(tmp_path / "state" / "estimator-pioneer-2at.ckpt", plant, plant_fingerprint(plant))
    track = saved["robots"]["r1"]
    counted = sum(np.array(v, dtype=np.int64).reshape(17, 22) for v in track["by_version"].values())
    np.testing.assert_array_equal(counted, log_counts(tmp_path / "events" / "r1.events"))
    assert track["last_seq"] == log_last_seq(tmp_path / "events" / "r1.events") > 1000


def test_up_runs_everything_and_stops_cleanly_leaving_no_process_behind(tmp_path):
    """Every agent for 3 robots counts and supervises, the supervisor with `--explore` as `up` was asked;
    SIGTERM stops them all, agents first, exit 0."""
    endpoint = free_endpoint()
    argv = (*LMID, "up", "--robots", "3", "--listen", endpoint, "--state-dir", str(tmp_path / "s"), "--explore")
    up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env())
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=60)) as bus:
        client = Client(bus)
        bus.subscribe("lmid/*/estimate/mu")
        bus.subscribe("lmid/*/policy/active")

        def counting_and_supervised() -> bool:
            mus = [client.value(keys.estimate(r, "mu"), "mu") for r in ("r1", "r2", "r3")]
            acks = [client.value(keys.policy_active(r), "policy_active") for r in ("r1", "r2", "r3")]
            return all(m and m["n_events"] > 100 for m in mus) and all(acks)

        wait_until(counting_and_supervised, 120, "every robot to be counted and under a policy")
    commands = [Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") for pid in children_of(up.pid)]
    supervisor = next(c for c in commands if b"supervisor" in c)
    assert supervisor[supervisor.index(b"--explore") + 1 : supervisor.index(b"--explore") + 3] == [
        b"--explore-budget",
        b"0.05",
    ]
    up.terminate()
    output, _ = up.communicate(timeout=60)
    assert up.returncode == 0, output
    assert "events counted over 3 robot(s)" in output and "problem" not in output
    counted = int(output.split(" events counted")[0].rsplit(" ", 1)[-1])
    assert counted > 300
    logs = sorted(p.name for p in (tmp_path / "s" / "logs").iterdir())
    assert logs == ["estimator.log", "eventgen-1.log", "pool.log", "robot-1.log", "router.log", "supervisor.log"]
    assert children_of(up.pid) == []  # every child of up is gone


def test_up_runs_the_physics_robot_end_to_end(tmp_path, pioneer):
    """`lmid up --sim physics` until the estimator has counted 25 of the robot's events, then Ctrl-C.

    It used to run a fixed 10 s of wall clock. How much of that six Python processes spend starting
    on two cores depends on what else runs (with two busy processes beside them, most of it), so the
    test now waits for what it asserts, for at most a minute; at 50× the robot makes about 12 events
    per wall second once running. It stops `up` at 25 counted and asks `up` for at least 20, which
    leaves `up`'s own view (a subscriber like the test) a few events behind the test's.
    """
    import signal

    from robot_sim.eventlog import scan

    endpoint = free_endpoint()
    state = tmp_path / "s"
    argv = (*LMID, "up", "--sim", "physics", "--robots", "1", "--speed", "50", "--duration-s", "90")
    up = subprocess.Popen(
        (*argv, "--listen", endpoint, "--state-dir", str(state)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=child_env(),
    )
    try:
        with open_bus(
            ZenohSettings((endpoint,), connect_timeout_s=90)
        ) as bus:  # up may take a while to start its router
            bus.subscribe(keys.estimate("r1", "mu"))
            client = Client(bus)

            def counted_by_the_estimator() -> int:
                mu = client.value(keys.estimate("r1", "mu"), "mu")
                return 0 if mu is None else int(mu["n_events"])

            wait_until(lambda: counted_by_the_estimator() >= 25, 60, "the estimator to count 25 events")
        up.send_signal(signal.SIGINT)
        output, _ = up.communicate(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, output
    counted = int(output.split(" events counted")[0].rsplit(" ", 1)[-1])
    events = [r.fields for r in scan(state / "events" / "r1.events") if r.kind == "event"]
    assert counted >= 20 and len(events) >= counted
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    current = pioneer.state_names[pioneer.initial]
    for e in events:  # the C/D generator's events form one DFSA path
        assert e["state"] == current
        current = pioneer.state_names[pioneer.delta[pioneer.state_index[current], pioneer.event_index[e["event"]]]]
    assert children_of(up.pid) == []


def children_of(up_pid: int) -> list[int]:
    """Processes that `lmid up` with this pid started (they carry LMID_PARENT_PID) and that still run."""
    marker = f"LMID_PARENT_PID={up_pid}".encode()
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                environ = Path(f"/proc/{entry}/environ").read_bytes()
            except OSError:
                continue
            if marker in environ.split(b"\0"):
                found.append(int(entry))
    return found
