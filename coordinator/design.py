"""Offline design of each agent's controller from nominal information only.

From the nominal model, the feature basis, the constraint sets and the scenario's bound
``w_bound >= ||W||_F`` (the coordinator never reads ``W``) this computes

* ``delta_phi >= ||phi(x, t)||`` over ``X`` (assumption (d)) and ``delta_g = ||B||`` for linear models;
  for nonlinear ones ``delta_g`` (and so ``w'_max``) is ``nan`` here: the model bounds are computed
  by ``cmda check`` (:mod:`coordinator.bounds`) on an integration accurate on all of ``X``, not on a
  grid of a possibly inaccurate integrator (the CSTR's 4-substep RK4 gave ``delta_g ~ 3e213``),
* ``u^a_max`` of Lemma 2 and ``U' = {u : lo + u^a_max <= u <= hi - u^a_max}``,
* ``w'_max = delta_g sqrt(lmax/lmin) ||W||_F delta_phi`` (Remark 1),
* the tightened sets ``X_r``, ``U_r`` (given, none, or automatic for linear models),
* the terminal weight ``Q_f`` (``lqr``: the DARE solution).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmda.models import Box, Features, Model
from cmda.scenario.experiment import (
    MAX_WEIGHT_SPREAD,
    MIN_ADAPTATION_GAIN,
    AgentSpec,
    AutoTightening,
    Experiment,
    GivenTightening,
    GovernorSettings,
    MpcSettings,
    Tightening,
)


@dataclass(frozen=True)
class NominalAgent:
    """What the coordinator knows of an agent: everything but ``W``."""

    id: str
    index: int
    model: Model
    features: Features
    X: Box
    U: Box
    x_e: np.ndarray
    u_e: np.ndarray
    w_bound: float
    x0: np.ndarray  # the scenario's initial state (the coordinator uses the reported one)
    mpc: MpcSettings
    governor: GovernorSettings
    tightening: Tightening


def nominal(spec: AgentSpec) -> NominalAgent:
    return NominalAgent(spec.id, spec.index, spec.model, spec.features, spec.X, spec.U, spec.x_e, spec.u_e,
                        spec.w_bound, spec.x0, spec.mpc, spec.governor, spec.tightening)


@dataclass(frozen=True)
class AgentDesign:
    agent: NominalAgent
    delta_phi: float
    delta_g: float
    ua_max: float
    w_prime: float
    U_prime: Box
    X_r: Box
    U_r: Box
    Qf: np.ndarray
    Q_mpc: np.ndarray
    R_mpc: np.ndarray
    Q_gov: np.ndarray
    R_gov: np.ndarray
    tightening: dict[str, Any] = field(default_factory=dict)

    @property
    def U_prime_empty(self) -> bool:
        return bool(np.any(self.U_prime.lo > self.U_prime.hi))


def ua_bound(Gamma: np.ndarray, w_bound: float, delta_phi: float) -> float:
    """Lemma 2: ``u^a_max = (sqrt(lmax/lmin) + 1) ||W||_F delta_phi``."""
    lam = np.linalg.eigvalsh(Gamma)
    return float((np.sqrt(lam[-1] / lam[0]) + 1.0) * w_bound * delta_phi)


def _grid(box: Box, n: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, n) for lo, hi in zip(box.lo, box.hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


def sample_points(box: Box, n_total: int = 4000) -> np.ndarray:
    d = box.lo.size
    per = max(2, int(round(n_total ** (1.0 / d))))
    return _grid(box, min(per, 201))


def feature_bound(features: Features, X: Box, t_max: float) -> float:
    """``max ||phi(x, t)||`` over a grid of ``X`` (corners included) and, if time-dependent, of ``t``."""
    if features.kind == "sin_t":
        return 1.0
    pts = sample_points(X)
    ts = np.linspace(0.0, max(t_max, 2 * np.pi), 200) if features.time_dependent else np.array([0.0])
    phi = features.phi.map(pts.shape[0])  # every grid point in one call (a Python loop took 0.1-0.3 s per agent)
    best = 0.0
    for t in ts:
        vals = np.asarray(phi(pts.T, float(t)), dtype=float).reshape(features.q, pts.shape[0])
        best = max(best, float(np.max(np.sqrt(np.sum(vals * vals, axis=0)))))
    return best


def input_gain_bound(model: Model, X: Box, U: Box) -> float:
    """Exact ``||B||_2`` for linear models; ``nan`` otherwise (computed over ``X x U`` by ``cmda check``,
    :func:`coordinator.bounds.model_bounds`)."""
    if model.B is not None:
        return float(np.linalg.norm(model.B, 2))
    return float("nan")


def _meaningful(exp: Experiment, a: NominalAgent, Qf: np.ndarray, delta_phi: float) -> None:
    """The ranges that need the design (cmda.scenario.experiment): ``beta Q_f`` (also the LQR one) within
    MAX_WEIGHT_SPREAD of ``R``, and an adaptive law whose gain ``delta_phi^2 / epsilon`` is not negligible."""
    r = float(np.min(np.linalg.eigvalsh(a.mpc.R)))
    top = a.mpc.beta * float(np.max(np.linalg.eigvalsh(Qf)))
    if not top <= MAX_WEIGHT_SPREAD * r:
        raise ValueError(f"mpc.beta x Qf: expected lambda_max <= {MAX_WEIGHT_SPREAD:g} x lambda_min(mpc.R) (weights "
                         f"over more than 12 decades leave the plan to rounding), got {top:.3g} vs {r:.3g}")
    if np.isfinite(delta_phi) and delta_phi > 0 and not delta_phi ** 2 / exp.epsilon >= MIN_ADAPTATION_GAIN:
        raise ValueError(f"adaptation.epsilon: expected <= delta_phi^2 / {MIN_ADAPTATION_GAIN:g} = "
                         f"{delta_phi ** 2 / MIN_ADAPTATION_GAIN:.3g} (a larger one makes the law's gain "
                         f"||phi||^2 / (epsilon + ||phi||^2) negligible: use --no-adapt), got {exp.epsilon:.3g}")


_LQR: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # (A, B, Q, R) -> (K, P): agents of one model share it


def _lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`coordinator.tightening.lqr_gain`, solved once per distinct ``(A, B, Q, R)`` (a fleet of one model
    solved the same DARE per agent: 8-20 ms each); copies, so no caller shares an array."""
    from coordinator.tightening import lqr_gain

    arrs = [np.ascontiguousarray(v, dtype=float) for v in (A, B, Q, R)]
    key = b"|".join(repr(v.shape).encode() + v.tobytes() for v in arrs)
    if key not in _LQR:
        if len(_LQR) > 256:
            _LQR.clear()
        _LQR[key] = lqr_gain(*arrs)
    K, P = _LQR[key]
    return K.copy(), P.copy()


def design_agent(exp: Experiment, spec: AgentSpec | NominalAgent) -> AgentDesign:
    a = spec if isinstance(spec, NominalAgent) else nominal(spec)
    Q_mpc, R_mpc = a.mpc.Q, a.mpc.R
    Q_gov, R_gov = a.governor.Q, a.governor.R
    delta_phi = feature_bound(a.features, a.X, exp.steps * exp.dt)
    delta_g = input_gain_bound(a.model, a.X, a.U)
    lam = np.linalg.eigvalsh(exp.Gamma)
    ua_max = ua_bound(exp.Gamma, a.w_bound, delta_phi)
    w_prime = delta_g * float(np.sqrt(lam[-1] / lam[0])) * a.w_bound * delta_phi  # nan for nonlinear models
    U_prime = Box(a.U.lo + ua_max, a.U.hi - ua_max)
    info: dict[str, Any] = {"mode": a.tightening.mode}
    if a.mpc.Qf is None:
        _, Qf = _lqr(a.model.A, a.model.B, Q_mpc, R_mpc)
    else:
        Qf = a.mpc.Qf
    _meaningful(exp, a, Qf, delta_phi)
    t = a.tightening
    if isinstance(t, GivenTightening):
        X_r, U_r = t.X_r, t.U_r
    elif isinstance(t, AutoTightening):
        from coordinator.tightening import tighten_box

        Qt = t.Q if t.Q is not None else Q_mpc
        Rt = t.R if t.R is not None else R_mpc
        K_anc, _ = _lqr(a.model.A, a.model.B, Qt, Rt)
        if np.any(U_prime.lo > U_prime.hi):  # Lemma 2 fails: nothing left to tighten
            return AgentDesign(a, delta_phi, delta_g, ua_max, w_prime, U_prime, Box(a.X.lo, a.X.hi), U_prime, Qf,
                               Q_mpc, R_mpc, Q_gov, R_gov, {**info, "empty": True, "K": K_anc.tolist()})
        res = tighten_box(a.model.A, a.model.B, K_anc, a.X.lo, a.X.hi, U_prime.lo, U_prime.hi,
                          ball_radius=w_prime, alpha=t.alpha)
        X_r, U_r = Box(res.x_lo, res.x_hi), Box(res.u_lo, res.u_hi)
        info.update(K=K_anc.tolist(), terms=res.terms, alpha=res.alpha, max_relative_error=res.max_relative_error,
                    z_x=np.asarray(res.z_x).tolist(), z_u=np.asarray(res.z_u).tolist(), empty=bool(res.empty))
    else:  # none: X_r = X, U_r = U'
        X_r, U_r = a.X, U_prime
    return AgentDesign(a, delta_phi, delta_g, ua_max, w_prime, U_prime, X_r, U_r, Qf, Q_mpc, R_mpc, Q_gov, R_gov, info)


def design_all(exp: Experiment) -> dict[str, AgentDesign]:
    """Every agent's design, from nominal information only (computed once per process)."""
    return {a.id: design_agent(exp, nominal(a)) for a in exp.agents}
