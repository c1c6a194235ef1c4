"""The targeted test of sign(μ*_j): its variance, its boundary, and its validity at the plants where it
is hardest, μ*(q16) exactly 0 and ±0.01, over 1000 streams of 50 000 events read every 50."""

import numpy as np
import pytest

from protocol.errors import InputError
from protocol.plant_io import load_plant
from supervisor.anytime import decide
from supervisor.optimal import synthesize
from supervisor.robust import box_of
from supervisor.targeted import (
    MIN_VISITS,
    from_evidence,
    log_inverse_alphas,
    log_mixture,
    statistic,
    verdicts,
)
from tests.support.closed_loop import visit_frequencies, wrong_acts

ALPHA = 0.01
# q16's self-loop X (its exit s takes the rest of 0.95) at which μ*(q16) is 0, +0.01 and −0.01,
# found by root finding (brentq to 1e-14) on `synthesize(...).mu[q16]`; checked below
BOUNDARY = {0.0: 0.6279359317817805, 0.01: 0.6225769287760747, -0.01: 0.6395448955177385}
STREAMS, EVENTS, EVERY = 1000, 50_000, 50


def with_self_loop(plant, x):
    pi = plant.nominal_pi_tilde().copy()
    q16 = plant.state_index["q16"]
    pi[q16, plant.event_index["X"]], pi[q16, plant.event_index["s"]] = x, 0.95 - x
    return pi


def test_the_tested_states_are_those_a_controllable_event_enters(pioneer):
    names = {pioneer.state_names[j] for j in np.flatnonzero(box_of(pioneer).entered)}
    assert names == {"q0", "q1", "q4", "q9", "q11", "q12", "q16"}
    with pytest.raises(InputError, match="alpha"):
        log_inverse_alphas(pioneer, np.ones(pioneer.n_states), 1.0)


def test_the_budget_sums_to_alpha_over_every_combination_of_segments(pioneer):
    """One row's segment weights w(r), read off α_j as its segment number r runs to 20 000, add up
    to 1 with the tail beyond (ε/20 000), and the tested states share α equally."""
    base = log_inverse_alphas(pioneer, np.ones(pioneer.n_states), ALPHA)
    r = np.ones((20_000, pioneer.n_states))
    r[:, pioneer.state_index["q16"]] = np.arange(1, 20_001)
    weights = np.exp(base - log_inverse_alphas(pioneer, r, ALPHA)) * (1 - 0.1)  # w(r) = (w(r)/w(1))·w(1)
    assert weights.sum() + 0.1 / 20_000 == pytest.approx(1.0, rel=1e-9)
    assert int(box_of(pioneer).entered.sum()) * np.exp(-base) == pytest.approx(ALPHA * 0.9**12)  # 12 rows of ≥ 2 events


def test_the_variance_is_the_sampling_variance_of_the_estimate(pioneer):
    """4000 draws of every row's evidence at the visits of 40 000 events of the nominal plant
    (μ*(q16) = 0.047, seven standard deviations from its kink at 0): the spread of μ̂*(q16) is the
    delta-method V within Monte Carlo error (±5 %; the standard error of a variance of 4000 draws is
    2.2 %), and its mean is μ* within 3 standard errors."""
    pi = pioneer.nominal_pi_tilde()
    frequencies, rows = visit_frequencies(pioneer, pi, np.zeros(pioneer.delta.shape, dtype=bool))
    visits = np.round(frequencies * 40_000).astype(int)
    counts = np.random.default_rng(3).multinomial(visits, rows, size=(4000, pioneer.n_states))
    q16 = pioneer.state_index["q16"]
    mu, variance = statistic(pioneer, *from_evidence(pioneer, counts))
    assert np.var(mu[:, q16]) == pytest.approx(np.median(variance[:, q16]), rel=0.05)
    truth = synthesize(pioneer, pi).mu[q16]
    assert abs(np.mean(mu[:, q16]) - truth) < 3 * np.sqrt(np.median(variance[:, q16]) / 4000)


def test_the_mixture_boundary_holds_a_driftless_path_at_every_step():
    """10 000 Gaussian paths of drift 0 in information time, 1000 steps from I = 1 (ρ = 400 lies
    inside): the mixture against μ ≥ 0 ever reaches 1/δ in at most δ of them (δ = 0.05; measured
    0.0083, Monte Carlo error ±0.0009), and not in under δ/10 (the boundary is near its level)."""
    rng = np.random.default_rng(5)
    delta, steps = 0.05, 1000
    score = np.cumsum(rng.normal(size=(10_000, steps)), axis=1)  # S at I = 1, 2, …
    information = np.arange(1, steps + 1)
    crossed = (log_mixture(score / information, 1.0 / information) >= np.log(1 / delta)).any(axis=1).mean()
    assert delta / 10 <= crossed <= delta


def test_the_verdicts_read_the_sign_and_know_nothing_without_evidence(pioneer):
    level = np.array(10.0)
    negative, nonnegative = verdicts(
        np.array([-0.1, 0.1, -0.1, -1e-12, 0.1]), np.array([1e-4, 1e-4, np.inf, 0, 1]), level
    )
    assert negative.tolist() == [True, False, False, False, False]
    assert nonnegative.tolist() == [False, True, False, True, False]


def test_a_row_without_enough_evidence_keeps_every_state_it_reaches_undecided(pioneer):
    """Plenty of evidence that q16 is bad, but q11's row (reached from q16) seen 99 times: the targeted
    test decides nothing; at 100 visits it calls q16 bad. (The shipped rule adds the finite-sample box,
    which may decide on thin rows by itself: `test_anytime.py`.)"""
    pi = with_self_loop(pioneer, 0.75)
    frequencies, rows = visit_frequencies(pioneer, pi, np.zeros(pioneer.delta.shape, dtype=bool))
    counts = np.round(frequencies[:, None] * 200_000 * rows)
    q11 = pioneer.state_index["q11"]
    none = np.zeros(pioneer.delta.shape, dtype=bool)
    ones = np.ones(pioneer.n_states)
    assert decide(pioneer, counts, ones, none, None, ALPHA).any()
    for seen, decided in ((MIN_VISITS - 1, False), (MIN_VISITS, True)):
        thin = counts.copy()
        thin[q11] = np.round(rows[q11] * seen)
        thin[q11, pioneer.event_index["p"]] = seen - thin[q11].sum() + thin[q11, pioneer.event_index["p"]]
        level = log_inverse_alphas(pioneer, ones, ALPHA)
        negative, _ = verdicts(*statistic(pioneer, *from_evidence(pioneer, thin)), level)
        assert negative[pioneer.state_index["q16"]] == decided
    assert not decide(pioneer, np.zeros(pioneer.delta.shape), ones, none, None, ALPHA).any()


def test_the_boundary_plants_are_where_they_are_said_to_be(pioneer):
    q16 = pioneer.state_index["q16"]
    for target, x in BOUNDARY.items():
        assert synthesize(pioneer, with_self_loop(pioneer, x), tie_tol=0).mu[q16] == pytest.approx(target, abs=1e-12)


@pytest.mark.timeout(900)  # about 50 s of CPU each; minutes on a loaded machine
@pytest.mark.parametrize("target", sorted(BOUNDARY))
def test_at_the_boundary_no_act_of_a_run_is_wrong_but_with_probability_alpha(target):
    """1000 streams of 50 000 events, the rule read every 50 (`wrong_acts`: the visits drawn row by
    row): the share of streams with a wrong act is at most α, and at most the share α_j the budget
    gives q16 (the only state near its boundary), within Monte Carlo error: the Poisson count's mean
    plus three of its standard deviations (α_j·1000 = 0.40, so at most 2 of 1000)."""
    plant = load_plant("pioneer-2at")
    seed = sorted(BOUNDARY).index(target)
    streams = wrong_acts(plant, with_self_loop(plant, BOUNDARY[target]), seed, STREAMS, EVENTS, EVERY, ALPHA)
    share = np.exp(-log_inverse_alphas(plant, np.ones(plant.n_states), ALPHA))  # α_j, segments all 1
    assert int(streams.ever_wrong.sum()) <= STREAMS * share + 3 * np.sqrt(STREAMS * share) <= ALPHA * STREAMS
