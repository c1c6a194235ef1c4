"""Two hosts in network namespaces, each with its own router, peered over a veth pair, deployed with
`lmid deploy` and `lmid launch` (mutual TLS, usrpwd, default-deny access control):

- the robot host runs 4 robots at 200 events/s and their event generators; the edge host the
  estimator, the pool and the supervisor;
- the loop works across the hosts: estimates flow, and a scenario that moves the optimum has its
  policy swapped onto the robots;
- a 30 s cut of the link (`ip link set ... down`) loses no event: afterwards the estimator's counts
  equal the logs entry by entry; the catch-up time is measured, and a policy swap follows the heal;
- a rogue client is refused without a certificate, with another CA's, with a wrong password; with a
  robot's identity or an observer's, none of its forbidden puts reaches an honest subscriber;
- 3 estimator shards × 16 robots on both hosts: the pool's fleet counts equal the sum of the logs.

They need root and `ip`; where either is missing they fail, in one line that names it.
Figures are printed (`pytest -s tests/integration/test_multihost.py`).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from agents.deployment.deploy import make_certs, render
from protocol.fleet import load_fleet
from protocol.plant_io import load_plant
from robot_sim.eventlog import scan
from tests.integration.processes import child_env, wait_until

ROOT = Path(__file__).resolve().parents[2]
PLANT = load_plant("pioneer-2at")
INTO_Q16 = {("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")}
RATE_HZ = 200
SWAP_STEP = 9000  # r4's own q16 step: after the cut begins, so its swap can only follow the heal
CUT_S = 30.0
pytestmark = pytest.mark.timeout(400)


def require_root_and_ip() -> None:
    missing = [what for what, ok in (("root", os.geteuid() == 0), ("the ip command", shutil.which("ip"))) if not ok]
    if missing:
        pytest.fail(f"the multi-host tests need {' and '.join(missing)} (network namespaces)", pytrace=False)


class Hosts:
    """Two network namespaces joined by a veth pair: "robots" and "edge"."""

    def __init__(self) -> None:
        tag = os.getpid() % 100_000
        self.ns = {"robots": f"lmid-r{tag}", "edge": f"lmid-e{tag}"}
        self.veth = {"robots": f"lmr{tag}", "edge": f"lme{tag}"}
        subnet = f"10.213.{tag % 250 + 1}"
        self.address = {"robots": f"{subnet}.1", "edge": f"{subnet}.2"}

    def ip(self, *argv: str) -> None:
        result = subprocess.run(["ip", *argv], capture_output=True, text=True, timeout=30)
        if result.returncode != 0:
            raise AssertionError(f"ip {' '.join(argv)}: {result.stderr.strip()}")

    def create(self) -> None:
        for ns in self.ns.values():
            self.ip("netns", "add", ns)
        self.ip("link", "add", self.veth["robots"], "type", "veth", "peer", "name", self.veth["edge"])
        for host, ns in self.ns.items():
            self.ip("link", "set", self.veth[host], "netns", ns)
            self.ip("-n", ns, "addr", "add", f"{self.address[host]}/24", "dev", self.veth[host])
            self.ip("-n", ns, "link", "set", self.veth[host], "up")
            self.ip("-n", ns, "link", "set", "lo", "up")

    def remove(self) -> None:
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)

    def cut(self) -> None:
        self.ip("-n", self.ns["edge"], "link", "set", self.veth["edge"], "down")

    def heal(self) -> None:
        self.ip("-n", self.ns["edge"], "link", "set", self.veth["edge"], "up")

    def run(self, host: str, *argv: str, **kwargs) -> subprocess.Popen:
        """`ip netns exec` runs the command in its own process (an exec, no fork): it dies with this test."""
        return subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], cwd=ROOT, env=child_env(), **kwargs)


@pytest.fixture(scope="module")
def hosts() -> Iterator[Hosts]:
    require_root_and_ip()
    made = Hosts()
    made.remove()  # a namespace left by a killed run of this very pid
    try:
        made.create()
        yield made
    finally:
        made.remove()


class Deployment:
    """A fleet deployed on both hosts with `lmid launch`, an honest observer probe on the edge host."""

    def __init__(self, hosts: Hosts, folder: Path, fleet: dict) -> None:
        self.hosts, self.folder = hosts, folder
        self.fleet_file = folder / "fleet.yaml"
        self.fleet_file.write_text(yaml.safe_dump(fleet))
        self.fleet = load_fleet(self.fleet_file)
        self.deploy = folder / "deploy"
        make_certs(self.fleet, self.deploy)
        render(self.fleet, self.deploy, self.deploy, self.deploy.resolve(), "lmid")
        self.launches: dict[str, subprocess.Popen] = {}
        self.probe: subprocess.Popen | None = None
        self.stopped: list[int] = []

    def start(self) -> None:
        for host in ("robots", "edge"):
            with open(self.folder / f"launch-{host}.log", "wb") as log:
                argv = ("launch", str(self.fleet_file), "--host", host, "--deploy-dir", str(self.deploy))
                self.launches[host] = self.hosts.run(
                    host, sys.executable, "-m", "agents.cli", *argv, stdout=log, stderr=subprocess.STDOUT,
                    start_new_session=True,
                )  # fmt: skip
        probe = ("-m", "tests.integration.netclient", "probe", str(self.deploy / "observer-probe.json5"))
        self.probe = self.hosts.run(
            "edge", sys.executable, *probe, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert json.loads(self.probe.stdout.readline()).get("ready"), "the probe did not connect"

    def state(self) -> dict:
        return self.ask("state")

    def ask(self, command: str):
        self.probe.stdin.write(command + "\n")
        self.probe.stdin.flush()
        return json.loads(self.probe.stdout.readline())

    def log(self, robot: str) -> Path:
        return self.fleet.host(self.fleet.robot(robot).host).state_dir / "events" / f"{robot}.events"

    def robot_processes(self) -> list[int]:
        """The pids of the robot processes `launch` started on the robot host (not their generators)."""
        parent = self.launches["robots"].pid
        found = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
                argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
            except (OSError, IndexError, ValueError):
                continue
            if ppid == parent and b"robot" in argv[3:4]:
                found.append(int(stat.parent.name))
        return found

    def pause_robots(self) -> None:
        """SIGSTOP the robots, so the logs stop growing and the counts can be compared entry by entry."""
        self.stopped = self.robot_processes()
        assert self.stopped, "no robot process found under the robot host's launch"
        for pid in self.stopped:
            os.kill(pid, signal.SIGSTOP)

    def resume_robots(self) -> None:
        for pid in self.stopped:
            os.kill(pid, signal.SIGCONT)
        self.stopped = []

    def stop(self) -> dict[str, int]:
        self.resume_robots()
        codes = {}
        if self.probe is not None:
            self.probe.stdin.close()
            codes["probe"] = self.probe.wait(20)
        for host, launch in self.launches.items():
            launch.send_signal(signal.SIGTERM)
            try:
                codes[host] = launch.wait(40)
            except subprocess.TimeoutExpired:
                launch.kill()
                codes[host] = launch.wait()
        return codes


def host_entry(hosts: Hosts, name: str, folder: Path, port: int, **more) -> dict:
    return {"name": name, "listen": [f"tls/{hosts.address[name]}:{port}"], "state_dir": str(folder / name), **more}


def log_counts(path: Path) -> tuple[np.ndarray, int, int]:
    """Counts per (state, event) of a robot's log, its number of events, and its declared gaps."""
    counts = np.zeros(PLANT.delta.shape, dtype=np.int64)
    events = gaps = 0
    for record in scan(path):
        if record.kind == "event":
            e = record.fields
            counts[PLANT.state_index[e["state"]], PLANT.event_index[e["event"]]] += 1
            events += 1
        gaps += record.kind == "gap"
    return counts, events, gaps


def logged_by(path: Path, *moments: float) -> tuple[int, ...]:
    """The last seq a log held at each moment (events carry their generator's time)."""
    seqs = [(r.fields["t"], r.fields["seq"]) for r in scan(path) if r.kind == "event"]
    return tuple(max((s for t, s in seqs if t <= moment), default=0) for moment in moments)


def log_seq(path: Path) -> int:
    return max((r.fields["seq"] for r in scan(path) if r.kind == "event"), default=0)


def settle(deployment: Deployment, robots: list[str] | tuple[str, ...]) -> tuple[dict, dict]:
    """With the robots paused: wait until each robot's estimate counts every event of its log (the
    logs stop growing once the reports in flight are logged); the probe's state and the logs' counts."""
    found: dict = {}

    def counted() -> bool:
        found.update({r: log_counts(deployment.log(r)) for r in robots})
        found["state"] = deployment.state()
        return all(found["state"]["pi_tilde"].get(r, {}).get("n_events") == found[r][1] for r in robots)

    def short() -> str:
        counts = {r: (found["state"]["pi_tilde"].get(r, {}).get("n_events"), found[r][1]) for r in robots}
        return f"(estimate, log) events where they differ: { ({r: c for r, c in counts.items() if c[0] != c[1]}) }"

    wait_until(counted, 60, "the estimates to count every logged event", poll_s=0.3, explain=short)
    state = found.pop("state")
    return state, found


def scenario(folder: Path, name: str, start: int) -> str:
    path = folder / f"{name}.yaml"
    change = {"from": "q16", "event": "X", "kind": "step", "start": start, "to": 0.85, "compensate": "s"}
    path.write_text(yaml.safe_dump({"changes": [change]}))
    return str(path)


@pytest.fixture(scope="class")
def loop(hosts, tmp_path_factory) -> Iterator[Deployment]:
    folder = tmp_path_factory.mktemp("two-hosts")
    at_once, later = scenario(folder, "q16-now", 0), scenario(folder, "q16-later", SWAP_STEP)
    robots = [{"id": f"r{k}", "host": "robots", "rate_hz": RATE_HZ, "scenario": at_once} for k in (1, 2, 3)]
    robots.append({"id": "r4", "host": "robots", "rate_hz": RATE_HZ, "scenario": later})
    fleet = {
        "fleet": "two-hosts",
        "usrpwd": True,
        "hosts": [
            host_entry(hosts, "robots", folder, 7447, connect=["edge"], robots_per_process=3),
            host_entry(hosts, "edge", folder, 7447),
        ],
        "robots": robots,
        "estimators": [{"name": "edge", "host": "edge", "robots": ["r1", "r2", "r3", "r4"]}],
        "supervisor": {"host": "edge", "min_events": 2000},
        "pool": {"host": "edge"},
        "observers": [{"name": "probe", "host": "edge"}, {"name": "ops", "host": "edge"}],
    }
    deployment = Deployment(hosts, folder, fleet)
    try:
        deployment.start()
        yield deployment
    finally:
        print("stopped:", deployment.stop())
        for log in sorted(folder.glob("**/*.log")):
            print(f"--- {log.relative_to(folder)}\n{log.read_text(errors='replace')[-1500:]}")


def heard(state: dict, robot: str, logged: tuple[int, ...]) -> str:
    """What the probe heard of a robot the estimator has not caught up with: enough to tell a stalled
    replay (its head ahead, `behind_s` growing, the estimator's diagnostics) from a silent link."""
    return (
        f"logged by the cut and the heal {logged}; μ counts {state['mu'].get(robot)}; head {state['head'].get(robot)}; "
        f"status behind_s, dropped heads {state['behind'].get(robot)}; the estimator said {state['said'].get(robot)}"
    )


def swapped(state: dict, robot: str, after: float = 0.0) -> bool:
    active = state["active"].get(robot)
    return bool(active) and {tuple(p) for p in active[1]} >= INTO_Q16 and active[2] > after


class TestTwoHosts:
    def test_a_30s_partition_loses_no_event_and_swaps_resume(self, loop, hosts):
        # the first test of the class, so that load before it cannot run r4 to its step: cut once r4 is
        # at most 6000 events (30 s, the cut's length) short of its step, so the step falls before the heal
        head = wait_until(
            lambda: loop.state()["head"].get("r4", [0])[0] >= SWAP_STEP - 6000 and log_seq(loop.log("r4")), 180, "r4"
        )
        if head >= SWAP_STEP - 500:
            pytest.fail(f"r4 is at event {head} before the cut: too close to its scenario step at {SWAP_STEP}")
        robots = ("r1", "r2", "r3", "r4")
        hosts.cut()
        cut_at = time.time()
        time.sleep(CUT_S)  # the partition itself, not a synchronisation
        hosts.heal()
        healed_at = time.time()
        logged = {r: logged_by(loop.log(r), cut_at, healed_at) for r in robots}  # the last seqs at the cut and heal
        in_step = {}
        for robot in robots:  # when the estimator, as the probe heard it, had counted what was logged by the heal
            when = wait_until(lambda r=robot: loop.ask(f"counted {r} {logged[r][1]} {healed_at}"), 90,
                              f"the estimator to count what {robot} logged before the heal", poll_s=0.2,
                              explain=lambda r=robot: heard(loop.state(), r, logged[r]))  # fmt: skip
            in_step[robot] = when - healed_at
        link_back = min(wait_until(lambda r=r: loop.ask(f"head {r} {healed_at}"), 30, "heads") for r in robots)
        swap_at = wait_until(lambda: swapped(s := loop.state(), "r4", after=healed_at) and s["active"]["r4"][2], 90,
                             "r4's swap after the heal")  # fmt: skip
        loop.pause_robots()
        try:
            state, final = settle(loop, robots)
            for robot in robots:
                counts, events, gaps = final[robot]
                assert gaps == 0 and log_seq(loop.log(robot)) == events, f"{robot}'s log has gaps"
                np.testing.assert_array_equal(np.array(state["pi_tilde"][robot]["counts"]), counts)
                assert state["gaps"][robot] == 0
        finally:
            loop.resume_robots()
        during = sum(heal - cut for cut, heal in logged.values())
        print(f"\npartition {CUT_S:g} s at {RATE_HZ} ev/s/robot: {during} events logged during the cut, 0 lost; "
              f"first head across {link_back - healed_at:.2f} s after the heal; every robot back in step after "
              f"{max(in_step.values()):.2f} s ({', '.join(f'{r} {t:.2f}' for r, t in in_step.items())}); "
              f"r4's policy swapped {swap_at - healed_at:.2f} s after the heal")  # fmt: skip

    def test_estimates_flow_and_the_optimum_is_swapped_onto_the_robots(self, loop):
        robots = ("r1", "r2", "r3", "r4")
        seen: dict = {}

        def all_swapped() -> dict | bool:
            seen.update(loop.state())
            return all(swapped(seen, r) for r in robots) and dict(seen)

        def explain() -> str:
            heard = {r: (seen["mu"].get(r), p.get("n_events"), p.get("heard")) for r, p in seen["pi_tilde"].items()}
            return (
                f"policies acknowledged: {seen['active']}; published: {seen['policy']}; "
                f"(μ events, Π̃ events, Π̃ messages heard) per robot: {heard}"
            )

        state = wait_until(all_swapped, 120, "the swaps", explain=explain)
        assert all(state["mu"].get(r, 0) >= 2000 for r in robots)
        assert state["fleet"]["pioneer-2at"]["n_events"] > 0
        print(f"\nswap: policy {[state['active'][r][0] for r in robots]} acknowledged by r1-r4")

    def test_a_rogue_client_is_refused_and_nothing_forbidden_is_delivered(self, loop, hosts):
        plan, attempts = self._plan(loop)
        rogue = hosts.run("edge", sys.executable, "-m", "tests.integration.netclient", "attack", str(plan),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        out, err = rogue.communicate(timeout=120)
        assert rogue.returncode == 0, err[-2000:]
        results = {r["name"]: r for r in json.loads(out)}
        for name in ("no certificate", "another CA's certificate", "a wrong password"):
            assert not results[name]["connected"], f"{name}: the rogue connected"
        as_robot, as_observer = results["as robot r1,r2,r3"], results["as an observer"]
        assert as_robot["connected"] and as_observer["connected"]
        ended = max(as_robot["ended_at"], as_observer["ended_at"])

        def settled(state: dict) -> bool:  # the allowed control went through, and every robot's head moved on
            control = state["rogue"].get("attack-robot", {}).get("lmid/r1/sensors/odometry", 0)
            heads = [state["head"].get(r, [0, 0])[1] for r in ("r1", "r2", "r3", "r4")]
            return control == attempts["control"] and min(heads) > ended + 1.0

        state = wait_until(lambda: (s := loop.state()) and settled(s) and s, 60, "the rogue's puts to settle")
        delivered = {tag: dict(keys) for tag, keys in state["rogue"].items()}
        print("\nattack | attempts | delivered")
        for name in ("no certificate", "another CA's certificate", "a wrong password"):
            print(f"connect with {name} | 1 | refused: {results[name]['error'][:80]}")
        for tag, who in (("attack-robot", "robot r1,r2,r3"), ("attack-observer", "observer")):
            for key, _ in attempts[tag]:
                print(f"as {who}: put {key} | {attempts['repeat']} | {delivered.get(tag, {}).get(key, 0)}")
        print(f"as robot r1,r2,r3: subscribe r4's batches for 2 s | - | {as_robot['heard']} samples heard")
        forbidden = {k: n for tag in delivered for k, n in delivered[tag].items() if k != "lmid/r1/sensors/odometry"}
        assert forbidden == {}, f"forbidden puts were delivered: {forbidden}"
        assert as_robot["heard"] == 0, "a robot's identity read another robot's events"
        assert all(v[0] < 1_000_000 for v in state["active"].values()), "a robot obeyed the rogue's policy"

    def _plan(self, loop: Deployment) -> tuple[Path, dict]:
        deploy = loop.deploy
        other = loop.folder / "other-ca"
        make_certs(loop.fleet, other)  # the same names, signed by another CA
        robot = json.loads((deploy / "robots-1.json5").read_text().split("\n", 1)[1])

        def variant(name: str, change) -> str:
            config = json.loads(json.dumps(robot))
            change(config["transport"])
            path = loop.folder / f"rogue-{name}.json5"
            path.write_text(json.dumps(config))
            return str(path)

        def no_cert(t):
            del t["link"]["tls"]["connect_certificate"], t["link"]["tls"]["connect_private_key"]

        def other_ca(t):
            t["link"]["tls"].update(connect_certificate=str(other / "robots-1.pem"),
                                    connect_private_key=str(other / "robots-1.key"))  # fmt: skip

        def wrong_password(t):
            t["auth"]["usrpwd"]["password"] = "not-the-password"

        policy = {"v": 2, "robot": "r1", "version": 1_000_000, "t": 0.0, "disabled": [["q2", "i"]], "based_on": 0}
        event = {"v": 2, "robot": "r4", "seq": 10**6, "t": 0.0, "state": "q0", "event": "s", "next": "q1", "policy": 0}
        estimate = {"v": 2, "robot": "r1", "plant": "pioneer-2at", "seq": 10**15, "t": 0.0}
        batch = {"v": 2, "gen": "eventgen-1", "t": 0.0, "robots": {}}  # r1-r3's generator; r4's is eventgen-2
        as_robot = [("lmid/r1/policy", policy), ("lmid/r4/events", event), ("lmid/r1/estimate/pi_tilde", estimate),
                    ("lmid/r1/events", {**event, "robot": "r1"}), ("lmid/r4/raw", {"robot": "r4"}),
                    ("lmid/eventgen/eventgen-1/events", batch), ("lmid/eventgen/eventgen-1/raw/ack", batch),
                    ("lmid/eventgen/eventgen-2/raw", {**batch, "gen": "eventgen-2"})]  # fmt: skip
        as_observer = [("lmid/r1/policy", policy), ("lmid/r1/events", {**event, "robot": "r1"}),
                       ("lmid/r1/raw", {"robot": "r1"}), ("lmid/r1/estimate/pi_tilde", estimate),
                       ("lmid/fleet/estimate/pioneer-2at/pi_tilde", estimate),
                       ("lmid/eventgen/eventgen-1/events", batch), ("lmid/eventgen/eventgen-1/raw", batch),
                       ("lmid/anything/at/all", {})]  # fmt: skip
        repeat = 20
        control = ("lmid/r1/sensors/odometry", {"robot": "r1"})  # allowed for this identity: proves delivery works
        attempts = [
            {"name": "no certificate", "config": variant("no-cert", no_cert), "puts": as_robot, "tag": "attack-conn"},
            {"name": "another CA's certificate", "config": variant("other-ca", other_ca), "puts": as_robot,
             "tag": "attack-conn"},
            {"name": "a wrong password", "config": variant("password", wrong_password), "puts": as_robot,
             "tag": "attack-conn"},
            {"name": "as robot r1,r2,r3", "config": str(deploy / "robots-1.json5"), "puts": [*as_robot, control],
             "repeat": repeat, "tag": "attack-robot", "subscribe": "lmid/eventgen/eventgen-2/events",
             "listen_s": 2.0},
            {"name": "as an observer", "config": str(deploy / "observer-ops.json5"), "puts": as_observer,
             "repeat": repeat, "tag": "attack-observer"},
        ]  # fmt: skip
        path = loop.folder / "attack.json"
        path.write_text(json.dumps({"attempts": attempts}))
        return path, {"attack-robot": as_robot, "attack-observer": as_observer, "repeat": repeat, "control": repeat}


@pytest.fixture
def shards(hosts, tmp_path) -> Iterator[Deployment]:
    ids = [f"p{k}" for k in range(1, 49)]
    fleet = {
        "fleet": "three-shards",
        "hosts": [
            host_entry(hosts, "robots", tmp_path, 7448, connect=["edge"], robots_per_process=48),
            host_entry(hosts, "edge", tmp_path, 7448),
        ],
        "robots": [{"id": r, "host": "robots", "rate_hz": 20} for r in ids],
        "estimators": [
            {"name": "a", "host": "robots", "robots": ids[:16]},
            {"name": "b", "host": "edge", "robots": ids[16:32]},
            {"name": "c", "host": "edge", "robots": ids[32:]},
        ],
        "pool": {"host": "edge"},
        "observers": [{"name": "probe", "host": "edge"}],
    }
    deployment = Deployment(hosts, tmp_path, fleet)
    try:
        deployment.start()
        yield deployment
    finally:
        print("stopped:", deployment.stop())
        for log in sorted(tmp_path.glob("**/*.log")):
            print(f"--- {log.relative_to(tmp_path)}\n{log.read_text(errors='replace')[-1000:]}")


def test_three_shards_pool_into_one_fleet_estimate_equal_to_the_logs(shards):
    ids = [r.id for r in shards.fleet.robots]
    wait_until(lambda: (s := shards.state()) and all(s["mu"].get(r, 0) >= 20 for r in ids), 120, "48 robots counted")
    shards.pause_robots()
    try:
        _, final = settle(shards, ids)
        total = sum(n for _, n, _ in final.values())

        def pooled(state: dict) -> bool:
            return state["fleet"].get("pioneer-2at", {}).get("n_events") == total

        state = wait_until(lambda: (s := shards.state()) and pooled(s) and s, 30, f"the pool to reach {total} events")
        expected = sum((c for c, _, _ in final.values()), np.zeros(PLANT.delta.shape, dtype=np.int64))
        np.testing.assert_array_equal(np.array(state["fleet"]["pioneer-2at"]["counts"]), expected)
    finally:
        shards.resume_robots()
    print(f"\npool: 3 shards x 16 robots, {total} events, fleet counts equal the sum of the 48 logs")
