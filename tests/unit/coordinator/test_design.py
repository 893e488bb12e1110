"""Tests for coordinator.design (offline design from nominal information only)."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import scipy.linalg

from cmda import models as M
from cmda.models import Box
from cmda.scenario.load import parse_experiment
from coordinator import design as D
from coordinator.design import ua_bound

WINGROCK = {
    "dt": 0.05, "steps": 10,
    "model": {"kind": "linear", "A": [[1.0, 0.05], [0.0, 1.0]], "B": [[0.0], [0.05]]},
    "features": {"kind": "wingrock", "threshold": "auto", "threshold_fraction": 0.1},
    "constraints": {"x": {"lo": [-30.0, -15.0], "hi": [30.0, 15.0]}, "u": {"lo": [-60.0], "hi": [60.0]}},
    "equilibrium": {"x": [0.0, 0.0], "u": [0.0]},
    "governor": {"horizon": 100, "Q": 1.0, "R": 0.1},
    "tightening": {"mode": "none"},
    "mpc": {"horizon": 20, "Q": 1.0, "R": 0.1, "Qf": "lqr"},
    "adaptation": {"Gamma": 1.5, "epsilon": 1.0},
    "agents": [
        {"id": "a1", "x0": [-10.0, 6.0], "W": [[0.7070, 2.7520, -0.3120, 0.0475, 0.1075]], "w_bound": 2.87},
        {"id": "a2", "x0": [10.0, -10.0], "W": [[0.8484, 3.3024, -0.3744, 0.0570, 0.1290]], "w_bound": 3.44},
    ],
}


def scenario(**changes):
    data = copy.deepcopy(WINGROCK)
    for key, value in changes.items():
        data[key] = value
    return parse_experiment(data, "design.yaml")


# --------------------------------------------------------------------------- feature bound


def test_feature_bound_wingrock_equals_analytic_corner_value():
    exp = scenario()
    a = exp.agents[0]
    # threshold c = 0.1 * |x1|^3 at the corner = 0.1 * 27000 = 2700; beta(30, 15) = [30, 15, 450, 450, 27000]
    expected = float(np.linalg.norm([30.0, 15.0, 450.0, 450.0, 2700.0]))
    assert D.feature_bound(a.features, a.X, 10.0) == pytest.approx(expected, rel=1e-12)


def test_feature_bound_wingrock_in_radians_all_components_saturated():
    """``input_scale = pi/180``: every component of beta at the corner exceeds c = 0.1 * 30 pi/180."""
    exp = scenario(features={"kind": "wingrock", "threshold": "auto", "input_scale": float(np.pi / 180),
                             "output_scale": 2.0})
    a = exp.agents[0]
    c = 0.1 * 30 * np.pi / 180
    assert D.feature_bound(a.features, a.X, 10.0) == pytest.approx(2.0 * np.sqrt(5) * c, rel=1e-12)


def test_feature_bound_asymmetric_box_uses_the_largest_magnitudes():
    exp = scenario(constraints={"x": {"lo": [-5.0, -1.0], "hi": [2.0, 3.0]}, "u": {"lo": [-60.0], "hi": [60.0]}},
                   features={"kind": "wingrock", "threshold": 1000.0},
                   agents=[{"id": "a", "x0": [0.0, 0.0], "W": [[0, 0, 0, 0, 0]], "w_bound": 0.0}])
    a = exp.agents[0]
    # max at (x1, x2) = (-5, 3) or (-5, -1): |beta| = [5, 3, 15, 15, 125]
    assert D.feature_bound(a.features, a.X, 1.0) == pytest.approx(np.linalg.norm([5, 3, 15, 15, 125]), rel=1e-12)


def test_feature_bound_sin_t_is_one():
    f = M.sin_t_features(2)
    assert D.feature_bound(f, Box(np.zeros(2), np.ones(2)), 100.0) == 1.0


# --------------------------------------------------------------------------- input gain bound


def test_input_gain_bound_linear_is_spectral_norm_of_B():
    exp = scenario()
    a = exp.agents[0]
    assert D.input_gain_bound(a.model, a.X, a.U) == pytest.approx(0.05, rel=1e-15)
    B = np.array([[1.0, 2.0], [0.0, 1.0], [3.0, -1.0]])
    m = M.linear_model(np.eye(3), B, 0.1)
    X = Box(-np.ones(3), np.ones(3))
    U = Box(-np.ones(2), np.ones(2))
    assert D.input_gain_bound(m, X, U) == pytest.approx(np.max(np.linalg.svd(B, compute_uv=False)), rel=1e-12)


def test_input_gain_bound_nonlinear_is_not_guessed_by_the_design():
    """The design does not grid a possibly inaccurate integrator (the CSTR's 4-substep RK4 gave 3e213): nan here,
    computed over X x U by coordinator.bounds.model_bounds (cmda check; tests/unit/coordinator/test_bounds.py)."""
    X, U = Box(np.zeros(2), 2 * np.ones(2)), Box(np.zeros(1), 2 * np.ones(1))
    assert np.isnan(D.input_gain_bound(M.cstr_model(0.5), X, U))


# --------------------------------------------------------------------------- U', w', Qf


def test_design_U_prime_and_w_prime_formulas():
    Gamma = [[1.0, 0.0], [0.0, 0.25]]
    data = dict(
        model={"kind": "linear", "A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0, 0.1], [0.1, 0.0]]},
        features={"kind": "wingrock", "threshold": 1.0},
        constraints={"x": {"lo": [-1.0, -1.0], "hi": [1.0, 1.0]}, "u": {"lo": [-10.0, -4.0], "hi": [8.0, 6.0]}},
        equilibrium={"x": [0.0, 0.0], "u": [0.0, 0.0]},
        adaptation={"Gamma": Gamma, "epsilon": 0.5},
        agents=[{"id": "z", "x0": [0.5, -0.5], "W": [[0.1] * 5, [0.0, 0.2, 0.0, 0.0, 0.0]], "w_bound": 0.25}],
    )
    exp = scenario(**data)
    des = D.design_agent(exp, exp.agents[0])
    # phi saturates at 1 only for |x| up to 1: beta(1, 1) = [1, 1, 1, 1, 1] -> delta_phi = sqrt(5)
    assert des.delta_phi == pytest.approx(np.sqrt(5), rel=1e-12)
    assert des.delta_g == pytest.approx(0.1, rel=1e-12)
    ua = (np.sqrt(1.0 / 0.25) + 1.0) * 0.25 * np.sqrt(5)
    assert des.ua_max == pytest.approx(ua, rel=1e-12)
    np.testing.assert_allclose(des.U_prime.lo, [-10.0 + ua, -4.0 + ua])
    np.testing.assert_allclose(des.U_prime.hi, [8.0 - ua, 6.0 - ua])
    assert not des.U_prime_empty
    assert des.w_prime == pytest.approx(0.1 * 2.0 * 0.25 * np.sqrt(5), rel=1e-12)
    # tightening none: X_r = X, U_r = U'
    np.testing.assert_array_equal(des.X_r.lo, exp.agents[0].X.lo)
    np.testing.assert_array_equal(des.U_r.lo, des.U_prime.lo)
    np.testing.assert_array_equal(des.U_r.hi, des.U_prime.hi)


def test_design_paper_wingrock_numbers_leave_U_prime_empty():
    """With beta evaluated in degrees, Lemma 2's u^a_max ~ 2 * 2.87 * 2774 far exceeds |u| <= 60."""
    exp = scenario()
    des = D.design_agent(exp, exp.agents[0])
    assert des.ua_max == pytest.approx(2 * 2.87 * np.linalg.norm([30, 15, 450, 450, 2700]), rel=1e-12)
    assert des.U_prime_empty


def test_design_lqr_terminal_weight_is_the_dare_solution():
    exp = scenario()
    des = D.design_agent(exp, exp.agents[0])
    A, B = exp.agents[0].model.A, exp.agents[0].model.B
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(2), 0.1 * np.eye(1))
    np.testing.assert_allclose(des.Qf, P, rtol=1e-8)


def test_design_given_tightening_and_matrix_weights():
    exp = scenario(tightening={"mode": "given", "x": {"lo": [-20.0, -10.0], "hi": [20.0, 10.0]},
                               "u": {"lo": [-50.0], "hi": [40.0]}},
                   mpc={"horizon": 20, "Q": [2.0, 3.0], "R": 0.5, "Qf": 7.0},
                   governor={"horizon": 10, "Q": [[1.0, 0.1], [0.1, 2.0]], "R": 0.2})
    des = D.design_agent(exp, exp.agents[0])
    np.testing.assert_array_equal(des.X_r.lo, [-20.0, -10.0])
    np.testing.assert_array_equal(des.U_r.hi, [40.0])
    np.testing.assert_array_equal(des.Q_mpc, np.diag([2.0, 3.0]))
    np.testing.assert_array_equal(des.Qf, 7.0 * np.eye(2))
    np.testing.assert_array_equal(des.Q_gov, [[1.0, 0.1], [0.1, 2.0]])
    np.testing.assert_array_equal(des.R_gov, [[0.2]])


# --------------------------------------------------------------------------- the coordinator never sees W


def test_nominal_agent_has_no_W():
    exp = scenario()
    na = D.nominal(exp.agents[0])
    assert not hasattr(na, "W")
    assert "W" not in {f.name for f in dataclasses.fields(D.NominalAgent)}
    des = D.design_agent(exp, exp.agents[0])
    assert not hasattr(des.agent, "W")


def test_design_does_not_depend_on_W():
    s1 = scenario()
    data = copy.deepcopy(WINGROCK)
    data["agents"][0]["W"] = [[-5.0, 0.0, 9.0, 1.0, 100.0]]
    s2 = parse_experiment(data, "design.yaml")
    d1, d2 = D.design_agent(s1, s1.agents[0]), D.design_agent(s2, s2.agents[0])
    for name in ("delta_phi", "delta_g", "ua_max", "w_prime"):
        assert getattr(d1, name) == getattr(d2, name)
    np.testing.assert_array_equal(d1.U_prime.lo, d2.U_prime.lo)
    np.testing.assert_array_equal(d1.Qf, d2.Qf)


# --------------------------------------------------------------------------- ua_bound


@pytest.mark.parametrize(
    "Gamma, w, dphi, expected",
    [
        (np.array([[1.5]]), 2.0, 1.0, 4.0),                       # (1 + 1) * 2 * 1
        (np.diag([0.5, 1.5]), 1.0, 2.0, (np.sqrt(3) + 1) * 2.0),
        (np.diag([0.1, 1.6]), 3.0, 0.5, (4.0 + 1) * 1.5),          # sqrt(16) = 4
        (np.array([[1.0, 0.5], [0.5, 1.0]]), 1.0, 1.0, np.sqrt(3) + 1),  # eigenvalues 0.5, 1.5
    ],
)
def test_ua_bound_formula(Gamma, w, dphi, expected):
    assert ua_bound(Gamma, w, dphi) == pytest.approx(expected, rel=1e-12)


def test_ua_bound_scales_linearly_and_vanishes_without_disturbance():
    G = np.diag([0.3, 1.2])
    assert ua_bound(G, 0.0, 5.0) == 0.0
    assert ua_bound(G, 2.0, 3.0) == pytest.approx(6.0 * ua_bound(G, 1.0, 1.0))
