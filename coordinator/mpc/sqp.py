"""Multiple-shooting SQP with a condensed QP: the ``sqp`` and ``rti`` methods (exact or Gauss-Newton Hessian).

The setup of acados' SQP with ``FULL_CONDENSING_DAQP`` (which acados offers for problems with input
bounds only), written for this problem size. Iterate: the nodes ``X_1..X_N`` and the inputs ``U``;
``X_0 = x_t`` (initial-value embedding). Every iteration, from one generated-C call at ``(X, U)``:

* the objective and its gradient, the defects ``c_i = F(X_i, U_i) - X_{i+1}``, the sensitivities
  ``S_i = dX_i/dU`` and free responses ``s_{i+1} = A_i s_i + c_i`` of the linearised dynamics
  (condensing), and the stage Hessians ``nabla^2_{(x,u)} (lam_{i+1}' F)(X_i, U_i)`` at the first-order
  multipliers of the dynamics ``lam_N = Qf e_N``, ``lam_i = Q e_i + A_i' lam_{i+1}`` (exact at a KKT
  point, so Newton's quadratic convergence is kept);
* the QP ``min 1/2 dz' M dz + grad J' dz`` over the linearised dynamics and ``U + dU in U - u^a``,
  ``M_i = blkdiag(W_i, R) + nabla^2 (lam_{i+1}' F)_i`` (``hessian="exact"``; ``"gn"``: Gauss-Newton,
  without the second term), condensed onto ``dU`` (``dX_i = S_i dU + s_i``: ``Nm`` variables, simple
  bounds), made positive definite on the free variables (:meth:`CondensedSQP._positive`) and solved
  exactly by DAQP (dual active set, warm-started with the shifted working set; ``qp="qrqp"``:
  CasADi's qrqp);
* globalisation: IPOPT's filter line search on (objective, ``sum |c_i|_1``) (Waechter and Biegler
  2006: switching condition, Armijo for objective steps, sufficient decrease of either otherwise);
  when it finds no step, or only one shorter than ``1/64``, the defects are closed by simulation
  (the nodes become the rollout of the inputs: the restoration phase, exact for shooting);
  once the inputs' step is below ``tol`` the defects are also closed by simulation.

Converged when the QP's input step is at most ``tol`` at nodes without defects: that last step is
taken and the nodes become its rollout (so the error is of order ``tol^2``, and the plan consistent).
A QP that fails (DAQP sees a Hessian blown up where a node left the model's domain) also closes the
defects by simulation, once. Why multiple shooting (measured, docs/performance.md): a single-shooting
SQP (the plan rolled out at every iterate) from the same warm start converged to local solutions up
to 4x costlier than IPOPT's on the CSTR's ignition; with the nodes as variables (IPOPT's
formulation too) it lands on IPOPT's.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dsyevr as _dsyevr

from coordinator.mpc import sqp_c
from coordinator.mpc.codegen import FAST, compile_functions
from coordinator.mpc.sqp_functions import build_functions

QP_SOLVERS = ("daqp", "qrqp")
HESSIANS = ("exact", "gn")
STATIONARY = 1e-14     # converged when the predicted decrease of J is below this times max(1, |J|) (and no defect)
ALPHA_RESTORE = 1 / 64  # a line-search step shorter than this closes the defects by simulation instead
DEFECT_TOL = 1e-9       # no defect: sum_i |c_i|_1 at most this relative to the states' size


def casadi_call(f: ca.Function):
    """Call a CasADi Function like a :class:`codegen.CFunction` (numpy in, flat column-major numpy out)."""

    last: dict[int, np.ndarray] = {}

    def call(*args: np.ndarray | None) -> tuple[np.ndarray, ...]:
        """``None``: the input of the last call (as :meth:`codegen.CFunction.views`)."""
        ins = []
        for i, a in enumerate(args):
            if a is not None:
                last[i] = np.reshape(np.ravel(a), (f.size2_in(i), f.size1_in(i))).T
            ins.append(last[i])
        out = f(*ins)
        out = out if isinstance(out, tuple) else (out,)
        return tuple(np.asarray(o).reshape(-1, order="F") for o in out)

    return call


class CondensedSQP:
    """The multiple-shooting SQP of one agent's NMPC (compiled functions, QP solver, working set)."""

    def __init__(self, F: ca.Function, d: int, m: int, N: int, Q: np.ndarray, R: np.ndarray, Qf_beta: np.ndarray,
                 *, hessian: str = "exact", qp: str = "daqp", tol: float = 1e-6, ls_max: int = 30,
                 bound_tol: float = 1e-6, compile: bool = True, cache: str | None = None):
        if qp not in QP_SOLVERS:
            raise ValueError(f"qp: expected 'daqp' or 'qrqp', got {qp!r}")
        if hessian not in HESSIANS:
            raise ValueError(f"hessian: expected 'exact' or 'gn', got {hessian!r}")
        self.d, self.m, self.N, self.qp, self.hessian = d, m, N, qp, hessian
        self.tol, self.ls_max, self.bound_tol = float(tol), int(ls_max), float(bound_tol)
        self.restorations = 0  # iterations that closed the defects by simulation
        self.cache_path: str | None = None
        self.rebuilt = False
        fns = build_functions(F, d, m, N, Q, R, Qf_beta, exact=hessian == "exact")
        if compile:  # CodegenError propagates: the caller decides the fallback
            lib = compile_functions("cmda_sqp", list(fns.values()), cache=cache, flags=FAST, extra=sqp_c.SOURCE)
            self._fn = {k: lib[f"cmda_sqp_{k}"] for k in fns}
            qpo, post, trial = lib["cmda_sqp_qp"]._out, lib["cmda_sqp_post"], lib["cmda_sqp_trial"]
            assert lib.cdll is not None
            self._condense = sqp_c.Condense(lib.cdll, N, d, m, hessian == "exact", qpo[2], qpo[3], qpo[4])
            for i, j in enumerate((3, 6, 5, 2, 7)):  # post reads Zt, z0, g, M, A from the qp's own buffers
                post.bind(i, qpo[j])
            trial.bind(2, post._out[0])               # and the line search dz from post's
            self._views = {k: lib[f"cmda_sqp_{k}"].views for k in ("qp", "post", "merit", "trial")}  # consumed at once
            self.cache_path, self.rebuilt = str(lib.path), lib.rebuilt
        else:
            self._condense = None
            self._fn = {k: casadi_call(f) for k, f in fns.items()}
            self._views = {k: self._fn[k] for k in ("qp", "post", "merit", "trial")}
        n = N * m
        self.Q, self.R, self.Qf_beta = (np.asarray(v, float) for v in (Q, R, Qf_beta))

        if qp == "qrqp":
            self._conic = ca.conic("cmda_sqp_qrqp", "qrqp", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)},
                                   {"print_iter": False, "print_header": False, "print_info": False,
                                    "error_on_fail": False})
        else:
            import daqp

            self._daqp = daqp
            self._A0 = np.zeros((0, n))
        self.sense: np.ndarray | None = None  # DAQP working set of the last QP
        self.lam: np.ndarray | None = None    # multipliers of the dynamics at the last iterate (N, d)
        self.convexified = 0                  # QPs whose Hessian needed the eigenvalue clip
        self.corrected = False                # the last QP's Hessian needed it
        self._hmax: float | None = None       # max |H_jj| of the QP just condensed in C (None: compute it)

    def forget(self) -> None:
        self.sense = self.lam = None

    def shifted_sense(self) -> np.ndarray | None:
        """The last working set shifted by one stage (the QP warm start of the next sample)."""
        if self.sense is None or self.qp != "daqp":
            return None
        m = self.m
        return np.concatenate([self.sense[m:], self.sense[-m:]])

    def shifted_lam(self) -> np.ndarray | None:
        """The multipliers of the last solution shifted by one stage."""
        return None if self.lam is None else np.concatenate([self.lam[1:], self.lam[-1:]])

    def rollout(self, x: np.ndarray, Uw: np.ndarray) -> np.ndarray:
        return self._fn["rollout"](x, Uw)[0].reshape(self.N + 1, self.d)

    def _positive(self, H: np.ndarray, binding: np.ndarray) -> np.ndarray:
        """``H`` made positive definite for the QP, keeping its curvature on the free variables.

        The variables held at a bound by the gradient (``binding``) are decoupled (row and column
        replaced by their diagonal: Bertsekas' projected Newton, so curvature along directions the
        bounds forbid does not matter). If the result is not positive definite with the margin
        ``eps = 1e-8 max(1, max |H_jj|)`` (DAQP factors it), it is shifted by its most negative
        eigenvalue (IPOPT's inertia correction ``+ delta I``, with the smallest ``delta``)."""
        diag = H.diagonal()
        eps = 1e-8 * max(1.0, float(np.abs(diag).max()))
        if binding.any():
            dg = np.maximum(np.abs(diag[binding]), eps)
            H = H.copy()
            H[binding, :] = 0.0
            H[:, binding] = 0.0
            H[binding, binding] = dg
        Hs = H.copy()
        Hs.flat[::H.shape[0] + 1] -= eps
        self.corrected = False
        if _dpotrf(Hs, lower=1, overwrite_a=1, clean=0)[1] != 0:  # not positive definite: inertia correction
            H = self._shift(H, eps)
        return H

    def _shift(self, H: np.ndarray, eps: float) -> np.ndarray:
        """``H + (2 eps - lambda_min(H)) I`` (the inertia correction of :meth:`_positive`)."""
        self.convexified += 1
        self.corrected = True
        w, _, found, _, info = _dsyevr(H, compute_v=0, range="I", il=1, iu=1)  # the smallest eigenvalue only
        w0 = float(w[0]) if info == 0 and found == 1 else float(np.linalg.eigvalsh(H)[0])
        H = H.copy()
        H.flat[::H.shape[0] + 1] += 2 * eps - w0
        return H

    def _condensed(self, M, Zt, r, Uw, lo_b, hi_b) -> tuple[np.ndarray, np.ndarray]:
        """The condensed QP ``(H, h)`` at ``Uw``, made positive definite (``exact``): one C call
        (:mod:`coordinator.mpc.sqp_c`), or numpy where it is not compiled or sees non-finite values."""
        cond = self._condense
        if cond is not None:
            code = cond(Uw)
            if code != 2:  # 1: not positive definite, shifted by its smallest eigenvalue (in C)
                self.corrected = code == 1
                self.convexified += code == 1
                self._hmax = float(cond.info[1])
                return cond.H, cond.h
        self._hmax = None
        N, m, z = self.N, self.m, self.d + self.m
        n = N * m
        Zf = Zt.reshape(z * (N + 1), n)  # the condensed QP: H = Z' M Z, h = Z' r
        H = Zf.T @ (M.reshape(N + 1, z, z) @ Zf.reshape(N + 1, z, n)).reshape(-1, n)
        H = 0.5 * (H + H.T)
        h = Zf.T @ r
        if self.hessian == "exact":
            hm = h.reshape(N, m)
            binding = ((Uw <= lo_b) & (hm > 0)) | ((Uw >= hi_b) & (hm < 0))
            H = self._positive(H, binding.reshape(-1))
        return H, h

    def qp_step(self, H: np.ndarray, h: np.ndarray, Uw: np.ndarray, lo: np.ndarray, hi: np.ndarray, warm):
        """``min dU' H dU / 2 + h' dU`` over ``lo <= Uw + dU <= hi``, exactly; returns ``(dU, status, it)``.
        DAQP gets the problem scaled by ``1 / max |H_jj|`` (the same minimiser; its tolerances are absolute)."""
        N, m = self.N, self.m
        n = N * m
        lb = (lo - Uw).reshape(-1)
        ub = (hi - Uw).reshape(-1)
        if self.qp == "daqp":
            sense = warm if warm is not None else np.zeros(n, dtype=np.int32)
            hmax = self._hmax if self._hmax is not None else float(np.abs(H.diagonal()).max())
            self._hmax = None
            sc = 1.0 / max(hmax, 1e-300)  # DAQP's tolerances are absolute
            dU, _, flag, info = self._daqp.solve(sc * H, sc * h, self._A0, ub, lb, sense)
            okq, st, it = flag >= 1, f"daqp {flag}", int(info["iterations"])
            if okq:
                lam = info["lam"]
                self.sense = sense = (lam > 0).astype(np.int32)
                sense[lam < 0] = 3
        else:
            r = self._conic(h=H, g=h, lbx=lb, ubx=ub)
            stt = self._conic.stats()
            okq, st = bool(stt.get("success", False)), f"qrqp {stt.get('return_status', '?')}"
            it = int(stt.get("iter_count", 0))
            dU = np.asarray(r["x"]).reshape(-1)
        if not okq:
            raise RuntimeError(f"QP failed ({st})")
        viol = float(np.maximum(lb - dU, dU - ub).max())  # NaN or inf when dU is not finite
        if not math.isfinite(viol):
            raise RuntimeError(f"QP failed ({st}, not finite)")
        if viol > self.bound_tol:  # a QP "success" outside its own bounds (qrqp does this) is a failure
            raise RuntimeError(f"QP solution outside U by {viol:.3g} ({st})")
        return dU.reshape(N, m), st, it

    # ------------------------------------------------------------------ the SQP

    def solve(self, x: np.ndarray, XT: np.ndarray, UR: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              U0: np.ndarray, X0: np.ndarray | None = None, lam0: np.ndarray | None = None, *, max_iter: int,
              one_step_tol: float | None = None, warm: np.ndarray | None = None, deadline: float | None = None,
              name: str = "sqp") -> tuple[Any, Any, str, int, bool]:
        """SQP from ``(X0, U0, lam0)`` (``U0`` clipped to ``[lo, hi]``; ``X0`` None: the rollout of ``U0``;
        ``lam0`` None: the first-order multipliers there) until converged (at most ``max_iter``).

        ``one_step_tol`` (the ``rti`` mode): also stop after any full step (``alpha = 1``) of at most this
        (one iteration in the steady state, more in transients). ``deadline`` (``time.perf_counter()``):
        stop at the first iteration that ends past it, ``ok`` True, status ``... time budget``. Both
        return the current inputs with their rollout as the nodes. Returns ``(U, X, status, it, ok)``."""
        N, d, m = self.N, self.d, self.m
        z = d + m
        qpf, post, trial = self._views["qp"], self._views["post"], self._views["trial"]
        Uw = np.clip(U0, lo, hi)
        X = self.rollout(x, Uw) if X0 is None else np.array(X0, dtype=float)
        X[0] = x
        XTc, URc = XT, UR
        lam = None if lam0 is None else np.asarray(lam0, float)
        qp_st, step, k, restored_at = "", float("inf"), 0, -1
        filt: list[tuple[float, float]] = []  # the filter of (defects, objective) pairs (IPOPT's line search)
        theta_max: float | None = None
        lo_b, hi_b = lo + 1e-12, hi - 1e-12  # an input at its bound (for the decoupling below)
        if self._condense is not None:
            self._condense.bounds(lo_b, hi_b)
        # the targets are constant within a solve: copied into the qp and trial functions' buffers by
        # their first call (None afterwards: that input is not copied again)
        tq: tuple = (XTc, URc)
        first_trial = True
        for k in range(1, max_iter + 1):
            if lam is None:  # the first-order multipliers: exact where the nodes are consistent
                out = qpf(X, Uw, np.zeros(N * d), *tq)
                tq = (None, None)
                lam = self._fn["adjoint"](out[7], out[5].reshape(N + 1, z)[1:, :d])[0].reshape(N, d)
            J, theta, M, Zt, r, g, z0, A = qpf(X, Uw, lam, *tq)
            tq = (None, None)
            J, theta = float(J[0]), float(theta[0])
            if not (math.isfinite(J) and math.isfinite(theta)):
                return None, None, f"{name} not finite at iteration {k}", k, False
            H, h = self._condensed(M, Zt, r, Uw, lo_b, hi_b)
            try:
                dU, qp_st, _ = self.qp_step(H, h, Uw, lo, hi, warm)
            except RuntimeError:
                if theta == 0.0 or restored_at == k - 1:
                    raise
                # the QP of these nodes failed (seen where a node's temperature went below 0 and the
                # model's exp blew the Hessian up to 1e72): close the defects by simulation and go on
                X, lam, warm, restored_at = self.rollout(x, Uw), None, None, k
                self.restorations += 1
                filt.clear()
                theta_max = None
                continue
            warm = self.sense
            dUf = dU.reshape(-1)
            # one call: dz = [dX_k; dU_k] (k = 0..N), the QP's multipliers of the dynamics
            # lam_k = g_x_k + (M dz)_x_k + A_k' lam_{k+1}, g' dz, max |dz|, max |dU|
            dz, lq, DJ, step, dumax = post(Zt, z0, g, M, A, dUf)
            lam_qp = lq.reshape(N, d).copy()
            DJ, step = float(DJ[0]), float(step[0])
            small = float(dumax[0]) <= self.tol
            if small and self.hessian == "exact" and self.corrected:
                # a step small only because the inertia correction made the Hessian huge is no
                # convergence (a strict local solution needs no correction on its free variables):
                # seen where the nodes had run into the model's exp blow-up (states of 1e16)
                return None, None, f"{name} stalled ({k} it, step {step:.1e} under inertia correction)", k, False
            if small:
                # the inputs are optimal for the linearised problem: with no defect this is a KKT point
                # (take the last step; the nodes are its rollout); else close the defects by simulation
                # (exactly, one rollout) instead of Newton steps on the nodes, and check again
                Uw = np.clip(Uw + dU, lo, hi)
                X, lam = self.rollout(x, Uw), lam_qp
                if theta <= DEFECT_TOL * (1.0 + float(np.abs(X).max())):
                    self.lam = lam_qp
                    return Uw, X, f"{name} converged ({k} it, {qp_st})", k, True
                filt.clear()
                theta_max = None
                continue
            if theta <= 1e-12 and -DJ <= STATIONARY * max(1.0, abs(J)) and not (self.hessian == "exact"
                                                                                and self.corrected):
                self.lam = lam_qp
                return Uw, X, f"{name} converged ({k} it, stationary, {qp_st})", k, True
            if theta_max is None:
                theta_max = 1e4 * max(1.0, theta)
            alpha, accepted, ftype = 1.0, False, False
            Xa = Ua = None
            for _ in range(self.ls_max):
                # the trial point (X, U) + alpha (dX, dU) and its (J, theta), one call
                Jv, thv, Xa, Ua = trial(X, Uw, dz, dUf, alpha, *((XTc, URc) if first_trial else (None, None)))
                first_trial = False
                Jt, tht = float(Jv[0]), float(thv[0])
                if math.isfinite(Jt) and math.isfinite(tht) and tht <= theta_max and not any(
                        tht >= tf and Jt >= jf for tf, jf in filt):
                    # switching condition (Waechter and Biegler, as in IPOPT): an f-type step needs Armijo on J
                    ftype = DJ < 0 and alpha * (-DJ) ** 2.3 > theta ** 1.1
                    accepted = Jt <= J + 1e-4 * alpha * DJ if ftype else (
                        tht <= (1 - 1e-5) * theta or Jt <= J - 1e-5 * theta)
                    if accepted:
                        break
                alpha *= 0.5
            if accepted:
                Xt, Ut = Xa.reshape(N + 1, d).copy(), Ua.reshape(N, m).copy()
            if (not accepted or alpha < ALPHA_RESTORE) and theta > 0:
                # restoration by simulation: close the defects (the rollout of the inputs), restart the filter
                Ut = Ut if accepted else Uw
                Xt = self.rollout(x, np.clip(Ut, lo, hi))
                filt.clear()
                theta_max = None
                self.restorations += 1
            elif not accepted:
                return None, None, f"{name} line search failed ({k} it, step {step:.1e})", k, False
            elif not ftype:
                filt.append(((1 - 1e-5) * theta, J - 1e-5 * theta))
            X, Uw = Xt, np.clip(Ut, lo, hi)
            lam = lam + alpha * (lam_qp - lam)
            self.lam = lam
            if one_step_tol is not None and alpha == 1.0 and step <= one_step_tol:
                return Uw, self.rollout(x, Uw), f"{name} ({k} it, step {step:.1e})", k, True
            if deadline is not None and time.perf_counter() > deadline:
                return Uw, self.rollout(x, Uw), f"{name} time budget ({k} it, step {step:.1e})", k, True
        return None, None, f"{name} max_iter ({max_iter}, last step {step:.2e})", max_iter, False

