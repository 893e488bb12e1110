"""The failover time of a hot-standby coordinator (issue #26), measured on real processes with real signals.

    flock /tmp/cmda-heavy.lock .venv/bin/python benchmarks/failover.py [--repeats 3] [--out DIR] [--docs]

Each row is ``cmda run scenarios/wingrock.yaml --clock realtime --standby 1`` (secured default, 300 steps,
dt = 50 ms) with the active coordinator's process sent SIGKILL (or SIGSTOP, then SIGCONT 2 s later) when the
agents have recorded step 100. Per run:

* ``kill_to_command_ms``: from the signal (this process's wall clock just before ``os.kill``) to the first
  command the standby published under its new term (its wall clock: the same machine); the failover time;
* ``detect_ms``: from the signal to the standby's decision to take over (the token's going, or the lease);
* ``plan_steps_after``: steps the agents applied a buffered plan instead of a fresh command in the 20 steps
  after the signal (0: the standby served the next step on time), ``fallback_steps``: on the fallback law;
* ``max_dx``: the largest state difference from the unfaulted run (the deterministic in-process lockstep run:
  a realtime run whose commands all arrive in time is the same run), ``max_state_violation``.

``--docs`` writes the table between the markers in docs/reliability.md; the JSON goes to
``runs/benchmarks/failover.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _out import add_out_argument, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WINGROCK = ROOT / "scenarios" / "wingrock.yaml"
AGENTS = ("a1", "a2")
DOC = ROOT / "docs" / "reliability.md"
START, END = "<!-- failover:start (benchmarks/failover.py --docs) -->", "<!-- failover:end -->"
AT_STEP = 100


def cmda(*args: str) -> list[str]:
    return [sys.executable, "-m", "cmda.cli", *args]


def recorded_step(nodes: Path, aid: str) -> int:
    from cmda.records import read_piece

    try:
        rows = read_piece(nodes / f"agent-{aid}.0.rec")[0]
    except (OSError, ValueError):
        return -1
    s = rows.get("step")
    return int(s[-1]) if s is not None and len(s) else -1


def active_coordinator(launcher: subprocess.Popen) -> psutil.Process:
    """The active coordinator's process (``--leased``) among the launcher's children."""
    for k in psutil.Process(launcher.pid).children():
        try:
            if "--leased" in k.cmdline():
                return k
        except psutil.Error:
            continue
    raise RuntimeError("no active coordinator process")


def reference(tmp: Path) -> dict[str, np.ndarray]:
    out = tmp / "ref"
    subprocess.run(cmda("run", str(WINGROCK), "--transport", "inproc", "--viewer", "none", "--quiet", "--out",
                        str(out)), check=True, capture_output=True, timeout=600)
    with np.load(out / "trajectories.npz") as z:
        return {a: z[f"{a}/x"] for a in AGENTS}


def faulted_run(tmp: Path, name: str, fault: str | None, stop_s: float = 2.0) -> dict:
    """One run with ``fault`` (``kill``, ``stop`` or None) at the agents' step AT_STEP; its figures."""
    out = tmp / name
    p = subprocess.Popen(cmda("run", str(WINGROCK), "--clock", "realtime", "--standby", "1", "--viewer", "none",
                              "--quiet", "--allow-degraded", "--out", str(out)),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_sig = None
    try:
        nodes = out.with_name(out.name + ".partial") / "nodes"
        t_end = time.monotonic() + 180
        if fault is not None:
            while min(recorded_step(nodes, a) for a in AGENTS) < AT_STEP:
                if p.poll() is not None or time.monotonic() > t_end:
                    raise RuntimeError(f"{name}: the agents did not reach step {AT_STEP}")
                time.sleep(0.01)
            c = active_coordinator(p)
            t_sig = time.time()
            os.kill(c.pid, signal.SIGKILL if fault == "kill" else signal.SIGSTOP)
            if fault == "stop":
                time.sleep(stop_s)
                os.kill(c.pid, signal.SIGCONT)
        so, se = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    if p.returncode != 0:
        raise RuntimeError(f"{name}: cmda run exited {p.returncode}:\n{se[-3000:]}")
    met = json.loads((out / "metrics.json").read_text())
    sb = met["standby"]
    row: dict = {"name": name, "fault": fault, "verdict": met["verdict"]["status"],
                 "fallback_steps": sb["fallback_steps"], "takeovers": len(sb["takeovers"]),
                 "standdowns": len(sb["standdowns"]),
                 "max_state_violation": max(met["agents"][a]["max_state_violation"] for a in AGENTS)}
    if t_sig is not None and sb["takeovers"]:
        t = sb["takeovers"][0]
        row["detect_ms"] = round((t["at"] - t_sig) * 1e3, 2)
        row["kill_to_command_ms"] = (round((t["first_command_at"] - t_sig) * 1e3, 2)
                                     if t.get("first_command_at") else None)
        row["why"] = t["why"]
    from cmda.harness.standby import _sources

    nodes = out / "nodes"
    row["plan_steps_after"] = int(sum(np.sum(_sources(nodes, a)[AT_STEP:AT_STEP + 20] == 1) for a in AGENTS))
    with np.load(out / "trajectories.npz") as z:
        row["x"] = {a: z[f"{a}/x"] for a in AGENTS}
    row["refused"] = {a: sb["agents"][a]["refused"] for a in AGENTS}
    return row


def table(rows: list[dict], dt_ms: float) -> str:
    lines = ["| run | fault at step 100 | take-overs | signal -> decision (ms) | signal -> first command (ms) "
             "| buffered steps after | fallback steps | max dx vs unfaulted | max X violation | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda k: "" if r.get(k) is None else f"{r[k]:g}"  # noqa: E731
        lines.append(f"| {r['name']} | {r['fault'] or 'none'} | {r['takeovers']} | {f('detect_ms')} | "
                     f"{f('kill_to_command_ms')} | {r['plan_steps_after']} | {r['fallback_steps']} | "
                     f"{r['max_dx']:.2e} | {r['max_state_violation']:g} | {r['verdict']} |")
    kills = [r["kill_to_command_ms"] for r in rows if r["fault"] == "kill" and r.get("kill_to_command_ms")]
    if kills:
        lines.append("")
        lines.append(f"SIGKILL failover: median {statistics.median(kills):.1f} ms, max {max(kills):.1f} ms "
                     f"(dt = {dt_ms:g} ms) over {len(kills)} runs.")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="SIGKILL runs (default 3)")
    ap.add_argument("--docs", action="store_true", help="write the table into docs/reliability.md")
    add_out_argument(ap)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="cmda-failover-") as d:
        tmp = Path(d)
        ref = reference(tmp)
        rows = [faulted_run(tmp, "unfaulted", None)]
        rows += [faulted_run(tmp, f"sigkill-{i + 1}", "kill") for i in range(args.repeats)]
        rows.append(faulted_run(tmp, "sigstop-2s", "stop"))
    for r in rows:
        x = r.pop("x")
        r["max_dx"] = float(max(np.max(np.abs(x[a] - ref[a][:len(x[a])])) for a in AGENTS))
        print(json.dumps(r), flush=True)
    load = os.getloadavg()
    text = (f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on 2 shared cores, load {load0:.1f} at the "
            f"start and {load[0]:.1f} at the end, by `benchmarks/failover.py --docs`.\n\n" + table(rows, 50.0))
    print(text)
    path = write_result(args.out, "failover", {"rows": rows, "load": load, "at_step": AT_STEP})
    print(f"wrote {path} (load {load[0]:.1f})")
    if args.docs:
        doc = DOC.read_text()
        i, j = doc.index(START) + len(START), doc.index(END)
        DOC.write_text(doc[:i] + "\n" + text + "\n" + doc[j:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
