"""Tests for agent.core.step (saturation, exact innovation, baseline) and agent.buffer.select."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agent import adaptive
from agent.core import AgentParams, AgentState, initial_state, step
from cmda import models as M
from cmda.models import Box

A_WR = np.array([[1.0, 0.05], [0.0, 1.0]])
B_WR = np.array([[0.0], [0.05]])
W_WR = np.array([[0.7070, 2.7520, -0.3120, 0.0475, 0.1075]])
X_LO, X_HI = np.array([-30.0, -15.0]), np.array([30.0, 15.0])


def wingrock_params(adapt: bool = True, U=(-60.0, 60.0), Gamma=1.5, eps=1.0) -> AgentParams:
    model = M.linear_model(A_WR, B_WR, 0.05)
    feats = M.wingrock_features(M.wingrock_threshold(X_LO, X_HI, 1.0))
    return AgentParams(model, feats, W_WR, Box(np.array([U[0]]), np.array([U[1]])), np.array([[Gamma]]), eps, 0.05,
                       adapt=adapt)


def two_input_params() -> AgentParams:
    """d = 3, m = 2, q = 3, time-dependent features, Gamma non-diagonal."""
    A = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 0.95]])
    B = np.array([[0.0, 0.1], [0.2, 0.0], [0.1, 0.3]])
    model = M.linear_model(A, B, 0.1)
    x = ca.SX.sym("x", 3)
    t = ca.SX.sym("t")
    phi = ca.Function("phi", [x, t], [ca.vertcat(x[0], ca.sin(x[1]), ca.cos(t))])
    feats = M.Features("test", 3, 3, phi, True, _np=lambda x, t: np.array([x[0], np.sin(x[1]), np.cos(t)]))
    W = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, -1.5]])
    Gamma = np.array([[1.2, 0.3], [0.3, 0.8]])
    return AgentParams(model, feats, W, Box(np.array([-2.0, -1.0]), np.array([2.0, 3.0])), Gamma, 0.5, 0.1)


VEC = lambda n, lo=-100.0, hi=100.0: hnp.arrays(np.float64, (n,), elements=st.floats(lo, hi))  # noqa: E731


def _outside_margin(u_raw: np.ndarray, U: Box) -> float:
    """Signed distance to the box boundary per component (for keeping hypothesis off the boundary)."""
    return float(np.min(np.minimum(np.abs(u_raw - U.lo), np.abs(u_raw - U.hi))))


# --------------------------------------------------------------------------- core.step


@given(x=VEC(2, -30, 30), u_m=VEC(1, -200, 200), K=hnp.arrays(np.float64, (1, 5), elements=st.floats(-5, 5)),
       k=st.integers(0, 1000))
@settings(max_examples=150, deadline=None)
def test_step_input_inside_U_saturation_flag_and_exact_innovation(x, u_m, K, k):
    p = wingrock_params()
    s = AgentState(k, x, K)
    phi = p.features(x, k * p.dt)
    u_raw = u_m + K @ phi
    assume(_outside_margin(u_raw, p.U) > 1e-9)
    s1, out = step(p, s, u_m)

    assert p.U.contains(out.u)
    clipped = bool(np.any(u_raw < p.U.lo) or np.any(u_raw > p.U.hi))
    assert out.saturated == clipped
    if not clipped:
        np.testing.assert_allclose(out.u, u_raw, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.u_a, K @ phi)
    np.testing.assert_array_equal(out.phi, phi)
    # true plant: x+ = A x + B (u + W phi)
    np.testing.assert_allclose(out.x_next, A_WR @ x + B_WR @ (out.u + W_WR @ phi), atol=1e-12)
    np.testing.assert_array_equal(s1.x, out.x_next)
    assert s1.step == k + 1
    # the update uses the exact u~ = (K + W) phi, saturated or not
    expected_K = K - p.Gamma @ np.outer((K + W_WR) @ phi, phi) / (p.epsilon + phi @ phi)
    np.testing.assert_allclose(out.K_next, expected_K, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(s1.K, out.K_next)
    # hence V_a never increases, also when the input saturates
    Gi = p.Gamma_inv
    v0 = adaptive.lyapunov(K, W_WR, Gi)
    assert adaptive.lyapunov(out.K_next, W_WR, Gi) <= v0 + 1e-9 * (1 + v0)


@given(x=VEC(3, -3, 3), u_m=VEC(2, -10, 10), K=hnp.arrays(np.float64, (2, 3), elements=st.floats(-5, 5)),
       k=st.integers(0, 100))
@settings(max_examples=80, deadline=None)
def test_step_two_inputs_saturation_and_Va(x, u_m, K, k):
    p = two_input_params()
    phi = p.features(x, k * p.dt)
    u_raw = u_m + K @ phi
    assume(_outside_margin(u_raw, p.U) > 1e-9)
    s1, out = step(p, AgentState(k, x, K), u_m)
    assert p.U.contains(out.u)
    assert out.saturated == bool(np.any(u_raw < p.U.lo) or np.any(u_raw > p.U.hi))
    np.testing.assert_allclose(out.u, np.clip(u_raw, p.U.lo, p.U.hi), atol=1e-12)
    Gi = p.Gamma_inv
    v0 = adaptive.lyapunov(K, p.W, Gi)
    ut = (K + p.W) @ phi
    decrease = float(ut @ (2 * np.eye(2) - p.Gamma) @ ut) / (p.epsilon + phi @ phi)
    assert adaptive.lyapunov(out.K_next, p.W, Gi) - v0 <= -decrease + 1e-9 * (1 + v0)


def test_step_saturated_run_keeps_Va_monotone_and_bounded():
    """A long closed loop whose input is saturated most of the time (tiny U)."""
    p = wingrock_params(U=(-0.5, 0.5))
    s = initial_state(np.array([-10.0, 6.0]), 1, 5)
    Gi = p.Gamma_inv
    v = adaptive.lyapunov(s.K, W_WR, Gi)
    n_sat = 0
    lam = np.linalg.eigvalsh(p.Gamma)
    for _ in range(400):
        s, out = step(p, s, np.array([-5.0 * s.x[1]]))
        n_sat += out.saturated
        v1 = adaptive.lyapunov(s.K, W_WR, Gi)
        assert v1 <= v + 1e-9 * (1 + v)
        assert np.linalg.norm(s.K + W_WR) <= np.sqrt(lam[-1] / lam[0]) * np.linalg.norm(W_WR) * (1 + 1e-9)
        v = v1
    assert n_sat > 200


def test_baseline_keeps_K_zero_and_no_adaptive_component():
    p = wingrock_params(adapt=False)
    s = initial_state(np.array([-10.0, 6.0]), 1, 5)
    for k in range(50):
        u_m = np.array([-3.0 * s.x[0] - 4.0 * s.x[1]])
        x = s.x
        s, out = step(p, s, u_m)
        np.testing.assert_array_equal(out.u_a, np.zeros(1))
        np.testing.assert_array_equal(out.K_next, np.zeros((1, 5)))
        np.testing.assert_array_equal(s.K, np.zeros((1, 5)))
        np.testing.assert_allclose(out.u, np.clip(u_m, -60, 60))
        np.testing.assert_allclose(s.x, A_WR @ x + B_WR @ (out.u + W_WR @ out.phi))


def test_step_without_applying_the_adaptive_component_still_learns_exactly():
    """Fallback ``zero``: u^a is not applied, the innovation is still (K + W) phi."""
    p = wingrock_params()
    K = np.array([[0.5, -1.0, 0.01, 0.0, 0.001]])
    x = np.array([3.0, -2.0])
    s1, out = step(p, AgentState(7, x, K), np.array([1.0]), apply_adaptive=False)
    np.testing.assert_allclose(out.u, [1.0])
    phi = out.phi
    np.testing.assert_allclose(out.x_next, A_WR @ x + B_WR @ (np.array([1.0]) + W_WR @ phi))
    expected_K = K - 1.5 * np.outer((K + W_WR) @ phi, phi) / (1.0 + phi @ phi)
    np.testing.assert_allclose(out.K_next, expected_K, rtol=1e-10, atol=1e-12)


def test_step_holds_K_when_input_gain_is_zero():
    model = M.linear_model(A_WR, np.zeros((2, 1)), 0.05)
    base = wingrock_params()
    p = AgentParams(model, base.features, W_WR, base.U, base.Gamma, base.epsilon, base.dt)
    K = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    s1, out = step(p, AgentState(0, np.array([1.0, 1.0]), K), np.array([0.0]))
    np.testing.assert_array_equal(s1.K, K)


def test_features_are_evaluated_at_step_times_dt():
    p = two_input_params()
    x = np.array([0.3, 0.2, 0.1])
    _, out = step(p, AgentState(13, x, np.zeros((2, 3))), np.zeros(2))
    assert out.phi[2] == pytest.approx(np.cos(13 * 0.1))
