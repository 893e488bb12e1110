"""Linear tracking MPC: condensed QP, OSQP set up once (fixed sparsity).

Every step only ``q``, ``l`` and ``u`` change; OSQP warm-starts from the previous solution.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from cmda.models import Box, Model
from coordinator.governor import Reference
from coordinator.mpc.base import MpcResult, _Base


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
        self._solver.setup(sp.triu(sp.csc_matrix(H), format="csc"), np.zeros(N * m), sp.eye(N * m, format="csc"),
                           lo, hi,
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
