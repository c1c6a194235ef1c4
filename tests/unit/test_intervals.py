"""Calibrated intervals: the status's 90 % intervals on π̃ cover the truth 88–92 % of the time in every
mode on the stationary plant (100 seeds × 5 checkpoints), and the zero-π̃ transitions, which were
never covered in the forgetting and pf modes, always are."""

import functools

import numpy as np
import pytest

from estimator.modes import MODES
from estimator.service import EstimatorCore
from estimator.uncertainty import pi_tilde_intervals
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from protocol.plant_io import load_plant
from robot_sim import MarkovRobot
from tests.support.coverage import coverage

CHECKPOINTS = [2000, 3000, 4000, 5000, 6000]


@functools.cache
def measured(mode):
    return coverage(load_plant("pioneer-2at"), mode, range(100), CHECKPOINTS)


@pytest.mark.parametrize("mode", MODES)
def test_90_percent_intervals_cover_88_to_92_percent_in_every_mode(mode):
    result = measured(mode)
    assert result.total > 5000
    assert 0.88 <= result.rate <= 0.92, result


@pytest.mark.parametrize("mode", MODES)
def test_elements_at_an_edge_are_always_covered(mode):
    """π̃ = 0 (q11 --P--> q13, q17 --x--> q10, ...) and the whole row beside them: an interval that
    contains its edge, as an honest one must, covers them every time."""
    result = measured(mode)
    assert result.zero_total > 1000 and result.zero_rate == 1.0


@pytest.mark.parametrize("mode", MODES)
def test_the_status_publishes_these_intervals(pioneer, mode):
    states, events = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(2)).run(1000)
    core = EstimatorCore(pioneer, mode=mode)
    core.ingest("r1", EventColumns(np.arange(1, 1001), states, events, np.zeros(1000, dtype=np.int64)))
    messages = core.messages(Robot("r1"), 1, 0.0)
    estimate, intervals = messages["pi_tilde"], messages["status"]["intervals"]
    counts = np.array(estimate["counts"])
    lo, hi = pi_tilde_intervals(
        pioneer, np.array(estimate["pi_tilde"]), np.array(estimate["concentration"]), 0.9, observed=counts > 0
    )
    np.testing.assert_allclose(intervals["pi_tilde_lo"], lo)
    np.testing.assert_allclose(intervals["pi_tilde_hi"], hi)
    q11, p_fail = pioneer.state_index["q11"], pioneer.event_index["P"]
    assert intervals["pi_tilde_lo"][q11][p_fail] == 0.0 < intervals["pi_tilde_hi"][q11][p_fail]  # never seen
