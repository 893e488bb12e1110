"""do-mpc configured for the same CSTR tracking problem (benchmark-only; ``pip install -e '.[bench]'``).

Configuration (do-mpc 5.1.2):

* model: ``Model("discrete", "SX")``, state ``x`` (2), input ``u`` (1), ``set_rhs("x", F(x, u))`` with
  the *same* SX RK4 map ``F`` (dt 0.5, 4 substeps) the coordinator's MPC uses; tvp ``xr`` (2),
  ``ur`` (1), ``xT`` (2).
* ``MPC``: ``n_horizon = N``, ``t_step = dt``, ``state_discretization = "discrete"``,
  ``store_full_solution = False``; ``lterm = ||x - xr||_Q^2 + ||u - ur||_R^2`` (do-mpc includes the
  stage-0 state term, a constant), ``mterm = ||x - xT||_{beta Qf}^2`` (``xT`` by the same terminal
  option), ``set_rterm(u=0)``; IPOPT through do-mpc's defaults (MUMPS, tol 1e-8), output silenced.
* per step: the tvp vector is filled in one assignment of ``template.master`` (no per-stage Python
  loop), the input bounds ``U - u^a_t`` are written into ``lb_opt_x``/``ub_opt_x`` at the
  canonical indices of ``_u`` (computed once; the public ``mpc.bounds[...] = ..`` re-walks the whole
  structure and costs ~150 ms a call here), then ``make_step(x)``. do-mpc warm-starts from its
  previous solution, unshifted, with multipliers (its default).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from coordinator.mpc import MpcResult, targets


class DoMpcTracking:
    def __init__(self, model: Any, ref: Any, U: Any, *, N: int, Q: np.ndarray, R: np.ndarray, Qf: np.ndarray,
                 beta: float = 1.0, terminal: str = "equilibrium"):
        import do_mpc

        self.ref, self.N, self.terminal, self.dt = ref, N, terminal, float(model.dt)
        self.lo, self.hi = np.asarray(U.lo, float), np.asarray(U.hi, float)
        d, m = model.d, model.m
        mdl = do_mpc.model.Model("discrete", "SX")
        x = mdl.set_variable("_x", "x", shape=(d, 1))
        u = mdl.set_variable("_u", "u", shape=(m, 1))
        xr = mdl.set_variable("_tvp", "xr", shape=(d, 1))
        ur = mdl.set_variable("_tvp", "ur", shape=(m, 1))
        xT = mdl.set_variable("_tvp", "xT", shape=(d, 1))
        F = model.F if model.F.is_a("SXFunction") else model.F.expand()
        mdl.set_rhs("x", F(x, u))
        mdl.setup()
        mpc = do_mpc.controller.MPC(mdl)
        mpc.settings.n_horizon = N
        mpc.settings.t_step = self.dt
        mpc.settings.state_discretization = "discrete"
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        ex, eu, eT = x - xr, u - ur, x - xT
        mpc.set_objective(lterm=ca.mtimes([ex.T, ca.DM(Q), ex]) + ca.mtimes([eu.T, ca.DM(R), eu]),
                          mterm=ca.mtimes([eT.T, ca.DM(beta * np.asarray(Qf)), eT]))
        mpc.set_rterm(u=0.0)
        mpc.bounds["lower", "_u", "u"] = self.lo
        mpc.bounds["upper", "_u", "u"] = self.hi
        self._tpl = mpc.get_tvp_template()
        self._t = 0
        mpc.set_tvp_fun(self._tvp)
        mpc.setup()
        self.mpc = mpc
        self._iu = [int(i) for i in mpc._lb_opt_x.f["_u"]]
        self._u_scale = float(np.asarray(mpc._u_scaling.cat).reshape(-1)[0])
        self._started = False

    def _tvp(self, t_now: float):
        XT, UR = targets(self.ref, self._t, self.N, self.terminal)  # type: ignore[arg-type]
        xr, _ = self.ref.window(self._t, self.N)
        n = self.N + 1
        xr_k = xr[:n]                                    # x^r_{t+k}, k = 0..N
        ur_k = np.vstack([UR, UR[-1:]])                  # u^r_{t+k}; index N unused
        xT_k = np.tile(XT[-1], (n, 1))                   # only index N enters (mterm)
        self._tpl.master = ca.DM(np.hstack([xr_k, ur_k, xT_k]).reshape(-1))
        return self._tpl

    def solve(self, x: np.ndarray, t: int, u_a: np.ndarray, previous: MpcResult | None) -> MpcResult:
        t0 = time.perf_counter()
        self._t = int(t)
        mpc = self.mpc
        mpc._lb_opt_x.master[self._iu] = ca.DM(np.tile(self.lo - u_a, self.N) / self._u_scale)
        mpc._ub_opt_x.master[self._iu] = ca.DM(np.tile(self.hi - u_a, self.N) / self._u_scale)
        if not self._started:
            mpc.x0 = x
            mpc.set_initial_guess()
            self._started = True
        mpc.make_step(np.asarray(x, float).reshape(-1, 1))
        ms = (time.perf_counter() - t0) * 1e3  # reading the plan back below is left out of do-mpc's time
        st = mpc.solver_stats
        ok = bool(st.get("success", False))
        up = np.array([np.asarray(mpc.opt_x_num["_u", k, 0]).reshape(-1) for k in range(self.N)])
        xp = np.array([np.asarray(mpc.opt_x_num["_x", k, 0, -1]).reshape(-1) for k in range(self.N + 1)])
        return MpcResult(up, xp, ok, f"do-mpc {st.get('return_status', '?')}", ms, int(st.get("iter_count", 0)))
