"""The adaptive law for a non-input-affine ``F`` (issue #9): ``u~ = g(x, u^m_eff)^+ (x+ - F(x, u^m_eff))``.

Models: the CSTR's RK4 map (``F`` not affine in ``u``) and a random smooth plug-in map. Properties:
the update is exactly zero at ``K = -W`` (saturated or not, adaptive component applied or not);
the innovation is ``C u~`` with ``C = g^+ gbar`` (``gbar`` the secant of ``F`` in ``u``) and ``V_a``
does not increase whenever :func:`agent.adaptive.secant_condition` is ``>= 0`` (Lemma 1's
condition for this ``F``; for ``m = 1`` it is also necessary); the linear law is bit-identical
to ``u^a + B^+ (x+ - F(x, u))``.
"""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agent import adaptive
from agent.core import AgentParams, AgentState, step
from agent.plant import plant_step
from cmda import models as M
from cmda.models import Box

CSTR = M.cstr_model(0.5, 4)
SIN = M.sin_t_features(2)
U01 = Box(np.array([0.0]), np.array([2.0]))


def cstr_params(W: float, eps: float = 0.1, Gamma: float = 1.5, U: Box = U01) -> AgentParams:
    return AgentParams(CSTR, SIN, np.array([[W]]), U, np.array([[Gamma]]), eps, 0.5)


def plugin_params(coef: dict, W: float, eps: float, Gamma: float) -> AgentParams:
    model = M.plugin_model("plugin_nonaffine:smooth_map", 2, 1, 0.1, coef)
    feats = M.sin_t_features(2)
    return AgentParams(model, feats, np.array([[W]]), Box(np.array([-3.0]), np.array([3.0])), np.array([[Gamma]]),
                       eps, 0.1)


@st.composite
def plugin_coef(draw):
    f = st.floats(-1.0, 1.0)
    return {"dt": 0.1, "M": [[draw(f), draw(f)], [draw(f), draw(f)]],
            "b": [draw(st.floats(0.5, 2.0)), draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3))],
            "c": draw(st.floats(-0.4, 0.4)), "e": draw(st.floats(-0.5, 0.5))}


# in the part of X where the 4-substep RK4 map is accurate (cmda check, issue #9 item 5)
CSTR_X = hnp.arrays(np.float64, (2,), elements=st.floats(0.05, 1.0)).map(lambda v: np.array([v[0], 0.3 + 0.5 * v[1]]))


@given(x=CSTR_X, u_m=st.floats(-3.0, 5.0), W=st.floats(-2.0, 2.0), k=st.integers(0, 2000),
       apply=st.booleans())
@settings(max_examples=200, deadline=None)
def test_cstr_update_is_exactly_zero_at_K_minus_W(x, u_m, W, k, apply):
    p = cstr_params(W)
    K = np.array([[-W]])
    s1, _ = step(p, AgentState(k, x, K), np.array([u_m]), apply_adaptive=apply)
    assert np.array_equal(s1.K, K)  # bit for bit, also saturated (u_m far outside U) and under fallback zero


@given(coef=plugin_coef(), x=hnp.arrays(np.float64, (2,), elements=st.floats(-2, 2)), u_m=st.floats(-5, 5),
       W=st.floats(-2, 2), k=st.integers(0, 500), apply=st.booleans())
@settings(max_examples=100, deadline=None)
def test_plugin_update_is_exactly_zero_at_K_minus_W(coef, x, u_m, W, k, apply):
    p = plugin_params(coef, W, 0.1, 1.5)
    K = np.array([[-W]])
    s1, _ = step(p, AgentState(k, x, K), np.array([u_m]), apply_adaptive=apply)
    assert np.array_equal(s1.K, K)


def _secant_gain(p: AgentParams, x, u_m_eff, u_tilde):
    """``C = g(x, v)^+ (F(x, v + u~) - F(x, v)) / u~`` (m = 1: the innovation is exactly ``C u~``)."""
    g = p.model.input_jacobian(x, u_m_eff)
    dF = p.model.step(x, u_m_eff + u_tilde) - p.model.step(x, u_m_eff)
    return float((np.linalg.pinv(g) @ dF)[0]) / float(u_tilde[0])


def _check_Va(p: AgentParams, x, u_m, K, k, apply):
    s1, out = step(p, AgentState(k, x, K), np.array([u_m]), apply_adaptive=apply)
    phi = out.phi
    ut = (K + p.W) @ phi
    assume(abs(ut[0]) > 1e-6)
    v_eff = out.u - K @ phi
    C = _secant_gain(p, x, v_eff, ut)
    cond = adaptive.secant_condition(np.array([[C]]), p.Gamma, phi, p.epsilon)
    Gi = p.Gamma_inv
    v0, v1 = adaptive.lyapunov(K, p.W, Gi), adaptive.lyapunov(s1.K, p.W, Gi)
    # the innovation the agent used is C u~ (to rounding)
    u_est = -(s1.K - K)[0, 0] * (p.epsilon + phi @ phi) / (p.Gamma[0, 0] * phi[0]) if abs(phi[0]) > 1e-8 else None
    if u_est is not None:
        assert abs(u_est - C * ut[0]) <= 1e-7 * (1 + abs(ut[0]))
    tol = 1e-10 * (1 + v0)
    if cond >= 1e-9:
        assert v1 <= v0 + tol
    elif cond <= -1e-6:
        assert v1 > v0 - tol  # m = 1: the condition is also necessary
    return cond


@given(x=CSTR_X, u_m=st.floats(-1.0, 3.0), W=st.floats(-2.0, 2.0), K=st.floats(-4.0, 4.0),
       k=st.integers(0, 2000), apply=st.booleans())
@settings(max_examples=300, deadline=None)
def test_cstr_Va_non_increasing_under_lemma1_condition(x, u_m, W, K, k, apply):
    _check_Va(cstr_params(W), x, u_m, np.array([[K]]), k, apply)


@given(coef=plugin_coef(), x=hnp.arrays(np.float64, (2,), elements=st.floats(-2, 2)), u_m=st.floats(-5, 5),
       W=st.floats(-2, 2), K=st.floats(-4, 4), eps=st.floats(1e-3, 2.0), Gamma=st.floats(0.1, 1.99),
       k=st.integers(0, 500), apply=st.booleans())
@settings(max_examples=150, deadline=None)
def test_plugin_Va_non_increasing_under_lemma1_condition(coef, x, u_m, W, K, eps, Gamma, k, apply):
    _check_Va(plugin_params(coef, W, eps, Gamma), x, u_m, np.array([[K]]), k, apply)


def test_plugin_condition_can_fail_and_then_Va_increases():
    """Sharpness: a strongly non-affine F (3 sin u dominates) gives a negative secant gain and V_a grows.

    ``g(v) = 0.5 + 3 cos v > 0`` at ``v = 1.6`` but the secant over ``[1.6, 1.6 + 2]`` is negative.
    """
    coef = {"dt": 0.1, "M": [[0.0, 0.0], [0.0, 0.0]], "b": [0.5, 0.0, 0.0], "c": 3.0, "e": 0.0}
    p = plugin_params(coef, 2.0, 0.1, 1.5)
    x, K, k = np.array([0.0, 0.0]), np.array([[0.0]]), 16  # t = 1.6: u~ = 2 sin 1.6 ~ 2
    s1, out = step(p, AgentState(k, x, K), np.array([1.6]))
    C = _secant_gain(p, x, out.u - K @ out.phi, (K + p.W) @ out.phi)
    assert adaptive.secant_condition(np.array([[C]]), p.Gamma, out.phi, p.epsilon) < 0
    Gi = p.Gamma_inv
    assert adaptive.lyapunov(s1.K, p.W, Gi) > adaptive.lyapunov(K, p.W, Gi)


def _old_law(p: AgentParams, s: AgentState, u_m: np.ndarray, apply: bool = True):
    """The previous release's law: ``u^a + g(x, u)^+ (x+ - F(x, u))``."""
    phi = p.features(s.x, s.step * p.dt)
    u = p.U.clip(u_m + (s.K @ phi if apply else 0.0))
    x_next = plant_step(p.model, p.features, p.W, s.x, u, s.step * p.dt)
    ut = s.K @ phi + np.linalg.pinv(p.model.input_jacobian(s.x, u)) @ (x_next - p.model.step(s.x, u))
    return adaptive.weight_update(s.K, phi, ut, p.Gamma, p.epsilon)


A_WR = np.array([[1.0, 0.05], [0.0, 1.0]])
B_WR = np.array([[0.0], [0.05]])
WR_PARAMS = AgentParams(M.linear_model(A_WR, B_WR, 0.05),
                        M.wingrock_features(M.wingrock_threshold(np.array([-30.0, -15.0]), np.array([30.0, 15.0]),
                                                                 1.0)),
                        np.array([[0.7070, 2.7520, -0.3120, 0.0475, 0.1075]]), Box(np.array([-60.0]), np.array([60.0])),
                        np.array([[1.5]]), 1.0, 0.05)


@given(x=hnp.arrays(np.float64, (2,), elements=st.floats(-30, 30)), u_m=st.floats(-200, 200),
       K=hnp.arrays(np.float64, (1, 5), elements=st.floats(-5, 5)), k=st.integers(0, 1000), apply=st.booleans())
@settings(max_examples=200, deadline=None)
def test_linear_law_is_bit_identical_to_previous_release(x, u_m, K, k, apply):
    p = WR_PARAMS
    s = AgentState(k, x, K)
    s1, _ = step(p, s, np.array([u_m]), apply_adaptive=apply)
    assert np.array_equal(s1.K, _old_law(p, s, np.array([u_m]), apply))


def test_old_law_is_not_a_fixed_point_for_the_cstr():
    """Regression for the bug: at K = -W the previous law moves K by O(w^2) (W = 2, u^a = -2 sin t)."""
    p = cstr_params(2.0)
    x = np.array([0.2632, 0.6519])
    worst = 0.0
    for k in range(13):  # t = 0 .. 6 s, sin t over a period
        s = AgentState(k, x, np.array([[-2.0]]))
        worst = max(worst, abs(float(_old_law(p, s, np.array([0.7583]))[0, 0]) + 2.0))
        assert np.array_equal(step(p, s, np.array([0.7583]))[0].K, s.K)
    assert worst > 1e-3
