"""The true closed loop of a coupled fleet (issue #27), in one process, lockstep: every agent's plant and
adaptive law (agent.core.step, the agents' own numeric core) and the coordinator's coupled solve
(coordinator.coupling) on the same step, no transport. What it measures: the couplings on the *true*
states and applied inputs (:func:`true_slack`), with adaptation on or off, tightening on or off, and
commands lost (``lost(aid, step)``: that step's plan does not reach the agent, which applies its
buffered plan about the state it was planned for, as agent/buffer.py does).

Under loss the coordinator does not know, when it solves, whether the command will arrive; it hedges
(``hedge=True``): each agent's new plan keeps the coupling also against every other agent's buffered
plan (the one the agent would be on without this command), tightened for that plan's age.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from agent.core import AgentParams, adaptive_component, initial_state, step
from cmda.models import ancillary_gain
from coordinator.controller import controllers
from coordinator.coupling import CoupledSolver, Member, groups
from coordinator.design import AgentDesign, design_all
from coordinator.mpc import MpcResult


@dataclass
class CoupledRun:
    ids: tuple[str, ...]
    x: np.ndarray                       # (T+1, M, d) true states
    u: np.ndarray                       # (T, M, m) applied inputs
    planned: dict[str, np.ndarray]      # per coupling: least planned slack per step (with its tightening)
    true: dict[str, np.ndarray]         # per coupling: true slack per step (>= 0: kept)
    failures: int = 0                   # coupled solves that fell back
    solve_ms: list[float] = field(default_factory=list)
    plans: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)  # step -> aid -> planned states
    lost: int = 0
    step_ms: list[float] = field(default_factory=list)  # every solve of a step together (coupled and alone)


def true_slack(couplings, ids: tuple[str, ...], x: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
    """Per coupling constraint: ``min_pairs ||C x_i - C x_j|| - d_min`` on the states ``x`` (T+1, M, d),
    ``U_total - sum_i ||u_i||_1`` on the inputs ``u`` (T, M, m)."""
    idx = {aid: i for i, aid in enumerate(ids)}
    out: dict[str, np.ndarray] = {}
    for c in couplings:
        cols = [idx[a] for a in c.agents]
        if c.kind == "separation":
            y = x[:, cols] @ np.asarray(c.C).T  # (T+1, K, p)
            ia = np.array([p[0] for p in c.pairs])
            ib = np.array([p[1] for p in c.pairs])
            out[c.name] = np.linalg.norm(y[:, ia] - y[:, ib], axis=2).min(axis=1) - c.d_min
        elif c.kind == "input_budget":
            out[c.name] = c.total - np.abs(u[:, cols]).sum(axis=(1, 2))
    return out


def _buffered(plan: MpcResult, age: int, x: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    i = min(age, plan.u_plan.shape[0] - 1)
    u = plan.u_plan[i]
    return u if gain is None else u + gain @ (x - plan.x_plan[i])


def simulate(exp, designs: dict[str, AgentDesign] | None = None, *, adapt: bool = True, tighten: bool = True,
             steps: int | None = None, lost: Callable[[str, int], bool] | None = None, hedge: bool = True,
             keep_plans: tuple[int, ...] = (), on_solve: Callable[..., None] | None = None) -> CoupledRun:
    """``on_solve(t, solver, members, result)``: called after each coupled solve (benchmarks/coupling.py)."""
    designs = designs or design_all(exp)
    ids = tuple(a.id for a in exp.agents)
    T = int(steps or exp.steps)
    ctrls = controllers(designs, adapt=adapt)
    joined = {aid: ctrls[aid].join(np.asarray(exp.agent(aid).x0, float)) for aid in ids}
    fb = exp.runtime.plan_feedback
    gains: dict[str, np.ndarray] = {}
    for a in exp.agents:
        g = ancillary_gain(a.model, a.x_e, a.u_e, a.mpc.Q, a.mpc.R)
        if g is not None:
            gains[a.id] = np.asarray(g[0], float)
    grouped = groups(exp.couplings, ids)
    solvers = [CoupledSolver(exp.couplings, designs, g, tighten=tighten, adapt=adapt, plan_feedback=fb,
                             gains=gains) for g in grouped]
    in_group = {aid for g in grouped for aid in g}
    params = {a.id: AgentParams(a.model, a.features, np.asarray(a.W, float), a.U, exp.Gamma, exp.epsilon, exp.dt,
                                adapt) for a in exp.agents}
    states = {a.id: initial_state(a.x0, a.model.m, a.features.q) for a in exp.agents}
    M, d, m = len(ids), exp.agents[0].model.d, exp.agents[0].model.m
    X = np.zeros((T + 1, M, d))
    Uapp = np.zeros((T, M, m))
    X[0] = [states[a].x for a in ids]
    last: dict[str, MpcResult | None] = {aid: None for aid in ids}         # the coordinator's last result
    held: dict[str, tuple[MpcResult, int] | None] = {aid: None for aid in ids}  # the agent's plan and its start
    names = [c.name for c in exp.couplings if c.is_constraint]
    planned = {n: np.full(T, np.nan) for n in names}
    run = CoupledRun(ids, X, Uapp, planned, {})
    for t in range(T):
        ua = {aid: adaptive_component(params[aid], states[aid])[1] for aid in ids}
        new: dict[str, MpcResult] = {}
        ms = 0.0
        for solver in solvers:
            members = {}
            for aid in solver.group:
                h = held[aid]
                hp = None
                if hedge and lost is not None and h is not None:
                    age = t - h[1]
                    if age < h[0].u_plan.shape[0]:
                        hp = (h[0].u_plan[age:], h[0].x_plan[age:], age)
                members[aid] = Member(joined[aid].mpc, t - joined[aid].offset, states[aid].x, ua[aid], last[aid],
                                      held=hp)
            res = solver.solve(members)
            if on_solve is not None:
                on_solve(t, solver, members, res)
            ms += res.ms
            run.failures += 0 if res.ok else 1
            run.solve_ms.append(res.ms)
            for n, s in res.slack.items():
                planned[n][t] = s
            new.update(res.results)
        for aid in ids:
            if aid not in in_group:
                new[aid] = ctrls[aid].command(joined[aid], t, states[aid].x, ua[aid], last[aid]).result
                ms += new[aid].solve_ms
        run.step_ms.append(ms)
        if t in keep_plans:
            run.plans[t] = {aid: new[aid].x_plan.copy() for aid in ids}
        for r, aid in enumerate(ids):
            last[aid] = new[aid]
            s = states[aid]
            if lost is not None and lost(aid, t) and held[aid] is not None:
                run.lost += 1
                plan, start = held[aid]
                u_m = _buffered(plan, t - start, s.x, gains.get(aid) if fb else None)
            else:
                held[aid] = (new[aid], t)
                u_m = new[aid].u_plan[0]
            states[aid], out = step(params[aid], s, u_m)
            Uapp[t, r] = out.u
            X[t + 1, r] = states[aid].x
    run.true = true_slack(exp.couplings, ids, X, Uapp)
    return run
