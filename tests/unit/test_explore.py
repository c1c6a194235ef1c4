"""Exploration that unfreezes a disabled state: the q16 ramp there and back (0.60 → 0.70 → 0.60).

Once `i` is disabled, q16 is never visited again; without exploration the supervisor can never see
the plant come back. With it, probes within a 5 % budget let the drift detector see the row again,
and the anytime rule drops the disable. Both arms run the same seeds in one lockstep loop."""

from pathlib import Path

import numpy as np
import pytest

from estimator.measure import measure_of
from protocol.plant_io import load_plant
from robot_sim import MarkovRobot
from robot_sim.scenario import Scenario
from supervisor.explore import ExploreConfig, Explorer
from supervisor.optimal import synthesize
from tests.support.closed_loop import Anytime, closed_loop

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
