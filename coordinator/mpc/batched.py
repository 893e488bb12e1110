"""M linear tracking MPCs of one design solved together, vectorized in numpy.

All agents share the condensed Hessian ``H`` (:class:`coordinator.mpc.linear.CondensedQP`); agent ``k`` solves

    min_u 1/2 u' H u + q_k' u    s.t.  lo_k <= u <= hi_k        (box: U - u^a_k on every stage)

:func:`solve_box_qp_batch` is a primal-dual active-set method (Hintermueller, Ito & Kunisch 2002,
the semismooth Newton method for box constraints), run on all agents at once:

1. ``u = -H^-1 q`` for everyone (one matrix product with the precomputed inverse). Agents whose
   unconstrained optimum is inside their box are finished (exactly).
2. The others start from a guess of the active set (the shifted working set of the previous
   step, or the bounds the unconstrained optimum violates) and iterate: with the active set fixed,
   solve the equality-constrained QP (one batched ``numpy.linalg.solve`` of masked ``n x n``
   systems), compute the multipliers ``nu = -(H u + q)``, then update the set: a free variable
   beyond a bound becomes active, an active one whose multiplier has the wrong sign is freed.
3. Stopping rule: an agent stops when its active set is unchanged. Then ``u`` is the exact solution
   of its QP up to the linear solve's rounding: stationarity holds by construction, free
   variables are within ``tol`` of the box, active multipliers have the right sign within
   ``tol * max|H|`` (KKT with those tolerances; the result is clipped into the box). Agents that
   have not stopped after ``max_iter`` iterations (PDAS can cycle on non-M-matrices) are solved by
   DAQP one by one (counted in ``n_fallback_qp``), so the answer is exact for every agent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.mpc.base import BOUND_TOL, MpcResult, Terminal, check_terminal
from coordinator.mpc.linear import CondensedQP, stacked_references


@dataclass(frozen=True)
class BoxQPSolution:
    u: np.ndarray          # (M, n)
    upper: np.ndarray      # (M, n) bool: at the upper bound in the final active set
    lower: np.ndarray      # (M, n) bool
    iterations: np.ndarray  # (M,) active-set iterations (0: unconstrained optimum feasible)
    n_fallback_qp: int     # agents solved by DAQP after max_iter


def spd_solve_batch(S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``S_k x_k = b_k`` for k SPD ``p x p`` systems at once (Cholesky vectorized over k).

    numpy's batched ``linalg.solve`` calls LAPACK once per matrix (~35 us for 20 x 20 on this
    machine); this loops over the ``p`` pivots instead, so its cost hardly depends on k.
    """
    k, p, _ = S.shape
    if k <= 4:
        return np.linalg.solve(S, b[..., None])[..., 0]
    L = np.zeros_like(S)
    for j in range(p):
        Lj = L[:, j, :j]
        dj = np.sqrt(S[:, j, j] - (Lj * Lj).sum(1))
        L[:, j, j] = dj
        if j + 1 < p:
            L[:, j + 1:, j] = (S[:, j + 1:, j] - np.matmul(L[:, j + 1:, :j], Lj[:, :, None])[..., 0]) / dj[:, None]
    y = np.empty((k, p))
    for j in range(p):
        y[:, j] = (b[:, j] - (L[:, j, :j] * y[:, :j]).sum(1)) / L[:, j, j]
    x = np.empty((k, p))
    for j in range(p - 1, -1, -1):
        x[:, j] = (y[:, j] - (L[:, j + 1:, j] * x[:, j + 1:]).sum(1)) / L[:, j, j]
    return x


def _eq_solve(H: np.ndarray, Hinv: np.ndarray, q: np.ndarray, u0: np.ndarray, act: np.ndarray,
              b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equality-constrained QPs ``min 1/2 u'Hu + q'u, u_j = b_j (j active)`` for k agents.

    Returns ``u`` and ``nu = -(H u + q)`` (non-zero on the active set only). Agents with at most
    ``n/2`` active bounds use the Schur complement on the active set (``Hinv_AA nu_A = u0_A - b_A``,
    ``u = u0 - Hinv[:, A] nu_A``, ``u0 = -Hinv q``), the others the reduced system on the free set
    (``H_FF u_F = -q_F - H_FA b_A``); either way the systems are at most ``n/2`` wide and padded
    to the widest one of the group with identity rows.
    """
    k, n = q.shape
    u = np.empty((k, n))
    nu = np.zeros((k, n))
    r = act.sum(1)
    small = r <= n // 2
    ar = np.arange(n)
    if small.any():
        g = np.flatnonzero(small)
        p = max(int(r[g].max()), 1)
        idx = np.argsort(~act[g], axis=1, kind="stable")[:, :p]          # active first
        valid = ar[None, :p] < r[g][:, None]
        S = Hinv[idx[:, :, None], idx[:, None, :]]
        S = np.where(valid[:, :, None] & valid[:, None, :], S, np.eye(p))
        rhs = np.where(valid, np.take_along_axis(u0[g] - b[g], idx, 1), 0.0)
        nuA = spd_solve_batch(S, rhs) * valid
        u[g] = u0[g] - np.matmul(nuA[:, None, :], Hinv[idx])[:, 0, :]
        nug = np.zeros((g.size, n))
        np.put_along_axis(nug, idx, nuA, 1)
        nu[g] = nug
    if not small.all():
        g = np.flatnonzero(~small)
        nf = n - r[g]
        p = max(int(nf.max()), 1)
        idx = np.argsort(act[g], axis=1, kind="stable")[:, :p]           # free first
        valid = ar[None, :p] < nf[:, None]
        ba = np.where(act[g], b[g], 0.0)
        S = H[idx[:, :, None], idx[:, None, :]]
        S = np.where(valid[:, :, None] & valid[:, None, :], S, np.eye(p))
        rhs = np.where(valid, np.take_along_axis(-q[g] - ba @ H, idx, 1), 0.0)
        uF = spd_solve_batch(S, rhs)
        ug = ba.copy()
        np.put_along_axis(ug, idx, np.where(valid, uF, np.take_along_axis(ba, idx, 1)), 1)
        u[g] = ug
        nu[g] = np.where(act[g], -(ug @ H + q[g]), 0.0)
    return u, nu


def solve_box_qp_batch(H: np.ndarray, Hinv: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       upper0: np.ndarray | None = None, lower0: np.ndarray | None = None, *, tol: float = 1e-9,
                       max_iter: int = 30) -> BoxQPSolution:
    """Solve M box-constrained QPs with a common Hessian (see the module docstring). Pure."""
    M, n = q.shape
    u0 = -q @ Hinv
    upper = np.zeros((M, n), dtype=bool)
    lower = np.zeros((M, n), dtype=bool)
    iters = np.zeros(M, dtype=np.int64)
    viol_hi = u0 > hi + tol
    viol_lo = u0 < lo - tol
    work = np.flatnonzero(viol_hi.any(1) | viol_lo.any(1))
    u = u0.copy()
    if work.size == 0:
        return BoxQPSolution(np.minimum(np.maximum(u, lo), hi), upper, lower, iters, 0)
    tol_nu = tol * float(np.max(np.abs(H)))
    if upper0 is not None and lower0 is not None:
        up, lw = upper0[work].copy(), lower0[work].copy()
        none = ~(up.any(1) | lw.any(1))  # a warm start without any active bound: use the violations
        up[none], lw[none] = viol_hi[work][none], viol_lo[work][none]
    else:
        up, lw = viol_hi[work], viol_lo[work]
    qw, u0w, low, hiw = q[work], u0[work], lo[work], hi[work]
    for it in range(1, max_iter + 1):
        act = up | lw
        b = np.where(up, hiw, np.where(lw, low, 0.0))
        uw, nu = _eq_solve(H, Hinv, qw, u0w, act, b)
        new_up = np.where(up, nu > -tol_nu, uw > hiw + tol)
        new_lw = np.where(lw, nu < tol_nu, uw < low - tol)
        done = ~((new_up != up).any(1) | (new_lw != lw).any(1))
        if done.any():
            idx = work[done]
            u[idx] = uw[done]
            upper[idx], lower[idx] = up[done], lw[done]
            iters[idx] = it
        keep = ~done
        work, up, lw = work[keep], new_up[keep], new_lw[keep]
        qw, u0w, low, hiw = qw[keep], u0w[keep], low[keep], hiw[keep]
        if work.size == 0:
            break
    n_fb = 0
    if work.size:
        import daqp

        n_fb = int(work.size)
        A0 = np.zeros((0, n))
        for k in work:
            x, _, flag, info = daqp.solve(H, q[k], A0, hi[k], lo[k])
            u[k] = x if flag >= 1 else np.nan
            lam = np.asarray(info["lam"])
            upper[k], lower[k] = lam > 0, lam < 0
            iters[k] = max_iter + int(info["iterations"])
    return BoxQPSolution(np.minimum(np.maximum(u, lo), hi), upper, lower, iters, n_fb)


@dataclass(frozen=True)
class BatchResult:
    u_plan: np.ndarray      # (M, N, m)
    x_plan: np.ndarray      # (M, N+1, d)
    ok: np.ndarray          # (M,) bool
    status: str
    solve_ms: float         # the whole batch, Python around the solve included
    iterations: np.ndarray  # (M,)
    n_fallback_qp: int

    def result(self, k: int) -> MpcResult:
        """Agent ``k``'s plan as an :class:`MpcResult` (``solve_ms`` is the batch's share per agent)."""
        M = self.u_plan.shape[0]
        return MpcResult(self.u_plan[k], self.x_plan[k], bool(self.ok[k]), self.status, self.solve_ms / M,
                         int(self.iterations[k]))


class BatchedLinearMPC:
    """M agents of one design: ``solve(X, t, UA, previous) -> BatchResult``.

    ``refs``: one reference per agent (``window``, ``x_e``, ``u_e``; stacked once, see
    :func:`coordinator.mpc.linear.stacked_references`). ``lo``/``hi``: the input box of each agent, (M, m) or (m,).
    """

    def __init__(self, design: CondensedQP, refs: list[Any], lo: np.ndarray, hi: np.ndarray, *,
                 terminal: Terminal = "equilibrium", ref_length: int | None = None, tol: float = 1e-9,
                 max_iter: int = 30, want_x_plan: bool = True):
        check_terminal(terminal)
        self.D, self.terminal, self.tol, self.max_iter, self.want_x_plan = design, terminal, tol, max_iter, want_x_plan
        self.M = len(refs)
        XR, UR, XE, self.L = stacked_references(refs, design.N, ref_length)
        self.UR = UR
        self.QREF = design.reference_terms(XR, UR, XE, terminal)  # (M, L+1, n), built once
        self.lo = np.broadcast_to(np.asarray(lo, float), (self.M, design.m)).copy()
        self.hi = np.broadcast_to(np.asarray(hi, float), (self.M, design.m)).copy()
        self._last: BatchResult | None = None
        self._upper: np.ndarray | None = None
        self._lower: np.ndarray | None = None

    def solve(self, X: np.ndarray, t: int, UA: np.ndarray, previous: BatchResult | None = None) -> BatchResult:
        t0 = time.perf_counter()
        D = self.D
        M, N, m, n = self.M, D.N, D.m, D.n
        i = min(int(t), self.L)
        q = X @ D.Fx.T + self.QREF[:, i]
        lo = np.empty((M, N, m))
        hi = np.empty((M, N, m))
        lo[:] = (self.lo - UA)[:, None, :]
        hi[:] = (self.hi - UA)[:, None, :]
        lo, hi = lo.reshape(M, n), hi.reshape(M, n)  # stage-major like u
        up0 = lw0 = None
        if previous is not None and previous is self._last and self._upper is not None:
            up0 = np.concatenate([self._upper[:, m:], self._upper[:, -m:]], axis=1)
            lw0 = np.concatenate([self._lower[:, m:], self._lower[:, -m:]], axis=1)
        sol = solve_box_qp_batch(D.H, D.Hinv, q, lo, hi, up0, lw0, tol=self.tol, max_iter=self.max_iter)
        u = sol.u
        ok = np.maximum(lo - u, u - hi).max(axis=1) <= BOUND_TOL  # False for NaN too
        if not ok.all():  # defined fallback: the shifted previous plan clipped to U - u^a (or u^r clipped)
            bad = ~ok
            if previous is not None:
                fb = np.concatenate([previous.u_plan[:, 1:], previous.u_plan[:, -1:]], axis=1).reshape(M, n)
            else:
                fb = self.UR[:, i:i + N].reshape(M, n)
            u = np.where(bad[:, None], np.clip(fb, lo, hi), u)
        if self.want_x_plan:
            xp = np.empty((M, N + 1, D.d))
            xp[:, 0] = X
            xp[:, 1:] = (X @ D.Sx.T + u @ D.Su.T).reshape(M, N, D.d)
        else:
            xp = np.empty((M, 0, D.d))
        ms = (time.perf_counter() - t0) * 1e3
        status = "pdas" if sol.n_fallback_qp == 0 else f"pdas ({sol.n_fallback_qp} by daqp)"
        if not ok.all():
            status += f", {int((~ok).sum())} fallback"
        res = BatchResult(u.reshape(M, N, m), xp, ok, status, ms, sol.iterations, sol.n_fallback_qp)
        self._last, self._upper, self._lower = res, sol.upper, sol.lower
        return res
