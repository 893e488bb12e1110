"""Closed-loop control over emulated, intermittent links (real solvers, in-process, lockstep).

Every run here is the wing-rock example (``scenarios/wingrock_lossy.yaml``, 300 steps, two
agents) with the channel set by :func:`cmda.harness.sweep.variant_data`, so the loss pattern of a
seed is the same for every policy (loss clock ``step``: paired samples).

Convergence under loss is judged against the same run without links: lossless, the adaptive runs
end at 0.00022 / 0.0068 deg (a1 / a2); at 30 % i.i.d. loss with the buffer applied about its planned
state at 0.00023 / 0.0069, played open loop at 0.0081 / 0.115 (docs/reproduction.md, the study). The
bound, twice the lossless final error, is an order of magnitude below the open-loop value and far
above the 1 % the loss costs, so it tests that the loss does not spoil convergence, not a trajectory.
"""

from __future__ import annotations

from pathlib import Path
from statistics import median

import numpy as np
import pytest
import yaml

from cmda.harness import report, sweep, sweep_run
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import parse_experiment

ROOT = Path(__file__).resolve().parents[2]
LOSSY = ROOT / "scenarios" / "wingrock_lossy.yaml"
CONVERGED = 1e-3  # final_error < CONVERGED * ||x0 - x_e||: converged (the blackout test)
LOSS_FACTOR = 2.0  # under loss: final_error < LOSS_FACTOR * the lossless run's (see the module docstring)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def data() -> dict:
    return yaml.safe_load(LOSSY.read_text())


def _run(d: dict, adapt: bool = True):
    """(scenario, nodes, trajectories, metrics) of one in-process run."""
    exp = parse_experiment(d, "test")
    run = run_inproc(exp, "lossy-test", adapt=adapt)
    agents = {a.sender: (a.arrays(), a.counters()) for a in run.agents}
    c_meta = run.coordinator.counters()
    assert not c_meta["failed"]
    traj = report.merge(exp, run.coordinator.arrays(), agents)
    met = report.build_metrics(exp, "adaptive" if adapt else "baseline", "inproc", "lockstep", traj, c_meta, agents)
    return exp, run, traj, met


def _assert_safe_and_converged(exp, traj, met, converged: bool = True):
    for a in exp.agents:
        x, u = traj[f"{a.id}/x"], traj[f"{a.id}/u"]
        assert x.shape[0] == exp.steps + 1
        # within X and U at every step (u is saturated to U by the agent, x is not: X is the real test)
        assert all(a.X.contains(v) for v in x), f"{a.id} left X"
        assert all(a.U.contains(v) for v in u), f"{a.id} left U"
        m = met["agents"][a.id]
        assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
        scale = float(np.linalg.norm(a.x0 - a.x_e))
        assert not converged or m["final_error"] < CONVERGED * scale, (a.id, m["final_error"], scale)


@pytest.mark.timeout(120)
def test_thirty_percent_bernoulli_loss_on_both_links_is_safe_and_converges(data):
    d = sweep.variant_data(data, loss=0.3, burst=1, policy="buffer")
    assert d["links"]["default"]["up"]["loss"] == {"model": "bernoulli", "p": 0.3}
    exp, run, traj, met = _run(d)
    _, _, _, lossless = _run({k: v for k, v in data.items() if k != "links"})
    _assert_safe_and_converged(exp, traj, met, converged=False)
    for aid, lk in met["links"].items():
        for direction in ("up", "down"):
            assert 0.2 < lk[direction]["realised_loss_rate"] < 0.4, (aid, direction, lk[direction])
        m = met["agents"][aid]
        assert m["final_error"] < LOSS_FACTOR * lossless["agents"][aid]["final_error"], (aid, m["final_error"])
        assert m["commands_missed"] >= 0.25 * exp.steps  # the channel really was lossy
        assert m["observations_missed"] >= 0.2 * exp.steps
        assert m["fallback_steps"] <= 5  # the plan buffer bridged (almost) every gap


@pytest.mark.timeout(120)
def test_the_open_loop_buffer_loses_to_hold_only_through_the_model_mismatch(data):
    """The mechanism of docs/reproduction.md's study at zero loss (only the delay acts), 2 paired seeds: with the
    paper's W the open-loop buffer costs more than hold and than the buffer applied about its planned state;
    with the exact model (W = 0) the median plan error is zero and the correction changes almost nothing."""
    exact = {**data, "agents": [dict(a, W=[[0.0] * 5], w_bound=0.01) for a in data["agents"]]}
    cost = {}
    for name, d0 in (("paper", data), ("exact", exact)):
        for policy in ("buffer", "buffer-open", "hold"):
            cost[name, policy] = [sweep_run.run_metrics(sweep.variant_data(d0, loss=0.0, policy=policy, seed_offset=k))
                                  for k in range(2)]
    for k in range(2):
        paper = {p: cost["paper", p][k]["cost"] for p in ("buffer", "buffer-open", "hold")}
        assert cost["paper", "buffer"][k]["plan_steps"] > 0  # late commands: the plan was played
        assert paper["buffer-open"] > paper["hold"] and paper["buffer-open"] > paper["buffer"], paper
        assert cost["paper", "buffer-open"][k]["plan_error_median"] > 1e-3
        ex = {p: cost["exact", p][k]["cost"] for p in ("buffer", "buffer-open", "hold")}
        # the state is where the plan put it (not everywhere: after two late commands in a row the second plan
        # assumed its first element was applied), so the correction changes almost nothing (measured 0.07 %,
        # against 5 % with the paper's W); against hold the open loop then differs either way, seed by seed
        assert cost["exact", "buffer-open"][k]["plan_error_median"] < 1e-9
        assert ex["buffer"] == pytest.approx(ex["buffer-open"], rel=1e-2), ex


@pytest.mark.timeout(180)
def test_buffered_plan_beats_hold_and_zero_on_cost(data):
    """Loss 0.3 on both links with mean loss bursts of 8 messages (Gilbert), 4 paired seeds.

    The bursts are what tells the policies apart: with i.i.d. loss at 30 % the gaps are 1-2
    steps and ``buffer`` and ``hold`` differ by a few percent; with bursts the held command goes
    stale while the plan, applied about its planned state, keeps tracking (medians of J over these
    seeds 1683 / 7115 / 38737: docs/reproduction.md, the study).
    """
    seeds = range(4)
    cost: dict[str, list[float]] = {}
    state: dict[str, list[float]] = {}
    lost: dict[str, list[tuple[float, float]]] = {}
    for policy in ("buffer", "hold", "zero"):
        rs = [sweep_run.run_metrics(sweep.variant_data(data, loss=0.3, burst=8, policy=policy, seed_offset=k))
              for k in seeds]
        cost[policy] = [r["cost"] for r in rs]
        state[policy] = [r["state_cost"] for r in rs]
        lost[policy] = [(r["loss_up"], r["loss_down"]) for r in rs]
    assert lost["buffer"] == lost["hold"] == lost["zero"]  # paired: the same loss pattern per seed
    assert median(cost["buffer"]) < median(cost["hold"]) < median(cost["zero"]), cost
    assert median(state["buffer"]) < median(state["hold"]) < median(state["zero"]), state


@pytest.mark.timeout(120)
def test_outage_shorter_than_the_plan_horizon_is_survived_with_the_buffer(data):
    L = 15  # steps 20..34 blacked out on both links; the MPC horizon (the plan length) is 20
    assert L < data["mpc"]["horizon"]
    d = sweep.variant_data(data, outage=L, policy="buffer")
    exp, run, traj, met = _run(d)
    _assert_safe_and_converged(exp, traj, met)
    for a in run.agents:
        src = traj[f"{a.sender}/source"]
        assert np.all(src[20:20 + L] == 1), src[18:22 + L]  # PLAN: the buffered plan through the blackout
        assert met["agents"][a.sender]["fallback_steps"] == 0
        up = met["links"][a.sender]["up"]["dropped_by_reason"]
        down = met["links"][a.sender]["down"]["dropped_by_reason"]
        assert up == {"outage": L} and down == {"outage": L}


@pytest.mark.timeout(120)
def test_zero_impairment_links_are_identical_to_no_links(data):
    plain = {k: v for k, v in data.items() if k != "links"}
    off = {"clock": "step", "delay": {"base": 0.0, "jitter": 0.0}, "loss": {"model": "none"}, "duplicate": 0.0,
           "reorder": {"probability": 0.0}, "rate": {"bytes_per_s": None}, "outages": [], "schedule": []}
    impaired = dict(plain, links={"default": {"up": off, "down": off}})
    _, run0, t0, m0 = _run(plain)
    _, run1, t1, m1 = _run(impaired)
    assert "links" not in m0 and "links" in m1  # the emulated path was really taken
    assert set(t0) == set(t1)
    for k in t0:
        if t0[k].dtype.kind == "f":
            diff = np.nanmax(np.abs(t0[k] - t1[k])) if t0[k].size else 0.0
            assert diff == 0.0 and np.array_equal(np.isnan(t0[k]), np.isnan(t1[k])), k
        else:
            assert np.array_equal(t0[k], t1[k]), k
    for aid in m0["agents"]:
        assert m1["agents"][aid]["commands_missed"] == 0 and m1["agents"][aid]["observations_missed"] == 0
        assert m0["agents"][aid]["cost"] == m1["agents"][aid]["cost"]
