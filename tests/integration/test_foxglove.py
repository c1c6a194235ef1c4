"""`lmid foxglove`: a WebSocket client speaking `foxglove.sdk.v1` decodes a message of every channel.

The test publishes a physics robot's odometry and laser, its estimates and its policy on a real
router; the bridge runs as its own process. Protobuf channels are decoded with the schema the server
advertises (a FileDescriptorSet), JSON ones with json; the values must be the ones published.
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from agents.common.runtime import ZenohSettings, open_bus
from protocol import keys, messages
from protocol.plant_io import load_plant, plant_to_mapping
from tests.integration.processes import Agents, free_endpoint, wait_until

ROBOT = "f1"
LATEST = ("mu", "pi_tilde", "policy", "policy_active", "status", "diagnostics", "plant")  # kept for late viewers
TOPICS = {f"/{ROBOT}/{name}" for name in ("pose", "path", "laser", "events", *LATEST)}


def lmid_messages(plant) -> list[tuple[str, str, dict]]:
    n = plant.n_states
    head = {"robot": ROBOT, "plant": plant.name, "seq": 5, "t": 1.0}
    mu = np.linspace(-0.5, 0.5, n)
    return [
        (keys.sensor(ROBOT, "odometry"), "odometry",
         {"robot": ROBOT, "t": 3.0, "x_m": 2.5, "y_m": 1.25, "heading_rad": 0.5, "v_mm_s": 100.0, "omega_deg_s": 0.0}),
        (keys.sensor(ROBOT, "laser"), "laser",
         {"robot": ROBOT, "t": 3.0, "angle_min_rad": -1.5, "angle_max_rad": 1.5, "angle_increment_rad": 1.0,
          "range_min_m": 0.1, "range_max_m": 8.0, "ranges_m": [1.0, 2.5, 3.75, 8.0]}),
        (keys.estimate(ROBOT, "mu"), "mu",
         {**head, "states": list(plant.state_names), "mu": mu.tolist(), "mu_supervised": (mu + 0.1).tolist(),
          "policy": 2, "n_events": 40}),
        (keys.estimate(ROBOT, "pi_tilde"), "pi_tilde",
         {**head, "theta": plant.theta.tolist(), "states": list(plant.state_names), "events": list(plant.event_names),
          "pi_tilde": plant.pi_nominal.tolist(), "counts": (plant.defined * 3).tolist(), "n_events": 40,
          "concentration": [1.0] * n, "mode": "cumulative"}),
        (keys.policy(ROBOT), "policy",
         {"robot": ROBOT, "version": 2, "t": 1.0, "disabled": [["q2", "i"], ["q3", "i"]], "based_on": 5}),
        (keys.policy_active(ROBOT), "policy_active",
         {"robot": ROBOT, "version": 2, "t": 1.1, "disabled": [["q2", "i"], ["q3", "i"]]}),
        (keys.estimate(ROBOT, "status"), "status",
         {**head, "n_events": 40, "gaussian": {"met": False, "per_state": []}, "perron_frobenius": {"met_at": 0},
          "prior_rows": ["q16"], "intervals": {}, "gaps": {"missing": 0, "declared": []}}),
        (keys.events(ROBOT), "event",
         {"robot": ROBOT, "seq": 41, "t": 1.2, "state": "q0", "event": "s", "next": "q1", "policy": 2}),
        (keys.diagnostics(ROBOT, "estimator"), "diagnostics",
         {"robot": ROBOT, "agent": "estimator", "t": 1.3, "counts": {"drift": 1}, "reason": "drift", "detail": "q1"}),
    ]  # fmt: skip


def decoder(channel: dict):
    if channel["encoding"] == "json":
        return lambda data: json.loads(data)
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    message = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    return message.FromString


async def first_of_each(port: int, publish, timeout_s: float, wanted: set[str] = TOPICS) -> dict[str, object]:
    """Subscribe to every channel advertised; keep calling `publish` (when nothing comes for 0.25 s)
    until one message of each of `wanted` came."""
    decoded: dict[str, object] = {}
    channels: dict[int, dict] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        deadline = time.monotonic() + timeout_s
        while not set(decoded) >= wanted and time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.25)
            except TimeoutError:
                publish()
                # a subscription the server refused as "unknown channel" (one sent while the channel it had just
                # advertised was still being registered) is sent again, under a new id, for what has not come
                again = [(sid, c) for sid, c in channels.items() if c["topic"] not in decoded and not c.get("again")]
                if again:
                    renewed = [
                        {"id": len(channels) + k + 1, "channelId": c["channelId"]} for k, (_, c) in enumerate(again)
                    ]
                    for subscription, (_, channel) in zip(renewed, again, strict=True):
                        channel["again"] = True
                        channels[subscription["id"]] = {**channel, "again": True}
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": renewed}))
                continue
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in {s["channelId"] for s in channels.values()}]
                    subscriptions = [{"id": len(channels) + k + 1, "channelId": c["id"]} for k, c in enumerate(new)]
                    for subscription, channel in zip(subscriptions, new, strict=True):
                        channels[subscription["id"]] = {
                            **channel,
                            "channelId": channel["id"],
                            "decode": decoder(channel),
                        }
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                continue
            opcode, subscription, _log_time = struct.unpack_from("<BIQ", frame)
            assert opcode == 1
            channel = channels[subscription]
            decoded.setdefault(channel["topic"], channel["decode"](frame[13:]))
    return decoded


@pytest.mark.timeout(200)
def test_a_foxglove_client_decodes_every_channel(tmp_path):
    agents = Agents(tmp_path)
    endpoint = free_endpoint()
    plant = load_plant("pioneer-2at")
    try:
        agents.start("router", "router", "--listen", endpoint)
        wait_until(lambda: "listening" in agents.log("router"), 60, "the router")
        agents.start("foxglove", "foxglove", "--port", "0", "--connect", endpoint)
        ready = wait_until(lambda: re.search(r"ws://127\.0\.0\.1:(\d+)", agents.log("foxglove")), 60, "the bridge")
        port = int(ready.group(1))
        with open_bus(ZenohSettings((endpoint,), connect_timeout_s=90)) as bus:
            sent = lmid_messages(plant)
            reply = messages.encode("plant", {"robot": ROBOT, "plant": plant_to_mapping(plant)})
            bus.serve(keys.plant(ROBOT), lambda key, _: [(key, reply)])
            answering = threading.Event()
            answer = threading.Thread(target=serve_until, args=(bus, answering), daemon=True)
            answer.start()

            def publish() -> None:
                for key, kind, fields in sent:
                    bus.publish(key, messages.encode(kind, fields))

            got = asyncio.run(first_of_each(port, publish, 90.0))
            # a viewer that connects now, with nothing published any more, is sent every latest value at once
            late = asyncio.run(first_of_each(port, lambda: None, 10.0, {f"/{ROBOT}/{name}" for name in LATEST}))
            answering.set()
            answer.join(10)
    finally:
        codes = agents.stop_all()
        print(agents.log("foxglove"))
    assert codes["foxglove"] == 0
    assert set(got) >= TOPICS, f"no message on {sorted(TOPICS - set(got))}"
    pose, path, laser = got[f"/{ROBOT}/pose"], got[f"/{ROBOT}/path"], got[f"/{ROBOT}/laser"]
    assert (pose.frame_id, pose.pose.position.x, pose.pose.position.y) == ("arena", 2.5, 1.25)
    assert pose.pose.orientation.z == pytest.approx(np.sin(0.25)) and pose.pose.orientation.w == pytest.approx(
        np.cos(0.25)
    )
    assert len(path.poses) >= 1 and path.poses[-1].position.x == 2.5
    assert list(laser.ranges) == [1.0, 2.5, 3.75, 8.0] and (laser.start_angle, laser.end_angle) == (-1.5, 1.5)
    assert laser.pose.position.x == 2.5  # placed where the robot is
    mu = got[f"/{ROBOT}/mu"]
    assert mu["mu"]["q0"] == -0.5 and mu["policy"] == 2 and mu["n_events"] == 40
    pi_tilde = got[f"/{ROBOT}/pi_tilde"]
    assert (
        pi_tilde["pi_tilde"]["q0"]["s"] == plant.pi_nominal[0, plant.event_index["s"]]
        and pi_tilde["counts"]["q0"]["s"] == 3
    )
    assert got[f"/{ROBOT}/policy"] == {"version": 2, "based_on": 5, "disabled": ["q2:i", "q3:i"], "n_disabled": 2}
    assert got[f"/{ROBOT}/policy_active"] == {"version": 2, "disabled": ["q2:i", "q3:i"]}
    assert got[f"/{ROBOT}/events"] == {"seq": 41, "t": 1.2, "state": "q0", "event": "s", "next": "q1", "policy": 2}
    assert got[f"/{ROBOT}/status"]["prior_rows"] == ["q16"] and "per_state" not in got[f"/{ROBOT}/status"]["rule_1"]
    assert got[f"/{ROBOT}/diagnostics"]["counts"] == {"drift": 1}
    assert got[f"/{ROBOT}/plant"]["name"] == plant.name
    assert set(late) == {f"/{ROBOT}/{name}" for name in LATEST}, f"a late viewer missed {set(TOPICS) - set(late)}"
    assert late[f"/{ROBOT}/policy"] == got[f"/{ROBOT}/policy"]


def serve_until(bus, done: threading.Event) -> None:
    """Answer the bridge's plant query (queries are answered inside `poll`) until `done`."""
    while not done.is_set():
        bus.poll(0.05)


def test_the_shipped_layout_shows_what_the_bridge_publishes(pioneer):
    """Every topic of deploy/foxglove-layout.json is one the bridge publishes for r1, and every plotted
    path names a field its messages have (μ per state, π̃ per transition of the plant)."""
    layout = json.loads((Path(__file__).resolve().parents[2] / "deploy" / "foxglove-layout.json").read_text())
    text = json.dumps(layout)
    published = {f"/r1/{name}" for name in ("pose", "path", "laser", "mu", "pi_tilde", "policy")}
    assert set(re.findall(r'"(/r1/[a-z_]+)', text)) <= published
    paths = re.findall(r'"value": "(/r1/[^"]+)"', json.dumps(layout, indent=1))
    assert len(paths) == 9
    for path in paths:
        topic, *fields = path.split(".")
        if topic == "/r1/mu":
            assert fields[0] in ("mu", "mu_supervised") and fields[1] in pioneer.state_names
        else:
            assert topic == "/r1/pi_tilde" and fields[0] == "pi_tilde"
            assert pioneer.defined[pioneer.state_index[fields[1]], pioneer.event_index[fields[2]]]
