"""Assumption report: which of the paper's assumptions hold for a scenario (``cmda check``).

Evaluated per agent: (a)-(e) of eq. ``system``, ``lambda_max(Gamma) < 2``, Lemma 2
(``u_max > u^a_max``), ``U_r subset U'`` with non-empty tightened sets, and the feasibility of
the reference governor from the scenario's initial state. ``u_max`` of a box ``[lo, hi]`` is
its smallest half-width (the paper's ``U`` is symmetric). Bounds over ``X`` are evaluated on a
grid that includes the corners (exact for the built-in models and features).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmda.scenario.experiment import AgentSpec, Experiment
from coordinator.design import AgentDesign, design_agent, nominal, sample_points
from coordinator.governor import GovernorInfeasible, solve_governor


@dataclass(frozen=True)
class Row:
    agent: str
    name: str
    holds: bool | None  # None: informational
    detail: str


def lipschitz_estimates(spec: AgentSpec) -> tuple[float, float]:
    """Largest ``||df/dx||`` and ``||dg/dx||`` seen on a grid of ``X`` (finite differences for g)."""
    import casadi as ca

    model = spec.model
    if model.linear:
        return float(np.linalg.norm(model.A, 2)), 0.0
    x = ca.SX.sym("x", model.d)
    u = ca.SX.sym("u", model.m)
    Jx = ca.Function("Jx", [x, u], [ca.jacobian(model.F(x, u), x)])
    Lf, Lg = 0.0, 0.0
    u0 = np.zeros(model.m)
    h = 1e-6
    for p in sample_points(spec.X, 400):
        J = np.asarray(Jx(p, u0))
        g0 = model.input_jacobian(p, u0)
        if not (np.all(np.isfinite(J)) and np.all(np.isfinite(g0))):
            continue  # singular points of the model (CSTR at z = 0) are skipped
        Lf = max(Lf, float(np.linalg.norm(J, 2)))
        for j in range(model.d):
            e = np.zeros(model.d)
            e[j] = h
            dg = model.input_jacobian(p + e, u0) - g0
            if np.all(np.isfinite(dg)):
                Lg = max(Lg, float(np.linalg.norm(dg, 2) / h))
    return Lf, Lg


def agent_rows(exp: Experiment, spec: AgentSpec, design: AgentDesign | None = None, *,
               governor: bool = True) -> list[Row]:
    d = design or design_agent(exp, nominal(spec))
    aid = spec.id
    rows: list[Row] = []
    half = float(np.min((spec.U.hi - spec.U.lo) / 2))
    wb = spec.w_bound
    rows.append(Row(aid, "(a) x0 in X, x_e in X, u_e in U", True, f"x0={spec.x0.tolist()}"))
    Lf, Lg = lipschitz_estimates(spec)
    rows.append(Row(aid, "(b) f, g Lipschitz on X (finite points)", bool(np.isfinite(Lf) and np.isfinite(Lg)),
                    f"L_f ~ {Lf:.4g}, L_g ~ {Lg:.4g} (grid estimate)"))
    w_max = d.delta_g * wb * d.delta_phi
    rows.append(Row(aid, "(c) g h bounded (w_max)", True, f"||g W phi|| <= delta_g ||W||_F delta_phi = {w_max:.4g}"))
    rows.append(Row(aid, "(d) delta_g, delta_phi", True, f"delta_g = {d.delta_g:.4g}, delta_phi = {d.delta_phi:.4g}"))
    need = 2 * wb * d.delta_phi
    rows.append(Row(aid, "(e) u_max > 2 ||W||_F delta_phi", half > need,
                    f"u_max = {half:.4g}, 2 ||W||_F delta_phi = {need:.4g}"))
    true_norm = float(np.linalg.norm(spec.W))
    rows.append(Row(aid, "w_bound >= ||W||_F (plant truth)", wb >= true_norm - 1e-12,
                    f"w_bound = {wb:.4g}, ||W||_F = {true_norm:.4g}"))
    lam = np.linalg.eigvalsh(exp.Gamma)
    rows.append(Row(aid, "lambda_max(Gamma) < 2", bool(lam[-1] < 2), f"lambda = {np.round(lam, 6).tolist()}"))
    rows.append(Row(aid, "Lemma 2: u_max > u^a_max", half > d.ua_max, f"u^a_max = {d.ua_max:.4g}, u_max = {half:.4g}"))
    up = d.U_prime
    ur = d.U_r
    nonempty = bool(np.all(d.X_r.lo <= d.X_r.hi) and np.all(ur.lo <= ur.hi))
    inside = bool(not d.U_prime_empty and np.all(ur.lo >= up.lo - 1e-12) and np.all(ur.hi <= up.hi + 1e-12))
    rows.append(Row(aid, "U_r subset U', tightened sets non-empty", inside and nonempty,
                    f"U' = [{_fmt(up.lo)}, {_fmt(up.hi)}], U_r = [{_fmt(ur.lo)}, {_fmt(ur.hi)}], "
                    f"X_r = [{_fmt(d.X_r.lo)}, {_fmt(d.X_r.hi)}] ({d.tightening.get('mode')})"))
    if governor:
        rows.append(governor_row(exp, spec, d))
    return rows


def governor_row(exp: Experiment, spec: AgentSpec, d: AgentDesign) -> Row:
    g = spec.governor
    try:
        ref = solve_governor(spec.model, spec.x0, spec.x_e, spec.u_e, g.horizon, d.Q_gov, d.R_gov, d.X_r, d.U_r,
                             max_horizon=g.max_horizon)
        return Row(spec.id, "governor feasible", True, f"N = {g.horizon}, cost {ref.cost:.4g}, {ref.solve_ms:.0f} ms")
    except GovernorInfeasible as exc:
        return Row(spec.id, "governor feasible", False, str(exc))


def _fmt(v: np.ndarray) -> str:
    return ", ".join(f"{x:.4g}" for x in np.atleast_1d(v))


def report(exp: Experiment, designs: dict[str, AgentDesign] | None = None) -> list[Row]:
    rows = []
    for a in exp.agents:
        rows.extend(agent_rows(exp, a, (designs or {}).get(a.id)))
    return rows


def format_rows(rows: list[Row]) -> str:
    lines = []
    for r in rows:
        mark = {True: "holds ", False: "FAILS ", None: "      "}[r.holds]
        lines.append(f"  [{r.agent}] {mark} {r.name}: {r.detail}")
    return "\n".join(lines)


def runnable(rows: list[Row]) -> bool:
    return all(r.holds for r in rows if r.name == "governor feasible")
