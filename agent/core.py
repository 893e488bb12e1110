"""The agent's numeric core: ``step(params, state, u_m) -> (state, output)``. Pure, no I/O."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent import adaptive
from agent.plant import plant_step
from cmda.models import Box, Features, Model


@dataclass(frozen=True)
class AgentParams:
    model: Model
    features: Features
    W: np.ndarray          # ground truth, plant only
    U: Box
    Gamma: np.ndarray
    epsilon: float
    dt: float
    adapt: bool = True

    @property
    def Gamma_inv(self) -> np.ndarray:
        return np.linalg.inv(self.Gamma)


@dataclass(frozen=True)
class AgentState:
    step: int
    x: np.ndarray
    K: np.ndarray


@dataclass(frozen=True)
class StepOutput:
    phi: np.ndarray
    u_a: np.ndarray      # adaptive component K_t phi(x_t) (0 in baseline)
    u_m: np.ndarray      # MPC component applied
    u: np.ndarray        # total applied input, saturated to U
    saturated: bool
    x_next: np.ndarray
    K_next: np.ndarray


def initial_state(x0: np.ndarray, m: int, q: int) -> AgentState:
    return AgentState(0, np.asarray(x0, float).copy(), np.zeros((m, q)))


def adaptive_component(p: AgentParams, s: AgentState) -> tuple[np.ndarray, np.ndarray]:
    phi = p.features(s.x, s.step * p.dt)
    if not p.adapt:
        return phi, np.zeros(p.model.m)
    return phi, s.K @ phi


def step(p: AgentParams, s: AgentState, u_m: np.ndarray, apply_adaptive: bool = True) -> tuple[AgentState, StepOutput]:
    """Apply ``u = sat_U(u^m + u^a)``, integrate the true plant, update ``K``.

    The innovation is ``g(x_t, u^m_eff)^+ (x_{t+1} - F(x_t, u^m_eff))`` with ``u^m_eff = u - K_t phi(x_t)``
    (agent/adaptive.py): exactly zero at ``K = -W`` for any ``F``, saturated or not, applied or not.
    """
    t = s.step * p.dt
    phi, u_a = adaptive_component(p, s)
    u_raw = u_m + (u_a if apply_adaptive else 0.0)
    u = p.U.clip(u_raw)
    saturated = bool(np.any(np.abs(u - u_raw) > 1e-12))
    x_next = plant_step(p.model, p.features, p.W, s.x, u, t)
    K_next = s.K
    if p.adapt:
        u_a_t = s.K @ phi  # K_t phi(x_t), also when it was not applied (fallback zero)
        if p.model.B_full_column_rank:
            # g = B constant, B^+ B = I: g^+ (x+ - F(x, u - u^a)) = u^a + B^+ (x+ - F(x, u)), the previous
            # release's expression (kept for bit identity)
            u_tilde = adaptive.innovation_affine(u_a_t, p.model.B, x_next, p.model.step(s.x, u))
        else:
            u_m_eff = u - u_a_t  # the nominal part actually applied (saturation, fallback)
            u_tilde = adaptive.innovation(p.model.input_jacobian(s.x, u_m_eff), x_next,
                                          p.model.step(s.x, u_m_eff))
        K_next = adaptive.weight_update(s.K, phi, u_tilde, p.Gamma, p.epsilon)
    out = StepOutput(phi, u_a, np.asarray(u_m, float), u, saturated, x_next, K_next)
    return AgentState(s.step + 1, x_next, K_next), out


# --------------------------------------------------------------------------- many agents at once


def batch_key(p: AgentParams) -> tuple | None:
    """Agents with equal keys step in one vectorized call (:func:`step_batch`); None: this agent steps alone
    (a nonlinear model, a rank-deficient ``B``, features without a batched form)."""
    m = p.model
    if m.A is None or not m.B_full_column_rank or not p.features.batched:
        return None
    return (id(m), id(p.features), p.U.lo.tobytes(), p.U.hi.tobytes(), np.asarray(p.Gamma).tobytes(),
            float(p.epsilon), float(p.dt), bool(p.adapt))


def step_batch(ps: list[AgentParams], ss: list[AgentState], u_m: np.ndarray,
               apply_adaptive: np.ndarray) -> list[tuple[AgentState, StepOutput]]:
    """:func:`step` of ``n`` agents, vectorized over stacked states when they share a :func:`batch_key`
    (the same numbers as :func:`step` per agent up to rounding: sums are taken in another order), else
    agent by agent. ``u_m``: ``n x m``; ``apply_adaptive``: ``n`` booleans. Pure."""
    n = len(ps)
    keys = {batch_key(p) for p in ps}
    if n == 0:
        return []
    if n == 1 or len(keys) != 1 or None in keys:
        return [step(p, s, u, bool(a)) for p, s, u, a in zip(ps, ss, u_m, apply_adaptive)]
    p0 = ps[0]
    A, B = p0.model.A, p0.model.B
    X = np.stack([s.x for s in ss])                       # n x d
    K = np.stack([s.K for s in ss])                       # n x m x q
    W = np.stack([p.W for p in ps])                       # n x m x q
    steps = np.array([s.step for s in ss])
    phi = p0.features.batch(X, steps * p0.dt)             # n x q
    u_a = np.einsum("nmq,nq->nm", K, phi) if p0.adapt else np.zeros((n, p0.model.m))
    u_m = np.asarray(u_m, float).reshape(n, p0.model.m)
    u_raw = u_m + np.where(np.asarray(apply_adaptive, bool)[:, None], u_a, 0.0)
    u = np.clip(u_raw, p0.U.lo, p0.U.hi)
    saturated = np.any(np.abs(u - u_raw) > 1e-12, axis=1)
    x_next = X @ A.T + (u + np.einsum("nmq,nq->nm", W, phi)) @ B.T
    K_next = K
    if p0.adapt and float(np.max(np.abs(B))) > adaptive.G_ZERO:
        u_a_t = np.einsum("nmq,nq->nm", K, phi)           # K_t phi(x_t), also when it was not applied
        u_tilde = u_a_t + (x_next - (X @ A.T + u @ B.T)) @ np.linalg.pinv(B).T   # innovation_affine
        gain = 1.0 / (p0.epsilon + np.einsum("nq,nq->n", phi, phi))
        K_next = K - np.einsum("mk,nk,nq->nmq", np.asarray(p0.Gamma, float), u_tilde, phi) * gain[:, None, None]
    out = []
    for i, s in enumerate(ss):
        o = StepOutput(phi[i], u_a[i], u_m[i].copy(), u[i], bool(saturated[i]), x_next[i], K_next[i])
        out.append((AgentState(s.step + 1, x_next[i], K_next[i]), o))
    return out
