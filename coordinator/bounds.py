"""Model bounds over ``X`` for ``cmda check``: ``delta_g``, ``L_f``, ``L_g``, ``w_max`` and the model's error.

Every bound is a :class:`Bound` with a status, and only a known one may make a check hold:

* ``exact``: closed form (linear maps: ``||B||``, ``||A||``, ``g`` constant);
* ``estimate``: a grid maximum refined by a local search (Nelder-Mead from the best grid points),
  computed on two grids (``n`` and ``2n - 1`` points per axis of ``X``) that agree within
  :data:`REFINE_CHANGE`;
* ``unknown``, with the reason: non-finite anywhere on the grid (never skipped), implausible
  (above :data:`IMPLAUSIBLE`), not converged under refinement, or no accurate integration.

A sampled ODE model (RK4 with ``substeps``) is bounded on a *reference* integration of the same
ODE, accurate on all of ``X x U``: the substeps are doubled until ``max |F_n - F_2n|`` on a grid is
below ``tol``. The scenario's own integration is compared with it (``model_error``): the CSTR's
4 substeps are accurate along the closed-loop trajectories but blow up near ``(y, z) = (2, 2)``,
where a grid of the 4-substep map gave ``delta_g ~ 3e213`` before. Faces of ``X`` are approached
from inside by ``1e-9`` of the width (``exp(theta3/z)`` at ``z = 0`` has an AD derivative ``0 * inf``).
These are estimates, not certified upper bounds (that would need interval arithmetic).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cmda.models import Box, Model, refined, rk4

# compile(name, functions) -> the same functions (same signatures) as generated C loaded with casadi.external
# (cmda.harness.assumptions passes coordinator.mpc.codegen.compile_externals), or None without a compiler:
# then CasADi's VM runs the unrolled integration (on the VM, faster than the folded one: 79 vs 108 s CPU for
# the CSTR's check, benchmarks/check_time.py)
Compile = Callable[[str, list[Any]], "list[Any] | None"]

IMPLAUSIBLE = 1e12     # a bound above this is unknown: an integrator blowing up, not a property of the model
REFINE_CHANGE = 0.10   # a grid maximum that moves more than this under refinement has not converged
LOCAL_STARTS = 3       # Nelder-Mead starts (the best grid points of the finer grid)


@dataclass(frozen=True)
class Bound:
    """A bound over ``X`` (and ``U``): value, how it was obtained, and why it is unknown if it is."""

    value: float
    status: str  # "exact" | "estimate" | "unknown"
    detail: str

    @property
    def known(self) -> bool:
        return self.status != "unknown" and bool(np.isfinite(self.value))


def not_computed(reason: str) -> Bound:
    return Bound(float("nan"), "unknown", reason)


def _grid(box: Box, per_axis: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, per_axis) for lo, hi in zip(box.lo, box.hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


def _inside(box: Box) -> Box:
    pad = 1e-9 * (box.hi - box.lo)
    return Box(box.lo + pad, box.hi - pad)


def _mapped(fn: Any, P: int) -> Any:
    """``fn`` over ``P`` points, on every CPU (CasADi's thread map; the functions are pure)."""
    return fn.map(P, "thread", os.cpu_count() or 1) if P >= 64 else fn.map(P)


def _evaluate(fn: Any, pts: np.ndarray, us: np.ndarray) -> np.ndarray:
    """``fn(x, u)`` (first output) at every pair: shape ``(n_u, n_x, rows, cols)``."""
    P = pts.shape[0]
    fm = fn.map(P)
    out = []
    with np.errstate(all="ignore"):
        for u in us:
            r = fm(pts.T, np.tile(u[:, None], (1, P)))
            v = np.asarray(r[0] if isinstance(r, (list, tuple)) else r, float)
            out.append(v.reshape(v.shape[0], P, -1).transpose(1, 0, 2))  # (rows, P*cols) -> (P, rows, cols)
    return np.stack(out)


def _symbolic(model: Model) -> tuple[Any, Any, Any]:
    """``(x, u, F(x, u))`` symbolic. A sampled ODE model's RK4 is one substep folded ``substeps`` times
    (``casadi.Function.fold``): the same arithmetic as the unrolled map, but its derivatives and
    generated C stay the size of one substep (the 256-substep CSTR reference unrolled is 150k
    instructions for ``dg``)."""
    import casadi as ca

    if model.ode is None:
        x, u = ca.SX.sym("x", model.d), ca.SX.sym("u", model.m)
        return x, u, model.F(x, u)
    n = model.substeps or 1
    xs, us = ca.SX.sym("x", model.d), ca.SX.sym("u", model.m)
    step = ca.Function("rk4_substep", [xs, us], [rk4(model.ode, xs, us, model.dt / n, 1)])
    x, u = ca.MX.sym("x", model.d), ca.MX.sym("u", model.m)
    return x, u, step.fold(n)(x, ca.repmat(u, 1, n))


def folded(model: Model, substeps: int) -> Model:
    """``refined(model, substeps)`` without unrolling: ``F`` is one RK4 substep folded (see :func:`_symbolic`)."""
    import casadi as ca

    base = refined(model, 1)
    x, u, F = _symbolic(replace(base, substeps=substeps))
    return replace(base, kind=model.kind, substeps=substeps,
                   F=ca.Function("F", [x, u], [F], ["x", "u"], ["x_next"]),
                   dFdu=ca.Function("dFdu", [x, u], [ca.jacobian(F, u)]))


class _Substeps:
    """``F_n(x, u)`` of a sampled ODE model at many points: ``n`` calls of one RK4 substep mapped over the
    points (compiled once for every ``n``: the reference search doubles ``n`` up to thousands)."""

    def __init__(self, model: Model, compile: Compile | None = None):
        import casadi as ca

        x, u, h = ca.SX.sym("x", model.d), ca.SX.sym("u", model.m), ca.SX.sym("h")
        f = ca.Function("cmda_bound_substep", [x, u, h], [rk4(model.ode, x, u, h, 1)])
        got = compile("cmda_bounds_substep", [f]) if compile is not None else None
        self.f = got[0] if got is not None else f
        self.dt = model.dt
        self._maps: dict[int, Any] = {}

    def evaluate(self, n: int, pts: np.ndarray, us: np.ndarray) -> np.ndarray:
        """As :func:`_evaluate` of the ``n``-substep map: shape ``(n_u, n_x, d, 1)``."""
        P, nu = pts.shape[0], us.shape[0]
        x = np.tile(pts.T, (1, nu))              # every (u, x) pair in one batch: u-major
        uu = np.repeat(us.T, P, axis=1)
        fm = self._maps.get(P * nu) or self._maps.setdefault(P * nu, _mapped(self.f, P * nu))
        h = self.dt / n
        with np.errstate(all="ignore"):
            for _ in range(n):
                x = np.asarray(fm(x, uu, h), float)
        return x.T.reshape(nu, P, -1)[:, :, :, None]


class _Metrics:
    """Metrics of a map at points ``z = (x, u, h)`` (rows), vectorised with CasADi:
    0 ``||dF/du||_2``, 1 ``||dF/dx||_2``, 2 ``||dg/dx||_2``, 3 ``||F(x, u + h) - F(x, u)||_inf``.
    A point where anything is non-finite gives ``inf``."""

    def __init__(self, model: Model, compile: Compile | None = None):
        import casadi as ca

        self.model = model
        fns = compile("cmda_bounds", self._functions(*_symbolic(model))) if compile is not None else None
        if fns is None:  # CasADi's VM: on the unrolled integration
            x, u = ca.SX.sym("x", model.d), ca.SX.sym("u", model.m)
            unrolled = refined(model, model.substeps) if model.ode is not None and model.substeps else model
            fns = self._functions(x, u, unrolled.F(x, u))
        self.fns = fns
        self._maps: dict[tuple[int, int], Any] = {}

    @staticmethod
    def _functions(x: Any, u: Any, F: Any) -> list[Any]:
        import casadi as ca

        g = ca.jacobian(F, u)
        return [ca.Function("cmda_bound_g", [x, u], [ca.densify(g)]),
                ca.Function("cmda_bound_Jx", [x, u], [ca.densify(ca.jacobian(F, x))]),
                ca.Function("cmda_bound_dg", [x, u], [ca.densify(ca.jacobian(ca.vec(g), x))]),
                ca.Function("cmda_bound_F", [x, u], [ca.densify(F)])]

    def _call(self, k: int, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = x.shape[0]
        if (k, P) not in self._maps:
            self._maps[(k, P)] = self.fns[k] if P == 1 else _mapped(self.fns[k], P)
        v = np.asarray(self._maps[(k, P)](x.T, u.T), float)
        return v.reshape(v.shape[0], P, -1).transpose(1, 0, 2)

    def __call__(self, k: int, z: np.ndarray) -> np.ndarray:
        d, m = self.model.d, self.model.m
        x, u, h = z[:, :d], z[:, d:d + m], z[:, d + m:]
        with np.errstate(all="ignore"):
            if k < 3:
                J = self._call(k, x, u)
                fin = np.isfinite(J).all(axis=(1, 2))
                return np.where(fin, np.linalg.norm(np.where(np.isfinite(J), J, 0.0), ord=2, axis=(1, 2)), np.inf)
            # F at each distinct (x, v), v in {u, u + h}: on a grid, u + h repeats (x 9 x 9: 25 of 162 values)
            pairs, inv = np.unique(np.vstack([np.hstack([x, u + h]), np.hstack([x, u])]), axis=0, return_inverse=True)
            Fv = self._call(3, pairs[:, :d], pairs[:, d:])[np.ravel(inv)]
            dl = np.abs(Fv[:len(x)] - Fv[len(x):])[:, :, 0]
            fin = np.isfinite(dl).all(axis=1)
            return np.where(fin, np.max(np.where(np.isfinite(dl), dl, 0.0), axis=1), np.inf)


def reference_model(model: Model, X: Box, U: Box, *, tol: float = 1e-8, max_substeps: int = 4096,
                    per_axis: int = 21, compile: Compile | None = None,
                    substeps: _Substeps | None = None) -> tuple[Model | None, dict[str, Any]]:
    """An integration of the model's ODE accurate on all of ``X x U`` (RK4 substeps doubled until
    ``max |F_n - F_2n| <= tol max(1, max|F|)`` on a grid). A discrete map is its own reference."""
    if model.ode is None:
        return model, {"n_ref": None, "reason": "discrete map, no integration"}
    pts = _grid(_inside(X), per_axis)
    us = _grid(U, 5)
    integ = substeps or _Substeps(model, compile)
    n = model.substeps or 1
    prev: tuple[int, np.ndarray] | None = None
    history: dict[int, float] = {}
    while n <= max_substeps:
        Fn = integ.evaluate(n, pts, us)
        if prev is not None:
            with np.errstate(invalid="ignore"):
                dF = np.abs(Fn - prev[1])
            diff = float(np.max(np.where(np.isfinite(dF), dF, np.inf)))
            history[prev[0]] = diff
            if diff <= tol * max(1.0, float(np.max(np.abs(np.nan_to_num(Fn))))):
                return folded(model, prev[0]), {"n_ref": prev[0], "max|F_n - F_2n|": history}
        prev = (n, Fn)
        n *= 2
    return None, {"n_ref": None, "max|F_n - F_2n|": history, "reason": f"not converged up to {max_substeps} substeps"}


def _maximise(met: _Metrics, k: int, lo: np.ndarray, hi: np.ndarray, counts: list[int],
              fixed: dict[int, float], starts: int = LOCAL_STARTS) -> tuple[float, int, np.ndarray]:
    """Grid maximum of metric ``k`` over ``[lo, hi]`` (``counts[i]`` points on axis ``i``, axes in
    ``fixed`` held), then Nelder-Mead (clipped to the box) from the ``starts`` best grid points.
    Returns (maximum, number of non-finite grid points, argmax or a non-finite point)."""
    from scipy.optimize import minimize

    free = [i for i in range(lo.size) if i not in fixed]
    axes = [np.linspace(lo[i], hi[i], counts[i]) if i in free else np.array([fixed[i]]) for i in range(lo.size)]
    Z = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, lo.size)
    v = met(k, Z)
    bad = int(np.sum(~np.isfinite(v)))
    if bad:
        return float("inf"), bad, Z[int(np.argmax(~np.isfinite(v)))]
    best_i = np.argsort(-v)[:max(1, starts)]
    best, arg = float(v[best_i[0]]), Z[best_i[0]]
    span = np.where(hi > lo, hi - lo, 1.0)
    step = 0.5 * span[free] / (np.array(counts)[free] - 1)

    def neg(zf: np.ndarray) -> float:
        z = Z[0].copy()
        z[free] = np.clip(zf, lo[free], hi[free])
        val = float(met(k, z[None, :])[0])
        return -val if np.isfinite(val) else 1e300

    for i in best_i[:starts]:
        simplex = Z[i][free] + np.vstack([np.zeros(len(free)), np.diag(step)])
        r = minimize(neg, Z[i][free], method="Nelder-Mead",
                     options={"xatol": 1e-9 * float(span[free].max()), "fatol": 1e-12, "maxfev": 200,
                              "initial_simplex": simplex})
        if best < -r.fun < 1e299:
            best, arg = float(-r.fun), Z[i].copy()
            arg[free] = np.clip(r.x, lo[free], hi[free])
    return best, 0, arg


def _bound(coarse: tuple[float, int, np.ndarray], fine: tuple[float, int, np.ndarray], what: str) -> Bound:
    (vc, bc, _), (vf, bf, af) = coarse, fine
    if bc or bf:
        return Bound(float("inf"), "unknown", f"{what}: non-finite at {max(bc, bf)} grid points, e.g. "
                                              f"{np.round(af, 4).tolist()} (the model leaves its domain or the "
                                              f"integration blows up)")
    if not np.isfinite(vf) or vf > IMPLAUSIBLE:
        return Bound(float(vf), "unknown", f"{what}: implausible value {vf:.4g}")
    change = abs(vf - vc) / max(abs(vf), 1e-300)
    if change > REFINE_CHANGE:
        return Bound(float(vf), "unknown", f"{what}: maximum not converged ({vc:.4g} -> {vf:.4g} under refinement)")
    return Bound(float(vf), "estimate", f"{what} = {vf:.4g} at {np.round(af, 3).tolist()} "
                                        f"(grid + local search; coarser grid {vc:.4g})")


def _fmt_box(pts: np.ndarray) -> str:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return "[" + ", ".join(f"{a:.3g}..{b:.3g}" for a, b in zip(lo, hi)) + "]"


def model_bounds(model: Model, X: Box, U: Box, h_bound: float, *, per_axis: int = 21,
                 compile: Compile | None = None) -> dict[str, Any]:
    """``delta_g``, ``L_f``, ``L_g``, ``w_max`` (with ``|h_i| <= h_bound``) and ``model_error`` over ``X x U``;
    ``compile``: how to make the metric functions fast (see :data:`Compile`), else CasADi's VM."""
    if model.B is not None and model.A is not None:
        A, B = model.A, model.B
        nA, nB = float(np.linalg.norm(A, 2)), float(np.linalg.norm(B, 2))
        wm = float(np.max(np.sum(np.abs(B), axis=1))) * h_bound
        return {"delta_g": Bound(nB, "exact", f"||B||_2 = {nB:.4g}"),
                "L_f": Bound(nA, "exact", f"||A||_2 = {nA:.4g}"),
                "L_g": Bound(0.0, "exact", "g = B is constant"),
                "w_max": Bound(wm, "exact", f"||B||_inf h_max = {wm:.4g}"),
                "model_error": Bound(0.0, "exact", "linear map, no integration")}
    out: dict[str, Any] = {}
    integ = _Substeps(model, compile) if model.ode is not None else None
    ref, info = reference_model(model, X, U, per_axis=per_axis, substeps=integ)
    out["reference"] = info
    if ref is None:
        for k in ("delta_g", "L_f", "L_g", "w_max", "model_error"):
            out[k] = not_computed(f"no accurate integration: {info.get('reason')}")
        return out
    d, m = model.d, model.m
    Xi = _inside(X)
    lo = np.concatenate([Xi.lo, U.lo, -h_bound * np.ones(m)])
    hi = np.concatenate([Xi.hi, U.hi, h_bound * np.ones(m)])
    u0 = np.clip(np.zeros(m), U.lo, U.hi)
    h0 = {d + m + i: 0.0 for i in range(m)}
    specs = {"delta_g": (0, h0, "max ||dF/du|| over X x U"),
             "L_f": (1, {**h0, **{d + i: float(u0[i]) for i in range(m)}}, "max ||dF/dx(x, u0)|| over X"),
             "L_g": (2, h0, "max ||dg/dx|| over X x U"),
             "w_max": (3, {}, "max ||F(x, u + h) - F(x, u)||_inf over X x U x |h| <= h_max")}
    met = _Metrics(ref, compile)
    coarse = [per_axis] * d + [5] * (2 * m)
    fine = [2 * per_axis - 1] * d + [9] * (2 * m)
    for key, (k, fixed, what) in specs.items():
        out[key] = _bound(_maximise(met, k, lo, hi, coarse, fixed), _maximise(met, k, lo, hi, fine, fixed), what)
    if model.ode is None:
        out["model_error"] = Bound(0.0, "exact", "discrete map, no integration")
        return out
    pts = _grid(Xi, 2 * per_axis - 1)
    us = _grid(U, 5)
    with np.errstate(invalid="ignore"):
        err = np.max(np.abs(_evaluate(model.F, pts, us) - integ.evaluate(info["n_ref"], pts, us)), axis=(-2, -1))
    err = np.where(np.isfinite(err), err, np.inf)
    bad = pts[np.any(err > 1e-6, axis=0)]
    emax = float(err.max())
    out["model_error"] = Bound(emax, "estimate",
                               f"max |F - F_ref| = {emax:.3g} over X x U ({model.substeps} vs {info['n_ref']} RK4 "
                               f"substeps); > 1e-6 on {100 * len(bad) / len(pts):.0f} % of the grid of X"
                               + (f", within {_fmt_box(bad)}" if len(bad) else ""))
    return out
