"""Start-up time and realtime deadline misses of ``scenarios/swarm.yaml`` over Zenoh, with agents packed into
host processes (issue #22: many agents per process).

    python benchmarks/swarm.py --agents 100 1000 --steps 200 [--per-process N] [--out DIR]
    python benchmarks/swarm.py --agents 3000 --shards 3 --no-baseline --run-timeout 480   # sharded (issue #22)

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
* the agents' round trip p50/p99 (median over agents), the hosts' batching counters (from their logs);
* CPU seconds and peak RSS per process (the coordinator, each host; sampled with psutil every 0.25 s), and
  the CPU per agent-step of the coordinator and of all processes (start-up included). ``--clock lockstep``
  runs without deadlines: its CPU per agent-step is what a realtime run needs whatever the load, so
  ``M x 20 Hz x`` that against the machine's 2 cores says how far realtime is.

``--host-messages both`` (the default) runs each hosted ``M`` twice, without and with per-host batched
messages (``runtime.host_messages``), the first the baseline of the second.

``--shards N``: the fleet served by ``N`` coordinator processes (:mod:`cmda.harness.shards`; the row adds each
shard's tick counters, the coordinator CPU is summed over the shards); ``--run-timeout S``: the scenario's
``runtime.run_timeout`` and ``join_timeout`` (the launch's bound is then ``S + 120`` s): a bound on a run that
cannot keep up, which still gives a row (how far it got, from its logs and records).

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


class _Sampler:
    """CPU seconds and peak RSS of every child process of the run (the launcher runs in this process), by role
    (``coordinator``, ``host-h1``, ``agent-a1``, ...), sampled every 0.25 s until stopped (psutil)."""

    def __init__(self) -> None:
        import threading

        self.cpu: dict[str, float] = {}
        self.rss: dict[str, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    @staticmethod
    def _role(cmd: list[str]) -> str | None:
        if "coordinator" in cmd:  # a shard: coordinator-k/N (summed into coordinator_cpu_s)
            return "coordinator" + (f"-{cmd[cmd.index('--shard') + 1]}" if "--shard" in cmd else "")
        if "--host" in cmd:
            return "host-" + cmd[cmd.index("--host") + 1]
        if "--id" in cmd:
            return "agent-" + cmd[cmd.index("--id") + 1]
        if "dashboard" in cmd:
            return "dashboard"
        return None

    def _loop(self) -> None:
        import psutil

        me = psutil.Process()
        while not self._stop.wait(0.25):
            for p in me.children(recursive=True):
                try:
                    role = self._role(p.cmdline())
                    if role is None:
                        continue
                    t = p.cpu_times()
                    self.cpu[role] = max(self.cpu.get(role, 0.0), t.user + t.system)
                    self.rss[role] = max(self.rss.get(role, 0.0), p.memory_info().rss / 2**20)
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, ValueError, IndexError):
                    continue

    def stop(self) -> dict:
        self._stop.set()
        self._t.join(2)
        agents = {k: v for k, v in self.cpu.items() if k.startswith(("host-", "agent-"))}
        return {"coordinator_cpu_s": round(sum(v for k, v in self.cpu.items() if k.startswith("coordinator")), 1),
                "agent_processes_cpu_s": round(sum(agents.values()), 1),
                "cpu_s": {k: round(v, 1) for k, v in sorted(self.cpu.items()) if not k.startswith("agent-")},
                "peak_rss_mb": {k: round(v) for k, v in sorted(self.rss.items()) if not k.startswith("agent-")}
                | ({"agent (max)": round(max(v for k, v in self.rss.items() if k.startswith("agent-")))}
                   if any(k.startswith("agent-") for k in self.rss) else {})}


def one(M: int, steps: int, per_process: int | None, work: Path, host_messages: bool = False,
        clock: str = "realtime", shards: int = 1, run_timeout: float | None = None) -> dict:
    import cmda
    from cmda.harness import report
    from cmda.harness.execute import execute
    from cmda.harness.inproc import RunFailed
    from cmda.harness.shards import groups as shard_groups
    from cmda.harness.shards import split

    exp = cmda.load(ROOT / "scenarios" / "swarm.yaml").replace(agents={"count": M},
                                                               runtime={"host_messages": host_messages})
    if run_timeout is not None:  # the joins may take the whole run too (join_timeout counts from the start)
        exp = exp.replace(runtime={"run_timeout": float(run_timeout), "join_timeout": float(run_timeout)})
    work.mkdir(parents=True, exist_ok=True)
    scen = work / f"swarm-{M}.yaml"
    scen.write_text(exp.to_yaml())
    run = work / f"run-{M}{'-hm' if host_messages else ''}"
    sampler = _Sampler()
    first: list[float] = []

    def progress(k: int) -> None:
        if k >= 1 and not first:
            first.append(time.monotonic())

    t0 = time.monotonic()
    w0 = time.time()
    try:
        res = execute(exp.resolved, scen, run, mode="adaptive", transport="zenoh", clock=clock,
                      time_scale=1.0, steps=steps, viewer="none", zenoh_config=None, progress=progress,
                      agents_per_process=per_process, shards=shards)
    except RunFailed as exc:  # e.g. the launch's bound: what the run got to, from its logs and records
        return {"M": M, "steps": steps, "shards": shards, "failed": str(exc).splitlines()[0][:300],
                "wall_s": round(time.monotonic() - t0, 1), **sampler.stop(), **_progress(run, exp.agent_ids, w0)}
    wall = time.monotonic() - t0
    usage = sampler.stop()
    ready = run / "logs" / "coordinator.ready"
    dt = exp.dt
    skip = int(round(1.0 / dt))
    misses = total = with_misses = 0
    rtt50, rtt99 = [], []
    _, _, records = report.load_nodes(run / "nodes", exp.resolved)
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
    for log in sorted((run / "logs").glob("host-*.log")):
        m = re.search(r": (\{'agents'.*\})$", log.read_text(), re.M)
        if m:
            hosts.append(ast.literal_eval(m.group(1)))
    groups = [g for _, g in shard_groups(split(exp.agent_ids, shards),
                                         per_process or exp.resolved.runtime.agents_per_process)]
    cpu_total = usage["coordinator_cpu_s"] + usage["agent_processes_cpu_s"]
    coord = res.metrics.get("coordinator", {})
    return {"M": M, "host_messages": host_messages, "clock": clock, "steps": steps, "processes": len(groups),
            "shards": shards, "shard_ticks": {k: v.get("ticks") for k, v in (coord.get("shards") or {}).items()}
            or None, "coordinator_restarts": coord.get("restarts"), "run_timeout_s": run_timeout,
            "cpu_us_per_agent_step": round(1e6 * cpu_total / (M * steps)),
            "coordinator_cpu_us_per_agent_step": round(1e6 * usage["coordinator_cpu_s"] / (M * steps)),
            "agents_per_process": max(len(g.agents) for g in groups), **usage,
            "startup_s": round(first[0] - t0, 2) if first else None,
            "coordinator_ready_s": round(ready.stat().st_mtime - w0, 2) if ready.exists() else None,
            "wall_s": round(wall, 1), "miss_rate": misses / total if total else None, "misses": misses,
            "agent_steps_counted": total, "agents_with_misses": with_misses,
            "rtt_ms_p50_median": float(np.median(rtt50)) if rtt50 else None,
            "rtt_ms_p99_median": float(np.median(rtt99)) if rtt99 else None,
            "verdict": res.metrics.get("verdict", {}).get("status"),
            "verdict_reasons": (res.metrics.get("verdict", {}).get("reasons") or [])[:5], "hosts": hosts}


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
    ap.add_argument("--shards", type=int, default=1, help="coordinator processes of the hosted runs (default 1)")
    ap.add_argument("--run-timeout", type=float, default=None, metavar="S",
                    help="runtime.run_timeout and join_timeout of the scenario: bounds a run that cannot keep up")
    ap.add_argument("--marginal", type=int, default=None, metavar="STEPS",
                    help="also run each configuration with this few steps: the CPU per agent-step of the steps in "
                         "between (start-up excluded) is reported as marginal_cpu_us_per_agent_step")
    ap.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime",
                    help="lockstep: no deadlines; measures the CPU per agent-step, which load does not inflate")
    ap.add_argument("--host-messages", choices=["off", "on", "both"], default="both",
                    help="runtime.host_messages of the hosted runs (both: each M without, then with batches)")
    add_out_argument(ap)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="cmda-swarm-bench-") as tmp:
        hm = {"off": [False], "on": [True], "both": [False, True]}[args.host_messages]
        plan = ([] if args.no_baseline else [(10, 1, False)]) + [(M, args.per_process, h) for M in args.agents
                                                                 for h in hm]
        for M, per, h in plan:
            print(f"swarm: M = {M}, {'auto' if per is None else per} agents per process, {args.steps} {args.clock} "
                  f"steps{', host batches' if h else ''}", flush=True)
            n = 1 if per == 1 and M == 10 else args.shards  # the baseline: one coordinator
            row = one(M, args.steps, per, Path(tmp), h, args.clock, n, args.run_timeout)
            if args.marginal is not None and args.marginal < args.steps:
                short = one(M, args.marginal, per, Path(tmp) / "short", h, args.clock, n, args.run_timeout)
                n = M * (args.steps - args.marginal)
                for k, c in (("marginal_cpu_us_per_agent_step", None),
                             ("marginal_coordinator_cpu_us_per_agent_step", "coordinator_cpu_s")):
                    if c is None:
                        d = (row["coordinator_cpu_s"] + row["agent_processes_cpu_s"]
                             - short["coordinator_cpu_s"] - short["agent_processes_cpu_s"])
                    else:
                        d = row[c] - short[c]
                    row[k] = round(1e6 * d / n)
                row["short_run"] = {k: short[k] for k in ("steps", "coordinator_cpu_s", "agent_processes_cpu_s")}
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
