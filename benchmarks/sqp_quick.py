"""A quick subset of benchmarks/performance.py's CSTR table: the default (``sqp``) against do-mpc only.

    .venv/bin/python benchmarks/sqp_quick.py [--scenario cstr] [--mode adaptive|baseline|both] [--steps 400]
    .venv/bin/python benchmarks/sqp_quick.py --profile [--scenario cstr]      # cProfile of the sqp loop alone
    .venv/bin/python benchmarks/sqp_quick.py --split [--scenario cstr]        # performance.py's profile split

The two loops run interleaved in one process (lockstep, order alternated every step), as in
``_cstr.run``; prints median / p99 per step, the ratios do-mpc / sqp in wall time (the issue's
measure) and in the solve's CPU time (``time.thread_time``: not inflated when other jobs preempt
the process, which sets a fast solver's p99 on a loaded machine), closed-loop costs, failures
and retries. Writes ``runs/benchmarks/sqp_quick.json`` (git-ignored). The cost rule against the best
exact solve is the full benchmark's (``performance.py --only cstr``): this compares against do-mpc,
which lands on exact IPOPT (warm)'s loop.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import _cstr as cstr  # noqa: E402
from _out import add_out_argument, write_result  # noqa: E402


def loop(scen: str, adapt: bool, steps: int, with_dompc: bool) -> dict:
    from coordinator.controller import scenario_mpc

    exp, a, des, ref = cstr.setup(scen)
    lost = cstr.outage_steps(exp)
    solvers = {"sqp": scenario_mpc(des, ref, solver="sqp")}
    if with_dompc:
        from _dompc import DoMpcTracking

        s = a.mpc
        solvers["do-mpc"] = DoMpcTracking(a.model, ref, a.U, N=s.horizon, Q=des.Q_mpc, R=des.R_mpc, Qf=des.Qf,
                                          beta=s.beta, terminal=s.terminal)
    names = list(solvers)
    cpu: dict[str, list[float]] = {k: [] for k in names}

    def on_cpu(k: str):  # the solve's CPU time (this thread): what preemption by other jobs does not inflate
        f = solvers[k].solve

        def call(*args):
            c0 = time.thread_time()
            try:
                return f(*args)
            finally:
                cpu[k].append((time.thread_time() - c0) * 1e3)
        return call

    solve = {k: on_cpu(k) for k in names}
    st = {k: cstr.loop_state(a, adapt) for k in names}
    rec = {k: {"x": [a.x0.copy()], "um": [], "ms": [], "ok": [], "it": [], "retried": 0} for k in names}
    load0 = os.getloadavg()[0]
    for t in range(steps):
        order = names if t % 2 == 0 else names[::-1]
        for k in order:
            o = cstr.step(st[k], t, solve[k], a, exp.Gamma, exp.epsilon, lost=lost)
            cstr.record_step(rec[k], st[k], o)
    xr, ur = ref.window(0, steps)
    out = {"scenario": scen, "mode": "adaptive" if adapt else "baseline", "steps": steps,
           "load": [round(load0, 2), round(os.getloadavg()[0], 2)], "solvers": {}}
    for k in names:
        r = rec[k]
        x, um = np.array(r["x"]), np.array(r["um"])
        dx, du = x[:steps] - xr[:steps], um - ur
        cost = float(np.einsum("ti,ij,tj->", dx, des.Q_mpc, dx) + np.einsum("ti,ij,tj->", du, des.R_mpc, du))
        out["solvers"][k] = {"cost": cost, "ms": cstr.stats(np.array(r["ms"])[1:]),
                             "cpu_ms": cstr.stats(np.array(cpu[k])[1:]),
                             "iterations": cstr.stats(np.array(r["it"])[1:]),
                             "failures": int((~np.array(r["ok"])).sum()), "retried": r["retried"]}
    if with_dompc:
        s, dm = out["solvers"]["sqp"], out["solvers"]["do-mpc"]
        s["x_dompc_median"] = dm["ms"]["median"] / s["ms"]["median"]
        s["x_dompc_p99"] = dm["ms"]["p99"] / s["ms"]["p99"]
        s["rel_cost_vs_dompc"] = (s["cost"] - dm["cost"]) / dm["cost"]
        s["x_dompc_cpu_median"] = dm["cpu_ms"]["median"] / s["cpu_ms"]["median"]
        s["x_dompc_cpu_p99"] = dm["cpu_ms"]["p99"] / s["cpu_ms"]["p99"]
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scenario", default="all", choices=("all", *cstr.SCENARIOS))
    p.add_argument("--mode", default="both", choices=("adaptive", "baseline", "both"))
    p.add_argument("--steps", type=int, default=cstr.STEPS)
    p.add_argument("--profile", action="store_true", help="cProfile the sqp loop (no do-mpc), print the top 25")
    p.add_argument("--split", action="store_true", help="the profile split of performance.py (generated C, DAQP, "
                   "condensing + positivity, IPOPT retries, Python), per loop")
    add_out_argument(p)
    args = p.parse_args()
    scens = cstr.SCENARIOS if args.scenario == "all" else (args.scenario,)
    modes = (True, False) if args.mode == "both" else (args.mode == "adaptive",)
    if args.split:
        for sc in scens:
            for ad in modes:
                r = cstr.profile(sc, ad, args.steps)
                sh = r["share"]
                print(f"{sc:17s} {r['mode']:8s} {r['iterations']} it, {r['ms_per_iteration']:.3f} ms/it: " + ", ".join(
                    f"{k} {r[k + '_ms_per_iteration']:.3f} ({sh[k]:.0%})" for k in
                    ("c_functions", "qp", "condense", "ipopt", "python")) + f" | load {os.getloadavg()[0]:.1f}",
                    flush=True)
        return
    if args.profile:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
        for sc in scens:
            for ad in modes:
                loop(sc, ad, args.steps, False)
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(25)
        return
    try:
        import do_mpc  # noqa: F401
        with_dompc = True
    except ImportError:
        with_dompc = False
    res = []
    for sc in scens:
        for ad in modes:
            r = loop(sc, ad, args.steps, with_dompc)
            res.append(r)
            s = r["solvers"]["sqp"]
            dm = r["solvers"].get("do-mpc", {"ms": {}, "cpu_ms": {}})
            nan = float("nan")
            it = s["iterations"]
            print(f"{sc:17s} {r['mode']:8s} sqp median {s['ms']['median']:.3f} ms p99 {s['ms']['p99']:.2f} ms "
                  f"it {it['median']:.0f}/{it['p99']:.0f}/{it['max']:.0f} cost {s['cost']:.6g} fail {s['failures']} "
                  f"retried {s['retried']} | do-mpc median {dm['ms'].get('median', nan):.2f} p99 "
                  f"{dm['ms'].get('p99', nan):.1f} cost {dm.get('cost', nan):.6g} | x do-mpc "
                  f"{s.get('x_dompc_median', nan):.1f} / {s.get('x_dompc_p99', nan):.1f}, CPU time "
                  f"{s.get('x_dompc_cpu_median', nan):.1f} / {s.get('x_dompc_cpu_p99', nan):.1f} | rel "
                  f"{s.get('rel_cost_vs_dompc', nan):+.2e} | load {r['load']}", flush=True)
    print(write_result(args.out, "sqp_quick", {"runs": res}))


if __name__ == "__main__":
    main()
