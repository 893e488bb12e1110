"""Delay sampling: delay = max(0, base + jitter * Q(U)) with one uniform U in [0, 1) per draw.

Q is the unit quantile function of the chosen shape (continuous versions of netem's tables):

    uniform       Q(u) = 2u - 1                       -> uniform on [base - jitter, base + jitter)
                                                         (netem's behaviour with no table loaded)
    normal        Q(u) = Phi^-1(u)                    -> N(base, jitter^2)  (netem's table cuts at +-4)
    pareto        Q(u) = ((1-u)^(-1/3) - 1.5) * 4/3   -> X ~ Pareto(x_m=1, alpha=3), shifted by its
                                                         mean 1.5 and scaled by 4/3 like netem's
                                                         pareto.dist; mean 0, std 2/sqrt(3) = 1.1547,
                                                         minimum -2/3 (no upper cap, netem caps at ~4)
    paretonormal  Q(u) = (Phi^-1(u) + 3 Q_pareto(u)) / 4
                                                      -> quantile average (0.25 normal + 0.75 pareto,
                                                         comonotone, as netem's entry-wise table);
                                                         mean 0, std 1.0518 (quadrature)

With jitter == 0 no uniform is drawn (netem's tabledist returns mu when sigma == 0).
Negative samples are clamped to 0 ("send now").  Using exactly one uniform per draw keeps the
delay stream aligned and allows a Gaussian-copula correlation to be added later.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Callable

from .config import DelayConfig

__all__ = ["DelaySampler", "QUANTILES", "UNIT_STD", "uniform_q", "normal_q", "pareto_q", "paretonormal_q"]

_ND = NormalDist()
_TINY = 2.0**-60


def uniform_q(u: float) -> float:
    return 2.0 * u - 1.0


def normal_q(u: float) -> float:
    return _ND.inv_cdf(u if u > 0.0 else _TINY)


def pareto_q(u: float) -> float:
    return ((1.0 - u) ** (-1.0 / 3.0) - 1.5) * (4.0 / 3.0)


def paretonormal_q(u: float) -> float:
    return (normal_q(u) + 3.0 * pareto_q(u)) / 4.0


QUANTILES: dict[str, Callable[[float], float]] = {
    "uniform": uniform_q,
    "normal": normal_q,
    "pareto": pareto_q,
    "paretonormal": paretonormal_q,
}

#: standard deviation of jitter * Q(U) in units of jitter (before clamping at 0); all means are 0.
UNIT_STD: dict[str, float] = {
    "uniform": 1.0 / math.sqrt(3.0),
    "normal": 1.0,
    "pareto": 2.0 / math.sqrt(3.0),
    "paretonormal": math.sqrt(1.1062353722724663),  # (13 + 6 E[Z Q_pareto]) / 16, by quadrature
}


class DelaySampler:
    __slots__ = ("base", "jitter", "distribution", "_q")

    def __init__(self, cfg: DelayConfig) -> None:
        self.base = float(cfg.base)
        self.jitter = float(cfg.jitter)
        self.distribution = cfg.distribution
        self._q = QUANTILES[cfg.distribution]

    def sample(self, u: Callable[[], float]) -> float:
        if self.jitter == 0.0:
            return self.base
        d = self.base + self.jitter * self._q(u())
        return d if d > 0.0 else 0.0

    def mean(self) -> float:
        """Mean before clamping (every shape has zero-mean Q)."""
        return self.base

    def std(self) -> float:
        """Standard deviation before clamping."""
        return self.jitter * UNIT_STD[self.distribution]
