"""What ``cmda check`` reports of a scenario's couplings (issue #27): each coupling constraint's tightening by
the adaptive bounds of every agent it involves (coordinator.coupling.margins), whether the tightened set
is left non-empty, and whether the first coupled solve from the scenario's initial states is feasible.

Rows (cmda.harness.assumptions.Row, agent column ``coupling:<name>``):

* ``tightening``: separation ``d_min + mu_i,k + mu_j,k`` at ``k = 1`` (what a served step needs) and
  ``k = N`` (a plan's last element, what an agent on its buffered plan needs); budget ``U_total -
  sum_i mu^b_i,k`` at ``k = 1`` and ``N``: holds when what is left admits the agents' equilibria
  (``sum_i ||u_e,i||_1``; separation: the equilibria ``d_min + 2 mu_N`` apart);
* ``x0 keeps it``: the initial states keep the untightened constraint;
* ``coupled QP feasible``: the group's QP at step 0 from ``x0`` on the governors' references solves
  (an infeasible one makes the scenario not runnable).
"""

from __future__ import annotations

import numpy as np

from cmda.harness.assumptions import Row
from cmda.models import ancillary_gain
from coordinator.controller import scenario_mpc, shared_condensed
from coordinator.coupling import CoupledSolver, Member, groups
from coordinator.governor import Reference

FEASIBLE = "coupled QP feasible from x0"


def _gains(exp) -> dict[str, np.ndarray]:
    out = {}
    for a in exp.agents:
        g = ancillary_gain(a.model, a.x_e, a.u_e, a.mpc.Q, a.mpc.R)
        if g is not None:
            out[a.id] = np.asarray(g[0], float)
    return out


def coupling_rows(exp, designs, refs) -> list[Row]:
    if not exp.couplings:
        return []
    rows: list[Row] = []
    gains = _gains(exp)
    ids = tuple(a.id for a in exp.agents)
    fb = exp.runtime.plan_feedback
    solvers = [CoupledSolver(exp.couplings, designs, g, plan_feedback=fb, gains=gains) for g in groups(exp.couplings,
                                                                                                        ids)]
    by_name = {c.name: s for s in solvers for c in s.couplings}
    for c in exp.couplings:
        who = f"coupling:{c.name}"
        if not c.is_constraint:
            rows.append(Row(who, f"{c.kind} cost", True, f"weight {c.weight:g} over {len(c.pairs)} pairs (no "
                            "tightening: a cost)"))
            continue
        s = by_name[c.name]
        N = designs[c.agents[0]].agent.mpc.horizon
        if c.kind == "separation":
            mu = {a: s.margin(c.name, a).sep for a in c.agents}
            worst1 = max(mu[c.agents[i]][1] + mu[c.agents[j]][1] for i, j in c.pairs)
            worstN = max(mu[c.agents[i]][N] + mu[c.agents[j]][N] for i, j in c.pairs)
            C = np.asarray(c.C)
            ye = {a: C @ designs[a].agent.x_e for a in c.agents}
            gap = min(float(np.linalg.norm(ye[c.agents[i]] - ye[c.agents[j]])) for i, j in c.pairs)
            ok = gap >= c.d_min + worstN
            rows.append(Row(who, "tightening (separation)", bool(ok),
                            f"d_min {c.d_min:g} + {worst1:.4g} at k = 1, + {worstN:.4g} at k = N = {N} (the worst "
                            f"pair's mu_i + mu_j); equilibria {gap:.4g} apart"))
            y0 = {a: C @ designs[a].agent.x0 for a in c.agents}
            sep0 = min(float(np.linalg.norm(y0[c.agents[i]] - y0[c.agents[j]])) for i, j in c.pairs)
            rows.append(Row(who, "x0 keeps it", bool(sep0 >= c.d_min), f"least distance {sep0:.4g} >= {c.d_min:g}"))
        else:
            mu1 = sum(s.margin(c.name, a).budget[1] for a in c.agents)
            muN = sum(s.margin(c.name, a).budget[N] for a in c.agents)
            need = sum(float(np.abs(designs[a].agent.u_e).sum()) for a in c.agents)
            left = c.total - muN
            rows.append(Row(who, "tightening (input budget)", bool(left >= need),
                            f"U_total {c.total:g} - {mu1:.4g} at k = 1, - {muN:.4g} at k = N = {N} (sum of the "
                            f"agents' mu^b) leaves {left:.4g}; equilibria need {need:.4g}"))
    for s in solvers:
        names = ", ".join(c.name for c in s.couplings)
        if not all(isinstance(refs.get(a), Reference) for a in s.group):
            rows.append(Row(f"coupling:{names}", FEASIBLE, None, "not solved: an agent has no governor reference"))
            continue
        qp = shared_condensed({a: designs[a] for a in s.group})
        members = {}
        for a in s.group:
            mpc = scenario_mpc(designs[a], refs[a], condensed=qp.get(a), compile=False)
            m = designs[a].agent.model.m
            members[a] = Member(mpc, 0, np.asarray(designs[a].agent.x0, float), np.zeros(m), None)
        res = s.solve(members)
        slack = ", ".join(f"{k} {v:.3g}" for k, v in res.slack.items())
        rows.append(Row(f"coupling:{names}", FEASIBLE, bool(res.ok),
                        f"{len(s.group)} agents in one QP, {res.status}, {res.ms:.0f} ms; least slack: {slack or '-'}"))
    return rows
