"""A swarm over real Zenoh (issue #22): many agents per process, packed by ``cmda run``.

* ``scenarios/swarm.yaml`` with ``M = 100`` in 4 host processes (25 agents each, one Zenoh session
  each, secured: one ``host-<name>`` identity per process), lockstep: every agent converges, and the
  trajectories equal the in-process run's (which is what one process per agent gives: the lockstep
  Zenoh run reproduces it exactly, tests/integration/test_runtime_processes.py) to the 1e-10-of-scale
  tolerance of tests/integration/test_golden.py (hosts apply the steps in one vectorized call, whose
  sums run in another order);
* a small swarm hosted 3 agents per process against the same swarm one process per agent, both over
  Zenoh: the same trajectories;
* ``cmda run`` refuses ``--agents`` for a scenario with a list of agents, in one line.

Every run is bounded (``cmda.run`` supervises and reaps its children; the CLI runs in its own process
group, killed at teardown).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _runtime_helpers import run_cli

import cmda

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SWARM = ROOT / "scenarios" / "swarm.yaml"
RTOL = 1e-10  # of each array's scale, as tests/integration/test_golden.py


def _scaled_diff(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b)), "NaN pattern differs"
    fin = ~np.isnan(b)
    if not fin.any():
        return 0.0
    return float(np.max(np.abs(a[fin] - b[fin])) / max(float(np.max(np.abs(b[fin]))), 1.0))


def _same(hosted, alone, ids, keys=("x", "u", "u_mpc", "u_adapt", "K", "V_a")) -> None:
    for aid in ids:
        for k in keys:
            d = _scaled_diff(np.asarray(hosted.arrays[f"{aid}/{k}"]), np.asarray(alone.arrays[f"{aid}/{k}"]))
            assert d <= RTOL, f"{aid}/{k} differs by {d:.3g} of its scale"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_hundred_agents_in_four_processes_converge_and_equal_the_in_process_run(tmp_path):
    exp = cmda.load(SWARM).replace(agents={"count": 100})
    steps = 200
    hosted = cmda.run(exp, steps=steps, viewer="none", quiet=True, save=False, agents_per_process=25)
    assert hosted.metrics.raw["transport"] == "zenoh" and hosted.metrics.raw["security"] == "mtls+acl"
    ids = hosted.agent_ids
    assert len(ids) == 100
    worst = 0.0
    bound = hosted.metrics.raw["coordinator"]["sessions"]["bound"]
    assert sorted(b for b in bound if b.startswith("host-")) == ["host-h1", "host-h2", "host-h3", "host-h4"]
    assert not any(b.startswith("agent-") for b in bound)  # no agent has a session (or an identity) of its own
    for aid in ids:
        m = hosted.metrics.raw["agents"][aid]
        x = np.asarray(hosted.arrays[f"{aid}/x"])
        assert m["steps"] == steps and m["finite"], aid
        # converged: the last state within 5 % of the distance it started at from the equilibrium (0), the
        # slowest of them still closing in (the error halves over the last 50 steps)
        ratio = float(np.linalg.norm(x[-1]) / np.linalg.norm(x[0]))
        worst = max(worst, ratio)
        assert ratio <= 0.05, (aid, x[0], x[-1])
        assert np.linalg.norm(x[-1]) <= 0.5 * np.linalg.norm(x[-51]), (aid, x[-51], x[-1])
        assert m["max_state_violation"] == 0 and m["max_input_violation"] == 0, aid
    assert hosted.verdict.status == "ok", hosted.verdict
    print(f"\n100 agents in 4 hosts: the slowest at {worst:.3g} of its initial distance after {steps} steps")
    # the in-process reference for every fifth agent (an agent's trajectory depends on no other's; the
    # process resolves only those: cmda.scenario.load with agents=)
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment

    scen = tmp_path / "swarm100.yaml"
    scen.write_text(exp.to_yaml())
    some = ids[::5]
    run = run_inproc(load_experiment(scen, some), "swarm-ref", steps=steps)
    for node in run.agents:
        ref = node.arrays()
        for k in ("x", "u", "u_mpc", "u_adapt", "K", "V_a"):
            d = _scaled_diff(np.asarray(hosted.arrays[f"{node.sender}/{k}"]), ref[k])
            assert d <= RTOL, f"{node.sender}/{k} differs by {d:.3g} of its scale"


@pytest.mark.timeout(600)
def test_hosted_agents_have_the_trajectories_of_one_process_per_agent():
    exp = cmda.load(SWARM).replace(agents={"count": 6})
    steps = 60
    hosted = cmda.run(exp, steps=steps, viewer="none", quiet=True, save=False, agents_per_process=3)
    alone = cmda.run(exp, steps=steps, viewer="none", quiet=True, save=False, agents_per_process=1)
    assert hosted.agent_ids == alone.agent_ids == [f"a{i}" for i in range(1, 7)]
    assert sorted(b for b in hosted.metrics.raw["coordinator"]["sessions"]["bound"] if b != "observer-launcher") == \
        ["host-h1", "host-h2"]
    assert sorted(b for b in alone.metrics.raw["coordinator"]["sessions"]["bound"] if b != "observer-launcher") == \
        [f"agent-a{i}" for i in range(1, 7)]
    _same(hosted, alone, hosted.agent_ids)


@pytest.mark.timeout(120)
def test_agents_is_refused_for_a_list_of_agents(tmp_path):
    code, out, err = run_cli(["run", str(ROOT / "scenarios" / "wingrock.yaml"), "--agents", "5", "--transport",
                              "inproc", "--viewer", "none", "--out", str(tmp_path / "o")], 60, tmp_path)
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--agents" in lines[0] and "generated" in lines[0], err
