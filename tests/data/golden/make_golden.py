"""Regenerate the saved trajectories that ``tests/integration/test_golden.py`` compares against.

    python tests/data/golden/make_golden.py            # every case
    python tests/data/golden/make_golden.py wingrock   # the cases whose name starts with it

A case runs ``cmda run SCENARIO --transport inproc --compare`` for a few steps, the way a
user runs it, and keeps ``trajectories.npz`` of both modes. Regenerate only in a commit that
changes behaviour on purpose, and say why in its message.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]

# (case name, scenario file, steps): short enough for CI, long enough to exercise the
# governor, the MPC, adaptation, saturation and (for the lossy ones) the links and buffer.
CASES = [
    ("wingrock", "scenarios/wingrock.yaml", 120),
    ("wingrock_tube", "scenarios/wingrock_tube.yaml", 60),
    ("wingrock_lossy", "scenarios/wingrock_lossy.yaml", 120),
    ("cstr", "scenarios/cstr.yaml", 30),
    ("cstr_assumptions", "scenarios/cstr_assumptions.yaml", 30),
]


def produce(scenario: str, steps: int) -> dict[str, np.ndarray]:
    """Both modes' trajectories, keys prefixed ``adaptive/`` and ``baseline/``."""
    from cmda.cli import main

    tmp = Path(tempfile.mkdtemp(prefix="cmda-golden-"))
    try:
        out = tmp / "run"
        rc = main(["run", str(ROOT / scenario), "--compare", "--transport", "inproc", "--viewer", "none",
                   "--quiet", "--steps", str(steps), "--out", str(out), "--allow-degraded"])
        if rc != 0:
            raise RuntimeError(f"cmda run {scenario} exited {rc}")
        arrays: dict[str, np.ndarray] = {}
        for mode in ("adaptive", "baseline"):
            with np.load(out / mode / "trajectories.npz") as z:
                arrays.update({f"{mode}/{k}": z[k] for k in z.files})
        return arrays
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str]) -> int:
    for name, scenario, steps in CASES:
        if argv and not any(name.startswith(a) for a in argv):
            continue
        arrays = produce(scenario, steps)
        np.savez_compressed(HERE / f"{name}.npz", **arrays)
        print(f"{name}: {len(arrays)} arrays from {scenario} ({steps} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
