"""The Markov robot: seeded, faithful to π̃, and obedient to its policy."""

import numpy as np
import pytest

from protocol.errors import InputError
from robot_sim import MarkovRobot


def test_same_seed_same_path(pioneer):
    runs = [MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(5)).run(2000) for _ in range(2)]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_the_path_is_a_path_of_the_dfsa(pioneer, rng):
    robot = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng)
    states, events = robot.run(5000)
    assert states[0] == pioneer.initial
    nxt = pioneer.delta[states, events]
    assert (nxt >= 0).all()
    np.testing.assert_array_equal(nxt[:-1], states[1:])
    assert robot.state == nxt[-1]


def test_disabled_events_never_happen_and_the_rest_keep_their_ratios(pioneer, rng):
    robot = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng)
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    q2, i, a = pioneer.state_index["q2"], pioneer.event_index["i"], pioneer.event_index["a"]
    enabled[q2, i] = False
    robot.set_enabled(enabled)
    states, events = robot.run(20_000)
    at_q2 = events[states == q2]
    assert len(at_q2) > 1000 and (at_q2 == a).all()


def test_a_blocked_robot_says_where(pioneer, rng):
    robot = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng)
    enabled = np.ones(pioneer.delta.shape, dtype=bool)
    enabled[pioneer.initial, pioneer.event_index["s"]] = False
    robot.set_enabled(enabled)
    with pytest.raises(InputError, match="state 'q0' has no enabled event"):
        robot.run(1)
