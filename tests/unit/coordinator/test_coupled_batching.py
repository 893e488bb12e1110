"""The serving path with couplings (coordinator/coupled_batching.py, issue #27): the coordinator node solves a
coupled group in one QP per tick; the in-process lockstep delivers one observation per tick, so each
member replans against the plans the others were given (fixed) or proposed (free). The true closed loop
of the node path keeps every coupling of scenarios/formation.yaml."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmda.harness.coupled_loop import true_slack
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import load_experiment
from coordinator.batching import BatchSolver
from coordinator.coupled_batching import CoupledBatches, batcher
from coordinator.design import design_all

ROOT = Path(__file__).resolve().parents[3]


def test_without_couplings_the_tick_solver_is_the_batch_solver():
    exp = load_experiment(ROOT / "scenarios" / "wingrock.yaml")
    base = BatchSolver()
    assert batcher(exp, design_all(exp), base) is base


@pytest.mark.timeout(300)
def test_the_node_path_keeps_every_coupling_in_the_true_loop():
    exp = load_experiment(ROOT / "scenarios" / "formation.yaml")
    run = run_inproc(exp, "formation-node", steps=40)
    b = run.coordinator.batcher
    assert isinstance(b, CoupledBatches) and b.coupled >= 4 * 40 and b.uncoupled == 0
    ids = tuple(a.id for a in exp.agents)
    arrs = {n.sender: n.arrays() for n in run.agents}
    X = np.stack([arrs[a]["x"] for a in ids], axis=1)
    U = np.stack([arrs[a]["u"] for a in ids], axis=1)
    slack = true_slack(exp.couplings, ids, X, U)
    for name, s in slack.items():
        assert s.min() >= 0.0, name
    assert slack["apart"].min() < 0.05  # the separation was active: the test says something
