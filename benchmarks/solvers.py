"""Per-step solve time of the coordinator's tracking MPCs over closed loops, and what it means for scaling.

    .venv/bin/python benchmarks/solvers.py                       # everything, writes benchmarks/results/solvers.json
    .venv/bin/python benchmarks/solvers.py --only wingrock --repeat 5
    .venv/bin/python benchmarks/solvers.py --no-zenoh            # skip the multi-process CPU measurement

What is measured:

* ``wingrock``: the LinearTrackingMPC (condensed QP, OSQP) of ``scenarios/wingrock.yaml``,
  two agents, the scenario's 300 steps, ``--repeat`` closed loops with
  :func:`cmda.runner.run_inproc` (the coordinator builds each agent's MPC through
  ``coordinator.design`` + ``coordinator.governor`` at join). ``solve_ms`` is the coordinator's
  record (perf_counter around the solver call, argument building included); ``step_ms`` adds
  building, encoding and publishing the command (in-process: publishing is a queue append).
* ``cstr`` and ``cstr_assumptions``: the NonlinearTrackingMPC (multiple shooting, CasADi +
  IPOPT) of ``scenarios/cstr.yaml`` (the paper's setting) and of the variant that satisfies the
  assumptions, one closed loop of the scenario's steps each. The solver status of every step
  is collected by wrapping ``AgentController.command`` (no source change), which also gives
  ``command_cpu_ms``: the process CPU time of one ``command`` call (solve plus the reference
  look-up), far less sensitive to the other tenants of a shared machine than wall time; CasADi's
  ``NaN detected`` warnings go to a log file and are counted.
* scaling: how many wing-rock agents one core can serve at 20 Hz (50 ms per period), from the
  p99 of ``solve_ms``, ``step_ms`` and ``command_cpu_ms``; and, unless ``--no-zenoh``, from the coordinator
  process's *CPU time* per agent-step over real Zenoh (coordinator + 2 agent processes on
  loopback; the marginal CPU between a short and a long run, so that imports, design and the
  governor cancel out). CPU time is much less sensitive than wall time to the other tenants
  of a shared machine.

The machine is shared and noisy: the load average is recorded before and after each part.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from _machine import cpu_model  # benchmarks/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results" / "solvers.json"
RATE_HZ = 20.0


def stats(v: list[float]) -> dict[str, float | int | None]:
    a = np.asarray([x for x in v if np.isfinite(x)], dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


@contextlib.contextmanager
def stderr_to(path: Path) -> Iterator[None]:
    """Redirect file descriptor 2 (CasADi/IPOPT print from C++) to ``path``."""
    sys.stderr.flush()
    saved = os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.dup2(fd, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(fd)


def machine() -> dict[str, Any]:
    cpu = cpu_model()
    import casadi
    import osqp

    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "cmda", "coordinator",
                                     "agent", "netem"], capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "?", None
    return {"cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "casadi": casadi.__version__, "osqp": osqp.__version__, "git_commit": commit,
            "source_dirty": dirty}


# --------------------------------------------------------------------------- closed loops


def closed_loop(scenario: str, repeat: int, steps: int | None, log: Path) -> dict[str, Any]:
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment
    from coordinator import controller as core

    exp = load_experiment(str(ROOT / scenario))
    statuses: collections.Counter[str] = collections.Counter()
    iters: list[int] = []
    cpu_by_ctrl: dict[tuple[int, str], list[float]] = collections.defaultdict(list)
    current = [0]
    orig = core.AgentController.command

    def command(self, joined, step, x, u_a):  # type: ignore[no-untyped-def]
        c0 = time.process_time()
        plan = orig(self, joined, step, x, u_a)
        cpu_by_ctrl[(current[0], self.agent.id)].append((time.process_time() - c0) * 1e3)
        statuses[plan.result.status] += 1
        iters.append(plan.result.iterations)
        return plan

    solve: list[float] = []
    step_ms: list[float] = []
    gov: list[float] = []
    failures = 0
    first: list[float] = []
    wall: list[float] = []
    load0 = os.getloadavg()
    core.AgentController.command = command  # type: ignore[method-assign]
    try:
        with stderr_to(log):
            for r in range(repeat):
                current[0] = r
                t0 = time.perf_counter()
                run = run_inproc(exp, f"bench-{r}", steps=steps)
                wall.append(time.perf_counter() - t0)
                for s in run.coordinator.served.values():
                    solve += s.solve_ms[1:]
                    first.append(s.solve_ms[0])
                    step_ms += s.step_ms[1:]
                    gov.append(s.joined.ref.solve_ms)
                    failures += s.mpc_failures
    finally:
        core.AgentController.command = orig  # type: ignore[method-assign]
    cpu = [v for vs in cpu_by_ctrl.values() for v in vs[1:]]  # without the first (cold) solve, like solve_ms
    nan_warnings = sum(1 for line in log.read_text(errors="replace").splitlines() if "NaN detected" in line)
    n = len(solve) + len(first)
    return {"scenario": scenario, "agents": [a.id for a in exp.agents], "steps": steps or exp.steps,
            "repeat": repeat, "mpc_horizon": exp.agents[0].mpc.horizon, "dt": exp.dt,
            "solver": "LinearTrackingMPC (OSQP)" if exp.agents[0].model.linear else "NonlinearTrackingMPC (IPOPT)",
            "solve_ms": stats(solve), "command_cpu_ms": stats(cpu), "step_ms": stats(step_ms),
            "first_solve_ms": stats(first),
            "governor_ms": stats(gov), "failures": failures, "solves": n,
            "failure_rate": failures / n if n else None, "statuses": dict(statuses),
            "iterations": stats([float(i) for i in iters]), "casadi_nan_warnings": nan_warnings,
            "run_wall_s": stats(wall), "loadavg_before": load0, "loadavg_after": os.getloadavg()}


# --------------------------------------------------------------------------- Zenoh CPU per agent-step


def _zenoh_run(scenario: str, steps: int, work: Path) -> dict[str, Any]:
    from cmda.transport.base import free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rid = f"bench-{os.getpid()}-{steps}-{int(time.time() * 1000) % 100000}"
    py = [sys.executable, "-m", "cmda.cli"]
    logs = []

    def spawn(args: list[str], name: str) -> subprocess.Popen:
        fh = open(work / f"{name}-{steps}.log", "wb")
        logs.append(fh)
        return subprocess.Popen(py + args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT)

    coord = spawn(["coordinator", scenario, "--run-id", rid, "--listen", ep], "coordinator")
    agents = [spawn(["agent", scenario, "--id", a, "--run-id", rid, "--connect", ep, "--steps", str(steps),
                     "--wait", "60"], f"agent-{a}") for a in ("a1", "a2")]
    t0 = time.perf_counter()
    try:
        _, status, ru = os.wait4(coord.pid, 0)
        coord.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        rcs = [a.wait(60) for a in agents]
    finally:
        for p in (coord, *agents):
            if p.poll() is None:
                p.kill()
                p.wait(10)
        for fh in logs:
            fh.close()
    if coord.returncode != 0 or any(rcs):
        raise RuntimeError(f"zenoh run with {steps} steps failed: coordinator {coord.returncode}, agents {rcs} "
                           f"(logs in {work})")
    return {"steps": steps, "cpu_s": ru.ru_utime + ru.ru_stime, "wall_s": wall}


def zenoh_cpu(scenario: str, short: int, long: int, repeat: int) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="cmda-bench-"))
    runs = []
    load0 = os.getloadavg()
    for _ in range(repeat):
        runs.append(_zenoh_run(scenario, short, work))
        runs.append(_zenoh_run(scenario, long, work))
    per = []
    for i in range(0, len(runs), 2):
        a, b = runs[i], runs[i + 1]
        per.append((b["cpu_s"] - a["cpu_s"]) * 1e3 / (2 * (long - short)))
    ms = float(np.median(per))
    return {"scenario": scenario, "agents": 2, "short_steps": short, "long_steps": long, "runs": runs,
            "cpu_ms_per_agent_step": per, "cpu_ms_per_agent_step_median": ms,
            "agents_per_core_at_20hz": math.floor(1e3 / RATE_HZ / ms) if ms > 0 else None,
            "logs": str(work), "loadavg_before": load0, "loadavg_after": os.getloadavg()}


# --------------------------------------------------------------------------- main


def scaling(wr: dict[str, Any]) -> dict[str, Any]:
    budget = 1e3 / RATE_HZ
    out: dict[str, Any] = {"rate_hz": RATE_HZ, "budget_ms": budget}
    for k in ("solve_ms", "command_cpu_ms", "step_ms"):
        p99 = wr[k].get("p99")
        out[f"{k}_p99"] = p99
        out[f"agents_per_core_from_{k}_p99"] = math.floor(budget / p99) if p99 else None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["wingrock", "cstr", "cstr_assumptions"], action="append",
                    help="run only these parts (repeatable; default: all)")
    ap.add_argument("--repeat", type=int, default=3, help="wing-rock closed loops (default 3)")
    ap.add_argument("--cstr-steps", type=int, help="steps of each CSTR loop (default: the scenario's)")
    ap.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh CPU-per-agent-step measurement")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    parts = args.only or ["wingrock", "cstr", "cstr_assumptions"]

    result: dict[str, Any] = {"date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
                              "machine": machine(), "closed_loop": {}}
    logdir = Path(tempfile.mkdtemp(prefix="cmda-solvers-"))
    for part in parts:
        scenario = f"scenarios/{part}.yaml"
        repeat = args.repeat if part == "wingrock" else 1
        steps = None if part == "wingrock" else args.cstr_steps
        print(f"{part}: {repeat} closed loop(s) ...", flush=True)
        r = closed_loop(scenario, repeat, steps, logdir / f"{part}.stderr.log")
        result["closed_loop"][part] = r
        s, st = r["solve_ms"], r["step_ms"]
        c = r["command_cpu_ms"]
        print(f"  {r['solver']}, N = {r['mpc_horizon']}: solve p50 {s['p50']:.3f} ms, p90 {s['p90']:.3f}, "
              f"p99 {s['p99']:.3f}, max {s['max']:.3f} (n = {s['n']}); command CPU p50 {c['p50']:.3f} ms, "
              f"p99 {c['p99']:.3f}; step p99 {st['p99']:.3f} ms; "
              f"failures {r['failures']}/{r['solves']}; statuses {r['statuses']}; "
              f"governor p50 {r['governor_ms']['p50']:.1f} ms; NaN warnings {r['casadi_nan_warnings']}; "
              f"load {r['loadavg_before'][0]:.1f} -> {r['loadavg_after'][0]:.1f}", flush=True)
    if "wingrock" in result["closed_loop"]:
        sc = scaling(result["closed_loop"]["wingrock"])
        if not args.no_zenoh:
            print("wingrock over Zenoh: coordinator CPU per agent-step (50 vs 1500 steps, 3 repeats) ...", flush=True)
            try:
                sc["zenoh"] = zenoh_cpu("scenarios/wingrock.yaml", 50, 1500, 3)
            except (RuntimeError, subprocess.SubprocessError, OSError) as exc:
                sc["zenoh"] = {"error": str(exc)}
        result["scaling"] = sc
        print(f"scaling at {RATE_HZ:g} Hz ({sc['budget_ms']:g} ms per period, one core): "
              f"{sc['agents_per_core_from_solve_ms_p99']} agents from the solve p99 ({sc['solve_ms_p99']:.3f} ms), "
              f"{sc['agents_per_core_from_step_ms_p99']} from the step p99 ({sc['step_ms_p99']:.3f} ms), "
              f"{sc['agents_per_core_from_command_cpu_ms_p99']} from the CPU-time p99 of a command "
              f"({sc['command_cpu_ms_p99']:.3f} ms)")
        z = sc.get("zenoh")
        if z and "error" not in z:
            print(f"  over Zenoh, coordinator CPU {z['cpu_ms_per_agent_step_median']:.3f} ms per agent-step "
                  f"(runs: {[round(v, 3) for v in z['cpu_ms_per_agent_step']]}) -> "
                  f"{z['agents_per_core_at_20hz']} agents per core")
        elif z:
            print(f"  over Zenoh: {z['error']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"written to {args.out} (solver logs in {logdir})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
