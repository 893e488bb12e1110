"""Statistical checks of the loss models against their closed-form formulas (seeded)."""

import math

import numpy as np
import pytest
from scipy import stats

from netem import (
    BernoulliModel,
    BurstLoss,
    FourStateModel,
    GilbertElliottModel,
    MarkovModel,
    make_loss_model,
)


def loss_runs(x: np.ndarray) -> np.ndarray:
    """Lengths of maximal runs of True."""
    d = np.diff(np.concatenate([[0], x.astype(np.int8), [0]]))
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


def scripted(values):
    it = iter(values)
    return lambda: next(it)


def test_bernoulli_rate_and_runs():
    m = BernoulliModel(0.1)
    x = m.simulate(200_000, seed=1)
    n = x.size
    assert abs(x.mean() - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n)
    assert loss_runs(x).mean() == pytest.approx(m.mean_burst(), rel=0.03)
    assert m.mean_burst() == pytest.approx(1 / 0.9)


def test_markov_keeps_marginal_and_correlation():
    m = MarkovModel(0.1, 0.9)
    x = m.simulate(300_000, seed=2)
    assert x.mean() == pytest.approx(0.1, abs=0.01)
    xf = x.astype(float)
    assert np.corrcoef(xf[:-1], xf[1:])[0, 1] == pytest.approx(0.9, abs=0.02)
    assert m.mean_burst() == pytest.approx(1 / (0.9 * 0.1))
    assert loss_runs(x).mean() == pytest.approx(m.mean_burst(), rel=0.06)


def test_markov_rho_zero_is_bernoulli():
    m = MarkovModel(0.2, 0.0)
    x = m.simulate(100_000, seed=3)
    assert x.mean() == pytest.approx(0.2, abs=0.006)
    assert loss_runs(x).mean() == pytest.approx(1 / 0.8, rel=0.03)


def test_simple_gilbert_loss_and_geometric_runs():
    m = GilbertElliottModel(0.01, 0.3)
    assert m.stationary_loss() == pytest.approx(0.01 / 0.31)
    assert m.mean_burst() == pytest.approx(1 / 0.3)
    x = m.simulate(400_000, seed=4)
    assert x.mean() == pytest.approx(m.stationary_loss(), rel=0.06)
    runs = loss_runs(x)
    assert runs.mean() == pytest.approx(1 / 0.3, rel=0.04)
    # chi-square: run lengths ~ Geometric(r)
    kmax = 8
    obs = np.array([np.sum(runs == k) for k in range(1, kmax)] + [np.sum(runs >= kmax)])
    pk = stats.geom(0.3).pmf(np.arange(1, kmax))
    exp = np.concatenate([pk, [1 - pk.sum()]]) * runs.size
    assert stats.chisquare(obs, exp).pvalue > 0.001
    gaps = loss_runs(~x)
    assert gaps.mean() == pytest.approx(m.mean_gap(), rel=0.05)


def test_general_gilbert_elliott():
    m = GilbertElliottModel(0.05, 0.25, one_minus_h=0.8, one_minus_k=0.01)
    want = (0.01 * 0.25 + 0.8 * 0.05) / 0.30
    assert m.stationary_loss() == pytest.approx(want)
    x = m.simulate(300_000, seed=5)
    assert x.mean() == pytest.approx(want, rel=0.04)
    assert loss_runs(x).mean() == pytest.approx(m.mean_burst(), rel=0.04)


def test_gilbert_elliott_kernel_draw_order():
    m = GilbertElliottModel(0.5, 0.5, one_minus_h=1.0, one_minus_k=0.0)
    # GOOD: U1=0.1 < p -> BAD, but the loss uses the arrival state GOOD (1-k = 0) -> kept
    assert m.lost(scripted([0.1, 0.5])) is False and m.bad
    # BAD: U1=0.9 >= r -> stays BAD; U2 = 0.5 > h = 0 -> lost
    assert m.lost(scripted([0.9, 0.5])) is True and m.bad
    # BAD: U1=0.1 < r -> GOOD, loss still decided with BAD -> lost
    assert m.lost(scripted([0.1, 0.5])) is True and not m.bad
    assert m.draws_per_packet == 2


def test_four_state_entered_state_decides_and_one_draw():
    m = FourStateModel(p13=0.2, p31=0.3, p32=0.2, p23=0.4, p14=0.1)
    assert m.lost(scripted([0.05])) is True and m.state == 4     # x < p14
    assert m.lost(scripted([0.99])) is False and m.state == 1    # 4 -> 1 always
    assert m.lost(scripted([0.25])) is True and m.state == 3     # p14 <= x < p14 + p13
    assert m.lost(scripted([0.1])) is False and m.state == 2     # x < p32
    assert m.lost(scripted([0.5])) is False and m.state == 2     # stay in 2
    assert m.lost(scripted([0.3])) is True and m.state == 3      # x < p23
    assert m.lost(scripted([0.45])) is False and m.state == 1    # p32 <= x < p32 + p31
    assert m.lost(scripted([0.95])) is False and m.state == 1


def test_burst_helper_maps_to_simple_gilbert():
    cfg = BurstLoss(rate=0.05, mean_burst=4)
    ge = cfg.to_gilbert_elliott()
    assert ge.r == pytest.approx(0.25) and ge.p == pytest.approx(0.05 / (4 * 0.95))
    m = make_loss_model(cfg)
    assert m.stationary_loss() == pytest.approx(0.05)
    assert m.mean_burst() == pytest.approx(4.0)
    x = m.simulate(400_000, seed=6)
    assert x.mean() == pytest.approx(0.05, rel=0.07)
    assert loss_runs(x).mean() == pytest.approx(4.0, rel=0.05)


def test_four_state_statistics():
    m = FourStateModel(p13=0.02, p31=0.3, p32=0.2, p23=0.4, p14=0.01)
    assert m.stationary_loss() == pytest.approx(0.0691, abs=1e-4)
    assert m.mean_burst_period() == pytest.approx(5.0)
    assert m.burst_density() == pytest.approx(2 / 3)
    assert m.mean_gap_period() == pytest.approx(50.5)
    # consistency check from the fact sheet
    g = m.gap_density()
    eb, eg = m.mean_burst_period(), m.mean_gap_period()
    assert (m.burst_density() * eb + g * eg) / (eb + eg) == pytest.approx(m.stationary_loss())
    pi = m.stationary()
    assert pi @ m.transition_matrix() == pytest.approx(pi)

    n = 300_000
    rng = np.random.default_rng(7)
    from netem import UniformStream

    u = UniformStream(rng)
    m.reset()
    states = np.empty(n, np.int8)
    lost = np.empty(n, bool)
    for i in range(n):
        lost[i] = m.lost(u)
        states[i] = m.state
    assert lost.mean() == pytest.approx(m.stationary_loss(), rel=0.05)
    assert np.array_equal(lost, (states == 3) | (states == 4))
    in_burst = (states == 2) | (states == 3)
    b_runs = loss_runs(in_burst)
    g_runs = loss_runs(~in_burst)
    assert b_runs.mean() == pytest.approx(5.0, rel=0.05)
    assert g_runs.mean() == pytest.approx(50.5, rel=0.06)
    assert lost[in_burst].mean() == pytest.approx(2 / 3, rel=0.03)
    assert lost[~in_burst].mean() == pytest.approx(g, rel=0.15)
    assert loss_runs(lost).mean() == pytest.approx(m.mean_burst(), rel=0.05)
    freq = np.bincount(states, minlength=5)[1:] / n
    assert freq == pytest.approx(pi, abs=0.01)
