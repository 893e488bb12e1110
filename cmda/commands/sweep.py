"""``cmda sweep SCENARIO``: the intermittent-channel study over a grid of emulated channels.

The grid, the runs and the aggregation are :mod:`cmda.harness.sweep`; this module parses the
flags, owns the output folder and prints the tables.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from cmda.commands.base import CliError, fresh_output_dir, positive_steps
from cmda.harness.sweep import (
    DEFAULT_LOSS,
    OUTAGE_START_STEP,
    POLICIES,
    SweepFailed,
    build_grid,
    build_summary,
    csv_bytes,
    describe,
    make_rows,
)
from cmda.harness.sweep_exec import EXECUTORS, ExecutorError, run_tasks
from cmda.harness.sweep_plots import print_table, write_plots


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Run a scenario over a grid of emulated channels (in-process, lockstep runs on local worker "
                     "processes or a Dask cluster) and write sweep.csv, summary.json and plots.")
    p.add_argument("scenario")
    p.add_argument("--loss", default=DEFAULT_LOSS, metavar="P,P,..",
                   help=f"Bernoulli loss rates on both links (default {DEFAULT_LOSS}; 'none': no loss sweep)")
    p.add_argument("--seeds", default="20", metavar="K",
                   help="seeds per grid point: scenario seed + 0..K-1 (default 20)")
    p.add_argument("--burst", metavar="L,L,..", help="mean burst lengths for the burstiness sweep (at --burst-loss)")
    p.add_argument("--burst-loss", default="0.2", metavar="P", help="loss rate of the burstiness sweep (default 0.2)")
    p.add_argument("--policy", default="buffer,hold,zero", metavar="NAME,..",
                   help="buffer (plan buffer about its planned state, then hold), buffer-open (the plan open loop, "
                        "then hold), feedback (the buffer, then the local feedback law), hold (no buffer, hold), "
                        "zero (no buffer, u = 0)")
    p.add_argument("--outage", metavar="L,L,..",
                   help=f"blackout lengths in steps on both links, from step {OUTAGE_START_STEP} (0: none)")
    p.add_argument("--compare", action="store_true", help="also run the baseline (no adaptation) for every point")
    p.add_argument("--steps", type=int, metavar="N", help="steps per run (default: the scenario's)")
    p.add_argument("--jobs", metavar="J", help="worker processes, local or of the Dask LocalCluster "
                                               "(default: the number of CPUs)")
    p.add_argument("--executor", default="local", choices=EXECUTORS,
                   help="where the runs run: local worker processes (default) or a Dask cluster "
                        "(needs cmda[dask]; without --scheduler a LocalCluster of --jobs processes)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="with --executor dask: the address of a running Dask scheduler (tcp://host:8786), "
                        "whose workers have cmda installed")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/sweep-<scenario>-<time>/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no grid summary on stderr")


def _split(text: str, flag: str) -> list[str]:
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(s == "" for s in items):
        raise CliError(f"{flag}: expected a comma-separated list, got {text!r}")
    return items


def _numbers(text: str, flag: str, what: str, ok, conv=float) -> list:
    vals = []
    for s in _split(text, flag):
        try:
            v = conv(s)
        except ValueError:
            raise CliError(f"{flag}: expected {what}, got {s!r}") from None
        if isinstance(v, float) and not math.isfinite(v) or not ok(v):
            raise CliError(f"{flag}: expected {what}, got {s}")
        vals.append(v)
    return sorted(set(vals))


def _int(text: str, flag: str, lo: int) -> int:
    try:
        v = int(str(text))
    except ValueError:
        raise CliError(f"{flag}: expected an integer >= {lo}, got {text!r}") from None
    if v < lo:
        raise CliError(f"{flag}: expected an integer >= {lo}, got {v}")
    return v


def parse_flags(args: argparse.Namespace) -> dict[str, Any]:
    """Validate the sweep flags; every problem is a one-line ``CliError("--flag: expected …, got …")``."""
    losses = ([] if str(args.loss).strip().lower() == "none" else
              _numbers(args.loss, "--loss", "loss probabilities in [0, 1]", lambda v: 0.0 <= v <= 1.0))
    try:
        burst_loss = float(args.burst_loss)
    except ValueError:
        raise CliError(f"--burst-loss: expected a loss rate in (0, 1), got {args.burst_loss!r}") from None
    if not (0.0 < burst_loss < 1.0):
        raise CliError(f"--burst-loss: expected a loss rate in (0, 1), got {args.burst_loss}")
    bursts = (_numbers(args.burst, "--burst", "mean burst lengths >= 1 (messages)", lambda v: v >= 1.0)
              if args.burst is not None else [])
    for L in bursts:
        if L > 1 and burst_loss / (L * (1.0 - burst_loss)) > 1.0:
            raise CliError(f"--burst: expected rate / (L (1 - rate)) <= 1 for the Gilbert chain with rate "
                           f"--burst-loss {burst_loss:g}, got {burst_loss / (L * (1.0 - burst_loss)):.3g} "
                           f"for L = {L:g}")
    outages = (_numbers(args.outage, "--outage", "outage lengths in steps (integers >= 0)", lambda v: v >= 0, int)
               if args.outage is not None else [])
    policies = _split(args.policy, "--policy")
    bad = [p for p in policies if p not in POLICIES]
    if bad:
        raise CliError(f"--policy: expected a comma-separated subset of {', '.join(POLICIES)}, got {bad[0]!r}")
    policies = list(dict.fromkeys(policies))
    seeds = _int(args.seeds, "--seeds", 1)
    jobs = _int(args.jobs, "--jobs", 1) if args.jobs is not None else (os.cpu_count() or 1)
    steps = _int(args.steps, "--steps", 1) if args.steps is not None else None
    if not (losses or bursts or outages):
        raise CliError("--loss/--burst/--outage: expected at least one sweep, got none")
    executor = getattr(args, "executor", "local")
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None and executor != "dask":
        raise CliError(f"--scheduler: expected with --executor dask, got --executor {executor}")
    return {"executor": executor, "scheduler": scheduler,
            "losses": losses, "bursts": bursts, "burst_loss": burst_loss, "outages": outages, "policies": policies,
            "seeds": seeds, "jobs": jobs, "steps": steps,
            "modes": ["adaptive", "baseline"] if args.compare else ["adaptive"]}


def _load_data(path: str) -> tuple[dict[str, Any], Any]:
    import yaml

    from cmda.scenario.errors import ScenarioError
    from cmda.scenario.load import load_experiment

    try:
        exp = load_experiment(path)  # the one-line errors for a missing file or bad YAML / schema
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    data = yaml.safe_load(Path(path).read_text())
    return data, exp


def run(args: argparse.Namespace) -> int:
    positive_steps(args.steps)
    from cmda.records import atomic_write_bytes
    from cmda.scenario.errors import ScenarioError
    from cmda.scenario.load import parse_experiment

    flags = parse_flags(args)
    data, exp = _load_data(args.scenario)
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{exp.name}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
    fresh_output_dir(out)
    grid = build_grid(data, losses=flags["losses"], bursts=flags["bursts"], burst_loss=flags["burst_loss"],
                      outages=flags["outages"], policies=flags["policies"], seeds=flags["seeds"],
                      modes=flags["modes"], steps=flags["steps"])
    tasks = list(grid.tasks.values())
    for t in tasks:  # every variant is valid before anything runs
        try:
            parse_experiment(t.data, exp.source)
        except ScenarioError as exc:
            raise CliError(f"sweep variant ({describe(t.data, t.adapt)}): {exc}") from None
    if not args.quiet:
        where = (f"{min(flags['jobs'], len(tasks))} local worker(s)" if flags["executor"] == "local" else
                 f"the Dask scheduler at {flags['scheduler']}" if flags["scheduler"] else
                 f"a Dask LocalCluster of {flags['jobs']} worker(s)")
        print(f"cmda sweep: {exp.name}: {len(grid.points)} runs in the grid, {len(tasks)} distinct, on {where}",
              file=sys.stderr)
    work = out.with_name(out.name + ".partial")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        try:
            results = run_tasks(tasks, flags["jobs"], executor=flags["executor"], scheduler=flags["scheduler"],
                                quiet=args.quiet)
        except (SweepFailed, ExecutorError) as exc:
            raise CliError(str(exc)) from None
        agent_ids = [a.id for a in exp.agents]
        rows = make_rows(grid, results, agent_ids)
        atomic_write_bytes(work / "sweep.csv", csv_bytes(rows, agent_ids))
        summary = build_summary(exp, str(args.scenario), flags, rows, n_tasks=len(tasks),
                                wall_s=time.perf_counter() - t0)
        atomic_write_bytes(work / "summary.json", json.dumps(summary, indent=2).encode())
        write_plots(work, exp.name, summary)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        print("cmda: sweep: no result written", file=sys.stderr)
        raise
    if out.exists():
        out.rmdir()
    work.rename(out)
    print_table(summary, sys.stdout)
    print(f"outputs in {out}")
    return 0
