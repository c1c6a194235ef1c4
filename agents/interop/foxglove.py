"""`lmid foxglove [--port P] [--host H] [--robots ...]`: the lmid keys, live in Foxglove.

It subscribes to the robots' sensors, estimates and policies (with history, so the latest are there
at once) and republishes them on a Foxglove live server (the `foxglove-sdk`'s WebSocket server,
subprotocol `foxglove.sdk.v1`, on `--host`, default 127.0.0.1, and `--port`, default 8765; 0 picks a
free one and the ready line says which). In the Foxglove app: "Open connection", Foxglove WebSocket,
`ws://HOST:PORT`; `deploy/foxglove-layout.json` arranges the panels for robot r1. Per robot R:

| topic | schema | from |
|---|---|---|
| `/R/pose` | `foxglove.PoseInFrame` (frame `arena`) | `sensors/odometry` (the physics robot) |
| `/R/path` | `foxglove.PosesInFrame`, the last 2000 poses | `sensors/odometry` |
| `/R/laser` | `foxglove.LaserScan`, placed at the robot's pose in `arena` | `sensors/laser` |
| `/R/pi_tilde` | JSON `{n_events, pi_tilde: {state: {event: π̃}}, counts: {state: {event: n}}}` | `estimate/pi_tilde` |
| `/R/mu` | JSON `{n_events, policy, mu: {state: μ}, mu_supervised: {state: μ}}` | `estimate/mu` |
| `/R/policy` | JSON `{version, based_on, disabled: ["state:event", ...], n_disabled}` | `policy` |
| `/R/policy_active` | JSON `{version, disabled}`, what the robot acknowledged it runs | `policy/active` |
| `/R/status` | JSON `{n_events, rule_1, perron_frobenius, gaps, prior_rows}` | `estimate/status` |
| `/R/events` | JSON `{seq, t, state, event, next, policy}`, one per event | `events`, or its generator's batch |
| `/R/diagnostics` | JSON `{agent, t, counts, reason, detail}`, per agent that reports | `diagnostics/*` |
| `/R/plant` | JSON, the robot's plant in the plant-file format | the `plant` queryable |
| `/fleet/P/pi_tilde`, `/fleet/P/mu` | as above, pooled over the robots of plant P | `lmid/fleet/estimate/P/...` |

Every channel but the sensors', the path and the events keeps its latest message: a viewer that
connects later (after the policy was decided, say) is sent it the moment it subscribes, as a zenoh
subscriber with history gets the latest at once.

The JSON fields are keyed by state and event names, so a Plot panel plots `/r1/mu.mu.q0` or
`/r1/pi_tilde.pi_tilde.q1.X` directly. Poses are sent at most `POSE_HZ` times a second and the
path at most twice a second (the physics robot runs 20× faster than real time). Everything is
decoded through `protocol.inbound` first: what an lmid agent would refuse is not shown.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser, seconds
from agents.common.runtime import add_zenoh_flags, parse_selection, run_agent
from protocol import inbound, keys
from protocol.errors import InputError, Rejected
from protocol.plant_io import plant_to_mapping

FRAME = "arena"
PATH_POSES = 2000
POSE_HZ = 30.0
PATH_HZ = 2.0
DEFAULT_PORT = 8765
PLANT_RETRY_S = 5.0  # a plant query that got no answer (a busy robot, a slow link) is asked again this much later
LATE_VIEWER_S = 0.05  # how soon a viewer that subscribes gets the latest message of a channel

PI_TILDE_SCHEMA = {
    "title": "lmid.foxglove.pi_tilde",
    "type": "object",
    "properties": {"n_events": {"type": "integer"}, "pi_tilde": {"type": "object"}, "counts": {"type": "object"}},
}
MU_SCHEMA = {
    "title": "lmid.foxglove.mu",
    "type": "object",
    "properties": {
        "n_events": {"type": "integer"},
        "policy": {"type": "integer"},
        "mu": {"type": "object"},
        "mu_supervised": {"type": "object"},
    },
}
POLICY_SCHEMA = {
    "title": "lmid.foxglove.policy",
    "type": "object",
    "properties": {
        "version": {"type": "integer"},
        "based_on": {"type": "integer"},
        "disabled": {"type": "array", "items": {"type": "string"}},
        "n_disabled": {"type": "integer"},
    },
}


def _object(title: str, **fields: str) -> dict[str, Any]:
    return {
        "title": f"lmid.foxglove.{title}",
        "type": "object",
        "properties": {k: {"type": v} for k, v in fields.items()},
    }


POLICY_ACTIVE_SCHEMA = _object("policy_active", version="integer", disabled="array")
STATUS_SCHEMA = _object(
    "status", n_events="integer", rule_1="object", perron_frobenius="object", gaps="object", prior_rows="array"
)
EVENT_SCHEMA = _object(
    "event", seq="integer", t="number", state="string", event="string", next="string", policy="integer"
)
DIAGNOSTICS_SCHEMA = _object(
    "diagnostics", agent="string", t="number", counts="object", reason="string", detail="string"
)
PLANT_SCHEMA = _object("plant", name="string", states="array", events="array", transitions="array")
STREAMS = ("pose", "path", "laser", "events")  # channels of a stream; every other keeps its latest message


@dataclass(frozen=True)
class FoxgloveConfig:
    robots: tuple[str, ...] | None
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    duration_s: float | None = None

    def __post_init__(self) -> None:
        for robot in self.robots or ():
            keys.check_id(robot)
        if not 0 <= self.port <= 65535:
            raise InputError(f"--port must lie in [0, 65535], got {self.port}")


def quaternion(heading_rad: float) -> dict[str, float]:
    """The rotation by `heading_rad` about z."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(heading_rad / 2), "w": math.cos(heading_rad / 2)}


def pi_tilde_view(value: inbound.PiTildeEstimate) -> dict[str, Any]:
    """Π̃ and the counts keyed by state and event, only where the estimate or a count is not 0."""
    rows: dict[str, dict[str, float]] = {}
    counts: dict[str, dict[str, int]] = {}
    for i, state in enumerate(value.states):
        for j, event in enumerate(value.events):
            if value.pi_tilde[i, j] or value.counts[i, j]:
                rows.setdefault(state, {})[event] = float(value.pi_tilde[i, j])
                counts.setdefault(state, {})[event] = int(value.counts[i, j])
    return {"n_events": value.n_events, "pi_tilde": rows, "counts": counts}


def mu_view(value: inbound.MuEstimate) -> dict[str, Any]:
    return {
        "n_events": value.n_events,
        "policy": value.policy,
        "mu": dict(zip(value.states, value.mu.tolist(), strict=True)),
        "mu_supervised": dict(zip(value.states, value.mu_supervised.tolist(), strict=True)),
    }


def policy_view(value: inbound.Policy) -> dict[str, Any]:
    disabled = [f"{state}:{event}" for state, event in value.disabled]
    return {"version": value.version, "based_on": value.based_on, "disabled": disabled, "n_disabled": len(disabled)}


def status_view(value: inbound.StatusEstimate) -> dict[str, Any]:
    """The stopping rules without their per-state lists (`lmid watch --robot` has those), the gaps and prior rows."""
    rule_1 = {k: v for k, v in value.gaussian.items() if k != "per_state"}
    rule_2 = {k: v for k, v in value.perron_frobenius.items() if k != "per_state"}
    return {
        "n_events": value.n_events,
        "rule_1": rule_1,
        "perron_frobenius": rule_2,
        "gaps": value.gaps,
        "prior_rows": list(value.prior_rows),
    }


def event_view(event: dict[str, Any]) -> dict[str, Any]:
    return {k: event[k] for k in ("seq", "t", "state", "event", "next", "policy")}


def diagnostic_view(value: inbound.Diagnostic) -> dict[str, Any]:
    return {"agent": value.agent, "t": value.t, "counts": value.counts, "reason": value.reason, "detail": value.detail}


class Subscriptions:
    """Which topics viewers subscribed to, kept until the bridge's main loop takes them: the server's
    listener (`listener`) appends to it on the SDK's own thread, and does nothing else there."""

    def __init__(self) -> None:
        self.topics: deque[str] = deque()

    def listener(self) -> Any:
        """A `foxglove.websocket.ServerListener` that notes every subscription here."""
        from foxglove.websocket import ServerListener

        topics = self.topics

        class Noting(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                topics.append(channel.topic)

        return Noting()

    def take(self) -> list[str]:
        taken = []
        while self.topics:
            taken.append(self.topics.popleft())
        return taken


class FoxgloveBridge:
    """Decodes lmid samples and logs them on Foxglove channels (created on first use)."""

    def __init__(
        self,
        config: FoxgloveConfig,
        bus: Bus,
        subscriptions: Subscriptions | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        import foxglove  # only the bridge needs the SDK

        self.fx = foxglove
        self.bus = bus
        self.clock = clock
        self.subscriptions = subscriptions or Subscriptions()
        self.channels: dict[str, Any] = {}
        self.latest: dict[str, dict[str, Any]] = {}  # per latest-value topic, its last message
        self.paths: dict[str, deque[Any]] = {}
        self.sent_at: dict[str, float] = {}
        self.plants: set[str] = set()  # robots whose plant is on its channel
        self.plant_asked: dict[str, float] = {}  # per robot without one, when its plant may be asked again
        self.refused = 0
        self.robots = set(config.robots) if config.robots else None
        robots = list(config.robots) if config.robots else None
        for chunks, history in ((("sensors", "odometry"), False), (("sensors", "laser"), False),
                                (("estimate", "*"), True), (("policy",), True), (("policy", "active"), True),
                                (("events",), False), (("diagnostics", "*"), True)):  # fmt: skip
            for key in keys.robot_pattern(robots, *chunks):
                bus.subscribe(key, history=history)
        bus.subscribe(f"{keys.ROOT}/{keys.FLEET}/estimate/*/*", history=True)
        bus.subscribe(keys.generator_events(None))  # generators that batch their robots' events

    def handle(self, sample: Sample, now: float) -> None:
        try:
            route = keys.route(sample.key)
            if isinstance(route.target, keys.Generator):  # a generator's events of all its robots
                for key, payload in inbound.per_robot(sample.key, sample.payload):
                    if self.robots is None or keys.robot_of(key) in self.robots:
                        self.handle(Sample(key, payload), now)
                return
            value = inbound.read(sample.key, sample.payload)
        except Rejected:
            self.refused += 1
            return
        target = route.target
        if isinstance(target, keys.Shard | keys.Generator):
            return  # a shard's batch: the bridge shows each robot's own keys
        where = f"fleet/{target.plant}" if isinstance(target, keys.Fleet) else target.id
        if isinstance(value, inbound.SensorReading):
            self._sensor(where, value)
        elif isinstance(value, inbound.PiTildeEstimate):
            self._json(f"/{where}/pi_tilde", PI_TILDE_SCHEMA, pi_tilde_view(value))
        elif isinstance(value, inbound.MuEstimate):
            self._json(f"/{where}/mu", MU_SCHEMA, mu_view(value))
        elif isinstance(value, inbound.Policy):
            self._json(f"/{where}/policy", POLICY_SCHEMA, policy_view(value))
        elif isinstance(value, inbound.PolicyAck):
            view = {"version": value.version, "disabled": [f"{s}:{e}" for s, e in value.disabled]}
            self._json(f"/{where}/policy_active", POLICY_ACTIVE_SCHEMA, view)
        elif isinstance(value, inbound.StatusEstimate):
            self._json(f"/{where}/status", STATUS_SCHEMA, status_view(value))
        elif isinstance(value, inbound.EventMaps):
            for event in value.events:
                self._json(f"/{where}/events", EVENT_SCHEMA, event_view(event))
        elif isinstance(value, inbound.Diagnostic):
            self._json(f"/{where}/diagnostics", DIAGNOSTICS_SCHEMA, diagnostic_view(value))
        if (
            isinstance(route.target, keys.Robot)
            and where not in self.plants
            and now >= self.plant_asked.get(where, -1e18)
        ):
            self.plant_asked[where] = now + PLANT_RETRY_S  # asked again then, until the robot's plant answers
            self.bus.request(keys.plant(where), functools.partial(self._plant, where))

    def _plant(self, robot: str, replies: list[Sample]) -> None:
        for sample in replies:
            try:
                reply = inbound.read(sample.key, sample.payload)
            except Rejected:
                self.refused += 1
                continue
            if isinstance(reply, inbound.PlantReply):
                self.plants.add(robot)
                self._json(f"/{robot}/plant", PLANT_SCHEMA, plant_to_mapping(reply.plant))
                return

    def _channel(self, topic: str, make: Callable[[], Any]) -> Any:
        channel = self.channels.get(topic)
        if channel is None:
            channel = self.channels[topic] = make()
        return channel

    def _json(self, topic: str, schema: dict[str, Any], message: dict[str, Any]) -> None:
        self._channel(topic, lambda: self.fx.Channel(topic, schema=schema)).log(message)
        if topic.rsplit("/", 1)[-1] not in STREAMS:
            self.latest[topic] = message

    def _due(self, topic: str, hz: float) -> bool:
        now = self.clock()
        if now - self.sent_at.get(topic, -math.inf) < 1.0 / hz:
            return False
        self.sent_at[topic] = now
        return True

    def _sensor(self, robot: str, value: inbound.SensorReading) -> None:
        from foxglove import channels, messages

        reading, stamp = value.reading, messages.Timestamp.from_epoch_secs(time.time())
        if value.name == "odometry":
            pose = self._pose(reading)
            self.paths.setdefault(robot, deque(maxlen=PATH_POSES)).append(pose)
            if self._due(f"/{robot}/pose", POSE_HZ):
                channel = self._channel(f"/{robot}/pose", lambda: channels.PoseInFrameChannel(f"/{robot}/pose"))
                channel.log(messages.PoseInFrame(timestamp=stamp, frame_id=FRAME, pose=pose))
            if self._due(f"/{robot}/path", PATH_HZ):
                channel = self._channel(f"/{robot}/path", lambda: channels.PosesInFrameChannel(f"/{robot}/path"))
                channel.log(messages.PosesInFrame(timestamp=stamp, frame_id=FRAME, poses=list(self.paths[robot])))
        elif value.name == "laser":
            path = self.paths.get(robot)
            pose = path[-1] if path else self._pose({"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0})
            scan = messages.LaserScan(
                timestamp=stamp,
                frame_id=FRAME,
                pose=pose,
                start_angle=float(reading["angle_min_rad"]),
                end_angle=float(reading["angle_max_rad"]),
                ranges=[float(r) for r in reading["ranges_m"]],
            )
            self._channel(f"/{robot}/laser", lambda: channels.LaserScanChannel(f"/{robot}/laser")).log(scan)

    def _pose(self, reading: dict[str, Any]) -> Any:
        from foxglove import messages

        q = quaternion(float(reading["heading_rad"]))
        return messages.Pose(
            position=messages.Vector3(x=float(reading["x_m"]), y=float(reading["y_m"]), z=0.0),
            orientation=messages.Quaternion(**q),
        )

    def tick(self, now: float) -> float:
        """Send each topic a viewer just subscribed to its latest message (to every subscriber of it:
        the others get the same value again, which a latest-value channel allows)."""
        for topic in dict.fromkeys(self.subscriptions.take()):
            message = self.latest.get(topic)
            if message is not None:
                self.channels[topic].log(message)
        return LATE_VIEWER_S

    def close(self, now: float) -> None:
        for channel in self.channels.values():
            channel.close()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid foxglove", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"port of the live server (default {DEFAULT_PORT}; 0: any free one)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> FoxgloveConfig:
    return FoxgloveConfig(parse_selection(args.robots), args.host, args.port, args.duration_s)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    try:
        import foxglove
    except ImportError:
        raise InputError("lmid foxglove needs the Foxglove SDK: pip install 'lmid[foxglove]'") from None
    subscriptions = Subscriptions()
    try:
        server = foxglove.start_server(
            name="lmid", host=config.host, port=config.port, server_listener=subscriptions.listener()
        )
    except RuntimeError as exc:
        raise InputError(f"cannot serve on {config.host}:{config.port}: {exc}") from None
    ready = f"lmid foxglove: ready, serving ws://{config.host}:{server.port} (foxglove.sdk.v1)"
    try:
        return run_agent(args, config.duration_s, lambda bus: FoxgloveBridge(config, bus, subscriptions), ready)
    finally:
        server.stop()
