"""The fleet file: its strict shape, the processes it deploys, and the one table of rights."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from protocol import keys
from protocol.fleet import FleetError, Process, fleet_from_mapping, load_fleet, rights

ROOT = Path(__file__).resolve().parents[2]
BASE = {
    "fleet": "lab",
    "hosts": [
        {"name": "robots", "listen": ["tls/10.0.0.4:7447"], "connect": ["edge"], "robots_per_process": 2},
        {"name": "edge", "listen": ["tls/10.0.0.5:7447"]},
    ],
    "robots": [{"id": f"r{k}", "host": "robots"} for k in (1, 2, 3)],
    "estimators": [{"name": "a", "host": "edge", "robots": ["r1", "r2"]}, {"name": "b", "host": "robots",
                                                                           "robots": ["r3"]}],
    "supervisor": {"host": "edge"},
    "pool": {"host": "edge"},
    "observers": [{"name": "ops", "host": "edge"}],
}  # fmt: skip


def fleet_with(**changes):
    data = copy.deepcopy(BASE)
    for path, value in changes.items():
        target = data
        *parents, last = path.split("__")
        for part in parents:
            target = target[int(part)] if part.isdigit() else target[part]
        if value is None:
            del target[last]
        else:
            target[last] = value
    return fleet_from_mapping(data, "fleet.yaml")


def test_the_shipped_examples_load():
    for name in ("fleet.example.yaml", "fleet.sharded.yaml"):
        fleet = load_fleet(ROOT / "deploy" / name)
        assert fleet.processes() and all(p.host in {h.name for h in fleet.hosts} for p in fleet.processes())


def test_processes_group_robots_per_host_and_name_one_identity_each():
    fleet = fleet_with()
    names = [p.name for p in fleet.processes()]
    assert len(names) == len(set(names))
    robots = [p for p in fleet.processes() if p.role == "robot"]
    assert [p.robots for p in robots] == [("r1", "r2"), ("r3",)]
    assert [p.robots for p in fleet.processes() if p.role == "eventgen"] == [("r1", "r2"), ("r3",)]
    assert {p.name for p in fleet.on_host("edge")} == {
        "router-edge", "estimator-a", "pool-pioneer-2at", "supervisor-pioneer-2at", "observer-ops"
    }  # fmt: skip
    assert fleet.peers("edge") == ("robots",) and fleet.links() == (("robots", "edge"),)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"colour": "red"}, "unknown key.*colour"),
        ({"hosts__0__lsten": []}, "unknown key.*lsten"),
        ({"robots__0__rate": 5}, "unknown key.*rate"),
        ({"estimators__0__robot": []}, "unknown key.*robot"),
        ({"supervisor__hots": "edge"}, "unknown key.*hots"),
        ({"hosts__0__listen": ["tcp/10.0.0.4:7447"]}, "not tls/HOST:PORT"),
        ({"hosts__0__listen": ["tls/0.0.0.0:7447"]}, "wildcard"),
        ({"hosts__0__listen": []}, "listen names no endpoint"),
        ({"hosts__0__connect": ["cloud"]}, "not a host of the fleet"),
        ({"hosts__0__connect": ["robots"]}, "cannot connect to itself"),
        ({"hosts__0__connect": []}, "linked to no router"),
        ({"robots__1__id": "r1"}, "two robot ids are named 'r1'"),
        ({"robots__0__id": "fleet"}, "invalid robot id"),
        ({"robots__0__host": "cloud"}, "robot r1: host 'cloud'"),
        ({"robots__0__sim": "gazebo"}, "sim 'gazebo'"),
        ({"robots__0__rate_hz": 0}, "rate_hz must lie"),
        ({"robots__0__plant": "nope"}, "neither shipped nor listed"),
        ({"estimators__1__robots": ["r3", "r1"]}, "in estimator shards a and b"),
        ({"estimators__1__robots": ["r1"]}, "r1 is in estimator shards"),
        ({"estimators__0__robots": ["r1"]}, "r2 are in no estimator shard"),
        ({"estimators__0__robots": ["r9"]}, "'r9' is not in the fleet"),
        ({"supervisor__min_events": -1}, "min_events"),
        ({"supervisor__confidence": 1.0}, "confidence"),
        ({"observers": [{"name": "ops", "host": "edge"}, {"name": "ops", "host": "edge"}]}, "two observers"),
        ({"usrpwd": "yes"}, "usrpwd must be true or false"),
        ({"hosts__0__robots_per_process": 0}, "robots_per_process"),
        ({"fleet": "Lab!"}, "not a name"),
        ({"robots": None}, "missing robots"),
    ],
)
def test_every_mistake_is_named(changes, match):
    with pytest.raises(FleetError, match=match):
        fleet_with(**changes)


def test_a_shard_serves_one_plant(tmp_path):
    other = yaml.safe_load((ROOT / "protocol" / "plants" / "pioneer-2at.yaml").read_text())
    other["name"] = "other"
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(other))
    data = copy.deepcopy(BASE)
    data["plants"] = {"other": "other.yaml"}
    data["robots"][1]["plant"] = "other"
    with pytest.raises(FleetError, match="a shard serves one plant"):
        fleet_from_mapping(data, base=tmp_path)
    data["estimators"] = [{"name": "a", "host": "edge", "robots": ["r1", "r3"]}, {"name": "b", "host": "edge",
                                                                                 "robots": ["r2"]}]  # fmt: skip
    fleet = fleet_from_mapping(data, base=tmp_path)
    assert fleet.plant_source("other") == str(tmp_path / "other.yaml")
    assert {p.name for p in fleet.processes() if p.role == "supervisor"} == {"supervisor-pioneer-2at",
                                                                             "supervisor-other"}  # fmt: skip


def may(process: Process, what: str, key: str) -> bool:
    return any(keys.matches(pattern, key) for pattern in getattr(rights(process), what))


def test_the_rights_are_the_issues_table():
    """Who may put what, over every process of the fleet and every key of three robots."""
    fleet = fleet_with()
    everyone = [p for p in fleet.processes() if p.role != "router"]
    for robot in ("r1", "r2", "r3"):
        robot_proc = next(p for p in everyone if p.role == "robot" and robot in p.robots)
        eventgen = next(p for p in everyone if p.role == "eventgen" and robot in p.robots)
        shard = next(p for p in everyone if p.role == "estimator" and robot in p.robots)
        supervisor = next(p for p in everyone if p.role == "supervisor")
        writers = {
            keys.raw(robot): {robot_proc}, keys.raw_outbox(robot): {robot_proc},
            keys.sensor(robot, "odometry"): {robot_proc}, keys.policy_active(robot): {robot_proc},
            keys.events(robot): {eventgen},
            keys.event_head(robot): {eventgen}, keys.raw_ack(robot): {eventgen}, keys.policy(robot): {supervisor},
            **{keys.estimate(robot, w): {shard} for w in keys.ESTIMATES},
        }  # fmt: skip
        for key, allowed in writers.items():
            assert {p for p in everyone if may(p, "put", key)} == allowed, key
        assert {p for p in everyone if may(p, "serve", keys.event_log(robot))} == {eventgen}
        assert {p for p in everyone if may(p, "serve", keys.plant(robot))} == {robot_proc, eventgen}
        readers = {p for p in everyone if may(p, "read", keys.events(robot))}
        assert readers == {robot_proc, eventgen, shard, next(p for p in everyone if p.role == "observer")}
    pool = next(p for p in everyone if p.role == "pool")
    assert {p for p in everyone if may(p, "put", keys.fleet_estimate("pioneer-2at", "pi_tilde"))} == {pool}
    observer = next(p for p in everyone if p.role == "observer")
    assert rights(observer).put == rights(observer).serve == rights(observer).tokens == ()


def test_a_robot_reads_only_its_own_keys():
    fleet = fleet_with()
    robots_1 = fleet.process("robots-1")
    assert may(robots_1, "read", keys.policy("r1")) and may(robots_1, "read", keys.raw_ack("r2"))
    assert not may(robots_1, "read", keys.events("r3")) and not may(robots_1, "read", keys.policy("r3"))
    assert not may(robots_1, "put", keys.raw("r3")) and not may(robots_1, "put", keys.events("r1"))
