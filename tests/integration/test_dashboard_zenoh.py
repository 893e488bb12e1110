"""The dashboard as its own process on a real Zenoh session (loopback, multicast off).

A publisher process (tests/integration/_telemetry_fixture.py) listens on a free port and
publishes synthetic telemetry; ``python -m cmda.dashboard --connect ...`` attaches to it.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from cmda.dashboard import real_rerun_binary
from cmda.transport import free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "integration" / "_telemetry_fixture.py"


class Proc:
    """A child in its own process group, with its stdout lines collected by a thread."""

    def __init__(self, args: list[str], *, stdin: bool = False):
        self.args = args
        self.p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, start_new_session=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)

    def wait_for(self, text: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self._q.get(timeout=0.05)
            except queue.Empty:
                if self.p.poll() is not None and self._q.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(f"{text!r} not seen within {timeout} s from {self.args[:3]}:\n" + "\n".join(self.lines))

    def send(self, text: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(text)
        self.p.stdin.flush()

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.signal(signal.SIGKILL)
            self.p.wait(10)


def _fixture(run: str, out: Path, *, listen: int | None, steps: int, period: float, wait: bool) -> Proc:
    args = [sys.executable, str(FIXTURE), "--run-id", run, "--steps", str(steps), "--period", str(period),
            "--out", str(out), "--agents", "a1,a2"]
    if listen is not None:
        args += ["--listen", f"tcp/127.0.0.1:{listen}"]
    args += ["--wait-peer", "20", "--wait-stdin"] if wait else ["--wait-peer", "0"]
    return Proc(args, stdin=wait)


def _dashboard(run: str, port: int, rrd: Path) -> Proc:
    return Proc([sys.executable, "-m", "cmda.dashboard", "--run-id", run, "--connect", f"tcp/127.0.0.1:{port}",
                 "--viewer", "save", "--out", str(rrd), "--flush-every", "32"])


def _steps(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for c in RrdReader(path).stream():
        if not c.is_static and "step" in c.timeline_names:
            out.setdefault(c.entity_path, []).extend(c.to_record_batch().column("step").to_pylist())
    return out


@pytest.mark.timeout(60)
def test_dashboard_process_records_a_zenoh_stream_and_stops_on_sigterm(tmp_path: Path) -> None:
    run, steps, port = "zrun", 150, free_port()
    rrd, sent = tmp_path / "run.rrd", tmp_path / "sent.json"
    pub = _fixture(run, sent, listen=port, steps=steps, period=0.001, wait=True)
    dash = None
    try:
        pub.wait_for("fixture: session open", 20)
        dash = _dashboard(run, port, rrd)
        dash.wait_for("dashboard: ready", 20)
        pub.send("go\n")
        pub.wait_for("fixture: done", 30)
        assert pub.wait(10) == 0
        info = json.loads(sent.read_text())
        time.sleep(0.5)  # the last samples reach the dashboard's queue
        t0 = time.monotonic()
        dash.signal(signal.SIGTERM)
        assert dash.wait(20) == 0, "\n".join(dash.lines)
        stop_s = time.monotonic() - t0
        summary = next(line for line in dash.lines if "stopped after" in line)
        assert f"received={info['count']}" in summary and "dropped=0" in summary, summary
        assert stop_s < 10
    finally:
        pub.kill()
        if dash is not None:
            dash.kill()
    res = subprocess.run([real_rerun_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert [e.recording_id for e in RrdReader(rrd).recordings()] == [run]
    assert RrdReader(rrd).blueprints()
    got = _steps(rrd)
    for a in ("a1", "a2"):
        for e in (f"/agents/{a}/x", f"/agents/{a}/K", f"/agents/{a}/x_bounds", f"/links/{a}/down/delay_ms",
                  f"/coordinator/solve_ms/{a}"):
            assert sorted(got[e]) == list(range(steps)), e


@pytest.mark.timeout(60)
def test_sigkill_of_the_dashboard_does_not_disturb_the_publisher(tmp_path: Path) -> None:
    run, steps, port = "krun", 300, free_port()
    base_out, with_out = tmp_path / "baseline.json", tmp_path / "with_dashboard.json"
    base = _fixture(run, base_out, listen=free_port(), steps=steps, period=0.003, wait=False)
    pub = _fixture(run, with_out, listen=port, steps=steps, period=0.003, wait=True)
    dash = None
    try:
        pub.wait_for("fixture: session open", 20)
        dash = _dashboard(run, port, tmp_path / "killed.rrd")
        dash.wait_for("dashboard: ready", 20)
        pub.send("go\n")
        pub.wait_for("fixture: step 50", 20)
        t_kill = time.monotonic()
        dash.signal(signal.SIGKILL)
        assert dash.wait(10) == -signal.SIGKILL
        assert pub.wait(30) == 0, "\n".join(pub.lines)
        after_kill_s = time.monotonic() - t_kill
        assert base.wait(30) == 0, "\n".join(base.lines)
    finally:
        for p in (base, pub, dash):
            if p is not None:
                p.kill()
    assert "fixture: done" in pub.lines[-1]
    baseline, observed = json.loads(base_out.read_text()), json.loads(with_out.read_text())
    assert observed == baseline  # same count, same sha256 of what was sent
    assert baseline["count"] == 3 * 2 + steps * 2 * 4  # preamble (info, design, event) + per step (agent, coord, 2 links), x 2 agents
    # ~250 steps x 3 ms remain after the kill: the publisher did not stall on the dead peer
    assert after_kill_s < 10
