"""Both paper examples, closed loop with the real solvers (in-process, deterministic).

The claims under test (docs/reproduction.md): adaptation beats the tube MPC without
adaptation on ``tail_rms`` for every agent, the constraints hold at every step, ``V_a`` never
increases. For the CSTR as the paper states it (``W = 2``, which violates Lemma 2) the claim
does not reproduce: that test is a strict xfail, so it fails the day it starts to hold.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cmda.harness import report
from cmda.harness.inproc import run_inproc, save_nodes
from cmda.scenario.load import load_experiment

ROOT = Path(__file__).resolve().parents[2]


def _run(exp, tmp: Path, adapt: bool, steps: int | None = None):
    run = run_inproc(exp, f"t-{int(adapt)}", adapt=adapt, steps=steps)
    nodes = tmp / ("adaptive" if adapt else "baseline")
    save_nodes(run, nodes)
    c_arr, c_meta, agents = report.load_nodes(nodes, exp)
    traj = report.merge(exp, c_arr, agents)
    mode = "adaptive" if adapt else "baseline"
    return traj, report.build_metrics(exp, mode, "inproc", "lockstep", traj, c_meta, agents)


def _check_constraints(exp, traj):
    for a in exp.agents:
        u = traj[f"{a.id}/u"]
        x = traj[f"{a.id}/x"]
        assert np.all(u >= a.U.lo - 1e-9) and np.all(u <= a.U.hi + 1e-9), f"{a.id}: u left U"
        assert np.all(x >= a.X.lo - 1e-9) and np.all(x <= a.X.hi + 1e-9), f"{a.id}: x left X"
        V = traj[f"{a.id}/V_a"]
        assert np.all(np.diff(V) <= 1e-9 * max(1.0, V[0])), f"{a.id}: V_a increased"


@pytest.mark.timeout(300)
def test_wingrock_compare_cli(tmp_path):
    out = tmp_path / "wr"
    r = subprocess.run([sys.executable, "-m", "cmda.cli", "run", str(ROOT / "scenarios/wingrock.yaml"), "--compare",
                        "--transport", "inproc", "--viewer", "none", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr
    ad = json.loads((out / "adaptive/metrics.json").read_text())
    bl = json.loads((out / "baseline/metrics.json").read_text())
    assert ad["mode"] == "adaptive" and bl["mode"] == "baseline"
    for aid in ("a1", "a2"):
        assert ad["agents"][aid]["tail_rms"] < bl["agents"][aid]["tail_rms"], aid
        assert ad["agents"][aid]["cost"] < bl["agents"][aid]["cost"], aid
        for m in (ad, bl):
            assert m["agents"][aid]["max_state_violation"] == 0.0
            assert m["agents"][aid]["max_input_violation"] == 0.0
            assert m["agents"][aid]["lyapunov_monotone"] is True
    # the baseline's oscillation is larger for the agent with the larger weights (paper, Fig. 2)
    assert bl["agents"]["a2"]["tail_rms"] > bl["agents"]["a1"]["tail_rms"]
    for f in ("a1_states.png", "a1_controls.png", "a1_weights.png", "a2_states.png"):
        assert (out / "figures" / f).stat().st_size > 10_000
    z = np.load(out / "adaptive/trajectories.npz")
    for k in ("t", "x", "x_ref", "u_ref", "u_mpc", "u_adapt", "u", "K"):
        assert f"a1/{k}" in z.files
    exp = load_experiment(ROOT / "scenarios/wingrock.yaml")
    _check_constraints(exp, {k: z[k] for k in z.files})


@pytest.mark.timeout(600)
def test_cstr_variant_adaptation_beats_baseline(tmp_path):
    exp = load_experiment(ROOT / "scenarios/cstr_assumptions.yaml")
    ad_traj, ad = _run(exp, tmp_path, True, steps=300)
    bl_traj, bl = _run(exp, tmp_path, False, steps=300)
    a, b = ad["agents"]["reactor"], bl["agents"]["reactor"]
    assert a["tail_rms"] < b["tail_rms"]
    assert a["weight_error"] < 0.1 * b["weight_error"]  # sin t is persistently exciting: K -> -W
    _check_constraints(exp, ad_traj)
    _check_constraints(exp, bl_traj)


@pytest.mark.timeout(600)
@pytest.mark.xfail(strict=True, reason="paper's CSTR (W = 2) violates Lemma 2: with u + u^a in U the adaptive "
                                       "loop cannot cool little enough to ignite (docs/reproduction.md)")
def test_cstr_paper_adaptation_beats_baseline(tmp_path):
    exp = load_experiment(ROOT / "scenarios/cstr.yaml")
    _, ad = _run(exp, tmp_path, True, steps=300)
    _, bl = _run(exp, tmp_path, False, steps=300)
    assert ad["agents"]["reactor"]["tail_rms"] < bl["agents"]["reactor"]["tail_rms"]
