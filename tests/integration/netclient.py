"""Test-side zenoh clients that run inside a test host's network namespace (`ip netns exec ...`).

    python -m tests.integration.netclient probe CONFIG
        an honest observer: subscribes to lmid/**, and answers "state" on stdin with one JSON line on
        stdout (latest estimates, heads, acknowledged policies, and the rogue payloads it received);
    python -m tests.integration.netclient attack PLAN.json
        a rogue client: tries every attempt of the plan, then prints what happened as one JSON line.

The probe also answers "counted ROBOT N AFTER" (when that robot's mu first counted N events,
received after the time AFTER) and "head ROBOT AFTER" (when its first head after AFTER arrived).

A payload a rogue sends carries `"rogue": TAG`, so the probe counts exactly the rogue's samples
that got through, per key. The probe is a session of its own: a publisher's session would deliver
to itself without the router, and so prove nothing about the router's access control.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from agents.common.runtime import ZenohSettings, client_config
from protocol import messages


def probe(config: Path) -> None:
    lock = threading.Lock()
    state: dict[str, Any] = {
        "mu": {}, "pi_tilde": {}, "gaps": {}, "head": {}, "active": {}, "policy": {}, "fleet": {}, "rogue": {},
        "behind": {}, "said": {},
    }  # fmt: skip
    history: dict[str, list[tuple[float, int]]] = {}  # per robot: (when received, n_events) of each new mu
    heads: dict[str, list[float]] = {}  # per robot: when each head was received

    def on_sample(sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        parts = key.split("/")
        with lock:
            if b"rogue" in payload:
                tag = _tag(payload)
                if tag is not None:
                    counted = state["rogue"].setdefault(tag, {})
                    counted[key] = counted.get(key, 0) + 1
            if parts[1] == "fleet" and parts[-1] == "pi_tilde":
                m = messages.decode("pi_tilde", payload)
                state["fleet"][parts[3]] = {"n_events": m["n_events"], "counts": m["counts"]}
            elif parts[2:] == ["estimate", "mu"]:
                n = messages.decode("mu", payload)["n_events"]
                if n != state["mu"].get(parts[1]):
                    history.setdefault(parts[1], []).append((time.time(), n))
                state["mu"][parts[1]] = n
            elif parts[2:] == ["estimate", "pi_tilde"]:
                m = messages.decode("pi_tilde", payload)
                heard = state["pi_tilde"].get(parts[1], {}).get("heard", 0) + 1
                state["pi_tilde"][parts[1]] = {"n_events": m["n_events"], "counts": m["counts"], "heard": heard}
            elif parts[2:] == ["estimate", "status"]:
                m = messages.decode("status", payload)
                state["gaps"][parts[1]] = m["gaps"]["missing"]
                state["behind"][parts[1]] = [m.get("behind_s", 0.0), m.get("dropped_heads", 0)]
            elif parts[2:] == ["diagnostics", "estimator"]:  # the latest detail per reason, for failures to show
                m = messages.decode("diagnostics", payload)
                state["said"].setdefault(parts[1], {})[m["reason"]] = m["detail"][:300]
            elif parts[2:] == ["events", "head"]:
                m = messages.decode("head", payload)
                state["head"][parts[1]] = [m["seq"], m["t"]]
                heads.setdefault(parts[1], []).append(time.time())
            elif parts[2:] == ["policy"] and b"rogue" not in payload:
                m = messages.decode("policy", payload)
                state["policy"][parts[1]] = [m["version"], sorted(map(tuple, m["disabled"])), time.time()]
            elif parts[2:] == ["policy", "active"]:
                m = messages.decode("policy_active", payload)
                state["active"][parts[1]] = [m["version"], sorted(map(tuple, m["disabled"])), time.time()]

    with zenoh.open(client_config(ZenohSettings(config_file=config, connect_timeout_s=30))) as session:
        subscriber = session.declare_subscriber("lmid/**", on_sample)
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            words = line.split()
            with lock:
                if words == ["state"]:
                    answer: Any = state
                elif words[:1] == ["counted"]:  # counted ROBOT N AFTER: when its mu first counted N, after AFTER
                    robot, n, after = words[1], int(words[2]), float(words[3])
                    answer = next((t for t, k in history.get(robot, []) if k >= n and t > after), None)
                elif words[:1] == ["head"]:  # head ROBOT AFTER: when its first head after AFTER came
                    answer = next((t for t in heads.get(words[1], []) if t > float(words[2])), None)
                else:
                    answer = {"error": f"unknown command {line.strip()!r}"}
                text = json.dumps(answer)
            print(text, flush=True)
        subscriber.undeclare()


def _tag(payload: bytes) -> str | None:
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError):
        return None
    items = data if isinstance(data, list) else [data]
    for item in items:
        if isinstance(item, dict) and isinstance(item.get("rogue"), str):
            return item["rogue"]
    return None


def attack(plan_path: Path) -> None:
    """Each attempt: {"name", "config", "puts": [[key, payload-map], ...], "repeat", "subscribe": key?}.

    The attempts run at once, each on a thread with a session of its own: none depends on another
    (what one puts carries its tag, and the subscriber of another leaves rogue payloads out), and one
    after the other their connect timeouts, puts and listening took most of the test's time."""
    plan = json.loads(plan_path.read_text())
    with ThreadPoolExecutor(len(plan["attempts"])) as pool:
        results = list(pool.map(_attempt, plan["attempts"]))
    print(json.dumps(results), flush=True)


def _attempt(attempt: dict[str, Any]) -> dict[str, Any]:
    config = client_config(ZenohSettings(config_file=Path(attempt["config"]), connect_timeout_s=1))
    result: dict[str, Any] = {"name": attempt["name"]}
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        result.update(connected=False, error=str(exc).splitlines()[0][:200])
        return result
    with session:
        heard: list[str] = []
        subscriber = None
        if attempt.get("subscribe"):

            def on_heard(sample: zenoh.Sample, h: list[str] = heard) -> None:
                if b"rogue" not in sample.payload.to_bytes():  # its own puts come back from its session
                    h.append(str(sample.key_expr))

            subscriber = session.declare_subscriber(attempt["subscribe"], on_heard)
        sent = 0
        for _ in range(attempt.get("repeat", 1)):
            for key, fields in attempt["puts"]:
                session.put(key, msgpack.packb({**fields, "rogue": attempt["tag"]}, use_bin_type=True))
                sent += 1
            time.sleep(0.05)  # spreads the puts over a second or so: not a synchronisation
        if subscriber is not None:
            time.sleep(attempt.get("listen_s", 0.0))  # how long the rogue listens for what it may not read
            subscriber.undeclare()
        result.update(connected=True, sent=sent, heard=len(heard), ended_at=time.time())
    return result


if __name__ == "__main__":
    {"probe": probe, "attack": attack}[sys.argv[1]](Path(sys.argv[2]))
