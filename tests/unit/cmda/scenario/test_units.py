"""Units (issue #9): where the degree/radian conversion of wing rock sits, and what it changes.

The paper states ``W`` and ``epsilon`` for radian features ``phi = sat(beta(x_rad))``; the states
and the input are in degrees. ``features.disturbance_scale = 180/pi`` converts the disturbance
(the plant sees ``(180/pi) W phi``) and leaves ``phi`` and ``epsilon`` alone: the law is the
paper's. The previous reading, ``output_scale = 180/pi``, multiplies ``phi``: the same closed
loop as ``disturbance_scale`` with ``epsilon / (180/pi)^2``, i.e. ``eps = 1`` there means
``eps = 3.05e-4`` in the paper's units. Checked on the agent's own step (``agent.core``) driven
by a fixed saturated state feedback, so that only the adaptive law and the plant matter.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from agent.core import AgentParams, AgentState, step
from cmda.scenario.load import parse_experiment, read_scenario_data
from coordinator.design import design_agent, nominal

ROOT = Path(__file__).resolve().parents[4]
S = 180.0 / np.pi


def _wingrock(reading: str, eps: float = 1.0):
    data, src = read_scenario_data(ROOT / "scenarios" / "wingrock.yaml")
    data = copy.deepcopy(data)
    f = data["features"]
    f.pop("output_scale", None)
    f.pop("disturbance_scale", None)
    if reading == "output_scale":  # the previous reading: phi in deg/s^2
        f["output_scale"] = S
    else:                          # the paper's phi, conversion on the disturbance
        f["disturbance_scale"] = S
    data["adaptation"]["epsilon"] = eps
    return parse_experiment(data, src)


def _agent_loop(exp, adapt: bool, steps: int = 300):
    """The agent's step under ``u^m = -k x`` (saturated by the agent): states, inputs, K, V_a."""
    spec = exp.agents[1]
    p = AgentParams(spec.model, spec.features, spec.W, spec.U, exp.Gamma, exp.epsilon, exp.dt, adapt)
    s = AgentState(0, spec.x0.copy(), np.zeros(spec.W.shape))
    k = np.array([[4.0, 3.0]])
    xs, us, Ks = [s.x], [], [s.K]
    for _ in range(steps):
        s, out = step(p, s, -(k @ s.x))
        xs.append(s.x)
        us.append(out.u)
        Ks.append(s.K)
    Gi = np.linalg.inv(exp.Gamma)
    V = np.array([float(np.trace((K + spec.W).T @ Gi @ (K + spec.W))) for K in Ks])
    return np.array(xs), np.array(us), np.array(Ks), V


def test_wingrock_scenario_states_the_papers_W_and_converts_the_disturbance():
    exp = parse_experiment(*read_scenario_data(ROOT / "scenarios" / "wingrock.yaml"))
    raw, _ = read_scenario_data(ROOT / "scenarios" / "wingrock.yaml")
    assert raw["features"]["disturbance_scale"] == pytest.approx(S, rel=1e-15)
    assert "output_scale" not in raw["features"]
    assert raw["adaptation"]["epsilon"] == 1.0  # the paper's
    old = _wingrock("output_scale")
    for a, b, ya in zip(exp.agents, old.agents, raw["agents"]):
        np.testing.assert_array_equal(a.W, S * np.asarray(ya["W"], float))
        assert a.w_bound == pytest.approx(S * ya["w_bound"], rel=1e-15)
        np.testing.assert_array_equal(b.W, np.asarray(ya["W"], float))
        x = np.array([12.0, -7.0])
        np.testing.assert_allclose(b.features(x, 0.0), S * a.features(x, 0.0), rtol=1e-14)
        # Lemma 2's u^a_max and the tube radius depend on ||W|| delta_phi only: the reading does not move them
        da, db = design_agent(exp, nominal(a)), design_agent(old, nominal(b))
        assert da.delta_phi == pytest.approx(db.delta_phi / S, rel=1e-12)
        assert da.ua_max == pytest.approx(db.ua_max, rel=1e-12)
        assert da.w_prime == pytest.approx(db.w_prime, rel=1e-12)


def test_output_scale_is_disturbance_scale_with_epsilon_divided_by_s_squared():
    """Same closed loop (to rounding); K in the paper's units is S times K in the old ones, V_a S^2 times."""
    xa, ua, Ka, Va = _agent_loop(_wingrock("output_scale", eps=1.0), True)
    xb, ub, Kb, Vb = _agent_loop(_wingrock("disturbance_scale", eps=1.0 / S ** 2), True)
    np.testing.assert_allclose(xb, xa, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ub, ua, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Kb, S * Ka, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Vb, S ** 2 * Va, rtol=1e-9, atol=1e-9)


def test_the_papers_epsilon_changes_only_the_adaptive_loop():
    """Baseline: the reading changes nothing (to rounding). Adaptive: eps = 1 on radian phi adapts
    far less per step than eps = 1 on phi in degrees (the previous, ~3e-4 in the paper's units)."""
    xa, ua, _, _ = _agent_loop(_wingrock("output_scale"), False)
    xb, ub, _, _ = _agent_loop(_wingrock("disturbance_scale"), False)
    np.testing.assert_allclose(xb, xa, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ub, ua, rtol=1e-12, atol=1e-12)
    _, _, _, Vo = _agent_loop(_wingrock("output_scale"), True, steps=40)
    _, _, _, Vn = _agent_loop(_wingrock("disturbance_scale"), True, steps=40)
    # one update moves V_a by a fraction ~ ||phi||^2 / (eps + ||phi||^2): ~0.98 with phi in degrees (||phi||^2 ~ 45
    # at x0), ~0.014 with radian phi. Measured first-step decrease: 12 % against 0.33 % (ratio 37)
    assert (1 - Vo[1] / Vo[0]) > 20 * (1 - Vn[1] / Vn[0]) > 0
    for V in (Vo, Vn):
        assert np.all(np.diff(V) <= 1e-9 * V[0])
