"""The sweep's run and executors: designs once per process, no unobserved telemetry, local and Dask give the
same table, a scheduler that cannot be reached is one line (cmda/harness/sweep_run.py, sweep_exec.py)."""

from __future__ import annotations

import copy
import csv
import io
from pathlib import Path

import numpy as np
import pytest
import yaml

from cmda import cli
from cmda.harness import sweep, sweep_exec, sweep_run
from cmda.scenario.load import parse_experiment

ROOT = Path(__file__).resolve().parents[4]
LOSSY = ROOT / "scenarios" / "wingrock_lossy.yaml"
STEPS = 30


@pytest.fixture(scope="module")
def lossy() -> dict:
    return yaml.safe_load(LOSSY.read_text())


def _grid(data: dict) -> sweep.Grid:
    """Two losses x two policies x two seeds (8 distinct runs), short."""
    return sweep.build_grid(data, losses=[0.0, 0.3], policies=["buffer", "zero"], seeds=2, steps=STEPS)


def _table(grid: sweep.Grid, results: dict, ids=("a1", "a2")) -> list[dict]:
    """The sweep.csv rows without the one column that is a measurement (wall_s)."""
    text = sweep.csv_bytes(sweep.make_rows(grid, results, list(ids)), list(ids)).decode()
    rows = list(csv.DictReader(io.StringIO(text)))
    for r in rows:
        del r["wall_s"]
    return rows


# --------------------------------------------------------------------------- the design cache


def test_design_key_is_what_the_design_reads(lossy):
    """The grid varies links, policy and seed: the key ignores them; it follows every input of the design."""
    base = parse_experiment(lossy, "t")
    keys = {sweep_run.design_key(base, a) for a in base.agents}
    assert len(keys) == 2  # two agents, two designs
    for variant in (sweep.variant_data(lossy, loss=0.4, policy="zero", seed_offset=7),
                    sweep.variant_data(lossy, outage=10, policy="feedback")):
        exp = parse_experiment(variant, "t")
        assert [sweep_run.design_key(exp, a) for a in exp.agents] == [sweep_run.design_key(base, a)
                                                                      for a in base.agents]
    changes = {"w_bound": lambda d: d["agents"][0].update(w_bound=3.0),
               "x0": lambda d: d["agents"][0].update(x0=[-9.0, 6.0]),
               "mpc.Q": lambda d: d["mpc"].update(Q=2.0),
               "constraints": lambda d: d["constraints"]["u"].update(lo=[-50.0]),
               "steps": lambda d: d.update(steps=200),
               "epsilon": lambda d: d["adaptation"].update(epsilon=0.5),
               "Gamma": lambda d: d["adaptation"].update(Gamma=1.2),
               "model": lambda d: d["model"].update(B=[[0.0], [0.06]])}
    for name, change in changes.items():
        d = copy.deepcopy(lossy)
        change(d)
        exp = parse_experiment(d, "t")
        assert sweep_run.design_key(exp, exp.agents[0]) != sweep_run.design_key(base, base.agents[0]), name


def test_the_design_sees_only_its_inputs(lossy):
    """What the cache gives the design instead of the experiment: reading anything else raises."""
    exp = parse_experiment(lossy, "t")
    inputs = sweep_run.DesignInputs.of(exp)
    with pytest.raises(AttributeError):
        inputs.links  # noqa: B018 - the point is that it does not exist


@pytest.mark.timeout(300)
def test_designs_once_per_sweep_and_the_table_is_unchanged(lossy):
    """8 runs, 2 agents: 2 designs computed and 14 reused; the table is the one of the runs that design
    every time and publish their telemetry to nobody (the path before the cache and the telemetry skip)."""
    grid = _grid(lossy)
    tasks = list(grid.tasks.values())
    assert len(tasks) == 8
    sweep_run.DESIGNS.clear()
    new = sweep_exec.run_tasks(tasks, 1)
    assert (sweep_run.DESIGNS.computed, sweep_run.DESIGNS.reused, sweep_run.DESIGNS.uncacheable) == (2, 14, 0)
    old = sweep_exec.run_tasks(tasks, 1, reuse_designs=False, telemetry=True)
    assert sweep_run.DESIGNS.computed == 2  # the old path did not touch the cache
    assert _table(grid, new) == _table(grid, old)


def test_unobserved_telemetry_is_not_delivered(lossy):
    """The in-process bus of a sweep run drops what nobody subscribes to (the telemetry), and only that."""
    from cmda.harness.inproc import run_inproc

    exp = parse_experiment(sweep.variant_data(lossy, loss=0.3), "t")
    quiet = run_inproc(exp, "q", steps=STEPS)
    loud = run_inproc(exp, "l", steps=STEPS, unobserved=True)
    assert quiet.bus.unobserved > 0 and loud.bus.unobserved == 0
    assert loud.bus.delivered - quiet.bus.delivered == quiet.bus.unobserved
    for q, lo in zip(quiet.agents, loud.agents):  # the same closed loop
        qa, la = q.arrays(), lo.arrays()
        for k in ("x", "u", "K", "source", "received"):
            assert np.array_equal(qa[k], la[k]), k


# --------------------------------------------------------------------------- Dask


@pytest.fixture(scope="module")
def threaded_cluster():
    """A Dask cluster in this process (one worker thread) on loopback TCP, closed at the end."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                       host="127.0.0.1", dashboard_address=None)
    try:
        yield cluster
    finally:
        cluster.close(timeout=20)


@pytest.mark.timeout(300)
def test_dask_gives_the_local_table(lossy, threaded_cluster):
    grid = _grid(lossy)
    tasks = list(grid.tasks.values())
    local = sweep_exec.run_tasks(tasks, 1)
    dask = sweep_exec.run_tasks(tasks, 1, executor="dask", scheduler=threaded_cluster.scheduler_address)
    assert set(dask) == set(local) and _table(grid, dask) == _table(grid, local)


@pytest.mark.timeout(300)
def test_cli_dask_local_cluster_gives_the_local_table(tmp_path, capsys):
    """``cmda sweep --executor dask`` without a scheduler: a LocalCluster of worker processes, closed after."""
    pytest.importorskip("distributed")
    flags = ["--steps", str(STEPS), "--loss", "0.3", "--policy", "buffer,zero", "--seeds", "1", "--quiet"]
    assert cli.main(["sweep", str(LOSSY), *flags, "--jobs", "1", "--out", str(tmp_path / "local")]) == 0
    assert cli.main(["sweep", str(LOSSY), *flags, "--jobs", "1", "--executor", "dask",
                     "--out", str(tmp_path / "dask")]) == 0
    capsys.readouterr()

    def table(name: str) -> list[dict]:
        rows = list(csv.DictReader(io.StringIO((tmp_path / name / "sweep.csv").read_text())))
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]

    assert len(table("dask")) == 2 and table("dask") == table("local")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("address", ["unreachable", "nonsense", "foo://host:1"])
def test_a_bad_scheduler_is_one_line(monkeypatch, capsys, tmp_path, address):
    pytest.importorskip("distributed")
    from cmda.transport.base import free_port

    if address == "unreachable":
        address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    monkeypatch.setattr(sweep_exec, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "o"
    rc = cli.main(["sweep", str(LOSSY), "--loss", "0.1", "--seeds", "1", "--policy", "buffer", "--steps", "5",
                   "--executor", "dask", "--scheduler", address, "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip() and ln != "cmda: sweep: no result written"]
    assert len(lines) == 1 and lines[0].startswith(f"cmda: --scheduler {address}: cannot connect to a Dask "
                                                   f"scheduler (waited at most 1 s)"), err
    assert not out.exists() and not (tmp_path / "o.partial").exists()


def test_scheduler_needs_the_dask_executor(capsys, tmp_path):
    rc = cli.main(["sweep", str(LOSSY), "--scheduler", "tcp://127.0.0.1:8786", "--out", str(tmp_path / "o")])
    assert rc == 2 and "--scheduler: expected with --executor dask, got --executor local" in capsys.readouterr().err
