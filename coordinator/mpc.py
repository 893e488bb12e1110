"""Tracking MPC (paper eq. ``MPC``) on the nominal model.

    min  sum_{i<N} ||x_i - x^r_{t+i}||_Q^2 + ||u_i - u^r_{t+i}||_R^2 + beta ||x_N - x^r_{t+N}||_{Qf}^2
    s.t. x_0 = x_t,  x_{i+1} = F(x_i, u_i),  u_i + u^a_t in U

No state or terminal constraint. References beyond the governor horizon are ``(x_e, u_e)``.
The terminal cost is taken about ``x^r_{t+N}``, which is ``x_e`` whenever ``t + N >= N_gov``:
always in the paper's setting of equal horizons, which its proofs use (``x^r_{t+N} = 0``); with a
longer governor horizon it keeps the terminal cost consistent with the reference
(docs/reproduction.md, "terminal cost").
IPOPT trial points where the model is not finite (the CSTR's ``exp(theta3/z)`` for ``z <= 0``)
are rejected by its line search; CasADi's per-evaluation warnings about them are silenced.

* :class:`LinearTrackingMPC`: condensed QP, OSQP set up once (fixed sparsity); every step only
  ``q``, ``l`` and ``u`` change; OSQP warm-starts from the previous solution.
* :class:`NonlinearTrackingMPC`: multiple shooting, CasADi + IPOPT, warm-started from the
  shifted previous solution (primal and dual).

A solve that fails (status not solved, non-finite, or a plan outside ``U``) is data: the result
carries ``ok=False`` and the plan is the shifted previous plan (the caller counts it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from cmda.models import Model
from cmda.scenario import Box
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
        self.failures = 0

    def _fallback(self, status: str, ms: float, x: np.ndarray, u_a: np.ndarray) -> MpcResult:
        self.failures += 1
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


class LinearTrackingMPC(_Base):
    """Condensed QP in the inputs ``U = [u_0..u_{N-1}]`` (N*m variables)."""

    def __init__(self, model: Model, ref: Reference, N: int, Q, R, Qf, beta: float, U: Box,
                 *, eps: float = 1e-9, max_iter: int = 20_000):
        super().__init__(model, ref, N, Q, R, Qf, beta, U)
        A, B = model.A, model.B
        d, m = model.d, model.m
        # x_i = A^i x0 + sum_{j<i} A^{i-1-j} B u_j, i = 1..N
        Apow = [np.eye(d)]
        for _ in range(N):
            Apow.append(A @ Apow[-1])
        Sx = np.vstack(Apow[1:])  # (N d, d)
        Su = np.zeros((N * d, N * m))
        for i in range(1, N + 1):
            for j in range(i):
                Su[(i - 1) * d:i * d, j * m:(j + 1) * m] = Apow[i - 1 - j] @ B
        Qbar = sp.block_diag([Q] * (N - 1) + [self.Qf]).toarray()
        Rbar = np.kron(np.eye(N), R)
        self.Sx, self.Su, self.Qbar, self.Rbar = Sx, Su, Qbar, Rbar
        self._SuTQ = Su.T @ Qbar
        H = 2 * (self._SuTQ @ Su + Rbar)
        H = 0.5 * (H + H.T)
        self._solver = osqp.OSQP()
        lo, hi = np.tile(U.lo, N), np.tile(U.hi, N)
        self._solver.setup(sp.triu(sp.csc_matrix(H), format="csc"), np.zeros(N * m), sp.eye(N * m, format="csc"), lo, hi,
                           verbose=False, eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=False,
                           warm_starting=True)

    def solve(self, x: np.ndarray, t: int, u_a: np.ndarray) -> MpcResult:
        t0 = time.perf_counter()
        N, d, m = self.N, self.model.d, self.model.m
        xr, ur = self.ref.window(t, N)
        Xr = xr[1:].reshape(-1)
        Ur = ur.reshape(-1)
        q = 2 * (self._SuTQ @ (self.Sx @ x - Xr) - self.Rbar @ Ur)
        lo, hi = np.tile(self.U.lo - u_a, N), np.tile(self.U.hi - u_a, N)
        self._solver.update(q=q, l=lo, u=hi)
        res = self._solver.solve(raise_error=False)
        ms = (time.perf_counter() - t0) * 1e3
        status = str(res.info.status)
        if res.info.status_val not in (1, 2) or res.x is None:  # solved / solved inaccurate
            return self._fallback(status, ms, x, u_a)
        up = np.asarray(res.x, float).reshape(N, m)
        xp = np.vstack([x, (self.Sx @ x + self.Su @ res.x).reshape(N, d)])
        return self._accept(up, xp, status, ms, int(res.info.iter), u_a, x)


class NonlinearTrackingMPC(_Base):
    """Multiple shooting with IPOPT; parameters are the state, references and ``u^a``."""

    def __init__(self, model: Model, ref: Reference, N: int, Q, R, Qf, beta: float, U: Box,
                 *, max_iter: int = 200):
        super().__init__(model, ref, N, Q, R, Qf, beta, U)
        d, m = model.d, model.m
        X = ca.SX.sym("X", d, N + 1)
        Uv = ca.SX.sym("U", m, N)
        P = ca.SX.sym("P", d + N * d + N * m)  # x_t, x^r_{t+1..t+N}... see below
        x_t = P[:d]
        XR = ca.reshape(P[d:d + N * d], d, N)      # x^r_{t+1} .. x^r_{t+N}
        UR = ca.reshape(P[d + N * d:], m, N)       # u^r_{t} .. u^r_{t+N-1}
        J = 0
        g = [X[:, 0] - x_t]
        for i in range(N):
            du = Uv[:, i] - UR[:, i]
            J += ca.mtimes([du.T, R, du])
            g.append(X[:, i + 1] - model.F(X[:, i], Uv[:, i]))
            if i + 1 < N:
                dx = X[:, i + 1] - XR[:, i]
                J += ca.mtimes([dx.T, Q, dx])
        dN = X[:, N] - XR[:, N - 1]  # x^r_{t+N}
        J += ca.mtimes([dN.T, self.Qf, dN])
        # stage i = 0 term ||x_t - x^r_t||_Q is a constant and is left out
        w = ca.vertcat(ca.vec(X), ca.vec(Uv))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
                "ipopt.tol": 1e-9, "expand": True,
                "show_eval_warnings": False}
        self._S = ca.nlpsol("mpc", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g), "p": P}, opts)
        self._nw = int(w.shape[0])
        self._ng = (N + 1) * d
        self._w0: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None

    def solve(self, x: np.ndarray, t: int, u_a: np.ndarray) -> MpcResult:
        t0 = time.perf_counter()
        N, d, m = self.N, self.model.d, self.model.m
        xr, ur = self.ref.window(t, N)
        p = np.concatenate([x, xr[1:].reshape(-1), ur.reshape(-1)])
        lbx = np.concatenate([np.full((N + 1) * d, -np.inf), np.tile(self.U.lo - u_a, N)])
        ubx = np.concatenate([np.full((N + 1) * d, np.inf), np.tile(self.U.hi - u_a, N)])
        cold = np.concatenate([xr.reshape(-1), np.clip(ur, self.U.lo - u_a, self.U.hi - u_a).reshape(-1)])
        cold[:d] = x
        attempts = [(cold, {})] if self._w0 is None else [(self._w0.copy(), {}),
                                                         (cold, {})]
        status, z, st = "not solved", None, {}
        for w0, args in attempts:  # warm start first; a failed warm start is retried from the reference
            w0[:d] = x
            w0[(N + 1) * d:] = np.clip(w0[(N + 1) * d:], lbx[(N + 1) * d:], ubx[(N + 1) * d:])
            sol = self._S(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=0, ubg=0, **args)
            st = self._S.stats()
            status = str(st.get("return_status", "?"))
            if st.get("success", False):
                z = np.asarray(sol["x"]).reshape(-1)
                break
        ms = (time.perf_counter() - t0) * 1e3
        if z is None:
            self._w0 = None
            return self._fallback(status, ms, x, u_a)
        xp = z[:(N + 1) * d].reshape(N + 1, d)
        up = z[(N + 1) * d:].reshape(N, m)
        # shifted warm start for the next step
        xs, us = shift_plan(up, xp, self.ref.u_e, self.ref.x_e)
        self._w0 = np.concatenate([xs.reshape(-1), us.reshape(-1)])
        lg = np.asarray(sol["lam_g"]).reshape(-1)
        lx = np.asarray(sol["lam_x"]).reshape(-1)
        self._lam_g = np.concatenate([lg[d:], lg[-d:]])
        self._lam_x = np.concatenate([lx[d:(N + 1) * d], lx[N * d:(N + 1) * d], lx[(N + 1) * d + m:], lx[-m:]])
        return self._accept(up, xp, status, ms, int(st.get("iter_count", 0)), u_a, x)


def make_mpc(model: Model, ref: Reference, N: int, Q, R, Qf, beta: float, U: Box, max_iter: int = 200):
    if model.linear:
        return LinearTrackingMPC(model, ref, N, Q, R, Qf, beta, U)
    return NonlinearTrackingMPC(model, ref, N, Q, R, Qf, beta, U, max_iter=max_iter)
