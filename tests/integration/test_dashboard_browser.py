"""Serve mode in a real browser: headless Chromium (over CDP) shows a real run over Zenoh.

``cmda run scenarios/wingrock.yaml --clock realtime --viewer serve --keep-viewer`` (the real
launcher, coordinator, agents and dashboard processes over Zenoh); Chromium opens the URL the run
prints once the run is over (the viewer kept up) and must show plots: many colours *and* pixels in the palette's
series colours. The viewer connected to the run but with its panels still empty, measured here,
had 614 distinct colours and 46 series-coloured pixels, so the criteria (> 1000 colours, > 2000
series pixels) tell plots from an empty viewer. Ctrl-C then ends the kept viewer, the run exits 0
and its run.rrd holds every step.

Needs the Debian ``chromium-headless-shell`` (or ``chromium``) package; skipped otherwise (the
test installs nothing). ``CMDA_UPDATE_SCREENSHOT=1`` also writes ``docs/img/dashboard.png`` (the
README's and docs/dashboard.md's screenshot) from that run.
"""

from __future__ import annotations

import base64
import importlib.util
import os
import re
import signal
import time
from pathlib import Path

import pytest
from _browser import chromium_binary, screenshot_stats, start_chromium, stop_chromium
from _rrd import missing_steps
from _runtime_helpers import SCENARIO, assert_verdict_ok_or_late, cmda_argv

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", ROOT / "tests/integration/_telemetry_fixture.py")
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]

UPDATE = os.environ.get("CMDA_UPDATE_SCREENSHOT") == "1"
# SwiftShader (Chromium's GPU process) is the bottleneck: a smaller page and fewer points unless the
# docs' screenshot is being made
WIDTH, HEIGHT, STEPS = (1600, 1000, 300) if UPDATE else (1280, 800, 200)  # realtime: 10-15 s
RENDER_DEADLINE_S = 150.0  # from navigation to a rendered dashboard (80 s was not always enough in CI)


@pytest.mark.timeout(330)
def test_web_viewer_shows_a_realtime_run_over_zenoh_in_headless_chromium(tmp_path: Path, spawn) -> None:
    chrome_bin = chromium_binary()
    if chrome_bin is None:
        pytest.skip("no headless Chromium: install the Debian package chromium-headless-shell (or chromium)")
    websocket = pytest.importorskip("websocket", reason="websocket-client is needed to drive Chromium over CDP")
    pytest.importorskip("PIL", reason="Pillow is needed to analyse the screenshot")

    load_before = os.getloadavg()[0]
    out = tmp_path / "out"
    run = spawn("cmda-run", cmda_argv("run", str(SCENARIO), "--clock", "realtime", "--steps", str(STEPS), "--viewer",
                                      "serve", "--keep-viewer", "--quiet", "--allow-degraded", "--out", str(out)))
    run.wait_output("cmda: live dashboard at ", 120, stream="stderr")
    url = re.search(r"cmda: live dashboard at (\S+)", run.stderr()).group(1)
    assert url.startswith("http://127.0.0.1:"), url
    # Navigating while the run streams left the SwiftShader viewer ~18 s behind the live data with empty
    # plots after 80 s (CI, load ~2); the kept viewer serves the whole run from memory once it is over.
    run.wait_output("the web viewer stays up until Ctrl-C", 120, stream="stderr")
    chrome = None
    try:
        chrome, cdp = start_chromium(chrome_bin, tmp_path / "profile", WIDTH, HEIGHT)
        t0 = time.monotonic()
        sep = "&" if "?" in url else "?"
        cdp.call("Page.navigate", url=url + sep + "renderer=webgl")  # SwiftShader has WebGL, not WebGPU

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
            return data, screenshot_stats(data)

        def rendered(st: tuple[int, float, int]) -> bool:
            return st[0] > 1000 and st[2] > 2000  # the UI and the series (palette blue/orange) are drawn

        while time.monotonic() < deadline:
            time.sleep(2.0)
            got = shot()
            if got is None:
                break
            png, stats = got
            if rendered(stats):
                # the viewer's "failed to load examples" toast (no internet here) fades after a few seconds;
                # for the docs' screenshot, wait until the run is over (every step is on the plots)
                if UPDATE:
                    run.wait_output("the web viewer stays up until Ctrl-C", 120, stream="stderr")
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
        where = f"after {elapsed:.0f} s (navigated after the run); last screenshot: {tmp_path / 'dashboard.png'}"
        ncpu = os.cpu_count() or 1
        load_after = os.getloadavg()[0]
        # Chromium itself adds ~1 per CPU here; other jobs on a shared host can make it take minutes
        if not rendered(stats) and (load_before > 1.5 * ncpu or load_after > 2.5 * ncpu):
            pytest.skip(f"the web viewer had not rendered on an overloaded host (load average {load_before:.1f} "
                        f"before, {load_after:.1f} after, {ncpu} CPUs): not a verdict; {where}")
        assert distinct > 1000 and std > 10, f"blank page? {stats} {where}"
        assert series > 2000, f"no series drawn? {stats} {where}"
        if UPDATE:
            img = ROOT / "docs" / "img" / "dashboard.png"
            img.parent.mkdir(parents=True, exist_ok=True)
            img.write_bytes(png)
    finally:
        if chrome is not None:
            stop_chromium(chrome)
    # the run is over (or ends now): Ctrl-C ends the kept web viewer and the run exits 0 with its outputs
    run.wait_output("the web viewer stays up until Ctrl-C", 120, stream="stderr")
    run.signal(signal.SIGINT)
    assert run.wait(60) == 0, run.describe()
    assert_verdict_ok_or_late(out)
    assert missing_steps(out / "run.rrd", ("a1", "a2"), STEPS) == [], run.describe()
    assert "cmda: warning" not in run.stderr(), run.describe()
