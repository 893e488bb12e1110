"""Benchmarks never write into the source tree (issue #25): ``--out DIR``, default ``runs/benchmarks/`` (ignored).

Every script in benchmarks/ but performance.py and solvers.py (their own output, docs/performance.md) and
faults.py (its own ``--out``, docs/reliability.md) takes
``--out`` and defaults to ``runs/benchmarks``; the cheapest one is run for real into a temporary folder.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ["check_time.py", "codec.py", "coordinator_ticks.py", "coupling.py", "dashboard_overhead.py", "limits.py",
           "memory.py", "roundtrip.py", "sqp_quick.py", "swarm.py", "sweep.py", "throughput.py", "tls_overhead.py"]


def test_every_benchmark_takes_out_and_defaults_to_runs():
    found = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))
    assert sorted(set(found) - {"performance.py", "solvers.py", "faults.py"}) == sorted(SCRIPTS)
    for name in SCRIPTS:
        src = (ROOT / "benchmarks" / name).read_text()
        assert "add_out_argument(" in src and "write_result(" in src, name
        assert '"results"' not in src and "results/" not in src, f"{name} still names benchmarks/results"
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import _out
    finally:
        sys.path.pop(0)
    assert _out.DEFAULT == ROOT / "runs" / "benchmarks"
    ignored = subprocess.run(["git", "check-ignore", "-q", str(_out.DEFAULT / "x.json")], cwd=ROOT)
    assert ignored.returncode == 0, "runs/benchmarks is not git-ignored"


@pytest.mark.timeout(120)
def test_codec_writes_into_out(tmp_path: Path):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "codec.py"), "--number", "50", "--repeat", "1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=110, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "codec.json").read_text())["rows"]
    assert {x["method"] for x in rows} >= {"cmda.codec", "json", "pickle"}
