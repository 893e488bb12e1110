"""Tests for agent.adaptive: the weight update law (paper eq. weight_update), Lemma 1 and Lemma 2.

The plant used for the properties is linear, ``x+ = F(x, u) + B W phi`` with ``B`` of full
column rank, so that the innovation ``B^+ (x+ - F(x, u))`` plus ``u^a = K phi`` is exactly
``u~ = (K + W) phi`` and the appendix's analysis applies verbatim (the non-affine case:
test_adaptive_nonaffine.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agent import adaptive
from coordinator.design import ua_bound

FLOATS = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def spd(draw, m: int, lam_lo: float = 0.05, lam_hi: float = 1.99):
    """A random symmetric positive definite m x m matrix (m <= 2) with eigenvalues in [lam_lo, lam_hi]."""
    lam = np.array(draw(st.lists(st.floats(lam_lo, lam_hi), min_size=m, max_size=m)))
    if m == 1:
        return np.diag(lam)
    a = draw(st.floats(0.0, np.pi))
    V = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    G = V @ np.diag(lam) @ V.T
    return 0.5 * (G + G.T)


@st.composite
def full_column_rank(draw, m: int):
    d = draw(st.integers(m, 4))
    B = draw(hnp.arrays(np.float64, (d, m), elements=st.floats(-3, 3)))
    assume(np.linalg.svd(B, compute_uv=False)[-1] > 1e-2)
    return B


@st.composite
def problem(draw):
    m = draw(st.integers(1, 2))
    q = draw(st.integers(1, 5))
    W = draw(hnp.arrays(np.float64, (m, q), elements=FLOATS))
    K = draw(hnp.arrays(np.float64, (m, q), elements=FLOATS))
    phi = draw(hnp.arrays(np.float64, (q,), elements=FLOATS))
    Gamma = draw(spd(m))
    eps = draw(st.floats(1e-3, 10.0))
    B = draw(full_column_rank(m))
    x_pred = draw(hnp.arrays(np.float64, (B.shape[0],), elements=FLOATS))
    return W, K, phi, Gamma, eps, B, x_pred


def one_step(K, W, phi, Gamma, eps, B, x_pred):
    """The agent's update with a measured next state that carries exactly ``B W phi``."""
    x_next = x_pred + B @ (W @ phi)
    u_tilde = adaptive.innovation_affine(K @ phi, B, x_next, x_pred)
    return adaptive.weight_update(K, phi, u_tilde, Gamma, eps), u_tilde


# --------------------------------------------------------------------------- innovation


@given(problem())
@settings(max_examples=60, deadline=None)
def test_innovation_is_the_true_u_tilde_for_full_column_rank_g(prob):
    W, K, phi, Gamma, eps, B, x_pred = prob
    _, u_tilde = one_step(K, W, phi, Gamma, eps, B, x_pred)
    np.testing.assert_allclose(u_tilde, (K + W) @ phi, atol=1e-8 * (1 + np.abs((K + W) @ phi).max()))


# --------------------------------------------------------------------------- Lemma 1: V_a non-increasing


@given(problem())
@settings(max_examples=150, deadline=None)
def test_weight_update_never_increases_Va(prob):
    """Delta V_a <= -u~'(2I - Gamma)u~ / (eps + ||phi||^2) <= 0 (appendix, proof of Lemma 1)."""
    W, K, phi, Gamma, eps, B, x_pred = prob
    Gi = np.linalg.inv(Gamma)
    K1, u_tilde = one_step(K, W, phi, Gamma, eps, B, x_pred)
    v0 = adaptive.lyapunov(K, W, Gi)
    v1 = adaptive.lyapunov(K1, W, Gi)
    ut = (K + W) @ phi
    bound = -float(ut @ (2 * np.eye(len(ut)) - Gamma) @ ut) / (eps + float(phi @ phi))
    tol = 1e-9 * (1.0 + v0)
    assert v1 <= v0 + tol
    assert v1 - v0 <= bound + tol


@given(problem())
@settings(max_examples=30, deadline=None)
def test_lyapunov_matches_definition(prob):
    W, K, _, Gamma, *_ = prob
    Gi = np.linalg.inv(Gamma)
    Kt = K + W
    expected = sum(float(Kt[:, j] @ Gi @ Kt[:, j]) for j in range(Kt.shape[1]))
    assert adaptive.lyapunov(K, W, Gi) == pytest.approx(expected, rel=1e-10, abs=1e-12)
    assert adaptive.lyapunov(-W, W, Gi) == 0.0


# --------------------------------------------------------------------------- Lemma 2: bounds over long runs


@st.composite
def long_run(draw):
    m = draw(st.integers(1, 2))
    q = draw(st.integers(1, 5))
    W = draw(hnp.arrays(np.float64, (m, q), elements=FLOATS))
    Gamma = draw(spd(m, 0.02, 1.999))
    eps = draw(st.floats(1e-3, 5.0))
    B = draw(full_column_rank(m))
    seed = draw(st.integers(0, 2**32 - 1))
    scale = draw(st.floats(0.01, 100.0))
    return W, Gamma, eps, B, seed, scale


@given(long_run())
@settings(max_examples=30, deadline=None)
def test_lemma2_weight_error_and_adaptive_input_bounded_from_K0_zero(run):
    W, Gamma, eps, B, seed, scale = run
    rng = np.random.default_rng(seed)
    m, q = W.shape
    lam = np.linalg.eigvalsh(Gamma)
    kt_bound = np.sqrt(lam[-1] / lam[0]) * np.linalg.norm(W)
    Gi = np.linalg.inv(Gamma)
    K = np.zeros((m, q))
    phis = scale * rng.standard_normal((300, q)) * rng.choice([0.0, 1.0, 10.0], size=(300, 1))
    delta_phi = float(np.max(np.linalg.norm(phis, axis=1)))
    ua_max = ua_bound(Gamma, float(np.linalg.norm(W)), delta_phi)
    v_prev = adaptive.lyapunov(K, W, Gi)
    for phi in phis:
        x_pred = rng.standard_normal(B.shape[0])
        u_a = K @ phi
        assert np.linalg.norm(u_a) <= ua_max * (1 + 1e-9) + 1e-12
        K, _ = one_step(K, W, phi, Gamma, eps, B, x_pred)
        assert np.linalg.norm(K + W) <= kt_bound * (1 + 1e-9) + 1e-12
        v = adaptive.lyapunov(K, W, Gi)
        assert v <= v_prev * (1 + 1e-9) + 1e-12
        v_prev = v


def test_lemma1_u_tilde_converges_for_persistent_features():
    """``||u~_t|| -> 0`` (Lemma 1) on a long run with bounded features."""
    rng = np.random.default_rng(3)
    W = np.array([[0.7, 2.75, -0.31, 0.05, 0.11]])
    B = np.array([[0.0], [0.05]])
    Gamma = np.array([[1.5]])
    K = np.zeros_like(W)
    errs = []
    for t in range(3000):
        phi = np.clip(rng.standard_normal(5) * 3, -2, 2)
        errs.append(float(np.linalg.norm((K + W) @ phi)))
        K, _ = one_step(K, W, phi, Gamma, 1.0, B, rng.standard_normal(2))
    assert max(errs[-100:]) < 1e-6 * max(errs[:10])


# --------------------------------------------------------------------------- g = 0


def test_K_is_held_when_g_is_zero():
    K = np.array([[1.0, -2.0, 3.0]])
    phi = np.array([0.5, 1.0, -1.0])
    g = np.zeros((2, 1))
    assert adaptive.innovation_affine(K @ phi, g, np.array([5.0, 6.0]), np.array([1.0, 1.0])) is None
    u_tilde = adaptive.innovation(g, np.array([5.0, 6.0]), np.array([1.0, 1.0]))
    assert u_tilde is None
    K1 = adaptive.weight_update(K, phi, u_tilde, np.array([[1.5]]), 0.1)
    np.testing.assert_array_equal(K1, K)


def test_nonzero_g_does_update():
    K = np.zeros((1, 2))
    phi = np.array([1.0, 2.0])
    g = np.array([[0.0], [0.5]])
    u_tilde = adaptive.innovation(g, np.array([0.0, 1.0]), np.zeros(2))
    np.testing.assert_allclose(u_tilde, [2.0])
    K1 = adaptive.weight_update(K, phi, u_tilde, np.array([[1.5]]), 0.1)
    # K1 = K - Gamma u~ phi' / (eps + ||phi||^2) = -1.5 * 2 * [1, 2] / 5.1
    np.testing.assert_allclose(K1, -3.0 * np.array([[1.0, 2.0]]) / 5.1)


# --------------------------------------------------------------------------- the condition lambda_max < 2


def test_Va_increases_for_lambda_max_above_two_explicit_example():
    """m = q = 1, Gamma = 3, eps = 0.01, phi = 1, K = 0, W = 1.

    K~+ = 1 - 3 / 1.01 = -1.9703, so V_a goes from 1/3 to 1.294: the update overshoots.
    """
    Gamma = np.array([[3.0]])
    W = np.array([[1.0]])
    K = np.zeros((1, 1))
    phi = np.array([1.0])
    B = np.array([[1.0]])
    K1, _ = one_step(K, W, phi, Gamma, 0.01, B, np.zeros(1))
    Gi = np.linalg.inv(Gamma)
    v0, v1 = adaptive.lyapunov(K, W, Gi), adaptive.lyapunov(K1, W, Gi)
    assert v0 == pytest.approx(1 / 3)
    assert v1 == pytest.approx((1 - 3 / 1.01) ** 2 / 3)
    assert v1 > 3.8 * v0


@pytest.mark.parametrize("lam_max", [2.01, 2.5, 4.0])
def test_Va_can_increase_for_any_lambda_max_above_two(lam_max):
    """With ``c = ||phi||^2/(eps+||phi||^2)``, Delta V_a = u~'(c Gamma - 2I)u~/(eps+||phi||^2): pick
    ``u~`` along the top eigenvector of Gamma and ``||phi||`` large enough that ``c lam_max > 2``."""
    V = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    Gamma = V @ np.diag([0.5, lam_max]) @ V.T
    eps = 1.0
    c_needed = 2.0 / lam_max
    phi_sq = 4 * eps * c_needed / (1 - c_needed)  # c = phi_sq / (eps + phi_sq) > c_needed
    phi = np.array([np.sqrt(phi_sq), 0.0])
    v_top = V[:, 1]
    W = np.outer(v_top, phi) / phi_sq  # W phi = v_top, K = 0
    K = np.zeros_like(W)
    K1, _ = one_step(K, W, phi, Gamma, eps, np.eye(2), np.zeros(2))
    Gi = np.linalg.inv(Gamma)
    assert adaptive.lyapunov(K1, W, Gi) > adaptive.lyapunov(K, W, Gi) * (1 + 1e-6)


@given(problem())
@settings(max_examples=40, deadline=None)
def test_Va_non_increasing_at_the_boundary_lambda_max_two(prob):
    """At ``lambda_max = 2`` exactly the one-step decrease still holds because ``c < 1`` (eps > 0):
    the condition ``lambda_max < 2`` is sufficient, its violation needs ``lambda_max > 2``."""
    W, K, phi, _, eps, B, x_pred = prob
    m = W.shape[0]
    Gamma = 2.0 * np.eye(m)
    Gi = np.linalg.inv(Gamma)
    K1, _ = one_step(K, W, phi, Gamma, eps, B, x_pred)
    v0 = adaptive.lyapunov(K, W, Gi)
    assert adaptive.lyapunov(K1, W, Gi) <= v0 + 1e-9 * (1 + v0)
