"""Tests for coordinator.bounds and the honest ``cmda check`` rows (issue #9).

A bound is exact, an estimate that converged under grid refinement, or unknown with a reason;
``cmda check`` never says ``holds`` for a row that rests on an unknown bound.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from cmda import models as M
from cmda.harness import assumptions
from cmda.models import Box
from cmda.scenario.load import parse_experiment
from coordinator import bounds as BD

BLOWUP = {
    "dt": 0.1, "steps": 10,
    "model": {"kind": "plugin", "function": "plugin_blowup:overflow_map", "state_dim": 2, "input_dim": 1},
    "features": {"kind": "sin_t"},
    "constraints": {"x": {"lo": [-30.0, -1.0], "hi": [30.0, 1.0]}, "u": {"lo": [-1.0], "hi": [1.0]}},
    "equilibrium": {"x": [0.0, 0.0], "u": [0.0]},
    "governor": {"horizon": 5, "Q": 1.0, "R": 1.0},
    "tightening": {"mode": "none"},
    "mpc": {"horizon": 5, "Q": 1.0, "R": 1.0, "Qf": 1.0},
    "adaptation": {"Gamma": 1.0, "epsilon": 1.0},
    "agents": [{"id": "p", "x0": [0.0, 0.0], "W": [[0.1]], "w_bound": 0.1}],
}


def test_reference_model_converges_where_the_4_substep_cstr_map_does_not():
    """The CSTR's RK4 with 4 substeps blows up near z = 2 (h = 0.125 > 2.785 / |lambda| ~ 0.07); it is accurate
    in the cold part of X, where the closed loop runs."""
    m = M.cstr_model(0.5, 4)
    X, U = Box(np.zeros(2), 2 * np.ones(2)), Box(np.zeros(1), 2 * np.ones(1))
    ref, info = BD.reference_model(m, X, U, per_axis=11)
    assert ref is not None and ref.substeps >= 64, info
    assert info["max|F_n - F_2n|"][4] > 1e-2  # 4 -> 8 substeps: not converged (inf on this grid)
    pts = BD._grid(BD._inside(X), 11)
    F4 = BD._evaluate(m.F, pts, np.array([[0.0]]))[0]
    Fr = BD._evaluate(ref.F, pts, np.array([[0.0]]))[0]
    with np.errstate(invalid="ignore"):
        err = np.max(np.abs(np.nan_to_num(F4, nan=np.inf) - Fr), axis=(1, 2))
    assert np.max(err) > 1e-3
    assert np.all(err[pts[:, 1] <= 0.5] < 1e-6)


def test_model_bounds_non_finite_is_unknown_never_skipped():
    m = M.plugin_model("plugin_blowup:overflow_map", 2, 1, 0.1, {})
    X, U = Box(np.array([-30.0, -1.0]), np.array([30.0, 1.0])), Box(np.array([-1.0]), np.array([1.0]))
    b = BD.model_bounds(m, X, U, 0.5, per_axis=7)
    for k in ("delta_g", "L_f", "L_g", "w_max"):
        assert b[k].status == "unknown" and not b[k].known, (k, b[k])
        assert "non-finite" in b[k].detail or "implausible" in b[k].detail, b[k].detail
    assert b["model_error"].status == "exact"  # a discrete map has no integration error


def test_model_bounds_on_a_smooth_discrete_map_are_estimates_close_to_the_truth():
    """``F(x, u) = x + 0.1 [x1, sin(x0) + u + u^3/3]``: ``||dF/du|| = 0.1 (1 + u^2)`` max 0.2 at ``|u| = 1``."""
    import plugin_nonaffine  # noqa: F401  (tests/_fixtures)

    coef = {"dt": 0.1, "M": [[0.0, 0.0], [0.0, 0.0]], "b": [1.0, 0.0, 0.0], "c": 0.0, "e": 0.0}
    m = M.plugin_model("plugin_nonaffine:smooth_map", 2, 1, 0.1, coef)  # x + dt * [0, u]
    X, U = Box(-np.ones(2), np.ones(2)), Box(-np.ones(1), np.ones(1))
    b = BD.model_bounds(m, X, U, 0.5, per_axis=7)
    assert b["delta_g"].status == "estimate" and b["delta_g"].value == pytest.approx(0.1, rel=1e-9)
    assert b["L_g"].value == pytest.approx(0.0, abs=1e-12)
    assert b["w_max"].value == pytest.approx(0.05, rel=1e-9)


def test_model_bounds_linear_exact():
    m = M.linear_model(np.array([[1.0, 0.05], [0.0, 1.0]]), np.array([[0.0], [0.05]]), 0.05)
    b = BD.model_bounds(m, Box(-np.ones(2), np.ones(2)), Box(-np.ones(1), np.ones(1)), 2.0)
    assert all(v.status == "exact" for v in b.values())
    assert b["delta_g"].value == pytest.approx(0.05) and b["w_max"].value == pytest.approx(0.1)


def _rows(data, **kw):
    exp = parse_experiment(copy.deepcopy(data), "bounds.yaml")
    return {r.name: r for r in assumptions.agent_rows(exp, exp.agents[0], governor=False, **kw)}


def test_check_never_says_holds_on_a_non_finite_bound():
    rows = _rows(BLOWUP)
    for name in ("(b) f, g Lipschitz on X", "(c) g h bounded (w_max)", "(d) delta_g, delta_phi"):
        assert rows[name].holds is None, rows[name]
        assert "non-finite" in rows[name].detail or "implausible" in rows[name].detail
    text = assumptions.format_rows(list(rows.values()))
    assert "unknown (b)" in text and "holds   (b)" not in text and "holds   (c)" not in text


def test_rows_that_were_not_computed_are_unknown():
    """``cmda run`` skips the model bounds: the rows say so instead of holding."""
    rows = _rows(BLOWUP, bounds=False)
    for name in ("(b) f, g Lipschitz on X", "(c) g h bounded (w_max)", "(d) delta_g, delta_phi"):
        assert rows[name].holds is None and "not computed" in rows[name].detail


def test_check_rows_hold_when_every_bound_is_known():
    data = copy.deepcopy(BLOWUP)
    data["model"] = {"kind": "linear", "A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [0.1]]}
    rows = _rows(data)
    for name in ("(a) x0 in X, x_e in X, u_e in U", "(b) f, g Lipschitz on X", "(c) g h bounded (w_max)",
                 "(d) delta_g, delta_phi", "(e) u_max > 2 w_bound delta_phi"):
        assert rows[name].holds is True, rows[name]


def test_e_row_compares_and_prints_the_coordinators_bound_not_the_truth():
    """(e) is evaluated on what the coordinator knows, ``w_bound`` (here 3x ||W||_F): it prints that."""
    data = copy.deepcopy(BLOWUP)
    data["model"] = {"kind": "linear", "A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [0.1]]}
    data["agents"][0]["w_bound"] = 0.3  # ||W||_F = 0.1; sin t: delta_phi = 1
    row = _rows(data)["(e) u_max > 2 w_bound delta_phi"]
    assert row.holds is True and row.detail == "u_max = 1, 2 w_bound delta_phi = 0.6 (w_bound = 0.3)"
    data["agents"][0]["w_bound"] = 0.6  # 2 w_bound delta_phi = 1.2 > u_max = 1, while 2 ||W||_F = 0.2 would pass
    assert _rows(data)["(e) u_max > 2 w_bound delta_phi"].holds is False



def test_folded_reference_is_the_unrolled_integration():
    """The reference integration folds one RK4 substep (small derivatives and C); it is the same map."""
    m = M.cstr_model(0.5, 4)
    pts = BD._grid(BD._inside(Box(np.zeros(2), 2 * np.ones(2))), 5)
    us = np.array([[0.0], [1.0], [2.0]])
    for n in (4, 64):
        unrolled = BD._evaluate(M.refined(m, n).F, pts, us)
        assert np.allclose(BD._evaluate(BD.folded(m, n).F, pts, us), unrolled, rtol=1e-12, atol=1e-12, equal_nan=True)
        assert np.allclose(BD._Substeps(m).evaluate(n, pts, us), unrolled, rtol=1e-12, atol=1e-12, equal_nan=True)


def test_compiled_bounds_equal_those_on_casadis_vm(tmp_path):
    """``cmda check`` computes the bounds on generated C (issue #21: seconds, not a minute): the same numbers."""
    from coordinator.mpc.codegen import compile_externals

    m = M.cstr_model(0.5, 4)
    X, U = Box(np.zeros(2), np.array([1.0, 1.2])), Box(np.zeros(1), 2 * np.ones(1))  # cooler than X: fewer substeps
    vm = BD.model_bounds(m, X, U, 0.25, per_axis=5)
    c = BD.model_bounds(m, X, U, 0.25, per_axis=5,
                        compile=lambda name, fns: compile_externals(name, fns, cache=tmp_path))
    assert 4 < vm["reference"]["n_ref"] <= 128, vm["reference"]
    assert any(tmp_path.glob("cmda_bounds*.so"))  # the compiled path ran
    assert vm["reference"] == c["reference"]
    for k in ("delta_g", "L_f", "L_g", "w_max", "model_error"):
        assert c[k].status == vm[k].status, (k, c[k], vm[k])
        assert c[k].value == pytest.approx(vm[k].value, rel=1e-9) or (np.isinf(c[k].value) and np.isinf(vm[k].value))
