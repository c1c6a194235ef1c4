"""Attack on the issue "decisions that are safe and in time", claims 1 and 4.

Independent of tests/support/closed_loop: the streams here are walked event by event
(`_decide_sim.run_streams`), censoring counted per visit, the optimum computed by its own policy
iteration (cross-checked by brute force), and only `supervisor.anytime.decide` is the code under test.
"""

import numpy as np
import pytest
from scipy import optimize, stats

from protocol.plant_io import load_plant
from supervisor.optimal import synthesize
from tests.attack._decide_sim import brute_optimum, optimum_by_states, rare_event_plant, run_streams

ALPHA = 0.01
BOUNDARY = {0.0: 0.6279359317817805, 0.01: 0.6225769287760747, -0.01: 0.6395448955177385}


def _pioneer_q16(x):
    plant = load_plant("pioneer-2at")
    pi = plant.nominal_pi_tilde().copy()
    q16 = plant.state_index["q16"]
    pi[q16, plant.event_index["X"]], pi[q16, plant.event_index["s"]] = x, 0.95 - x
    return plant, pi


def test_my_optimum_agrees_with_the_shipped_one_and_with_brute_force():
    plant, pi = rare_event_plant(0.01, 6, 0.0)  # small enough for brute force
    assert np.allclose(brute_optimum(plant, pi), optimum_by_states(plant, pi), atol=1e-12)
    for x in BOUNDARY.values():
        plant, pi = _pioneer_q16(x)
        assert np.allclose(optimum_by_states(plant, pi), synthesize(plant, pi, tie_tol=0).mu, atol=1e-12)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("target", sorted(BOUNDARY))
def test_pioneer_boundary_walked_event_by_event_holds(target):
    """The shipped boundary plants, but walked as a real chain from q0 (runs of self-loops kept),
    250 streams x 50 000 events read every 50 (1000 each in a separate run: 0 wrong)."""
    plant, pi = _pioneer_q16(BOUNDARY[target])
    r = run_streams(plant, pi, optimum_by_states(plant, pi), 300 + int(100 * target), 250, 50_000, 50, ALPHA)
    assert int((r.first_wrong >= 0).sum()) <= 2  # α_j·250 + 3 sd


@pytest.mark.timeout(300)
@pytest.mark.parametrize("p, events", [(0.01, 3000), (0.002, 12_000)])
def test_a_rare_high_value_event_leaves_the_rule_within_alpha(p, events):
    """Claim 1 outside the Pioneer's q16: a tested state qj with μ*(qj) = 0 exactly, whose measure is
    carried by one rare uncontrollable event (probability p) into a good chain. While the rare event
    has not been seen (probability (1 − p)^N after N visits), μ̂* sits at −0.95·p·μ(g1). With ½ added to
    each count the variance was too small by a factor ~ 1/(2pN), the boundary was crossed at N ≈ 3/p
    visits with probability ≈ e^−3, and 8 % of 400 streams made a wrong disable (10 % read every
    event). With log(1/α_j) added (`supervisor.targeted`), P(ever wrong) ≤ α within Monte Carlo error."""
    plant, pi = rare_event_plant(p, 30, 0.0)
    mu_star = optimum_by_states(plant, pi)
    assert abs(mu_star[plant.state_index["qj"]]) < 1e-12
    streams = 400
    r = run_streams(plant, pi, mu_star, 5, streams, events, 50, ALPHA)
    wrong = int((r.first_wrong >= 0).sum())
    # the claim within Monte Carlo error: Binomial(400, 0.01) exceeds 9 with probability < 0.01
    assert wrong <= stats.binom.isf(0.01, streams, ALPHA), f"{wrong} of {streams} streams made a wrong act"


@pytest.mark.timeout(300)
def test_the_reach_floor_is_an_upper_bound_and_about_58_to_62_percent():
    """Claim 4: the most powerful level-0.01 test of the boundary plant against the 0.64 plant, on the
    whole open-loop path to event 40 000 (Neyman–Pearson, simple vs simple: the likelihood ratio of
    q16's self-loops X and exits s; every other row has the same law under both), with its critical
    value found by Monte Carlo under the boundary plant. Its power bounds every valid rule's chance of
    having disabled the i's by 40 000. Measured: 0.60 (bootstrap 0.55-0.62), against the benchmark's
    conditional binomial 0.58: the floor is right and far below 90 %."""
    plant, _ = _pioneer_q16(0.64)
    q16, X, s = plant.state_index["q16"], plant.event_index["X"], plant.event_index["s"]
    b = optimize.brentq(lambda x: optimum_by_states(plant, _pioneer_q16(x)[1])[q16], 0.55, 0.70, xtol=1e-13)
    assert b == pytest.approx(BOUNDARY[0.0], abs=1e-9)
    assert optimum_by_states(plant, _pioneer_q16(0.64)[1])[q16] == pytest.approx(-0.0104, abs=1e-4)

    def walk(x, streams, seed):
        rng = np.random.default_rng(seed)
        pi = _pioneer_q16(x)[1]
        d = np.where(plant.defined, plant.delta, 0)
        w = np.where(plant.defined, pi, 0.0)
        cum = np.cumsum(w, 1) / w.sum(1, keepdims=True)
        st = np.full(streams, plant.initial)
        loops, exits = np.zeros(streams, int), np.zeros(streams, int)
        for _ in range(40_000):
            ev = (rng.random(streams)[:, None] >= cum[st]).sum(1)
            at = st == q16
            loops += at & (ev == X)
            exits += at & (ev == s)
            st = d[st, ev]
        return loops, exits

    p0, p1 = b / 0.95, 0.64 / 0.95
    a, c = np.log(p1 / p0), np.log((1 - p1) / (1 - p0))
    x0, y0 = walk(b, 4000, 1)
    x1, y1 = walk(0.64, 2000, 2)
    critical = np.quantile(a * x0 + c * y0, 0.99)
    power = float(np.mean(a * x1 + c * y1 > critical))
    assert 0.50 <= power <= 0.70  # far below the 90 % target: no valid rule reaches it
