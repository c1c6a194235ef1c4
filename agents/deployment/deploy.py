"""`lmid deploy certs|render|check FLEET`: the keys, configs and units of a fleet (`protocol.fleet`).

- `certs --out DIR` makes a certificate authority (`ca.pem`, `ca.key`) and one certificate and key
  per process (`<process>.pem`, `<process>.key`; with `usrpwd: true` also `<process>.password`).
  Nothing that exists is overwritten: a second run only adds what new processes need.
- `render --out DIR [--certs DIR] [--install-dir DIR]` writes one zenoh JSON5 config per process
  and per router (`<process>.json5`), and a systemd unit per process (`systemd/lmid-<process>.service`).
  Every link is mutual TLS; every router has an access-control list, default deny, that grants each
  identity exactly `protocol.fleet.rights`, and the routers it is linked with everything of lmid's.
  Configs name certificates by their path under `--install-dir` (default: DIR itself), where the
  folder will lie on every host.
- `check` says in words what the fleet file deploys, and what each identity may do.

The ACL speaks zenoh's message kinds: a put is checked when it enters the router (ingress), and a
sample, a reply or a liveliness token when it leaves towards a client (egress). So "may read K" is
declare_subscriber and query in, put and reply out; "may put K" is put, declare_queryable and reply
in (every latest value is also a queryable of its publisher). Every identity may learn where
subscribers and queryables are (declarations out), which carries no data.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from agents.common.parsing import Parser
from protocol import keys
from protocol.errors import LmidError
from protocol.fleet import ROUTER_LINK, Fleet, Process, Rights, load_fleet, rights
from protocol.plant_io import load_plant

CA_DAYS = 3650
CERT_DAYS = 825
EVERYTHING = f"{keys.ROOT}/**"
ROUTER_RETRY = {"period_init_ms": 250, "period_max_ms": 1000}


class DeployError(LmidError):
    """Keys or configs that cannot be made as asked."""


# -- certificates -------------------------------------------------------------------------------------


def make_certs(fleet: Fleet, out: Path) -> list[str]:
    """The CA and every process's certificate (and password); returns what was made or kept, per file."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    said: list[str] = []
    ca_key_path, ca_path = out / "ca.key", out / "ca.pem"
    if ca_key_path.exists() != ca_path.exists():
        raise DeployError(f"{out} holds one of ca.key and ca.pem but not the other: restore it or use a new --out")
    now = datetime.datetime.now(datetime.UTC)
    if ca_key_path.exists():
        try:
            ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
            ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
        except (ValueError, TypeError) as exc:  # damaged, or not what it is named: never overwritten
            raise DeployError(f"{out}: ca.key and ca.pem are not a PEM key and certificate ({exc})") from None
        if not _pair(ca_key, ca, serialization) or not _is_ca(ca, x509):
            raise DeployError(f"{out}: ca.key is not the key of ca.pem, or ca.pem is not a CA: restore them")
        said.append(f"kept {ca_path}")
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"lmid fleet {fleet.name} CA")])
        ca = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
            )  # key_cert_sign, crl_sign
            .sign(ca_key, hashes.SHA256())
        )
        _write_secret(ca_key_path, _pem_key(ca_key, serialization))
        ca_path.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
        said.append(f"made {ca_path}")
    for process in fleet.processes():
        cert_path, key_path = out / f"{process.name}.pem", out / f"{process.name}.key"
        if cert_path.exists() or key_path.exists():
            if not (cert_path.exists() and key_path.exists()):
                raise DeployError(f"{out} holds only one of {cert_path.name} and {key_path.name}: restore the other")
            try:
                kept_key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
                kept = x509.load_pem_x509_certificate(cert_path.read_bytes())
                signed = kept.issuer == ca.subject and _signed_by(kept, ca)
            except (ValueError, TypeError):
                kept_key, kept, signed = None, None, False
            if not signed or not _pair(kept_key, kept, serialization):
                raise DeployError(
                    f"{out}: {key_path.name} and {cert_path.name} are not a key and its certificate from ca.pem: "
                    "restore them, or delete both to make new ones"
                )
            said.append(f"kept {cert_path}")
        else:
            key = ec.generate_private_key(ec.SECP256R1())
            names: list[x509.GeneralName] = [x509.DNSName(process.name)]
            if process.role == "router":
                names += [_general_name(a, x509) for a in fleet.host(process.host).addresses]
            usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
            if process.role == "router":  # it also accepts connections
                usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
            cert = (
                x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, process.name)]))
                .issuer_name(ca.subject)
                .public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
                .sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
            )
            _write_secret(key_path, _pem_key(key, serialization))
            cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
            said.append(f"made {cert_path}")
        if fleet.usrpwd:
            password = out / f"{process.name}.password"
            if password.exists():
                said.append(f"kept {password}")
            else:
                _write_secret(password, secrets.token_urlsafe(24).encode())
                said.append(f"made {password}")
    return said


def _pair(key: Any, cert: Any, serialization: Any) -> bool:
    """Whether `key` is the private key of `cert`'s public key."""
    if key is None or cert is None:
        return False
    spki = serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    return bool(key.public_key().public_bytes(*spki) == cert.public_key().public_bytes(*spki))


def _is_ca(cert: Any, x509: Any) -> bool:
    try:
        return bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        return False


def _signed_by(cert: Any, ca: Any) -> bool:
    """Whether `ca`'s key signed `cert` (the fleet's certificates are ECDSA)."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric import ec

    try:
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    except (InvalidSignature, TypeError, ValueError, AttributeError):
        return False
    return True


def _pem_key(key: Any, serialization: Any) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _general_name(address: str, x509: Any) -> Any:
    try:
        return x509.IPAddress(ipaddress.ip_address(address))
    except ValueError:
        return x509.DNSName(address)


def _write_secret(path: Path, data: bytes) -> None:
    """Create a file only its owner can read; never over an existing one."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as file:
        file.write(data)


# -- access control --------------------------------------------------------------------------------------


def acl_rules(identity: str, granted: Rights) -> list[dict[str, Any]]:
    """zenoh ACL rules granting one identity its `Rights` (see the module's docstring)."""
    serving = granted.put + granted.serve
    wanted: list[tuple[str, str, tuple[str, ...], tuple[str, ...]]] = [
        ("put", "ingress", ("put",), granted.put),
        ("serve", "ingress", ("declare_queryable", "reply"), serving),
        ("queried", "egress", ("query",), (EVERYTHING,) if serving else ()),
        ("read", "ingress", ("declare_subscriber", "query"), granted.read),
        ("delivered", "egress", ("put", "reply"), granted.read),
        ("discover", "egress", ("declare_subscriber", "declare_queryable"), (EVERYTHING,)),
        ("token", "ingress", ("liveliness_token",), granted.tokens),
        ("watch", "ingress", ("liveliness_query", "declare_liveliness_subscriber"), granted.watch),
        ("watched", "egress", ("liveliness_token",), granted.watch),
    ]
    return [
        {"id": f"{identity}/{what}", "messages": list(messages), "flows": [flow], "permission": "allow",
         "key_exprs": list(key_exprs)}
        for what, flow, messages, key_exprs in wanted
        if key_exprs
    ]  # fmt: skip


def router_acl(fleet: Fleet, host: str) -> dict[str, Any]:
    """The access-control list of one host's router: its clients' rights and its neighbours'."""
    rules, subjects, policies = [], [], []
    clients = [p for p in fleet.on_host(host) if p.role != "router"]
    grants = [(p.name, rights(p), fleet.usrpwd) for p in clients]
    grants += [(f"router-{peer}", ROUTER_LINK, False) for peer in fleet.peers(host)]
    for identity, granted, with_user in grants:
        own = acl_rules(identity, granted)
        subject: dict[str, Any] = {"id": identity, "cert_common_names": [identity]}
        if with_user:
            subject["usernames"] = [identity]
        rules += own
        subjects.append(subject)
        policies.append({"id": identity, "rules": [r["id"] for r in own], "subjects": [identity]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -- zenoh configs ---------------------------------------------------------------------------------------


def _tls(certs: Path, name: str, router: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {
        "root_ca_certificate": str(certs / "ca.pem"),
        "connect_certificate": str(certs / f"{name}.pem"),
        "connect_private_key": str(certs / f"{name}.key"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    if router:
        tls["listen_certificate"] = str(certs / f"{name}.pem")
        tls["listen_private_key"] = str(certs / f"{name}.key")
    return tls


def _password(certs_dir: Path, name: str) -> str:
    path = certs_dir / f"{name}.password"
    try:
        return path.read_text().strip()
    except OSError:
        raise DeployError(f"no password for {name} at {path}: run `lmid deploy certs` first") from None


def client_config(fleet: Fleet, process: Process, certs_dir: Path, installed: Path) -> dict[str, Any]:
    """A client's config: its own router only, mTLS, scouting off (and its login with usrpwd)."""
    config: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [fleet.host(process.host).endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": _tls(installed, process.name, router=False)}},
    }
    if fleet.usrpwd:
        login = {"user": process.name, "password": _password(certs_dir, process.name)}
        config["transport"]["auth"] = {"usrpwd": login}
    return config


def router_config(fleet: Fleet, host: str, certs_dir: Path, installed: Path) -> dict[str, Any]:
    """A router's config: listen and dial over mTLS, retry links fast, and its access-control list."""
    name = f"router-{host}"
    me = fleet.host(host)
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(me.listen)},
        "connect": {"endpoints": [fleet.host(h).endpoint for h in me.connect], "retry": ROUTER_RETRY},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": _tls(installed, name, router=True)}},
        "access_control": router_acl(fleet, host),
    }
    if fleet.usrpwd:
        config["transport"]["auth"] = {
            "usrpwd": {
                "user": name,
                "password": _password(certs_dir, name),
                "dictionary_file": str(installed / f"{name}.users"),
            }
        }
    return config


def dictionary(fleet: Fleet, host: str, certs_dir: Path) -> str:
    """The user:password lines a router accepts: its clients, and the routers that dial it."""
    users = [p.name for p in fleet.on_host(host) if p.role != "router"]
    users += [f"router-{a}" for a, b in fleet.links() if b == host]
    return "".join(f"{user}:{_password(certs_dir, user)}\n" for user in users)


# -- processes -------------------------------------------------------------------------------------------


def process_argv(fleet: Fleet, process: Process, config: Path) -> list[str]:
    """The `lmid` arguments of one process (after `lmid`), with its zenoh config."""
    state = fleet.host(process.host).state_dir
    robots, plant = ",".join(process.robots), fleet.plant_source(process.plant)
    role = process.role
    if role == "router":
        listen = [a for e in fleet.host(process.host).listen for a in ("--listen", e)]
        return ["router", *listen, "--config", str(config)]
    if role == "eventgen":
        argv = ["eventgen", "--id", robots, "--plant", plant, "--sim", process.option("sim")]
        argv += ["--log-dir", str(state / "events"), "--name", process.name]  # the name its rights give its batches
    elif role == "robot":
        argv = ["robot", "--id", robots, "--plant", plant, "--sim", process.option("sim")]
        argv += ["--rate-hz", f"{process.option('rate_hz'):g}", "--state-dir", str(state / "robots")]
        if process.option("scenario") is not None:
            argv += ["--scenario", str(process.option("scenario"))]
    elif role == "estimator":
        argv = ["estimator", "--robots", robots, "--plant", plant, "--mode", process.option("mode")]
        argv += ["--shard", process.option("shard")]
        argv += ["--state-dir", str(state / process.name)]
    elif role == "pool":
        argv = ["pool", "--robots", robots, "--plant", plant]
    elif role == "supervisor":
        argv = ["supervisor", "--robots", robots, "--plant", plant]
        if process.option("confidence") is not None:
            argv += ["--confidence", f"{process.option('confidence'):g}"]
        argv += [a for name, owned in process.option("shards", ()) for a in ("--shard", f"{name}={','.join(owned)}")]
        if process.option("min_events") is not None:
            argv += ["--min-events", str(process.option("min_events"))]
    else:
        raise DeployError(f"{process.name}: an {role} is not a process lmid starts")
    return [*argv, "--config", str(config)]


def systemd_unit(fleet: Fleet, process: Process, config: Path, lmid: str) -> str:
    argv = " ".join(_quote(a) for a in process_argv(fleet, process, config))
    after = "network-online.target" if process.role == "router" else f"lmid-router-{process.host}.service"
    return (
        f"# generated by lmid deploy render for fleet {fleet.name}, host {process.host}\n"
        f"[Unit]\nDescription=lmid {process.role} {process.name}\nWants={after}\nAfter={after}\n\n"
        f"[Service]\nExecStart={lmid} {argv}\nRestart=on-failure\nRestartSec=2\nKillSignal=SIGTERM\n"
        f"TimeoutStopSec=15\n\n[Install]\nWantedBy=multi-user.target\n"
    )


def _quote(arg: str) -> str:
    return f'"{arg}"' if any(c.isspace() for c in arg) else arg


def render(fleet: Fleet, certs_dir: Path, out: Path, installed: Path, lmid: str) -> list[Path]:
    """Write every config, dictionary and unit; check each config with zenoh's own parser."""
    import zenoh

    missing = [p.name for p in fleet.processes() if not (certs_dir / f"{p.name}.pem").is_file()]
    if missing or not (certs_dir / "ca.pem").is_file():
        raise DeployError(f"{certs_dir} lacks certificates ({', '.join(missing[:5]) or 'ca.pem'}): "
                          f"run `lmid deploy certs FLEET --out {certs_dir}` first")  # fmt: skip
    (out / "systemd").mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for process in fleet.processes():
        config = (
            router_config(fleet, process.host, certs_dir, installed)
            if process.role == "router"
            else client_config(fleet, process, certs_dir, installed)
        )
        path = out / f"{process.name}.json5"
        text = f"// {process.name}: generated by lmid deploy render for fleet {fleet.name}\n"
        _replace_secret(path, (text + json.dumps(config, indent=2) + "\n").encode())
        try:
            zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise DeployError(f"zenoh refuses the config made for {process.name}: {exc}") from None
        written.append(path)
        if process.role == "router" and fleet.usrpwd:
            users = out / f"{process.name}.users"
            _replace_secret(users, dictionary(fleet, process.host, certs_dir).encode())
            written.append(users)
        if process.role != "observer":
            unit = out / "systemd" / f"lmid-{process.name}.service"
            unit.write_text(systemd_unit(fleet, process, installed / path.name, lmid))
            written.append(unit)
    return written


def _replace_secret(path: Path, data: bytes) -> None:
    """Configs hold passwords and key paths: written for their owner only, replacing an older render."""
    temp = path.with_name(f".{path.name}.tmp")
    temp.unlink(missing_ok=True)
    _write_secret(temp, data)
    temp.replace(path)


# -- explaining --------------------------------------------------------------------------------------------


def explain(fleet: Fleet) -> list[str]:
    """The fleet in words: hosts and links, processes, and what each identity may do."""
    lines = [f"fleet {fleet.name}: {len(fleet.hosts)} host(s), {len(fleet.robots)} robot(s), "
             f"plants {', '.join(fleet.plants)}; every link mutual TLS"
             + ("; every process also logs in with a password (usrpwd)" if fleet.usrpwd else "")]  # fmt: skip
    for host in fleet.hosts:
        dials = f", dials {', '.join(host.connect)}" if host.connect else ""
        lines.append(f"host {host.name}: router on {', '.join(host.listen)}{dials}; state in {host.state_dir}")
        for process in fleet.on_host(host.name):
            if process.role == "router":
                continue
            lines.append(f"  {process.name} ({process.role}{_about(process)})")
            granted = rights(process)
            for what, items in (("may put", granted.put), ("serves", granted.serve), ("may read", granted.read)):
                if items:
                    lines.append(f"    {what}: {_brief(items)}")
            if not granted.put and not granted.serve:
                lines.append("    may put nothing")
    lines.append("every router denies whatever is not granted here; linked routers carry lmid/** for each other")
    return lines


def _about(process: Process) -> str:
    robots = f" of {_brief(process.robots)}" if process.robots else ""
    return f"{robots}, plant {process.plant}" if process.plant else robots


def _brief(items: Iterable[str], limit: int = 6) -> str:
    items = list(items)
    return ", ".join(items[:limit]) + (f" … ({len(items)} in all)" if len(items) > limit else "")


def check_plants(fleet: Fleet) -> None:
    """Every plant loads, and each file's model is called what the fleet calls it."""
    for name in fleet.plants:
        plant = load_plant(fleet.plant_source(name))
        if plant.name != name:
            raise DeployError(f"plants: {name} names a file whose model is called {plant.name!r}")


# -- the command ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid deploy", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="action", required=True, parser_class=Parser)
    certs = sub.add_parser("certs", help="a CA and one certificate per process (never overwrites keys)")
    certs.add_argument("fleet", type=Path, help="the fleet file")
    certs.add_argument("--out", type=Path, required=True, metavar="DIR", help="where keys and certificates go")
    rend = sub.add_parser("render", help="one zenoh JSON5 config per process and router, and systemd units")
    rend.add_argument("fleet", type=Path, help="the fleet file")
    rend.add_argument("--out", type=Path, required=True, metavar="DIR", help="where configs and units go")
    rend.add_argument("--certs", type=Path, metavar="DIR", help="the folder of `deploy certs` (default: --out)")
    rend.add_argument(
        "--install-dir", type=Path, metavar="DIR", help="where the folder will lie on each host (default: --out)"
    )
    rend.add_argument(
        "--lmid", default=f"{sys.executable} -m agents.cli", help="the command that runs lmid, for systemd units"
    )
    check = sub.add_parser("check", help="explain the fleet file in words")
    check.add_argument("fleet", type=Path, help="the fleet file")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    fleet = load_fleet(args.fleet)
    check_plants(fleet)
    if args.action in ("certs", "render"):
        if args.out.exists() and not args.out.is_dir():
            raise DeployError(f"--out {args.out} is a file, not a folder")
        try:
            if args.action == "certs":
                for line in make_certs(fleet, args.out):
                    print(line)
            else:
                certs = args.certs or args.out
                installed = (args.install_dir or args.out).resolve()
                written = render(fleet, certs, args.out, installed, args.lmid)
                print(f"lmid deploy: wrote {len(written)} files in {args.out}")
        except OSError as exc:
            raise DeployError(f"cannot write in {args.out}: {exc.strerror or exc}") from None
    else:
        for line in explain(fleet):
            print(line)
    return 0
