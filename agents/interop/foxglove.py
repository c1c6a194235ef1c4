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
| `/fleet/P/pi_tilde`, `/fleet/P/mu` | as above, pooled over the robots of plant P | `lmid/fleet/estimate/P/...` |

The JSON fields are keyed by state and event names, so a Plot panel plots `/r1/mu.mu.q0` or
`/r1/pi_tilde.pi_tilde.q1.X` directly. Poses are sent at most `POSE_HZ` times a second and the
path at most twice a second (the physics robot runs 20× faster than real time). Everything is
decoded through `protocol.inbound` first: what an lmid agent would refuse is not shown.
"""

from __future__ import annotations

import argparse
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

FRAME = "arena"
PATH_POSES = 2000
POSE_HZ = 30.0
PATH_HZ = 2.0
DEFAULT_PORT = 8765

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


class FoxgloveBridge:
    """Decodes lmid samples and logs them on Foxglove channels (created on first use)."""

    def __init__(self, config: FoxgloveConfig, bus: Bus, clock: Callable[[], float] = time.monotonic) -> None:
        import foxglove  # only the bridge needs the SDK

        self.fx = foxglove
        self.clock = clock
        self.channels: dict[str, Any] = {}
        self.paths: dict[str, deque[Any]] = {}
        self.sent_at: dict[str, float] = {}
        self.refused = 0
        robots = list(config.robots) if config.robots else None
        for chunks, history in ((("sensors", "odometry"), False), (("sensors", "laser"), False),
                                (("estimate", "*"), True), (("policy",), True)):  # fmt: skip
            for key in keys.robot_pattern(robots, *chunks):
                bus.subscribe(key, history=history)
        bus.subscribe(f"{keys.ROOT}/{keys.FLEET}/estimate/*/*", history=True)

    def handle(self, sample: Sample, now: float) -> None:
        try:
            value = inbound.read(sample.key, sample.payload)
        except Rejected:
            self.refused += 1
            return
        route = keys.route(sample.key)
        target = route.target
        where = f"fleet/{target.plant}" if isinstance(target, keys.Fleet) else target.id
        if isinstance(value, inbound.SensorReading):
            self._sensor(where, value)
        elif isinstance(value, inbound.PiTildeEstimate):
            self._json(f"/{where}/pi_tilde", PI_TILDE_SCHEMA, pi_tilde_view(value))
        elif isinstance(value, inbound.MuEstimate):
            self._json(f"/{where}/mu", MU_SCHEMA, mu_view(value))
        elif isinstance(value, inbound.Policy):
            self._json(f"/{where}/policy", POLICY_SCHEMA, policy_view(value))

    def _channel(self, topic: str, make: Callable[[], Any]) -> Any:
        channel = self.channels.get(topic)
        if channel is None:
            channel = self.channels[topic] = make()
        return channel

    def _json(self, topic: str, schema: dict[str, Any], message: dict[str, Any]) -> None:
        self._channel(topic, lambda: self.fx.Channel(topic, schema=schema)).log(message)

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
        return 0.5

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
    try:
        server = foxglove.start_server(name="lmid", host=config.host, port=config.port)
    except RuntimeError as exc:
        raise InputError(f"cannot serve on {config.host}:{config.port}: {exc}") from None
    ready = f"lmid foxglove: ready, serving ws://{config.host}:{server.port} (foxglove.sdk.v1)"
    try:
        return run_agent(args, config.duration_s, lambda bus: FoxgloveBridge(config, bus), ready)
    finally:
        server.stop()
