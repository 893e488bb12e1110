"""Hot-standby coordinators (issue #26): real processes, real signals, secured (mutual TLS and the run's ACL).

* SIGKILL of the active coordinator mid-run (``cmda run --clock realtime --standby 1``): the standby takes
  over (a new term the agents follow), no agent runs a fallback step or leaves ``X``, and the run ends with
  its trajectories; the max difference from the unfaulted run is printed (it is timing: the realtime run's
  deadline misses under load, so it is reported, not asserted; benchmarks/failover.py measures the time).
* SIGSTOP of the active one for 2 s: the standby takes over when the lease runs out; the stopped one comes
  back, hears the higher term and stands down; the agents refuse what it sent before it heard.
* A partition by hand-started nodes (``cmda coordinator --router-only / --leased / --standby``), user-space
  outages on chosen links: the active one cut from a2, the standby from a1, both from each other's lease
  beats. Each coordinator commands the one agent it sees; every agent follows one term at a time (its
  ``served_by`` is strictly increasing in term) and, once the partition heals, the lower term stands down
  and both agents follow the higher.

Fault times are the agents' steps (read from their streamed records), never wall-clock assertions.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from _runtime_helpers import ROOT, cmda_argv, wait_for

from cmda.records import read_piece
from cmda.transport.base import free_port

pytestmark = pytest.mark.integration
SCENARIO = ROOT / "scenarios" / "wingrock.yaml"
AGENTS = ("a1", "a2")
AT_STEP = 100


def _step(nodes: Path, aid: str) -> int:
    last = -1
    for p in nodes.glob(f"agent-{aid}.*.rec"):
        try:
            rows = read_piece(p)[0]
        except (OSError, ValueError):
            continue
        if rows.get("step") is not None and len(rows["step"]):
            last = max(last, int(rows["step"][-1]))
    return last


def _active(launcher: subprocess.Popen) -> psutil.Process:
    for k in psutil.Process(launcher.pid).children():
        try:
            if "--leased" in k.cmdline():
                return k
        except psutil.Error:
            continue
    raise AssertionError("no active coordinator (--leased) among the launcher's children")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The unfaulted run: the deterministic in-process lockstep run (a realtime run whose commands all arrive
    in time is the same run)."""
    d = tmp_path_factory.mktemp("ref") / "run"
    r = subprocess.run(cmda_argv("run", str(SCENARIO), "--transport", "inproc", "--viewer", "none", "--quiet",
                                 "--out", str(d)), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with np.load(d / "trajectories.npz") as z:
        traj = {a: z[f"{a}/x"] for a in AGENTS}
    return {"metrics": json.loads((d / "metrics.json").read_text()), "x": traj}


def _run_with(tmp: Path, fault) -> tuple[dict, dict]:
    """``cmda run --clock realtime --standby 1`` with ``fault(process)`` at the agents' step AT_STEP."""
    out = tmp / "run"
    p = subprocess.Popen(cmda_argv("run", str(SCENARIO), "--clock", "realtime", "--standby", "1", "--viewer", "none",
                                   "--quiet", "--allow-degraded", "--out", str(out)),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        nodes = out.with_name(out.name + ".partial") / "nodes"
        wait_for(lambda: p.poll() is not None or min(_step(nodes, a) for a in AGENTS) >= AT_STEP, 180,
                 f"the agents' step {AT_STEP}")
        assert p.poll() is None, p.communicate()[1][-3000:]
        fault(_active(p))
        so, se = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    assert p.returncode == 0, se[-3000:]
    met = json.loads((out / "metrics.json").read_text())
    with np.load(out / "trajectories.npz") as z:
        traj = {a: z[f"{a}/x"] for a in AGENTS}
    return met, traj


def _common(met: dict, traj: dict, reference: dict) -> dict:
    sb = met["standby"]
    for a in AGENTS:
        m = met["agents"][a]
        assert m["max_state_violation"] == 0.0 and m["finite"], (a, m)
        assert m["steps"] == 300 and m["missing_steps"] == [], (a, m["steps"], m["missing_steps"])
        assert m["fallback_steps"] == 0 and sb["agents"][a]["fallback_steps"] == 0, (a, m["fallback_steps"])
        terms = [t for _, _, t in sb["agents"][a]["served_by"]]
        assert terms == sorted(set(terms)) and terms[-1] >= 2, (a, sb["agents"][a]["served_by"])
        e, e0 = m["final_error"], reference["metrics"]["agents"][a]["final_error"]
        assert e <= 2.0 * e0, f"{a}: final error {e:.3g} > 2 x {e0:.3g} (unfaulted)"
    dx = max(float(np.max(np.abs(traj[a] - reference["x"][a]))) for a in AGENTS)
    print(f"  max |x - x_unfaulted| = {dx:.3g}; takeovers {sb['takeovers']}; standdowns {sb['standdowns']}")
    # one take-over by the standby; a loaded machine may add one (a coordinator starved past the 0.5 s lease is
    # superseded like a stopped one: safe, and counted), so the tests look for theirs among them
    assert sb["takeovers"] and sb["takeovers"][0]["by"] == "coordinator-1", sb["takeovers"]
    return sb


@pytest.mark.timeout(300)
def test_sigkill_of_the_active_coordinator_costs_no_fallback_step(tmp_path, reference):
    met, traj = _run_with(tmp_path, lambda c: c.send_signal(signal.SIGKILL))
    sb = _common(met, traj, reference)
    t = next((t for t in sb["takeovers"] if "token" in t["why"]), None)
    assert t is not None, sb["takeovers"]  # a dead process: its token goes with its session, no lease to wait for
    assert t["first_command_at"] is not None, t
    print(f"  failover (decision -> first command): {sb['failover_ms']} ms; dt {sb['dt_ms']} ms")


@pytest.mark.timeout(300)
def test_sigstop_of_the_active_coordinator_it_comes_back_and_stands_down(tmp_path, reference):
    def freeze(c: psutil.Process) -> None:
        c.send_signal(signal.SIGSTOP)
        time.sleep(2.0)  # the fault's length (longer than the 0.5 s lease), not an assertion
        c.send_signal(signal.SIGCONT)

    met, traj = _run_with(tmp_path, freeze)
    sb = _common(met, traj, reference)
    assert any("lease beat" in t["why"] for t in sb["takeovers"]), sb["takeovers"]
    assert "coordinator" in [s["by"] for s in sb["standdowns"]], sb["standdowns"]  # it came back and stood down
    assert sum(c["active"] for c in sb["coordinators"]) == 1, sb["coordinators"]  # one holds the lease at the end


@pytest.mark.timeout(240)
def test_partition_each_coordinator_sees_one_agent(tmp_path, spawn):
    certs, rec, logs = tmp_path / "certs", tmp_path / "rec", tmp_path / "logs"
    r = subprocess.run(cmda_argv("certs", str(certs), "--agents", "a1,a2", "--standby", "1"), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    logs.mkdir()
    run, ep = "part", f"tls/127.0.0.1:{free_port()}"
    common = ["--run-id", run, "--tls", str(certs)]
    router = spawn("router", cmda_argv("coordinator", str(SCENARIO), *common, "--router-only", "--listen", ep,
                              "--standbys", "1", "--ready-file", str(logs / "router.ready")))
    wait_for(lambda: (logs / "router.ready").exists(), 60, "the router", watch=[router])
    cut = ["--outage", "lease@3-7"]  # seconds after each coordinator's first observation
    coord = ["--connect", ep, "--clock", "realtime"]
    c0 = spawn("coordinator", cmda_argv("coordinator", str(SCENARIO), *common, *coord, "--leased",
                                        "--record-dir", str(rec), "--outage", "a2@3-7", *cut,
                                        "--ready-file", str(logs / "c0.ready")))
    c1 = spawn("coordinator-1", cmda_argv("coordinator", str(SCENARIO), *common, *coord, "--standby",
                                          "--record-dir", str(rec / "standby-1"), "--outage", "a1@3-7", *cut,
                                          "--ready-file", str(logs / "c1.ready")))
    wait_for(lambda: (logs / "c0.ready").exists() and (logs / "c1.ready").exists(), 90, "both coordinators",
             watch=[c0, c1])
    agents = [spawn(a, cmda_argv("agent", str(SCENARIO), "--id", a, *common, "--connect", ep, "--clock", "realtime",
                                 "--record-dir", str(rec), "--steps", "240", "--wait", "60")) for a in AGENTS]
    for p in agents:
        assert p.wait(180) == 0, p.describe()
    assert c0.wait(60) == 0 and c1.wait(60) == 0, (c0.describe(), c1.describe())
    meta = {a: json.loads((rec / f"agent-{a}.0.json").read_text()) for a in AGENTS}
    leases = {n: json.loads(p.read_text())["lease"] for n, p in (("coordinator", rec / "coordinator.0.json"),
                                                                ("coordinator-1", rec / "standby-1" /
                                                                 "coordinator.0.json"))}
    print({a: m["incarnation"] for a, m in meta.items()}, leases)
    took, down = leases["coordinator-1"]["takeovers"], leases["coordinator"]["standdowns"]
    assert took and "lease beat" in took[0]["why"], took  # the token stayed: only the beats were cut
    assert down and down[0]["term"] == 2, down
    assert took[0]["at"] < down[0]["at"]  # both commanded for a while: each the agent it could see
    for a in AGENTS:
        served = meta[a]["incarnation"]["served_by"]
        terms = [t for _, _, t in served]
        assert terms[:2] == [1, 2] and terms == sorted(set(terms)), (a, served)  # one at a time, each term higher
        print(f"  {a}: served by {served}; fallback steps {meta[a]['fallback_steps']}; refused "
              f"{ {k: v for k, v in meta[a]['rejected'].items() if 'incarnation' in k or 'term' in k} }")
    s1 = {a: meta[a]["incarnation"]["served_by"][1][0] for a in AGENTS}
    assert s1["a2"] < s1["a1"], s1  # a2 (cut from the active one) switched during the partition, a1 only after
    for a in AGENTS:
        x = read_piece(rec / f"agent-{a}.0.rec")[0]["x"]
        assert np.all(np.abs(x[:, 0]) <= 30.0) and np.all(np.abs(x[:, 1]) <= 15.0), a
