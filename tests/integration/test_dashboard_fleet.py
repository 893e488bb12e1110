"""The fleet view (issue #22): a fleet's telemetry through the real dashboard into a real .rrd and the web viewer.

1. ``cmda dashboard --view auto --focus a7`` as its own process on a real Zenoh session, fed by the
   publisher process of ``_telemetry_fixture.py`` with 60 agents: the fleet entities are in the
   recording once per step, the named agent has its own panels every step, an agent that was
   never focused has none (read back as the other tests do, ``_rrd.py``).
2. 80 agents through ``Dashboard(mode="serve")`` in this process; headless Chromium opens its web
   viewer (the fleet tab is the first tab) and must show plots (the criteria of
   ``test_dashboard_browser.py``: > 1000 colours, > 2000 pixels in the p50/p90/max series colours).
   ``CMDA_UPDATE_SCREENSHOT=1`` writes ``docs/img/dashboard-fleet.png``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _browser import capture_until, chromium_binary, start_chromium, stop_chromium
from _rrd import missing_steps, rrd_steps

from cmda.dashboard.app import Dashboard
from cmda.dashboard.fleetmap import HISTOGRAMS, METRICS
from cmda.dashboard.sinks import real_rerun_binary
from cmda.transport.base import free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", FIXTURE)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]
UPDATE = os.environ.get("CMDA_UPDATE_SCREENSHOT") == "1"
FLEET = [f"/fleet/{m}" for m in METRICS] + ["/fleet/agents", "/fleet/deadline_misses_total"]


@pytest.mark.timeout(120)
def test_a_dashboard_process_records_a_fleet_of_60_over_zenoh(tmp_path: Path, spawn) -> None:
    run, steps, port = "fleetz", 60, free_port()
    agents = [f"a{i}" for i in range(1, 61)]
    rrd, sent, go = tmp_path / "run.rrd", tmp_path / "sent.json", tmp_path / "go"
    pub = spawn("publisher", [sys.executable, str(FIXTURE), "--run-id", run, "--steps", str(steps), "--period",
                              "0.005", "--out", str(sent), "--agents", ",".join(agents), "--listen",
                              f"tcp/127.0.0.1:{port}", "--wait-peer", "20", "--go-file", str(go)])
    pub.wait_output("fixture: session open", 20)
    dash = spawn("dashboard", [sys.executable, "-m", "cmda.cli", "dashboard", "--run-id", run, "--connect",
                               f"tcp/127.0.0.1:{port}", "--viewer", "save", "--out", str(rrd), "--view", "auto",
                               "--focus", "a7", "--focus-max", "20"])
    dash.wait_output("dashboard: ready", 20)
    go.touch()
    assert pub.wait(60) == 0, pub.describe()
    count = json.loads(sent.read_text())["count"]
    time.sleep(1.0)  # the last samples reach the dashboard's queue
    dash.signal(signal.SIGTERM)
    assert dash.wait(30) == 0, dash.describe()
    summary = next(line for line in dash.stdout().splitlines() if "stopped after" in line)
    assert f"received={count}" in summary and "dropped=0" in summary, summary
    res = subprocess.run([real_rerun_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr

    got = rrd_steps(rrd)
    for e in FLEET:
        assert sorted(got.get(e, [])) == list(range(steps)), e
    for m in HISTOGRAMS:
        assert sorted(got.get(f"/fleet/hist/{m}", [])) == list(range(0, steps, 10)), m
    assert sorted(got.get("/fleet/worst", [])) == list(range(0, steps, 10))
    # auto: the fleet view from the 13th agent on; a7 (named) and the 12 agents before it keep every step
    assert missing_steps(rrd, ["a7"], steps) == []
    detailed = {p.split("/")[2] for p in got if p.startswith("/agents/") and p.endswith("/x")}
    assert "a7" in detailed and len(detailed) <= 20 and len(detailed) < len(agents)


@pytest.mark.timeout(330)
def test_the_fleet_view_renders_in_headless_chromium(tmp_path: Path) -> None:
    binary = chromium_binary()
    if binary is None:
        pytest.skip("no headless Chromium: install the Debian package chromium-headless-shell (or chromium)")
    pytest.importorskip("websocket", reason="websocket-client is needed to drive Chromium over CDP")
    pytest.importorskip("PIL", reason="Pillow is needed to analyse the screenshot")
    width, height = (1600, 1000) if UPDATE else (1280, 800)
    agents = [f"a{i}" for i in range(1, 81)]
    load_before = os.getloadavg()[0]
    rrd = tmp_path / "fleet.rrd"
    dash = Dashboard("fleetweb", mode="serve", rrd_path=str(rrd), agent_ids=agents, quiet=True)
    chrome = None
    try:
        assert dash.fleet is not None  # 80 agents known: the fleet view by default
        for key, payload in fixture.synthetic_stream("fleetweb", agents, 100):
            dash.handle(key, payload)
        dash.flush()
        chrome, cdp = start_chromium(binary, tmp_path / "profile", width, height)
        cdp.call("Page.navigate", url=dash.viewer_url + "&renderer=webgl")

        def rendered(st: tuple[int, float, int]) -> bool:
            return st[0] > 1000 and st[2] > 2000

        # the fleet series' colours: p50 blue, p90 orange, max red (the browser test counts blue and orange only)
        png, stats, took = capture_until(cdp, rendered, 150.0, colors=((31, 119, 180), (255, 127, 14), (214, 39, 40)))
        cdp.close()
    finally:
        if chrome is not None:
            stop_chromium(chrome)
        dash.close()
    (tmp_path / "fleet.png").write_bytes(png)
    where = f"after {took:.0f} s; last screenshot: {tmp_path / 'fleet.png'}"
    ncpu = os.cpu_count() or 1
    load_after = os.getloadavg()[0]
    if not rendered(stats) and (load_before > 1.5 * ncpu or load_after > 2.5 * ncpu):
        pytest.skip(f"the web viewer had not rendered on an overloaded host (load average {load_before:.1f} "
                    f"before, {load_after:.1f} after, {ncpu} CPUs): not a verdict; {where}")
    distinct, std, series = stats
    assert distinct > 1000 and std > 10, f"blank page? {stats} {where}"
    assert series > 2000, f"no fleet series drawn? {stats} {where}"
    got = rrd_steps(rrd)
    assert all(sorted(got.get(e, [])) == list(range(100)) for e in FLEET)
    if UPDATE:
        (ROOT / "docs" / "img" / "dashboard-fleet.png").write_bytes(png)
