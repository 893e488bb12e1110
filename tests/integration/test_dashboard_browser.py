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

from cmda.dashboard import Dashboard
from cmda.transport import free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", ROOT / "tests/integration/_telemetry_fixture.py")
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]

WIDTH, HEIGHT = 1600, 1000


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

    def call(self, method: str, **params: object) -> dict:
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


@pytest.mark.timeout(150)
def test_web_viewer_renders_the_dashboard_in_headless_chromium(tmp_path: Path) -> None:
    chrome_bin = _chromium()
    if chrome_bin is None:
        pytest.skip("no headless Chromium: install the Debian package chromium-headless-shell (or chromium)")
    pytest.importorskip("websocket", reason="websocket-client is needed to drive Chromium over CDP")
    pytest.importorskip("PIL", reason="Pillow is needed to analyse the screenshot")

    dash = Dashboard("browser-run", mode="serve", rrd_path=str(tmp_path / "served.rrd"), quiet=True)
    chrome = None
    try:
        assert dash.viewer_url and dash.viewer_url.startswith("http://127.0.0.1:")
        assert dash.grpc_url and dash.grpc_url.startswith("rerun+http://127.0.0.1:")
        for key, payload in fixture.synthetic_stream("browser-run", ["a1", "a2"], 300):
            dash.handle(key, payload)
        dash.flush()

        dbg = free_port()
        chrome = subprocess.Popen(
            [chrome_bin, "--headless", "--no-sandbox", "--remote-debugging-address=127.0.0.1",
             f"--remote-debugging-port={dbg}", f"--user-data-dir={tmp_path / 'profile'}", "--no-first-run",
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

        png, stats, prev = b"", (0, 0.0, 0), None
        while time.monotonic() - t0 < 60:  # the 43 MB wasm takes ~15-30 s to compile on 2 cores
            time.sleep(2.0)
            png = base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])
            stats = _stats(png)
            print(f"{time.monotonic() - t0:.1f}s {stats}", flush=True)
            if stats[0] > 1000 and stats[2] > 2000 and prev == stats:
                break  # rendered and stable
            prev = stats
        cdp.close()
        elapsed = time.monotonic() - t0
        (tmp_path / "dashboard.png").write_bytes(png)
        distinct, std, series = stats
        assert distinct > 1000 and std > 10, f"blank page? {stats} after {elapsed:.0f} s ({tmp_path / 'dashboard.png'})"
        assert series > 2000, f"no series drawn? {stats} after {elapsed:.0f} s"
        if os.environ.get("CMDA_UPDATE_SCREENSHOT") == "1":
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
