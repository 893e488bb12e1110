"""The 6 x 20 loss sweep (issue #22, benchmark 3): wall time on local processes and on a Dask LocalCluster,
against the sweep as it ran before (each run designing every agent and publishing its telemetry to nobody).

The grid is ``cmda sweep scenarios/wingrock_lossy.yaml`` with its defaults: Bernoulli loss 0, 0.1 .. 0.5
on both links x policies buffer, hold, zero x 20 seeds, adaptive, the scenario's 300 steps: 360 runs.
Every configuration runs the same tasks through :func:`cmda.harness.sweep_exec.run_tasks`, in this order:

* ``before``: ``jobs`` local spawn workers, ``reuse_designs=False, telemetry=True, one_blas_thread=False``
  (the sweep as it was: every run designs every agent and publishes its telemetry to nobody, OpenBLAS's
  own threads in every worker);
* ``local``: the same workers, the sweep's defaults (designs once per worker, no unobserved telemetry,
  one BLAS thread per worker);
* ``dask``: a Dask LocalCluster of ``jobs`` worker processes (started and closed inside the timing).

Timed: the wall clock of ``run_tasks`` (worker start-up included) and the CPU of this process and its
reaped children (``getrusage``), with the load average before and after. The tables of all
configurations are compared (``wall_s`` aside): they must be equal. ``cmda sweep`` adds to these
the parent's check of every variant, measured once here (``cli_overhead``), and the plots. Then
``--profile`` runs: a few runs in this process under cProfile, the time split into what the sweep's
run is made of (what limits the figures above).

    .venv/bin/python benchmarks/sweep.py [--jobs 2] [--seeds 20] [--only before,local,dask] [--out DIR]

Writes ``runs/benchmarks/sweep.json`` (or ``--out DIR``). One run takes ~15-30 min at load 5-12 here.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import io
import os
import pstats
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_model  # noqa: E402
from _out import ROOT, add_out_argument, write_result  # noqa: E402

from cmda.harness import sweep, sweep_exec, sweep_run  # noqa: E402

SCENARIO = ROOT / "scenarios" / "wingrock_lossy.yaml"
LOSSES = [float(p) for p in sweep.DEFAULT_LOSS.split(",")]
POLICIES = ["buffer", "hold", "zero"]
CONFIGS = {
    "before": {"executor": "local", "reuse_designs": False, "telemetry": True, "one_blas_thread": False},
    "local": {"executor": "local", "reuse_designs": True, "telemetry": False, "one_blas_thread": True},
    "dask": {"executor": "dask", "reuse_designs": True, "telemetry": False, "one_blas_thread": True},
}
# what one sweep run is made of: (label, module path suffix, function name), cumulative seconds in cProfile
PARTS = [
    ("run_metrics (one run, total)", "cmda/harness/sweep_run.py", "run_metrics"),
    ("parse the variant", "cmda/scenario/load.py", "parse_experiment"),
    ("design the agents", "coordinator/design.py", "design_agent"),
    ("run_inproc (the closed loop)", "cmda/harness/inproc.py", "run_inproc"),
    ("coordinator: join (governor + MPC build)", "coordinator/controller.py", "join"),
    ("coordinator: MPC solves", "coordinator/controller.py", "command"),
    ("agent: plant + adaptation step", "agent/core.py", "step"),
    ("wire: encode", "cmda/wire/codec.py", "encode"),
    ("wire: decode", "cmda/wire/codec.py", "decode"),
    ("bus: pump", "cmda/transport/inproc.py", "pump"),
    ("records: merge + metrics", "cmda/harness/report.py", "build_metrics"),
    ("plan errors", "cmda/harness/channel_metrics.py", "plan_errors"),
]


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _table(grid: sweep.Grid, results: dict[str, Any]) -> list[dict[str, str]]:
    ids = ["a1", "a2"]
    rows = list(csv.DictReader(io.StringIO(sweep.csv_bytes(sweep.make_rows(grid, results, ids), ids).decode())))
    for r in rows:
        del r["wall_s"]
    return rows


def measure(name: str, grid: sweep.Grid, jobs: int) -> tuple[dict[str, Any], list[dict[str, str]]]:
    cfg = CONFIGS[name]
    tasks = list(grid.tasks.values())
    load0, cpu0, t0 = os.getloadavg(), _cpu(), time.perf_counter()
    results = sweep_exec.run_tasks(tasks, jobs, executor=cfg["executor"], reuse_designs=cfg["reuse_designs"],
                                   telemetry=cfg["telemetry"], one_blas_thread=cfg["one_blas_thread"])
    wall, cpu, load1 = time.perf_counter() - t0, _cpu() - cpu0, os.getloadavg()
    per = [r["wall_s"] for r in results.values()]
    out = {"config": name, **cfg, "jobs": jobs, "runs": len(tasks), "wall_s": wall, "cpu_s": cpu,
           "cpu_s_per_run": cpu / len(tasks), "run_wall_s_median": statistics.median(per),
           "load_before": load0, "load_after": load1}
    print(f"{name:>7}: {len(tasks)} runs in {wall:7.1f} s wall, {cpu:7.1f} s CPU ({cpu / len(tasks):.3f} s/run), "
          f"median run {statistics.median(per):.3f} s, load {load0[0]:.1f} -> {load1[0]:.1f}", flush=True)
    return out, _table(grid, results)


def cli_overhead(grid: sweep.Grid) -> dict[str, float]:
    """What ``cmda sweep`` does in the parent before the runs: check every variant (serial)."""
    from cmda.scenario.load import parse_experiment

    t0 = time.perf_counter()
    for t in grid.tasks.values():
        parse_experiment(t.data, "bench")
    return {"check_variants_s": time.perf_counter() - t0, "variants": len(grid.tasks)}


def profile(grid: sweep.Grid, n: int) -> dict[str, Any]:
    """``n`` runs in this process (after one warm-up run) under cProfile: cumulative seconds per part."""
    tasks = list(grid.tasks.values())
    sweep_run.DESIGNS.clear()
    sweep_run.run_task(tasks[0])  # imports, the design cache filled
    prof = cProfile.Profile()
    prof.enable()
    for t in tasks[1:n + 1]:
        sweep_run.run_task(t)
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, func): (cc, nc, tt, ct, callers)}
    out: dict[str, Any] = {"runs": n, "parts_s_per_run": {}}
    for label, suffix, func in PARTS:
        ct = sum(v[3] for (f, _, fn), v in stats.items() if fn == func and f.endswith(suffix))
        out["parts_s_per_run"][label] = ct / n
    total = out["parts_s_per_run"]["run_metrics (one run, total)"]
    print(f"profile ({n} runs in this process, under cProfile, s per run):")
    for label, v in out["parts_s_per_run"].items():
        print(f"  {label:<42} {v:7.3f}  {v / total:6.1%}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--only", default="before,local,dask", help="configurations, in order")
    ap.add_argument("--profile", type=int, default=10, metavar="N", help="runs profiled in this process (0: none)")
    add_out_argument(ap)
    args = ap.parse_args()
    names = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = [n for n in names if n not in CONFIGS]
    if bad:
        ap.error(f"--only: expected names in {', '.join(CONFIGS)}, got {bad[0]!r}")
    data = yaml.safe_load(SCENARIO.read_text())
    grid = sweep.build_grid(data, losses=LOSSES, policies=POLICIES, seeds=args.seeds)
    print(f"sweep benchmark: {SCENARIO.name}, {len(LOSSES)} losses x {len(POLICIES)} policies x {args.seeds} seeds "
          f"= {len(grid.tasks)} runs, {args.jobs} jobs, {os.cpu_count()} CPUs ({cpu_model()})", flush=True)
    t_start = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    rows, tables = [], {}
    for name in names:
        r, tables[name] = measure(name, grid, args.jobs)
        rows.append(r)
    first = names[0] if names else None
    same = {n: tables[n] == tables[first] for n in names}
    if not all(same.values()):
        print(f"TABLES DIFFER: {same}", file=sys.stderr)
    by = {r["config"]: r for r in rows}
    ratios = {f"{n}/before": by[n]["wall_s"] / by["before"]["wall_s"] for n in by if "before" in by and n != "before"}
    for k, v in ratios.items():
        print(f"wall ratio {k}: {v:.3f}")
    result: dict[str, Any] = {
        "benchmark": "sweep", "date": t_start, "cpu": cpu_model(), "cpus": os.cpu_count(),
        "python": sys.version.split()[0], "commit": _commit(), "scenario": str(SCENARIO.relative_to(ROOT)),
        "grid": {"loss": LOSSES, "policy": POLICIES, "seeds": args.seeds, "runs": len(grid.tasks)},
        "configs": rows, "wall_ratio": ratios, "tables_equal": same,
        "cli_overhead": cli_overhead(grid),
    }
    if args.profile > 0:
        result["profile"] = profile(grid, args.profile)
    path = write_result(args.out, "sweep", result)
    print(f"wrote {path}")
    return 0 if all(same.values()) else 1


def _commit() -> str:
    import subprocess

    r = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True, text=True)
    return r.stdout.strip() or "?"


if __name__ == "__main__":
    sys.exit(main())
