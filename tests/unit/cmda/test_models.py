"""Tests for cmda.models: built-in models and features, RK4, Jacobians, plug-ins."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cmda import models as M

HERE = Path(__file__).parent
CSTR_XE = np.array([0.2632, 0.6519])
CSTR_UE = np.array([0.7583])


# --------------------------------------------------------------------------- CSTR


def test_cstr_equilibrium():
    m = M.cstr_model(0.5)
    assert (m.kind, m.d, m.m, m.dt, m.linear) == ("cstr", 2, 1, 0.5, False)
    np.testing.assert_allclose(m.step(CSTR_XE, CSTR_UE), CSTR_XE, atol=1e-4)


def test_cstr_ode_right_hand_side():
    """The ODE of paper eq. (cont-dynamics), evaluated by hand at one point."""
    t1, t2, t3, t4, t5, t6 = M.CSTR_THETA
    y, z, u = 0.4, 0.7, 1.2
    r = t2 * y * np.exp(t3 / z)
    expected = [t1 * (1 - y) - r, t1 * (t4 - z) + r - t5 * (z - t6) * u]
    got = np.array(ca.DM(M.cstr_ode()(ca.DM([y, z]), ca.DM([u])))).ravel()
    np.testing.assert_allclose(got, expected, rtol=1e-14)


def test_rk4_fourth_order_on_linear_ode():
    lam, x0, T = -1.3, 2.0, 1.0
    exact = x0 * np.exp(lam * T)
    errs = [abs(M.rk4(lambda x, u: lam * x, x0, 0.0, T, n) - exact) for n in (8, 16, 32, 64)]
    ratios = [errs[i] / errs[i + 1] for i in range(3)]
    for r in ratios:
        assert 14.0 < r < 18.0, ratios


def test_rk4_zero_order_hold_of_input():
    # x' = u with u held: exact for any step count
    assert M.rk4(lambda x, u: u, 1.0, 3.0, 0.5, 3) == pytest.approx(2.5, abs=1e-15)


def test_cstr_rk4_convergence_order():
    """Halving the RK4 step divides the error by ~16 (Richardson: differences of successive results)."""
    x, u = np.array([0.5, 0.5]), np.array([1.0])
    F = [M.cstr_model(0.5, substeps=n).step(x, u) for n in (1, 2, 4, 8)]
    diffs = [np.linalg.norm(F[i] - F[i + 1]) for i in range(3)]
    for a, b in zip(diffs, diffs[1:]):
        assert 14.0 < a / b < 18.0, diffs


@pytest.mark.parametrize("x, u", [([0.2632, 0.6519], [0.7583]), ([0.9831, 0.3918], [0.02]),
                                  ([0.1, 1.5], [2.0]), ([1.5, 0.9], [0.5])])
def test_cstr_dFdu_matches_finite_differences(x, u):
    m = M.cstr_model(0.5)
    x, u = np.array(x), np.array(u)
    h = 1e-6
    fd = (m.step(x, u + h) - m.step(x, u - h)) / (2 * h)
    np.testing.assert_allclose(m.input_jacobian(x, u).ravel(), fd, rtol=1e-6, atol=1e-9)


def test_linear_model_step_and_jacobian():
    A = np.array([[1.0, 0.05], [0.0, 1.0]])
    B = np.array([[0.0], [0.05]])
    m = M.linear_model(A, B, 0.05)
    assert m.linear and (m.d, m.m) == (2, 1)
    x, u = np.array([1.0, -2.0]), np.array([3.0])
    np.testing.assert_allclose(m.step(x, u), A @ x + B @ u)
    np.testing.assert_allclose(np.array(m.F(x, u)).ravel(), A @ x + B @ u)
    np.testing.assert_array_equal(m.input_jacobian(x, u), B)
    np.testing.assert_allclose(np.array(m.dFdu(x, u)), B)


# --------------------------------------------------------------------------- wing-rock features


def test_wingrock_threshold_paper_box():
    # beta(30, 15) = [30, 15, 450, 450, 27000]
    assert M.wingrock_threshold(np.array([-30.0, -15.0]), np.array([30.0, 15.0]), 1.0) == pytest.approx(2700.0)
    assert M.wingrock_threshold(np.array([-30.0, -15.0]), np.array([30.0, 15.0]), 1.0, 0.5) == pytest.approx(13500.0)
    # radians: max(|x1|, |x2|, |x1| x2, ..) with x1 = 30 pi/180 = 0.5236 -> the state itself dominates
    s = np.pi / 180
    assert M.wingrock_threshold(np.array([-30.0, -15.0]), np.array([30.0, 15.0]), s) == pytest.approx(0.1 * 30 * s)
    # asymmetric box: the largest magnitude per axis
    assert M.wingrock_threshold(np.array([-2.0, 0.0]), np.array([1.0, 4.0]), 1.0) == pytest.approx(0.8)


def test_wingrock_threshold_is_the_max_over_the_box():
    lo, hi = np.array([-3.0, -1.5]), np.array([2.0, 2.5])
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 101), np.linspace(lo[1], hi[1], 101)), -1).reshape(-1, 2)
    vals = [np.max(np.abs(M.wingrock_beta(x1, x2, abs))) for x1, x2 in g]
    assert M.wingrock_threshold(lo, hi, 1.0) == pytest.approx(0.1 * max(vals), rel=1e-12)


def test_wingrock_features_unsaturated_and_saturated():
    f = M.wingrock_features(10.0)
    assert (f.q, f.d, f.time_dependent) == (5, 2, False)
    np.testing.assert_allclose(f(np.array([1.0, -2.0]), 0.0), [1.0, -2.0, -2.0, 2.0, 1.0])
    # x1 = 3: |x1|^3 = 27 -> 10, |x1| x2 = 3 * 4 = 12 -> 10, |x2| x1 = 12 -> 10
    np.testing.assert_allclose(f(np.array([3.0, 4.0]), 0.0), [3.0, 4.0, 10.0, 10.0, 10.0])
    np.testing.assert_allclose(f(np.array([-3.0, 4.0]), 0.0), [-3.0, 4.0, 10.0, -10.0, -10.0])


def test_wingrock_features_scales():
    f = M.wingrock_features(0.5, input_scale=0.1, output_scale=3.0)
    x = np.array([2.0, -8.0])  # scaled: 0.2, -0.8
    beta = np.array([0.2, -0.8, 0.2 * -0.8, 0.8 * 0.2, 0.008])
    np.testing.assert_allclose(f(x, 0.0), 3.0 * np.clip(beta, -0.5, 0.5))


@given(x=hnp.arrays(np.float64, (2,), elements=st.floats(-50, 50)), c=st.floats(0.01, 1000.0),
       s_in=st.floats(0.01, 2.0), s_out=st.floats(0.1, 5.0))
@settings(max_examples=60, deadline=None)
def test_wingrock_numpy_and_casadi_paths_agree(x, c, s_in, s_out):
    f = M.wingrock_features(c, s_in, s_out)
    fast = f(x, 0.0)
    sym = np.asarray(f.phi(x, 0.0)).ravel()
    np.testing.assert_allclose(fast, sym, rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(fast) <= s_out * c * (1 + 1e-12))


@pytest.mark.parametrize("c", [0.0, -1.0])
def test_wingrock_features_rejects_non_positive_threshold(c):
    with pytest.raises(M.ModelError, match="threshold"):
        M.wingrock_features(c)


def test_wingrock_features_rejects_nan_threshold():
    with pytest.raises(M.ModelError):
        M.wingrock_features(float("nan"))


def test_sin_t_features():
    f = M.sin_t_features(2)
    assert (f.q, f.time_dependent) == (1, True)
    for t in (0.0, 0.3, 2.0, 100.0):
        np.testing.assert_allclose(f(np.zeros(2), t), [np.sin(t)])
        np.testing.assert_allclose(np.asarray(f.phi(np.zeros(2), t)).ravel(), [np.sin(t)])


# --------------------------------------------------------------------------- plug-ins


@pytest.fixture
def plugins(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE.parents[1] / "_fixtures"))


def test_plugin_discrete_model(plugins):
    m = M.plugin_model("plugin_example:affine_map", 2, 2, 0.1, {"a": 0.8, "b": 2.0})
    assert not m.linear and (m.d, m.m, m.kind) == (2, 2, "plugin_example:affine_map")
    x, u = np.array([1.0, 2.0]), np.array([0.5, -1.0])
    np.testing.assert_allclose(m.step(x, u), [0.8 + 1.0, 1.6 - 2.0 + 0.05])
    np.testing.assert_allclose(m.input_jacobian(x, u), [[2.0, 0.0], [0.1, 2.0]])


def test_plugin_ode_model_integrated_with_rk4(plugins):
    import plugin_example

    params = {"g_over_l": 4.0, "damping": 0.3}
    m = M.plugin_model("plugin_example:pendulum_ode", 2, 1, 0.2, params, substeps=5)
    x, u = np.array([0.4, -0.1]), np.array([0.7])

    def ode(xv, uv):
        return np.array(ca.DM(plugin_example.pendulum_ode(ca.DM(xv), ca.DM(uv), params))).ravel()

    h, xi = 0.04, x.copy()
    for _ in range(5):
        k1 = ode(xi, u)
        k2 = ode(xi + h / 2 * k1, u)
        k3 = ode(xi + h / 2 * k2, u)
        k4 = ode(xi + h * k3, u)
        xi = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(m.step(x, u), xi, rtol=1e-12)


def test_plugin_features(plugins):
    f = M.plugin_features("plugin_example:trig_features", 2, 3, {"omega": 2.0})
    assert f.q == 3 and f.time_dependent
    np.testing.assert_allclose(f(np.array([0.5, 3.0]), 0.25), [np.sin(0.5), np.cos(0.5), 9.0])


@pytest.mark.parametrize("spec, dims, match", [
    ("plugin_example:wrong_dim_map", (2, 1), "expected 2x1, got 3x1"),
    ("plugin_example:raising_map", (2, 1), "RuntimeError: boom"),
    ("plugin_example:missing", (2, 1), "expected a function 'missing'"),
    ("plugin_example:not_a_function", (2, 1), "expected a function"),
    ("no_such_module_xyz:f", (2, 1), "expected an importable module"),
    ("plugin_example.affine_map", (2, 1), "expected 'module:function'"),
    ("a:b:c", (2, 1), "expected 'module:function'"),
])
def test_plugin_model_errors(plugins, spec, dims, match):
    with pytest.raises(M.ModelError, match=match):
        M.plugin_model(spec, *dims, 0.1, {})


def test_plugin_features_wrong_dimension(plugins):
    with pytest.raises(M.ModelError, match="feature_dim expected 2, got 3"):
        M.plugin_features("plugin_example:trig_features", 2, 2, {})


def test_plugin_features_failing_build(plugins):
    # the user function raises while the CasADi expression is built: reported as a ModelError
    with pytest.raises(M.ModelError, match="building the features failed"):
        M.plugin_features("plugin_example:raising_map", 2, 1, {})
