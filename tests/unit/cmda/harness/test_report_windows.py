"""Tail window and settling step of the metrics (cmda/harness/report.py, issue #9 item 6)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cmda.harness import report
from cmda.scenario.load import load_experiment

ROOT = Path(__file__).resolve().parents[4]


def test_tail_window_starts_after_the_reference_and_two_mpc_horizons():
    exp = load_experiment(ROOT / "scenarios/cstr.yaml")  # N_gov = 240, N_mpc = 40
    a = exp.agents[0]
    w = report.tail_window(a.governor.horizon, a.mpc.horizon, 400)
    assert (w["start_step"], w["end_step"], w["steps"], w["valid"]) == (320, 400, 81, True)
    assert not report.tail_window(240, 40, 330)["valid"]  # 11 states left: no tail metric rather than a wrong one
    assert not report.tail_window(240, 40, 300)["valid"]  # the old test's 300 steps: the window has not begun
    wr = load_experiment(ROOT / "scenarios/wingrock.yaml")  # 100 + 2 * 20
    b = wr.agents[0]
    assert report.tail_window(b.governor.horizon, b.mpc.horizon, 300)["start_step"] == 140


def test_settling_step():
    err = np.array([1.0, 0.5, 0.03, 0.01, 0.019, 0.001, 0.0])
    assert report.settling_step(err, 0.02) == 3
    assert report.settling_step(np.array([1.0, 0.5, 0.3]), 0.02) is None
    assert report.settling_step(np.array([0.0, 0.0]), 0.02) == 0
