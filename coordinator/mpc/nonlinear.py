"""Nonlinear tracking MPC: multiple shooting, CasADi + IPOPT, warm-started from the shifted plan.

IPOPT trial points where the model is not finite (the CSTR's ``exp(theta3/z)`` for ``z <= 0``)
are rejected by its line search; CasADi's per-evaluation warnings about them are silenced.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from cmda.models import Box, Model
from coordinator.governor import Reference
from coordinator.mpc.base import MpcResult, _Base, shift_plan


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
