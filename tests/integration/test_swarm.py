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

import os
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
        # converged: the last state within 5 % of the distance it started at from the equilibrium (0; at least
        # 5 degrees: some start next to it), the slowest still closing in (the error halves over 50 steps)
        ratio = float(np.linalg.norm(x[-1]) / max(np.linalg.norm(x[0]), 5.0))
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
@pytest.mark.parametrize("spec,says", [("a1-a1001", "'a1001', which is not an agent of the scenario (a1-a1000)"),
                                       ("a2-a1", "n <= k"), ("b7", "got 'b7'"), ("a1,a1", "'a1' twice")])
def test_a_bad_agent_selection_is_one_line(tmp_path, spec, says):
    code, out, err = run_cli(["agent", str(SWARM), "--id", spec, "--insecure", "--wait", "1"], 60, tmp_path)
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("cmda: --id: ") and says in lines[0], err


@pytest.mark.timeout(120)
def test_agents_is_refused_for_a_list_of_agents(tmp_path):
    code, out, err = run_cli(["run", str(ROOT / "scenarios" / "wingrock.yaml"), "--agents", "5", "--transport",
                              "inproc", "--viewer", "none", "--out", str(tmp_path / "o")], 60, tmp_path)
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--agents" in lines[0] and "generated" in lines[0], err


@pytest.mark.timeout(400)
def test_a_host_killed_is_restarted_and_each_of_its_agents_resumes_from_its_state_file(tmp_path):
    """SIGKILL of a host process: the launcher restarts it as one node (runtime.restart) and every one of its
    agents resumes from the host's state file (agent/hoststate.py: its step, state and learned K exactly, at
    the step of the last write); the others go on."""
    import json
    import signal
    import subprocess
    import time

    import psutil
    from _runtime_helpers import cmda_argv

    from cmda.records import read_piece

    scen = tmp_path / "swarm6.yaml"
    scen.write_text(cmda.load(SWARM).replace(agents={"count": 6}).to_yaml())
    out = tmp_path / "run"
    steps = 150
    argv = cmda_argv("run", str(scen), "--steps", str(steps), "--agents-per-process", "3", "--viewer", "none",
                     "--quiet", "--allow-degraded", "--out", str(out))
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        nodes = out.with_name(out.name + ".partial") / "nodes"

        def step_of(aid: str) -> int:
            try:
                rows = read_piece(nodes / f"agent-{aid}.0.rec")[0]
            except (OSError, ValueError):
                return -1
            return int(rows["step"][-1]) if rows.get("step") is not None and len(rows["step"]) else -1

        t_end = time.monotonic() + 240
        while min(step_of(a) for a in ("a1", "a2", "a3")) < 30:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < t_end, "the agents did not reach step 30"
            time.sleep(0.05)
        host = [k for k in psutil.Process(proc.pid).children() if "--host" in k.cmdline()
                and k.cmdline()[k.cmdline().index("--host") + 1] == "h1"]
        assert len(host) == 1
        host[0].send_signal(signal.SIGKILL)
        so, se = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 0, se[-3000:]
    met = json.loads((out / "metrics.json").read_text())
    assert [r["node"] for r in met["restarts"]] == ["host h1"], met["restarts"]
    for aid in ("a1", "a2", "a3", "a4", "a5", "a6"):
        a = met["agents"][aid]
        assert a["steps"] == steps and a["missing_steps"] == [] and a["max_state_violation"] == 0, (aid, a)
    for aid in ("a1", "a2", "a3"):  # two incarnations each: the second starts where the first left off
        first, second = read_piece(out / "nodes" / f"agent-{aid}.0.rec")[0], read_piece(
            out / "nodes" / f"agent-{aid}.1.rec")[0]
        s = int(second["step"][0])
        at = int(np.nonzero(first["step"] == s - 1)[0][0])
        np.testing.assert_array_equal(second["K"][0], first["K_next"][at])
        np.testing.assert_array_equal(second["x"][0], first["x_next"][at])
    assert not list((out / "nodes").glob("agent-a4.1.*"))  # the other host's agents were not restarted
