"""Every example's trajectories are bit-identical to the saved ones (tests/data/golden/).

The saved files are regenerated with ``python tests/data/golden/make_golden.py`` only in a
commit that changes behaviour on purpose; a refactoring must leave this test green.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"
_spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)


@pytest.mark.parametrize("name,scenario,steps", make_golden.CASES, ids=[c[0] for c in make_golden.CASES])
def test_trajectories_bit_identical(name, scenario, steps):
    with np.load(GOLDEN / f"{name}.npz") as z:
        saved = {k: z[k] for k in z.files}
    now = make_golden.produce(scenario, steps)
    assert sorted(now) == sorted(saved)
    for k in saved:
        a, b = now[k], saved[k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f"{name}: {k} differs (max |d| = "\
            f"{np.nanmax(np.abs(a.astype(float) - b.astype(float))) if a.size else 0:g})"
