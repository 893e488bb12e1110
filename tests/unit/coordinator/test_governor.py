"""Tests for coordinator.governor (offline reference governor, paper eq. reference_governor)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cmda import models as M
from cmda.models import Box
from coordinator import governor as G

A_WR = np.array([[1.0, 0.05], [0.0, 1.0]])
B_WR = np.array([[0.0], [0.05]])

CSTR_XE = np.array([0.2632, 0.6519])
CSTR_UE = np.array([0.7583])
CSTR_X0 = np.array([0.9831, 0.3918])


def check_reference(ref: G.Reference, model: M.Model, x0, x_e, u_e, N, Xr: Box, Ur: Box, Q, R, tol=1e-6):
    assert ref.x.shape == (N + 1, model.d) and ref.u.shape == (N, model.m)
    assert ref.horizon == N
    np.testing.assert_allclose(ref.x[0], x0, atol=tol)
    np.testing.assert_allclose(ref.x[N], x_e, atol=tol)
    for i in range(N):
        assert Xr.contains(ref.x[i], tol), (i, ref.x[i])
        assert Ur.contains(ref.u[i], tol), (i, ref.u[i])
        resid = np.linalg.norm(ref.x[i + 1] - model.step(ref.x[i], ref.u[i]), np.inf)
        assert resid <= tol, (i, resid)
    cost = sum(float((ref.x[i] - x_e) @ Q @ (ref.x[i] - x_e) + (ref.u[i] - u_e) @ R @ (ref.u[i] - u_e))
               for i in range(N))
    assert ref.cost == pytest.approx(cost, rel=1e-6, abs=1e-6)


# --------------------------------------------------------------------------- linear


def test_linear_wingrock_governor_meets_constraints_and_dynamics():
    model = M.linear_model(A_WR, B_WR, 0.05)
    Xr = Box(np.array([-30.0, -15.0]), np.array([30.0, 15.0]))
    Ur = Box(np.array([-4.0]), np.array([4.0]))  # the unconstrained optimum needs |u| up to 5.8
    Q, R = np.eye(2), np.array([[0.1]])
    x0, xe, ue = np.array([-10.0, 6.0]), np.zeros(2), np.zeros(1)
    ref = G.solve_governor(model, x0, xe, ue, 100, Q, R, Xr, Ur)
    check_reference(ref, model, x0, xe, ue, 100, Xr, Ur, Q, R)
    assert ref.solver == "osqp"
    # the input bound is active somewhere (the test exercises the inequality constraints)
    assert np.max(np.abs(ref.u)) == pytest.approx(4.0, abs=1e-6)


def test_linear_governor_matches_kkt_solution_with_nonzero_equilibrium_and_coupled_Q():
    """Inactive bounds: the QP is an equality-constrained QP, solved here by its KKT system."""
    A = np.array([[1.0, 0.2], [-0.1, 0.95]])
    B = np.array([[0.05], [0.2]])
    model = M.linear_model(A, B, 0.1)
    Q = np.array([[2.0, 0.5], [0.5, 1.0]])
    R = np.array([[0.3]])
    x0, ue = np.array([1.0, -0.5]), np.array([0.7])
    xe = np.linalg.solve(np.eye(2) - A, B @ ue)
    assert np.allclose(A @ xe + B @ ue, xe)  # (x_e, u_e) is an equilibrium of this model
    N = 12
    big = Box(np.full(2, -1e3), np.full(2, 1e3))
    ref = G.solve_governor(model, x0, xe, ue, N, Q, R, big, Box(np.array([-1e3]), np.array([1e3])))
    # KKT: z = [x_0..x_N, u_0..u_{N-1}]
    d, m = 2, 1
    nz = (N + 1) * d + N * m
    H = np.zeros((nz, nz))
    c = np.zeros(nz)
    for i in range(N):
        H[i * d:(i + 1) * d, i * d:(i + 1) * d] = 2 * Q
        c[i * d:(i + 1) * d] = -2 * Q @ xe
        j = (N + 1) * d + i * m
        H[j:j + m, j:j + m] = 2 * R
        c[j:j + m] = -2 * R @ ue
    rows, rhs = [], []
    for i in range(N):
        r = np.zeros((d, nz))
        r[:, (i + 1) * d:(i + 2) * d] = np.eye(d)
        r[:, i * d:(i + 1) * d] = -A
        r[:, (N + 1) * d + i * m:(N + 1) * d + (i + 1) * m] = -B
        rows.append(r)
        rhs.append(np.zeros(d))
    r = np.zeros((d, nz)); r[:, :d] = np.eye(d); rows.append(r); rhs.append(x0)  # noqa: E702
    r = np.zeros((d, nz)); r[:, N * d:(N + 1) * d] = np.eye(d); rows.append(r); rhs.append(xe)  # noqa: E702
    Aeq, beq = np.vstack(rows), np.concatenate(rhs)
    kkt = np.block([[H, Aeq.T], [Aeq, np.zeros((Aeq.shape[0], Aeq.shape[0]))]])
    z = np.linalg.lstsq(kkt, np.concatenate([-c, beq]), rcond=None)[0][:nz]
    np.testing.assert_allclose(ref.x, z[:(N + 1) * d].reshape(N + 1, d), atol=1e-6)
    np.testing.assert_allclose(ref.u, z[(N + 1) * d:].reshape(N, m), atol=1e-6)
    check_reference(ref, model, x0, xe, ue, N, big, Box(np.array([-1e3]), np.array([1e3])), Q, R)


# scalar integrator x+ = x + u, |u| <= 1, from 5.5 to 0: the shortest feasible horizon is 6
INT = M.linear_model(np.array([[1.0]]), np.array([[1.0]]), 1.0)
INT_X = Box(np.array([-10.0]), np.array([10.0]))
INT_U = Box(np.array([-1.0]), np.array([1.0]))
I1 = np.eye(1)


def _int_solve(N, x0=5.5, **kw):
    return G.solve_governor(INT, np.array([x0]), np.zeros(1), np.zeros(1), N, I1, I1, INT_X, INT_U, **kw)


@pytest.mark.parametrize("horizon", [1, 3, 5])
def test_infeasible_horizon_reports_the_shortest_feasible_one(horizon):
    with pytest.raises(G.GovernorInfeasible) as info:
        _int_solve(horizon)
    exc = info.value
    assert exc.horizon == horizon and exc.shortest == 6
    msg = str(exc)
    assert f"horizon {horizon}" in msg
    m = re.search(r"the shortest feasible horizon is (\d+)", msg)
    assert m is not None, msg
    n = int(m.group(1))
    # that horizon really is feasible, one less is not
    ref = _int_solve(n)
    check_reference(ref, INT, [5.5], [0.0], [0.0], n, INT_X, INT_U, I1, I1)
    with pytest.raises(G.GovernorInfeasible):
        _int_solve(n - 1)


def test_shortest_feasible_horizon_search_agrees_with_exhaustive_search():
    x0, xe, ue = np.array([13.7]), np.zeros(1), np.zeros(1)
    X = Box(np.array([-20.0]), np.array([20.0]))
    feasible = [G._attempt(INT, x0, xe, ue, n, I1, I1, X, INT_U)[0] is not None for n in range(1, 20)]
    first = 1 + feasible.index(True)
    assert first == 14 and all(feasible[first - 1:])  # ceil(13.7) = 14, then monotone
    assert G.shortest_feasible_horizon(INT, x0, xe, ue, I1, I1, X, INT_U, 2, 100) == 14
    assert G.shortest_feasible_horizon(INT, x0, xe, ue, I1, I1, X, INT_U, 2, 10) is None


def test_no_feasible_horizon_up_to_max_horizon():
    with pytest.raises(G.GovernorInfeasible) as info:
        _int_solve(2, max_horizon=4)
    assert info.value.shortest is None
    assert "no horizon up to 4 is feasible" in str(info.value)


def test_x0_outside_Xr_reports_no_feasible_horizon():
    with pytest.raises(G.GovernorInfeasible) as info:
        _int_solve(50, x0=10.5)
    assert info.value.shortest is None
    assert "x0 lies outside" in str(info.value)
    assert "no horizon" in str(info.value) and "shortest feasible horizon is" not in str(info.value)


def test_equilibrium_outside_tightened_sets_reported():
    with pytest.raises(G.GovernorInfeasible, match="equilibrium"):
        G.solve_governor(INT, np.array([1.0]), np.zeros(1), np.array([2.0]), 5, I1, I1, INT_X, INT_U)


# --------------------------------------------------------------------------- nonlinear (CSTR)


@pytest.fixture(scope="module")
def cstr_ref():
    model = M.cstr_model(0.5)
    Xr = Box(np.zeros(2), np.full(2, 2.0))
    Ur = Box(np.array([0.02]), np.array([2.0]))
    Q, R = 0.5 * np.eye(2), 0.5 * np.eye(1)
    ref = G.solve_governor(model, CSTR_X0, CSTR_XE, CSTR_UE, 240, Q, R, Xr, Ur)
    return model, ref, Xr, Ur, Q, R


def test_cstr_governor_meets_constraints_and_dynamics(cstr_ref):
    model, ref, Xr, Ur, Q, R = cstr_ref
    assert ref.solver == "ipopt"
    check_reference(ref, model, CSTR_X0, CSTR_XE, CSTR_UE, 240, Xr, Ur, Q, R)
    # the input lower bound 0.02 of U_r is what makes short horizons infeasible: it is active
    assert np.min(ref.u) == pytest.approx(0.02, abs=1e-6)


def test_cstr_paper_horizon_is_infeasible():
    """N = 40 (the paper's MPC horizon) cannot reach x_e with u >= 0.02 (the reactor is slow)."""
    model = M.cstr_model(0.5)
    sol, _, status = G._attempt(model, CSTR_X0, CSTR_XE, CSTR_UE, 40, 0.5 * np.eye(2), 0.5 * np.eye(1),
                                Box(np.zeros(2), np.full(2, 2.0)), Box(np.array([0.02]), np.array([2.0])))
    assert sol is None and status


# --------------------------------------------------------------------------- Reference.window


def _ref(N=3):
    x = np.arange((N + 1) * 2, dtype=float).reshape(N + 1, 2) + 1.0
    u = -np.arange(N, dtype=float).reshape(N, 1) - 1.0
    return G.Reference(x, u, np.array([100.0, 200.0]), np.array([7.0]), 0.0, 0.0, "test")


def test_window_inside_horizon():
    ref = _ref()
    xs, us = ref.window(0, 2)
    np.testing.assert_array_equal(xs, ref.x[0:3])
    np.testing.assert_array_equal(us, ref.u[0:2])


def test_window_padded_with_equilibrium():
    ref = _ref()  # N = 3
    xs, us = ref.window(2, 4)
    assert xs.shape == (5, 2) and us.shape == (4, 1)
    np.testing.assert_array_equal(xs[:2], ref.x[2:4])          # x^r_2, x^r_3 = x^r_N
    np.testing.assert_array_equal(xs[2:], np.tile(ref.x_e, (3, 1)))
    np.testing.assert_array_equal(us[:1], ref.u[2:3])
    np.testing.assert_array_equal(us[1:], np.tile(ref.u_e, (3, 1)))


def test_window_far_beyond_horizon_is_all_equilibrium():
    ref = _ref()
    xs, us = ref.window(50, 3)
    np.testing.assert_array_equal(xs, np.tile(ref.x_e, (4, 1)))
    np.testing.assert_array_equal(us, np.tile(ref.u_e, (3, 1)))


def test_window_agrees_with_x_at_u_at():
    ref = _ref(5)
    for t in range(9):
        xs, us = ref.window(t, 4)
        for i in range(5):
            np.testing.assert_array_equal(xs[i], ref.x_at(t + i))
        for i in range(4):
            np.testing.assert_array_equal(us[i], ref.u_at(t + i))
