"""Start-up time and realtime deadline misses of ``scenarios/swarm.yaml`` over Zenoh, with agents packed into
host processes (issue #22: many agents per process).

    python benchmarks/swarm.py --agents 100 1000 --steps 200 [--per-process N] [--out DIR]
    python benchmarks/swarm.py --agents 3000 --shards 3 --no-baseline --run-timeout 600   # sharded (issue #22)

Per ``M``: one secured run (mutual TLS + ACL, one ``host-<name>`` identity per host process), the
scenario's packing (``auto``: 4 hosts above 16 agents) unless ``--per-process``, ``--clock realtime`` at
the paper's dt = 0.05 s, no viewer, through :func:`cmda.harness.execute.execute` (what ``cmda run`` does
without the report and figures). Measured:

* ``startup_s``: from the launch to the moment every agent has completed step 0 (the launcher's
  progress watcher sees each agent's first telemetry), split into ``coordinator_ready_s`` (it listens:
  its design, governors and MPCs for all ``M`` agents are built by then) and the rest (host processes
  start, resolve their agents, open their session and join);
* ``miss_rate``: deadline misses over agent-steps after the first second (steps >= 1 s / dt), as issue
  #22's table counts them, with ``agents_with_misses``;
* the agents' round trip p50/p99 (median over agents), the hosts' batching counters (from their logs).

``--shards N``: the fleet served by ``N`` coordinator processes (:mod:`cmda.harness.shards`; the row adds each
shard's tick counters); ``--run-timeout S``: the scenario's ``runtime.run_timeout`` (the coordinators stop
serving after ``S`` s, the launch after ``S + 120`` s): a bound on a run that cannot keep up.

The baseline in the same command is ``M = 10`` one process per agent (today's default for small ``M``).
The result goes to ``runs/benchmarks/swarm.json`` (``--out``). Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import ast
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._out import add_out_argument, write_result  # noqa: E402


def one(M: int, steps: int, per_process: int | None, work: Path, shards: int = 1,
        run_timeout: float | None = None) -> dict:
    import cmda
    from cmda.harness import report
    from cmda.harness.execute import execute
    from cmda.harness.shards import groups as shard_groups
    from cmda.harness.shards import split

    exp = cmda.load(ROOT / "scenarios" / "swarm.yaml").replace(agents={"count": M})
    if run_timeout is not None:  # the joins may take the whole run too (join_timeout counts from the start)
        exp = exp.replace(runtime={"run_timeout": float(run_timeout), "join_timeout": float(run_timeout)})
    scen = work / f"swarm-{M}.yaml"
    scen.write_text(exp.to_yaml())
    first: list[float] = []

    def progress(k: int) -> None:
        if k >= 1 and not first:
            first.append(time.monotonic())

    t0 = time.monotonic()
    w0 = time.time()
    from cmda.harness.inproc import RunFailed

    try:
        res = execute(exp.resolved, scen, work / f"run-{M}", mode="adaptive", transport="zenoh", clock="realtime",
                      time_scale=1.0, steps=steps, viewer="none", zenoh_config=None, progress=progress,
                      agents_per_process=per_process, shards=shards)
    except RunFailed as exc:  # e.g. the launch's bound: what the run got to, from its logs and records
        return {"M": M, "steps": steps, "shards": shards, "failed": str(exc).splitlines()[0][:300],
                "wall_s": round(time.monotonic() - t0, 1), **_progress(work / f"run-{M}", exp.agent_ids, w0)}
    wall = time.monotonic() - t0
    ready = work / f"run-{M}" / "logs" / "coordinator.ready"
    dt = exp.dt
    skip = int(round(1.0 / dt))
    misses = total = with_misses = 0
    rtt50, rtt99 = [], []
    _, _, records = report.load_nodes(work / f"run-{M}" / "nodes", exp.resolved)
    for aid in exp.agent_ids:
        dm = np.asarray(records[aid][0]["deadline_missed"])[skip:]
        misses += int(dm.sum())
        total += dm.size
        with_misses += int(dm.any())
        r = res.metrics["agents"][aid].get("round_trip_ms") or {}
        if r.get("p50") is not None:
            rtt50.append(r["p50"])
            rtt99.append(r["p99"])
    hosts = []
    for log in sorted((work / f"run-{M}" / "logs").glob("host-*.log")):
        m = re.search(r": (\{'agents'.*\})$", log.read_text(), re.M)
        if m:
            hosts.append(ast.literal_eval(m.group(1)))
    groups = [g for _, g in shard_groups(split(exp.agent_ids, shards),
                                         per_process or exp.resolved.runtime.agents_per_process)]
    coord = res.metrics.get("coordinator", {})
    return {"M": M, "steps": steps, "shards": shards, "processes": len(groups),
            "agents_per_process": max(len(g.agents) for g in groups),
            "shard_ticks": {k: v.get("ticks") for k, v in (coord.get("shards") or {}).items()} or None,
            "ticks": coord.get("ticks"), "coordinator_restarts": coord.get("restarts"),
            "run_timeout_s": run_timeout, "timed_out": coord.get("timed_out"),
            "startup_s": round(first[0] - t0, 2) if first else None,
            "coordinator_ready_s": round(ready.stat().st_mtime - w0, 2) if ready.exists() else None,
            "wall_s": round(wall, 1), "miss_rate": misses / total if total else None, "misses": misses,
            "agent_steps_counted": total, "agents_with_misses": with_misses,
            "rtt_ms_p50_median": float(np.median(rtt50)) if rtt50 else None,
            "rtt_ms_p99_median": float(np.median(rtt99)) if rtt99 else None,
            "verdict": res.metrics.get("verdict", {}).get("status"), "hosts": hosts}


def _progress(run: Path, ids: list[str], w0: float) -> dict:
    """A run that did not finish: when each coordinator was ready, how many agents joined or were given up, and
    how far the agents got (their records' last step)."""
    from cmda.records import read_piece

    ready = {p.stem: round(p.stat().st_mtime - w0, 1) for p in sorted((run / "logs").glob("coordinator*.ready"))}
    text = "".join(p.read_text(errors="replace") for p in (run / "logs").glob("coordinator*.log"))
    last = []
    for a in ids:
        try:
            rows = read_piece(run / "nodes" / f"agent-{a}.0.rec")[0]
            last.append(int(rows["step"][-1]) if rows.get("step") is not None and len(rows["step"]) else -1)
        except (OSError, ValueError, KeyError):
            last.append(-1)
    q = np.percentile(last, [0, 50, 100]) if last else [None] * 3
    return {"coordinator_ready_s": ready, "joined": text.count(" joined at step"),
            "given_up": text.count(" given up: "), "agent_last_step_min_median_max": [float(x) for x in q]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--per-process", type=int, default=None, help="agents per host process (default: auto)")
    ap.add_argument("--no-baseline", action="store_true", help="skip M = 10, one process per agent")
    ap.add_argument("--shards", type=int, default=1, help="coordinator processes (default 1)")
    ap.add_argument("--run-timeout", type=float, default=None, metavar="S",
                    help="runtime.run_timeout of the scenario: bounds a run that cannot keep up")
    add_out_argument(ap)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="cmda-swarm-bench-") as tmp:
        plan = ([] if args.no_baseline else [(10, 1)]) + [(M, args.per_process) for M in args.agents]
        for M, per in plan:
            n = 1 if per == 1 and M == 10 else args.shards
            print(f"swarm: M = {M}, {'auto' if per is None else per} agents per process, {n} coordinator(s), "
                  f"{args.steps} realtime steps", flush=True)
            row = one(M, args.steps, per, Path(tmp), n, args.run_timeout)
            rows.append(row)
            print(f"  {row}", flush=True)
            write_result(args.out, "swarm", {"rows": rows, "partial": True})  # kept if a later M is stopped
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else None
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = {"rows": rows, "loadavg_after": load, "children_cpu_s": round(cpu.ru_utime + cpu.ru_stime, 1),
           "command": "python benchmarks/swarm.py " + " ".join(sys.argv[1:])}
    print(f"wrote {write_result(args.out, 'swarm', out)}")


if __name__ == "__main__":
    main()
