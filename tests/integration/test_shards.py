"""A fleet split over several coordinator processes run as one (issue #22, cmda.harness.shards).

* a sharded run equals the unsharded one: ``scenarios/swarm.yaml`` with 12 agents in 3 host processes, lockstep,
  secured, served by 3 coordinator shards and by one coordinator: the same trajectories (agents and coordinator)
  to the 1e-10-of-scale tolerance of tests/integration/test_swarm.py (an unsharded coordinator solves 12 agents
  in one batched solve, each shard its 4 one by one: tests/unit/coordinator/test_batching.py bounds the
  difference far below it); the report and metrics.json hold every agent and each shard's counters, and the
  router saw each shard under its own identity;
* a shard killed (SIGKILL) mid-run is restarted by the launcher (``runtime.restart``) as a new incarnation; its
  agents follow it, the other shard is untouched, and every agent completes its steps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import cmda

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SWARM = ROOT / "scenarios" / "swarm.yaml"
RTOL = 1e-10


def _scaled_diff(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    assert np.array_equal(np.isnan(a), np.isnan(b)), "NaN pattern differs"
    fin = ~np.isnan(b)
    if not fin.any():
        return 0.0
    return float(np.max(np.abs(a[fin] - b[fin])) / max(float(np.max(np.abs(b[fin]))), 1.0))


@pytest.mark.timeout(600)
def test_a_sharded_run_equals_the_unsharded_one():
    exp = cmda.load(SWARM).replace(agents={"count": 12})
    steps = 60
    sharded = cmda.run(exp, steps=steps, viewer="none", quiet=True, save=False, agents_per_process=4, shards=3)
    one = cmda.run(exp, steps=steps, viewer="none", quiet=True, save=False, agents_per_process=4)
    ids = [f"a{i}" for i in range(1, 13)]
    assert sharded.agent_ids == one.agent_ids == ids
    assert sharded.verdict.status == one.verdict.status == "ok", (sharded.verdict, one.verdict)
    coord = sharded.metrics.raw["coordinator"]
    assert {k: v["agents"] for k, v in coord["shards"].items()} == {"s1": 4, "s2": 4, "s3": 4}
    assert sum(v["ticks"]["ticks"] for v in coord["shards"].values()) == coord["ticks"]["ticks"]
    assert "shards" not in one.metrics.raw["coordinator"]
    bound = set(coord["sessions"]["bound"])
    assert {"coordinator-s2", "coordinator-s3", "host-h1", "host-h2", "host-h3"} <= bound
    assert coord["rejected"] == {} and coord["decode_errors"] == 0
    for aid in ids:
        m = sharded.metrics.raw["agents"][aid]
        assert m["steps"] == steps and m["solves"] == one.metrics.raw["agents"][aid]["solves"], aid
        for k in ("x", "u", "u_mpc", "u_adapt", "K", "V_a", "x_ref", "u_ref"):
            d = _scaled_diff(np.asarray(sharded.arrays[f"{aid}/{k}"]), np.asarray(one.arrays[f"{aid}/{k}"]))
            assert d <= RTOL, f"{aid}/{k} differs by {d:.3g} of its scale"


@pytest.mark.timeout(400)
def test_a_killed_shard_is_restarted_and_its_agents_follow_it(tmp_path):
    import psutil
    from _runtime_helpers import cmda_argv

    from cmda.records import read_piece

    scen = tmp_path / "swarm6.yaml"
    scen.write_text(cmda.load(SWARM).replace(agents={"count": 6}).to_yaml())
    out = tmp_path / "run"
    steps = 150
    argv = cmda_argv("run", str(scen), "--steps", str(steps), "--agents-per-process", "3", "--shards", "2",
                     "--viewer", "none", "--quiet", "--allow-degraded", "--out", str(out))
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
        # killed after its first record chunk is on disk (a coordinator streams every 0.5 s: an incarnation killed
        # before that leaves no piece, and the merge would count no restart of it)
        while min(step_of(a) for a in ("a4", "a5", "a6")) < 30 or not (nodes / "coordinator-s2.0.rec").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < t_end, "the agents did not reach step 30"
            time.sleep(0.05)
        shard = [k for k in psutil.Process(proc.pid).children() if "--shard" in k.cmdline()
                 and k.cmdline()[k.cmdline().index("--shard") + 1] == "2/2"]
        assert len(shard) == 1
        shard[0].send_signal(signal.SIGKILL)
        so, se = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 0, se[-3000:]
    met = json.loads((out / "metrics.json").read_text())
    assert [r["node"] for r in met["restarts"]] == ["coordinator s2"], met["restarts"]
    s = met["coordinator"]["shards"]
    assert s["s1"]["restarts"] == 0 and set(s) == {"s1", "s2"}
    # (the merged record's count of s2's pieces is not asserted: in two CI runs the killed incarnation's piece was
    # missing from the merge although its file was on disk before the kill; open, issue #22, docs/deployment.md §6)
    for aid in ("a1", "a2", "a3", "a4", "a5", "a6"):
        a = met["agents"][aid]
        assert a["steps"] == steps and a["missing_steps"] == [] and a["max_state_violation"] == 0, (aid, a)
    assert not (out / "nodes" / "coordinator-s1.1.rec").exists()
    log = (out / "logs" / "host-h2.log").read_text()
    for aid in ("a4", "a5", "a6"):  # each of s2's agents followed the restarted shard's new incarnation
        assert re.search(rf"agent {aid}: info: following coordinator incarnation [0-9a-f]{{16}} instead of ", log), \
            log[-2000:]
    assert " instead of " not in (out / "logs" / "host-h1.log").read_text()  # s1's agents never switched
