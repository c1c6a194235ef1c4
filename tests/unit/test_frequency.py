"""The recursive frequency estimator of eqs. 15–20."""

import numpy as np
import pytest

from estimator.frequency import FrequencyEstimator
from protocol.errors import InputError
from robot_sim import MarkovRobot


def test_counts_follow_eq_19_and_estimates_eq_18_20(pioneer):
    est = FrequencyEstimator(pioneer)
    q1, q9 = pioneer.state_index["q1"], pioneer.state_index["q9"]
    x, o = pioneer.event_index["X"], pioneer.event_index["o"]
    for state, event in [(q1, x), (q1, o), (q1, o), (q9, o)]:
        est.update(state, event)
    assert est.counts[q1, o] == 2 and est.visits[q1] == 3 and est.n_events == 4
    assert est.p_hat()[q1, o] == pytest.approx(2 / 3)
    assert est.pi_tilde()[q1, o] == pytest.approx(2 / 3 * 0.95)
    assert est.pi_tilde()[pioneer.state_index["q2"]].sum() == 0.0  # never visited: p̂ = 0
    assert not est.visited[pioneer.state_index["q2"]]


def test_batch_equals_one_at_a_time(pioneer, rng):
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(5000)
    batch, single = FrequencyEstimator(pioneer), FrequencyEstimator(pioneer)
    batch.update_batch(states, events)
    for s, e in zip(states.tolist(), events.tolist(), strict=True):
        single.update(s, e)
    np.testing.assert_array_equal(batch.counts, single.counts)


def test_an_invalid_batch_is_rejected_whole(pioneer):
    est = FrequencyEstimator(pioneer)
    q0, s, x = pioneer.state_index["q0"], pioneer.event_index["s"], pioneer.event_index["X"]
    with pytest.raises(InputError, match=r"batch entry 1 .* nothing from this batch was counted"):
        est.update_batch(np.array([q0, q0]), np.array([s, x]))
    with pytest.raises(InputError, match="batch entry 0"):
        est.update_batch(np.array([99]), np.array([0]))
    with pytest.raises(InputError, match="not a transition"):
        est.update(q0, x)
    assert est.n_events == 0


def test_identification_converges_to_the_truth(pioneer):
    truth = pioneer.nominal_pi_tilde()
    errors = []
    robot = MarkovRobot(pioneer, truth, np.random.default_rng(7))
    est = FrequencyEstimator(pioneer)
    for total in (1_000, 10_000, 300_000):
        est.update_batch(*robot.run(total - est.n_events))
        errors.append(np.abs(est.pi_tilde() - truth)[est.visited].max())
    assert errors[-1] < 0.015
    assert errors[2] < errors[1] < errors[0]
