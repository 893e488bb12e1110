"""``cmda run`` output folders (docs/reliability.md): one run per output folder, nothing of the user deleted.

Real ``cmda run`` processes (in-process transport: the folder logic is the same for every transport and
this keeps the tests short): two runs on one ``--out`` -- the second refuses and changes nothing, the first
completes; a ``DIR.partial`` the user left is never deleted.
"""

from __future__ import annotations

import subprocess
import time

import pytest
from _runtime_helpers import ROOT, cmda_argv

pytestmark = pytest.mark.integration


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(cmda_argv("run", *args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.timeout(150)
def test_two_runs_on_one_out_the_second_refuses(tmp_path):
    out = tmp_path / "out"
    argv = [str(ROOT / "scenarios" / "wingrock.yaml"), "--transport", "inproc", "--viewer", "none", "--quiet",
            "--out", str(out)]
    first = subprocess.Popen(cmda_argv("run", *argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=ROOT)
    try:
        lock = out.with_name("out.partial") / ".lock"
        t_end = time.monotonic() + 60
        while not lock.exists():
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < t_end, "the first run never created out.partial/.lock"
            time.sleep(0.02)
        second = _run(*argv, timeout=60)
        assert second.returncode == 2, (second.stdout, second.stderr)
        assert "another cmda run is writing" in second.stderr and "Traceback" not in second.stderr
        so, se = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(10)
    assert first.returncode == 0, se
    assert (out / "metrics.json").exists() and not out.with_name("out.partial").exists()
    assert not list(tmp_path.glob("out.failed*"))


@pytest.mark.timeout(60)
def test_a_partial_folder_left_by_the_user_is_never_deleted(tmp_path):
    out = tmp_path / "out"
    partial = tmp_path / "out.partial"
    partial.mkdir()
    (partial / "keep.txt").write_text("mine\n")
    r = _run(str(ROOT / "scenarios" / "wingrock.yaml"), "--transport", "inproc", "--viewer", "none", "--quiet",
             "--steps", "5", "--out", str(out), timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert (partial / "keep.txt").read_text() == "mine\n" and not out.exists()
