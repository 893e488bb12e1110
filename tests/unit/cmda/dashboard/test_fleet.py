"""cmda.dashboard.fleet and fleetmap: the fleet view's statistics and entities, NumPy asserts (no rerun)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cmda.dashboard.fleet import FleetAggregator, histogram
from cmda.dashboard.fleetmap import HISTOGRAMS, METRICS, Bars, FleetMapper, Focus, Texts
from cmda.dashboard.mapping import ColumnBatch, SeriesStyle
from cmda.wire import codec

_FIX = Path(__file__).resolve().parents[3] / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", _FIX)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]


def test_tick_gives_count_p50_p90_max_over_the_finite_latest_values() -> None:
    agg = FleetAggregator(("e",), hist_every=1, worst_k=3)
    ids = [f"a{i}" for i in range(101)]
    agg.observe("e", ids, np.arange(101.0))
    agg.observe("e", "a0", np.nan)        # no value this step: left out
    agg.observe("e", "a100", 500.0)       # the latest value counts, not the first
    t = agg.tick(7)
    n, p50, p90, mx = t.stats["e"]
    good = np.r_[np.arange(1.0, 100.0), 500.0]
    assert (t.step, t.agents, n) == (7, 101, 100)
    assert (p50, p90, mx) == (np.percentile(good, 50), np.percentile(good, 90), 500.0)
    assert t.sums["e"] == good.sum()
    assert t.worst["e"] == [("a100", 500.0), ("a99", 99.0), ("a98", 98.0)]
    assert t.hist["e"].counts.sum() == 100


def test_vectors_by_column_index_equal_one_agent_at_a_time() -> None:
    rng = np.random.default_rng(1)
    vals = rng.standard_normal(40) ** 2
    ids = [f"b{i}" for i in range(40)]
    one, vec = FleetAggregator(("m",)), FleetAggregator(("m",))
    for a, v in zip(ids, vals, strict=True):
        one.observe("m", a, v)
    vec.observe("m", vec.index(ids), vals)  # one message per tick for all agents
    assert one.tick(0).stats == vec.tick(0).stats
    assert one.agents == vec.agents == ids


def test_no_value_yet_gives_nan_statistics_and_no_histogram() -> None:
    agg = FleetAggregator(("m",), hist_every=1)
    agg.index(["a1", "a2"])
    t = agg.tick(0)
    assert t.stats["m"][0] == 0 and all(np.isnan(t.stats["m"][1:]))
    assert t.hist == {} and t.worst == {}


def test_histogram_and_worst_only_every_hist_every_ticks() -> None:
    agg = FleetAggregator(("m",), hist_every=5)
    agg.observe("m", ["a", "b"], np.array([1.0, 2.0]))
    full = [bool(agg.tick(k).hist) for k in range(12)]
    assert full == [k % 5 == 0 for k in range(12)]


def test_histogram_bins_cover_zero_to_the_max() -> None:
    h = histogram(np.array([0.0, 0.5, 1.0, 4.0]), 4)
    assert h.edges.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert h.counts.tolist() == [2, 1, 0, 1]
    same = histogram(np.array([3.0, 3.0]), 2)
    assert same.counts.sum() == 2


def _mapped(agents: list[str], steps: int, **kw) -> tuple[FleetMapper, list]:
    fm = FleetMapper("r", **kw)
    out: list = []
    for _key, payload in fixture.synthetic_stream("r", agents, steps):
        fm.add(codec.decode(payload))
        out += fm.drain()
    fm.finish()
    return fm, out + fm.drain(force=True)


def test_one_fleet_row_per_step_per_metric_from_per_agent_messages() -> None:
    agents = [f"a{i}" for i in range(1, 21)]
    _, out = _mapped(agents, 50, flush_every=16, hist_every=10)
    rows: dict[str, list[int]] = {}
    for b in out:
        if isinstance(b, ColumnBatch):
            rows.setdefault(b.path, []).extend(b.steps.tolist())
            assert b.values.shape[0] == len(b.steps)
    for m in METRICS:
        assert rows[f"fleet/{m}"] == list(range(50)), m
    assert rows["fleet/agents"] == list(range(50))
    bars = [b for b in out if isinstance(b, Bars)]
    assert sorted({b.path for b in bars}) == sorted(f"fleet/hist/{m}" for m in HISTOGRAMS)
    assert sorted({b.step for b in bars}) == [0, 10, 20, 30, 40]
    texts = [t for t in out if isinstance(t, Texts)]
    assert sum(len(t.texts) for t in texts) == 5 and "Worst agents at step 40 (20 agents)" in texts[-1].texts[-1]
    assert {s.path for s in out if isinstance(s, SeriesStyle)} >= {f"fleet/{m}" for m in METRICS}


def test_fleet_values_follow_the_telemetry() -> None:
    """Closing step k happens at the first message of step k+1: every agent has reported k by then."""
    agents = [f"a{i}" for i in range(1, 11)]
    stream = fixture.synthetic_stream("r", agents, 30)
    fm = FleetMapper("r", flush_every=1000)
    for _key, payload in stream:
        fm.add(codec.decode(payload))
    fm.finish()
    batches = {b.path: b for b in fm.drain(force=True) if isinstance(b, ColumnBatch)}
    k = 17
    tels = [codec.decode(p) for _, p in fixture.per_step("r", agents, k)]
    w = np.array([t.weight_error for t in tels if type(t).__name__ == "AgentTelemetry"])
    track = np.array([np.linalg.norm(t.x - t.x_ref) for t in tels if type(t).__name__ == "AgentTelemetry"])
    loss = [t.loss_rate for t in tels if type(t).__name__ == "LinkTelemetry"]
    np.testing.assert_allclose(batches["fleet/weight_error"].values[k],
                               [np.percentile(w, 50), np.percentile(w, 90), w.max()])
    np.testing.assert_allclose(batches["fleet/tracking_error"].values[k],
                               [np.percentile(track, 50), np.percentile(track, 90), track.max()])
    assert batches["fleet/link_loss"].values[k][2] == max(loss)
    assert batches["fleet/agents"].values[k].tolist() == [10.0, 10.0]
    assert batches["fleet/weight_error"].sim_time[k] == pytest.approx(k * 0.01)


def test_focus_is_the_named_agents_plus_the_worst_within_focus_max() -> None:
    agents = [f"a{i}" for i in range(1, 31)]

    def top3(k: int) -> list[str]:  # the three worst tracking errors at step k, from the telemetry itself
        tels = [m for m in (codec.decode(p) for _, p in fixture.per_step("r", agents, k)) if hasattr(m, "x_ref")]
        err = {t.header.sender: float(np.linalg.norm(t.x - t.x_ref)) for t in tels}
        return sorted(err, key=lambda a: -err[a])[:3]

    fm, out = _mapped(agents, 60, focus=["a5"], focus_worst=3, focus_max=30, hist_every=10)
    expected = {"a5"}.union(*(top3(k) for k in range(0, 60, 10)))
    assert fm.focus == expected and len(expected) < len(agents)
    focus = [f.agents for f in out if isinstance(f, Focus)]
    assert focus[0] == tuple(sorted({"a5", *top3(0)})) and focus[-1] == tuple(sorted(expected))
    capped, _ = _mapped(agents, 60, focus=["a5"], focus_worst=3, focus_max=3)
    assert capped.focus == {"a5", *top3(0)[:2]}
    assert fm.detailed("a5") and not all(fm.detailed(a) for a in agents)
    none, _ = _mapped(agents, 30, focus_max=0)
    assert none.focus == set()


def test_other_runs_and_non_fleet_messages_are_not_taken() -> None:
    fm = FleetMapper("mine")
    other = [codec.decode(p) for _, p in fixture.per_step("theirs", ["a1"], 0)]
    assert not any(fm.add(m) for m in other)
    assert fm.drain(force=True) == []


def test_importing_the_fleet_modules_does_not_import_rerun() -> None:
    code = "import sys, cmda.dashboard.fleetmap, cmda.dashboard.fleet; print('rerun' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"
