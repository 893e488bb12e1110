"""How long ``cmda check`` takes on each shipped scenario (issue #21: "every check bounded, in seconds").

    .venv/bin/python benchmarks/check_time.py [--out DIR] [--scenarios cstr,wingrock] [--shapes B-1-0.05-gov-5000]
                                                                                        # writes DIR/check_time.json

Each case is a fresh ``cmda check`` subprocess (imports included), timed in wall clock and in the
child's CPU time (user + system, from ``resource.getrusage``). For an ODE model the model bounds
run on generated C (``coordinator.mpc.codegen.compile_externals``); three cases per such scenario,
in the same command: ``cold cache`` (a fresh ``CMDA_CACHE_DIR``: the compiler runs), ``warm cache``
(the same folder again: the library is loaded), and ``no compiler`` (``CMDA_CC`` names a missing
compiler: CasADi's virtual machine, the baseline). Every case must print the same rows.
``--shapes``: named plausible-but-slow shapes of ``tests/unit/cmda/scenario/shapes.py`` (linear: no
bounds to compile, one case each).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from _machine import cpu_model  # noqa: E402
from _out import add_out_argument, write_result  # noqa: E402

CMDA = [sys.executable, "-c", "import sys; from cmda.cli import main; sys.exit(main(sys.argv[1:]))"]


def one(path: Path, env: dict[str, str]) -> dict[str, object]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([*CMDA, "check", str(path)], capture_output=True,
                       text=True, env={**os.environ, **env}, timeout=900, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # the governor row prints its own solve time: not part of what must agree
    rows = [ln.rsplit(",", 1)[0] if "governor feasible" in ln else ln for ln in r.stdout.splitlines()]
    return {"exit": r.returncode, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "rows": rows,
            "stderr": r.stderr[-500:]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="cstr,cstr_assumptions,wingrock")
    ap.add_argument("--shapes", default="", help="names of shapes.NAMED (tests/unit/cmda/scenario/shapes.py)")
    add_out_argument(ap)
    args = ap.parse_args()
    out: dict[str, object] = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpu": cpu_model(),
                              "cpus": os.cpu_count(), "load_before": os.getloadavg()[0], "cases": {}}
    print(f"{'scenario':<18} {'case':<12} {'exit':>4} {'wall s':>8} {'cpu s':>8}")
    ok = True
    for sc in args.scenarios.split(","):
        with tempfile.TemporaryDirectory(prefix="cmda-check-cache-") as cache:
            cases = {"cold cache": {"CMDA_CACHE_DIR": cache}, "warm cache": {"CMDA_CACHE_DIR": cache},
                     "no compiler": {"CMDA_CACHE_DIR": cache, "CMDA_CC": "cmda-no-such-compiler"}}
            got = {}
            for name, env in cases.items():
                got[name] = r = one(ROOT / "scenarios" / f"{sc}.yaml", env)
                print(f"{sc:<18} {name:<12} {r['exit']:>4} {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f}", flush=True)
            same = len({tuple(r["rows"]) for r in got.values()}) == 1
            ok &= same
            vm, warm = got["no compiler"], got["warm cache"]
            got["no compiler / warm cache"] = {"wall": round(vm["wall_s"] / warm["wall_s"], 2),
                                               "cpu": round(vm["cpu_s"] / warm["cpu_s"], 2), "same rows": same}
            print(f"{sc:<18} no compiler / warm cache: wall {got['no compiler / warm cache']['wall']}x, "
                  f"cpu {got['no compiler / warm cache']['cpu']}x, same rows: {same}")
            out["cases"][sc] = got  # type: ignore[index]
    if args.shapes:
        sys.path.insert(0, str(ROOT / "tests" / "unit" / "cmda" / "scenario"))
        import shapes

        with tempfile.TemporaryDirectory(prefix="cmda-check-shape-") as tmp:
            for name in args.shapes.split(","):
                path = Path(tmp) / f"{name}.yaml"
                path.write_text(shapes.NAMED[name])
                r = one(path, {})
                print(f"{name:<18} {'shape':<12} {r['exit']:>4} {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f}", flush=True)
                out["cases"][f"shape {name}"] = r  # type: ignore[index]
    out["load_after"] = os.getloadavg()[0]
    path = write_result(args.out, "check_time", out)
    print(f"wrote {path} (load {out['load_before']:.1f} -> {out['load_after']:.1f})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
