"""Benchmarks of recording, replay and spec-constrained synthesis, each beside a baseline of this run.

- recording overhead: 16 Markov robots at 200 events/s with `lmid record` running. The recorder's
  backlog is computed from the file itself: at each event it recorded, the events of that robot the
  generator had published by then (their `t`) minus those recorded (when the recorder received them,
  the MCAP `publish_time`; the log time is the event's own `t`), both on this
  machine's clock. The estimator's worst backlog (head seq − counted) with the recorder is set beside
  the same fleet without it; and the estimator's ingest of that recording replayed as fast as it
  goes (`lmid replay --speed inf` stands in for the event generators) with a recorder on the same
  router, beside the same without;
- replay speed: that recording published again with `--speed inf`, against its recorded duration;
- spec-constrained synthesis on a product of about 10⁴ states (`supervisor.spec`: libFAUDES SupCon,
  then FRL on the product), against FRL without a spec on a random plant of the product's size.
"""

from __future__ import annotations

import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

from agents.common.runtime import ZenohSettings, open_bus
from agents.deployment.children import ProcessSpec
from agents.deployment.up import UpConfig, plan_processes
from protocol import keys, messages
from protocol.random_plant import random_plant
from protocol.recording import Recording
from supervisor.optimal import synthesize
from supervisor.spec import Spec, solve_with_spec
from tests.benchmarks.distributed import processes, router_and_estimator, watch_fleet
from tests.benchmarks.harness import Measured, Row
from tests.integration.processes import LMID, TimedOut, child_env, free_endpoint, wait_until

ROBOTS, RATE_HZ, SECONDS = 16, 200.0, 20.0
STARTUP_S = 5.0  # backlogs are taken after start-up, as the fleet row does


def fleet(recording: Path | None) -> tuple[int, int]:
    """Worst estimator backlog and events counted, for 16 robots at 200 ev/s (`recording`: with a recorder)."""
    endpoint = free_endpoint()
    with TemporaryDirectory() as state:
        config = UpConfig(
            robots=ROBOTS, rate_hz=RATE_HZ, listen=endpoint, state_dir=Path(state), publish_interval_s=0.05
        )
        (Path(state) / "logs").mkdir()
        specs = plan_processes(config)
        if recording is not None:
            specs.insert(1, ProcessSpec("record", (*LMID, "record", str(recording), "--connect", endpoint)))
        with processes(specs) as logs:
            wait_until(lambda: "listening" in _log(logs, specs[0]), 60, "the router")
            if recording is not None:
                wait_until(lambda: "recording to" in _log(logs, specs[1]), 60, "the recorder")
            return _watch_fleet(endpoint)


def _watch_fleet(endpoint: str) -> tuple[int, int]:
    """The worst backlog after start-up, and the events counted, over SECONDS."""
    with open_bus(ZenohSettings((endpoint,), connect_timeout_s=60)) as bus:
        return watch_fleet(bus, ROBOTS, SECONDS, STARTUP_S)


def recorder_backlog(path: Path) -> tuple[int, float, int]:
    """The recorder's worst backlog (events), its p99 lag (s) and the events it recorded, from the file."""
    by_robot: dict[str, list[tuple[float, int, int]]] = {}
    for entry in Recording.open(path).entries(kinds=["event"]):
        by_robot.setdefault(entry.robot, []).append((entry.fields["t"], entry.fields["seq"], entry.received_ns))
    worst, lags, total = 0, [], 0
    for rows in by_robot.values():
        published = np.sort(np.array([t for t, _, _ in rows]))
        logged = np.array([lt / 1e9 for _, _, lt in rows])
        order = np.argsort(logged, kind="stable")
        start = published[0] + STARTUP_S
        for k, at in enumerate(logged[order]):
            if at >= start:
                worst = max(worst, int(np.searchsorted(published, at, side="right")) - (k + 1))
        lags += (logged - np.array([t for t, _, _ in rows])).tolist()
        total += len(rows)
    lags.sort()
    return worst, lags[min(len(lags) - 1, int(0.99 * len(lags)))], total


def recording_rows() -> list[Row]:
    with TemporaryDirectory() as folder:
        path = Path(folder) / "fleet.mcap"
        with_worst, with_counted = fleet(path)
        without_worst, without_counted = fleet(None)
        backlog, lag_p99, recorded = recorder_backlog(path)
        replay_rate, span_s, wall_s = replay_speed(path)
        ingest_with, ingest_without = ingest_with_recorder(path, recorded, Path(folder))
    note = f"p99 lag {lag_p99 * 1e3:.1f} ms, {recorded} events recorded"
    return [
        Row(
            f"recorder's worst backlog, {ROBOTS} robots × {RATE_HZ:g} ev/s (events)",
            Measured(float(backlog), " ev", note),
            "one second of one robot's events",
            Measured(RATE_HZ, " ev"),
            "≤ 1 s of events",
            backlog <= RATE_HZ,
        ),
        Row(
            "estimator's worst backlog with the recorder running (events)",
            Measured(float(with_worst), " ev", f"{with_counted} counted"),
            "the same fleet without the recorder",
            Measured(float(without_worst), " ev", f"{without_counted} counted"),
            "no backlog: ≤ 1 s of events",
            with_worst <= RATE_HZ,
        ),
        Row(
            "estimator ingest of that recording replayed at --speed inf, with a recorder (ev/s)",
            Measured(ingest_with, "ev/s"),
            "the same without a recorder",
            Measured(ingest_without, "ev/s"),
            higher_is_better=True,
        ),
        Row(
            "replay at --speed inf (ev/s published)",
            Measured(replay_rate, "ev/s", f"{span_s:.1f} s of recording in {wall_s:.1f} s"),
            "the recorded rate (real time)",
            Measured(recorded / span_s if span_s else None, "ev/s"),
            higher_is_better=True,
        ),
    ]


def replay_speed(path: Path) -> tuple[float, float, float]:
    """Events/s that `lmid replay --speed inf` publishes (as it reports), the recorded span and its wall time."""
    endpoint = free_endpoint()
    with processes([ProcessSpec("router", (*LMID, "router", "--listen", endpoint))]) as logs:
        wait_until(lambda: "listening" in (logs / "router.log").read_text(), 60, "the router")
        result = subprocess.run(
            (*LMID, "replay", str(path), "--speed", "inf", "--linger-s", "0", "--connect", endpoint),
            capture_output=True, text=True, timeout=600, check=True, env=child_env(),
        )  # fmt: skip
    found = re.search(r"\((\d+) events of .*?([\d.]+) s of recording in ([\d.]+) s", result.stderr)
    if found is None:
        raise RuntimeError(f"lmid replay did not report: {result.stderr[-500:]}")
    events, span_s, wall_s = int(found.group(1)), float(found.group(2)), float(found.group(3))
    return events / wall_s, span_s, wall_s


def ingest_with_recorder(path: Path, total: int, folder: Path) -> tuple[float, float]:
    """The estimator's ingest of a recording replayed at --speed inf (the replay stands in for the event
    generators), with a recorder on the same router and without: events/s from the first estimate to the
    one that counts everything."""
    rates = []
    for recorded in (True, False):
        endpoint = free_endpoint()
        with TemporaryDirectory() as state:
            specs = router_and_estimator(endpoint, "*", state)
            if recorded:
                specs.append(
                    ProcessSpec("record", (*LMID, "record", str(folder / "again.mcap"), "--connect", endpoint))
                )
            with processes(specs) as logs, open_bus(ZenohSettings((endpoint,), connect_timeout_s=60)) as bus:
                for spec in specs[1:]:
                    wait_until(
                        lambda s=spec: "ready" in _log(logs, s) or "recording to" in _log(logs, s), 60, spec.name
                    )
                bus.subscribe("lmid/*/estimate/mu")
                replay = (*LMID, "replay", str(path), "--speed", "inf", "--linger-s", "30", "--connect", endpoint)
                with subprocess.Popen(
                    replay, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env()
                ) as process:
                    rates.append(_count_until(bus, total))
                    process.terminate()
    return rates[0], rates[1]


def _log(folder: Path, spec: ProcessSpec) -> str:
    return (folder / f"{spec.name}.log").read_text(errors="replace")


def _count_until(bus, total: int, timeout_s: float = 300.0) -> float:
    """Events/s the estimator counted between its first estimate and the one where every robot's sum is `total`."""
    counted: dict[str, int] = {}
    first = None
    deadline = time.monotonic() + timeout_s
    while sum(counted.values()) < total and time.monotonic() < deadline:
        sample = bus.poll(0.5)
        if sample is None:
            continue
        counted[keys.robot_of(sample.key)] = max(
            counted.get(keys.robot_of(sample.key), 0), messages.decode("mu", sample.payload)["n_events"]
        )
        if first is None:
            first = (time.monotonic(), sum(counted.values()))
    if first is None or sum(counted.values()) < total:
        raise TimedOut(f"the estimator counted {sum(counted.values())} of {total} replayed events in {timeout_s:g} s")
    return (total - first[1]) / max(time.monotonic() - first[0], 1e-9)


def _import_seconds() -> float:
    """Wall time of `import faudes` in a fresh interpreter (paid once per `lmid solve --spec`)."""
    started = time.perf_counter()
    subprocess.run((sys.executable, "-c", "import faudes"), check=True)
    return time.perf_counter() - started


def parity_spec(plant_events: tuple[str, ...]) -> Spec:
    """Two spec states that swap on the first event: the product holds each plant state twice."""
    first = plant_events[0]
    return Spec("parity", ("even", "odd"), frozenset({first}), {(0, first): 1, (1, first): 0}, 0, frozenset({0, 1}))


def spec_rows(states: int = 5000) -> list[Row]:
    plant = random_plant(states, np.random.default_rng(7))
    pi = plant.nominal_pi_tilde()
    spec = parity_spec(plant.event_names)
    import_s = _import_seconds()
    solve_with_spec(plant, pi, spec)  # warm-up: libFAUDES is loaded once per process
    times, solution = [], None
    for _ in range(3):
        started = time.perf_counter()
        solution = solve_with_spec(plant, pi, spec)
        times.append(time.perf_counter() - started)
    assert solution is not None
    size = solution.product.n_states
    same_size = random_plant(size, np.random.default_rng(8))
    baseline = []
    for _ in range(3):
        started = time.perf_counter()
        synthesize(same_size, same_size.nominal_pi_tilde())
        baseline.append(time.perf_counter() - started)
    parts = ", ".join(f"{k} {v:.2f} s" for k, v in solution.seconds.items())
    return [
        Row(
            f"spec-constrained synthesis, {size}-state product (s)",
            Measured(statistics.median(times), "s", f"median of 3; last: {parts}; loading libFAUDES: {import_s:.1f} s"),
            f"FRL with no spec, random {size}-state plant",
            Measured(statistics.median(baseline), "s", "median of 3"),
        )
    ]
