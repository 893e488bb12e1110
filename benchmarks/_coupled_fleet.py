"""Shared by benchmarks/coupling.py: scenarios/formation.yaml with ``M`` vehicles (seeded) and its couplings."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from cmda.scenario.load import parse_experiment, read_scenario_data

ROOT = Path(__file__).resolve().parents[1]


def fleet(M: int, *, seed: int = 0, separation: bool = True, budget: bool = True, consensus: bool = True,
          steps: int | None = None):
    """``M`` vehicles on a ring of radius 5 flying to the antipodal point (perturbed), W_i drawn around the
    shipped ones; couplings of all of them: the separation of every pair (``d_min`` shrinks with the ring's
    spacing), a budget of 2.5 per agent, a velocity consensus over the ring's neighbours."""
    data, src = read_scenario_data(ROOT / "scenarios" / "formation.yaml")
    data = copy.deepcopy(data)
    rng = np.random.default_rng(seed)
    agents = []
    for i in range(M):
        th = 2 * np.pi * i / M + 0.05 * rng.standard_normal()
        r0, r1 = 5.0 + 0.2 * rng.standard_normal(), 4.5
        x0 = [r0 * np.cos(th), r0 * np.sin(th), 0.0, 0.0]
        xe = [-r1 * np.cos(th + 0.1), -r1 * np.sin(th + 0.1), 0.0, 0.0]
        W = (0.25 * rng.uniform(-1, 1, size=(2, 1))).tolist()
        agents.append({"id": f"v{i + 1}", "x0": x0, "equilibrium": {"x": xe, "u": [0.0, 0.0]}, "W": W,
                       "w_bound": 0.3})
    data["agents"] = agents
    gap = 2 * np.pi * 4.5 / M
    couplings = []
    if separation:
        couplings.append({"name": "apart", "kind": "separation", "output": [[1, 0, 0, 0], [0, 1, 0, 0]],
                          "d_min": float(min(1.0, 0.5 * gap))})
    if budget:
        couplings.append({"name": "budget", "kind": "input_budget", "total": 2.5 * M})
    if consensus:
        ring = [[f"v{i + 1}", f"v{(i + 1) % M + 1}"] for i in range(M)] if M > 2 else [["v1", "v2"]]
        couplings.append({"name": "flock", "kind": "consensus", "output": [[0, 0, 1, 0], [0, 0, 0, 1]],
                          "weight": 0.05, "pairs": ring})
    data["couplings"] = couplings
    if steps is not None:
        data["steps"] = steps
    return parse_experiment(data, src)
