"""The coordinator loop at scale (issue #22): start-up time and tick time against the number of agents.

In-process and lockstep (no network, no agents' processes): ``M`` wing-rock agents
(:mod:`benchmarks._fleet`) send their observations to a :class:`coordinator.node.CoordinatorNode` on the
in-process bus, and the node's process driver handles each tick as one turn (``_turn``: every agent's
newest observation, scheduled, solved, answered). The agents' states follow the nominal model with the
coordinator's own plans (``x_{t+1} = x_plan[1]``), so every tick solves real QPs.

* **start-up**: from the node's construction (designs, controllers) through ``prepare`` and the turns that
  join every agent (step 0) until each has its first command; the time of the first command too.
* **tick**: the wall time of a turn with all ``M`` observations, batched (``BATCH_MIN``) and per agent
  (``batch_min`` above ``M``), the solve share, and with an observer subscribed (telemetry built and
  published) or not.

    .venv/bin/python benchmarks/coordinator_ticks.py [--agents 10 100 1000] [--ticks 50] [--out DIR]

``--startup-only`` with ``PYTHONPATH`` pointing at another checkout measures that checkout's start-up
(the "before" column of docs/performance.md: ``git archive <commit> | tar -x -C DIR``, then
``cd DIR && PYTHONPATH=DIR python <this checkout>/benchmarks/coordinator_ticks.py --startup-only``).
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _fleet import fleet_scenario  # noqa: E402
from _machine import cpu_model  # noqa: E402
from _out import add_out_argument, write_result  # noqa: E402

RUN = "bench-ticks"


def _fleet_nodes(M: int, *, batch_min: int | None = None, observer: bool = False, prepare_budget: float | None = None):
    from cmda.scenario.load import load_experiment
    from cmda.transport.inproc import InprocBus, InprocTransport
    from cmda.wire import codec, keys
    from cmda.wire.messages import PROTOCOL_VERSION, Command, Header, Observation
    from coordinator.node import CoordinatorNode

    exp = load_experiment(str(fleet_scenario(M)))
    bus = InprocBus()
    t0 = time.perf_counter()
    kw = {} if batch_min is None else {"batch_min": batch_min}
    coord = CoordinatorNode(exp, InprocTransport(bus, "coordinator"), RUN, **kw)
    if "budget_s" in inspect.signature(coord.prepare).parameters:
        coord.prepare(prepare_budget)
    else:
        coord.prepare()
    t_built = time.perf_counter()
    if observer:
        InprocTransport(bus, "dashboard").subscribe(keys.all_telemetry(RUN), lambda k, p: None)
    agents = InprocTransport(bus, "agents")
    ids = [a.id for a in exp.agents]
    x = {a.id: np.asarray(a.x0, float) for a in exp.agents}
    got: dict[str, Command] = {}
    seq = dict.fromkeys(ids, 0)

    def on_cmd(k: str, p: bytes) -> None:
        m = codec.decode(p)
        if isinstance(m, Command):
            got[k.rsplit("/", 1)[1]] = m

    agents.subscribe(f"cmda/{RUN}/cmd/*", on_cmd)

    def observe(step: int) -> None:
        for aid in ids:
            seq[aid] += 1
            obs = Observation(Header(PROTOCOL_VERSION, RUN, aid, seq[aid], step, time.time()), x[aid], np.zeros(1),
                              -1, -1, np.zeros(1), -1, False)
            agents.publish(keys.obs(RUN, aid), codec.encode(obs))

    def turn() -> float:
        bus.pump()
        batch = []
        while not coord.inbox.empty():
            batch.append(coord.inbox.get_nowait())
        t, c = time.perf_counter(), time.process_time()
        coord._turn(batch)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        bus.pump()
        return dt, dc

    return coord, ids, x, got, observe, turn, t0, t_built


def startup(M: int) -> dict:
    coord, ids, x, got, observe, turn, t0, t_built = _fleet_nodes(M, prepare_budget=None if M <= 20 else 10.0)
    c0 = time.process_time()
    observe(0)
    first = None
    turns = 0
    while len(got) < M and turns < 100 * M:
        turn()
        turns += 1
        if got and first is None:
            first = time.perf_counter() - t0
        if not coord.inbox.qsize() and len(got) < M and not getattr(coord, "_backlog", None):
            break  # nothing left to do (an old coordinator serves everything in its first turn)
    t_all = time.perf_counter() - t0
    return {"agents": M, "cpu_s_after_build": round(time.process_time() - c0, 3), "built_s": round(t_built - t0, 3),
            "first_command_s": round(first or float("nan"), 3),
            "all_joined_s": round(t_all, 3), "joined": len(got), "turns": turns}


def ticks(M: int, n: int, *, batch_min: int, observer: bool) -> dict:
    coord, ids, x, got, observe, turn, *_ = _fleet_nodes(M, batch_min=batch_min, observer=observer)
    coord.join_budget_s = 1e9  # the join turn is not measured
    observe(0)
    turn()
    times, cpu = [], []
    for step in range(1, n + 1):
        for aid in ids:
            x[aid] = got[aid].x_plan[1]
        observe(step)
        dt, dc = turn()
        times.append(dt * 1e3)
        cpu.append(dc * 1e3)
    t, tc = np.asarray(times), np.asarray(cpu)
    solve = [v for s in coord.served.values() for v in list(s.solve_ms)[1:]]
    return {"agents": M, "batch_min": batch_min, "observer": observer, "ticks": n,
            "tick_ms": {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "max": float(t.max())},
            "tick_cpu_ms": {"p50": float(np.percentile(tc, 50)), "p99": float(np.percentile(tc, 99))},
            "per_agent_us_p50": float(np.percentile(t, 50)) * 1e3 / M,
            "per_agent_cpu_us_p50": float(np.percentile(tc, 50)) * 1e3 / M,
            "solve_share_ms_p50": float(np.percentile(solve, 50)) if solve else None,
            "batched": coord.batcher.batched, "cpu_s": time.process_time()}


def crossover(sizes: list[int], repeat: int = 5, number: int = 20) -> list[dict]:
    """The batched solve against per-agent DAQP, the solves alone (what ``BATCH_MIN`` is chosen from): best of
    ``repeat`` x ``number`` solves of ``M`` agents of one design from one state, µs per agent."""
    import timeit

    from cmda.scenario.load import load_experiment
    from coordinator.batching import BatchSolver, Job
    from coordinator.controller import controllers
    from coordinator.design import design_all

    exp = load_experiment(str(fleet_scenario(max(sizes))))
    designs = design_all(exp)
    out = []
    for M in sizes:
        sub = dict(list(designs.items())[:M])
        ctrl = controllers(sub)
        joined = {a: ctrl[a].join(np.asarray(d.agent.x0, float)) for a, d in sub.items()}
        x = {a: np.asarray(d.agent.x0, float) * 1.01 for a, d in sub.items()}
        solver = BatchSolver(2)
        jobs = [Job(a, ctrl[a], joined[a], 5, x[a], np.zeros(1), None) for a in sub]
        tb = min(timeit.repeat(lambda: solver.solve(jobs), number=number, repeat=repeat)) / number
        tp = min(timeit.repeat(lambda: [ctrl[a].command(joined[a], 5, x[a], np.zeros(1), None) for a in sub],
                               number=number, repeat=repeat)) / number
        out.append({"agents": M, "batched_us_per_agent": tb / M * 1e6, "daqp_us_per_agent": tp / M * 1e6})
        print(f"crossover M={M}: batched {tb / M * 1e6:.1f} us/agent, per-agent DAQP {tp / M * 1e6:.1f} us/agent",
              flush=True)
    return out


def gil(K: int = 18) -> dict:
    """Do the governors (HiGHS, OSQP through scipy) and MPCs of ``K`` agents prepare faster on two threads?"""
    from concurrent.futures import ThreadPoolExecutor

    from cmda.scenario.load import load_experiment
    from coordinator.controller import controllers
    from coordinator.design import design_all

    exp = load_experiment(str(fleet_scenario(2 * K + 1)))
    ctrls = list(controllers(design_all(exp)).values())
    ctrls[0].prepare()  # imports, first calls
    t = time.perf_counter()
    for c in ctrls[1:K + 1]:
        c.prepare()
    seq = time.perf_counter() - t
    t = time.perf_counter()
    with ThreadPoolExecutor(2) as ex:
        list(ex.map(lambda c: c.prepare(), ctrls[K + 1:]))
    par = time.perf_counter() - t
    print(f"{K} prepares: in turn {seq:.2f} s, on two threads {par:.2f} s", flush=True)
    return {"prepares": K, "in_turn_s": seq, "two_threads_s": par}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--startup", type=int, nargs="+", default=[100, 1000], help="fleet sizes of the start-up runs")
    ap.add_argument("--ticks", type=int, default=50)
    ap.add_argument("--startup-only", action="store_true")
    ap.add_argument("--gil-only", action="store_true", help="only the threads-vs-in-turn preparation")
    ap.add_argument("--crossover", type=int, nargs="*", default=[2, 4, 8, 16, 32],
                    help="fleet sizes of the batched-vs-per-agent solve comparison")
    add_out_argument(ap)
    args = ap.parse_args()
    import coordinator

    out: dict = {"cpu": cpu_model(), "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M"),
                 "code": str(Path(coordinator.__file__).resolve().parents[1]),
                 "load_before": os.getloadavg(), "startup": [], "ticks": []}
    out["gil"] = gil()
    if args.gil_only:
        print(f"wrote {write_result(args.out, 'coordinator_ticks_gil', out)}")
        return 0
    for M in args.startup:
        r = startup(M)
        out["startup"].append(r)
        print(f"start-up M={M}: built {r['built_s']} s, first command {r['first_command_s']} s, "
              f"all {r['joined']} joined {r['all_joined_s']} s", flush=True)
    if not args.startup_only:
        out["crossover"] = crossover(args.crossover) if args.crossover else []
        from coordinator.batching import BATCH_MIN

        print("| M | batched | observer | tick p50 ms | tick p99 ms | tick CPU p50 ms | CPU per agent us (p50) |")
        for M in args.agents:
            for batch_min, observer in ((BATCH_MIN, False), (10**9, False), (BATCH_MIN, True)):
                r = ticks(M, args.ticks, batch_min=batch_min, observer=observer)
                out["ticks"].append(r)
                print(f"| {M} | {'yes' if batch_min <= M else 'no'} | {'yes' if observer else 'no'} | "
                      f"{r['tick_ms']['p50']:.2f} | {r['tick_ms']['p99']:.2f} | {r['tick_cpu_ms']['p50']:.2f} | "
                      f"{r['per_agent_cpu_us_p50']:.1f} |",
                      flush=True)
    out["load_after"] = os.getloadavg()
    path = write_result(args.out, "coordinator_ticks_startup" if args.startup_only else "coordinator_ticks", out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
