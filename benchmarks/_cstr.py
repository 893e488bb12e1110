"""CSTR tracking NMPC (issue #23): every nonlinear ``mpc.solver`` option against do-mpc on the same problem
and against exact IPOPT (tol 1e-10, several starts), per CSTR scenario, in 400-step closed loops.

    .venv/bin/python benchmarks/performance.py --only cstr [--out DIR]   # the tables (docs/performance.md)

* Scenarios ``cstr`` (W = 2), ``cstr_assumptions`` (W = 0.01) and ``cstr_outage`` (``cstr`` with the
  10 s blackout of both links at t = 150 s: during steps 300..319 the coordinator solves on its
  nominal prediction of the state (``observation_policy: predict``) and its commands are lost, the
  agent plays the buffered plan), each adaptive and baseline (``K = 0``), the scenario's 400 steps.
* The loop is the runtime's: the agent's plant (``agent.plant.plant_step``: the nominal RK4 map with
  the true matched disturbance ``W sin t``) and adaptive law (``ut = g(x, u - u^a)^+ (x+ - F(x, u -
  u^a))``, ``K -= Gamma ut phi' / (eps + |phi|^2)``); it reproduces ``cmda run``'s trajectory. Cost:
  ``sum_t ||x_t - x^r_t||_Q^2 + ||u^m_t - u^r_t||_R^2`` along the loop (the MPC's stage cost).
* Options ``sqp`` (the default), ``rti``, ``ipopt``: built by :func:`coordinator.controller.scenario_mpc`,
  the function the coordinator builds its MPC with (the scenario's ``mpc.*`` settings and retry rule).
  do-mpc 5.1.2 is configured for the same problem (``_dompc.py``). Exact IPOPT (``_exact.py``): tol
  1e-10, 3000 iterations, from the shifted primal-dual warm start, from the cold start at every
  step, and the best (lowest objective) of four starts at every step (warm, cold, all inputs at
  the lower and at the upper bound). "best exact" below is the lowest closed-loop cost of the three.
* All loops of a scenario advance in lockstep, the order rotated every step, so load changes hit
  them alike; ``solve_ms`` is ``perf_counter`` around ``solve()``; statistics leave out step 0 (the
  cold start). Timings are ratios within one table.
* Replay: every option on exact IPOPT (warm)'s own closed loop (its states, ``u^a``, times),
  warm-started from its own previous result: in how many steps its plan differs (max |du| > 1e-4)
  and whether it is then a better or a worse local solution (NLP objective).
* Profile (a separate pass, the default's own loop): time in the generated C functions (model,
  derivatives, condensing data, line search), in DAQP, in the condensed QP and positivity check
  (hand-written C), in the IPOPT retries, and the rest (Python), per iteration.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OPTIONS = ("sqp", "rti", "ipopt")
SCENARIOS = ("cstr", "cstr_assumptions", "cstr_outage")
STEPS = 400
COST_TOL = 1e-3  # the one-sided rule: no worse than the best exact closed loop + 0.1 %


def stats(v: Any) -> dict[str, float]:
    a = np.asarray(v, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "max": float(a.max())}


def setup(scen: str):
    from cmda.scenario.load import load_experiment
    from coordinator.design import design_agent
    from coordinator.governor import solve_governor

    exp = load_experiment(ROOT / "scenarios" / f"{scen}.yaml")
    a = exp.agents[0]
    des = design_agent(exp, a)
    ref = solve_governor(a.model, a.x0, a.x_e, a.u_e, a.governor.horizon, des.Q_gov, des.R_gov, des.X_r, des.U_r,
                         max_horizon=a.governor.max_horizon)
    return exp, a, des, ref


def outage_steps(exp: Any) -> tuple[set[int], set[int]]:
    """The steps whose observation (uplink) and command (downlink) the scenario's outages lose."""
    links = exp.agents[0].links
    out: tuple[set[int], set[int]] = (set(), set())
    for way, link in enumerate(links or ()):
        for o in link.outages:
            t0 = int(round(o.start / exp.dt))
            out[way].update(range(t0, t0 + int(round(o.duration / exp.dt))))
    return out


def loop_state(a: Any, adapt: bool) -> dict[str, Any]:
    return {"x": a.x0.copy(), "K": np.zeros((a.model.m, a.features.q)), "prev": None, "adapt": adapt,
            "plan": None, "plan_t": 0, "x_hat": a.x0.copy(), "u_a_rep": np.zeros(a.model.m)}


def step(st: dict[str, Any], t: int, solve: Any, a: Any, Gamma: np.ndarray, eps: float,
         lost: tuple[set[int], set[int]] = (set(), set())) -> dict[str, Any]:
    """One closed-loop step (mutates ``st``). ``lost``: the steps whose observation (the coordinator
    solves on its prediction) and whose command (the agent plays the buffered plan) are lost."""
    from agent.plant import plant_step

    x, K = st["x"], st["K"]
    dt = a.model.dt
    phi = a.features(x, t * dt)
    u_a = K @ phi
    obs_lost, cmd_lost = t in lost[0], t in lost[1]
    if obs_lost:  # the coordinator: predict x_t with the nominal model and the last command and u^a it has
        prev = st["prev"]
        x_c = a.model.step(st["x_hat"], a.U.clip(prev.u_plan[0] + st["u_a_rep"]) - st["u_a_rep"])
        u_a_c = st["u_a_rep"]
    else:
        x_c, u_a_c = x, u_a
    t0 = time.perf_counter()
    res = solve(x_c, t, u_a_c, st["prev"])
    ms = (time.perf_counter() - t0) * 1e3
    st["prev"], st["x_hat"] = res, np.asarray(x_c, float)
    if not obs_lost:
        st["u_a_rep"] = u_a
    if not cmd_lost:
        st["plan"], st["plan_t"] = res.u_plan, t
    i = t - st["plan_t"]
    u_m = np.asarray(st["plan"][min(i, st["plan"].shape[0] - 1)], float)  # the buffer (20 < N steps here)
    u = a.U.clip(u_m + u_a)
    x_next = plant_step(a.model, a.features, a.W, x, u, t * dt)
    u_eff = u - u_a
    g = a.model.input_jacobian(x, u_eff)
    if st["adapt"] and float(np.max(np.abs(g))) > 1e-14:
        ut = np.linalg.pinv(g) @ (x_next - a.model.step(x, u_eff))
        K = K - (Gamma @ np.outer(ut, phi)) / (eps + float(phi @ phi))
    st["x"], st["K"] = x_next, K
    return {"u_m": u_m, "ms": ms, "res": res, "x": x_c, "u_a": u_a_c}


def build(a: Any, des: Any, ref: Any, with_dompc: bool) -> tuple[dict[str, Any], dict[str, float]]:
    from _exact import ExactIpopt

    from coordinator.controller import scenario_mpc

    out: dict[str, Any] = {}
    build_s: dict[str, float] = {}
    for k in OPTIONS:
        t0 = time.perf_counter()
        out[k] = scenario_mpc(des, ref, solver=k)
        build_s[k] = time.perf_counter() - t0
    for k, starts in (("exact ipopt (warm)", ("warm",)), ("exact ipopt (cold)", ("cold",)),
                      ("exact ipopt (best of 4 starts)", ("warm", "cold", "lo", "hi"))):
        out[k] = ExactIpopt(a, des, ref, starts)
    if with_dompc:
        from _dompc import DoMpcTracking

        s = a.mpc
        out["do-mpc"] = DoMpcTracking(a.model, ref, a.U, N=s.horizon, Q=des.Q_mpc, R=des.R_mpc, Qf=des.Qf,
                                      beta=s.beta, terminal=s.terminal)
    return out, build_s


def status_kind(status: str) -> str:
    return re.sub(r"\d[\d.e+-]*", "#", status.split(" (")[0])


def record_step(r: dict[str, Any], state: dict[str, Any], o: dict[str, Any]) -> None:
    """Append one closed-loop step (the state after it, ``u_m``, solve time, success, iterations) to ``r``."""
    r["x"].append(state["x"])
    r["um"].append(o["u_m"])
    r["ms"].append(o["ms"])
    r["ok"].append(o["res"].ok)
    r["it"].append(o["res"].iterations)
    r["retried"] += int(getattr(o["res"], "retried", False))


def run(scen: str, adapt: bool, steps: int, with_dompc: bool) -> dict[str, Any]:
    from coordinator.mpc import targets

    exp, a, des, ref = setup(scen)
    lost = outage_steps(exp)
    solvers, build_s = build(a, des, ref, with_dompc)
    names = list(solvers)
    st = {k: loop_state(a, adapt) for k in names}
    rec = {k: {"x": [a.x0.copy()], "um": [], "ms": [], "ok": [], "it": [], "retried": 0, "status": {}} for k in names}
    log: list[tuple[int, np.ndarray, np.ndarray, Any]] = []
    load0 = round(__import__("os").getloadavg()[0], 2)
    for t in range(steps):
        k0 = t % len(names)
        for k in names[k0:] + names[:k0]:
            o = step(st[k], t, solvers[k].solve, a, exp.Gamma, exp.epsilon, lost=lost)
            if k == "exact ipopt (warm)":
                log.append((t, o["x"], o["u_a"], o["res"]))
            r = rec[k]
            record_step(r, st[k], o)
            key = status_kind(o["res"].status)
            r["status"][key] = r["status"].get(key, 0) + 1
    res: dict[str, Any] = {"scenario": scen, "mode": "adaptive" if adapt else "baseline", "steps": steps,
                           "W": a.W.tolist(), "N": a.mpc.horizon, "outage_steps": sorted(lost[0] | lost[1]),
                           "build_s": build_s,
                           "load_before": load0, "load_after": round(__import__("os").getloadavg()[0], 2),
                           "solvers": {}}
    xr, ur = ref.window(0, steps)
    for k in names:
        r = rec[k]
        x, um, ms, ok = np.array(r["x"]), np.array(r["um"]), np.array(r["ms"]), np.array(r["ok"])
        dx, du = x[:steps] - xr[:steps], um - ur
        cost = float(np.einsum("ti,ij,tj->", dx, des.Q_mpc, dx) + np.einsum("ti,ij,tj->", du, des.R_mpc, du))
        res["solvers"][k] = {"cost": cost, "solve_ms": stats(ms[1:]), "first_solve_ms": float(ms[0]),
                             "failures": int((~ok).sum()), "retried": r["retried"], "statuses": r["status"],
                             "iterations": stats(np.array(r["it"])[1:]), "x_final": x[-1].tolist()}
    exact = [k for k in names if k.startswith("exact")]
    best = min(exact, key=lambda k: res["solvers"][k]["cost"])
    res["best_exact"] = best
    Jb = res["solvers"][best]["cost"]
    dm = res["solvers"].get("do-mpc")
    for k in names:
        s = res["solvers"][k]
        s["rel_cost_vs_best_exact"] = (s["cost"] - Jb) / abs(Jb)
        s["cost_ok"] = s["cost"] <= Jb * (1 + COST_TOL)
        if dm is not None:
            s["do_mpc_over_this_median"] = dm["solve_ms"]["median"] / s["solve_ms"]["median"]
            s["do_mpc_over_this_p99"] = dm["solve_ms"]["p99"] / s["solve_ms"]["p99"]
    res["replay"] = replay(log, {k: solvers[k] for k in OPTIONS}, a, des, ref, targets)
    return res


def plan_cost(model: Any, x: np.ndarray, u: np.ndarray, XT: np.ndarray, UR: np.ndarray, Q: np.ndarray,
              R: np.ndarray, Qf_beta: np.ndarray) -> float:
    """The MPC objective of the plan ``u`` from ``x`` (stage-0 state term left out, as in the solvers)."""
    xs = [np.asarray(x, float)]
    for i in range(u.shape[0]):
        xs.append(model.step(xs[-1], u[i]))
    E = np.array(xs[1:]) - XT
    J = sum(float(e @ Q @ e) for e in E[:-1]) + float(E[-1] @ Qf_beta @ E[-1])
    return J + sum(float((u[i] - UR[i]) @ R @ (u[i] - UR[i])) for i in range(u.shape[0]))


def replay(log: list[tuple[int, np.ndarray, np.ndarray, Any]], options: dict[str, Any], a: Any, des: Any, ref: Any,
           targets: Any) -> dict[str, Any]:
    """Every option on exact IPOPT (warm)'s own closed loop, warm-started from its own previous result."""
    Qf_b = a.mpc.beta * des.Qf
    out: dict[str, Any] = {}
    for name, mpc in options.items():
        prev, differ, worse, better, fails = None, 0, 0, 0, 0
        for t, x, u_a, r in log:
            rr = mpc.solve(x, t, u_a, prev)
            prev = rr
            fails += int(not rr.ok)
            if not r.ok or float(np.max(np.abs(rr.u_plan - r.u_plan))) <= 1e-4:
                continue
            differ += 1
            XT, UR = targets(ref, t, a.mpc.horizon, a.mpc.terminal)
            Je = plan_cost(a.model, x, r.u_plan, XT, UR, des.Q_mpc, des.R_mpc, Qf_b)
            Jo = plan_cost(a.model, x, rr.u_plan, XT, UR, des.Q_mpc, des.R_mpc, Qf_b)
            worse += int(Jo > Je * (1 + 1e-9))
            better += int(Jo < Je * (1 - 1e-9))
        out[name] = {"steps": len(log), "plans_differ": differ, "worse_local_solution": worse,
                     "better_local_solution": better, "failures": fails}
    return out


def profile(scen: str, adapt: bool, steps: int, solver: str = "sqp") -> dict[str, Any]:
    """Where the default's CPU time goes (``time.thread_time``), on its own closed loop: the generated C
    functions (every call, the per-iteration ones the SQP holds as ``_views`` included), DAQP, the
    condensed QP with its positivity check and inertia correction (:mod:`coordinator.mpc.sqp_c`), the
    IPOPT retries, the rest (Python)."""
    from coordinator.controller import scenario_mpc

    exp, a, des, ref = setup(scen)
    lost = outage_steps(exp)
    mpc = scenario_mpc(des, ref, solver=solver)
    sqp = mpc._sqp  # type: ignore[attr-defined]
    keys = ("c_functions", "qp", "condense", "ipopt")
    acc = dict.fromkeys(keys, 0.0)

    def timed(f: Any, key: str):  # CPU time of this thread: what preemption by other jobs does not inflate
        def call(*args: Any, **kw: Any):
            t0 = time.thread_time()
            try:
                return f(*args, **kw)
            finally:
                acc[key] += time.thread_time() - t0
        return call

    sqp._fn = {k: timed(f, "c_functions") for k, f in sqp._fn.items()}
    sqp._views = {k: timed(f, "c_functions") for k, f in sqp._views.items()}
    sqp._daqp = type("D", (), {"solve": staticmethod(timed(sqp._daqp.solve, "qp"))})()
    sqp._positive = timed(sqp._positive, "condense")  # the numpy path (non-finite data)
    if sqp._condense is not None:  # the hand-written C: H = Z' M Z, h = Z' r, positivity, inertia correction
        sqp._condense._f = timed(sqp._condense._f, "condense")
    if mpc._ipopt is not None:  # type: ignore[attr-defined]
        mpc._ipopt.solve = timed(mpc._ipopt.solve, "ipopt")  # type: ignore[attr-defined]
    st = loop_state(a, adapt)
    acc["total"] = 0.0
    solve = timed(mpc.solve, "total")
    its = 0
    for t in range(steps):
        o = step(st, t, solve, a, exp.Gamma, exp.epsilon, lost=lost)
        its += o["res"].iterations
    total = acc.pop("total")
    other = total - sum(acc.values())
    it = max(its, 1)
    out: dict[str, Any] = {"scenario": scen, "mode": "adaptive" if adapt else "baseline", "solver": solver,
                           "iterations": its, "ms_per_iteration": 1e3 * total / it,
                           "python_ms_per_iteration": 1e3 * other / it}
    for k in keys:
        out[f"{k}_ms_per_iteration"] = 1e3 * acc[k] / it
    out["share"] = {k: acc[k] / total for k in keys} | {"python": other / total}
    return out


def targets_met(runs: list[dict[str, Any]], default: str = "sqp") -> dict[str, Any]:
    """The issue's targets for the default, per loop: >= 50x do-mpc (median), >= 10x (p99), no failure,
    closed-loop cost no worse than the best exact + 0.1 %."""
    out = {}
    for c in runs:
        s = c["solvers"][default]
        out[f"{c['scenario']} {c['mode']}"] = {
            "median_50x": s.get("do_mpc_over_this_median", 0.0) >= 50,
            "p99_10x": s.get("do_mpc_over_this_p99", 0.0) >= 10, "no_failure": s["failures"] == 0, "cost": s["cost_ok"]}
    return out
