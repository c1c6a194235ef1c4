"""Slowly varying plants: estimator modes, resampling, intervals, drift alarms, scenarios, censored forgetting."""

import numpy as np
import pytest

from estimator.drift import DriftDetector
from estimator.modes import MODES, Forgetting, make_mode
from estimator.uncertainty import pi_tilde_intervals
from protocol.errors import InputError
from robot_sim import MarkovRobot
from robot_sim.scenario import Scenario
from tests.support.plants import split_plant


def events(plant, n, seed, pi=None):
    robot = MarkovRobot(plant, plant.nominal_pi_tilde() if pi is None else pi, np.random.default_rng(seed))
    return robot.run(n)


def test_unknown_mode_lists_the_modes(pioneer):
    with pytest.raises(InputError, match=r"'kalman' is not an estimator mode; choose one of \('cumulative'"):
        make_mode("kalman", pioneer)
    assert MODES == ("cumulative", "forgetting", "pf")


@pytest.mark.parametrize("name", MODES)
def test_every_mode_converges_on_a_stationary_plant(pioneer, name):
    states, evs = events(pioneer, 30_000, seed=4)
    mode = make_mode(name, pioneer)
    mode.update(states, evs)
    q1 = pioneer.state_index["q1"]
    truth = pioneer.nominal_pi_tilde()[q1] / 0.95
    assert np.abs(mode.p_hat()[q1] - truth).sum() / 2 < (0.03 if name == "cumulative" else 0.08)
    assert np.allclose(mode.p_hat()[pioneer.defined.any(axis=1)].sum(axis=1), 1.0)


def test_cumulative_is_exactly_the_papers_frequency(pioneer):
    states, evs = events(pioneer, 5000, seed=5)
    mode = make_mode("cumulative", pioneer)
    mode.update(states, evs)
    counts = np.zeros(pioneer.delta.shape)
    np.add.at(counts, (states, evs), 1)
    visited = counts.sum(axis=1) > 0
    np.testing.assert_allclose(mode.p_hat()[visited], (counts / counts.sum(axis=1, keepdims=True).clip(1))[visited])


def test_pf_is_deterministic_and_its_rows_are_distributions(pioneer):
    states, evs = events(pioneer, 3000, seed=6)
    runs = []
    for _ in range(2):
        mode = make_mode("pf", pioneer)
        mode.update(states, evs)
        runs.append(mode.p_hat())
    np.testing.assert_array_equal(runs[0], runs[1])
    rows = runs[0][pioneer.defined.any(axis=1)]
    np.testing.assert_allclose(rows.sum(axis=1), 1.0)
    assert (runs[0][~pioneer.defined] == 0).all() and (rows >= 0).all()


def test_forgetting_follows_a_step_and_cumulative_does_not(pioneer):
    q9 = pioneer.state_index["q9"]
    a, o = pioneer.event_index["A"], pioneer.event_index["o"]
    forgetting, cumulative = Forgetting(pioneer, 0.98), make_mode("cumulative", pioneer)
    rng = np.random.default_rng(7)
    for p_a in (0.5,) * 2000 + (0.9,) * 600:
        e = a if rng.random() < p_a else o
        forgetting.observe(q9, e)
        cumulative.observe(q9, e)
    assert forgetting.p_hat()[q9, a] == pytest.approx(0.9, abs=0.06)
    assert cumulative.p_hat()[q9, a] < 0.65


def test_pf_restarts_a_row_on_a_step_and_follows_it(pioneer):
    q9 = pioneer.state_index["q9"]
    a, o = pioneer.event_index["A"], pioneer.event_index["o"]
    pf = make_mode("pf", pioneer)
    rng = np.random.default_rng(7)
    for p_a in (0.5,) * 2000 + (0.9,) * 600:
        pf.observe(q9, a if rng.random() < p_a else o)
    assert pf.restarts >= 1
    assert pf.p_hat()[q9, a] == pytest.approx(0.9, abs=0.04)


@pytest.mark.parametrize("name", MODES)
def test_a_batch_under_changing_policies_is_its_events_one_by_one_to_the_last_bit(pioneer, name):
    """`update` steps the rows together: with some events censored (each its own enabled row, policies
    changing in the batch), others not, and a drift restart inside it, every number is what `observe`
    gives one event at a time."""
    q9, a, o = pioneer.state_index["q9"], pioneer.event_index["A"], pioneer.event_index["o"]
    states, evs = events(pioneer, 2500, 21)
    states[-900:], evs[-900:] = q9, np.where(np.random.default_rng(22).random(900) < 0.95, a, o)  # a step at q9
    rng = np.random.default_rng(23)
    enabled = np.ones((states.size, pioneer.n_events), dtype=bool)
    censored = rng.random(states.size) < 0.3
    enabled[censored] = rng.random((int(censored.sum()), pioneer.n_events)) > 0.4
    enabled[np.arange(states.size), evs] = True  # an event seen was allowed
    batched, single = make_mode(name, pioneer), make_mode(name, pioneer)
    for chunk in np.array_split(np.arange(states.size), 7):
        batched.update(states[chunk], evs[chunk], enabled[chunk])
    for s, e, line in zip(states.tolist(), evs.tolist(), enabled, strict=True):
        single.observe(s, e, line)
    if name == "pf":
        assert batched.restarts == single.restarts >= 1
    fresh = make_mode(name, pioneer)
    fresh.update([], [], None)  # plain lists, empty or not, as well as arrays
    fresh.update(states[:50].tolist(), evs[:50].tolist(), enabled[:50].tolist())
    again = make_mode(name, pioneer)
    again.update(states[:50], evs[:50], enabled[:50])
    np.testing.assert_array_equal(fresh.p_hat(), again.p_hat())
    np.testing.assert_array_equal(batched.p_hat(), single.p_hat())
    np.testing.assert_array_equal(batched.concentration(), single.concentration())
    for got, want in zip(batched.alphas(), single.alphas(), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", MODES)
def test_an_event_its_policy_disabled_counts_as_allowed_and_never_poisons_the_estimate(pioneer, name):
    """A robot that breaks its policy (or a policy announced wrongly) shows an event its enabled row
    disables: the row is read as allowing it, so the estimate stays a distribution, and is what the
    same events give with that event enabled, bit for bit."""
    states, evs = events(pioneer, 3000, 24)
    rng = np.random.default_rng(25)
    contrary = rng.random((states.size, pioneer.n_events)) > 0.5
    contrary[rng.random(states.size) < 0.3] = False  # some rows allow nothing at all
    contrary[np.arange(states.size), evs] = False  # every event seen is one its row disables
    honest = contrary.copy()
    honest[np.arange(states.size), evs] = True
    broken, fixed, one_by_one = make_mode(name, pioneer), make_mode(name, pioneer), make_mode(name, pioneer)
    broken.update(states, evs, contrary)
    fixed.update(states, evs, honest)
    for s, e, line in zip(states.tolist(), evs.tolist(), contrary, strict=True):
        one_by_one.observe(s, e, line)
    for mode in (broken, one_by_one):
        np.testing.assert_array_equal(mode.p_hat(), fixed.p_hat())
    p = broken.p_hat()
    assert np.isfinite(p).all() and np.allclose(p[pioneer.defined.any(axis=1)].sum(axis=1), 1.0)


@pytest.mark.parametrize("name", MODES)
def test_a_visit_the_plant_does_not_have_is_refused_and_changes_nothing(pioneer, name):
    """An event that is no transition of its state, or indices outside the plant: `InputError`, in
    `observe` and in `update`, before anything is counted (pf had turned NaN for good; cumulative had
    counted an event index m as the next state's first event)."""
    q16 = pioneer.state_index["q16"]
    undefined = int(np.flatnonzero(~pioneer.defined[q16])[0])
    mode, untouched = make_mode(name, pioneer), make_mode(name, pioneer)
    states, evs = events(pioneer, 200, 26)
    for bad_state, bad_event in ((q16, undefined), (-1, 0), (pioneer.n_states, 0), (1, pioneer.n_events), (1, -1)):
        with pytest.raises(InputError, match="is not a transition of state"):
            mode.observe(bad_state, bad_event)
        with pytest.raises(InputError, match="is not a transition of state"):
            mode.update(np.r_[states, bad_state], np.r_[evs, bad_event])
    np.testing.assert_array_equal(mode.p_hat(), untouched.p_hat())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_pf_keeps_up_with_the_q16_ramp(pioneer, seed):
    q16 = pioneer.state_index["q16"]
    x, s = pioneer.event_index["X"], pioneer.event_index["s"]
    pf, cumulative = make_mode("pf", pioneer), make_mode("cumulative", pioneer)
    rng = np.random.default_rng(seed)
    for k in range(12_000):  # 3000 visits at 0.60, then a ramp to 0.70 over 8000, then 1000 at 0.70
        p_x = (0.6 + 0.1 * min(1.0, max(0.0, (k - 3000) / 8000))) / 0.95
        e = x if rng.random() < p_x else s
        pf.observe(q16, e)
        cumulative.observe(q16, e)
    truth = 0.7 / 0.95
    assert abs(pf.p_hat()[q16, x] - truth) * 3 < abs(cumulative.p_hat()[q16, x] - truth)


def test_censored_observations_keep_the_open_loop_proportions(pioneer):
    q2, a, i = pioneer.state_index["q2"], pioneer.event_index["a"], pioneer.event_index["i"]
    mode = Forgetting(pioneer, 0.995)
    rng = np.random.default_rng(8)
    enabled = np.ones(pioneer.n_events, dtype=bool)
    for _ in range(2000):
        mode.observe(q2, a if rng.random() < 0.4396 / 0.95 else i)
    before = mode.p_hat()[q2, i]
    enabled[i] = False
    for _ in range(3000):  # i disabled: only a can be seen, which says nothing about the a/i split
        mode.observe(q2, a, enabled)
    assert mode.p_hat()[q2, i] == pytest.approx(before, abs=0.02)


def test_intervals_cover_the_truth_at_about_their_level(pioneer):
    truth = pioneer.nominal_pi_tilde()
    hits = total = 0
    for seed in range(40):
        states, evs = events(pioneer, 2000, seed=100 + seed)
        mode = make_mode("cumulative", pioneer)
        mode.update(states, evs)
        visits = mode.counts.sum(axis=1)
        lo, hi = pi_tilde_intervals(pioneer, mode.pi_tilde(), visits + 0.5 * pioneer.defined.sum(axis=1), 0.9)
        rows = (visits >= 30)[:, None] & pioneer.defined & (truth > 0)
        hits += ((lo <= truth) & (truth <= hi))[rows].sum()
        total += rows.sum()
    assert 0.86 <= hits / total <= 0.97


def test_drift_alarm_on_a_step_and_silence_when_stationary(pioneer):
    detector = DriftDetector(pioneer)
    states, evs = events(pioneer, 40_000, seed=11)
    alarms = [a for s, e in zip(states.tolist(), evs.tolist(), strict=True) if (a := detector.observe(s, e))]
    assert len(alarms) <= 1
    scenario = Scenario.from_mapping(
        pioneer, {"changes": [{"from": "q1", "event": "X", "kind": "step", "start": 0, "to": 0.15, "compensate": "o"}]}
    )
    changed_states, changed_events = events(pioneer, 8000, seed=12, pi=scenario.pi_tilde(1))
    alarms = [
        a
        for s, e in zip(changed_states.tolist(), changed_events.tolist(), strict=True)
        if (a := detector.observe(s, e))
    ]
    assert [pioneer.state_names[a.state] for a in alarms][:1] == ["q1"]
    assert alarms[0].event_index - 40_000 < 2000


def test_a_batch_raises_the_alarms_of_its_events_one_by_one_and_its_window_is_exact(pioneer):
    scenario = Scenario.from_mapping(
        pioneer, {"changes": [{"from": "q1", "event": "X", "kind": "step", "start": 0, "to": 0.15, "compensate": "o"}]}
    )
    before, after = events(pioneer, 20_000, seed=21), events(pioneer, 20_000, seed=22, pi=scenario.pi_tilde(1))
    states, evs = (np.concatenate(pair).tolist() for pair in zip(before, after, strict=True))
    one_by_one, batched = DriftDetector(pioneer), DriftDetector(pioneer)
    singles = [a for s, e in zip(states, evs, strict=True) if (a := one_by_one.observe(s, e))]
    batches = [
        a for k in range(0, len(states), 777) for a in batched.observe_many(states[k : k + 777], evs[k : k + 777])
    ]
    assert singles == batches and singles  # the step raised at least one alarm, at the same events
    few, cuts = DriftDetector(pioneer), np.random.default_rng(3).integers(1, 13, len(states)).cumsum()
    small = [a for k, end in zip([0, *cuts], cuts, strict=False) for a in few.observe_many(states[k:end], evs[k:end])]
    assert small == singles  # batches of 1 to 12 events, below and above SCALAR_BATCH
    q1 = pioneer.state_index["q1"]
    visits = [e for s, e in zip(states, evs, strict=True) if s == q1]
    tested = len(visits) - len(visits) % batched.check_every  # the window as of the row's latest test
    expected = np.bincount(visits[tested - batched.window : tested], minlength=pioneer.n_events)
    assert batched.window_counts(q1).tolist() == expected.tolist()
    with pytest.raises(InputError, match="multiple of check_every"):
        DriftDetector(pioneer, window=310, check_every=25)
    with pytest.raises(InputError, match="check_every 256 must be at most 255"):
        DriftDetector(pioneer, window=512, check_every=256)
    assert DriftDetector(pioneer, window=510, check_every=255).check_every == 255


def test_scenarios_move_pi_and_keep_rows(pioneer):
    base = pioneer.nominal_pi_tilde()
    q16, x, s = pioneer.state_index["q16"], pioneer.event_index["X"], pioneer.event_index["s"]
    ramp = Scenario.from_mapping(
        pioneer,
        {
            "changes": [
                {"from": "q16", "event": "X", "kind": "ramp", "start": 100, "end": 200, "to": 0.70, "compensate": "s"}
            ]
        },
    )
    assert ramp.pi_tilde(0)[q16, x] == pytest.approx(base[q16, x])
    assert ramp.pi_tilde(150)[q16, x] == pytest.approx((base[q16, x] + 0.70) / 2)
    assert ramp.pi_tilde(10_000)[q16, x] == pytest.approx(0.70)
    np.testing.assert_allclose(ramp.pi_tilde(150).sum(axis=1), base.sum(axis=1))
    wave = Scenario.from_mapping(
        pioneer,
        {
            "changes": [
                {"from": "q16", "event": "X", "kind": "sinusoid", "amplitude": 0.1, "period": 400, "compensate": "s"}
            ]
        },
    )
    assert wave.pi_tilde(100)[q16, s] == pytest.approx(base[q16, s] - 0.1)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"from": "q99", "event": "X", "kind": "step", "to": 0.1, "compensate": "s"}, "unknown or missing"),
        ({"from": "q16", "event": "X", "kind": "spiral", "to": 0.1, "compensate": "s"}, "kind must be one of"),
        ({"from": "q16", "event": "X", "kind": "step", "to": 0.99, "compensate": "s"}, "goes negative"),
        ({"from": "q16", "event": "X", "kind": "step", "to": 0.5, "compensate": "X"}, "two transitions"),
    ],
)
def test_bad_scenarios_are_refused(pioneer, change, message):
    with pytest.raises(InputError, match=message):
        Scenario.from_mapping(pioneer, {"changes": [change]})


@pytest.mark.parametrize(("name", "visits", "tolerance"), [("forgetting", 20_000, 1e-9), ("pf", 3000, 0.02)])
def test_forgetting_under_censoring_keeps_the_split_among_the_disabled_events(name, visits, tolerance):
    """c and d are disabled after 3000 open-loop visits; censored visits say nothing about c:d, so their
    ratio must stay what the open-loop visits said (in the forgetting mode it relaxed from 2.0 to 1.01,
    the prior's, after 20 000). The pf keeps it in every level particle; its mixture moves a little,
    as the enabled events reweigh the particles."""
    plant = split_plant()
    mode = make_mode(name, plant)
    rng = np.random.default_rng(41)
    p = plant.nominal_pi_tilde()[0] / 0.95
    for e in rng.choice(4, size=3000, p=p).tolist():
        mode.observe(0, e)
    c, d = plant.event_index["c"], plant.event_index["d"]
    before = mode.p_hat()[0, d] / mode.p_hat()[0, c]
    enabled = np.array([True, True, False, False])
    for e in rng.choice(2, size=visits, p=p[:2] / p[:2].sum()).tolist():
        mode.observe(0, e, enabled)
    after = mode.p_hat()[0]
    assert after[d] / after[c] == pytest.approx(before, rel=tolerance)
    assert after[c] + after[d] == pytest.approx(0.4 / 0.95, abs=0.08)  # and their share of the row, roughly


class Recorded(DriftDetector):
    """The detector, recording every test: (its segment's visits, whether it fired)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.record = []

    def _test(self, state):
        p_value, threshold, rung = super()._test(state)
        self.record.append((self.visits[state], p_value <= threshold))
        return p_value, threshold, rung


def test_the_detector_is_calibrated_right_after_start_and_after_every_rearm(pioneer):
    """At α = 0.05 and a window of 100 visits, so that re-arms are many: on a stationary plant the
    first test of each segment (a fresh reference as small as the window, against a fresh window)
    and every test on a small reference fire at most α of the time, as all tests do."""
    alpha = 0.05
    detector = Recorded(pioneer, window=100, alpha=alpha)
    states, evs = events(pioneer, 1_000_000, seed=43)
    detector.observe_many(states, evs)
    record = np.array(detector.record)
    first, small = record[:, 0] == 200, record[:, 0] < 400
    assert first.sum() >= 300 and len(record) > 30_000
    for tests in (first, small, np.ones(len(record), dtype=bool)):
        assert record[tests, 1].mean() <= alpha


def test_a_drift_detector_gives_the_garbage_collector_a_bounded_few_objects_to_walk_however_long_it_runs(pioneer):
    """A shard keeps one detector per robot for as long as it runs: the objects of it that Python's
    cyclic collector tracks are what every full collection walks, 1000 times over. Its chunks are
    bytes (one untracked bytearray per state) and its counts flat lists: 9 tracked objects, however
    long it runs. As lists of lists and deques of lists they were some 870 after 60 000 events."""
    import gc

    def walked(detector: DriftDetector) -> int:
        """The tracked objects a full collection visits because of this detector (its plant is shared)."""
        seen, stack = set(), [v for k, v in vars(detector).items() if k != "plant"]
        while stack:
            item = stack.pop()
            if id(item) not in seen and gc.is_tracked(item):
                seen.add(id(item))
                stack += gc.get_referents(item)
        return len(seen)

    detector = DriftDetector(pioneer)
    states, evs = events(pioneer, 60_000, seed=8)
    counts = []
    for k in range(0, 60_000, 5_000):
        detector.observe_many(states[k : k + 5_000], evs[k : k + 5_000])
        gc.collect()
        counts.append(walked(detector))
    assert max(counts) < 20 and counts[-1] == counts[len(counts) // 2]
