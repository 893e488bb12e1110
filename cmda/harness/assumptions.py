"""Assumption report: which of the paper's assumptions hold for a scenario (``cmda check``).

Evaluated per agent: (a)-(e) of eq. ``system``, ``lambda_max(Gamma) < 2``, Lemma 2
(``u_max > u^a_max``), ``U_r subset U'`` with non-empty tightened sets, and the feasibility of
the reference governor from the scenario's initial state. ``u_max`` of a box ``[lo, hi]`` is
its smallest half-width (the paper's ``U`` is symmetric).

Every row is computed; none is asserted. A row is ``holds`` or ``FAILS`` only when every number
it depends on was computed and is finite; otherwise it is ``unknown``, with the reason. The
model bounds (``delta_g``, ``L_f``, ``L_g``, ``w_max``) come from :func:`coordinator.bounds.model_bounds`,
on an integration of the model's ODE accurate on all of ``X`` (generated C, cached; CasADi's VM
without a compiler); for an ODE model the scenario's own integration is compared with that
reference. ``cmda run`` skips the model bounds (seconds for an ODE model): its rows then say "not
computed here", never "holds".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmda.scenario.experiment import AgentSpec, Experiment
from coordinator.bounds import Bound, model_bounds, not_computed
from coordinator.design import AgentDesign, design_agent, nominal
from coordinator.governor import GovernorInfeasible, Reference, solve_governor
from coordinator.mpc.codegen import compile_externals

MODEL_TOL = 1e-6  # the scenario's integration against the reference: max abs error over X x U


@dataclass(frozen=True)
class Row:
    agent: str
    name: str
    holds: bool | None  # None: unknown (not computed, non-finite or not converged): never printed as "holds"
    detail: str


def _unknown_reason(*bounds: Bound) -> str | None:
    bad = [b.detail for b in bounds if not b.known]
    return "; ".join(dict.fromkeys(bad)) if bad else None


def feature_bound_status(spec: AgentSpec) -> str:
    """``delta_phi`` of the built-in features is exact (sin t: 1; wing rock: attained at a corner of X)."""
    return "exact" if spec.features.kind in ("sin_t", "wingrock") else "estimate (grid maximum)"


def _bounds_not_computed() -> dict[str, Bound]:
    b = not_computed("not computed here (`cmda check` computes the model bounds)")
    return {"L_f": b, "L_g": b, "w_max": b, "delta_g": b, "model_error": b}


def agent_rows(exp: Experiment, spec: AgentSpec, design: AgentDesign | None = None, *,
               governor: bool = True, bounds: bool = True,
               ref: Reference | GovernorInfeasible | None = None) -> list[Row]:
    d = design or design_agent(exp, nominal(spec))
    aid = spec.id
    rows: list[Row] = []
    half = float(np.min((spec.U.hi - spec.U.lo) / 2))
    wb = spec.w_bound
    ok_a = bool(spec.X.contains(spec.x0) and spec.X.contains(spec.x_e) and spec.U.contains(spec.u_e))
    rows.append(Row(aid, "(a) x0 in X, x_e in X, u_e in U", ok_a, f"x0={spec.x0.tolist()}"))
    dphi_ok = bool(np.isfinite(d.delta_phi))
    h_max = wb * d.delta_phi if dphi_ok else float("nan")
    mb = (model_bounds(spec.model, spec.X, spec.U, h_max if dphi_ok else 0.0, compile=compile_externals)
          if bounds else _bounds_not_computed())
    if spec.model.ode is not None:
        err = mb["model_error"]  # computed: a non-finite error (the map blows up where the reference does not) FAILS
        ok = None if err.status == "unknown" else bool(err.value <= MODEL_TOL)
        rows.append(Row(aid, "model: its integration is accurate on X", ok, err.detail))
    Lf, Lg = mb["L_f"], mb["L_g"]
    why = _unknown_reason(Lf, Lg)
    rows.append(Row(aid, "(b) f, g Lipschitz on X", None if why else True,
                    why or f"L_f ~ {Lf.value:.4g}, L_g ~ {Lg.value:.4g} ({Lf.status}, {Lg.status})"))
    wm = mb["w_max"]
    why = _unknown_reason(wm) or (None if dphi_ok else "delta_phi not computed")
    rows.append(Row(aid, "(c) g h bounded (w_max)", None if why else True,
                    why or f"w_max = max ||F(x, u + h) - F(x, u)||_inf = {wm.value:.4g} ({wm.status}), "
                           f"|h| <= w_bound delta_phi = {h_max:.4g}"))
    dg = mb["delta_g"]
    why = _unknown_reason(dg) or (None if dphi_ok else "delta_phi not computed")
    rows.append(Row(aid, "(d) delta_g, delta_phi", None if why else True,
                    why or f"delta_g = {dg.value:.4g} ({dg.status}), delta_phi = {d.delta_phi:.4g} "
                           f"({feature_bound_status(spec)})"))
    need = 2 * wb * d.delta_phi
    # the paper's (e) is on ||W||_F; the coordinator knows only its bound w_bound >= ||W||_F (next row)
    rows.append(Row(aid, "(e) u_max > 2 w_bound delta_phi", bool(half > need) if dphi_ok else None,
                    f"u_max = {half:.4g}, 2 w_bound delta_phi = {need:.4g} (w_bound = {wb:.4g})"))
    true_norm = float(np.linalg.norm(spec.W))
    rows.append(Row(aid, "w_bound >= ||W||_F (plant truth)", wb >= true_norm - 1e-12,
                    f"w_bound = {wb:.4g}, ||W||_F = {true_norm:.4g}"))
    lam = np.linalg.eigvalsh(exp.Gamma)
    rows.append(Row(aid, "lambda_max(Gamma) < 2", bool(lam[-1] < 2), f"lambda = {np.round(lam, 6).tolist()}"))
    rows.append(Row(aid, "Lemma 2: u_max > u^a_max", bool(half > d.ua_max) if np.isfinite(d.ua_max) else None,
                    f"u^a_max = {d.ua_max:.4g}, u_max = {half:.4g}"))
    up = d.U_prime
    ur = d.U_r
    nonempty = bool(np.all(d.X_r.lo <= d.X_r.hi) and np.all(ur.lo <= ur.hi))
    inside = bool(not d.U_prime_empty and np.all(ur.lo >= up.lo - 1e-12) and np.all(ur.hi <= up.hi + 1e-12))
    rows.append(Row(aid, "U_r subset U', tightened sets non-empty", inside and nonempty,
                    f"U' = [{_fmt(up.lo)}, {_fmt(up.hi)}], U_r = [{_fmt(ur.lo)}, {_fmt(ur.hi)}], "
                    f"X_r = [{_fmt(d.X_r.lo)}, {_fmt(d.X_r.hi)}] ({d.tightening.get('mode')})"))
    if governor:
        rows.append(governor_row(exp, spec, d, ref))
    return rows


def governor_row(exp: Experiment, spec: AgentSpec, d: AgentDesign,
                 ref: Reference | GovernorInfeasible | None = None) -> Row:
    """The governor's feasibility from ``x0``; ``ref``: its result already computed (cmda.harness.build.references)."""
    g = spec.governor
    if ref is None:
        try:
            ref = solve_governor(spec.model, spec.x0, spec.x_e, spec.u_e, g.horizon, d.Q_gov, d.R_gov, d.X_r, d.U_r,
                                 max_horizon=g.max_horizon)
        except GovernorInfeasible as exc:
            ref = exc
    if isinstance(ref, GovernorInfeasible):
        return Row(spec.id, "governor feasible", False, str(ref))
    return Row(spec.id, "governor feasible", True, f"N = {g.horizon}, cost {ref.cost:.4g}, {ref.solve_ms:.0f} ms")


def _fmt(v: np.ndarray) -> str:
    return ", ".join(f"{x:.4g}" for x in np.atleast_1d(v))


def report(exp: Experiment, designs: dict[str, AgentDesign] | None = None, *, bounds: bool = True,
           refs: dict[str, Reference | GovernorInfeasible] | None = None) -> list[Row]:
    """All rows; ``bounds=False`` skips the model bounds, which are then ``unknown`` ("not computed here");
    ``refs``: the governors' results already computed."""
    rows = []
    for a in exp.agents:
        rows.extend(agent_rows(exp, a, (designs or {}).get(a.id), bounds=bounds, ref=(refs or {}).get(a.id)))
    return rows


def format_rows(rows: list[Row]) -> str:
    lines = []
    for r in rows:
        mark = {True: "holds  ", False: "FAILS  ", None: "unknown"}[r.holds]
        lines.append(f"  [{r.agent}] {mark} {r.name}: {r.detail}")
    return "\n".join(lines)


def runnable(rows: list[Row]) -> bool:
    # a coupled group's QP that is infeasible from x0 (cmda.harness.coupling_check) is not runnable either
    return all(r.holds for r in rows if r.name == "governor feasible") and \
        all(r.holds is not False for r in rows if r.name == "coupled QP feasible from x0")
