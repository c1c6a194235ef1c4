"""Exploration that unfreezes a disabled state: the q16 ramp there and back (0.60 → 0.70 → 0.60).

Once `i` is disabled, q16 is never visited again; without exploration the supervisor can never see
the plant come back. With it, probes within a 5 % budget let the drift detector see the row again,
and the anytime rule drops the disable. Both arms run the same seeds in one lockstep loop."""

from pathlib import Path

import numpy as np
import pytest

from estimator.measure import measure_of
from estimator.service import EstimatorCore
from protocol.keys import Robot
from protocol.plant_io import load_plant
from robot_sim import MarkovRobot
from robot_sim.scenario import Scenario
from supervisor.explore import ExploreConfig, Explorer
from supervisor.optimal import synthesize
from supervisor.service import SupervisorCore
from tests.support.closed_loop import Anytime, closed_loop
from tests.support.events import columns_of, events_from
from tests.support.wire import received_estimate

ROOT = Path(__file__).resolve().parents[2]
INTO_Q16 = {("q2", "i"), ("q3", "i"), ("q14", "i"), ("q17", "i")}
SEEDS = (0, 1, 2)
EVENTS, FALL = 140_000, 100_000
RECOVERY = 30_000  # events from the true optimum's switch back to lmid's re-enable: the figure this test holds
EVERY = 200


def test_the_explorer_spends_within_its_budget_and_probes_a_stale_disable(pioneer):
    config = ExploreConfig(budget=0.05, probe_events=1000, memory_events=5000)
    explorer = Explorer(pioneer, config, np.random.default_rng(3))
    disabled = np.zeros(pioneer.delta.shape, dtype=bool)
    for state in ("q2", "q3", "q14", "q17"):
        disabled[pioneer.state_index[state], pioneer.event_index["i"]] = True
    evidence = np.zeros(pioneer.delta.shape)
    q16 = pioneer.state_index["q16"]
    evidence[q16, pioneer.event_index["X"]], evidence[q16, pioneer.event_index["s"]] = 7000, 2500  # sure: bad
    probing = [explorer.step(n, disabled, evidence).any() for n in range(0, 400_000, 50)]
    assert sum(probing) * 50 <= config.budget * 400_000  # events under a probe, counted from outside
    assert explorer.probes >= 3 and any(probing)  # the frozen row goes stale, and gets probed
    assert not any(probing[: 5000 // 50])  # but not while its evidence is fresh and sure
    with pytest.raises(Exception, match="budget must lie"):
        ExploreConfig(budget=0.0)


def test_a_supervisor_restarted_on_a_long_run_spends_only_its_own_events_budget(pioneer):
    """Restarted every 5 000 events from event 100 000 on, explorers must not each spend the budget of
    the 100 000 events before them: over the whole run, at most `budget` of the events are probes."""
    config = ExploreConfig(budget=0.05, probe_events=1000, memory_events=5000)
    disabled = np.zeros(pioneer.delta.shape, dtype=bool)
    disabled[pioneer.state_index["q2"], pioneer.event_index["i"]] = True
    evidence = np.zeros(pioneer.delta.shape)  # nothing known: every disable is worth probing
    probed = 0
    for restart in range(100_000, 300_000, 5000):
        explorer = Explorer(pioneer, config, np.random.default_rng(restart), start_events=restart)
        probed += 50 * sum(explorer.step(n, disabled, evidence).any() for n in range(restart, restart + 5000, 50))
    assert probed <= config.budget * 200_000


def recovered(run):
    """The event from which the run's rule enables the i's into q16 again (after the plant came back)."""
    return run.first(INTO_Q16, since=FALL, present=False, decided=True)


@pytest.fixture(scope="module")
def there_and_back():
    plant = load_plant("pioneer-2at")
    scenario = Scenario.load(plant, ROOT / "deploy" / "scenarios" / "q16-reversed.yaml")
    arms = [ExploreConfig()] * len(SEEDS) + [None] * len(SEEDS)  # the same seeds, with and without
    runs = closed_loop(plant, scenario, Anytime(plant, len(arms), explore=arms), SEEDS + SEEDS, EVENTS, every=EVERY)
    return plant, scenario, runs[: len(SEEDS)], runs[len(SEEDS) :]


def test_exploration_re_enables_i_after_the_plant_comes_back_and_only_then(there_and_back):
    plant, scenario, explored, frozen = there_and_back
    back = next(k for k in range(FALL, EVENTS, 50) if not synthesize(plant, scenario.pi_tilde(k)).disabled.any())
    for run in (*explored, *frozen):
        assert run.first(INTO_Q16, decided=True) < FALL  # the rise was seen (after ~65k events: it rests on evidence)
    for run in explored:
        again = recovered(run)
        assert again is not None and back - 2000 <= again <= back + RECOVERY
        assert run.probes >= 1
    assert all(recovered(run) is None for run in frozen)


def test_exploration_costs_little_and_recovers_the_optimums_measure(there_and_back):
    """The measure (μ of the initial state under the policy in force, on the true plant): once it has
    re-enabled, an explored run holds the optimum's own; a frozen run loses 9 % for ever. While the
    plant is still at 0.70, the probes cost at most 10 % of it."""
    plant, scenario, explored, frozen = there_and_back
    optimum = measure_of(plant, scenario.pi_tilde(EVENTS))[plant.initial]  # at 0.60 the optimum disables nothing
    after_fall = slice((FALL + 2000) // EVERY, None)
    still_high = slice(90_000 // EVERY, FALL // EVERY)
    for with_probes, without in zip(explored, frozen, strict=True):
        since = recovered(with_probes) // EVERY
        assert min(with_probes.measure[since:]) == pytest.approx(optimum, rel=1e-9)
        assert np.mean(with_probes.measure[after_fall]) > np.mean(without.measure[after_fall])
        assert np.mean(without.measure[after_fall]) <= 0.92 * optimum
        assert np.mean(with_probes.measure[still_high]) >= 0.9 * np.mean(without.measure[still_high])


def test_the_chi_collected_per_event_after_recovery_is_the_optimums(there_and_back):
    """χ per event (the mean χ of the states entered) once an explored run has re-enabled, against the
    oracle policy's, which enables everything at 0.60: within 15 %. It is not what the optimum
    maximises: the Markov robot spreads a disabled event's share over the enabled ones, where the
    measure counts it lost, so the frozen runs, which keep `i` disabled, collect over twice as much."""
    plant, scenario, explored, frozen = there_and_back
    states, evs = MarkovRobot(plant, scenario.pi_tilde(EVENTS), np.random.default_rng(9)).run(200_000)
    oracle = plant.chi[plant.delta[states, evs]].mean()  # the optimum at 0.60 disables nothing
    for with_probes, without in zip(explored, frozen, strict=True):
        since = recovered(with_probes) // EVERY
        events = (len(with_probes.chi) - since) * EVERY
        assert np.sum(with_probes.chi[since:]) / events == pytest.approx(oracle, rel=0.15)
        assert np.sum(without.chi[since:]) / events > 2 * oracle


def _estimate(template, counts, evidence, segments):
    """A pi_tilde estimate of r1 with these counts and evidence, read as the supervisor agent reads it."""
    fields = {"counts": counts.tolist(), "n_events": int(counts.sum()), "evidence": evidence.tolist()}
    return received_estimate({**template, **fields, "segments": segments.tolist()})


def _named(plant, mask):
    """The (state, event) names of a mask's pairs."""
    return {(plant.state_names[i], plant.event_names[j]) for i, j in np.argwhere(mask).tolist()}


def _visits(plant, row, pi_tilde, visits):
    """Whole counts of `visits` draws of `row` in the proportions of `pi_tilde`'s row."""
    share = pi_tilde[row] / pi_tilde[row].sum()
    return np.round(share * visits).astype(np.int64)


def test_exploring_lists_only_the_probes_in_force_and_a_probe_that_becomes_the_decision_is_announced(pioneer):
    """A whole run through `SupervisorCore`, an estimate every 50 events: q16 is sure to be bad (self-loop
    0.80), so `i` is disabled; the evidence goes stale and the explorer probes. The first probe runs to
    its end; during the second, a drift alarm renews q16 with evidence that it is good (self-loop 0.40),
    and the rule enables `i` itself. At every look, the latest policy published says exactly what is in
    force: `exploring` the probe's events, `disabled` the rest of the decision. Before, the probe that
    became the decision was never announced: its last message said `exploring` for the rest of the run."""
    q16, q2, a = pioneer.state_index["q16"], pioneer.state_index["q2"], pioneer.event_index["a"]
    bad, good = pioneer.nominal_pi_tilde().copy(), pioneer.nominal_pi_tilde().copy()
    bad[q16, pioneer.event_index["X"]], bad[q16, pioneer.event_index["s"]] = 0.80, 0.15
    good[q16, pioneer.event_index["X"]], good[q16, pioneer.event_index["s"]] = 0.40, 0.55
    evidence = np.stack([_visits(pioneer, i, bad, 20_000) for i in range(pioneer.n_states)])
    counts, segments = evidence.copy(), np.ones(pioneer.n_states, dtype=np.int64)
    estimator = EstimatorCore(pioneer)
    estimator.ingest("r1", columns_of(pioneer, events_from(pioneer, "r1", np.random.default_rng(1), 100)))
    template = estimator.messages(Robot("r1"), 1, 0.0, status=False)["pi_tilde"]
    config = ExploreConfig(budget=0.05, probe_events=400, memory_events=1000)
    supervisor = SupervisorCore(pioneer, min_events=0, seed=5, explore=config)
    published, probes_seen, renewed = [], 0, False
    for look in range(450):  # the probe becomes the decision at look 353
        counts[q2, a] += 50  # censored visits: q2 under a policy that disables its `i`
        policy = supervisor.on_estimate(_estimate(template, counts, evidence, segments), float(look))
        if policy is not None:
            published.append(policy)
        current = supervisor.robots["r1"]
        probe = current.explorer.probe
        probing = set() if probe is None else _named(pioneer, current.decided & probe.pairs)
        latest = published[-1]
        assert {tuple(p) for p in latest["exploring"]} == probing  # only the probes in force
        assert {tuple(p) for p in latest["disabled"]} == _named(pioneer, current.decided) - probing
        assert latest["version"] == len(published)
        if policy is not None and policy["exploring"] and not (published[-2:-1] and published[-2]["exploring"]):
            probes_seen += 1  # a probe began
        if probes_seen == 2 and not renewed:  # during the second probe, the detector fires on q16
            renewed, segments[q16] = True, 2
            fresh = _visits(pioneer, q16, good, 20_000)
            evidence[q16], counts[q16] = fresh, counts[q16] + fresh
    assert renewed, "the explorer never probed twice"
    kinds = [(bool(p["disabled"]), bool(p["exploring"])) for p in published]
    ended = [k for k in range(1, len(kinds)) if kinds[k - 1] == (False, True) and kinds[k] == (True, False)]
    decision = [k for k in range(1, len(kinds)) if kinds[k - 1] == (False, True) and kinds[k] == (False, False)]
    assert ended and decision == [len(published) - 1]  # a probe's end, then the probe that became the decision
    assert published[-1]["rule"] == "anytime" and published[-1]["disabled"] == published[-1]["exploring"] == []
    assert published[0]["disabled"] == [["q14", "i"], ["q17", "i"], ["q2", "i"], ["q3", "i"]]
