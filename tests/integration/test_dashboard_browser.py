"""Serve mode in a real browser: headless Chromium (over CDP) renders the Rerun web viewer.

Needs the Debian ``chromium-headless-shell`` (or ``chromium``) package; skipped otherwise (the
test installs nothing). ``CMDA_UPDATE_SCREENSHOT=1`` also writes ``docs/img/dashboard.png``.
"""

from __future__ import annotations

import base64
import importlib.util
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from cmda.dashboard.app import Dashboard
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import load_experiment
from cmda.transport.base import free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", ROOT / "tests/integration/_telemetry_fixture.py")
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]

UPDATE = os.environ.get("CMDA_UPDATE_SCREENSHOT") == "1"
# SwiftShader (Chromium's GPU process) is the bottleneck: a smaller page and fewer points unless the
# docs' screenshot is being made
WIDTH, HEIGHT, STEPS = (1600, 1000, 300) if UPDATE else (1280, 800, 150)
RENDER_DEADLINE_S = 80.0  # from navigation to a rendered dashboard


def _chromium() -> str | None:
    for c in ("/usr/lib/chromium/chromium-headless-shell", shutil.which("chromium-headless-shell"),
              "/usr/lib/chromium/chromium", shutil.which("chromium"), "/usr/bin/chromium"):
        if c and os.access(c, os.X_OK):
            return c
    return None


class CDP:
    def __init__(self, ws_url: str):
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=90)
        self.n = 0

    def call(self, method: str, *, timeout: float = 90.0, **params: object) -> dict:
        """One CDP command; ``websocket.WebSocketTimeoutException`` after ``timeout`` seconds."""
        self.ws.settimeout(max(1.0, timeout))
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv())
            if m.get("id") == self.n:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]

    def close(self) -> None:
        self.ws.close()


def _stats(png: bytes) -> tuple[int, float, int]:
    """(distinct colours, pixel std, pixels close to the palette's blue and orange series colours)."""
    from PIL import Image

    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    flat = im.reshape(-1, 3)
    distinct = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
    series = sum(int((np.abs(flat - np.array(c)).sum(axis=1) < 40).sum()) for c in ((31, 119, 180), (255, 127, 14)))
    return distinct, float(im.std()), series


@pytest.mark.timeout(140)
def test_web_viewer_renders_the_dashboard_in_headless_chromium(tmp_path: Path) -> None:
    chrome_bin = _chromium()
    if chrome_bin is None:
        pytest.skip("no headless Chromium: install the Debian package chromium-headless-shell (or chromium)")
    websocket = pytest.importorskip("websocket", reason="websocket-client is needed to drive Chromium over CDP")
    pytest.importorskip("PIL", reason="Pillow is needed to analyse the screenshot")

    load_before = os.getloadavg()[0]
    dash = Dashboard("browser-run", mode="serve", rrd_path=str(tmp_path / "served.rrd"), quiet=True)
    chrome = None
    try:
        assert dash.viewer_url and dash.viewer_url.startswith("http://127.0.0.1:")
        assert dash.grpc_url and dash.grpc_url.startswith("rerun+http://127.0.0.1:")
        # the real wing-rock scenario (with its lossy links, so every panel has data), in-process
        exp = load_experiment(ROOT / "scenarios" / "wingrock_lossy.yaml")
        run_inproc(exp, "browser-run", steps=STEPS, observer=dash.handle)
        dash.flush()

        dbg = free_port()
        chrome = subprocess.Popen(
            [chrome_bin, "--headless", "--no-sandbox", "--remote-debugging-address=127.0.0.1",
             f"--remote-debugging-port={dbg}", "--remote-allow-origins=*", f"--user-data-dir={tmp_path / 'profile'}",
             "--no-first-run",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", f"--window-size={WIDTH},{HEIGHT}",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        tabs = None
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{dbg}/json", timeout=2))
                break
            except OSError:
                time.sleep(0.1)
        assert tabs, "Chromium's DevTools endpoint did not come up"
        cdp = CDP(next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"])
        cdp.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)
        t0 = time.monotonic()
        cdp.call("Page.navigate", url=dash.viewer_url + "&renderer=webgl")  # SwiftShader has WebGL, not WebGPU

        # The 43 MB wasm compiles and the first SwiftShader frame renders in ~25-35 s on 2 idle cores
        # (most of it in Chromium's GPU process), more on a loaded host; a capture blocks while the
        # page is busy, so every CDP call is bounded by the overall deadline.
        deadline = t0 + RENDER_DEADLINE_S
        png, stats = b"", (0, 0.0, 0)

        def shot() -> tuple[bytes, tuple[int, float, int]] | None:
            try:
                data = base64.b64decode(cdp.call("Page.captureScreenshot", format="png",
                                                 timeout=deadline - time.monotonic())["data"])
            except websocket.WebSocketTimeoutException:
                return None
            return data, _stats(data)

        def rendered(st: tuple[int, float, int]) -> bool:
            return st[0] > 1000 and st[2] > 2000  # the UI and the series (palette blue/orange) are drawn

        while time.monotonic() < deadline:
            time.sleep(2.0)
            got = shot()
            if got is None:
                break
            png, stats = got
            if rendered(stats):
                # the viewer's "failed to load examples" toast (no internet here) fades after a few seconds
                time.sleep(6.0)
                deadline = max(deadline, time.monotonic() + 20)
                final = shot()
                if final is not None and rendered(final[1]):
                    png, stats = final
                break
        cdp.close()
        elapsed = time.monotonic() - t0
        (tmp_path / "dashboard.png").write_bytes(png)
        distinct, std, series = stats
        where = f"after {elapsed:.0f} s; last screenshot: {tmp_path / 'dashboard.png'}"
        ncpu = os.cpu_count() or 1
        load_after = os.getloadavg()[0]
        # Chromium itself adds ~1 per CPU here; other jobs on a shared host can make it take minutes
        if not rendered(stats) and (load_before > 1.5 * ncpu or load_after > 2.5 * ncpu):
            pytest.skip(f"the web viewer had not rendered on an overloaded host (load average {load_before:.1f} "
                        f"before, {load_after:.1f} after, {ncpu} CPUs): not a verdict; {where}")
        assert distinct > 1000 and std > 10, f"blank page? {stats} {where}"
        assert series > 2000, f"no series drawn? {stats} {where}"
        if UPDATE:
            out = ROOT / "docs" / "img" / "dashboard.png"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(png)
    finally:
        if chrome is not None and chrome.poll() is None:
            os.killpg(chrome.pid, signal.SIGTERM)
            try:
                chrome.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(chrome.pid, signal.SIGKILL)
                chrome.wait(5)
        dash.close()
    # close() stopped the web viewer's process group: its port is free again
    port = int(urllib.parse.urlsplit(dash.viewer_url).port)
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0
