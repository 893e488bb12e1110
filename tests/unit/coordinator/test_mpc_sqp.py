"""The multiple-shooting SQP's generated QP data against finite differences (coordinator.mpc.sqp).

At consistent nodes (``X`` = the rollout of ``U``) with the first-order multipliers, the condensed
QP is the second-order model of ``J(U)`` (single shooting): ``h`` is its gradient and ``H`` (exact)
its Hessian; the Gauss-Newton ``H`` drops the dynamics' curvature. With defects, ``z0`` holds the
free responses of the linearised dynamics.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmda import models as M
from coordinator.mpc.sqp import CondensedSQP

N, D, MU = 8, 2, 1
Q, R, QF = 0.5 * np.eye(2), 0.5 * np.eye(1), 1e3 * np.eye(2)
XT = np.tile([0.2632, 0.6519], (N, 1))
UR = np.full((N, 1), 0.7583)


@pytest.fixture(scope="module")
def model():
    return M.cstr_model(0.5)


def data(sq, X, U, lam):
    J, theta, Mb, Zt, r, g, z0, A = sq._fn["qp"](X, U, lam, XT, UR)
    Zf = Zt.reshape(-1, N * MU)
    Mb = Mb.reshape(N + 1, D + MU, D + MU)
    H = Zf.T @ (Mb @ Zf.reshape(N + 1, D + MU, N * MU)).reshape(-1, N * MU)
    return float(J[0]), float(theta[0]), H, Zf.T @ r, z0, A


def cost(sq, x, U):
    X = sq.rollout(x, U)
    return 0.5 * (sum(float(e @ Q @ e) for e in X[1:N] - XT[:N - 1]) + float((X[N] - XT[-1]) @ QF @ (X[N] - XT[-1]))
                  + float(np.sum((U - UR) * ((U - UR) @ R))))


@pytest.mark.parametrize("compile", [True, False])
def test_condensed_qp_is_the_second_order_model_of_the_shooting_cost(model, compile):
    sq = CondensedSQP(model.F, D, MU, N, Q, R, QF, compile=compile)
    gn = CondensedSQP(model.F, D, MU, N, Q, R, QF, hessian="gn", compile=compile)
    rng = np.random.default_rng(1)
    x = np.array([0.5, 0.5])
    U = rng.uniform(0.3, 1.5, (N, MU))
    X = sq.rollout(x, U)
    A = sq._fn["qp"](X, U, np.zeros((N, D)), XT, UR)[7]
    gx = np.vstack([(X[1:N] - XT[:N - 1]) @ Q.T, (QF @ (X[N] - XT[-1]))[None]])
    lam = sq._fn["adjoint"](A, gx)[0].reshape(N, D)  # first-order multipliers
    J, theta, H, h, z0, _ = data(sq, X, U, lam)
    assert theta < 1e-14 and np.max(np.abs(z0)) < 1e-14
    assert J == pytest.approx(cost(sq, x, U), rel=1e-12)
    eps, E = 1e-5, np.eye(N * MU)
    fd_g = np.array([(cost(sq, x, U + eps * E[i].reshape(N, MU)) - cost(sq, x, U - eps * E[i].reshape(N, MU)))
                     / (2 * eps) for i in range(N * MU)])
    np.testing.assert_allclose(h, fd_g, rtol=1e-6, atol=1e-8 * np.abs(fd_g).max())

    def grad(Uv):
        Xv = sq.rollout(x, Uv)
        Av = sq._fn["qp"](Xv, Uv, np.zeros((N, D)), XT, UR)[7]
        gxv = np.vstack([(Xv[1:N] - XT[:N - 1]) @ Q.T, (QF @ (Xv[N] - XT[-1]))[None]])
        lv = sq._fn["adjoint"](Av, gxv)[0].reshape(N, D)
        return data(sq, Xv, Uv, lv)[3]

    fd_H = np.array([(grad(U + eps * E[i].reshape(N, MU)) - grad(U - eps * E[i].reshape(N, MU))) / (2 * eps)
                     for i in range(N * MU)])
    np.testing.assert_allclose(H, fd_H, rtol=1e-5, atol=1e-6 * np.abs(fd_H).max())
    H_gn = data(gn, X, U, lam)[2]
    assert np.max(np.abs(H_gn - H)) > 1e-3 * np.abs(H).max()  # the dynamics' curvature matters here
    assert np.linalg.eigvalsh(H_gn)[0] > 0.0                   # Gauss-Newton: positive definite (>= R)


def test_defects_enter_as_free_responses(model):
    """Nodes off the rollout: ``theta`` is the sum of the defects and ``z0`` their propagation by the
    linearised dynamics (``s_{k+1} = A_k s_k + c_k``)."""
    sq = CondensedSQP(model.F, D, MU, N, Q, R, QF)
    x = np.array([0.5, 0.5])
    U = np.full((N, MU), 0.9)
    X = sq.rollout(x, U)
    X[3] += np.array([1e-3, -2e-3])
    _, theta, _, _, z0, A = data(sq, X, U, np.zeros((N, D)))
    c = np.array([model.step(X[i], U[i]) - X[i + 1] for i in range(N)])
    assert theta == pytest.approx(np.abs(c).sum(), rel=1e-12)
    A = A.reshape(N, D, D).transpose(0, 2, 1)
    s = [np.zeros(D)]
    for i in range(N):
        s.append(A[i] @ s[-1] + c[i])
    np.testing.assert_allclose(z0.reshape(N + 1, D + MU)[:, :D], np.array(s), rtol=1e-10, atol=1e-15)


def _scenario_mpc(solver: str, **kw):
    from pathlib import Path

    from cmda.scenario.load import load_experiment
    from coordinator.design import design_agent
    from coordinator.governor import solve_governor
    from coordinator.mpc import NonlinearMPC

    exp = load_experiment(Path(__file__).resolve().parents[3] / "scenarios" / "cstr.yaml")
    a = exp.agents[0]
    des = design_agent(exp, a)
    ref = solve_governor(a.model, a.x0, a.x_e, a.u_e, a.governor.horizon, des.Q_gov, des.R_gov, des.X_r, des.U_r,
                         max_horizon=a.governor.max_horizon)
    s = a.mpc
    mpc = NonlinearMPC(a.model, ref, a.U, N=s.horizon, Q=des.Q_mpc, R=des.R_mpc, Qf=des.Qf, beta=s.beta,
                       terminal=s.terminal, solver=solver, **kw)
    return mpc, ref, s.beta * des.Qf


def _plan_objective(mpc, ref, Qf_beta, x, t, u):
    from coordinator.mpc import targets

    XT, UR = targets(ref, t, mpc.N, mpc.terminal)
    xs = [x]
    for i in range(mpc.N):
        xs.append(mpc.model.step(xs[-1], u[i]))
    E, dU = np.array(xs[1:]) - XT, u - UR
    return (float(np.sum(E[:-1] * (E[:-1] @ mpc.Q))) + float(E[-1] @ Qf_beta @ E[-1])
            + float(np.sum(dU * (dU @ mpc.R))))


@pytest.mark.parametrize("retry", [False, True])
def test_a_step_small_only_by_the_inertia_correction_is_no_convergence(retry):
    """cstr.yaml adaptive, step 9 (the state and u^a of the closed loop, rounded): from the cold start the
    SQP runs into nodes where the model's exp blows up, the inertia correction makes the Hessian huge
    and the QP's step tiny. That is not convergence: without the retry rule the attempt fails
    (``stalled``) instead of reporting a plan whose NLP objective is many times IPOPT's; with it the
    solve is IPOPT's solution."""
    x, t, u_a = np.array([0.98313378, 0.39314991]), 9, np.array([1.95505241])
    sqp, ref, Qf_b = _scenario_mpc("sqp", retry=retry)
    ip, _, _ = _scenario_mpc("ipopt", retry=False, ipopt_tol=1e-10)
    r, e = sqp.solve(x, t, u_a, None), ip.solve(x, t, u_a, None)
    assert e.ok
    Je = _plan_objective(ip, ref, Qf_b, x, t, e.u_plan)
    if retry:
        assert r.ok and r.attempts[-1].method == "ipopt" and "stalled" in r.attempts[0].status, r.status
        assert _plan_objective(sqp, ref, Qf_b, x, t, r.u_plan) <= Je * (1 + 1e-6)
    else:
        assert not r.ok and "stalled" in r.status and "inertia correction" in r.status, r.status
