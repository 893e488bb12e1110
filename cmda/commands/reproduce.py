"""``cmda reproduce [--quick] [--out DIR] [--doc FILE]``: rerun the paper's examples, write the tables.

Every case is one scenario file of ``scenarios/`` with at most one setting changed (the MPC's
terminal cost, or the units reading of wing rock), run in-process (lockstep, bit-reproducible)
adaptive and baseline with the same seed. The outputs:

* ``DIR/reproduction.json``: per case and agent the metrics (cmda.harness.report, with their
  windows) and the *claims*: booleans such as "adaptation beats the baseline on the tail";
* ``DIR/tables.md``: the Markdown tables;
* with ``--doc FILE``: the sections of FILE between ``<!-- BEGIN GENERATED: name -->`` and
  ``<!-- END GENERATED: name -->`` are replaced by the tables of the same name (nothing else of
  the file changes), and the JSON is also written next to FILE (``docs/reproduction.json``, the
  reference of ``--quick``). ``--from-json`` renders an earlier run's JSON instead of running.

``--quick`` runs only the cases whose claims are checked (the scenarios' own settings, at their
own step counts: the tail window needs them) and compares every claim with the reference file
(``--reference``, default docs/reproduction.json, written by the full form). Exit 1 when a
claim changed: who beats whom, ignition, ``K -> -W``, monotone ``V_a``, no violation.
"""

from __future__ import annotations

import argparse
import copy
import datetime as _dt
import json
import platform
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cmda.commands.base import CliError, ExitCode

ROOT = Path(__file__).resolve().parents[2]
DEG = 57.29577951308232
KW_TOL = 1e-9  # "K -> -W": ||K_T + W||_F below this


@dataclass(frozen=True)
class Case:
    name: str
    scenario: str
    label: str
    overrides: dict[str, Any] = field(default_factory=dict)
    quick: bool = False  # checked by --quick


CASES = [
    Case("wingrock", "wingrock.yaml", "wing rock, paper terminal", quick=True),
    Case("wingrock-reference", "wingrock.yaml", "wing rock, terminal about x^r_{t+N}", {"mpc.terminal": "reference"}),
    Case("wingrock-deg-phi", "wingrock.yaml", "wing rock, phi in degrees (eps = 1 acts as 3.05e-4)",
         {"features.units": "output_scale"}),
    Case("wingrock_tube", "wingrock_tube.yaml", "wing rock W/10, paper terminal", quick=True),
    Case("wingrock_tube-reference", "wingrock_tube.yaml", "wing rock W/10, terminal about x^r_{t+N}",
         {"mpc.terminal": "reference"}),
    Case("cstr", "cstr.yaml", "CSTR W = 2 (paper), paper terminal", quick=True),
    Case("cstr-reference", "cstr.yaml", "CSTR W = 2, terminal about x^r_{t+N}", {"mpc.terminal": "reference"}),
    Case("cstr_assumptions", "cstr_assumptions.yaml", "CSTR W = 0.01, paper terminal", quick=True),
    Case("cstr_assumptions-reference", "cstr_assumptions.yaml", "CSTR W = 0.01, terminal about x^r_{t+N}",
         {"mpc.terminal": "reference"}),
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="only the checked cases; compare their claims with --reference")
    p.add_argument("--out", metavar="DIR", default="runs/reproduce", help="where reproduction.json/.md go")
    p.add_argument("--doc", metavar="FILE", help="rewrite the generated sections of FILE (e.g. docs/reproduction.md)")
    p.add_argument("--reference", metavar="JSON", default=str(ROOT / "docs" / "reproduction.json"),
                   help="claims to compare with (--quick; default docs/reproduction.json)")
    p.add_argument("--cases", metavar="NAMES", help="comma-separated case names (default: all, or the quick ones)")
    p.add_argument("--jobs", type=int, default=1, help="cases run in parallel processes")
    p.add_argument("--from-json", metavar="JSON", help="render this reproduction.json (no runs)")


def _data(case: Case) -> tuple[dict[str, Any], str]:
    from cmda.scenario.load import read_scenario_data

    data, src = read_scenario_data(ROOT / "scenarios" / case.scenario)
    data = copy.deepcopy(data)
    for key, value in case.overrides.items():
        if key == "mpc.terminal":
            data["mpc"]["terminal"] = value
        elif key == "features.units" and value == "output_scale":  # the previous reading: phi scaled to degrees
            f = data["features"]
            f.pop("disturbance_scale", None)
            f["output_scale"] = DEG
        else:
            raise CliError(f"case {case.name}: unknown override {key}={value!r}")
    return data, src


def _ignition(a: Any, x: Any, dt: float) -> float | None:
    """CSTR: first time ``z`` crosses the midpoint between its initial and equilibrium values."""
    import numpy as np

    z = x[:, 1]
    above = np.nonzero(z >= 0.5 * (a.x0[1] + a.x_e[1]))[0]
    return float(above[0] * dt) if above.size else None


def run_case(case: Case, steps: int | None = None) -> dict[str, Any]:
    """Both modes of one case: metrics per agent, plus the CSTR's ignition time."""
    import tempfile

    from cmda.harness import report
    from cmda.harness.inproc import run_inproc, save_nodes
    from cmda.scenario.load import parse_experiment

    data, src = _data(case)
    exp = parse_experiment(data, src)
    out: dict[str, Any] = {"label": case.label, "scenario": f"scenarios/{case.scenario}", "overrides": case.overrides,
                           "steps": steps or exp.steps, "modes": {}}
    with tempfile.TemporaryDirectory(prefix="cmda-reproduce-") as tmp:
        for adapt in (True, False):
            mode = "adaptive" if adapt else "baseline"
            run = run_inproc(exp, f"repro-{mode}", adapt=adapt, steps=steps)
            nodes = Path(tmp) / mode
            save_nodes(run, nodes)
            c_arr, c_meta, agents = report.load_nodes(nodes, exp)
            traj = report.merge(exp, c_arr, agents)
            met = report.build_metrics(exp, mode, "inproc", "lockstep", traj, c_meta, agents)
            per = {}
            for a in exp.agents:
                m = {k: met["agents"][a.id][k] for k in ("final_error", "tail_rms", "tail_max", "tail_window",
                                                          "settling_step", "tracking_iae", "cost", "weight_error",
                                                          "max_state_violation", "max_input_violation",
                                                          "lyapunov_monotone", "mpc_failures", "saturated_steps")}
                if exp.agents[0].model.kind == "cstr":
                    m["ignition_s"] = _ignition(a, traj[f"{a.id}/x"], exp.dt)
                per[a.id] = m
            out["modes"][mode] = per
    out["claims"] = claims(out)
    return out


def claims(res: dict[str, Any]) -> dict[str, bool | None]:
    """The booleans the reproduction states, per agent: who beats whom, K -> -W, V_a, violations, ignition."""
    c: dict[str, bool | None] = {}
    ad, bl = res["modes"]["adaptive"], res["modes"]["baseline"]
    for aid, a in ad.items():
        b = bl[aid]
        c[f"{aid}: adaptive tail_rms < baseline"] = (None if a["tail_rms"] is None or b["tail_rms"] is None
                                                     else bool(a["tail_rms"] < b["tail_rms"]))
        c[f"{aid}: adaptive cost < baseline"] = bool(a["cost"] < b["cost"])
        c[f"{aid}: K -> -W (||K_T + W|| < {KW_TOL:g})"] = bool(a["weight_error"] < KW_TOL)
        c[f"{aid}: V_a monotone"] = bool(a["lyapunov_monotone"])
        c[f"{aid}: no violation of X or U (both modes)"] = all(
            m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0 for m in (a, b))
        if "ignition_s" in a:
            c[f"{aid}: adaptive ignites"] = a["ignition_s"] is not None
            c[f"{aid}: baseline ignites"] = b["ignition_s"] is not None
    return c


def _g(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.3g}"


def tables(results: dict[str, Any]) -> dict[str, str]:
    """Markdown per section: ``metrics-<scenario>`` (every case of a scenario file) and ``claims``."""
    by_scn: dict[str, list[str]] = {}
    for name, r in results.items():
        by_scn.setdefault(Path(r["scenario"]).stem, []).append(name)
    out: dict[str, str] = {}
    for scn, names in by_scn.items():
        cstr = any("ignition_s" in m for n in names for m in results[n]["modes"]["adaptive"].values())
        head = ["case", "agent", "mode", "tail_rms", "tail window", "final_error", "tracking_iae", "cost",
                "‖K_T+W‖", "V_a monotone", "max violation x, u", "MPC failures"] + (["ignition (s)"] if cstr else [])
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for n in names:
            r = results[n]
            for mode in ("adaptive", "baseline"):
                for aid, m in r["modes"][mode].items():
                    w = m["tail_window"]
                    row = [f"{r['label']} (`{n}`)", aid, mode, _g(m["tail_rms"]),
                           f"[{w['start_step']}, {w['end_step']}]" if w["valid"] else "too short",
                           _g(m["final_error"]), _g(m["tracking_iae"]), _g(m["cost"]), _g(m["weight_error"]),
                           _g(m["lyapunov_monotone"]),
                           f"{_g(m['max_state_violation'])}, {_g(m['max_input_violation'])}",
                           _g(m["mpc_failures"])] + ([_g(m.get("ignition_s"))] if cstr else [])
                    lines.append("| " + " | ".join(row) + " |")
        out[f"metrics-{scn}"] = "\n".join(lines)
    lines = ["| case | claim | holds |", "|---|---|---|"]
    for n, r in results.items():
        for k, v in r["claims"].items():
            lines.append(f"| `{n}` | {k} | {_g(v)} |")
    out["claims"] = "\n".join(lines)
    return out


def replace_sections(text: str, sections: dict[str, str], stamp: str) -> tuple[str, list[str]]:
    """Replace every ``<!-- BEGIN GENERATED: name -->`` ... ``<!-- END GENERATED: name -->`` whose name is in
    ``sections``; returns the text and the names replaced. Unknown names are left as they are."""
    done: list[str] = []

    def sub(m: re.Match[str]) -> str:
        name = m.group(1)
        if name not in sections:
            return m.group(0)
        done.append(name)
        return (f"<!-- BEGIN GENERATED: {name} -->\n<!-- written by `cmda reproduce`, {stamp}; do not edit -->\n"
                f"{sections[name]}\n<!-- END GENERATED: {name} -->")

    pat = re.compile(r"<!-- BEGIN GENERATED: ([\w.-]+) -->.*?<!-- END GENERATED: \1 -->", re.S)
    return pat.sub(sub, text), done


def changed_claims(results: dict[str, Any], reference: dict[str, Any]) -> list[str]:
    """Every claim of ``results`` that differs from ``reference`` (or is missing there)."""
    diffs = []
    for n, r in results.items():
        ref = reference.get("cases", {}).get(n, {}).get("claims")
        if ref is None:
            diffs.append(f"{n}: not in the reference")
            continue
        for k, v in r["claims"].items():
            if ref.get(k, "missing") != v:
                diffs.append(f"{n}: {k}: reference {ref.get(k, 'missing')}, now {v}")
    return diffs


def _run_named(name: str) -> tuple[str, dict[str, Any]]:
    return name, run_case(next(c for c in CASES if c.name == name))


def run(args: argparse.Namespace) -> int:
    import casadi
    import osqp

    if args.from_json:
        return _write(args, json.loads(Path(args.from_json).read_text()))

    names = [c.name for c in CASES if c.quick or not args.quick]
    if args.cases:
        want = [s.strip() for s in args.cases.split(",") if s.strip()]
        unknown = sorted(set(want) - {c.name for c in CASES})
        if unknown:
            raise CliError(f"--cases: unknown {unknown}; expected some of {[c.name for c in CASES]}")
        names = [n for n in names if n in want]
    if args.jobs < 1:
        raise CliError(f"--jobs: expected >= 1, got {args.jobs}")
    started = _dt.datetime.now(_dt.timezone.utc)
    results: dict[str, Any] = {}
    if args.jobs == 1:
        for n in names:
            print(f"cmda reproduce: {n} ...", file=sys.stderr, flush=True)
            results[n] = _run_named(n)[1]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            done = dict(pool.map(_run_named, names))
        results = {n: done[n] for n in names}
    took = (_dt.datetime.now(_dt.timezone.utc) - started).total_seconds()
    machine = {"python": platform.python_version(), "machine": platform.machine(), "cpus": _cpus(),
               "casadi": casadi.__version__, "osqp": getattr(osqp, "__version__", "?")}
    doc = {"generated": started.strftime("%Y-%m-%d %H:%M UTC"), "seconds": round(took, 1), "quick": args.quick,
           "machine": machine, "cases": results}
    return _write(args, doc)


def _write(args: argparse.Namespace, doc: dict[str, Any]) -> int:
    results, machine, took = doc["cases"], doc["machine"], float(doc["seconds"])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "reproduction.json").write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")
    secs = tables(results)
    stamp = f"{doc['generated']}, {took:.0f} s, Python {machine['python']}, {machine['cpus']} CPUs, " \
            f"casadi {machine['casadi']}, osqp {machine['osqp']}"
    (out / "tables.md").write_text("\n\n".join(f"## {k}\n\n{v}" for k, v in secs.items()) + "\n")
    print(f"cmda reproduce: {len(results)} cases in {took:.0f} s -> {out}/reproduction.json, tables.md")
    if args.doc:
        p = Path(args.doc)
        text, done = replace_sections(p.read_text(), secs, stamp)
        p.write_text(text)
        p.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
        print(f"cmda reproduce: {p}: sections {done} regenerated")
    rc = ExitCode.OK
    if args.quick:
        ref_path = Path(args.reference)
        if not ref_path.exists():
            raise CliError(f"--reference: {ref_path} does not exist (the full form writes it)")
        diffs = changed_claims(results, json.loads(ref_path.read_text()))
        for d in diffs:
            print(f"cmda reproduce: CLAIM CHANGED: {d}", file=sys.stderr)
        print(f"cmda reproduce: {sum(len(r['claims']) for r in results.values())} claims, {len(diffs)} changed")
        rc = ExitCode.FAILED if diffs else ExitCode.OK
    return rc


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)
