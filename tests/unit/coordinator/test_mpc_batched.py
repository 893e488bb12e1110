"""The batched linear MPC (one design, many agents) against DAQP and tight OSQP; the shared condensed QP."""

from __future__ import annotations

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmda.models import Box
from coordinator.governor import Reference
from coordinator.mpc import (
    BatchedLinearMPC,
    LinearMPC,
    MpcResult,
    build_condensed,
    lqr_terminal_weight,
    solve_box_qp_batch,
    targets,
)
from coordinator.mpc.batched import spd_solve_batch

WR_A = np.array([[1.0, 0.05], [0.0, 1.0]])
WR_B = np.array([[0.0], [0.05]])
N = 20
Q, R = np.eye(2), 0.1 * np.eye(1)
U = Box(np.array([-60.0]), np.array([60.0]))


@pytest.fixture(scope="module")
def design():
    return build_condensed(WR_A, WR_B, N, Q, R, lqr_terminal_weight(WR_A, WR_B, Q, R), beta=1.0)


def wr_ref(x0, L=40, seed=0):
    """A (not necessarily optimal) nominal reference: LQR-like decay from x0 over L steps."""
    rng = np.random.default_rng(seed)
    K = np.array([[3.0, 2.5]])
    xs, us = [np.asarray(x0, float)], []
    for _ in range(L):
        u = np.clip(-K @ xs[-1] + rng.normal(0, 1.0, 1), -50, 50)
        us.append(u)
        xs.append(WR_A @ xs[-1] + WR_B @ u)
    return Reference(np.array(xs), np.array(us), np.zeros(2), np.zeros(1), 0.0, 0.0, "test")


def test_lqr_terminal_weight_is_the_dare_fixed_point():
    P = lqr_terminal_weight(WR_A, WR_B, Q, R)
    K = np.linalg.solve(R + WR_B.T @ P @ WR_B, WR_B.T @ P @ WR_A)
    np.testing.assert_allclose(Q + WR_A.T @ P @ (WR_A - WR_B @ K), P, rtol=1e-9)


def test_condensed_cost_equals_rollout_cost(design):
    """``1/2 u'Hu + q'u + c`` is half the MPC cost of the rolled-out plan (both terminal options)."""
    rng = np.random.default_rng(3)
    ref = wr_ref([-10.0, 6.0])
    Qf = lqr_terminal_weight(WR_A, WR_B, Q, R)
    for term in ("equilibrium", "reference"):
        XT, UR = targets(ref, 7, N, term)
        x0 = np.array([3.0, -2.0])
        q = design.linear_term(x0, XT, UR)
        costs = []
        for _ in range(3):
            u = rng.normal(0, 10, (N, 1))
            xs = design.predict(x0, u)
            J = sum((xs[i] - XT[i - 1]) @ Q @ (xs[i] - XT[i - 1]) for i in range(1, N))
            J += (xs[N] - XT[-1]) @ Qf @ (xs[N] - XT[-1]) + sum((u[i] - UR[i]) @ R @ (u[i] - UR[i]) for i in range(N))
            costs.append(0.5 * J - (0.5 * u.ravel() @ design.H @ u.ravel() + q @ u.ravel()))
        assert np.ptp(costs) < 1e-8 * max(1.0, abs(costs[0]))  # the difference is a constant


@pytest.mark.parametrize("terminal", ["equilibrium", "reference"])
def test_reference_table_equals_direct_terms(design, terminal):
    ref = wr_ref([12.0, -4.0], L=30)
    mpc = LinearMPC(design, ref, U, terminal=terminal)
    for t in (0, 5, 10, 29, 30, 31, 80):
        XT, UR = targets(ref, t, N, terminal)
        np.testing.assert_allclose(design.Fx @ ref.x[0] + mpc._qref[min(t, mpc.L)],
                                   design.linear_term(ref.x[0], XT, UR), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("terminal", ["equilibrium", "reference"])
def test_daqp_equals_tight_osqp_with_saturation(design, terminal):
    ref = wr_ref([-25.0, 14.0])
    d = LinearMPC(design, ref, U, terminal=terminal, qp="daqp")
    o = LinearMPC(design, ref, U, terminal=terminal, qp="osqp", osqp_eps=1e-10)
    rng = np.random.default_rng(5)
    n_sat = 0
    prev_d = prev_o = None
    for t in range(15):
        x = rng.uniform([-30, -15], [30, 15])
        ua = rng.uniform(-30, 30, 1)
        rd, ro = d.solve(x, t, ua, prev_d), o.solve(x, t, ua, prev_o)
        prev_d, prev_o = rd, ro
        assert rd.ok and ro.ok, (rd.status, ro.status)
        assert np.max(np.abs(rd.u_plan - ro.u_plan)) < 1e-5
        n_sat += int(np.any(np.isclose(rd.u_plan, U.hi - ua)) or np.any(np.isclose(rd.u_plan, U.lo - ua)))
    assert n_sat >= 3  # the bounds were active in several of these problems


def _random_spd(rng, n, cond):
    Qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Qm * np.geomspace(1.0, cond, n)) @ Qm.T


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 14), M=st.integers(1, 12),
       cond=st.sampled_from([1.0, 10.0, 1e3, 1e5]), width=st.floats(0.05, 5.0), warm=st.booleans())
def test_batched_equals_daqp_on_random_problems(seed, n, M, cond, width, warm):
    """Random SPD Hessians, linear terms and boxes (bounds active or not), warm start or not: the
    batched solver == DAQP within 1e-7 relative to the solution's scale (measured: ~1e-12 at cond 1e5)."""
    rng = np.random.default_rng(seed)
    H = _random_spd(rng, n, cond)
    Hinv = np.linalg.inv(H)
    q = rng.normal(0, 1, (M, n)) * np.sqrt(cond)
    c = rng.normal(0, 1, (M, n))
    lo, hi = c - width, c + width
    up0 = lw0 = None
    if warm:
        up0 = rng.random((M, n)) < 0.3
        lw0 = (rng.random((M, n)) < 0.3) & ~up0
    s = solve_box_qp_batch(H, Hinv, q, lo, hi, up0, lw0)
    A0 = np.zeros((0, n))
    for k in range(M):
        x, _, flag, _ = daqp.solve(H, q[k], A0, hi[k], lo[k])
        assert flag >= 1
        scale = max(1.0, float(np.max(np.abs(x))))
        assert np.max(np.abs(s.u[k] - x)) <= 1e-7 * scale, (k, s.iterations[k], np.max(np.abs(s.u[k] - x)))
    assert np.all(s.u >= lo) and np.all(s.u <= hi)


def test_spd_solve_batch_vectorized_path():
    rng = np.random.default_rng(0)
    S = np.stack([_random_spd(rng, 7, 100.0) for _ in range(9)])
    b = rng.normal(size=(9, 7))
    np.testing.assert_allclose(np.einsum("kij,kj->ki", S, spd_solve_batch(S, b)), b, atol=1e-10)


@pytest.mark.parametrize("terminal", ["equilibrium", "reference"])
def test_batched_mpc_equals_per_agent_daqp_in_closed_loop(design, terminal):
    M = 12
    rng = np.random.default_rng(11)
    refs = [wr_ref(rng.uniform([-28, -14], [28, 14]), L=30, seed=k) for k in range(M)]
    bat = BatchedLinearMPC(design, refs, U.lo, U.hi, terminal=terminal)
    per = [LinearMPC(design, r, U, terminal=terminal) for r in refs]
    X = np.stack([r.x[0] for r in refs])
    prev_b, prev_p = None, [None] * M
    active = 0
    for t in range(25):
        UA = rng.uniform(-20, 20, (M, 1))
        rb = bat.solve(X, t, UA, prev_b)
        rp = [per[k].solve(X[k], t, UA[k], prev_p[k]) for k in range(M)]
        prev_b, prev_p = rb, rp
        assert rb.ok.all()
        for k in range(M):
            assert np.max(np.abs(rb.u_plan[k] - rp[k].u_plan)) < 1e-8
            np.testing.assert_allclose(rb.x_plan[k], rp[k].x_plan, atol=1e-8)
            assert isinstance(rb.result(k), MpcResult)
        active += int((rb.iterations > 0).sum())
        u = np.clip(rb.u_plan[:, 0] + UA, U.lo, U.hi)
        X = X @ WR_A.T + u @ WR_B.T
    assert active >= 5  # the constrained path was exercised


def test_batched_fallback_is_per_agent(design, monkeypatch):
    """An agent whose batched answer is outside its box (forced) gets the shifted previous plan, ok=False;
    the others keep their exact plans."""
    import coordinator.mpc.batched as B

    refs = [wr_ref([5.0, 0.0], seed=1), wr_ref([-5.0, 2.0], seed=2)]
    bat = BatchedLinearMPC(design, refs, U.lo, U.hi)
    X = np.stack([r.x[0] for r in refs])
    r0 = bat.solve(X, 0, np.zeros((2, 1)), None)
    real = B.solve_box_qp_batch

    def bad(*a, **k):
        s = real(*a, **k)
        u = s.u.copy()
        u[1] = 500.0
        return B.BoxQPSolution(u, s.upper, s.lower, s.iterations, s.n_fallback_qp)

    monkeypatch.setattr(B, "solve_box_qp_batch", bad)
    r1 = bat.solve(X, 1, np.array([[0.0], [10.0]]), r0)
    assert r1.ok.tolist() == [True, False] and "1 fallback" in r1.status
    np.testing.assert_allclose(r1.u_plan[1], np.clip(np.vstack([r0.u_plan[1, 1:], r0.u_plan[1, -1:]]), -70, 50))
