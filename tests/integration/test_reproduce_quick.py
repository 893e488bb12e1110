"""``cmda reproduce --quick`` on the wing-rock cases: the claims still match docs/reproduction.json.

The CSTR's quick cases take ~5 min of CPU each; their claims are tested, with margins, by
tests/integration/test_examples.py. ``cmda reproduce --quick`` (all checked cases) is the command
to run by hand or in a long CI job.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(240)
def test_reproduce_quick_wingrock_claims_unchanged(tmp_path):
    out = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "cmda.cli", "reproduce", "--quick", "--cases", "wingrock,wingrock_tube",
                        "--out", str(out)], capture_output=True, text=True, timeout=230, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "0 changed" in r.stdout
    doc = json.loads((out / "reproduction.json").read_text())
    assert set(doc["cases"]) == {"wingrock", "wingrock_tube"} and doc["quick"] is True
    ref = json.loads((ROOT / "docs" / "reproduction.json").read_text())
    for name, case in doc["cases"].items():  # the doc's numbers are today's (not stale), to rounding across machines
        for mode, agents in case["modes"].items():
            for aid, m in agents.items():
                for k in ("tail_rms", "final_error", "cost", "tracking_iae", "weight_error"):
                    want = ref["cases"][name]["modes"][mode][aid][k]
                    assert m[k] == pytest.approx(want, rel=1e-6), (name, mode, aid, k)
    assert (out / "tables.md").read_text().count("| wing rock") >= 8
