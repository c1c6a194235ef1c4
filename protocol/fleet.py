"""The fleet file: which process runs where, and what each one may say on the network.

A fleet file (YAML or JSON, one strict shape: unknown keys are errors, and every error names its
entry) describes a deployment over several machines:

    fleet: warehouse                 # a name: the certificate authority is called after it
    usrpwd: false                    # true: every process also logs in with a user name and password
    plants: {mine: plants/mine.yaml} # optional: plant files by name (shipped models need no entry)
    hosts:
      - name: robots                 # one router per host, reached over TLS
        listen: [tls/10.0.0.4:7447]  # addresses others dial: no wildcard (they go in certificates)
        connect: [edge]              # hosts whose routers this router dials
        state_dir: /var/lib/lmid     # event logs, checkpoints, logs of the processes
        robots_per_process: 8        # robots hosted by one robot (and one event-generator) process
      - {name: edge, listen: [tls/10.0.0.5:7447]}
    robots:
      - {id: r1, host: robots, plant: pioneer-2at, sim: markov, rate_hz: 100}
    estimators:                      # shards: every robot in exactly one, one plant per shard
      - {name: a, host: edge, robots: [r1]}
    supervisor: {host: edge}         # optional: min_events, confidence (else the supervisor's own)
    pool: {host: edge}               # optional: the fleet estimate per plant (`lmid pool`)
    observers:                       # read-only identities (`lmid watch`, dashboards)
      - {name: ops, host: edge}

`Fleet.processes()` turns it into the processes to run. Each is one identity: the common name
of its certificate (and its user name with usrpwd). `rights(process)` is the one table of what an
identity may put, serve, read and declare, built from the keys of `protocol.keys`; the routers'
access-control lists are generated from it, so a new key is granted in one place.

Pure: no zenoh, no files but the fleet file itself (plants are loaded by whoever renders it).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import keys
from protocol.errors import LmidError
from protocol.plant_io import read_structured_file, shipped_plants

SIMS = ("markov", "physics")
ROLES = ("router", "robot", "eventgen", "estimator", "supervisor", "pool", "observer")
_NAME = re.compile(r"[a-z0-9][a-z0-9-]{0,40}")
_TOP = {"fleet", "usrpwd", "plants", "hosts", "robots", "estimators", "supervisor", "pool", "observers"}
_HOST = {"name", "listen", "connect", "state_dir", "robots_per_process"}
_ROBOT = {"id", "host", "plant", "sim", "rate_hz", "scenario"}
_SHARD = {"name", "host", "robots", "mode"}
_SUPERVISOR = {"host", "min_events", "confidence"}
_POOL = {"host"}
_OBSERVER = {"name", "host"}
_WILDCARD_HOSTS = {"0.0.0.0", "::", "[::]", "*", ""}


class FleetError(LmidError):
    """A fleet file that cannot be deployed: the message names the entry."""


# -- the model -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Host:
    name: str
    listen: tuple[str, ...]
    connect: tuple[str, ...] = ()
    state_dir: Path = Path("/var/lib/lmid")
    robots_per_process: int = 8

    @property
    def endpoint(self) -> str:
        """What this host's clients, and other routers, dial: its router's first listen endpoint."""
        return self.listen[0]

    @property
    def addresses(self) -> tuple[str, ...]:
        """The host part of every listen endpoint (the router certificate's names)."""
        return tuple(tls_address(e)[0] for e in self.listen)


@dataclass(frozen=True)
class RobotSpec:
    id: str
    host: str
    plant: str = "pioneer-2at"
    sim: str = "markov"
    rate_hz: float = 100.0
    scenario: Path | None = None


@dataclass(frozen=True)
class Shard:
    name: str
    host: str
    robots: tuple[str, ...]
    mode: str = "cumulative"


@dataclass(frozen=True)
class SupervisorSpec:
    host: str
    min_events: int | None = None  # None: the supervisor's own defaults (`lmid supervisor --help`)
    confidence: float | None = None


@dataclass(frozen=True)
class Observer:
    name: str
    host: str


@dataclass(frozen=True)
class Process:
    """One process of the deployment: one identity, on one host, for some robots of one plant."""

    name: str  # its identity: certificate common name, and user name with usrpwd
    role: str
    host: str
    robots: tuple[str, ...] = ()
    plant: str = ""
    options: tuple[tuple[str, Any], ...] = ()  # role-specific settings (sim, rate_hz, mode, ...)

    def option(self, name: str, default: Any = None) -> Any:
        return dict(self.options).get(name, default)


@dataclass(frozen=True)
class Fleet:
    name: str
    hosts: tuple[Host, ...]
    robots: tuple[RobotSpec, ...]
    estimators: tuple[Shard, ...]
    supervisor: SupervisorSpec | None = None
    pool: str | None = None  # the host of the pool agents
    observers: tuple[Observer, ...] = ()
    usrpwd: bool = False
    plant_files: tuple[tuple[str, Path], ...] = ()  # plants by name, beside the shipped ones
    _index: dict[str, RobotSpec] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self._index.update({r.id: r for r in self.robots})
        _check(self)

    def host(self, name: str) -> Host:
        for host in self.hosts:
            if host.name == name:
                return host
        raise FleetError(f"no host {name!r} in fleet {self.name!r} (hosts: {', '.join(h.name for h in self.hosts)})")

    def robot(self, robot_id: str) -> RobotSpec:
        return self._index[robot_id]

    @property
    def plants(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.plant for r in self.robots))

    def plant_source(self, plant: str) -> str:
        """What `load_plant` takes for a plant of this fleet: its file, or the shipped model's name."""
        return str(dict(self.plant_files).get(plant, plant))

    def robots_of(self, plant: str) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots if r.plant == plant)

    def links(self) -> tuple[tuple[str, str], ...]:
        """Router-to-router links, as (dialling host, dialled host)."""
        return tuple((h.name, other) for h in self.hosts for other in h.connect)

    def peers(self, host: str) -> tuple[str, ...]:
        """Hosts whose routers are linked with this host's, either way."""
        return tuple(sorted({b for a, b in self.links() if a == host} | {a for a, b in self.links() if b == host}))

    def processes(self) -> tuple[Process, ...]:
        """Every process of the fleet, routers first, in the order `lmid launch` starts them."""
        found = [Process(f"router-{h.name}", "router", h.name) for h in self.hosts]
        k = 0
        for host in self.hosts:
            for group in _robot_groups(self, host):
                k += 1
                first = self.robot(group[0])
                plant, sim = first.plant, first.sim
                found.append(Process(f"eventgen-{k}", "eventgen", host.name, group, plant, (("sim", sim),)))
                options: tuple[tuple[str, Any], ...] = (("sim", sim), ("rate_hz", first.rate_hz))
                options += (("scenario", first.scenario), ("generator", f"eventgen-{k}"))  # whose batches it feeds
                found.append(Process(f"robots-{k}", "robot", host.name, group, plant, options))
        generator = {r: p.name for p in found if p.role == "eventgen" for r in p.robots}
        for shard in self.estimators:
            plant = self.robot(shard.robots[0]).plant
            gens = tuple(dict.fromkeys(generator[r] for r in shard.robots))  # whose batches carry its robots
            options = (("mode", shard.mode), ("shard", shard.name), ("generators", gens))
            found.append(Process(f"estimator-{shard.name}", "estimator", shard.host, shard.robots, plant, options))
        for plant in self.plants:
            robots = self.robots_of(plant)
            if self.pool is not None:
                found.append(Process(f"pool-{plant}", "pool", self.pool, robots, plant))
            if self.supervisor is not None:
                shards = tuple((s.name, s.robots) for s in self.estimators if s.robots[0] in robots)
                options = (
                    ("min_events", self.supervisor.min_events),
                    ("confidence", self.supervisor.confidence),
                    ("shards", shards),
                )
                found.append(Process(f"supervisor-{plant}", "supervisor", self.supervisor.host, robots, plant, options))
        found += [Process(f"observer-{o.name}", "observer", o.host) for o in self.observers]
        return tuple(found)

    def process(self, name: str) -> Process:
        for process in self.processes():
            if process.name == name:
                return process
        raise FleetError(f"no process {name!r} in fleet {self.name!r}")

    def on_host(self, host: str) -> tuple[Process, ...]:
        self.host(host)
        return tuple(p for p in self.processes() if p.host == host)


def _robot_groups(fleet: Fleet, host: Host) -> list[tuple[str, ...]]:
    """The robots of a host in processes: those alike (plant, sim, rate, scenario) in file order, in
    chunks of `robots_per_process`."""
    alike: dict[tuple[Any, ...], list[str]] = {}
    for r in fleet.robots:
        if r.host == host.name:
            alike.setdefault((r.plant, r.sim, r.rate_hz, r.scenario), []).append(r.id)
    n = host.robots_per_process
    return [tuple(ids[k : k + n]) for ids in alike.values() for k in range(0, len(ids), n)]


# -- what each identity may do -----------------------------------------------------------------------


@dataclass(frozen=True)
class Rights:
    """What one identity may do at its router; every field is a tuple of key expressions.

    - put: publish on (and answer gets on, as the publisher of the latest value);
    - serve: other queryables it declares and answers;
    - read: subscribe to, and get;
    - tokens: liveliness tokens it declares;
    - watch: liveliness it asks about or subscribes to.
    """

    put: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    read: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()


def _per_robot(robots: Iterable[str], *suffixes: str) -> tuple[str, ...]:
    return tuple(f"{keys.ROOT}/{keys.check_id(r)}/{s}" for r in robots for s in suffixes)


def _shards(names: Iterable[str | None]) -> tuple[str, ...]:
    """The batch keys of these shards (a process with no shard option has none)."""
    return tuple(keys.shard_batch(name) for name in names if name is not None)


def rights(process: Process) -> Rights:
    """The access table: what each role may do, for its own robots only.

    | role | put (and serve) | read |
    |---|---|---|
    | robot R | raw, raw/outbox, sensors/*, policy/active, diagnostics/robot; serves plant | lmid/R/** |
    | event generator of R | events, events/head, raw/ack, diagnostics/eventgen; serves events/log, plant | lmid/R/** |
    | estimator shard S | estimate/*, diagnostics/estimator of its robots; lmid/shard/S/estimate/batch | lmid/R/** |
    | pool of plant P | lmid/fleet/estimate/P/*, diagnostics/pool of its robots | its robots' estimate/* |
    | supervisor | lmid/R/policy, diagnostics/supervisor | estimate/*, policy/active; its shards' batches |
    | observer | nothing | lmid/** |

    One message per tick for all the robots of a process (`protocol.keys.generator_key`): event
    generator G (its process name) puts `lmid/eventgen/G/events` and `lmid/eventgen/G/raw/ack` and
    reads `lmid/eventgen/G/raw`, which only the robot process of G's robots puts; the estimator shards
    read the events batches of the generators of their robots.

    Each agent also declares `lmid/R/alive/<role>` for its robots (the event generator also
    `lmid/R/alive/eventgen/G`), and the ones that wait on an event generator (robot, event generator,
    estimator) ask for `lmid/R/alive/**`; the event generator also for `lmid/*/alive/eventgen/G`, so
    that a second process of its name refuses to start.
    """
    r, role = process.robots, process.role
    own = _per_robot(r, "**")
    watch = _per_robot(r, "alive/**")
    if role == "robot":
        put = _per_robot(r, "raw", "raw/outbox", "sensors/*", "policy/active", "diagnostics/robot")
        gen = process.option("generator")
        batch = () if gen is None else (keys.generator_raw(gen),)
        read = own + (() if gen is None else (keys.generator_acks(gen),))
        return Rights(put + batch, _per_robot(r, "plant"), read, _per_robot(r, "alive/robot"), watch)
    if role == "eventgen":
        gen = process.name
        put = _per_robot(r, "events", "events/head", "raw/ack", "diagnostics/eventgen")
        put += (keys.generator_events(gen), keys.generator_acks(gen))
        serve = _per_robot(r, "events/log", "plant")
        tokens = _per_robot(r, "alive/eventgen", f"alive/eventgen/{keys.check_name(gen)}")
        watch += (keys.alive_generator(None, gen),)
        return Rights(put, serve, (*own, keys.generator_raw(gen)), tokens, watch)
    if role == "estimator":
        put = _per_robot(r, "estimate/*", "diagnostics/estimator") + _shards([process.option("shard")])
        read = own + tuple(keys.generator_events(g) for g in process.option("generators", ()))
        return Rights(put, (), read, _per_robot(r, "alive/estimator"), watch)
    if role == "pool":
        put = (f"{keys.ROOT}/{keys.FLEET}/estimate/{keys.check_name(process.plant)}/*",)
        put += _per_robot(r, "diagnostics/pool")
        return Rights(put, (), _per_robot(r, "estimate/*"))
    if role == "supervisor":
        put = _per_robot(r, "policy", "diagnostics/supervisor")
        read = _per_robot(r, "estimate/*", "policy/active") + _shards(s for s, _ in process.option("shards", ()))
        return Rights(put, (), read, _per_robot(r, "alive/supervisor"))
    if role == "observer":
        return Rights(read=(f"{keys.ROOT}/**",), watch=(f"{keys.ROOT}/**",))
    raise FleetError(f"no rights table for role {role!r}")


ROUTER_LINK = Rights(
    put=(f"{keys.ROOT}/**",), read=(f"{keys.ROOT}/**",), tokens=(f"{keys.ROOT}/**",), watch=(f"{keys.ROOT}/**",)
)
"""A neighbouring router may carry anything of lmid's: each router checks its own clients, so what
reaches a link has passed the access control of the router where it entered."""


# -- loading and checking ------------------------------------------------------------------------------


def tls_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of a `tls/HOST:PORT` endpoint; `FleetError` for anything else."""
    proto, _, address = str(endpoint).partition("/")
    host, _, port = address.rpartition(":")
    if proto != "tls" or not port.isdigit() or not 0 < int(port) < 65536:
        raise FleetError(f"endpoint {endpoint!r} is not tls/HOST:PORT (every link of a fleet is TLS)")
    if host.strip("[]") in _WILDCARD_HOSTS:
        raise FleetError(f"endpoint {endpoint!r} listens on a wildcard: name the address others dial")
    return host.strip("[]"), int(port)


def load_fleet(path: Path) -> Fleet:
    """Read and check a fleet file; relative state dirs and scenarios are taken from the file's folder."""
    try:
        data = read_structured_file(Path(path))
    except LmidError as exc:
        raise FleetError(str(exc)) from None
    return fleet_from_mapping(data, source=str(path), base=Path(path).resolve().parent)


def fleet_from_mapping(data: Any, source: str = "fleet", base: Path | None = None) -> Fleet:
    top = _mapping(data, source, _TOP, required={"fleet", "hosts", "robots", "estimators"})
    name = _name(top["fleet"], f"{source}: fleet")
    hosts = tuple(_host(e, f"{source}: hosts[{k}]", base) for k, e in enumerate(_list(top, "hosts", source)))
    robots = tuple(_robot(e, f"{source}: robots[{k}]", base) for k, e in enumerate(_list(top, "robots", source)))
    shards = tuple(_shard(e, f"{source}: estimators[{k}]") for k, e in enumerate(_list(top, "estimators", source)))
    supervisor = None
    if top.get("supervisor") is not None:
        s = _mapping(top["supervisor"], f"{source}: supervisor", _SUPERVISOR, {"host"})
        min_events = s.get("min_events")
        if min_events is not None and (not _is_int(min_events) or min_events < 0):
            raise FleetError(f"{source}: supervisor: min_events must be a whole number >= 0, got {min_events!r}")
        confidence = s.get("confidence")
        confidence = None if confidence is None else _number(confidence, f"{source}: supervisor: confidence")
        if confidence is not None and not 0.0 <= confidence < 1.0:
            raise FleetError(f"{source}: supervisor: confidence must lie in [0, 1), got {confidence}")
        supervisor = SupervisorSpec(_str(s["host"], f"{source}: supervisor: host"), min_events, confidence)
    pool = None
    if top.get("pool") is not None:
        pool = _str(_mapping(top["pool"], f"{source}: pool", _POOL, {"host"})["host"], f"{source}: pool: host")
    observers = tuple(_observer(e, f"{source}: observers[{k}]") for k, e in enumerate(top.get("observers") or []))
    usrpwd = top.get("usrpwd", False)
    if not isinstance(usrpwd, bool):
        raise FleetError(f"{source}: usrpwd must be true or false, got {usrpwd!r}")
    plants = top.get("plants") or {}
    if not isinstance(plants, dict):
        raise FleetError(f"{source}: plants must map plant names to plant files")
    files = tuple((_plant_name(k, f"{source}: plants"), _path(v, f"{source}: plants: {k}", base)) for k, v in
                  plants.items())  # fmt: skip
    return Fleet(name, hosts, robots, shards, supervisor, pool, observers, usrpwd, files)


def _check(fleet: Fleet) -> None:
    """What makes a fleet deployable beyond each entry's own shape."""
    names = [h.name for h in fleet.hosts]
    _unique(names, "host")
    if not names:
        raise FleetError("a fleet needs at least one host")
    for host in fleet.hosts:
        for other in host.connect:
            if other not in names:
                raise FleetError(f"host {host.name}: connects to {other!r}, which is not a host of the fleet")
            if other == host.name:
                raise FleetError(f"host {host.name}: a router cannot connect to itself")
    _check_connected(fleet)
    _unique([r.id for r in fleet.robots], "robot id")
    known = set(shipped_plants()) | {name for name, _ in fleet.plant_files}
    for robot in fleet.robots:
        if robot.host not in names:
            raise FleetError(f"robot {robot.id}: host {robot.host!r} is not a host of the fleet")
        if robot.plant not in known:
            raise FleetError(f"robot {robot.id}: plant {robot.plant!r} is neither shipped nor listed under plants")
    _unique([s.name for s in fleet.estimators], "estimator shard")
    counted: dict[str, str] = {}
    for shard in fleet.estimators:
        if shard.host not in names:
            raise FleetError(f"estimator shard {shard.name}: host {shard.host!r} is not a host of the fleet")
        for robot in shard.robots:
            if robot not in fleet._index:
                raise FleetError(f"estimator shard {shard.name}: robot {robot!r} is not in the fleet's robots")
            if robot in counted:
                raise FleetError(f"robot {robot} is in estimator shards {counted[robot]} and {shard.name}: pick one")
            counted[robot] = shard.name
        plants = sorted({fleet.robot(r).plant for r in shard.robots})
        if len(plants) > 1:
            raise FleetError(f"estimator shard {shard.name}: its robots run plants {plants}; a shard serves one plant")
    missing = [r.id for r in fleet.robots if r.id not in counted]
    if missing:
        raise FleetError(f"robots {', '.join(missing[:10])} are in no estimator shard: nobody would identify them")
    for what, host in (("supervisor", fleet.supervisor and fleet.supervisor.host), ("pool", fleet.pool)):
        if host is not None and host not in names:
            raise FleetError(f"{what}: host {host!r} is not a host of the fleet")
    _unique([o.name for o in fleet.observers], "observer")
    for observer in fleet.observers:
        if observer.host not in names:
            raise FleetError(f"observer {observer.name}: host {observer.host!r} is not a host of the fleet")


def _check_connected(fleet: Fleet) -> None:
    """Every router must reach every other through router links, or their robots are cut off."""
    reached, frontier = {fleet.hosts[0].name}, [fleet.hosts[0].name]
    while frontier:
        for peer in fleet.peers(frontier.pop()):
            if peer not in reached:
                reached.add(peer)
                frontier.append(peer)
    cut = [h.name for h in fleet.hosts if h.name not in reached]
    if cut:
        raise FleetError(f"hosts {', '.join(cut)} are linked to no router of {fleet.hosts[0].name}: add a connect")


def _host(data: Any, where: str, base: Path | None) -> Host:
    m = _mapping(data, where, _HOST, {"name", "listen"})
    name = _name(m["name"], f"{where}: name")
    where = f"host {name}"
    listen = tuple(_str(e, f"{where}: listen") for e in _seq(m["listen"], f"{where}: listen"))
    if not listen:
        raise FleetError(f"{where}: listen names no endpoint")
    for endpoint in listen:
        try:
            tls_address(endpoint)
        except FleetError as exc:
            raise FleetError(f"{where}: {exc}") from None
    connect = tuple(_str(e, f"{where}: connect") for e in _seq(m.get("connect", []), f"{where}: connect"))
    per_process = m.get("robots_per_process", 8)
    if not _is_int(per_process) or not 1 <= per_process <= 10_000:
        raise FleetError(f"{where}: robots_per_process must be a whole number in [1, 10000], got {per_process!r}")
    state_dir = _path(m.get("state_dir", "/var/lib/lmid"), f"{where}: state_dir", base)
    return Host(name, listen, connect, state_dir, per_process)


def _robot(data: Any, where: str, base: Path | None) -> RobotSpec:
    m = _mapping(data, where, _ROBOT, {"id", "host"})
    try:
        robot_id = keys.check_id(m["id"])
    except keys.KeyExprError as exc:
        raise FleetError(f"{where}: {exc}") from None
    where = f"robot {robot_id}"
    sim = m.get("sim", "markov")
    if sim not in SIMS:
        raise FleetError(f"{where}: sim {sim!r} is not one of {SIMS}")
    rate = _number(m.get("rate_hz", 100.0), f"{where}: rate_hz")
    if not 0 < rate <= 1e6:
        raise FleetError(f"{where}: rate_hz must lie in (0, 1e6], got {rate}")
    scenario = _path(m["scenario"], f"{where}: scenario", base) if m.get("scenario") is not None else None
    if scenario is not None and sim != "markov":
        raise FleetError(f"{where}: a scenario drives the Markov robot; the physics robot's plant is its world")
    plant = _str(m.get("plant", "pioneer-2at"), f"{where}: plant")
    return RobotSpec(robot_id, _str(m["host"], f"{where}: host"), plant, sim, rate, scenario)


def _observer(data: Any, where: str) -> Observer:
    m = _mapping(data, where, _OBSERVER, _OBSERVER)
    return Observer(_name(m["name"], f"{where}: name"), _str(m["host"], f"{where}: host"))


def _shard(data: Any, where: str) -> Shard:
    m = _mapping(data, where, _SHARD, {"name", "host", "robots"})
    name = _name(m["name"], f"{where}: name")
    robots = tuple(_str(r, f"estimator shard {name}: robots") for r in _seq(m["robots"], f"shard {name}: robots"))
    if not robots:
        raise FleetError(f"estimator shard {name}: robots names no robot")
    if len(set(robots)) != len(robots):
        raise FleetError(f"estimator shard {name}: names a robot twice")
    mode = _str(m.get("mode", "cumulative"), f"estimator shard {name}: mode")
    return Shard(name, _str(m["host"], f"estimator shard {name}: host"), robots, mode)


# -- small readers ---------------------------------------------------------------------------------------


def _mapping(data: Any, where: str, known: set[str], required: set[str]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise FleetError(f"{where}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - known)
    if unknown:
        raise FleetError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    missing = sorted(required - set(data))
    if missing:
        raise FleetError(f"{where}: missing {', '.join(missing)}")
    return data


def _list(top: dict[str, Any], name: str, source: str) -> list[Any]:
    return _seq(top[name], f"{source}: {name}")


def _seq(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise FleetError(f"{where}: expected a list, got {type(value).__name__}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise FleetError(f"{where}: expected a name, got {value!r}")
    return value


def _name(value: Any, where: str) -> str:
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise FleetError(f"{where}: {value!r} is not a name of lowercase letters, digits and '-' (at most 41)")
    return value


def _plant_name(value: Any, where: str) -> str:
    try:
        return keys.check_name(value)
    except keys.KeyExprError as exc:
        raise FleetError(f"{where}: {exc}") from None


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FleetError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _path(value: Any, where: str, base: Path | None) -> Path:
    path = Path(_str(value, where))
    return path if path.is_absolute() or base is None else base / path


def _unique(names: list[str], what: str) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise FleetError(f"two {what}s are named {name!r}")
        seen.add(name)
