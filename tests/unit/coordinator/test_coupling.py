"""The coupled solve of a group (coordinator/coupling.py, issue #27) against a monolithic exact solve: the
same fleet problem written independently in states and inputs (multiple shooting, every agent's cost,
the couplings on the states) and solved by IPOPT to 1e-10; the condensed group QP (OSQP, eps 1e-9)
must give the same plans. Also: the tightening margins, the groups, the fallback of an infeasible QP."""

from __future__ import annotations

import copy
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from cmda.scenario.load import parse_experiment, read_scenario_data
from coordinator.controller import scenario_mpc, shared_condensed
from coordinator.coupling import CoupledSolver, Member, groups, margins
from coordinator.design import design_all
from coordinator.governor import solve_governor

ROOT = Path(__file__).resolve().parents[3]
# agents close together and closing: the separation binds within the horizon
STATES = {"v1": [-1.3, 0.0, 1.0, 0.0], "v2": [1.3, 0.05, -1.0, 0.0], "v3": [0.0, 3.0, 0.0, -0.5],
          "v4": [0.0, -3.0, 0.0, 0.5]}
UA = {"v1": [0.1, -0.05], "v2": [-0.2, 0.1], "v3": [0.05, 0.05], "v4": [0.0, -0.1]}


def _fleet(couplings, horizon=8):
    data, src = read_scenario_data(ROOT / "scenarios" / "formation.yaml")
    data = copy.deepcopy(data)
    data["mpc"]["horizon"] = horizon
    data["couplings"] = couplings
    exp = parse_experiment(data, src)
    ds = design_all(exp)
    qp = shared_condensed(ds)
    refs, members = {}, {}
    for a in exp.agents:
        d = ds[a.id]
        refs[a.id] = solve_governor(a.model, a.x0, a.x_e, a.u_e, a.governor.horizon, d.Q_gov, d.R_gov, d.X_r, d.U_r)
        mpc = scenario_mpc(d, refs[a.id], condensed=qp[a.id])
        members[a.id] = Member(mpc, 3, np.array(STATES[a.id]), np.array(UA[a.id]), None)
    return exp, ds, refs, members


def _monolithic(exp, ds, refs, members):
    """The fleet's problem in (x, u, s), exact (IPOPT), with the half-planes of the current positions."""
    opti = ca.Opti()
    ids = [a.id for a in exp.agents]
    N = exp.agents[0].mpc.horizon
    X, U, cost = {}, {}, 0
    for a in exp.agents:
        d = ds[a.id]
        X[a.id], U[a.id] = opti.variable(4, N + 1), opti.variable(2, N)
        x, u = X[a.id], U[a.id]
        opti.subject_to(x[:, 0] == members[a.id].x)
        xr, ur = refs[a.id].window(members[a.id].k, N)
        for k in range(N):
            opti.subject_to(x[:, k + 1] == a.model.A @ x[:, k] + a.model.B @ u[:, k])
            opti.subject_to(opti.bounded(a.U.lo - members[a.id].u_a, u[:, k], a.U.hi - members[a.id].u_a))
            du = u[:, k] - ur[k]
            cost += ca.mtimes([du.T, a.mpc.R, du])
            if k >= 1:
                dx = x[:, k] - xr[k]
                cost += ca.mtimes([dx.T, a.mpc.Q, dx])
        dx = x[:, N] - a.x_e
        cost += a.mpc.beta * ca.mtimes([dx.T, d.Qf, dx])
    for c in exp.couplings:
        if c.kind in ("formation", "consensus"):
            for i, j in c.pairs:
                a, b = c.agents[i], c.agents[j]
                for k in range(1, N + 1):
                    r = c.C @ (X[a][:, k] - X[b][:, k]) - (c.offsets[i] - c.offsets[j])
                    cost += c.weight * ca.sumsqr(r)
        elif c.kind == "input_budget":
            S = {a: opti.variable(2, N) for a in c.agents}
            for a in c.agents:
                ua = np.array(members[a].u_a)
                for k in range(N):
                    applied = U[a][:, k] + (ua if k == 0 else 0)
                    opti.subject_to(S[a][:, k] >= applied)
                    opti.subject_to(S[a][:, k] >= -applied)
            for k in range(N):
                opti.subject_to(sum(ca.sum1(S[a][:, k]) for a in c.agents) <= c.total)
        else:
            for i, j in c.pairs:
                a, b = c.agents[i], c.agents[j]
                n = (c.C @ members[a].x - c.C @ members[b].x)
                n = n / np.linalg.norm(n)
                for k in range(1, N + 1):
                    opti.subject_to(ca.dot(n, c.C @ (X[a][:, k] - X[b][:, k])) >= c.d_min)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": 1e-11, "sb": "yes"})
    sol = opti.solve()
    return {a: np.atleast_2d(sol.value(U[a])).T for a in ids}, {a: sol.value(X[a]).T for a in ids}


SEP = {"name": "apart", "kind": "separation", "output": [[1, 0, 0, 0], [0, 1, 0, 0]], "d_min": 1.5}
BUDGET = {"name": "budget", "kind": "input_budget", "total": 3.0}
FLOCK = {"name": "flock", "kind": "consensus", "output": [[0, 0, 1, 0], [0, 0, 0, 1]], "weight": 1.0}
FORM = {"name": "form", "kind": "formation", "agents": ["v1", "v2"], "output": [[1, 0, 0, 0], [0, 1, 0, 0]],
        "weight": 0.5, "offsets": {"v1": [-1.0, 0.0], "v2": [1.0, 0.0]}}


@pytest.mark.parametrize("couplings", [[BUDGET], [FLOCK, FORM], [SEP], [SEP, BUDGET, FLOCK]],
                         ids=["budget", "costs", "separation", "all"])
def test_the_coupled_qp_equals_the_monolithic_exact_solve(couplings):
    exp, ds, refs, members = _fleet(couplings)
    solver = CoupledSolver(exp.couplings, ds, [a.id for a in exp.agents], tighten=False)
    res = solver.solve(members)
    assert res.ok, res.status
    U, X = _monolithic(exp, ds, refs, members)
    for aid in U:
        scale = 1.0 + np.abs(U[aid]).max()
        assert np.abs(res.results[aid].u_plan - U[aid]).max() <= 1e-5 * scale
        assert np.abs(res.results[aid].x_plan - X[aid]).max() <= 1e-5 * (1.0 + np.abs(X[aid]).max())
    for name, slack in res.slack.items():
        assert slack >= 0.0, name
    if any(c["kind"] == "separation" for c in couplings):  # the linearization is conservative: the true one holds
        assert res.slack["apart"] < 1e-4  # and it binds here, so the test says something
        P = {a: r.x_plan[1:, :2] for a, r in res.results.items()}
        ids = list(P)
        least = min(np.linalg.norm(P[a] - P[b], axis=1).min() for i, a in enumerate(ids) for b in ids[i + 1:])
        assert least >= 1.5 - 1e-9


def test_the_budget_binds_and_is_kept_on_the_applied_inputs():
    exp, ds, refs, members = _fleet([BUDGET])
    res = CoupledSolver(exp.couplings, ds, [a.id for a in exp.agents], tighten=False).solve(members)
    applied = [np.abs(res.results[a].u_plan[0] + members[a].u_a).sum() for a in members]
    assert sum(applied) <= 3.0 + 1e-9
    unc = {a: members[a].mpc.solve(members[a].x, members[a].k, members[a].u_a, None) for a in members}
    assert sum(np.abs(unc[a].u_plan[0] + members[a].u_a).sum() for a in members) > 3.0  # alone they overspend


def test_margins_grow_from_one_step_of_the_residual():
    exp, ds, _, _ = _fleet([SEP])
    d = ds["v1"]
    C = exp.couplings[0].C
    K = np.array([[-1.0, 0, -1.5, 0], [0, -1.0, 0, -1.5]])
    mg = margins(d, C, K_f=K)
    r_max = 1.0 * 0.3 * 1.0  # sqrt(kappa) w_bound delta_phi, Gamma = 0.2 I
    assert mg.r_max == pytest.approx(r_max)
    assert mg.sep[0] == 0 and mg.sep[1] == pytest.approx(np.linalg.norm(C @ d.agent.model.B, 2) * r_max)
    assert np.all(np.diff(mg.sep) > 0) and mg.budget[0] == 0
    assert mg.budget[1] == pytest.approx(np.sqrt(2) * (d.ua_max + np.linalg.norm(K, 2) * 0.1 * r_max), rel=1e-3)
    off = margins(d, C, adapt=False, K_f=K)
    assert off.r_max == pytest.approx(0.3) and off.ua_max == 0.0
    open_loop = margins(d, C, plan_feedback=False, K_f=K)
    assert open_loop.sep[-1] > mg.sep[-1]  # without the plan's feedback the error grows faster


def test_an_infeasible_group_falls_back_to_each_shifted_previous_plan():
    exp, ds, _, members = _fleet([dict(BUDGET, total=0.5)])
    solver = CoupledSolver(exp.couplings, ds, [a.id for a in exp.agents], tighten=True)  # mu^b > 0.5 at k >= 1
    res = solver.solve(members)
    assert not res.ok
    for a, r in res.results.items():
        assert not r.ok and np.all(r.x_plan == members[a].x)  # no previous plan: held state, reference inputs


def test_groups_are_the_connected_agents():
    class C:
        def __init__(self, *agents):
            self.agents = agents

    gs = groups([C("a", "b"), C("c", "d"), C("b", "e")], ids=["a", "b", "c", "d", "e", "f"])
    assert gs == [("a", "b", "e"), ("c", "d")]
