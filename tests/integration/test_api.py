"""The Python API (cmda.run / check / sweep / open) against the CLI: a real ``cmda`` subprocess
and the API give the same trajectories (bit for bit) and the same metrics for the same scenario
and seed; a Result round-trips through save/open; the issue's one-liner prints a Dataset."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _runtime_helpers import ROOT, run_cli

import cmda

WINGROCK = ROOT / "scenarios" / "wingrock.yaml"
STEPS = 40
FAST = {"transport": "inproc", "viewer": "none", "quiet": True}  # cmda.run's defaults are cmda run's (Zenoh, save)


def _deterministic(obj: Any) -> Any:
    """Metrics without wall-clock measurements (``*_ms`` percentiles, timed events) and per-process
    random ids (the coordinator's ``incarnation``)."""
    if isinstance(obj, dict):
        return {k: _deterministic(v) for k, v in obj.items()
                if not k.endswith("_ms") and k not in ("events", "incarnation")}
    if isinstance(obj, list):
        return [_deterministic(v) for v in obj]
    return obj


def _same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k]), f"{k} differs"


@pytest.mark.timeout(240)
def test_api_and_cli_give_the_same_run(tmp_path: Path):
    exp = cmda.load(WINGROCK).with_seed(3)
    out = tmp_path / "cli"
    rc, so, se = run_cli(["run", str(WINGROCK), "--transport", "inproc", "--compare", "--steps", str(STEPS),
                          "--seed", "3", "--viewer", "none", "--quiet", "--out", str(out)], 200, tmp_path / "logs")
    assert rc == 0, se[-3000:]
    api = cmda.run(exp, steps=STEPS, compare=True, out=tmp_path / "api", **FAST)
    assert isinstance(api, cmda.Comparison)
    cli = cmda.open(out, experiment=exp)
    assert isinstance(cli, cmda.Comparison)
    for mode in ("adaptive", "baseline"):
        a, c = getattr(api, mode), getattr(cli, mode)
        _same_arrays(a.arrays, c.arrays)
        assert _deterministic(a.metrics.raw) == _deterministic(c.metrics.raw)
        assert a.metrics.mode == mode and a.metrics.seed == 3 and a.metrics.steps == STEPS
        assert a.trajectories.identical(c.trajectories)
    # the same folder layout and figure names as the CLI
    names = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert names == sorted(p.name for p in (tmp_path / "api" / "figures").glob("*.png"))
    assert names == sorted(f"{k}.png" for k in api.plot())
    assert (tmp_path / "api" / "adaptive" / "nodes").is_dir()
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in (tmp_path / "api").iterdir())
    assert api.folder == tmp_path / "api" and api.exit_status == 0 and api.exit_message is None
    # the table cmda run prints is Comparison.summary(), with the ratio adaptive / baseline
    from cmda.harness.summary import format_table, summary_rows

    table = api.summary()
    rows = summary_rows({"adaptive": api.adaptive.metrics.raw, "baseline": api.baseline.metrics.raw})
    assert format_table(rows) in so and so.startswith(format_table(rows).splitlines()[0])
    assert list(table.columns) == ["adaptive", "baseline", "ratio"] and table.index.names == ["agent", "metric"]
    assert len(table) == len(rows) == 2 * 9
    c = table.loc[("a2", "cost")]
    assert c["adaptive"] == api.adaptive.metrics.agents["a2"].cost and c["ratio"] == c["adaptive"] / c["baseline"]
    assert api.report() == so.rstrip("\n").replace(str(out), str(tmp_path / "api"))
    # adaptation helps (the paper's claim, on this short run: a sanity check of the comparison)
    for aid in exp.agent_ids:
        assert api.adaptive.metrics.agents[aid].weight_error < api.baseline.metrics.agents[aid].weight_error


@pytest.mark.timeout(120)
def test_result_round_trips_through_save_and_open(tmp_path: Path):
    exp = cmda.load(WINGROCK).with_agents(a2={"x0": [5.0, -5.0]})
    r = cmda.run(exp, steps=25, save=False, **FAST)
    assert isinstance(r, cmda.Result) and r.folder is None
    r.save(tmp_path / "run")
    back = cmda.open(tmp_path / "run")
    assert isinstance(back, cmda.Result)
    _same_arrays(r.arrays, back.arrays)
    assert back.metrics == r.metrics and back.metrics.raw == r.metrics.raw
    assert back.experiment == exp
    assert back.trajectories.identical(r.trajectories)
    assert json.loads((tmp_path / "run" / "metrics.json").read_text()) == r.metrics.raw
    # the Dataset and the long DataFrame hold the arrays
    ds = r.trajectories
    assert dict(ds.sizes) == {"agent": 2, "step": 26, "state": 2, "input": 1, "feature": 5}
    assert np.allclose(ds["time"].values, np.arange(26) * exp.dt) and ds["time"].attrs["units"] == "s"
    assert np.array_equal(ds["x"].sel(agent="a2").values, r.arrays["a2/x"])
    assert np.array_equal(ds["u"].sel(agent="a1").values[:-1], r.arrays["a1/u"])
    assert np.isnan(ds["u"].sel(agent="a1").values[-1]).all()
    assert np.array_equal(ds["K"].sel(agent="a1").values, r.arrays["a1/K"])
    # names and units from the scenario: coordinates (indexed), the units attribute, the long form's columns
    assert list(ds.state_name.values) == ["phi", "p"] and list(ds.state_unit.values) == ["deg", "deg/s"]
    assert list(ds.state_label.values) == ["roll angle", "roll rate"] and ds.state_name.dims == ("state",)
    assert ds["u"].attrs["units"] == "deg/s^2" and "units" not in ds["x"].attrs  # x: two units
    assert list(ds.feature_unit.values) == ["rad", "rad/s", "rad^2/s", "rad^2/s", "rad^3"]
    assert np.array_equal(ds.x.sel(agent="a1", state_name="p").values, r.arrays["a1/x"][:, 1])
    df = r.to_dataframe()
    assert list(df.columns) == ["agent", "step", "time", "variable", "index", "name", "unit", "value"]
    assert set(df[df.variable == "x"].name) == {"phi", "p"} and set(df[df.variable == "u"].unit) == {"deg/s^2"}
    assert "u,|phi| p" in set(df[df.variable == "K"].name)
    x1 = df[(df.agent == "a1") & (df.variable == "x") & (df["index"] == "1")].sort_values("step")
    assert np.array_equal(x1["value"].to_numpy(), r.arrays["a1/x"][:, 1])
    assert len(df) == sum(v.size for v in r.arrays.values()) - sum(r.arrays[f"{a}/t"].size for a in ("a1", "a2"))
    assert r.metrics.to_dataframe().loc["a1", "final_error"] == r.metrics.agents["a1"].final_error


@pytest.mark.timeout(150)
def test_the_issue_one_liner_prints_a_dataset(tmp_path: Path):
    # cmda.run's defaults are cmda run's: over Zenoh (secured), run.rrd saved, the folder runs/<scenario>-<time>
    code = f"import cmda; r = cmda.run(cmda.load({str(WINGROCK)!r}), steps=50); print(r.trajectories)"
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=140)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.startswith("<xarray.Dataset>")
    assert "(agent: 2, step: 51, state: 2, input: 1, feature: 5)" in p.stdout
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.startswith("wingrock-") and (folder / "run.rrd").is_file()
    assert json.loads((folder / "metrics.json").read_text())["transport"] == "zenoh"
    assert "governor feasible" in p.stderr  # the assumption table, not quiet by default


@pytest.mark.timeout(120)
def test_check_gives_the_cli_rows_as_data(tmp_path: Path):
    exp = cmda.load(WINGROCK)
    c = cmda.check(exp)
    rc, so, se = run_cli(["check", str(WINGROCK)], 100, tmp_path / "logs")
    assert rc == (0 if c.runnable else 1), se
    timed = re.compile(r"\d+ ms")  # the governor's solve time
    assert timed.sub("ms", str(c)) in timed.sub("ms", so)
    assert f"{sum(1 for r in c if r.holds)} of {len(c)} checks hold" in so
    df = c.to_dataframe()
    assert list(df.columns) == ["agent", "name", "holds", "detail"] and len(df) == len(c.rows)


@pytest.mark.timeout(180)
def test_sweep_gives_the_cli_table(tmp_path: Path):
    import pandas as pd

    exp = cmda.load(WINGROCK)
    df = cmda.sweep(exp, loss=[0.0, 0.3], policy=["buffer", "zero"], seeds=1, steps=20)
    rc, so, se = run_cli(["sweep", str(WINGROCK), "--loss", "0,0.3", "--policy", "buffer,zero", "--seeds", "1",
                          "--steps", "20", "--jobs", "1", "--quiet", "--out", str(tmp_path / "sw")], 170,
                         tmp_path / "logs")
    assert rc == 0, se[-3000:]
    csv = pd.read_csv(io.StringIO((tmp_path / "sw" / "sweep.csv").read_text()))
    assert list(df.columns) == list(csv.columns) and len(df) == len(csv) == 4
    keep = [c for c in df.columns if c != "wall_s"]
    pd.testing.assert_frame_equal(df[keep].reset_index(drop=True), csv[keep], check_dtype=False)


@pytest.mark.timeout(60)
def test_bad_arguments_are_named():
    exp = cmda.load(WINGROCK)
    with pytest.raises(ValueError, match="transport"):
        cmda.run(exp, transport="udp")  # type: ignore[arg-type]
    with pytest.raises(cmda.ArgumentError, match="realtime") as e:
        cmda.run(exp, transport="inproc", clock="realtime")
    assert e.value.argument == "clock"
    with pytest.raises(ValueError, match="save=True with out="):
        cmda.run(exp, out="somewhere", save=False)
    with pytest.raises(ValueError, match="steps"):
        cmda.run(exp, steps=0)
    with pytest.raises(cmda.ArgumentError, match="existing") as e:
        cmda.run(exp, out=ROOT / "scenarios")  # a non-empty folder is refused, nothing changes
    assert e.value.argument == "out"
    with pytest.raises(cmda.ArgumentError, match="replay_links: expected a run directory"):
        cmda.run(exp, replay_links=ROOT / "scenarios", **FAST)
    with pytest.raises(FileNotFoundError):
        cmda.open(ROOT / "scenarios")


@pytest.mark.timeout(120)
def test_notebook_viewer_gets_the_recording(tmp_path: Path):
    r = cmda.run(cmda.load(WINGROCK), steps=5, transport="inproc", viewer="notebook", save=False, quiet=True)
    assert r.recording and r.recording[:4] == b"RRF2"
    assert r.metrics.raw["dashboard"]["agents"]["a1"]["agent"] == 5
    assert r.show() is None  # shown in the calling cell (outside Jupyter the widget only prints)
    back = cmda.open(r.save(tmp_path / "run"))
    assert back.recording == r.recording
    with pytest.raises(ValueError, match="recording"):
        cmda.run(cmda.load(WINGROCK), steps=3, save=False, **FAST).show()


@pytest.mark.timeout(150)
def test_zenoh_transport_gives_the_inproc_trajectories():
    # a changed experiment (no file of its own): the nodes load the data the API writes for them
    exp = cmda.load(WINGROCK).with_seed(2).with_agents(a1={"x0": [-8.0, 4.0]})
    quiet = {"viewer": "none", "save": False, "quiet": True}
    z = cmda.run(exp, transport="zenoh", steps=15, **quiet)  # secured (TLS + ACL), as cmda run
    i = cmda.run(exp, transport="inproc", steps=15, **quiet)
    assert z.metrics.transport == "zenoh" and i.metrics.transport == "inproc"
    _same_arrays(z.arrays, i.arrays)
    _same_arrays(cmda.run(exp, transport="zenoh", steps=15, insecure=True, **quiet).arrays, i.arrays)
    # seed= is the CLI's --seed: the nodes load the experiment's own file with --seed (same trajectories)
    base = cmda.load(WINGROCK)
    _same_arrays(cmda.run(base, transport="zenoh", steps=10, seed=2, **quiet).arrays,
                 cmda.run(base.with_seed(2), transport="inproc", steps=10, **quiet).arrays)
    assert np.array_equal(z.arrays["a1/x"][0], [-8.0, 4.0])


@pytest.mark.timeout(120)
def test_check_refuses_what_cmda_check_refuses_with_the_same_line(tmp_path: Path):
    """``cmda.check`` runs the build step of ``cmda check`` (issue #21): a design that cannot be built is a
    RunError (exit status 2) with the line the CLI prints, not a traceback out of the solver."""
    exp = cmda.load(WINGROCK).replace(model={"kind": "linear", "A": [[1.5, 0.0], [0.0, 1.5]], "B": [[0.05], [0.05]]})
    with pytest.raises(cmda.RunError) as got:
        cmda.check(exp)
    assert got.value.exit_status == 2 and "design: ValueError: expected (A, B) stabilisable" in str(got.value)
    path = tmp_path / "unstabilisable.yaml"
    path.write_text(exp.to_yaml())
    rc, so, se = run_cli(["check", str(path)], 100, tmp_path / "logs")
    assert rc == 2 and str(got.value).split(": ", 1)[1] in se, (rc, se)
