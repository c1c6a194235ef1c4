"""The particle filter against thresholding, on the same frames with the same camera noise.

The physics robot drives a seeded random search (the behaviour of DFSA state q1, with its obstacle
reflex) for `duration_s`, with the two sensors the trial needs on: the sonar ring (for the reflex)
and the camera (the laser and gripper would cost time and change nothing here). Every camera frame
goes to a particle-filter tracker and to threshold trackers, and the simulator's ground truth is
recorded: is a target of the kind in view
(unhidden, in the camera's range), and is one near (within `TRUTH_RANGE_M`)? Spells of "near"
shorter than `MIN_SPELL_S` are dropped (no tracker should be asked to report a glimpse).
`robot_sim.cd.scoring` then counts each tracker's spurious find/lost events, the spells it found,
and its detection delay. Used by the test suite and by the benchmark.
"""

from __future__ import annotations

import numpy as np

from protocol.plant import Plant
from robot_sim.cd.generator import TRACKED, relative_motion
from robot_sim.cd.scoring import Score, score
from robot_sim.cd.threshold import ThresholdTracker
from robot_sim.cd.tracker import TargetTracker, TrackerConfig
from robot_sim.physics.camera import Camera
from robot_sim.physics.env import PhysicsConfig
from robot_sim.physics.velocity_model import DT_S
from robot_sim.pilot import MissionConfig, PhysicsPilot

SENSORS = ("sonar", "camera")
TRUTH_RANGE_M = 3.5
MIN_SPELL_S = 1.0


def tracking_trial(
    plant: Plant, seed: int, duration_s: float, confirm_frames: tuple[int, ...] = (1,)
) -> dict[str, dict[str, Score]]:
    """{"particle": {kind: Score}, "threshold-k": {kind: Score} for each k} over `duration_s`."""
    config = MissionConfig(physics=PhysicsConfig(sensors=SENSORS))
    pilot_seed, tracker_seed = np.random.SeedSequence(seed).spawn(2)
    pilot = PhysicsPilot(plant, config, pilot_seed)
    pilot.hear_state("q1")  # searching, for the whole trial
    world = pilot.world
    camera = Camera(config.physics.camera)
    trackers: dict[str, TargetTracker | ThresholdTracker] = {
        "particle": TargetTracker(TrackerConfig(), TRACKED, np.random.default_rng(tracker_seed)),
        **{f"threshold-{n}": ThresholdTracker(TRACKED, n) for n in confirm_frames},
    }
    flags: dict[str, dict[str, list[bool]]] = {m: {k: [] for k in TRACKED} for m in trackers}
    in_view: dict[str, list[bool]] = {k: [] for k in TRACKED}
    near: dict[str, list[bool]] = {k: [] for k in TRACKED}
    times: list[float] = []
    pose = world.pose
    for _ in range(round(duration_s / DT_S)):
        frame = pilot.sensed.get("camera")
        if frame is not None:
            times.append(frame["t"])
            seen = camera.sightings(world)
            motion = relative_motion(pose, world.pose)
            pose = world.pose
            detections: dict[str, list[tuple[float, float]]] = {kind: [] for kind in TRACKED}
            for d in frame["detections"]:
                if d["kind"] in detections:
                    detections[d["kind"]].append((d["bearing_rad"], d["range_m"]))
            for kind in TRACKED:
                ranges = [r for k, _, r in seen if k == kind]
                in_view[kind].append(bool(ranges))
                near[kind].append(bool(ranges) and min(ranges) <= TRUTH_RANGE_M)
            for method, tracker in trackers.items():
                confirmed = tracker.step(motion, detections)
                for kind in TRACKED:
                    flags[method][kind].append(confirmed[kind])
        pilot.act(pilot.decide()[0])
    t = np.array(times)
    spells = {k: _drop_short(t, np.array(v)) for k, v in near.items()}
    return {
        m: {k: score(t, np.array(in_view[k]), spells[k], np.array(f[k])) for k in TRACKED} for m, f in flags.items()
    }


def _drop_short(times: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Truth with visible spells shorter than MIN_SPELL_S set to not visible."""
    out = truth.copy()
    edges = np.flatnonzero(np.diff(np.r_[False, truth, False].astype(int)))
    for start, end in zip(edges[::2], edges[1::2], strict=True):
        if times[end - 1] - times[start] < MIN_SPELL_S:
            out[start:end] = False
    return out


def summary(scores: dict[str, dict[str, Score]]) -> dict[str, dict[str, float]]:
    """Per method, pooled over kinds: spurious events, spells, spells found, mean detection delay (s)."""
    out = {}
    for method, per_kind in scores.items():
        found = sum(s.found for s in per_kind.values())
        delay = sum(s.mean_delay_s * s.found for s in per_kind.values() if s.found)
        out[method] = {
            "spurious": float(sum(s.spurious for s in per_kind.values())),
            "spells": float(sum(s.spells for s in per_kind.values())),
            "found": float(found),
            "mean_delay_s": delay / found if found else float("nan"),
        }
    return out
