"""The true closed loop of scenarios/formation.yaml (issue #27): four adapting vehicles whose paths cross,
solved as one coupled group. With the couplings tightened by every agent's adaptive bounds, the true
states and applied inputs keep every coupling constraint; without the tightening the separation is
broken (the nominal plan sits on d_min and the residual u^a + W phi pushes the true state across); and
under lost commands the agents on their buffered plans keep it only with the tightening along the
horizon and the hedge (docs/coupling.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmda.harness.coupled_loop import simulate
from cmda.scenario.load import load_experiment
from coordinator.design import design_all

ROOT = Path(__file__).resolve().parents[4]
STEPS = 45  # the paths cross at steps 25-30


@pytest.fixture(scope="module")
def fleet():
    exp = load_experiment(ROOT / "scenarios" / "formation.yaml")
    return exp, design_all(exp)


def lost(aid: str, t: int) -> bool:  # v1 and v3 miss every command while they cross
    return aid in ("v1", "v3") and 18 <= t < 30


def test_tightened_the_true_loop_keeps_every_coupling(fleet):
    exp, ds = fleet
    run = simulate(exp, ds, steps=STEPS)
    assert run.failures == 0
    assert set(run.true) == {"apart", "budget"}
    for name, slack in run.true.items():
        assert slack.min() >= 0.0, name
    assert np.nanmin(run.planned["apart"]) < 1e-4 and np.nanmin(run.planned["budget"]) < 1e-4  # both bind
    assert run.true["apart"].min() < 0.05  # and the true loop comes close: the margin is what keeps it


def test_without_tightening_the_separation_breaks(fleet):
    exp, ds = fleet
    run = simulate(exp, ds, steps=STEPS, tighten=False)
    assert np.nanmin(run.planned["apart"]) >= 0.0  # every plan keeps d_min ...
    assert run.true["apart"].min() < -1e-5        # ... the true states do not


@pytest.mark.slow
def test_under_loss_the_buffered_plans_keep_the_couplings(fleet):
    exp, ds = fleet
    run = simulate(exp, ds, steps=STEPS, lost=lost)
    assert run.lost == 24
    for name, slack in run.true.items():
        assert slack.min() >= 0.0, name


@pytest.mark.slow
def test_under_loss_without_tightening_both_break(fleet):
    exp, ds = fleet
    run = simulate(exp, ds, steps=STEPS, lost=lost, tighten=False, hedge=False)
    assert run.true["apart"].min() < -1e-4 and run.true["budget"].min() < -1e-3
