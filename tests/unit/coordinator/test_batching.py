"""Batched serving (coordinator.batching): the agents of one linear design due in a tick solved together
give the per-agent DAQP plans (to rounding, far below the golden tests' 1e-10 of scale) over closed loops
of the shipped wing-rock designs, and a lane whose batched plan is not valid fails exactly as a per-agent
solve does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import coordinator.batching as batching
from cmda.scenario.load import load_experiment
from coordinator.batching import BatchSolver, Job
from coordinator.controller import controllers
from coordinator.design import design_all

ROOT = Path(__file__).resolve().parents[3]
GOLDEN_RTOL = 1e-10


def _scaled(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1.0))


def _fleet(scenario: str, M: int, seed: int = 0):
    exp = load_experiment(str(ROOT / "scenarios" / scenario))
    base = list(design_all(exp).values())
    designs = {f"a{i}": base[i % len(base)] for i in range(M)}
    rng = np.random.default_rng(seed)
    x0 = {a: np.asarray(d.agent.x0, float) * (1 + 0.05 * rng.standard_normal(d.agent.model.d))
          for a, d in designs.items()}
    return designs, x0, rng


@pytest.mark.parametrize("scenario", ["wingrock.yaml", "wingrock_tube.yaml", "wingrock_lossy.yaml"])
def test_batched_plans_equal_the_per_agent_daqp_plans_over_a_closed_loop(scenario):
    M, steps = 12, 60
    designs, x0, rng = _fleet(scenario, M)
    per, bat = controllers(designs), controllers(designs)
    jp = {a: per[a].join(x0[a]) for a in designs}
    jb = {a: bat[a].join(x0[a]) for a in designs}
    solver = BatchSolver(min_batch=2)
    x, prev_p, prev_b = dict(x0), dict.fromkeys(designs), dict.fromkeys(designs)
    worst = 0.0
    for step in range(steps):
        ua = {a: (0.3 * (d.agent.U.hi - d.agent.U.lo) * rng.standard_normal(d.agent.model.m) if step % 3 == 0
                  else np.zeros(d.agent.model.m)) for a, d in designs.items()}
        due = [a for a in designs if (step + int(a[1:])) % 4 != 0]  # not every agent every tick
        plans = solver.solve([Job(a, bat[a], jb[a], step, x[a], ua[a], prev_b[a]) for a in due])
        for a, pb in zip(due, plans):
            pp = per[a].command(jp[a], step, x[a], ua[a], prev_p[a])
            assert pp.result.ok and pb.result.ok
            worst = max(worst, _scaled(pb.result.u_plan, pp.result.u_plan), _scaled(pb.result.x_plan, pp.result.x_plan))
            assert np.array_equal(pb.x_ref, pp.x_ref) and np.array_equal(pb.u_ref, pp.u_ref)
            prev_p[a], prev_b[a] = pp.result, pb.result
            d = designs[a].agent
            x[a] = d.model.step(x[a], d.U.clip(pp.result.u_plan[0] + ua[a]) - 0.9 * ua[a])
    assert solver.batches > 0 and solver.batched == sum(1 for s in range(steps) for a in designs
                                                        if (s + int(a[1:])) % 4 != 0)
    assert worst <= GOLDEN_RTOL * 1e-2, worst  # in fact ~1e-14


class _FailedDaqp:
    """DAQP's answer replaced by a failure flag."""

    def __init__(self, inner):
        self.inner = inner

    def update(self, **k):
        self.inner.update(**k)

    def solve(self):
        u, f, _, info = self.inner.solve()
        return u, f, -3, info


def test_an_invalid_batched_lane_fails_exactly_as_the_per_agent_solve(monkeypatch):
    designs, x0, _ = _fleet("wingrock.yaml", 6)
    per, bat = controllers(designs), controllers(designs)
    jp = {a: per[a].join(x0[a]) for a in designs}
    jb = {a: bat[a].join(x0[a]) for a in designs}
    solver = BatchSolver(min_batch=2)
    ua = np.zeros(1)
    prev_b = {a: p.result for a, p in zip(designs, solver.solve([Job(a, bat[a], jb[a], 0, x0[a], ua, None)
                                                                     for a in designs]))}
    prev_p = {a: per[a].command(jp[a], 0, x0[a], ua, None).result for a in designs}
    real = batching.solve_box_qp_batch

    def lane_a1_nan(*args, **kw):
        sol = real(*args, **kw)
        sol.u[1] = np.nan  # agent a1's lane
        return sol

    monkeypatch.setattr(batching, "solve_box_qp_batch", lane_a1_nan)
    for j in (jb["a1"], jp["a1"]):  # and its own DAQP fails too: the per-agent fallback
        j.mpc._m = _FailedDaqp(j.mpc._m)
    x1 = {a: prev_p[a].x_plan[1] for a in designs}
    plans = solver.solve([Job(a, bat[a], jb[a], 1, x1[a], ua, prev_b[a]) for a in designs])
    assert solver.resolved == 1
    for a, pb in zip(designs, plans):
        pp = per[a].command(jp[a], 1, x1[a], ua, prev_p[a])
        assert pb.result.ok == pp.result.ok == (a != "a1")
        assert _scaled(pb.result.u_plan, pp.result.u_plan) <= 1e-12
        if a == "a1":
            assert pb.result.status == pp.result.status == "daqp -3"
            assert _scaled(pb.result.x_plan, pp.result.x_plan) <= 1e-12  # the shifted previous plan, as per agent


def test_small_groups_and_other_solvers_are_solved_per_agent():
    designs, x0, _ = _fleet("wingrock.yaml", 3)
    ctrl = controllers(designs)
    j = {a: ctrl[a].join(x0[a]) for a in designs}
    solver = BatchSolver(min_batch=4)
    solver.solve([Job(a, ctrl[a], j[a], 0, x0[a], np.zeros(1), None) for a in designs])
    assert solver.batches == 0
