"""Agent models: sampled nominal dynamics ``F(x, u) = f(x) + g(x) u`` and feature bases ``phi(x, t)``.

Everything is built once as a CasADi function (used by the nonlinear solvers) and is also
callable with numpy arrays (used by the plant, the adaptive law and the linear solvers).
Pure: no I/O, no clocks, no globals.

Built-in models
    ``linear``  x+ = A x + B u                          (Example 2, wing rock)
    ``cstr``    the stirred-tank ODE of Example 1, RK4 over one sample with zero-order hold
Built-in features
    ``sin_t``   phi(x, t) = [sin t]                     (Example 1)
    ``wingrock`` phi(x) = sat(beta(s_in x))             (Example 2)
User plug-ins (``module:function``), see docs/scenarios.md:
    model:    ``function(x, u, params) -> x_next``  with CasADi SX ``x`` (state_dim) and ``u`` (input_dim)
    features: ``function(x, t, params) -> phi``     with CasADi SX ``x`` and scalar ``t``; returns feature_dim
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable, Literal

import casadi as ca
import numpy as np

CSTR_THETA = (0.05, 300.0, -5.0, 0.3947, 0.117, 0.3816)

# The tracking MPC's terminal cost: about x_e (``equilibrium``, the paper's beta ||x_N - x_e||^2_Qf) or about
# x^r_{t+N} (``reference``). The one default, read by the scenario schema and by every MPC constructor.
Terminal = Literal["equilibrium", "reference"]
TERMINALS: tuple[str, ...] = ("equilibrium", "reference")
DEFAULT_TERMINAL: Terminal = "equilibrium"


class ModelError(ValueError):
    """A model or feature definition that cannot be built (bad plug-in, wrong dimensions)."""


@dataclass(frozen=True)
class Model:
    """A sampled, input-affine-in-the-nominal-sense model ``x+ = F(x, u)``.

    ``linear`` models keep ``A`` and ``B`` so that the coordinator can use QPs; for others ``A``
    and ``B`` are ``None``. ``F`` and ``dFdu`` are CasADi functions of ``(x, u)``.
    """

    kind: str
    d: int
    m: int
    dt: float
    F: ca.Function
    dFdu: ca.Function
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    _np: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = field(default=None, repr=False, compare=False)
    # sampled ODE models: the ODE and the RK4 substeps, so that bounds can use a finer integration (cmda check)
    ode: Callable[[Any, Any], Any] | None = field(default=None, repr=False, compare=False)
    substeps: int | None = None

    @property
    def linear(self) -> bool:
        return self.A is not None

    @cached_property
    def B_full_column_rank(self) -> bool:
        """Linear with ``B^+ B = I`` (the adaptive law's affine form needs it); ``False`` for nonlinear models."""
        return self.B is not None and int(np.linalg.matrix_rank(self.B)) == self.m

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal next state ``F(x, u)`` as a float64 vector."""
        if self.A is not None:
            return self.A @ x + self.B @ u
        return np.asarray(self.F(x, u), dtype=float).reshape(self.d)

    def input_jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``g(x) = dF/du`` at ``(x, u)`` (exact ``B`` for linear models; ``d x m``)."""
        if self.B is not None:
            return self.B
        return np.asarray(self.dFdu(x, u), dtype=float).reshape(self.d, self.m)

    def linearize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dF/dx, dF/du)`` at ``(x, u)`` (``A``, ``B`` themselves for linear models)."""
        if self.A is not None:
            return self.A, self.B
        xs, us = ca.SX.sym("x", self.d), ca.SX.sym("u", self.m)
        fx = self.F(xs, us)
        jac = ca.Function("lin", [xs, us], [ca.jacobian(fx, xs), ca.jacobian(fx, us)])
        A, B = jac(np.asarray(x, float), np.asarray(u, float))
        return np.asarray(A, float).reshape(self.d, self.d), np.asarray(B, float).reshape(self.d, self.m)


def ancillary_gain(model: Model, x_e: np.ndarray, u_e: np.ndarray, Q: np.ndarray,
                   R: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(K_f, P)``: the LQR gain (``m x d``, ``u = K_f x``) of the nominal model linearised at ``(x_e, u_e)``
    (:meth:`Model.linearize`, exact) with the weights ``Q``, ``R``, and its DARE solution ``P``; None when
    the linearisation is not finite or not stabilisable. Tube MPC's ancillary feedback: the agent applies
    a buffered plan element about the state it was planned for with it (``agent/buffer.py``) and runs it
    alone around its reference when the plan runs out; the coordinator designs the same law
    (``coordinator/fallback.py``). One function, so both sides get the same numbers.
    """
    import scipy.linalg as sla

    A, B = model.linearize(np.asarray(x_e, float), np.asarray(u_e, float))
    Q, R = np.atleast_2d(np.asarray(Q, float)), np.atleast_2d(np.asarray(R, float))
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        return None
    try:
        P = sla.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(P))) or max(abs(np.linalg.eigvals(A + B @ K))) >= 1.0:
        return None
    return K, P


@dataclass(frozen=True)
class Features:
    """Feature basis ``phi(x, t)`` of dimension ``q`` (a CasADi function and a numpy call)."""

    kind: str
    d: int
    q: int
    phi: ca.Function
    time_dependent: bool
    _np: Callable[[np.ndarray, float], np.ndarray] | None = field(default=None, repr=False, compare=False)
    # phi of stacked states: (n x d, n times) -> n x q (None: one call per row)
    _np_batch: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = field(default=None, repr=False, compare=False)

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        if self._np is not None:
            return self._np(x, t)
        return np.asarray(self.phi(x, t), dtype=float).reshape(self.q)

    @property
    def batched(self) -> bool:
        """:meth:`batch` is one vectorized call (not a loop over the rows)."""
        return self._np_batch is not None

    def batch(self, X: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``phi`` of every row of ``X`` (``n x d``) at the times ``t`` (``n``): ``n x q``."""
        if self._np_batch is not None:
            return self._np_batch(X, t)
        return np.array([self(x, float(ti)) for x, ti in zip(X, t)], dtype=float).reshape(len(X), self.q)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``{v : lo <= v <= hi}`` (constraint sets ``X``, ``U`` and their tightenings)."""

    lo: np.ndarray
    hi: np.ndarray

    def contains(self, v: np.ndarray, tol: float = 0.0) -> bool:
        return bool(np.all(v >= self.lo - tol) and np.all(v <= self.hi + tol))

    def distance_outside(self, v: np.ndarray) -> float:
        """Euclidean distance from ``v`` to the box (0 inside)."""
        return float(np.linalg.norm(np.maximum(self.lo - v, 0) + np.maximum(v - self.hi, 0)))

    def clip(self, v: np.ndarray) -> np.ndarray:
        return np.clip(v, self.lo, self.hi)



# --------------------------------------------------------------------------- models


def linear_model(A: np.ndarray, B: np.ndarray, dt: float) -> Model:
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    d, m = B.shape
    x = ca.SX.sym("x", d)
    u = ca.SX.sym("u", m)
    xn = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    F = ca.Function("F", [x, u], [xn], ["x", "u"], ["x_next"])
    dFdu = ca.Function("dFdu", [x, u], [ca.jacobian(xn, u)])
    return Model("linear", d, m, dt, F, dFdu, A=A, B=B)


def rk4(ode: Callable[[Any, Any], Any], x: Any, u: Any, dt: float, substeps: int) -> Any:
    """Classic RK4 over ``dt`` with ``substeps`` equal steps and ``u`` held (zero-order hold)."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = ode(x, u)
        k2 = ode(x + h / 2 * k1, u)
        k3 = ode(x + h / 2 * k2, u)
        k4 = ode(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def cstr_ode(theta: tuple[float, ...] = CSTR_THETA) -> Callable[[Any, Any], Any]:
    t1, t2, t3, t4, t5, t6 = theta

    def ode(x: Any, u: Any) -> Any:
        y, z = x[0], x[1]
        r = t2 * y * ca.exp(t3 / z)
        return ca.vertcat(t1 * (1 - y) - r, t1 * (t4 - z) + r - t5 * (z - t6) * u[0])

    return ode


def sampled_model(kind: str, ode_or_map: Callable[[Any, Any], Any], d: int, m: int, dt: float,
                  *, substeps: int | None = None) -> Model:
    """Build a model from a continuous ODE (``substeps`` given: RK4) or a discrete map."""
    x = ca.SX.sym("x", d)
    u = ca.SX.sym("u", m)
    xn = rk4(ode_or_map, x, u, dt, substeps) if substeps else ode_or_map(x, u)
    xn = ca.vertcat(xn) if not isinstance(xn, ca.SX) else xn
    if xn.shape != (d, 1):
        raise ModelError(f"model output: expected {d}x1, got {xn.shape[0]}x{xn.shape[1]}")
    F = ca.Function("F", [x, u], [xn], ["x", "u"], ["x_next"])
    dFdu = ca.Function("dFdu", [x, u], [ca.jacobian(xn, u)])
    return Model(kind, d, m, dt, F, dFdu, ode=ode_or_map if substeps else None, substeps=substeps)


def refined(model: Model, substeps: int) -> Model:
    """The same ODE model integrated with ``substeps`` RK4 substeps (sampled ODE models only)."""
    if model.ode is None:
        raise ModelError(f"model {model.kind!r}: expected a sampled ODE model (substeps given), got a discrete map")
    return sampled_model(model.kind, model.ode, model.d, model.m, model.dt, substeps=substeps)


def cstr_model(dt: float, substeps: int = 4, theta: tuple[float, ...] = CSTR_THETA) -> Model:
    return sampled_model("cstr", cstr_ode(theta), 2, 1, dt, substeps=substeps)


def load_plugin(spec: str) -> Callable[..., Any]:
    """Import ``module:function``; errors say what was expected."""
    if spec.count(":") != 1:
        raise ModelError(f"plug-in: expected 'module:function', got {spec!r}")
    mod_name, fn_name = spec.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # ImportError, or anything the user's module raises while importing
        raise ModelError(f"plug-in {spec!r}: expected an importable module, got {type(exc).__name__}: {exc}") from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise ModelError(f"plug-in {spec!r}: expected a function {fn_name!r} in {mod_name}, got none")
    return fn


def plugin_model(spec: str, d: int, m: int, dt: float, params: dict[str, Any],
                 substeps: int | None = None) -> Model:
    fn = load_plugin(spec)
    try:
        return sampled_model(spec, lambda x, u: fn(x, u, params), d, m, dt, substeps=substeps)
    except ModelError:
        raise
    except Exception as exc:  # a user function failing to build is reported, not a traceback
        raise ModelError(f"plug-in {spec!r}: building the model failed: {type(exc).__name__}: {exc}") from None


# --------------------------------------------------------------------------- features


def _features_from_expr(kind: str, d: int, build: Callable[[Any, Any], Any], time_dependent: bool) -> Features:
    x = ca.SX.sym("x", d)
    t = ca.SX.sym("t")
    out = ca.vertcat(build(x, t))
    phi = ca.Function("phi", [x, t], [out], ["x", "t"], ["phi"])
    return Features(kind, d, int(out.shape[0]), phi, time_dependent)


def sin_t_features(d: int) -> Features:
    f = _features_from_expr("sin_t", d, lambda x, t: ca.sin(t), True)
    return Features(f.kind, d, 1, f.phi, True, _np=lambda x, t: np.array([np.sin(t)]))


def wingrock_beta(x1: Any, x2: Any, absf: Callable[[Any], Any]) -> list[Any]:
    return [x1, x2, absf(x1) * x2, absf(x2) * x1, x1 ** 3]


def wingrock_threshold(x_lo: np.ndarray, x_hi: np.ndarray, input_scale: float, fraction: float = 0.1) -> float:
    """``fraction * max_{x in X} ||beta(s x)||_inf`` over a box ``X``.

    Every component of ``|beta|`` is non-decreasing in ``|x1|`` and ``|x2|``, so the maximum is
    attained at ``(max|x1|, max|x2|)``.
    """
    a1 = input_scale * max(abs(x_lo[0]), abs(x_hi[0]))
    a2 = input_scale * max(abs(x_lo[1]), abs(x_hi[1]))
    return fraction * float(np.max(np.abs(wingrock_beta(a1, a2, abs))))


def wingrock_features(threshold: float, input_scale: float = 1.0, output_scale: float = 1.0) -> Features:
    """``phi(x) = output_scale * sat_c(beta(input_scale * x))`` with ``c = threshold``."""
    c, s_in, s_out = float(threshold), float(input_scale), float(output_scale)
    if not (np.isfinite(c) and c > 0):
        raise ModelError(f"wingrock threshold: expected a finite number > 0, got {c}")

    def build(x: Any, t: Any) -> Any:
        b = wingrock_beta(s_in * x[0], s_in * x[1], ca.fabs)
        return s_out * ca.fmin(ca.fmax(ca.vertcat(*b), -c), c)

    f = _features_from_expr("wingrock", 2, build, False)

    def fast(x: np.ndarray, t: float) -> np.ndarray:
        x1, x2 = s_in * x[0], s_in * x[1]
        return s_out * np.clip(np.array(wingrock_beta(x1, x2, abs), dtype=float), -c, c)

    def fast_batch(X: np.ndarray, t: np.ndarray) -> np.ndarray:  # the same numbers, row by row
        x1, x2 = s_in * X[:, 0], s_in * X[:, 1]
        return s_out * np.clip(np.stack(wingrock_beta(x1, x2, np.abs), axis=1), -c, c)

    return Features("wingrock", 2, 5, f.phi, False, _np=fast, _np_batch=fast_batch)


def plugin_features(spec: str, d: int, q: int, params: dict[str, Any], time_dependent: bool = True) -> Features:
    fn = load_plugin(spec)
    try:
        f = _features_from_expr(spec, d, lambda x, t: fn(x, t, params), time_dependent)
    except Exception as exc:
        raise ModelError(f"plug-in {spec!r}: building the features failed: {type(exc).__name__}: {exc}") from None
    if f.q != q:
        raise ModelError(f"plug-in {spec!r}: feature_dim expected {q}, got {f.q}")
    return f
