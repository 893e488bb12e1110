"""Loss models: small state machines driven by a stream of uniforms in [0, 1).

Each model exposes
    lost(u) -> bool                 advance one packet (or one control step) and say if it is lost;
                                    ``u`` is a zero-argument callable returning the next uniform
    next_loss_probability() -> float  P(the next packet is lost | current state), no draw, no advance
    stationary_loss() -> float      long-run loss fraction (closed form)
    mean_burst() -> float           mean length of a run of consecutive losses (closed form)
    draws_per_packet                number of uniforms consumed by one lost() call

Draw orders follow the current Linux kernel (net/sched/sch_netem.c) where netem has the model.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .config import (
    BernoulliLoss,
    BurstLoss,
    FourStateLoss,
    GilbertElliottLoss,
    LossConfig,
    MarkovLoss,
    NoLoss,
)

__all__ = [
    "UniformStream",
    "LossModel",
    "NoLossModel",
    "BernoulliModel",
    "MarkovModel",
    "GilbertElliottModel",
    "FourStateModel",
    "make_loss_model",
    "hmm_mean_run",
]

Uniform = Callable[[], float]


class UniformStream:
    """Buffered scalar uniforms from a numpy Generator (same values as ``rng.random()`` calls)."""

    __slots__ = ("_rng", "_buf", "_i", "_block")

    def __init__(self, rng: np.random.Generator, block: int = 1024) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def __call__(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._rng.random(self._block).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


def hmm_mean_run(pi: np.ndarray, T: np.ndarray, ell: np.ndarray) -> float:
    """Mean run of consecutive losses for a stationary Markov chain with per-state loss
    probability ``ell`` (losses conditionally independent given the states):

        E[run] = P(loss) / P(ok at n-1, loss at n) = (pi . ell) / sum_ij pi_i (1-ell_i) T_ij ell_j
    """
    num = float(pi @ ell)
    den = float((pi * (1.0 - ell)) @ T @ ell)
    if num == 0.0:
        return math.nan
    if den == 0.0:
        return math.inf
    return num / den


class LossModel:
    draws_per_packet: int = 1

    def reset(self) -> None:  # pragma: no cover - trivial
        pass

    def lost(self, u: Uniform) -> bool:
        raise NotImplementedError

    def next_loss_probability(self) -> float:
        raise NotImplementedError

    def stationary_loss(self) -> float:
        raise NotImplementedError

    def mean_burst(self) -> float:
        raise NotImplementedError

    def simulate(self, n: int, seed: int | np.random.Generator = 0) -> np.ndarray:
        """Convenience: reset and run ``n`` packets on a fresh stream; returns a bool array."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.reset()
        u = UniformStream(rng)
        lost = self.lost
        return np.fromiter((lost(u) for _ in range(n)), dtype=bool, count=n)


class NoLossModel(LossModel):
    draws_per_packet = 0

    def lost(self, u: Uniform) -> bool:
        return False

    def next_loss_probability(self) -> float:
        return 0.0

    def stationary_loss(self) -> float:
        return 0.0

    def mean_burst(self) -> float:
        return math.nan


class BernoulliModel(LossModel):
    """lost = U < p (netem ``loss random p`` without correlation)."""

    def __init__(self, p: float) -> None:
        self.p = float(p)

    def lost(self, u: Uniform) -> bool:
        return u() < self.p

    def next_loss_probability(self) -> float:
        return self.p

    def stationary_loss(self) -> float:
        return self.p

    def mean_burst(self) -> float:
        return 1.0 / (1.0 - self.p) if self.p < 1.0 else math.inf


class MarkovModel(LossModel):
    """Two-state chain on the previous outcome: P(loss|loss) = p + rho (1-p), P(loss|ok) = p (1-rho).

    Marginal p, lag-1 autocorrelation rho, mean loss run 1/((1-p)(1-rho)); it is simple Gilbert
    with p_G = p (1-rho), r_G = (1-p)(1-rho).  The first packet is lost with probability p
    (chain started in stationarity).  One draw per packet.
    """

    def __init__(self, p: float, rho: float) -> None:
        self.p = float(p)
        self.rho = float(rho)
        self.after_loss = self.p + self.rho * (1.0 - self.p)
        self.after_ok = self.p * (1.0 - self.rho)
        self.reset()

    def reset(self) -> None:
        self.prev: bool | None = None

    def next_loss_probability(self) -> float:
        if self.prev is None:
            return self.p
        return self.after_loss if self.prev else self.after_ok

    def lost(self, u: Uniform) -> bool:
        out = u() < self.next_loss_probability()
        self.prev = out
        return out

    def stationary_loss(self) -> float:
        return self.p

    def mean_burst(self) -> float:
        d = (1.0 - self.p) * (1.0 - self.rho)
        return 1.0 / d if d > 0 else math.inf


class GilbertElliottModel(LossModel):
    """netem ``gemodel``, kernel order: per packet, U1 decides the transition, then U2 decides loss
    with the state the packet *arrived in* (before the transition):

        GOOD: if U1 < p: state = BAD ;  lost = U2 < 1-k
        BAD : if U1 < r: state = GOOD;  lost = U2 > h        (probability 1-h)
    Starts in GOOD.  Two draws per packet, always.
    """

    draws_per_packet = 2

    def __init__(self, p: float, r: float, one_minus_h: float = 1.0, one_minus_k: float = 0.0) -> None:
        self.p, self.r = float(p), float(r)
        self.one_minus_h, self.one_minus_k = float(one_minus_h), float(one_minus_k)
        self.h = 1.0 - self.one_minus_h
        self.reset()

    def reset(self) -> None:
        self.bad = False

    def lost(self, u: Uniform) -> bool:
        if not self.bad:
            if u() < self.p:
                self.bad = True
            return u() < self.one_minus_k
        if u() < self.r:
            self.bad = False
        return u() > self.h

    def next_loss_probability(self) -> float:
        return self.one_minus_h if self.bad else self.one_minus_k

    def stationary_bad(self) -> float:
        s = self.p + self.r
        return self.p / s if s > 0 else 0.0  # p = r = 0: stays GOOD forever

    def stationary_loss(self) -> float:
        pb = self.stationary_bad()
        return (1.0 - pb) * self.one_minus_k + pb * self.one_minus_h

    def _hmm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pb = self.stationary_bad()
        pi = np.array([1.0 - pb, pb])
        T = np.array([[1.0 - self.p, self.p], [self.r, 1.0 - self.r]])
        ell = np.array([self.one_minus_k, self.one_minus_h])
        return pi, T, ell

    def mean_burst(self) -> float:
        """Mean loss run; 1/r for simple Gilbert (1-k = 0, 1-h = 1), HMM formula otherwise."""
        if self.one_minus_k == 0.0 and self.one_minus_h == 1.0:
            return 1.0 / self.r if self.r > 0 else math.inf
        return hmm_mean_run(*self._hmm())

    def mean_gap(self) -> float:
        """Mean run of received packets for simple Gilbert: 1/p."""
        return 1.0 / self.p if self.p > 0 else math.inf

    def burst_ratio(self) -> float:
        """McGowan burst ratio: mean loss run / Bernoulli mean run at the same rate, 1/(1-P)."""
        return self.mean_burst() * (1.0 - self.stationary_loss())


class FourStateModel(LossModel):
    """netem ``loss state`` (Salsano et al.).  States 1 = received in gap, 2 = received in burst,
    3 = lost in burst, 4 = isolated loss in gap.  Starts in 1; one draw x per packet; the state
    the chain *enters* decides the loss (3 or 4 = lost):

        1: x < p14 -> 4 | x < p14 + p13 -> 3 | else stay 1
        2: x < p23 -> 3 | else stay 2
        3: x < p32 -> 2 | x < p32 + p31 -> 1 | else stay 3
        4: -> 1 (the draw is still consumed, as in the kernel)
    """

    def __init__(self, p13: float, p31: float, p32: float = 0.0, p23: float = 1.0, p14: float = 0.0) -> None:
        self.p13, self.p31, self.p32, self.p23, self.p14 = map(float, (p13, p31, p32, p23, p14))
        self.reset()

    def reset(self) -> None:
        self.state = 1

    def lost(self, u: Uniform) -> bool:
        x = u()
        s = self.state
        if s == 1:
            if x < self.p14:
                self.state = 4
                return True
            if x < self.p14 + self.p13:
                self.state = 3
                return True
            return False
        if s == 2:
            if x < self.p23:
                self.state = 3
                return True
            return False
        if s == 3:
            if x < self.p32:
                self.state = 2
                return False
            if x < self.p32 + self.p31:
                self.state = 1
                return False
            return True
        self.state = 1
        return False

    def next_loss_probability(self) -> float:
        s = self.state
        if s == 1:
            return self.p13 + self.p14
        if s == 2:
            return self.p23
        if s == 3:
            return max(0.0, 1.0 - self.p31 - self.p32)
        return 0.0

    def transition_matrix(self) -> np.ndarray:
        p13, p31, p32, p23, p14 = self.p13, self.p31, self.p32, self.p23, self.p14
        return np.array(
            [
                [1 - p13 - p14, 0.0, p13, p14],
                [0.0, 1 - p23, p23, 0.0],
                [p31, p32, 1 - p31 - p32, 0.0],
                [1.0, 0.0, 0.0, 0.0],
            ]
        )

    def stationary(self) -> np.ndarray:
        """pi = (p31 p23, p13 p32, p13 p23, p14 p31 p23) / D."""
        p13, p31, p32, p23, p14 = self.p13, self.p31, self.p32, self.p23, self.p14
        w = np.array([p31 * p23, p13 * p32, p13 * p23, p14 * p31 * p23])
        d = float(w.sum())
        if d == 0.0:
            if p13 == 0.0 and p14 == 0.0:
                return np.array([1.0, 0.0, 0.0, 0.0])  # never leaves state 1
            raise ValueError("four_state chain has no unique stationary distribution")
        return w / d

    def stationary_loss(self) -> float:
        pi = self.stationary()
        return float(pi[2] + pi[3])

    def mean_burst(self) -> float:
        """Mean run of consecutive losses: P_loss / (pi1 (p13 + p14) + pi2 p23)."""
        return hmm_mean_run(self.stationary(), self.transition_matrix(), np.array([0.0, 0.0, 1.0, 1.0]))

    # Salsano's burst/gap-period statistics (a burst period is a maximal run in {2, 3}).
    def mean_burst_period(self) -> float:
        """E[B] = (p23 + p32) / (p31 p23)."""
        return (self.p23 + self.p32) / (self.p31 * self.p23)

    def burst_density(self) -> float:
        """rho_B = p23 / (p23 + p32): loss density inside burst periods."""
        return self.p23 / (self.p23 + self.p32)

    def mean_gap_period(self) -> float:
        """E[G] = (1 + p14) / p13 (a gap period is a maximal run in {1, 4})."""
        return (1.0 + self.p14) / self.p13

    def gap_density(self) -> float:
        """g = p14 / (1 + p14): isolated-loss density inside gap periods."""
        return self.p14 / (1.0 + self.p14)


def make_loss_model(cfg: LossConfig) -> LossModel:
    if isinstance(cfg, NoLoss):
        return NoLossModel()
    if isinstance(cfg, BernoulliLoss):
        return BernoulliModel(cfg.p)
    if isinstance(cfg, MarkovLoss):
        return MarkovModel(cfg.p, cfg.rho)
    if isinstance(cfg, BurstLoss):
        cfg = cfg.to_gilbert_elliott()
    if isinstance(cfg, GilbertElliottLoss):
        return GilbertElliottModel(cfg.p, cfg.r_eff, cfg.one_minus_h, cfg.one_minus_k)
    if isinstance(cfg, FourStateLoss):
        return FourStateModel(cfg.p13, cfg.p31_eff, cfg.p32, cfg.p23, cfg.p14)
    raise TypeError(f"expected a loss config, got {type(cfg).__name__}")
