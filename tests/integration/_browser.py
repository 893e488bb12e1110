"""Headless Chromium over CDP for the web-viewer tests (a helper module, not a test file)."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np

from cmda.transport.base import free_port


def chromium_binary() -> str | None:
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


def screenshot_stats(png: bytes, colors=((31, 119, 180), (255, 127, 14))) -> tuple[int, float, int]:
    """(distinct colours, pixel std, pixels close to ``colors``: by default the palette's blue and orange)."""
    from PIL import Image

    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    flat = im.reshape(-1, 3)
    distinct = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
    series = sum(int((np.abs(flat - np.array(c)).sum(axis=1) < 40).sum()) for c in colors)
    return distinct, float(im.std()), series


def start_chromium(binary: str, profile: Path, width: int, height: int) -> tuple[subprocess.Popen, CDP]:
    """Headless Chromium (SwiftShader WebGL) in its own process group, and a CDP session to its page."""
    dbg = free_port()
    proc = subprocess.Popen(
        [binary, "--headless", "--no-sandbox", "--remote-debugging-address=127.0.0.1", f"--remote-debugging-port={dbg}",
         "--remote-allow-origins=*", f"--user-data-dir={profile}", "--no-first-run", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", f"--window-size={width},{height}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        tabs = None
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{dbg}/json", timeout=2))
                break
            except OSError:
                time.sleep(0.1)
        assert tabs, "Chromium's DevTools endpoint did not come up"
        cdp = CDP(next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"])
        cdp.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
    except BaseException:
        stop_chromium(proc)
        raise
    return proc, cdp


def stop_chromium(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def capture_until(cdp: CDP, rendered, deadline_s: float,
                  colors=((31, 119, 180), (255, 127, 14))) -> tuple[bytes, tuple[int, float, int], float]:
    """Screenshots every 2 s until ``rendered(stats)`` (then one more after the toasts faded) or the deadline.

    Returns (png, stats, seconds taken). A capture blocks while the page is busy: each is bounded."""
    import websocket

    t0 = time.monotonic()
    deadline = t0 + deadline_s
    png, stats = b"", (0, 0.0, 0)

    def shot():
        try:
            data = base64.b64decode(cdp.call("Page.captureScreenshot", format="png",
                                             timeout=deadline - time.monotonic())["data"])
        except websocket.WebSocketTimeoutException:
            return None
        return data, screenshot_stats(data, colors)

    while time.monotonic() < deadline:
        time.sleep(2.0)
        got = shot()
        if got is None:
            break
        png, stats = got
        if rendered(stats):
            time.sleep(6.0)
            deadline = max(deadline, time.monotonic() + 20)
            final = shot()
            if final is not None and rendered(final[1]):
                png, stats = final
            break
    return png, stats, time.monotonic() - t0
