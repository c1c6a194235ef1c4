"""Batched μ (`estimator.batch`, `EstimatorCore.estimate_batches`) against the per-robot computation, bit for
bit: a replay and a shard publishing a thousand robots at once must give the same numbers."""

import numpy as np

from estimator.batch import stacked_measures
from estimator.measure import measure_of
from estimator.service import EstimatorCore
from estimator.uncertainty import dirichlet_draws
from protocol import batches
from protocol.keys import Robot
from tests.support.events import events_from, ingest


def test_stacked_measures_are_the_per_robot_measures_bit_for_bit(pioneer, rng):
    draws = dirichlet_draws(pioneer, pioneer.nominal_pi_tilde(), np.full(pioneer.n_states, 30.0), rng, 40)
    enabled = rng.random((40, *pioneer.delta.shape)) > 0.2
    np.testing.assert_array_equal(stacked_measures(pioneer, draws), [measure_of(pioneer, d) for d in draws])
    masked = stacked_measures(pioneer, draws, enabled)
    np.testing.assert_array_equal(masked, [measure_of(pioneer, d, e) for d, e in zip(draws, enabled, strict=True)])


def _policed(core, plant, robot, rng, n, version=1):
    """`n` more events of `robot` under policy `version`, which disables one event at each of the first
    three states that have several."""
    several = [i for i in range(plant.n_states) if plant.defined[i].sum() >= 2][:3]
    disabled = [(plant.state_names[i], plant.event_names[int(np.flatnonzero(plant.defined[i])[0])]) for i in several]
    mask = np.zeros(plant.delta.shape, dtype=bool)
    for state, event in disabled:
        mask[plant.state_index[state], plant.event_index[event]] = True
    if version == 1:
        core.note_policy(robot, version, disabled)
    start = core.robots[robot].last_seq + 1
    ingest(core, events_from(plant, robot, rng, n, enabled=~mask, policy=version, start_seq=start))


def test_the_mu_of_many_robots_in_one_batch_is_each_robots_own_estimate(pioneer, rng):
    """Plain robots, robots never visiting some rows, robots under a policy (censored rows, the MLE),
    and counts under a policy version never announced: one batch, the same μ as one robot at a time
    (the old `measure_of` path and `message_stream` alike)."""
    core = EstimatorCore(pioneer)
    robots = [f"r{k}" for k in range(12)]
    for k, robot in enumerate(robots):
        ingest(core, events_from(pioneer, robot, rng, 5 + 40 * k))
    for robot in robots[8:11]:
        _policed(core, pioneer, robot, rng, 300)
    _policed(core, pioneer, robots[11], rng, 50, version=3)  # a version of which nothing is known
    assert not any(core._uncensored(r) for r in robots[8:])  # the slow path is exercised too
    batch = [
        batches.mu_fields(b, k)
        for b in core.estimate_batches("a", robots, list(range(1, 13)), set(), 5.0)
        for k in range(len(b.robots))
    ]
    for k, (robot, fields) in enumerate(zip(robots, batch, strict=True)):
        pi = core._estimate([robot])[0]
        mu = measure_of(pioneer, pi)
        disabled = core.policies.get(robot, {}).get(core.active_policy.get(robot, 0))
        supervised = mu if disabled is None or not disabled.any() else measure_of(pioneer, pi, ~disabled, x0=mu)
        assert fields["mu"] == mu.tolist() and fields["mu_supervised"] == supervised.tolist()
        assert fields == core.messages(Robot(robot), k + 1, 5.0)["mu"]
        assert fields["n_events"] == int(core.robots[robot].counts.sum())
