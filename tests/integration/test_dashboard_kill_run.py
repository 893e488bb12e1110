"""Killing the dashboard in the middle of a real run does not disturb the control loop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

ROOT = Path(__file__).resolve().parents[2]
SCN = str(ROOT / "scenarios/wingrock.yaml")
STEPS = "600"


def _traj(out: Path) -> dict[str, np.ndarray]:
    with np.load(out / "trajectories.npz") as z:
        return {k: z[k].astype(float) for k in z.files}


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_sigkill_of_the_dashboard_mid_run_leaves_the_trajectories_unchanged(tmp_path):
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "cmda.cli", "run", SCN, "--transport", "inproc", "--viewer", "none",
                        "--quiet", "--steps", STEPS, "--out", str(ref)], capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "zenoh"
    run = subprocess.Popen([sys.executable, "-m", "cmda.cli", "run", SCN, "--viewer", "save", "--quiet",
                            "--steps", STEPS, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, start_new_session=True)
    killed = False
    try:
        ready = out.with_name(out.name + ".partial") / "logs" / "dashboard.ready"
        agent_log = out.with_name(out.name + ".partial") / "logs" / "agent-a1.log"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and run.poll() is None and not ready.exists():
            time.sleep(0.02)
        assert ready.exists(), "the dashboard never became ready"
        time.sleep(0.3)  # the nodes are running now
        for child in psutil.Process(run.pid).children(recursive=True):
            try:
                cmd = child.cmdline()
            except psutil.NoSuchProcess:
                continue
            if "cmda.cli" in cmd and "dashboard" in cmd:
                child.send_signal(signal.SIGKILL)
                killed = True
        assert killed, "no dashboard process found"
        assert run.poll() is None, "the run had already finished: the kill was not mid-run"
        _, err = run.communicate(timeout=200)
        assert run.returncode == 0, err[-3000:]
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait(10)
    assert agent_log.exists() or (out / "logs" / "agent-a1.log").exists()
    a, b = _traj(ref), _traj(out)
    assert sorted(a) == sorted(b)
    assert max(float(np.max(np.abs(a[k] - b[k]))) if a[k].size else 0.0 for k in a) == 0.0
