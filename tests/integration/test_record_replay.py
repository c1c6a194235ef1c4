"""Record a live run, replay it into a fresh estimator, and identify it offline: the same estimates.

One live run (router, event generator, estimator, supervisor, a Markov robot and `lmid record`) on a
plant whose optimum disables events, so the recording holds policies and censored counts. Then:
- the recording's events are the durable log's, seq by seq, field by field;
- `lmid replay` into a new estimator (fresh state) reproduces the recorded estimates: every
  complete estimate the two runs both published at the same n_events is equal in its deterministic
  fields (`DETERMINISTIC`), bit for bit; μ under the policy is compared where both name the same
  policy. An estimate is complete when the estimator knew the disabled set of every policy version
  it had counted events under (its Π̃ groups add up to its counts). A policy and the first events
  under it travel on different keys into different queues of the estimator, so, live or replayed,
  an estimate now and then counts events of a version whose policy has not reached it yet; it
  leaves them out of Π̃ until the policy comes, and which estimates that touches depends on timing;
- `identify --from` the recording gives the final recorded estimate.
Not reproducible, so not compared: seq and t (the estimator's clock) and the μ intervals (64 random
draws, refreshed once a second, so they depend on when estimates were published).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from agents.interop.client import Client
from agents.offline.reports import identify_from, read_source
from estimator.stopping import StoppingConfig
from protocol import inbound, keys
from protocol.plant_io import load_plant, plant_from_mapping, plant_to_mapping
from protocol.recording import Recording
from robot_sim.eventgen import published
from robot_sim.eventlog import scan
from tests.integration.processes import Agents, free_endpoint, wait_until

EVENTS = 1200
DETERMINISTIC = {
    "mu": ("states", "mu", "n_events"),
    "pi_tilde": ("theta", "states", "events", "pi_tilde", "counts", "n_events", "concentration", "mode", "groups"),
    "status": ("n_events", "gaussian", "perron_frobenius", "prior_rows", "gaps"),
}
SUPERVISED = ("mu_supervised", "policy")  # compared where both estimates name the same policy
INTERVALS = ("level", "pi_tilde_lo", "pi_tilde_hi")  # the μ intervals are random draws


def q16_plant(folder: Path) -> Path:
    """The Pioneer with χ(q16) = −0.2, whose optimum disables four events."""
    mapping = plant_to_mapping(load_plant("pioneer-2at"))
    mapping["name"] = "pioneer-q16"
    next(s for s in mapping["states"] if s["name"] == "q16")["chi"] = -0.2
    path = folder / "q16.yaml"
    path.write_text(yaml.safe_dump(mapping, sort_keys=False))
    return path


def deterministic(kind: str, fields: dict[str, Any]) -> dict[str, Any]:
    chosen = {name: fields[name] for name in DETERMINISTIC[kind]}
    if kind == "status":
        chosen["intervals"] = {name: fields["intervals"][name] for name in INTERVALS}
    return chosen


def as_fields(value: inbound.Estimate) -> tuple[str, dict[str, Any]]:
    """A typed estimate (as the client gives it) back in the wire's shape, to compare with a recording."""
    if isinstance(value, inbound.MuEstimate):
        return "mu", {
            "states": list(value.states), "mu": value.mu.tolist(), "mu_supervised": value.mu_supervised.tolist(),
            "policy": value.policy, "n_events": value.n_events, "seq": value.seq,
        }  # fmt: skip
    if isinstance(value, inbound.PiTildeEstimate):
        return "pi_tilde", {
            "theta": value.theta.tolist(), "states": list(value.states), "events": list(value.events),
            "pi_tilde": value.pi_tilde.tolist(), "counts": value.counts.tolist(), "n_events": value.n_events,
            "concentration": value.concentration.tolist(), "mode": value.mode,
            "groups": [[[list(p) for p in pairs], counts.tolist()] for pairs, counts in value.groups],
            "seq": value.seq,
        }  # fmt: skip
    return "status", {
        "n_events": value.n_events, "gaussian": value.gaussian, "perron_frobenius": value.perron_frobenius,
        "prior_rows": list(value.prior_rows), "gaps": value.gaps, "intervals": value.intervals, "seq": value.seq,
    }  # fmt: skip


def complete_seqs(estimates: list[tuple[str, dict[str, Any]]]) -> set[int]:
    """The seqs of the publications whose Π̃ groups add up to their counts (μ, Π̃ and status of one
    publication share its seq)."""
    return {
        f["seq"]
        for kind, f in estimates
        if kind == "pi_tilde" and np.array_equal(sum((np.array(c) for _, c in f["groups"]), np.zeros(1)), f["counts"])
    }


def same_estimate(kind: str, ours: dict[str, Any], recorded: list[dict[str, Any]]) -> bool:
    """Whether one recorded estimate with these n_events equals ours in every deterministic field."""
    for theirs in recorded:
        if deterministic(kind, ours) != deterministic(kind, theirs):
            continue
        if kind == "mu" and ours["policy"] == theirs["policy"] and ours["mu_supervised"] != theirs["mu_supervised"]:
            continue
        return True
    return False


def head(client: Client) -> int:
    """The event generator's latest seq, as its heartbeat says."""
    replies = [inbound.read(s.key, s.payload) for s in client.bus.get(keys.event_head("r1"), 1.0)]
    return max((h.seq for h in replies if isinstance(h, inbound.Head)), default=0)


def start_all(agents: Agents, *specs: tuple[str, tuple[str, ...], str]) -> None:
    """Start agents together, then wait until each has said it is ready."""
    for name, argv, _ in specs:
        agents.start(name, *argv)
    for name, _, ready in specs:
        wait_until(lambda name=name, ready=ready: ready in agents.log(name), 90, f"{name} to start")


@pytest.mark.timeout(400)
def test_recording_equals_the_log_and_replays_to_the_same_estimates(agents, tmp_path):
    endpoint, replay_endpoint = free_endpoint(), free_endpoint()
    connect, replay_connect = ("--connect", endpoint), ("--connect", replay_endpoint)
    plant_file = q16_plant(tmp_path)
    plant = ("--plant", str(plant_file))
    recording_file = tmp_path / "run.mcap"
    fresh = ("--state-dir", str(tmp_path / "s2"))
    start_all(
        agents,
        ("router", ("router", "--listen", endpoint), "listening"),
        ("router2", ("router", "--listen", replay_endpoint), "listening"),
    )
    start_all(
        agents,
        ("eventgen", ("eventgen", "--id", "r1", *plant, "--log-dir", str(tmp_path / "events"), *connect), "ready"),
        ("estimator", ("estimator", "--robots", "r1", *plant, "--state-dir", str(tmp_path / "s1"), *connect), "ready"),
        (
            "supervisor",
            ("supervisor", "--robots", "r1", *plant, "--min-events", "150", "--confidence", "0", *connect),
            "ready",
        ),  # the point-estimate rule acts within the run: the censored path gets exercised
        ("record", ("record", str(recording_file), "--estimate-interval-s", "0", *connect), "recording to"),
        ("estimator2", ("estimator", "--robots", "r1", *plant, *fresh, *replay_connect), "ready"),  # fed by the replay
    )
    with Client(connect=endpoint) as client:
        robot_state = ("--state-dir", str(tmp_path / "robots"))  # its start count, and so its stream, per run
        agents.start("robot", "robot", "--id", "r1", *plant, "--rate-hz", "400", "--seed", "7", *robot_state, *connect)
        wait_until(lambda: head(client) >= EVENTS, 120, f"{EVENTS} events")
        assert agents.stop("robot") == 0

        def settled() -> int:  # the events a stopped robot still had in flight are counted too
            mu = client.latest("r1").mu
            return mu.n_events if mu is not None and mu.n_events == head(client) else 0

        last = int(wait_until(settled, 60, "the estimate of the last event"))
        for name in ("record", "supervisor", "estimator", "eventgen"):
            assert agents.stop(name) == 0

    recording = Recording.open(recording_file)
    recorded = [{k: v for k, v in e.fields.items() if k != "v"} for e in recording.entries(["r1"], ["event"])]
    logged = [published(r.fields) for r in scan(tmp_path / "events" / "r1.events") if r.kind == "event"]
    assert len(logged) == last and recorded == logged
    expected_plant = plant_from_mapping(yaml.safe_load(plant_file.read_text()))
    assert plant_to_mapping(recording.plants["r1"]) == plant_to_mapping(expected_plant)
    policies = [e.fields for e in recording.entries(["r1"], ["policy"])]
    assert any(p["disabled"] for p in policies), "the supervisor disabled nothing: the censored path is untested"
    live = [(e.kind, e.fields) for e in recording.entries(["r1"], ["mu", "pi_tilde", "status"])]
    complete = complete_seqs(live)
    estimates: dict[tuple[str, int], list[dict]] = {}
    for kind, fields in live:
        if fields["seq"] in complete:
            estimates.setdefault((kind, fields["n_events"]), []).append(fields)

    replayed = []
    with Client(connect=replay_endpoint) as client:
        stream = client.estimates("r1", kinds=("mu", "pi_tilde", "status"), timeout_s=60)
        kinds = ("--kinds", "events,events/head,policy,policy/active")  # the recorded supervisor too: none runs here
        pace = ("--speed", "2", "--linger-s", "60")
        agents.start("replay", "replay", str(recording_file), *pace, *kinds, *replay_connect)
        for value in stream:
            replayed.append(as_fields(value))
            if value.n_events == last and len({k for k, f in replayed if f["n_events"] == last}) == 3:
                break
    ours = complete_seqs(replayed)
    common = [(k, f) for k, f in replayed if f["seq"] in ours and (k, f["n_events"]) in estimates]
    publications = {f["seq"] for _, f in replayed}
    print(f"compared {len(common)} estimates; incomplete publications: replayed {len(publications - ours)}")
    unequal = [(k, f["n_events"]) for k, f in common if not same_estimate(k, f, estimates[(k, f["n_events"])])]
    assert not unequal, f"replayed estimates differ from the recorded ones at {unequal[:10]}"
    # Π̃ and the status go out on a cadence (at most every 0.1 s per robot), so the two runs share few
    # n_events besides the last; that one they always share, whole, and every shared one must be equal
    assert {k for k, f in common if f["n_events"] == last} == {"mu", "pi_tilde", "status"}

    report = identify_from(read_source(recording_file, None), recording.plants["r1"], StoppingConfig())
    for kind in ("mu", "pi_tilde", "status"):
        final = json.loads(json.dumps(report["estimate"][kind]))  # as a recording holds it
        assert same_estimate(kind, final, estimates[(kind, last)]), f"identify --from: its {kind} differs"
    assert np.array(report["counts"]).sum() == last
