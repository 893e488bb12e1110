"""Shared by the scale benchmarks (issue #22): ``M`` wing-rock agents of the paper's Example 2 in one
scenario (``scenarios/wingrock.yaml`` with its agents replaced), seeded: weights ``W = c * Wbar`` with
``c`` uniform in [4, 6] and initial states uniform in [-10, 10] x [-10, 6] (inside X, governor feasible)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
WBAR = np.array([0.1414, 0.5504, -0.0624, 0.0095, 0.0215])


def fleet_yaml(M: int, seed: int = 0, *, steps: int | None = None) -> dict:
    src = yaml.safe_load((ROOT / "scenarios" / "wingrock.yaml").read_text())
    rng = np.random.default_rng(seed)
    agents = []
    for i in range(M):
        c = float(rng.uniform(4.0, 6.0))
        W = (c * WBAR).round(6)
        x0 = [float(rng.uniform(-10.0, 10.0)), float(rng.uniform(-10.0, 6.0))]
        agents.append({"id": f"a{i + 1}", "x0": [round(v, 4) for v in x0], "W": [W.tolist()],
                       "w_bound": round(float(np.linalg.norm(W)) * 1.005, 4)})
    src.update(name=f"fleet{M}", description=f"{M} wing-rock agents (benchmarks/_fleet.py)", agents=agents)
    if steps is not None:
        src["steps"] = steps
    return src


def fleet_scenario(M: int, seed: int = 0, *, steps: int | None = None, directory: Path | None = None) -> Path:
    """A scenario file with ``M`` agents (in ``directory``, else a fresh temporary folder)."""
    d = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="cmda-fleet-"))
    path = d / f"fleet{M}.yaml"
    path.write_text(yaml.safe_dump(fleet_yaml(M, seed, steps=steps), sort_keys=False))
    return path
