"""Tracking NMPC (paper eq. ``MPC``), multiple shooting, with RTI, converged Gauss-Newton SQP or IPOPT.

    min  sum_{i=1}^{N-1} ||x_i - x^r_{t+i}||_Q^2 + sum_{i=0}^{N-1} ||u_i - u^r_{t+i}||_R^2 + beta ||x_N - x_T||_{Qf}^2
    s.t. x_0 = x_t,  x_{i+1} = F(x_i, u_i),  u_i + u^a_t in U            (bounds; no state or terminal constraint)

``x_T = x_e`` (``terminal="equilibrium"``, the paper's, default) or ``x^r_{t+N}`` (``"reference"``).
The stage-0 state term is a constant and is left out.

Solvers (``solver=``):

* ``"rti"``: real-time iteration: one Gauss-Newton SQP step per sample on the shifted previous
  plan (drop the first input, repeat the last one; clipped to the new ``U - u^a``). The nodes are
  the rollout of that input plan from ``x_t`` (consistent, no defects), the QP is condensed onto
  the input increments (dense ``Nm x Nm`` Hessian, simple bounds only) from one generated-C
  function (stage Jacobians and sensitivity recursion) and solved exactly by DAQP (dual active
  set, warm-started with the shifted working set; ``qp="qrqp"``: CasADi's qrqp). The step is
  globalised by a backtracking (Armijo) line search on the true cost. Without a usable previous
  plan (first step, or after a failure) it iterates to convergence like ``"sqp"``.
* ``"sqp"``: the same step iterated until ``max|dU| <= sqp_tol``. A fixed point of GN-SQP with
  exact gradients is a KKT point of the NLP, so converged = exact (a local solution).
* ``"ipopt"``: IPOPT on the multiple-shooting NLP, its derivative functions generated as C and
  cached, warm-started with the shifted primal *and* dual (``lam_x``, ``lam_g``,
  ``warm_start_init_point``); ``ipopt_tol`` sets its tolerance.

Pitfall (measured, docs/performance.md): the full-step multiple-shooting RTI with initial-value embedding
diverges on the CSTR with the equilibrium terminal cost (nodes leave the region where the RK4 map
is finite); hence the consistent rollout and the line search.

Every plan is checked: non-finite, or further than ``bound_tol`` outside ``U - u^a``, is a failure
whatever the solver reported (qrqp has been seen to return such plans with success). A failure
returns :func:`coordinator.mpc.base.fallback` (the shifted previous plan clipped to ``U - u^a``, ``ok=False``).

State: the previous plan is passed in (``previous``); the duals, the QP working set and the
compiled code stay in the object. Duals are reused only when ``previous`` is the result this
object returned last (otherwise the warm start is primal only).
"""

from __future__ import annotations

import time
from typing import Any, Literal

import casadi as ca
import numpy as np

from coordinator.mpc.base import (
    BOUND_TOL,
    BoxLike,
    MpcResult,
    ReferenceLike,
    Terminal,
    check_terminal,
    fallback,
    outside,
    shift,
    targets,
)
from coordinator.mpc.codegen import CodegenError, compile_functions, compile_nlp_dependencies

Solver = Literal["rti", "sqp", "ipopt"]
QpSolver = Literal["daqp", "qrqp"]


def _sx_model(F: ca.Function) -> ca.Function:
    """``F`` as an SX function (``expand``ed if it is MX) so that everything below is one flat SX graph."""
    return F if F.is_a("SXFunction") else F.expand()


def build_functions(F: ca.Function, d: int, m: int, N: int, prefix: str = "cmda_nmpc") -> dict[str, ca.Function]:
    """Functions of the Gauss-Newton linearisation (compiled to C) and of the rollout.

    ``lin(x_t, X, U) -> (G, S, cmax)`` at the linearisation point ``(X, U)`` (``d x N+1``,
    ``m x N``): the node increments of the linearised dynamics are
    ``dX_{i} = S[:, i-1] + G_i dU`` (``i = 1..N``) with ``dX_0 = x_t - X_0`` and ``dU`` stage-major
    (``N m``); ``G = [G_1 .. G_N]`` (``d x N*Nm``), ``S`` is ``d x N``; ``cmax`` is the largest
    shooting defect ``|F(X_i, U_i) - X_{i+1}|``. The stage Jacobians are one SX function mapped over
    the horizon and the recursion ``G_{i+1} = A_i G_i + [0 .. B_i .. 0]``, ``S_{i+1} = A_i S_i + c_i``
    is a ``mapaccum``, so the generated C is loops around two small straight-line kernels (it
    compiles in about a second; one flat SX graph of the same thing is ~70k instructions and takes
    minutes in gcc).
    """
    Fs = _sx_model(F)
    xs, us = ca.SX.sym("x", d), ca.SX.sym("u", m)
    fx = Fs(xs, us)
    Fj = ca.Function(f"{prefix}_stage", [xs, us], [fx, ca.jacobian(fx, xs), ca.jacobian(fx, us)])
    n = N * m
    # recursion kernel: state (s (d), G (d x n)); inputs A_i, B_i, c_i, one-hot e_i (1 x N)
    s_k, G_k = ca.SX.sym("s", d), ca.SX.sym("G", d, n)
    A_k, B_k, c_k, e_k = ca.SX.sym("A", d, d), ca.SX.sym("B", d, m), ca.SX.sym("c", d), ca.SX.sym("e", 1, N)
    step = ca.Function(f"{prefix}_cond", [ca.vertcat(s_k, ca.vec(G_k)), A_k, B_k, c_k, e_k],
                       [ca.vertcat(ca.mtimes(A_k, s_k) + c_k, ca.vec(ca.mtimes(A_k, G_k) + ca.kron(e_k, B_k)))])
    acc = step.mapaccum(f"{prefix}_acc", N)
    xt = ca.MX.sym("xt", d)
    X = ca.MX.sym("X", d, N + 1)
    U = ca.MX.sym("U", m, N)
    f_all, A_all, B_all = Fj.map(N)(X[:, :N], U)
    c_all = f_all - X[:, 1:]
    s0 = ca.vertcat(xt - X[:, 0], ca.MX.zeros(d * n, 1))
    # (d + d n) x N: column i = (S_{i+1}, vec G_{i+1})
    out = acc(s0, A_all, B_all, c_all, ca.reshape(ca.DM.eye(N), 1, N * N))
    S = out[:d, :]
    G = ca.reshape(out[d:, :], d, n * N)
    cmax = ca.mmax(ca.fabs(ca.vec(c_all)))
    lin = ca.Function(f"{prefix}_lin", [xt, X, U], [ca.densify(G), ca.densify(S), ca.densify(cmax)])
    xx = [xt]
    for i in range(N):
        xx.append(Fs(xx[-1], U[:, i]))
    rollout = ca.Function(f"{prefix}_rollout", [xt, U], [ca.densify(ca.horzcat(*xx))])
    return {"lin": lin, "rollout": rollout}


def build_nlp(F: ca.Function, d: int, m: int, N: int, Q: np.ndarray, R: np.ndarray,
              Qf_beta: np.ndarray) -> dict[str, ca.MX]:
    """The multiple-shooting NLP: ``w = [vec(X); vec(U)]``, ``p = [x_t; vec(XT); vec(UR)]``.

    MX with the (expanded, SX) model mapped over the horizon: its derivative functions are loops
    around small stage kernels, so their generated C is small (~250 kB, seconds to compile).
    """
    Fs = _sx_model(F)
    X = ca.MX.sym("X", d, N + 1)
    U = ca.MX.sym("U", m, N)
    xt = ca.MX.sym("xt", d)
    XT = ca.MX.sym("XT", d, N)
    UR = ca.MX.sym("UR", m, N)
    cons = ca.vertcat(X[:, 0] - xt, ca.vec(X[:, 1:] - Fs.map(N)(X[:, :N], U)))
    E = X[:, 1:N] - XT[:, :N - 1]
    eN = X[:, N] - XT[:, N - 1]
    dU = U - UR
    J = (ca.sum2(ca.sum1(E * ca.mtimes(ca.DM(Q), E))) + ca.mtimes([eN.T, ca.DM(Qf_beta), eN])
         + ca.sum2(ca.sum1(dU * ca.mtimes(ca.DM(R), dU))))
    return {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": cons,
            "p": ca.vertcat(xt, ca.vec(XT), ca.vec(UR))}


class NonlinearMPC:
    """Tracking NMPC for one agent; ``solve(x, t, u_a, previous) -> MpcResult``."""

    def __init__(self, model: Any, ref: ReferenceLike, U: BoxLike, *, N: int, Q: np.ndarray, R: np.ndarray,
                 Qf: np.ndarray, beta: float = 1.0, terminal: Terminal = "equilibrium", solver: Solver = "rti",
                 qp: QpSolver = "daqp", sqp_tol: float = 1e-6, sqp_max_iter: int = 100, ipopt_tol: float = 1e-8,
                 ipopt_max_iter: int = 200, ipopt_dual_warm_start: bool = True, ls_max: int = 30,
                 bound_tol: float = BOUND_TOL, compile: bool = True, cache: str | None = None):
        if solver not in ("rti", "sqp", "ipopt"):
            raise ValueError(f"solver: expected 'rti', 'sqp' or 'ipopt', got {solver!r}")
        if qp not in ("daqp", "qrqp"):
            raise ValueError(f"qp: expected 'daqp' or 'qrqp', got {qp!r}")
        check_terminal(terminal)
        self.model, self.ref, self.U, self.N = model, ref, U, int(N)
        self.d, self.m = int(model.d), int(model.m)
        self.solver, self.qp_solver, self.terminal = solver, qp, terminal
        self.sqp_tol, self.sqp_max_iter, self.bound_tol = float(sqp_tol), int(sqp_max_iter), float(bound_tol)
        self.ls_max = int(ls_max)
        self.ipopt_dual_warm_start = bool(ipopt_dual_warm_start)
        d, m = self.d, self.m
        self.Q = np.asarray(Q, float).reshape(d, d)
        self.R = np.asarray(R, float).reshape(m, m)
        self.Qf_beta = float(beta) * np.asarray(Qf, float).reshape(d, d)
        self.lo, self.hi = np.asarray(U.lo, float), np.asarray(U.hi, float)
        self.cache_path: str | None = None
        self.rebuilt = False
        self.codegen_error: str | None = None  # why compile=True fell back to CasADi's VM (no compiler, ...)
        if compile:
            try:
                self._build(compile=True, cache=cache, ipopt_tol=ipopt_tol, ipopt_max_iter=ipopt_max_iter)
            except CodegenError as exc:
                self.codegen_error = str(exc)
                compile = False
        if not compile:
            self._build(compile=False, cache=cache, ipopt_tol=ipopt_tol, ipopt_max_iter=ipopt_max_iter)
        self._last: MpcResult | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._sense: np.ndarray | None = None  # DAQP working set of the last solve (shifted on use)
        self.last_stats: dict[str, Any] = {}
        self.used_dual_warm_start = False

    def _build(self, *, compile: bool, cache: str | None, ipopt_tol: float, ipopt_max_iter: int) -> None:
        d, m, solver, qp = self.d, self.m, self.solver, self.qp_solver
        model = self.model
        if solver == "ipopt":
            nlp = build_nlp(model.F, d, m, self.N, self.Q, self.R, self.Qf_beta)
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": ipopt_tol,
                    "ipopt.max_iter": ipopt_max_iter, "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9,
                    "ipopt.warm_start_slack_bound_push": 1e-9, "ipopt.mu_init": 1e-3,
                    "show_eval_warnings": False}
            cold = {k: v for k, v in opts.items() if "warm_start" not in k and "mu_init" not in k}
            if compile:
                path, self.rebuilt = compile_nlp_dependencies("cmda_nmpc_nlp", ca.nlpsol("g", "ipopt", nlp, opts),
                                                              cache=cache)
                self.cache_path = src = str(path)
                self._nlp = ca.nlpsol("cmda_nmpc", "ipopt", src, opts)
                self._nlp_cold = ca.nlpsol("cmda_nmpc_cold", "ipopt", src, cold)
            else:
                self._nlp = ca.nlpsol("cmda_nmpc", "ipopt", nlp, opts)
                self._nlp_cold = ca.nlpsol("cmda_nmpc_cold", "ipopt", nlp, cold)
        else:
            fns = build_functions(model.F, d, m, self.N)
            if compile:
                lib = compile_functions("cmda_nmpc", list(fns.values()), cache=cache)
                self._lin_fn, self._roll_fn = lib["cmda_nmpc_lin"], lib["cmda_nmpc_rollout"]
                self.cache_path, self.rebuilt = str(lib.path), lib.rebuilt
            else:
                self._lin_fn = _casadi_call(fns["lin"])
                self._roll_fn = _casadi_call(fns["rollout"])
            N_ = self.N
            self._Wbar = np.kron(np.diag(np.r_[np.ones(N_ - 1), 0.0]), self.Q) + np.kron(
                np.diag(np.r_[np.zeros(N_ - 1), 1.0]), self.Qf_beta)
            self._Rbar = np.kron(np.eye(N_), self.R)
            n = self.N * m
            if qp == "qrqp":
                self._conic = ca.conic("cmda_nmpc_qrqp", "qrqp", {"h": ca.Sparsity.dense(n, n),
                                                                  "a": ca.Sparsity(0, n)},
                                       {"print_iter": False, "print_header": False, "print_info": False,
                                        "error_on_fail": False})
            else:
                import daqp

                self._daqp = daqp
                self._A0 = np.zeros((0, n))

    # ------------------------------------------------------------------ public

    def solve(self, x: np.ndarray, t: int, u_a: np.ndarray, previous: MpcResult | None) -> MpcResult:
        t0 = time.perf_counter()
        x = np.asarray(x, float).reshape(self.d)
        u_a = np.asarray(u_a, float).reshape(self.m)
        lo, hi = self.lo - u_a, self.hi - u_a
        XT, UR = targets(self.ref, t, self.N, self.terminal)
        mine = previous is not None and previous is self._last
        try:
            if self.solver == "ipopt":
                up, xp, status, iters, ok = self._ipopt(x, XT, UR, lo, hi, previous, mine)
            else:
                up, xp, status, iters, ok = self._gn(x, XT, UR, lo, hi, previous, mine)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:  # a solver error is data
            up, xp, status, iters, ok = None, None, f"error: {type(exc).__name__}: {exc}", 0, False
        if ok:
            viol = outside(up, lo, hi)
            if viol > self.bound_tol or not np.all(np.isfinite(xp)):
                ok, status = False, f"{status} (plan outside U by {viol:.3g})"
        ms = (time.perf_counter() - t0) * 1e3
        if not ok:
            self._lam_x = self._lam_g = self._sense = None
            res = fallback(previous, x, UR, lo, hi, status, ms, iters)
        else:
            res = MpcResult(np.clip(up, lo, hi), xp, True, status, ms, iters)
        self._last = res
        return res

    # ------------------------------------------------------------------ Gauss-Newton SQP / RTI

    def _rollout(self, x: np.ndarray, Uw: np.ndarray) -> np.ndarray:
        return self._roll_fn(x, Uw)[0].reshape(self.N + 1, self.d)

    def _cost(self, X: np.ndarray, Uw: np.ndarray, XT: np.ndarray, UR: np.ndarray) -> float:
        """Half the NLP objective (the scaling of the condensed QP)."""
        e = (X[1:] - XT).reshape(-1)
        du = (Uw - UR).reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            return 0.5 * float(e @ self._Wbar @ e + du @ self._Rbar @ du)

    def _qp(self, x, X, Uw, XT, UR, lo, hi, warm):
        """Condensed Gauss-Newton QP at a consistent ``(X, Uw)`` (``X = rollout(x, Uw)``), solved exactly.

        Returns ``dU`` and the gradient ``g`` of the (halved) cost with respect to ``U``.
        """
        N, d, m = self.N, self.d, self.m
        n = N * m
        G, _S, _ = self._lin_fn(x, X, Uw)
        Su = G.reshape(N, n, d).transpose(0, 2, 1).reshape(N * d, n)
        WSu = self._Wbar @ Su
        H = Su.T @ WSu + self._Rbar
        H = 0.5 * (H + H.T)
        g = WSu.T @ (X[1:] - XT).reshape(-1) + self._Rbar @ (Uw - UR).reshape(-1)
        lb = (lo[None, :] - Uw).reshape(-1)
        ub = (hi[None, :] - Uw).reshape(-1)
        if self.qp_solver == "daqp":
            sense = warm if warm is not None else np.zeros(n, dtype=np.int32)
            dU, _, flag, info = self._daqp.solve(H, g, self._A0, ub, lb, sense)
            okq, st, it = flag >= 1, f"daqp {flag}", int(info["iterations"])
            if okq:
                lam = np.asarray(info["lam"])
                self._sense = np.where(lam > 0, 1, np.where(lam < 0, 3, 0)).astype(np.int32)
        else:
            r = self._conic(h=H, g=g, lbx=lb, ubx=ub)
            stt = self._conic.stats()
            okq, st = bool(stt.get("success", False)), f"qrqp {stt.get('return_status', '?')}"
            it = int(stt.get("iter_count", 0))
            dU = np.asarray(r["x"]).reshape(-1)
        if not okq or not np.all(np.isfinite(dU)):
            raise RuntimeError(f"QP failed ({st})")
        viol = float(np.maximum(lb - dU, dU - ub).max())
        if viol > self.bound_tol:  # a QP "success" outside its own bounds (qrqp does this) is a failure
            raise RuntimeError(f"QP solution outside U by {viol:.3g} ({st})")
        return dU.reshape(N, m), g.reshape(N, m), st, it

    def _gn(self, x, XT, UR, lo, hi, previous, mine):
        """Gauss-Newton SQP with a feasible backtracking line search (Armijo on the cost).

        The iterate is always consistent: nodes ``X = rollout(x_t, U)``, so the condensed QP is the
        GN model of the NLP with the states eliminated and ``g`` is the exact gradient. ``rti``
        takes one such step from the shifted previous plan (clipped to the new ``U - u^a``);
        ``sqp``, a cold start or a start after a failure iterate until ``max|dU| <= sqp_tol``.
        """
        if previous is None:
            Uw, iterate = np.clip(UR, lo, hi), True
        else:
            Uw, iterate = np.clip(shift(previous.u_plan), lo, hi), self.solver == "sqp" or not previous.ok
        warm = None
        if mine and self._sense is not None and self.qp_solver == "daqp":
            m = self.m
            warm = np.concatenate([self._sense[m:], self._sense[-m:]])
        X = self._rollout(x, Uw)
        J = self._cost(X, Uw, XT, UR)
        max_it = self.sqp_max_iter if iterate else 1
        qp_st = ""
        for k in range(1, max_it + 1):
            dU, g, qp_st, _ = self._qp(x, X, Uw, XT, UR, lo, hi, warm)
            warm = self._sense
            slope = float(np.sum(g * dU))
            alpha, accepted = 1.0, False
            for _ in range(self.ls_max):
                Ut = np.clip(Uw + alpha * dU, lo, hi)
                Xt = self._rollout(x, Ut)
                if np.all(np.isfinite(Xt)):
                    Jt = self._cost(Xt, Ut, XT, UR)
                    if Jt <= J + 1e-4 * alpha * slope:
                        accepted = True
                        break
                alpha *= 0.5
            step = float(np.max(np.abs(dU), initial=0.0))  # the full QP step: 0 exactly at a KKT point
            if not accepted:
                # no decrease found: at a point where the first-order decrease is below the rounding
                # of J (1e-10 relative) the iterate is numerically stationary; otherwise a failure
                if step <= self.sqp_tol or -slope <= 1e-10 * max(1.0, abs(J)):
                    return Uw, X, f"{self.solver} converged ({k} it, stationary, {qp_st})", k, True
                return None, None, f"{self.solver} line search failed ({k} it)", k, False
            Uw, X, J = Ut, Xt, Jt
            if iterate and step <= self.sqp_tol:
                return Uw, X, f"{self.solver} converged ({k} it, {qp_st})", k, True
        if not iterate:
            return Uw, X, f"rti ({qp_st}, alpha {alpha:g})", 1, True
        return None, None, f"sqp max_iter ({max_it}, last step {step:.2e})", max_it, False

    # ------------------------------------------------------------------ IPOPT

    def _ipopt(self, x, XT, UR, lo, hi, previous, mine):
        N, d, m = self.N, self.d, self.m
        p = np.concatenate([x, XT.reshape(-1), UR.reshape(-1)])
        nx = (N + 1) * d
        lbx = np.concatenate([np.full(nx, -np.inf), np.tile(lo, N)])
        ubx = np.concatenate([np.full(nx, np.inf), np.tile(hi, N)])
        if previous is None:
            Xg, Ug = self._cold_guess_ipopt(x, UR, lo, hi)
        else:
            Xg, Ug = shift(previous.x_plan), shift(previous.u_plan)
        Xg = np.array(Xg)
        Xg[0] = x
        w0 = np.concatenate([Xg.reshape(-1), np.clip(Ug, lo, hi).reshape(-1)])
        args: dict[str, Any] = {"x0": w0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": 0, "ubg": 0}
        S = self._nlp_cold
        if mine and self._lam_g is not None and self.ipopt_dual_warm_start:
            S = self._nlp
            args["lam_g0"], args["lam_x0"] = self._lam_g, self._lam_x
        sol = S(**args)
        st = S.stats()
        self.last_stats, self.used_dual_warm_start = st, S is self._nlp
        status = str(st.get("return_status", "?"))
        if not st.get("success", False):
            return None, None, f"ipopt {status}", int(st.get("iter_count", 0)), False
        z = np.asarray(sol["x"]).reshape(-1)
        lg = np.asarray(sol["lam_g"]).reshape(-1)
        lx = np.asarray(sol["lam_x"]).reshape(-1)
        # shift the multipliers like the primal: constraint rows [x_0 = x_t, x_1 = F(x_0,u_0), ...]
        self._lam_g = np.concatenate([lg[d:], lg[-d:]])
        lxu = lx[nx:]
        self._lam_x = np.concatenate([np.zeros(nx), lxu[m:], lxu[-m:]])
        return (z[nx:].reshape(N, m), z[:nx].reshape(N + 1, d), f"ipopt {status}", int(st.get("iter_count", 0)),
                True)

    def _cold_guess_ipopt(self, x, UR, lo, hi):
        Fs = self.model.F
        Ug = np.clip(UR, lo, hi)
        X = [x]
        for i in range(self.N):
            X.append(np.asarray(Fs(X[-1], Ug[i])).reshape(-1))
        return np.array(X), Ug


def _casadi_call(f: ca.Function):
    """Call a CasADi Function like a :class:`codegen.CFunction` (numpy in, flat column-major numpy out)."""

    def call(*args: np.ndarray) -> tuple[np.ndarray, ...]:
        ins = [np.reshape(np.ravel(a), (f.size2_in(i), f.size1_in(i))).T for i, a in enumerate(args)]
        out = f(*ins)
        out = out if isinstance(out, tuple) else (out,)
        return tuple(np.asarray(o).reshape(-1, order="F") for o in out)

    return call
