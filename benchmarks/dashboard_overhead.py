"""Cost of the Rerun dashboard inside a control loop, as a ratio against the same loop without it.

    .venv/bin/python benchmarks/dashboard_overhead.py
    .venv/bin/python benchmarks/dashboard_overhead.py --steps 20000 --agents 4 --work-n 32 --repeat 5
    .venv/bin/python benchmarks/dashboard_overhead.py --scenario scenarios/wingrock.yaml   # + a real run
    .venv/bin/python benchmarks/dashboard_overhead.py --fleet 1000 --fleet-only            # a fleet of 1000

One synthetic step does, per agent, the numeric work of a step (a ``work_n`` x ``work_n``
matmul plus a small state update, like an agent's dynamics and adaptive law), builds the step's
telemetry (``AgentTelemetry``, ``CoordinatorTelemetry``, two ``LinkTelemetry``) and encodes it
with :mod:`cmda.codec`, which the runtime does anyway. The dashboard variants additionally call
``Dashboard.handle(key, payload)`` on each of those messages, in the same thread, as a dashboard
in the same process would. Modes:

* ``none``: decode and buffer only (no Rerun sink);
* ``save``: FileSink to a temporary .rrd (``send_columns`` every ``--flush-every`` rows);
* ``serve``: GrpcServerSink on 127.0.0.1 (no web viewer process, nobody connected).

A ``codec.decode`` variant (decode every message, nothing else) shows how much of the cost
is the wire decoding that any in-process consumer pays.

``--fleet M``: a dashboard process's own cost for ``M`` agents. The telemetry of ``--fleet-steps``
steps (per agent and step an ``AgentTelemetry`` and a ``CoordinatorTelemetry``, plus two
``LinkTelemetry`` with ``--fleet-links``) is encoded first; then the time of ``Dashboard.handle`` over
that stream is measured (mode ``save``, a real ``FileSink``; the agents are known from the start, as
from the scenario; no ``AgentInfo``, so each agent's "no AgentInfo" note is logged once), for the
fleet view and for the per-agent view of every agent (``--fleet-variants``), against
``cmda.wire.validate.accept`` of every sample alone (what any Python subscriber pays). Reported per
step, per agent-step, as the share of one core at 20 Hz, and in ``.rrd`` bytes per step (what the
viewer has to ingest and keep).

Every variant runs ``--repeat`` times, interleaved; the best (minimum) time is reported in
µs per step, plus the ratio to the baseline and the extra µs per step. ``close()`` (final flush
and footer) is timed separately. The machine is shared and noisy: compare ratios, not times.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _out import add_out_argument, write_result  # benchmarks/ is on sys.path when a script runs

from cmda.dashboard.app import TELEMETRY, Dashboard
from cmda.wire import codec, keys
from cmda.wire import messages as msg


def _step_messages(run: str, agents: list[str], k: int, x: np.ndarray, K: np.ndarray, dt: float) -> list:
    """Encode one step's telemetry (what the agents and the coordinator publish)."""
    out = []
    t = k * dt
    for i, a in enumerate(agents):
        h = msg.Header(msg.PROTOCOL_VERSION, run, a, k + 1, k, t)  # seq counts from 1 (cmda.wire.validate)
        u_m = -0.5 * x[i, :1]
        u_a = K[i] @ x[i]
        tel = msg.AgentTelemetry(h, t, x[i], np.zeros(2), np.zeros(1), u_m, u_a, u_m + u_a, K[i],
                                 float(np.linalg.norm(K[i])), float(np.sum(K[i] ** 2)), 0, False, 0, 0.4)
        out.append((keys.telemetry(run, "agent", a), codec.encode(tel)))
        hc = msg.Header(msg.PROTOCOL_VERSION, run, "coordinator", k + 1, k, t)
        ct = msg.CoordinatorTelemetry(hc, a, 2.0, 2.5, True, False, 0, len(agents))
        out.append((keys.telemetry(run, "coordinator", "coordinator"), codec.encode(ct)))
        for d in ("up", "down"):
            lt = msg.LinkTelemetry(hc, f"{a}/{d}", k + 1, k + 1, 0, 0, 1, 0.0, 5.0)
            out.append((keys.telemetry(run, "link", f"{a}-{d}"), codec.encode(lt)))
    return out


def run_loop(steps: int, agents: list[str], work_n: int, dash: Dashboard | None,
             decode_only: bool = False) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) for ``steps`` steps (the dashboard's close() excluded).

    The CPU time is the whole process's (``time.process_time``), so it includes Rerun's
    background batcher and sink threads; it is also less disturbed by other load on the host.
    """
    rng = np.random.default_rng(0)
    A = rng.standard_normal((work_n, work_n)) / work_n
    v = rng.standard_normal(work_n)
    x = rng.standard_normal((len(agents), 2))
    K = np.zeros((len(agents), 1, 2))
    dt = 0.01
    run = dash.run_id if dash is not None else "bench"
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        for i in range(len(agents)):        # the numeric work of a step
            v = np.tanh(A @ v)
            x[i] = x[i] + dt * np.array([x[i, 1], -x[i, 0] + 0.1 * v[0]])
            K[i] -= dt * 0.1 * np.outer(x[i, :1], x[i])
        items = _step_messages(run, agents, k, x, K, dt)
        if dash is not None:
            for key, payload in items:
                dash.handle(key, payload)
        elif decode_only:
            for _key, payload in items:
                codec.decode(payload)
    return time.perf_counter() - t0, time.process_time() - c0


def real_run(scenario: str, steps: int, mode: str | None, tmp: str, tag: str) -> tuple[float, float, float]:
    """(wall s, process CPU s) of ``run_inproc`` with the dashboard as the bus observer, and close() s."""
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment

    exp = load_experiment(scenario)
    run_id = f"bench-real-{tag}"
    dash = None
    if mode is not None:
        dash = Dashboard(run_id, mode=mode, rrd_path=str(Path(tmp) / f"real-{tag}.rrd"), web_viewer=False, quiet=True)
    t0, c0 = time.perf_counter(), time.process_time()
    run_inproc(exp, run_id, steps=steps, observer=dash.handle if dash is not None else None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    t0 = time.perf_counter()
    if dash is not None:
        dash.close()
        assert dash.dropped == 0 and dash.samples.get("agent", 0) == steps * len(exp.agents), dash.samples
    return wall, cpu, time.perf_counter() - t0


def fleet_stream(run: str, m: int, steps: int, links: bool) -> list[tuple[str, bytes]]:
    """The encoded telemetry of ``steps`` steps of ``m`` agents (agent and coordinator, links if asked)."""
    agents = [f"a{i + 1}" for i in range(m)]
    rng = np.random.default_rng(0)
    x = rng.standard_normal((m, 2))
    K = np.zeros((m, 1, 2))
    out = []
    for k in range(steps):
        x += 0.01 * np.c_[x[:, 1], -x[:, 0]]
        K -= 0.001 * x[:, None, :]
        out += [item for item in _step_messages(run, agents, k, x, K, 0.05) if links or "/tel/link/" not in item[0]]
    return out


def fleet_bench(m: int, steps: int, links: bool, repeat: int, tmp: str,
                variants: tuple[str, ...] = ("accept", "fleet", "agents")) -> dict:
    """CPU and wall time of a dashboard's handle() over the stream of ``m`` agents, per view (module doc)."""
    from cmda.wire import validate

    run = f"bench-fleet-{m}"
    stream = fleet_stream(run, m, steps, links)
    res: dict = {"agents": m, "steps": steps, "links": links, "messages": len(stream), "variants": {}}
    for r in range(repeat):
        for v in ("accept", *[v for v in variants if v != "accept"]):  # the baseline always
            dash = None
            path = Path(tmp) / f"fleet-{v.replace('/', '-')}-{r}.rrd"
            if v != "accept":
                # the agents are known from the start (as from the scenario): one blueprint, not one per new agent
                dash = Dashboard(run, mode="save", rrd_path=str(path), web_viewer=False, quiet=True,
                                 view="agents" if v == "agents" else "fleet", agent_ids=[f"a{i + 1}" for i in range(m)],
                                 fleet_every=int(v.removeprefix("fleet/")) if v.startswith("fleet/") else 1)
            t0, c0 = time.perf_counter(), time.process_time()
            if dash is None:
                for _key, payload in stream:
                    validate.accept(payload, expect=TELEMETRY, run_id=run)
            else:
                for key, payload in stream:
                    dash.handle(key, payload)
            t1, c1 = time.perf_counter(), time.process_time()
            close_s = 0.0
            if dash is not None:
                dash.close()
                close_s = time.perf_counter() - t1
                assert dash.dropped == 0, dash.last_error
            cpu, wall = c1 - c0 + (time.process_time() - c1), t1 - t0 + close_s  # close() included
            best = res["variants"].get(v)
            if best is None or cpu < best["cpu_s"]:
                res["variants"][v] = {"cpu_s": cpu, "wall_s": wall, "close_s": close_s,
                                      "rrd_bytes": path.stat().st_size if path.exists() else 0,
                                      "focused": len(dash.fleet.focus) if dash is not None and dash.fleet else None}
    base = res["variants"]["accept"]["cpu_s"]
    print(f"fleet: {m} agents x {steps} steps, {len(stream)} messages ({len(stream) / (m * steps):.0f} per "
          f"agent-step), mode save, best of {repeat} (close() included)")
    print(f"{'variant':<28}{'CPU ms/step':>12}{'µs/agent-step':>15}{'core @20 Hz':>12}{'ratio':>7}"
          f"{'wall ms/step':>13}{'rrd kB/step':>12}")
    for v, d in res["variants"].items():
        ms = d["cpu_s"] / steps * 1e3
        d.update(cpu_ms_per_step=ms, cpu_us_per_agent_step=ms * 1e3 / m, core_share_20hz=ms / 50.0,
                 ratio_to_accept=d["cpu_s"] / base, wall_ms_per_step=d["wall_s"] / steps * 1e3,
                 rrd_kb_per_step=d["rrd_bytes"] / steps / 1e3)
        label = {"accept": "validate.accept only", "fleet": f"dashboard, fleet view ({d['focused']} focused)",
                 "agents": "dashboard, every agent's panels"}.get(v, f"fleet view, every {v[6:]} steps")
        print(f"{label:<28}{ms:>12.1f}{d['cpu_us_per_agent_step']:>15.1f}{d['core_share_20hz']:>12.2f}"
              f"{d['ratio_to_accept']:>7.2f}{d['wall_ms_per_step']:>13.1f}{d['rrd_kb_per_step']:>12.1f}")
    print("(core @20 Hz: CPU seconds per second of a 20 Hz run, > 1 means one core cannot keep up)")
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--agents", type=int, default=2)
    p.add_argument("--work-n", type=int, default=64, help="size of the per-agent matmul of a step")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--flush-every", type=int, default=256)
    p.add_argument("--modes", default="none,save,serve")
    add_out_argument(p)
    p.add_argument("--scenario", metavar="YAML", help="also time a real in-process run (cmda.runner.run_inproc) "
                   "of this scenario without and with the dashboard (save) as the bus observer")
    p.add_argument("--scenario-steps", type=int, default=300)
    p.add_argument("--fleet", type=int, default=0, metavar="M", help="also time a dashboard of M agents (module doc)")
    p.add_argument("--fleet-steps", type=int, default=200)
    p.add_argument("--fleet-links", action="store_true", help="with --fleet: two LinkTelemetry per agent-step too")
    p.add_argument("--fleet-only", action="store_true", help="only the --fleet case")
    p.add_argument("--fleet-variants", default="accept,fleet,agents",
                   help="with --fleet: which of accept (the baseline, always run), fleet, fleet/N (--fleet-every N), "
                        "agents")
    args = p.parse_args(argv)
    if args.fleet_only:
        if not args.fleet:
            p.error("--fleet-only needs --fleet M")
        with tempfile.TemporaryDirectory() as tmp:
            res = fleet_bench(args.fleet, args.fleet_steps, args.fleet_links, args.repeat, tmp,
                              tuple(args.fleet_variants.split(",")))
        print(f"written to {write_result(args.out, 'dashboard_overhead', {'fleet': res})}")
        return 0
    agents = [f"a{i + 1}" for i in range(args.agents)]
    modes = [m for m in args.modes.split(",") if m]
    variants = ["baseline", "decode", *modes]
    wall = {v: float("inf") for v in variants}
    cpu = {v: float("inf") for v in variants}
    close_ms = {m: float("inf") for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        run_loop(200, agents, args.work_n, None)  # warm-up (imports, caches)
        for r in range(args.repeat):
            for v in variants:
                dash = None
                if v not in ("baseline", "decode"):
                    dash = Dashboard(f"bench-{v}-{r}", mode=v, rrd_path=str(Path(tmp) / f"{v}{r}.rrd"),
                                     flush_every=args.flush_every, web_viewer=False, quiet=True)
                w, c = run_loop(args.steps, agents, args.work_n, dash, decode_only=v == "decode")
                wall[v], cpu[v] = min(wall[v], w), min(cpu[v], c)
                if dash is not None:
                    t0 = time.perf_counter()
                    dash.close()
                    close_ms[v] = min(close_ms[v], (time.perf_counter() - t0) * 1e3)
                    assert dash.dropped == 0, dash.last_error
    msgs = 4 * len(agents)
    us_w = {v: t / args.steps * 1e6 for v, t in wall.items()}
    us_c = {v: t / args.steps * 1e6 for v, t in cpu.items()}
    print(f"dashboard overhead: {args.steps} steps x {len(agents)} agents, {msgs} telemetry messages/step, "
          f"work = {args.work_n}x{args.work_n} matmul per agent, flush_every={args.flush_every}, "
          f"best of {args.repeat}")
    print(f"{'variant':<16}{'wall µs/step':>13}{'ratio':>7}{'extra':>8}{'CPU µs/step':>13}{'ratio':>7}{'extra':>8}"
          f"{'extra µs/msg':>14}{'close() ms':>12}")
    result = {"steps": args.steps, "agents": len(agents), "work_n": args.work_n, "flush_every": args.flush_every,
              "messages_per_step": msgs, "python": platform.python_version(), "machine": platform.machine(),
              "variants": {}}
    for v in variants:
        ew, ec = us_w[v] - us_w["baseline"], us_c[v] - us_c["baseline"]
        label = "codec.decode" if v == "decode" else ("dashboard " + v if v != "baseline" else v)
        close = f"{close_ms[v]:>12.1f}" if v in close_ms else f"{'':>12}"
        print(f"{label:<16}{us_w[v]:>13.1f}{us_w[v] / us_w['baseline']:>7.2f}{ew:>8.1f}{us_c[v]:>13.1f}"
              f"{us_c[v] / us_c['baseline']:>7.2f}{ec:>8.1f}{ec / msgs:>14.2f}{close}")
        result["variants"][v] = {"wall_us_per_step": us_w[v], "wall_ratio": us_w[v] / us_w["baseline"],
                                 "cpu_us_per_step": us_c[v], "cpu_ratio": us_c[v] / us_c["baseline"],
                                 "close_ms": close_ms.get(v)}
    print("(codec.decode: cmda.codec.decode of every message and nothing else, which every dashboard variant "
          "includes; extra = µs/step above the baseline)")
    if "save" in modes:
        extra = us_c["save"] - us_c["baseline"]
        print(f"=> save mode costs {extra:.1f} µs CPU per step for {len(agents)} agents "
              f"({extra / 10:.1f} % of a 1 ms step, {extra / 100:.2f} % of a 10 ms step)")
    if args.scenario:
        n = args.scenario_steps
        best_r = {"none": [float("inf")] * 2, "save": [float("inf")] * 2}
        close_s = float("inf")
        with tempfile.TemporaryDirectory() as tmp:
            real_run(args.scenario, 20, None, tmp, "warm")
            for r in range(args.repeat):
                for m in ("none", "save"):
                    w, c, cl = real_run(args.scenario, n, None if m == "none" else m, tmp, f"{m}{r}")
                    best_r[m] = [min(best_r[m][0], w), min(best_r[m][1], c)]
                    if m == "save":
                        close_s = min(close_s, cl)
        (wn, cn), (ws, cs) = best_r["none"], best_r["save"]
        print(f"real in-process run (cmda.runner.run_inproc) of {args.scenario}, {n} steps, best of {args.repeat}:")
        print(f"  without dashboard: {wn / n * 1e3:.2f} ms/step wall, {cn / n * 1e3:.2f} ms/step CPU")
        print(f"  with dashboard (save, bus observer): {ws / n * 1e3:.2f} ms/step wall, {cs / n * 1e3:.2f} ms/step CPU")
        print(f"  ratio: {ws / wn:.3f} wall, {cs / cn:.3f} CPU; close() {close_s * 1e3:.0f} ms")
        result["real"] = {"scenario": args.scenario, "steps": n, "wall_ms_per_step_without": wn / n * 1e3,
                          "cpu_ms_per_step_without": cn / n * 1e3, "wall_ms_per_step_with_save": ws / n * 1e3,
                          "cpu_ms_per_step_with_save": cs / n * 1e3, "wall_ratio": ws / wn, "cpu_ratio": cs / cn,
                          "close_ms": close_s * 1e3}
    if args.fleet:
        with tempfile.TemporaryDirectory() as tmp:
            result["fleet"] = fleet_bench(args.fleet, args.fleet_steps, args.fleet_links, args.repeat, tmp,
                                          tuple(args.fleet_variants.split(",")))
    print(f"written to {write_result(args.out, 'dashboard_overhead', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
