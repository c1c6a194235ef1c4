"""`lmid deploy`: certificates that are never overwritten, configs zenoh accepts, access control that
holds on real sessions, and `lmid launch`'s plan checked by every agent's own parser."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from agents import cli
from agents.common.runtime import ZenohSettings, client_config, open_session
from agents.deployment.deploy import DeployError, make_certs, render, router_acl
from agents.deployment.launch import plan
from agents.deployment.up import check_plan
from protocol.fleet import fleet_from_mapping, load_fleet
from tests.integration.processes import wait_until

ROOT = Path(__file__).resolve().parents[2]


def loopback_fleet(tmp_path: Path, port: int, usrpwd: bool = False):
    data = {
        "fleet": "loop",
        "usrpwd": usrpwd,
        "hosts": [{"name": "one", "listen": [f"tls/127.0.0.1:{port}"], "state_dir": str(tmp_path / "state")}],
        "robots": [{"id": "r1", "host": "one"}, {"id": "r2", "host": "one"}],
        "estimators": [{"name": "a", "host": "one", "robots": ["r1", "r2"]}],
        "supervisor": {"host": "one"},
        "pool": {"host": "one"},
        "observers": [{"name": "ops", "host": "one"}],
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_fleet(path), path


def test_certs_are_made_once_and_never_overwritten(tmp_path):
    fleet, _ = loopback_fleet(tmp_path, 7000, usrpwd=True)
    out = tmp_path / "certs"
    first = make_certs(fleet, out)
    assert all(line.startswith("made") for line in first)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    second = make_certs(fleet, out)
    assert all(line.startswith("kept") for line in second)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert (out / "ca.key").stat().st_mode & 0o077 == 0 and (out / "robots-1.password").stat().st_mode & 0o077 == 0
    (out / "robots-1.key").unlink()
    with pytest.raises(DeployError, match=r"only one of robots-1\.pem and robots-1\.key"):
        make_certs(fleet, out)


def test_kept_keys_that_do_not_belong_to_their_certificates_or_the_ca_are_refused(tmp_path):
    """Keys kept across runs must still be what they are named: the CA's key of a CA, each process's key
    of its certificate, signed by that CA. Otherwise new certificates would not verify, and nothing is
    overwritten."""
    fleet, _ = loopback_fleet(tmp_path, 7000)
    good = tmp_path / "good"
    make_certs(fleet, good)
    other = tmp_path / "other"
    make_certs(fleet, other)  # another CA, and other keys

    def variant(name, change):
        out = tmp_path / name
        out.mkdir()
        for path in good.iterdir():
            (out / path.name).write_bytes(path.read_bytes())
        change(out)
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        with pytest.raises(DeployError, match="restore them"):
            make_certs(fleet, out)
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    def put(source, pairs):  # out/target ← source/origin, for each (target, origin)
        return lambda out: [(out / target).write_bytes((source / origin).read_bytes()) for target, origin in pairs]

    variant("ca-key-of-a-leaf", put(good, [("ca.key", "robots-1.key")]))
    variant("leaf-as-ca", put(good, [("ca.key", "robots-1.key"), ("ca.pem", "robots-1.pem")]))
    variant("empty-leaf-key", lambda out: (out / "robots-1.key").write_bytes(b""))
    variant("leaf-of-another-ca", put(other, [("robots-1.key", "robots-1.key"), ("robots-1.pem", "robots-1.pem")]))
    variant("leaf-key-of-another", put(good, [("robots-1.key", "router-one.key")]))


def test_each_certificate_names_its_process_and_routers_their_addresses(tmp_path):
    fleet, _ = loopback_fleet(tmp_path, 7000)
    make_certs(fleet, tmp_path)
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for process in fleet.processes():
        cert = x509.load_pem_x509_certificate((tmp_path / f"{process.name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == process.name
        cert.verify_directly_issued_by(ca)
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        if process.role == "router":
            assert "127.0.0.1" in [str(a) for a in names.get_values_for_type(x509.IPAddress)]


def test_render_needs_certs_and_writes_configs_zenoh_accepts(tmp_path):
    fleet, _ = loopback_fleet(tmp_path, 7000, usrpwd=True)
    with pytest.raises(DeployError, match="run `lmid deploy certs"):
        render(fleet, tmp_path, tmp_path, tmp_path, "lmid")
    make_certs(fleet, tmp_path)
    written = render(fleet, tmp_path, tmp_path, tmp_path, "lmid")
    assert {p.name for p in written} >= {"router-one.json5", "router-one.users", "robots-1.json5",
                                         "lmid-estimator-a.service"}  # fmt: skip
    router = json.loads((tmp_path / "router-one.json5").read_text().split("\n", 1)[1])
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    users = (tmp_path / "router-one.users").read_text().splitlines()
    assert len(users) == len(fleet.processes()) - 1 and all(":" in u for u in users)
    unit = (tmp_path / "systemd" / "lmid-estimator-a.service").read_text()
    assert "ExecStart=lmid estimator --robots r1,r2" in unit and "--config" in unit


def test_an_acl_lists_only_the_clients_of_its_host_and_its_neighbours():
    fleet = fleet_from_mapping(yaml.safe_load((ROOT / "deploy" / "fleet.example.yaml").read_text()))
    acl = router_acl(fleet, "edge")
    subjects = {s["id"] for s in acl["subjects"]}
    assert subjects == {"estimator-edge", "pool-pioneer-2at", "supervisor-pioneer-2at", "observer-ops", "router-robots"}
    assert all(rule["permission"] == "allow" for rule in acl["rules"])


def test_launch_plans_what_every_agent_accepts(tmp_path):
    fleet, _ = loopback_fleet(tmp_path, 7000)
    make_certs(fleet, tmp_path)
    render(fleet, tmp_path, tmp_path, tmp_path, "lmid")
    specs = plan(fleet, "one", tmp_path)
    assert specs[0].name == "router" and {s.agent for s in specs} == {
        "router", "eventgen", "robot", "estimator", "pool", "supervisor"
    }  # fmt: skip
    check_plan(specs)


def test_the_commands_explain_and_refuse_in_one_line(tmp_path, capsys):
    assert cli.main(["deploy", "check", str(ROOT / "deploy" / "fleet.example.yaml")]) == 0
    said = capsys.readouterr().out
    assert "robots-1 (robot of r1, r2, r3, r4" in said and "observer-ops (observer)" in said
    bad = tmp_path / "bad.yaml"
    bad.write_text("fleet: x\nhosts: []\nrobots: []\nestimators: []\nwho: me\n")
    assert cli.main(["deploy", "check", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown key(s) who" in err
    assert cli.main(["launch", str(ROOT / "deploy" / "fleet.example.yaml"), "--host", "moon"]) == 2
    assert "no host 'moon'" in capsys.readouterr().err


def test_the_access_control_holds_on_real_sessions(tmp_path):
    """One router with its rendered config: an allowed put arrives, forbidden ones do not, and a
    client without a certificate cannot connect."""
    from tests.integration.processes import free_endpoint

    port = int(free_endpoint().rsplit(":", 1)[1])
    fleet, _ = loopback_fleet(tmp_path, port)
    make_certs(fleet, tmp_path)
    render(fleet, tmp_path, tmp_path, tmp_path, "lmid")
    router = zenoh.Config.from_file(str(tmp_path / "router-one.json5"))

    def client(name: str) -> zenoh.Session:
        settings = ZenohSettings(config_file=tmp_path / f"{name}.json5", connect_timeout_s=5)
        return open_session(client_config(settings), None, f"{name} could not connect")

    heard: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            heard.append(str(sample.key_expr))

    with zenoh.open(router), client("observer-ops") as observer, client("robots-1") as robot:
        subscriber = observer.declare_subscriber("lmid/**", on_sample)
        wait_until(lambda: robot.declare_publisher("lmid/r1/raw").matching_status.matching, 10, "the observer")
        for key in ("lmid/r1/policy", "lmid/r1/events", "lmid/r2/estimate/mu", "lmid/other"):
            robot.put(key, b"forbidden")
        robot.put("lmid/r2/raw", b"allowed")  # after the forbidden ones, on the same link
        wait_until(lambda: "lmid/r2/raw" in heard, 10, "the allowed put")  # forbidden ones, had they passed, first
        with lock:
            assert heard == ["lmid/r2/raw"]
        subscriber.undeclare()
        no_cert = json.loads((tmp_path / "robots-1.json5").read_text().split("\n", 1)[1])
        del no_cert["transport"]["link"]["tls"]["connect_certificate"]
        del no_cert["transport"]["link"]["tls"]["connect_private_key"]
        (tmp_path / "rogue.json5").write_text(json.dumps(no_cert))
        with pytest.raises(Exception, match="could not connect"):
            open_session(client_config(ZenohSettings(config_file=tmp_path / "rogue.json5", connect_timeout_s=1)),
                         None, "the rogue could not connect")  # fmt: skip
