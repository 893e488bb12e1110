"""Delay distributions: KS tests (uniform, normal, pareto) and mean/std (pareto, paretonormal)."""

import math
from statistics import NormalDist

import numpy as np
import pytest
from scipy import integrate, stats

from netem import UNIT_STD, DelayConfig, DelaySampler, Link, LinkConfig, UniformStream


def draw(cfg: DelayConfig, n: int, seed: int) -> np.ndarray:
    s = DelaySampler(cfg)
    u = UniformStream(np.random.default_rng(seed))
    return np.array([s.sample(u) for _ in range(n)])


def test_uniform_ks_via_link_histogram():
    cfg = LinkConfig(delay=DelayConfig(base=0.05, jitter=0.02, distribution="uniform", order="reorder"))
    link = Link(cfg, seed=1, name="a1/down")
    n = 20_000
    for i in range(n):
        link.send(i, i * 1e-3)
    out = link.poll(math.inf)
    d = np.array([x.deliver_at - x.sent_at for x in out])
    assert d.min() >= 0.03 - 1e-12 and d.max() < 0.07
    assert stats.kstest(d, stats.uniform(loc=0.03, scale=0.04).cdf).pvalue > 0.01
    c = link.counters()
    assert sum(c["delay_hist"]["counts"]) == n
    assert c["delay_mean"] == pytest.approx(0.05, abs=5e-4)
    assert c["delay_p99"] == pytest.approx(0.05 + 0.98 * 0.02, abs=5e-4)


def test_normal_ks():
    d = draw(DelayConfig(base=0.1, jitter=0.01, distribution="normal"), 20_000, 2)
    assert stats.kstest(d, stats.norm(loc=0.1, scale=0.01).cdf).pvalue > 0.01


def test_pareto_ks_mean_std():
    base, sig = 0.05, 0.01  # minimum base - 2/3 sigma > 0: no clamping
    d = draw(DelayConfig(base=base, jitter=sig, distribution="pareto"), 100_000, 3)
    assert d.min() >= base - 2 / 3 * sig - 1e-12
    # D = base + sig (X - 1.5) 4/3 with X ~ Pareto(alpha=3, x_m=1)
    ref = stats.pareto(b=3, loc=base - 2 * sig, scale=4 * sig / 3)
    assert stats.kstest(d, ref.cdf).pvalue > 0.01
    assert d.mean() == pytest.approx(base, abs=0.02 * sig)
    assert d.std() == pytest.approx(sig * 2 / math.sqrt(3), rel=0.08)
    assert UNIT_STD["pareto"] == pytest.approx(ref.std() / sig)


def test_paretonormal_mean_std():
    base, sig = 0.1, 0.01
    d = draw(DelayConfig(base=base, jitter=sig, distribution="paretonormal"), 100_000, 4)
    nd = NormalDist()
    q = lambda u: (nd.inv_cdf(u) + 3 * (((1 - u) ** (-1 / 3) - 1.5) * 4 / 3)) / 4
    var, _ = integrate.quad(lambda u: q(u) ** 2, 0, 1, limit=200)
    assert math.sqrt(var) == pytest.approx(UNIT_STD["paretonormal"], rel=1e-6)
    assert d.mean() == pytest.approx(base, abs=0.02 * sig)
    assert d.std() == pytest.approx(sig * UNIT_STD["paretonormal"], rel=0.08)
    # quantile-average shape: median is (Phi^-1(.5) + 3 Q_pareto(.5)) / 4
    assert np.median(d) == pytest.approx(base + sig * q(0.5), abs=0.02 * sig)


def test_clamped_at_zero_and_fixed_delay_draws_nothing():
    d = draw(DelayConfig(base=0.0, jitter=0.01, distribution="normal"), 10_000, 5)
    assert d.min() == 0.0
    assert np.mean(d == 0.0) == pytest.approx(0.5, abs=0.02)
    s = DelaySampler(DelayConfig(base=0.02))
    assert s.sample(lambda: pytest.fail("no draw expected")) == 0.02
