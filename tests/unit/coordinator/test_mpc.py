"""Tests for coordinator.mpc (tracking MPC, paper eq. MPC).

The reference solution is computed independently: the objective of the module docstring,

    sum_{i<N} ||x_i - x^r_{t+i}||_Q^2 + ||u_i - u^r_{t+i}||_R^2 + beta ||x_N - x^r_{t+N}||_{Qf}^2,

is evaluated by forward simulation and minimised exactly under the input bounds ``U - u^a``
(see :func:`reference_solution`).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import lsq_linear

from cmda import models as M
from cmda.models import Box
from coordinator import governor as G
from coordinator import mpc as MPC

A_WR = np.array([[1.0, 0.05], [0.0, 1.0]])
B_WR = np.array([[0.0], [0.05]])
Q_WR, R_WR = np.eye(2), np.array([[0.1]])
U_WR = Box(np.array([-60.0]), np.array([60.0]))
N_GOV, N_MPC = 100, 20


@pytest.fixture(scope="module")
def wr():
    model = M.linear_model(A_WR, B_WR, 0.05)
    ref = G.solve_governor(model, np.array([-10.0, 6.0]), np.zeros(2), np.zeros(1), N_GOV, Q_WR, R_WR,
                           Box(np.array([-30.0, -15.0]), np.array([30.0, 15.0])),
                           Box(np.array([-50.0]), np.array([50.0])))
    P = scipy.linalg.solve_discrete_are(A_WR, B_WR, Q_WR, R_WR)
    return model, ref, P


def reference_solution(model, ref, N, Q, R, Qf, beta, U, x, t, u_a):
    """Exact minimiser of the docstring objective over the box ``U - u^a`` (linear models only).

    The objective is evaluated by forward simulation only. Being quadratic, it is recovered as
    ``J(z) = z'Hz/2 + c'z + J(0)`` by polarisation (``H_ij = J(e_i + e_j) - J(e_i) - J(e_j) + J(0)``),
    and the box-constrained problem is solved exactly as a bounded least-squares problem
    (``H = L L'``, BVLS active-set method).
    """
    xr, ur = ref.window(t, N)

    def cost(z):
        u = np.asarray(z, float).reshape(N, model.m)
        xi, J = np.array(x, float), 0.0
        for i in range(N):
            dx, du = xi - xr[i], u[i] - ur[i]
            J += dx @ Q @ dx + du @ R @ du
            xi = model.step(xi, u[i])
        dN = xi - xr[N]  # x^r_{t+N} (x_e once t + N >= N_gov)
        return J + beta * dN @ Qf @ dN

    n = N * model.m
    E = np.eye(n)
    J0 = cost(np.zeros(n))
    Je = np.array([cost(E[i]) for i in range(n)])
    H = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            H[i, j] = H[j, i] = cost(E[i] + E[j]) - Je[i] - Je[j] + J0
    c = Je - J0 - 0.5 * np.diag(H)
    L = np.linalg.cholesky(H)
    # z'Hz/2 + c'z = ||L'z + L^-1 c||^2 / 2 + const
    lo, hi = np.tile(U.lo - u_a, N), np.tile(U.hi - u_a, N)
    sol = lsq_linear(L.T, -np.linalg.solve(L, c), bounds=(lo, hi), method="bvls", tol=1e-14)
    return sol.x.reshape(N, model.m), cost(sol.x), cost


def check_plan(model, res: MPC.MpcResult, x, U: Box, u_a, N, tol=1e-6):
    assert res.u_plan.shape == (N, model.m) and res.x_plan.shape == (N + 1, model.d)
    np.testing.assert_allclose(res.x_plan[0], x, atol=tol)
    for i in range(N):
        assert np.all(res.u_plan[i] + u_a >= U.lo - 1e-12) and np.all(res.u_plan[i] + u_a <= U.hi + 1e-12)
        np.testing.assert_allclose(res.x_plan[i + 1], model.step(res.x_plan[i], res.u_plan[i]), atol=tol)


# --------------------------------------------------------------------------- linear vs independent solution


@pytest.mark.parametrize("t, dx, u_a", [
    (85, np.array([4.0, -3.0]), np.array([0.0])),    # t + N >= N_gov: x^r_{t+N} = x_e
    (90, np.array([-6.0, 5.0]), np.array([-58.0])),  # lower bound u^m >= -2 active
    (120, np.array([10.0, 10.0]), np.array([-55.0])),  # beyond the reference, lower bound active
])
def test_linear_mpc_matches_independent_solution_late(wr, t, dx, u_a):
    model, ref, P = wr
    mpc = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR)
    x = ref.x_at(t) + dx
    res = mpc.solve(x, t, u_a)
    assert res.ok, res.status
    u_ind, J_ind, cost = reference_solution(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR, x, t, u_a)
    assert cost(res.u_plan.reshape(-1)) <= J_ind + 1e-7 * (1 + abs(J_ind))
    np.testing.assert_allclose(res.u_plan, u_ind, atol=1e-5)
    check_plan(model, res, x, U_WR, u_a, N_MPC)
    if u_a[0] != 0:
        assert np.any(np.isclose(res.u_plan + u_a, U_WR.hi)) or np.any(np.isclose(res.u_plan + u_a, U_WR.lo))


def test_linear_mpc_matches_independent_solution_early(wr):
    model, ref, P = wr
    x = ref.x_at(0)
    res = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR).solve(x, 0, np.zeros(1))
    u_ind, _, _ = reference_solution(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR, x, 0, np.zeros(1))
    np.testing.assert_allclose(res.u_plan, u_ind, atol=1e-5)


def test_linear_mpc_beta_scales_terminal_weight(wr):
    model, ref, P = wr
    x, t, u_a = np.array([3.0, 2.0]), 150, np.zeros(1)
    res = MPC.LinearTrackingMPC(model, ref, 10, Q_WR, R_WR, P, 25.0, U_WR).solve(x, t, u_a)
    u_ind, _, _ = reference_solution(model, ref, 10, Q_WR, R_WR, P, 25.0, U_WR, x, t, u_a)
    np.testing.assert_allclose(res.u_plan, u_ind, atol=1e-5)


@given(x=hnp.arrays(np.float64, (2,), elements=st.floats(-40, 40)),
       u_a=hnp.arrays(np.float64, (1,), elements=st.floats(-59, 59)),
       t=st.integers(0, 150))
@settings(max_examples=60, deadline=None)
def test_linear_plan_respects_U_with_adaptive_component(wr, x, u_a, t):
    model, ref, P = wr
    mpc = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR)
    res = mpc.solve(x, t, u_a)
    assert res.ok, res.status
    check_plan(model, res, x, U_WR, u_a, N_MPC)


# --------------------------------------------------------------------------- linear: failures


def test_linear_failed_solve_without_previous_plan_gives_equilibrium_plan(wr):
    model, ref, P = wr
    mpc = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR, max_iter=1)
    x, u_a = np.array([-10.0, 6.0]), np.array([59.5])
    res = mpc.solve(x, 0, u_a)
    assert not res.ok
    np.testing.assert_array_equal(res.u_plan, np.tile(np.clip(ref.u_e, U_WR.lo - u_a, U_WR.hi - u_a), (N_MPC, 1)))
    np.testing.assert_array_equal(res.x_plan, np.tile(x, (N_MPC + 1, 1)))


class _FailedOsqp:
    class info:  # noqa: N801 - mimics the OSQP result structure
        status = "primal infeasible (forced)"
        status_val = -3
        iter = 0

    x = None


def test_linear_failed_solve_falls_back_to_shifted_previous_plan(wr, monkeypatch):
    model, ref, P = wr
    mpc = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR)
    x = np.array([-10.0, 6.0])
    good = mpc.solve(x, 0, np.zeros(1))
    assert good.ok
    monkeypatch.setattr(mpc._solver, "solve", lambda *a, **k: _FailedOsqp())
    u_a = np.array([1.0])
    bad = mpc.solve(good.x_plan[1], 1, u_a)
    assert not bad.ok
    assert "forced" in bad.status
    np.testing.assert_allclose(bad.u_plan[:-1], good.u_plan[1:])
    np.testing.assert_allclose(bad.u_plan[-1], ref.u_e)
    np.testing.assert_allclose(bad.x_plan[:-1], good.x_plan[1:])
    np.testing.assert_allclose(bad.x_plan[-1], ref.x_e)
    bad2 = mpc.solve(bad.x_plan[1], 2, u_a)  # a second failure shifts again
    assert not bad2.ok
    np.testing.assert_allclose(bad2.u_plan[:-2], good.u_plan[2:])


def test_linear_fallback_plan_is_clipped_to_the_new_adaptive_component(wr, monkeypatch):
    model, ref, P = wr
    mpc = MPC.LinearTrackingMPC(model, ref, N_MPC, Q_WR, R_WR, P, 1.0, U_WR)
    good = mpc.solve(np.array([-10.0, 6.0]), 0, np.zeros(1))
    assert np.max(np.abs(good.u_plan)) > 1.0
    monkeypatch.setattr(mpc._solver, "solve", lambda *a, **k: _FailedOsqp())
    u_a = np.array([59.0])
    bad = mpc.solve(good.x_plan[1], 1, u_a)
    assert np.all(bad.u_plan + u_a <= U_WR.hi + 1e-12) and np.all(bad.u_plan + u_a >= U_WR.lo - 1e-12)


# --------------------------------------------------------------------------- nonlinear


def test_nonlinear_mpc_on_linear_model_matches_independent_solution(wr):
    """Same QP through the IPOPT path (checks the multiple-shooting formulation, early t included)."""
    model, ref, P = wr
    mpc = MPC.NonlinearTrackingMPC(model, ref, 10, Q_WR, R_WR, P, 1.0, U_WR)
    for t, x, u_a in [(0, ref.x_at(0), np.zeros(1)), (1, ref.x_at(1) + [0.5, -0.5], np.array([55.0])),
                      (95, np.array([2.0, 1.0]), np.array([-3.0]))]:
        res = mpc.solve(x, t, u_a)
        assert res.ok, res.status
        u_ind, _, _ = reference_solution(model, ref, 10, Q_WR, R_WR, P, 1.0, U_WR, x, t, u_a)
        np.testing.assert_allclose(res.u_plan, u_ind, atol=1e-5)
        check_plan(model, res, x, U_WR, u_a, 10)


def test_linear_and_nonlinear_mpc_agree_when_reference_has_ended(wr):
    model, ref, P = wr
    lin = MPC.LinearTrackingMPC(model, ref, 10, Q_WR, R_WR, P, 2.0, U_WR)
    nl = MPC.NonlinearTrackingMPC(model, ref, 10, Q_WR, R_WR, P, 2.0, U_WR)
    x, u_a = np.array([5.0, -4.0]), np.array([10.0])
    a, b = lin.solve(x, 105, u_a), nl.solve(x, 105, u_a)
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=1e-5)
    np.testing.assert_allclose(a.x_plan, b.x_plan, atol=1e-5)


CSTR_XE = np.array([0.2632, 0.6519])
CSTR_UE = np.array([0.7583])
CSTR_X0 = np.array([0.9831, 0.3918])
CSTR_U = Box(np.array([0.0]), np.array([2.0]))


@pytest.fixture(scope="module")
def cstr():
    """A nominal trajectory from x0 under a decaying input (any nominal trajectory is a valid reference)."""
    model = M.cstr_model(0.5)
    n = 60
    us = np.array([[CSTR_UE[0] + 0.5 * np.exp(-0.1 * i)] for i in range(n)])
    xs = [CSTR_X0]
    for u in us:
        xs.append(model.step(xs[-1], u))
    ref = G.Reference(np.array(xs), us, CSTR_XE, CSTR_UE, 0.0, 0.0, "test")
    return model, ref


def test_nonlinear_cstr_plan_follows_nominal_model(cstr):
    model, ref = cstr
    N = 40
    mpc = MPC.NonlinearTrackingMPC(model, ref, N, 0.5 * np.eye(2), 0.5 * np.eye(1), 1e5 * np.eye(2), 1.0, CSTR_U)
    x = CSTR_X0.copy()
    for t, u_a in enumerate([np.array([0.3]), np.array([-0.2]), np.array([1.9])]):
        res = mpc.solve(x, t, u_a)
        assert res.ok, res.status
        check_plan(model, res, x, CSTR_U, u_a, N)
        x = res.x_plan[1]


def test_nonlinear_failed_first_solve(cstr):
    model, ref = cstr
    mpc = MPC.NonlinearTrackingMPC(model, ref, 20, 0.5 * np.eye(2), 0.5 * np.eye(1), 1e5 * np.eye(2), 1.0, CSTR_U,
                                   max_iter=1)
    u_a = np.array([1.5])
    res = mpc.solve(CSTR_X0, 0, u_a)
    assert not res.ok
    np.testing.assert_allclose(res.u_plan, np.tile(np.clip(CSTR_UE, CSTR_U.lo - u_a, CSTR_U.hi - u_a), (20, 1)))
    np.testing.assert_allclose(res.x_plan, np.tile(CSTR_X0, (21, 1)))


class _FailingSolver:
    """Wraps a CasADi nlpsol and reports failure (IPOPT's own answer is discarded)."""

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, **kw):
        return self.inner(**kw)

    def stats(self):
        return {"success": False, "return_status": "Maximum_Iterations_Exceeded (forced)"}


def test_nonlinear_failed_solve_falls_back_to_shifted_previous_plan(cstr, monkeypatch):
    model, ref = cstr
    N = 20
    mpc = MPC.NonlinearTrackingMPC(model, ref, N, 0.5 * np.eye(2), 0.5 * np.eye(1), 1e5 * np.eye(2), 1.0, CSTR_U)
    good = mpc.solve(CSTR_X0, 0, np.zeros(1))
    assert good.ok
    monkeypatch.setattr(mpc, "_S", _FailingSolver(mpc._S))
    bad = mpc.solve(good.x_plan[1], 1, np.zeros(1))
    assert not bad.ok and "forced" in bad.status
    np.testing.assert_allclose(bad.u_plan, np.vstack([good.u_plan[1:], CSTR_UE[None]]))
    np.testing.assert_allclose(bad.x_plan, np.vstack([good.x_plan[1:], CSTR_XE[None]]))
    # recovery: the next successful solve is ok again (failures are counted by the caller, from ok)
    monkeypatch.setattr(mpc, "_S", mpc._S.inner)
    again = mpc.solve(bad.x_plan[1], 2, np.zeros(1))
    assert again.ok
    check_plan(model, again, bad.x_plan[1], CSTR_U, np.zeros(1), N)


def test_shift_plan():
    u = np.array([[1.0], [2.0], [3.0]])
    x = np.arange(8.0).reshape(4, 2)
    up, xp = MPC.shift_plan(u, x, np.array([9.0]), np.array([7.0, 8.0]))
    np.testing.assert_array_equal(up, [[2.0], [3.0], [9.0]])
    np.testing.assert_array_equal(xp, [[2.0, 3.0], [4.0, 5.0], [6.0, 7.0], [7.0, 8.0]])


def test_make_mpc_dispatch(wr, cstr):
    model, ref, P = wr
    assert isinstance(MPC.make_mpc(model, ref, 5, Q_WR, R_WR, P, 1.0, U_WR), MPC.LinearTrackingMPC)
    cm, cref = cstr
    assert isinstance(MPC.make_mpc(cm, cref, 5, 0.5 * np.eye(2), 0.5 * np.eye(1), np.eye(2), 1.0, CSTR_U),
                      MPC.NonlinearTrackingMPC)
