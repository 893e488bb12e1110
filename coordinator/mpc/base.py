"""What both tracking MPCs share: the result type, the shifted candidate and the fallback.

A solve that fails (status not solved, non-finite, or a plan outside ``U``) is data: the
result carries ``ok=False`` and the plan is the shifted previous plan (the caller counts it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmda.models import Box, Model
from coordinator.governor import Reference

BOUND_TOL = 1e-6


@dataclass(frozen=True)
class MpcResult:
    u_plan: np.ndarray  # (N, m): u^m_{t|t} .. u^m_{t+N-1|t}
    x_plan: np.ndarray  # (N+1, d): nominal predicted states
    ok: bool
    status: str
    solve_ms: float
    iterations: int


def shift_plan(u_plan: np.ndarray, x_plan: np.ndarray, u_e: np.ndarray, x_e: np.ndarray):
    """Drop the first element and append the equilibrium (the standard shifted candidate)."""
    return np.vstack([u_plan[1:], u_e[None, :]]), np.vstack([x_plan[1:], x_e[None, :]])


class _Base:
    def __init__(self, model: Model, ref: Reference, N: int, Q: np.ndarray, R: np.ndarray, Qf: np.ndarray,
                 beta: float, U: Box):
        self.model, self.ref, self.N = model, ref, N
        self.Q, self.R, self.Qf, self.beta, self.U = Q, R, beta * Qf, beta, U
        self.prev: MpcResult | None = None

    def _fallback(self, status: str, ms: float, x: np.ndarray, u_a: np.ndarray) -> MpcResult:
        if self.prev is not None:
            up, xp = shift_plan(self.prev.u_plan, self.prev.x_plan, self.ref.u_e, self.ref.x_e)
        else:
            up = np.tile(self.ref.u_e, (self.N, 1))
            xp = np.tile(x, (self.N + 1, 1))
        up = np.clip(up, self.U.lo - u_a, self.U.hi - u_a)
        res = MpcResult(up, xp, False, status, ms, 0)
        self.prev = res
        return res

    def _accept(self, up: np.ndarray, xp: np.ndarray, status: str, ms: float, iters: int, u_a: np.ndarray,
                x: np.ndarray) -> MpcResult:
        lo, hi = self.U.lo - u_a, self.U.hi - u_a
        if not np.all(np.isfinite(up)) or np.any(up < lo - BOUND_TOL) or np.any(up > hi + BOUND_TOL):
            return self._fallback(f"{status} (plan outside U)", ms, x, u_a)
        up = np.clip(up, lo, hi)  # remove solver-tolerance excursions
        res = MpcResult(up, xp, True, status, ms, iters)
        self.prev = res
        return res
