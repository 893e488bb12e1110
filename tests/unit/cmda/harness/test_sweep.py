"""Tests for cmda.sweep: grid construction, CSV/summary, flag errors, and a tiny real sweep."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from cmda import cli
from cmda.commands import sweep as sweep_cmd
from cmda.harness import sweep, sweep_run
from cmda.scenario.load import parse_experiment
from netem.config import LinkConfig
from netem.link import Link

ROOT = Path(__file__).resolve().parents[4]
LOSSY = ROOT / "scenarios" / "wingrock_lossy.yaml"
PLAIN = ROOT / "scenarios" / "wingrock.yaml"


@pytest.fixture(scope="module")
def lossy() -> dict:
    return yaml.safe_load(LOSSY.read_text())


POLICY_NAMES = "buffer, buffer-open, feedback, hold, zero"


@pytest.fixture(scope="module")
def plain() -> dict:
    return yaml.safe_load(PLAIN.read_text())


# --------------------------------------------------------------------------- grid construction


@pytest.mark.parametrize("policy, runtime", [
    ("buffer", {"plan_buffer": True, "fallback": "hold", "plan_feedback": True}),
    ("buffer-open", {"plan_buffer": True, "fallback": "hold", "plan_feedback": False}),
    ("feedback", {"plan_buffer": True, "fallback": "feedback", "plan_feedback": True}),
    ("hold", {"plan_buffer": False, "fallback": "hold", "plan_feedback": True}),
    ("zero", {"plan_buffer": False, "fallback": "zero", "plan_feedback": True}),
])
def test_policy_runtime_mapping(lossy, policy, runtime):
    d = sweep.variant_data(lossy, policy=policy)
    for k, v in runtime.items():
        assert d["runtime"][k] == v
    assert d["runtime"]["deadline"] == lossy["runtime"]["deadline"]  # the rest of runtime is kept
    exp = parse_experiment(d, "t")
    assert (exp.runtime.plan_buffer, exp.runtime.fallback, exp.runtime.plan_feedback) == tuple(runtime.values())


def test_unknown_policy_is_rejected(lossy):
    with pytest.raises(ValueError, match="expected a policy"):
        sweep.variant_data(lossy, policy="foo")


@pytest.mark.parametrize("p, L, model", [
    (0.0, 1, {"model": "none"}),
    (0.0, 4, {"model": "none"}),
    (0.3, 1, {"model": "bernoulli", "p": 0.3}),
    (0.2, 4, {"model": "burst", "rate": 0.2, "mean_burst": 4.0}),
])
def test_loss_models(lossy, p, L, model):
    assert sweep.loss_model(p, L) == model
    d = sweep.variant_data(lossy, loss=p, burst=L)
    for direction in ("up", "down"):
        link = d["links"]["default"][direction]
        assert link["clock"] == "step"
        assert link["loss"] == model
        assert link["delay"] == lossy["links"]["default"][direction]["delay"]  # the scenario's delay is kept
        assert "outages" not in link
    parse_experiment(d, "t")


def test_links_are_added_to_a_scenario_without_links(plain):
    assert "links" not in plain
    d = sweep.variant_data(plain, loss=0.1)
    assert d["links"] == {"default": {dr: {"clock": "step", "loss": {"model": "bernoulli", "p": 0.1}}
                                      for dr in ("up", "down")}}
    assert "links" not in plain  # the input is not modified
    assert parse_experiment(d, "t").has_links


def test_agent_overrides_and_other_impairments_are_dropped(lossy):
    data = json.loads(json.dumps(lossy))
    data["links"]["default"]["up"]["duplicate"] = 0.1
    data["links"]["agents"] = {"a1": {"up": {"loss": {"model": "bernoulli", "p": 0.9}}}}
    d = sweep.variant_data(data, loss=0.2)
    assert set(d["links"]) == {"default"}
    assert set(d["links"]["default"]["up"]) == {"clock", "loss", "delay"}


def test_seed_offset(lossy):
    assert [sweep.variant_data(lossy, seed_offset=k)["seed"] for k in range(3)] == [1, 2, 3]


@pytest.mark.parametrize("L", [1, 5, 19, 40])
def test_outage_blacks_out_exactly_L_steps_on_both_links(lossy, L):
    d = sweep.variant_data(lossy, outage=L)
    dt = lossy["dt"]
    for direction in ("up", "down"):
        link = d["links"]["default"][direction]
        assert link["loss"] == {"model": "none"}
        assert link["outages"] == [{"start": (sweep.OUTAGE_START_STEP - 0.5) * dt, "duration": L * dt}]
    # observations are sent at k dt, commands up to dt/2 later: steps 20 .. 19 + L are lost either way
    for offset in (0.0, 0.2 * dt, 0.45 * dt):
        cfg = LinkConfig.model_validate({"clock": "step", "outages": d["links"]["default"]["up"]["outages"]})
        link = Link(cfg, 0, "a/up")
        for k in range(100):
            link.send(b"x", k * dt + offset, size=1, step=k)
        lost = [r.step for r in link.trace if r.fate == "dropped"]
        assert lost == list(range(20, 20 + L)), (offset, lost)


def test_no_outage_for_zero_length(lossy):
    d = sweep.variant_data(lossy, outage=0)
    assert "outages" not in d["links"]["default"]["up"]
    assert d == sweep.variant_data(lossy, loss=0.0)


def test_build_grid_counts_and_shares_identical_variants(lossy):
    g = sweep.build_grid(lossy, losses=[0.0, 0.2, 0.4], bursts=[1, 2, 4], burst_loss=0.2, outages=[0, 10],
                         policies=["buffer", "zero"], seeds=3, modes=["adaptive", "baseline"])
    per = 2 * 2 * 3  # policies x modes x seeds
    assert len(g.points) == (3 + 3 + 2) * per
    # burst L = 1 at 0.2 is the loss sweep's 0.2; outage 0 is the loss sweep's 0
    assert len(g.tasks) == (3 + 2 + 1) * per
    by_sweep = {s: [p for p in g.points if p.sweep == s] for s in ("loss", "burst", "outage")}
    assert {p.loss for p in by_sweep["burst"]} == {0.2}
    assert {p.burst for p in by_sweep["loss"]} == {1.0}
    assert {p.loss for p in by_sweep["outage"]} == {0.0}
    assert sorted({p.seed for p in g.points}) == [1, 2, 3]
    for t in g.tasks.values():
        parse_experiment(t.data, "t")
        assert t.adapt == (json.loads(t.key)["mode"] == "adaptive")


def test_tasks_are_picklable(lossy):
    import pickle

    g = sweep.build_grid(lossy, losses=[0.1], policies=["buffer"], seeds=1)
    t = next(iter(g.tasks.values()))
    assert pickle.loads(pickle.dumps(t)) == t


# --------------------------------------------------------------------------- CSV, summary


def _row(**kw):
    base = {"sweep": "outage", "loss": 0.0, "burst": 1.0, "outage": 0, "policy": "buffer", "mode": "adaptive",
            "seed": 1, "cost": 1.0, "state_cost": 0.1, "tracking_iae": 0.1, "tail_rms": 0.0, "final_error": 0.0,
            "final_error_ratio": 0.0, "max_state_violation": 0.0, "max_input_violation": 0.0, "within_x": True,
            "converged": True, "commands_missed": 0, "observations_missed": 0, "plan_steps": 0, "fallback_steps": 0,
            "mpc_failures": 0, "loss_up": 0.0, "loss_down": 0.0, "wall_s": 1.0, "cost_a1": 0.5, "cost_a2": 0.5}
    base.update(kw)
    return base


def test_csv_columns():
    cols = sweep.columns(["a1", "a2"])
    for c in ("loss", "burst", "outage", "policy", "mode", "seed", "cost", "cost_a1", "cost_a2", "tail_rms",
              "max_state_violation", "max_input_violation", "commands_missed", "observations_missed",
              "plan_steps", "fallback_steps", "loss_up", "loss_down"):
        assert c in cols
    rows = [_row(), _row(seed=2, cost=0.1 + 0.2)]
    text = sweep.csv_bytes(rows, ["a1", "a2"]).decode()
    back = list(csv.DictReader(io.StringIO(text)))
    assert list(back[0]) == cols
    assert float(back[1]["cost"]) == 0.1 + 0.2  # repr: floats round-trip exactly


def test_longest_outage_survived():
    rows = [_row(outage=L, seed=s, policy=p, within_x=ok, converged=True)
            for p, bad in (("buffer", set()), ("hold", {20}), ("zero", {0, 5, 20}))
            for L in (0, 5, 20) for s, ok in ((1, True), (2, L not in bad))]
    assert sweep.longest_outage_survived(rows) == {"buffer": 20, "hold": 5, "zero": None}
    rows.append(_row(outage=40, policy="buffer", converged=False))
    assert sweep.longest_outage_survived(rows)["buffer"] == 20
    assert sweep.longest_outage_survived(rows, "baseline") == {}


def test_aggregate_quartiles():
    rows = [_row(sweep="loss", loss=0.1, seed=s, cost=float(s)) for s in range(1, 6)]
    (g,) = sweep.aggregate(rows, "loss")
    assert (g["cost_median"], g["cost_q25"], g["cost_q75"], g["seeds"]) == (3.0, 2.0, 4.0, 5)
    assert (g["seeds_within_x"], g["seeds_converged"], g["burst"]) == (5, 5, 1.0)


# --------------------------------------------------------------------------- flags


@pytest.mark.parametrize("flags, message", [
    (["--loss", "1.5"], "cmda: --loss: expected loss probabilities in [0, 1], got 1.5"),
    (["--loss", "0,x"], "cmda: --loss: expected loss probabilities in [0, 1], got 'x'"),
    (["--loss", "0,,1"], "cmda: --loss: expected a comma-separated list, got '0,,1'"),
    (["--policy", "foo"], f"cmda: --policy: expected a comma-separated subset of {POLICY_NAMES}, got 'foo'"),
    (["--policy", "buffer,foo"], f"cmda: --policy: expected a comma-separated subset of {POLICY_NAMES}, got 'foo'"),
    (["--seeds", "0"], "cmda: --seeds: expected an integer >= 1, got 0"),
    (["--seeds", "two"], "cmda: --seeds: expected an integer >= 1, got 'two'"),
    (["--jobs", "0"], "cmda: --jobs: expected an integer >= 1, got 0"),
    (["--burst", "0.5"], "cmda: --burst: expected mean burst lengths >= 1 (messages), got 0.5"),
    (["--burst-loss", "1"], "cmda: --burst-loss: expected a loss rate in (0, 1), got 1"),
    (["--outage", "-1"], "cmda: --outage: expected outage lengths in steps (integers >= 0), got -1"),
    (["--outage", "2.5"], "cmda: --outage: expected outage lengths in steps (integers >= 0), got '2.5'"),
    (["--steps", "0"], "cmda: --steps: expected >= 1, got 0"),
])
def test_flag_errors_are_one_line(capsys, tmp_path, flags, message):
    rc = cli.main(["sweep", str(LOSSY), "--out", str(tmp_path / "o"), "--quiet", *flags])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip() == message
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_burst_rate_must_fit_a_gilbert_chain(capsys, tmp_path):
    rc = cli.main(["sweep", str(LOSSY), "--burst", "2", "--burst-loss", "0.7", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("cmda: --burst: expected rate / (L (1 - rate)) <= 1") and "\n" not in err


def test_existing_nonempty_out_is_refused(capsys, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    rc = cli.main(["sweep", str(LOSSY), "--loss", "0", "--seeds", "1", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("cmda: --out: expected a new or empty directory, got existing")
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_missing_scenario(capsys, tmp_path):
    rc = cli.main(["sweep", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "expected a scenario file" in capsys.readouterr().err


def test_parse_flags_defaults():
    ap, mod = cli.command_parser("sweep")
    assert mod is sweep_cmd
    args = ap.parse_args(["x.yaml"])
    f = sweep_cmd.parse_flags(args)
    assert f["losses"] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert f["policies"] == ["buffer", "hold", "zero"]
    assert (f["seeds"], f["bursts"], f["outages"], f["modes"], f["burst_loss"]) == (20, [], [], ["adaptive"], 0.2)
    assert f["jobs"] >= 1 and (f["executor"], f["scheduler"]) == ("local", None)
    f = sweep_cmd.parse_flags(ap.parse_args(["x.yaml", "--loss", "none", "--outage", "10,0,10", "--compare"]))
    assert (f["losses"], f["outages"], f["modes"]) == ([], [0, 10], ["adaptive", "baseline"])


def test_a_failed_run_leaves_no_result(monkeypatch, capsys, tmp_path):
    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(sweep_run, "run_metrics", boom)
    out = tmp_path / "o"
    rc = cli.main(["sweep", str(LOSSY), "--loss", "0.1", "--seeds", "1", "--policy", "buffer", "--jobs", "1",
                   "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "run failed (seed 1, adaptive" in err and "RuntimeError: solver exploded" in err
    assert not out.exists() and not (tmp_path / "o.partial").exists()


# --------------------------------------------------------------------------- a tiny real sweep


@pytest.mark.timeout(240)
def test_tiny_real_sweep(tmp_path, capsys, lossy):
    out = tmp_path / "sweep"
    rc = cli.main(["sweep", str(LOSSY), "--steps", "60", "--seeds", "2", "--loss", "0,0.3", "--burst", "4",
                   "--outage", "5", "--policy", "buffer,zero", "--jobs", "2", "--quiet", "--out", str(out)])
    so = capsys.readouterr().out
    assert rc == 0, so
    assert {p.name for p in out.iterdir()} == {"cost_vs_burst.png", "cost_vs_loss.png", "outage.png", "sweep.csv",
                                               "summary.json"}
    assert not (tmp_path / "sweep.partial").exists()
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(io.StringIO((out / "sweep.csv").read_text())))
    assert list(rows[0]) == sweep.columns(["a1", "a2"])
    assert len(rows) == (2 + 1 + 1) * 2 * 2  # (loss values + burst + outage) x policies x seeds
    assert {(r["sweep"], r["loss"]) for r in rows} == {("loss", "0.0"), ("loss", "0.3"), ("burst", "0.2"),
                                                       ("outage", "0.0")}
    for r in rows:
        assert float(r["cost"]) == pytest.approx(float(r["cost_a1"]) + float(r["cost_a2"]), rel=1e-12)
        assert int(r["commands_missed"]) == int(r["plan_steps"]) + int(r["fallback_steps"])
        if r["sweep"] == "loss" and r["loss"] == "0.0":
            assert float(r["loss_up"]) == float(r["loss_down"]) == 0.0
        if r["sweep"] == "outage":
            assert int(r["commands_missed"]) >= 2 * 5  # both agents, the whole blackout
    # paired seeds: the same loss pattern for both policies
    lost = {(r["policy"], r["seed"]): (r["loss_up"], r["loss_down"]) for r in rows if r["loss"] == "0.3"}
    assert lost[("buffer", "1")] == lost[("zero", "1")] and lost[("buffer", "2")] == lost[("zero", "2")]
    s = json.loads((out / "summary.json").read_text())
    assert s["grid"]["seeds"] == 2 and s["steps"] == 60 and s["runs"] == len(rows) == 16
    assert s["distinct_runs"] == 16 and {"loss", "burst", "outage"} <= set(s)
    assert set(s["longest_outage_survived"]) == {"buffer", "zero"}
    assert "final_error < 0.1 * ||x0 - x_e||" in s["survival_criterion"]
    assert "outputs in" in so and "median cost, loss" in so
    # the worker processes give what an in-process run gives (deterministic per seed)
    d = sweep.variant_data(lossy, loss=0.3, policy="zero", seed_offset=1)
    here = sweep_run.run_metrics(d, steps=60)
    row = next(r for r in rows if r["sweep"] == "loss" and r["loss"] == "0.3" and r["policy"] == "zero"
               and r["seed"] == "2")
    assert float(row["cost"]) == here["cost"]
    assert np.isclose(float(row["loss_up"]), here["loss_up"], rtol=0, atol=0)
