"""The cost of coupling (issue #27): per-step solve time of a coupled fleet against the same fleet solved
agent by agent, for M vehicles (benchmarks/_coupled_fleet.py: a ring swapping to the antipodes), and the
measurement behind the separation method: the convexified QP (coordinator/coupling.py, half-planes
through the previous plans) against the exact nonconvex joint NLP (IPOPT on ||C x_i - C x_j||^2 >= d^2,
started from the same shifted previous plans) on the same states.

    .venv/bin/python benchmarks/coupling.py [--agents 10 100] [--steps 3] [--nlp-steps 60] [--out DIR]

* ``scale``: per M, ms per step of (a) every agent alone (per-agent DAQP: the baseline), (b) the linear
  couplings (budget + consensus over the ring) in one QP, (c) those and the separation of every pair;
  the ratios (b)/(a), (c)/(a). The separation at M = 100 (4950 pairs x N = 20 steps) is run for one step
  only (``--sep-max-agents`` skips it above that M).
* ``method``: scenarios/formation.yaml's closed loop on the QP; at every step the NLP from the same
  states and previous plans: its time, the objective of both, the least true separation of both plans.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _coupled_fleet import fleet  # noqa: E402
from _machine import cpu_model  # noqa: E402
from _out import add_out_argument, write_result  # noqa: E402

from cmda.harness.coupled_loop import simulate  # noqa: E402
from cmda.scenario.load import load_experiment  # noqa: E402
from coordinator.coupling import CoupledSolver  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _per_step(exp, steps: int) -> dict:
    t0 = time.perf_counter()
    run = simulate(exp, steps=steps)
    return {"ms_per_step": float(np.median(run.step_ms)), "steps": steps, "failures": run.failures,
            "wall_s": time.perf_counter() - t0, "true_min_slack": {k: float(v.min()) for k, v in run.true.items()}}


def scale(Ms: list[int], steps: int, sep_max: int) -> list[dict]:
    out = []
    for M in Ms:
        row = {"M": M, "alone": _per_step(fleet(M, separation=False, budget=False, consensus=False), steps),
               "linear": _per_step(fleet(M, separation=False), steps)}
        if M <= sep_max:
            row["separation"] = _per_step(fleet(M), 1 if M > 10 else steps)
        base = row["alone"]["ms_per_step"]
        for k in ("linear", "separation"):
            if k in row:
                row[f"{k}_ratio"] = row[k]["ms_per_step"] / base
        print(f"M = {M}: alone {base:.1f} ms/step, linear couplings {row['linear']['ms_per_step']:.1f} "
              f"({row['linear_ratio']:.1f}x)" + (f", with separation {row['separation']['ms_per_step']:.1f} "
                                                 f"({row['separation_ratio']:.1f}x)" if "separation" in row else ""),
              flush=True)
        out.append(row)
    return out


def _nlp(solver: CoupledSolver, members, sep) -> tuple[float, float, np.ndarray | None]:
    """The exact joint NLP of the group (the same cost, boxes and budget rows as the QP, the separation
    itself with the same tightening) by IPOPT from the shifted previous plans: (ms, objective, u)."""
    import casadi as ca

    lin = CoupledSolver([c for c in solver.couplings if c.kind != "separation"], solver.designs, solver.group,
                        tighten=solver.tighten)
    lin.margins = solver.margins
    P, c, A, lo, hi, nv, _, b = lin._qp(members)
    N, d, n = b["N"], b["d"], b["n"]
    z = ca.MX.sym("z", nv)
    f = 0.5 * ca.bilin(ca.DM(P), z, z) + ca.dot(ca.DM(c), z)
    g = [ca.mtimes(ca.DM(A[nv:]), z)] if A.shape[0] > nv else []
    glo, ghi = [lo[nv:]], [hi[nv:]]
    C = np.asarray(sep.C)
    pos = {}
    for aid in sep.agents:
        mem, i = members[aid], solver.index[aid]
        D = mem.mpc.design
        X = ca.DM(D.Sx @ mem.x) + ca.mtimes(ca.DM(D.Su), z[i * n:(i + 1) * n])
        pos[aid] = [ca.mtimes(ca.DM(C), X[k * d:(k + 1) * d]) for k in range(N)]
    for (a, bb) in sep.pairs:
        A_id, B_id = sep.agents[a], sep.agents[bb]
        ma, mb = solver.margin(sep.name, A_id).sep, solver.margin(sep.name, B_id).sep
        for k in range(N):
            g.append(ca.sumsqr(pos[A_id][k] - pos[B_id][k]))
            dm = sep.d_min + ma[k + 1] + mb[k + 1]
            glo.append(np.array([dm * dm]))
            ghi.append(np.array([np.inf]))
    z0 = np.zeros(nv)
    for aid in solver.group:
        mem, i = members[aid], solver.index[aid]
        if mem.previous is not None:
            z0[i * n:(i + 1) * n] = np.vstack([mem.previous.u_plan[1:], mem.previous.u_plan[-1:]]).reshape(-1)
    z0 = np.clip(z0, lo[:nv], hi[:nv])
    for aid, s0 in b["sidx"].items():
        i = solver.index[aid]
        a0 = np.zeros(n)
        a0[:b["m"]] = members[aid].u_a
        z0[s0:s0 + n] = np.abs(z0[i * n:(i + 1) * n] + a0) + 1e-6
    nlp = ca.nlpsol("coupled", "ipopt", {"x": z, "f": f, "g": ca.vertcat(*g)},
                    {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8}})
    t0 = time.perf_counter()
    r = nlp(x0=z0, lbx=lo[:nv], ubx=hi[:nv], lbg=np.concatenate(glo), ubg=np.concatenate(ghi))
    ms = (time.perf_counter() - t0) * 1e3
    if not nlp.stats()["success"]:
        return ms, float("nan"), None
    zz = np.asarray(r["x"]).ravel()
    return ms, float(0.5 * zz @ (P @ zz) + c @ zz), zz


def method(steps: int) -> dict:
    exp = load_experiment(ROOT / "scenarios" / "formation.yaml")
    rows: list[dict] = []

    def on_solve(t, solver, members, res):
        sep = next(c for c in solver.couplings if c.kind == "separation")
        P, c, _, _, _, nv, _, b = solver._qp(members)
        n = b["n"]
        zq = np.zeros(nv)
        for aid in solver.group:
            i = solver.index[aid]
            zq[i * n:(i + 1) * n] = res.results[aid].u_plan.reshape(-1)
        obj_qp = float(0.5 * zq @ (P @ zq) + c @ zq)
        ms, obj_nlp, _ = _nlp(solver, members, sep)
        rows.append({"step": t, "qp_ms": res.ms, "nlp_ms": ms, "qp_objective": obj_qp, "nlp_objective": obj_nlp,
                     "qp_ok": res.ok})

    simulate(exp, steps=steps, on_solve=on_solve)
    ok = [r for r in rows if np.isfinite(r["nlp_objective"])]
    gap = [(r["qp_objective"] - r["nlp_objective"]) / max(1.0, abs(r["nlp_objective"])) for r in ok]
    summary = {"steps": len(rows), "nlp_failed": len(rows) - len(ok),
               "qp_ms_median": float(np.median([r["qp_ms"] for r in rows])),
               "nlp_ms_median": float(np.median([r["nlp_ms"] for r in rows])),
               "objective_gap_median": float(np.median(gap)) if gap else None,
               "objective_gap_max": float(np.max(gap)) if gap else None}
    summary["nlp_over_qp_time"] = summary["nlp_ms_median"] / summary["qp_ms_median"]
    print(f"method (formation, {len(rows)} steps): QP {summary['qp_ms_median']:.1f} ms, NLP "
          f"{summary['nlp_ms_median']:.1f} ms ({summary['nlp_over_qp_time']:.1f}x), NLP failed "
          f"{summary['nlp_failed']}; QP objective above the NLP's by {summary['objective_gap_median']:.2e} "
          f"(median, relative), {summary['objective_gap_max']:.2e} (max)", flush=True)
    return {"summary": summary, "steps": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--steps", type=int, default=3, help="closed-loop steps per configuration (scale)")
    ap.add_argument("--sep-max-agents", type=int, default=100, help="no separation run above this M")
    ap.add_argument("--nlp-steps", type=int, default=60, help="steps of the method comparison (0: skip)")
    add_out_argument(ap)
    args = ap.parse_args()
    result = {"machine": cpu_model(), "command": " ".join(sys.argv)}
    if args.nlp_steps:
        result["method"] = method(args.nlp_steps)
    result["scale"] = scale(args.agents, args.steps, args.sep_max_agents)
    print(write_result(args.out, "coupling", result))


if __name__ == "__main__":
    main()
