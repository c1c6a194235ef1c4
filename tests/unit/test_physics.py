"""The physics robot: velocity model, world and sensors, behaviour, C/D generator, whole missions."""

import copy
import itertools
import math
import multiprocessing

import numpy as np
import pytest

from protocol.errors import InputError, PlantError
from robot_sim.cd.generator import CDConfig, CDGenerator
from robot_sim.cd.scoring import score
from robot_sim.cd.threshold import ThresholdTracker
from robot_sim.cd.tracker import TargetTracker, TrackerConfig, systematic_resample
from robot_sim.eventgen import Rejected
from robot_sim.mission import Mission, MissionRecord
from robot_sim.physics import velocity_model as vm
from robot_sim.physics.env import Command, PhysicsConfig, PhysicsRobot
from robot_sim.physics.velocity_model import VelocityModel, VelocityModelConfig
from robot_sim.physics.world import World, WorldConfig
from robot_sim.pilot import MissionConfig
from robot_sim.tracking_trial import summary, tracking_trial
from tests.support.physics_loop import CHI_Q16, LiveSupervisor, pioneer_with_chi_q16, unsupervised_record

PRINTED_A = [0.8579, 0.0958, 0.3488, 0.0118, 0.0012, 0.6882, 0.1532, 0.0540,
             0.1415, 0.3104, 0.6644, 0.5791, 0.0893, 0.2350, 0.3603, 0.6374]  # fmt: skip


def test_the_velocity_model_has_the_papers_magnitudes_is_stable_and_tracks_its_command():
    np.testing.assert_allclose(np.abs(vm.A).ravel(), PRINTED_A)
    assert max(abs(np.linalg.eigvals(vm.A))) < 0.9
    gain = vm.C @ np.linalg.solve(np.eye(4) - vm.A, vm.B)
    np.testing.assert_allclose(gain, np.eye(2), atol=0.025)
    model = VelocityModel(VelocityModelConfig(friction_noise=0.0), np.random.default_rng(0))
    for _ in range(60):
        v, omega = model.step(200.0, 30.0)
    # the steady state is the DC gain applied to the command: within 2.5 % plus the small cross-coupling
    assert v == pytest.approx(200.0, rel=0.03) and omega == pytest.approx(30.0, abs=2.5)


def test_the_velocity_model_keeps_the_papers_limits():
    model = VelocityModel(VelocityModelConfig(friction_noise=0.2), np.random.default_rng(1))
    outputs = np.array([model.step(5000.0, -900.0) for _ in range(200)])
    assert np.all(np.abs(outputs[:, 0]) <= 300.0) and np.all(np.abs(outputs[:, 1]) <= 80.0)


def test_same_seed_same_run_and_every_sensor_at_its_rate():
    def rollout(seed):
        robot = PhysicsRobot()
        obs, _ = robot.reset(seed=seed)
        trace = []
        for k in range(50):
            obs, *_ = robot.step(Command(250.0, 20.0 * math.sin(k / 7)))
            trace.append(obs)
        return trace

    a, b = rollout(7), rollout(7)
    assert a == b and rollout(8) != a
    counts = {name: sum(name in obs for obs in a) for name in ("odometry", "sonar", "laser", "camera", "gripper")}
    assert counts == {"odometry": 50, "sonar": 50, "laser": 25, "camera": 50, "gripper": 50}


def test_walls_stop_the_robot_and_the_sonar_sees_them():
    robot = PhysicsRobot()
    robot.reset(seed=0)
    world = robot.world
    world.place_robot(1.0, 1.0, math.pi)  # facing the left wall, 1 m away
    for _ in range(100):
        obs, *_ = robot.step(Command(300.0, 0.0))
    x, _, _ = world.pose
    assert 0.2 <= x <= 0.3  # the hull (radius 0.25 m) rests against the wall at x = 0
    ahead = [r for a, r in zip(obs["sonar"]["angles_rad"], obs["sonar"]["ranges_m"], strict=True) if abs(a) < 0.2]
    assert min(ahead) == pytest.approx(x, abs=0.08)  # ranges are measured from the robot's centre
    assert obs["laser"]["ranges_m"][90] == pytest.approx(x, abs=0.05)


def test_vectorised_ray_casts_match_pymunks_segment_queries():
    """Rays from everywhere, inside the arena and out (even inside walls and boxes), at every angle and at the
    arena's corners, whose walls end in round caps: the same distance as pymunk's, to rounding."""
    from robot_sim.physics.world import SOLID_ONLY

    world = World(WorldConfig(), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    corners = [(0, 0), (10, 0), (10, 8), (0, 8)]
    worst, hits = 0.0, 0
    for k in range(400):
        x, y = (rng.uniform(-0.5, 10.5), rng.uniform(-0.5, 8.5)) if k % 4 else (rng.uniform(0, 10), rng.uniform(0, 8))
        angles = np.r_[rng.uniform(-math.pi, math.pi, 40), [math.atan2(cy - y, cx - x) for cx, cy in corners]]
        angles = np.r_[angles, 0.0, math.pi / 2, math.pi, -math.pi / 2]  # rays along x and y
        max_range = float(rng.uniform(0.5, 12.0))
        ours = world.ranges(x, y, angles, max_range)
        for angle, distance in zip(angles.tolist(), ours.tolist(), strict=True):
            end = (x + max_range * math.cos(angle), y + max_range * math.sin(angle))
            hit = world.space.segment_query_first((x, y), end, 0.0, SOLID_ONLY)
            hits += hit is not None
            worst = max(worst, abs(distance - (max_range if hit is None else hit.alpha * max_range)))
    assert worst < 1e-9 and hits > 10_000  # most rays meet something: the comparison is not of empty space


def test_ray_casts_refuse_shapes_they_cannot_cast_against():
    import pymunk

    from robot_sim.physics.raycast import StaticGeometry

    static = pymunk.Body(body_type=pymunk.Body.STATIC)
    with pytest.raises(InputError, match="axis-aligned"):
        StaticGeometry.of_shapes([pymunk.Poly(static, [(0, 0), (1, 0), (0.5, 1)])])
    with pytest.raises(InputError, match="axis-aligned"):
        StaticGeometry.of_shapes([pymunk.Segment(static, (0, 0), (1, 1), 0.1)])


def test_bad_physics_config_is_refused():
    from robot_sim.physics.sonar import SonarConfig

    with pytest.raises(InputError, match="divide"):
        PhysicsConfig(sonar=SonarConfig(rate_hz=3.0))
    with pytest.raises(InputError, match="unknown sensors"):
        PhysicsConfig(sensors=("radar",))
    with pytest.raises(InputError, match="reset"):
        PhysicsRobot().step(Command())


def test_the_particle_filter_confirms_a_steady_target_and_ignores_lone_false_detections():
    rng = np.random.default_rng(3)
    tracker = TargetTracker(TrackerConfig(), ("goal",), rng)
    lone = [tracker.step((0, 0, 0), {"goal": [(0.1, 2.0)] if k == 5 else []})["goal"] for k in range(30)]
    assert not any(lone)
    steady = [
        tracker.step((0, 0, 0), {"goal": [(0.1 + rng.normal(0, 0.03), 2.0)] if rng.random() < 0.7 else []})["goal"]
        for _ in range(30)
    ]
    assert steady[-1] and sum(a != b for a, b in itertools.pairwise(steady)) <= 1
    bearing, range_m = tracker.estimate("goal")
    assert bearing == pytest.approx(0.1, abs=0.05) and range_m == pytest.approx(2.0, rel=0.1)


def test_the_kinds_filtered_together_do_not_mix():
    """One kind sees a steady target, one a lone false detection, one nothing: each filter answers for its own."""
    rng = np.random.default_rng(4)
    tracker = TargetTracker(TrackerConfig(), ("object1", "object2", "goal"), rng)
    for k in range(30):
        seen = {"object1": [(-0.2 + rng.normal(0, 0.03), 3.0)] if rng.random() < 0.7 else []}
        confirmed = dict(tracker.step((0.0, 0.0, 0.0), {**seen, "object2": [(0.2, 1.5)] if k == 5 else []}))
        assert not confirmed["object2"] and not confirmed["goal"]
    assert confirmed["object1"]
    bearing, range_m = tracker.estimate("object1")
    assert bearing == pytest.approx(-0.2, abs=0.05) and range_m == pytest.approx(3.0, rel=0.1)
    assert tracker.r[2] < 0.1


def test_scoring_counts_flicker_and_delay():
    times = np.arange(12) * 0.1
    in_view = np.array([0, 0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0], bool)
    near = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0], bool)
    clean = score(times, in_view, near, np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0], bool))
    assert (clean.spurious, clean.found, clean.spells) == (0, 1, 1) and clean.mean_delay_s == pytest.approx(0.1)
    early = score(times, in_view, near, np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 0, 0], bool))
    assert early.spurious == 0 and early.mean_delay_s == 0.0  # found far away, before it was near
    flicker = score(times, in_view, near, np.array([1, 0, 0, 1, 1, 0, 1, 1, 0, 0, 0, 0], bool))
    assert flicker.spurious == 3  # a find with nothing in view, a lost while near, a re-find
    missed = score(times, in_view, near, np.zeros(12, bool))
    assert (missed.found, missed.spurious) == (0, 0) and np.isnan(missed.mean_delay_s)


def test_commands_decided_in_a_state_the_generator_left_are_refused(pioneer):
    cd = CDGenerator(pioneer, CDConfig(), np.random.default_rng(0))
    assert cd.state_name == "q0"
    with pytest.raises(Rejected) as info:
        cd.command("q1", "s")
    assert info.value.reason == "stale_command"
    with pytest.raises(Rejected, match="uncontrollable"):
        cd.command("q0", "o")
    state, event = cd.command("q0", "s")
    assert (pioneer.state_names[state], pioneer.event_names[event], cd.state_name) == ("q0", "s", "q1")


def test_a_plant_without_the_missions_transitions_is_refused(pioneer):
    from protocol.plant_io import plant_from_mapping, plant_to_mapping

    mapping = plant_to_mapping(pioneer)
    mapping["transitions"] = [t for t in mapping["transitions"] if t["event"] != "T"]
    with pytest.raises(PlantError, match="q1 --T-->"):
        CDGenerator(plant_from_mapping(mapping), CDConfig(), np.random.default_rng(0))


# -- whole missions ------------------------------------------------------------------------------------
# Two unsupervised missions of 1800 simulated s (seeds 34 and 31) serve every claim about whole missions;
# then the robot of seed 34 goes on under the live supervisor, which serves the claims about policies,
# until they are shown. Seed 31 and the tracking trial run in a second process meanwhile: pytest keeps to
# one core and the machine has two; each is a pure function of its seed, so where it runs changes nothing.
LONG_S = 1800.0
SUPERVISED_S = 4800.0  # at most: the run stops once the policy claims are shown (here at 3300 s, see `supervised`)
SUPERVISED_STEP_S = 150.0
NEVER_IGNORE = frozenset({("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")})  # optimal with χ(q16) = −1
DECISION_STATES = ("q2", "q3", "q14", "q17")  # where the robot chooses to approach or ignore
MIN_DECISIONS = 45  # under the policy: the earlier tests had 45 (supervised, 2400 s) and 37 (fixed, 900 s)
MISSION_TIMEOUT = pytest.mark.timeout(600)  # for tests that wait on missions of up to 5100 simulated s


@pytest.fixture(scope="module")
def second_core():
    """A worker process; stopped, whatever it is doing, when the module's tests are done."""
    pool = multiprocessing.get_context("spawn").Pool(1)
    yield pool
    pool.terminate()
    pool.join()


@pytest.fixture(scope="module")
def other_pending(second_core):
    """Seed 31 for `LONG_S`, queued in the worker."""
    return second_core.apply_async(unsupervised_record, (31, LONG_S))


@pytest.fixture(scope="module")
def tracking_pending(second_core, pioneer):
    """The tracking trial of seed 1 for 450 s, queued in the worker."""
    return second_core.apply_async(tracking_trial, (pioneer, 1, 450.0, (1, 2)))


@pytest.fixture(scope="module")
def other_mission(other_pending) -> MissionRecord:
    return other_pending.get()


@pytest.fixture(scope="module")
def long_run(pioneer, other_pending, tracking_pending) -> Mission:
    """Seed 34 for `LONG_S`, here while the worker runs seed 31 and the tracking trial; the supervision fixture
    drives it on."""
    mission = Mission(pioneer, MissionConfig(), seed=34)
    mission.run(LONG_S)
    return mission


@pytest.fixture(scope="module")
def long_mission(long_run) -> MissionRecord:
    """The long run's record at `LONG_S`, copied before anything drives the robot on."""
    return copy.deepcopy(long_run.record)


@pytest.fixture(scope="module")
def supervised(long_run, long_mission) -> tuple[LiveSupervisor, list[tuple[float, str, str, str]]]:
    """The supervisor and the events after its first change of policy.

    The long run's robot goes on under the live supervisor, lmid's estimator and supervisor cores with
    the anytime rule at the default confidence, on the plant with χ(q16) = −1, until the events after
    the change hold `MIN_DECISIONS` decisions in the four states, a delivery and an approach in q14,
    or for `SUPERVISED_S` at most. Its estimator first counts the mission's own events of the first
    `LONG_S` (519, censored by no policy); the rule is sure once the evidence makes every plant of its
    box forbid ignoring, at event 1145, about 2630 s into supervision, and the run stops 3300 s in, with
    51 decisions and 8 deliveries after the change. (The per-look rule this test ran before decided at
    event 525, with χ(q16) = −0.2; at −0.5 the anytime rule was not sure within the first 1307 events.)
    """
    supervisor = LiveSupervisor(pioneer_with_chi_q16(CHI_Q16), seed=34, min_events=300)
    after: list[tuple[float, str, str, str]] = []
    for _ in range(int(SUPERVISED_S / SUPERVISED_STEP_S)):
        record = long_run.run(SUPERVISED_STEP_S, policy_for=supervisor)
        after = record.events[supervisor.changes[0] :] if supervisor.changes else []
        executed = {(s, e) for _, s, e, _ in after}
        decisions = sum(s in DECISION_STATES for _, s, _, _ in after)
        if decisions >= MIN_DECISIONS and ("q14", "a") in executed and any(e == "p" for _, e in executed):
            break
    return supervisor, after


@MISSION_TIMEOUT
def test_the_supervisor_swaps_the_policy_live_and_the_robot_obeys_it(long_mission, supervised):
    supervisor, after = supervised
    assert supervisor.changes and supervisor.changes[0] > len(long_mission.events)  # decided live, while supervising
    assert supervisor.in_force == NEVER_IGNORE  # χ(q16) = −1: never ignore, and forbid nothing else
    assert supervisor.violations == 0
    decisions = [e for _, s, e, _ in after if s in DECISION_STATES]
    assert len(decisions) >= MIN_DECISIONS and "i" not in decisions  # obeyed at every chance it had
    assert sum(e == "p" for _, _, e, _ in after) >= 1  # and it still delivers under the policy


@MISSION_TIMEOUT
def test_a_disabled_command_is_never_executed(supervised):
    """After the swap, i is disabled in q2, q3, q14 and q17: at none of the robot's decisions there is it
    executed, and in q14 the robot approaches instead. The earlier version ran a fixed policy (i off in q2,
    q14, q17) for 900 s of another seed, with 37 such decisions; this run has at least `MIN_DECISIONS`."""
    _, after = supervised
    executed = {(s, e) for _, s, e, _ in after}
    assert not executed & NEVER_IGNORE and ("q14", "a") in executed
    assert sum(s in DECISION_STATES for _, s, _, _ in after) >= MIN_DECISIONS


@MISSION_TIMEOUT
def test_same_seed_same_mission(pioneer, long_mission):
    """A fresh mission of seed 34, run in two halves, repeats the first 120 s of the long run exactly."""
    mission = Mission(pioneer, MissionConfig(), seed=34)
    mission.run(60.0)
    again = mission.run(60.0)
    assert len(again.path) == 1200 and again.path == long_mission.path[:1200]
    assert len(again.events) >= 20 and again.events == long_mission.events[: len(again.events)]
    assert long_mission.events[len(again.events)][0] >= again.sim_s - 1e-9  # the long run's next event came later


@MISSION_TIMEOUT
def test_missions_complete_and_their_events_are_dfsa_paths(pioneer, long_mission, other_mission):
    for record in (long_mission, other_mission):
        assert len(record.delivered) >= 5  # mission cycles: explore, approach, grab, find the goal, drop
        assert record.events[0][1] == pioneer.state_names[pioneer.initial]
        for (_, s, e, n), (_, s2, _, _) in itertools.pairwise(record.events):
            assert pioneer.state_names[pioneer.delta[pioneer.state_index[s], pioneer.event_index[e]]] == n
            assert s2 == n  # each event starts where the last one ended
        assert record.rejected == 0


@MISSION_TIMEOUT
def test_pi_tilde_from_the_physics_robot_converges_to_one_plant(pioneer, long_mission, other_mission):
    """Two independent missions identify the same Π̃: every well-visited row passes a homogeneity test.

    Seeds 34 and 31 visit five rows at least 30 times each (q1, q3, q4, q9, q16), the least p-value 0.44."""
    from scipy.stats import chi2_contingency

    from estimator.frequency import FrequencyEstimator

    counts = []
    for record in (long_mission, other_mission):
        estimator = FrequencyEstimator(pioneer)
        for _, s, e, _ in record.events:
            estimator.update(pioneer.state_index[s], pioneer.event_index[e])
        counts.append(estimator.counts)
    tested = 0
    for i in range(pioneer.n_states):
        table = np.array([counts[0][i], counts[1][i]])
        table = table[:, table.sum(axis=0) > 0]
        if table.shape[1] < 2 or table.sum(axis=1).min() < 30:
            continue
        tested += 1
        assert chi2_contingency(table).pvalue > 0.001 / pioneer.n_states, pioneer.state_names[i]
    assert tested >= 4


@MISSION_TIMEOUT
def test_the_particle_filter_cuts_spurious_events_fivefold_at_no_greater_delay(tracking_pending):
    """The matched baseline waits for 2 frames in a row, so that its delay is no shorter than the filter's.

    450 s of search: seeds 1–3 then give 15–23 spells and 129–193 spurious events of the matched baseline,
    at least 1.5 and 6 times what is asked, and the filter 1–3 spurious events.
    """
    result = summary(tracking_pending.get())
    pf, matched, raw = result["particle"], result["threshold-2"], result["threshold-1"]
    assert matched["spurious"] >= 20 and raw["spurious"] > matched["spurious"]  # the noise is there to cut
    assert pf["spells"] >= 10 and pf["found"] >= 0.9 * pf["spells"]  # the filter still finds what it should
    assert pf["mean_delay_s"] <= matched["mean_delay_s"]
    assert matched["spurious"] >= 5 * pf["spurious"]


def test_the_behaviour_never_commands_what_the_policy_disables(pioneer):
    """At each decision state, under every policy of its commands: a disabled command is never chosen and each
    enabled one is; with all of them disabled the robot chooses nothing and searches on rather than stand still."""
    from robot_sim.physics.behaviour import Behaviour, BehaviourConfig

    world = WorldConfig()
    sensed = {"odometry": {"x_m": 5.0, "y_m": 4.0, "heading_rad": 0.0}}
    for state, commands in {"q2": "ai", "q3": "i", "q14": "ai", "q17": "ai", "q7": "hs"}.items():
        for k in range(len(commands) + 1):
            for off in itertools.combinations(commands, k):
                behaviour = Behaviour(pioneer, BehaviourConfig(), np.random.default_rng(k), world.home, world.goal)
                chosen, moving = set(), set()
                for trial in range(200):
                    behaviour.observe_state("q1", 10.0 * trial)
                    behaviour.observe_state(state, 10.0 * trial)
                    command, event = behaviour.step(10.0 * trial, sensed, lambda s, e, off=off: e not in off)
                    chosen.add(event)
                    moving.add(command.v_mm_s > 0)
                assert chosen == (set(commands) - set(off) or {""}), (state, off)
                if k == len(commands):
                    assert behaviour.blocked and moving == {True}, (state, off)


def test_systematic_resampling_is_proportional_and_stays_in_range():
    """Each row is resampled on its own, its picks indices into the flattened rows, within its own row."""
    rng = np.random.default_rng(0)
    weights = np.array(
        [[0.5, 0.25, 0.125, 0.125 - 1e-12], [0.0, 0.0, 0.0, 3.0], [1e-9, 2.0, 2.0, 1e-9]]  # a row sums below 1
    )
    picks = np.array([systematic_resample(np.cumsum(weights, axis=1), rng) for _ in range(2000)])
    rows = picks.reshape(2000, 3, 4) // 4
    assert np.all(rows == np.arange(3)[:, None])
    for row, expected in enumerate(weights):
        frequency = np.bincount(picks[:, row * 4 : row * 4 + 4].ravel() - row * 4, minlength=4) / (2000 * 4)
        np.testing.assert_allclose(frequency, expected / expected.sum(), atol=0.01)


def test_threshold_tracker_needs_its_frames_in_a_row():
    tracker = ThresholdTracker(("goal", "home"), confirm_frames=2)
    frames = ([(0, 1)], [], [(0, 1)], [(0, 1)], [], [(0, 1)], [], [])
    flags = [dict(tracker.step((0, 0, 0), {"goal": d, "home": [(0, 1)]})) for d in frames]
    assert [f["goal"] for f in flags] == [False, False, False, True, True, True, True, False]
    assert [f["home"] for f in flags] == [False, *[True] * 7]
    with pytest.raises(InputError):
        ThresholdTracker(("goal",), 0)


def test_the_cd_generator_runs_on_thresholding_by_name(pioneer):
    """120 s: over seeds 3–8 every event asked for had come by 26 s (by 12 s for seed 3)."""
    config = MissionConfig(cd=CDConfig(tracking="threshold"))
    record = Mission(pioneer, config, seed=3).run(120.0)
    names = {e for _, _, e, _ in record.events}
    assert {"s", "o", "A"} <= names and names & {"W", "X", "C", "T"}
    with pytest.raises(InputError, match="choose one of"):
        CDConfig(tracking="kalman")
