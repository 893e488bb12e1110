"""``cmda run`` outcomes (docs/reliability.md): the verdict decides the exit status; one run per output folder.

Real ``cmda run`` processes (in-process transport: the outcome logic is the same for every transport and
this keeps the tests short): a scenario whose uncertainty is 20 times beyond ``w_bound`` diverges, the
verdict says ``failed`` with the reason and the exit status is 1; two runs on one ``--out`` -- the second
refuses and changes nothing, the first completes; a ``DIR.partial`` the user left is never deleted.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
import yaml
from _runtime_helpers import ROOT, cmda_argv

pytestmark = pytest.mark.integration


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(cmda_argv("run", *args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)



@pytest.mark.timeout(150)
def test_a_diverging_run_exits_1_with_the_reason(tmp_path):
    data = yaml.safe_load((ROOT / "scenarios" / "wingrock.yaml").read_text())
    for a in data["agents"]:
        a["W"] = (20.0 * np.asarray(a["W"], float)).tolist()  # far beyond w_bound: the plant runs away
    scn = tmp_path / "diverging.yaml"
    scn.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "out"
    r = _run(str(scn), "--transport", "inproc", "--viewer", "none", "--quiet", "--steps", "120", "--out", str(out))
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    verdict = [ln for ln in r.stdout.splitlines() if ln.startswith("verdict: ")]
    assert verdict and verdict[0].startswith("verdict: failed -- "), r.stdout
    assert "diverged" in verdict[0] or "constraint violated" in verdict[0], verdict[0]
    assert "the verdict is 'failed'" in r.stderr
    import json

    met = json.loads((out / "metrics.json").read_text())  # the results are kept: a failed run is evidence
    assert met["verdict"]["status"] == "failed" and met["verdict"]["reasons"]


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
