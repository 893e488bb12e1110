"""The fleet view through cmda.dashboard.app: which view a dashboard picks, and what a fleet .rrd holds."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from cmda.dashboard.app import Dashboard
from cmda.dashboard.fleetmap import FLEET_THRESHOLD, HISTOGRAMS, METRICS

_FIX = Path(__file__).resolve().parents[3] / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", _FIX)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]


def _steps(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for c in RrdReader(path).store().stream():
        if not c.is_static and "step" in c.timeline_names:
            out.setdefault(c.entity_path, []).extend(c.to_record_batch().column("step").to_pylist())
    return out


def _names(path: Path) -> set[str]:
    names: set[str] = set()
    r = RrdReader(path)
    for bp in r.blueprints():
        for c in r.stream(store=bp):
            rb = c.to_record_batch()
            for col in rb.schema.names:
                if col.endswith(":display_name"):
                    for v in rb.column(col).to_pylist():
                        names.update(v if isinstance(v, list) else [v])
    return names


def _run(path: Path, agents: list[str], steps: int, **kw) -> Dashboard:
    with Dashboard("fl", mode="save", rrd_path=str(path), quiet=True, flush_every=32, **kw) as dash:
        for key, payload in fixture.synthetic_stream("fl", agents, steps):
            dash.handle(key, payload)
    return dash


@pytest.fixture(scope="module")
def fleet_rrd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Dashboard, list[str]]:
    agents = [f"a{i}" for i in range(1, 41)]
    path = tmp_path_factory.mktemp("fleet") / "fleet.rrd"
    return path, _run(path, agents, 40, view="fleet", focus=["a7"], focus_max=6), agents


@pytest.mark.timeout(120)
def test_a_fleet_recording_holds_every_fleet_entity_once_per_step(fleet_rrd) -> None:
    path, dash, agents = fleet_rrd
    steps = _steps(path)
    for m in METRICS:
        assert sorted(steps[f"/fleet/{m}"]) == list(range(40)), m
    assert sorted(steps["/fleet/agents"]) == sorted(steps["/fleet/deadline_misses_total"]) == list(range(40))
    for m in HISTOGRAMS:
        assert sorted(steps[f"/fleet/hist/{m}"]) == [0, 10, 20, 30], m
    assert sorted(steps["/fleet/worst"]) == [0, 10, 20, 30]
    assert dash.dropped == 0 and dash.samples["agent"] == 40 * len(agents)
    assert dash.agents == sorted(agents)


@pytest.mark.timeout(120)
def test_only_focused_agents_get_their_own_panels(fleet_rrd) -> None:
    path, dash, agents = fleet_rrd
    steps = _steps(path)
    focus = dash.fleet.focus
    assert "a7" in focus and len(focus) == 6
    assert sorted(steps["/agents/a7/x"]) == list(range(40))  # named: from the start
    detailed = {p.split("/")[2] for p in steps if p.startswith("/agents/") and p.endswith("/x")}
    assert detailed == focus
    assert {p.split("/")[2] for p in steps if p.startswith("/links/")} == focus
    assert {p.split("/")[3] for p in steps if p.startswith("/coordinator/solve_ms/")} == focus
    names = _names(path)
    assert "fleet" in names and "fleet: worst agents" in names and "agent a7" in names
    assert not {f"agent {a}" for a in agents if a not in focus} & names


@pytest.mark.timeout(120)
def test_small_runs_keep_the_per_agent_view(tmp_path: Path) -> None:
    agents = [f"a{i}" for i in range(1, FLEET_THRESHOLD + 1)]
    dash = _run(tmp_path / "small.rrd", agents, 5, agent_ids=agents)
    steps = _steps(tmp_path / "small.rrd")
    assert dash.fleet is None
    assert not any(p.startswith("/fleet") for p in steps)
    assert all(sorted(steps[f"/agents/{a}/x"]) == list(range(5)) for a in agents)
    assert "fleet" not in _names(tmp_path / "small.rrd")


@pytest.mark.timeout(120)
def test_auto_picks_the_fleet_view_from_the_known_agents_and_agents_forces_the_old_one(tmp_path: Path) -> None:
    agents = [f"a{i}" for i in range(1, FLEET_THRESHOLD + 2)]
    known = Dashboard("fl", mode="save", rrd_path=str(tmp_path / "k.rrd"), quiet=True, agent_ids=agents)
    forced = Dashboard("fl", mode="save", rrd_path=str(tmp_path / "f.rrd"), quiet=True, agent_ids=agents,
                       view="agents")
    known.close()
    forced.close()
    assert known.fleet is not None and forced.fleet is None
    assert "fleet" in _names(tmp_path / "k.rrd") and "fleet" not in _names(tmp_path / "f.rrd")
    with pytest.raises(ValueError, match="view"):
        Dashboard("fl", mode="none", view="swarm")


@pytest.mark.timeout(120)
def test_auto_switches_to_the_fleet_view_when_one_agent_too_many_appears(tmp_path: Path) -> None:
    agents = [f"a{i:02d}" for i in range(1, FLEET_THRESHOLD + 4)]
    dash = _run(tmp_path / "grow.rrd", agents, 12, focus_max=FLEET_THRESHOLD + 1)
    steps = _steps(tmp_path / "grow.rrd")
    # the first FLEET_THRESHOLD + 1 agents (in the order they appeared) keep their panels, the rest are aggregated
    assert dash.fleet is not None and dash.fleet.focus == set(agents[: FLEET_THRESHOLD + 1])
    assert sorted(steps["/fleet/weight_error"]) == list(range(12))
    assert f"/agents/{agents[-1]}/x" not in steps


def _values(path: Path, entity: str) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for c in RrdReader(path).store().stream():
        if c.entity_path == entity and not c.is_static:
            rb = c.to_record_batch()
            for s, v in zip(rb.column("step").to_pylist(), rb.column("Scalars:scalars").to_pylist(), strict=True):
                out[s] = v
    return out


@pytest.mark.timeout(120)
def test_peek_reads_the_header_of_rows_and_nothing_else() -> None:
    from cmda.dashboard import peek
    from cmda.wire import codec

    assert peek.USABLE
    items = fixture.per_step("fl", ["a3"], 42)
    got = [peek.peek(p, "fl") for _, p in items]
    assert got == [(peek.AGENT, "a3", 42, ""), (peek.COORDINATOR, "coordinator", 42, "a3"),
                   (peek.LINK, "coordinator", 42, "a3/up"), (peek.LINK, "coordinator", 42, "a3/down")]
    assert [peek.peek(p, "other") for _, p in items] == [None] * 4
    info = fixture.preamble("fl", ["a3"])[0][1]
    assert peek.peek(info, "fl") is None  # not a row
    whole = items[1][1]
    for bad in (b"", b"CM", whole[:20], whole[:55], b"XX" + whole[2:], whole[:3] + b"\x09" + whole[4:]):
        assert peek.peek(bad, "fl") is None, bad  # the header (and the agent string) must be whole
    assert codec.decode(whole).header.step == 42
    assert peek.peek(whole[:-3], "fl") == got[1]  # the body is not read: the dashboard compares sizes (below)


@pytest.mark.timeout(120)
def test_fleet_every_n_decodes_the_sampled_steps_only_and_gives_the_same_fleet_rows(tmp_path: Path) -> None:
    agents = [f"a{i}" for i in range(1, 31)]
    full = _run(tmp_path / "full.rrd", agents, 40, view="fleet", focus=["a2"], focus_max=1)
    every = _run(tmp_path / "every.rrd", agents, 40, view="fleet", focus=["a2"], focus_max=1, fleet_every=5)
    steps = _steps(tmp_path / "every.rrd")
    assert sorted(steps["/fleet/weight_error"]) == list(range(0, 40, 5))
    assert sorted(steps["/agents/a2/x"]) == list(range(40))  # a focused agent: every step
    assert every.sampled_out == 4 * 29 * 32 and every.dropped == 0  # 4 rows x 29 agents x 32 unsampled steps
    assert every.samples == full.samples and every.coverage.summary() == full.coverage.summary()
    # a truncated row of a step between two samples is not counted from its header: decoded, it is dropped
    with Dashboard("fl", mode="save", rrd_path=str(tmp_path / "bad.rrd"), quiet=True, view="fleet",
                   fleet_every=5) as bad:
        for key, payload in fixture.synthetic_stream("fl", agents, 3):
            bad.handle(key, payload)
        key, payload = fixture.per_step("fl", agents, 3)[0]
        bad.handle(key, payload[:-3])
    assert bad.dropped == 1 and bad.sampled_out == 4 * len(agents) * 2  # steps 1 and 2, not the truncated one
    for m in METRICS:
        a, b = _values(tmp_path / "full.rrd", f"/fleet/{m}"), _values(tmp_path / "every.rrd", f"/fleet/{m}")
        assert {k: a[k] for k in b} == b, m  # the sampled steps' rows are those of the full stream


def test_a_coupled_run_shows_each_coupling_constraints_slack(tmp_path):
    """Issue #27: with couplings the dashboard opens the fleet view (even for few agents) and logs each
    coupling constraint's least true slack from the agents' reported x and u."""
    import numpy as np

    from cmda.dashboard.fleetmap import coupling_slack
    from cmda.scenario.experiment import Coupling

    agents = ["a1", "a2", "a3"]
    sep = Coupling("apart", "separation", tuple(agents), C=np.eye(2), d_min=0.1, pairs=((0, 1), (0, 2), (1, 2)))
    budget = Coupling("budget", "input_budget", tuple(agents), total=2.0)
    cost = Coupling("flock", "consensus", tuple(agents), C=np.eye(2), weight=1.0, pairs=((0, 1),))
    dash = _run(tmp_path / "c.rrd", agents, 40, couplings=(sep, budget, cost))
    assert dash.fleet is not None
    steps = _steps(tmp_path / "c.rrd")
    assert "/fleet/coupling/apart" in steps and "/fleet/coupling/budget" in steps
    assert "/fleet/coupling/flock" not in steps  # a cost has no slack
    assert "fleet: coupling slack (least true slack per coupling; < 0: broken)" in _names(tmp_path / "c.rrd")
    xu = {"a1": (np.array([0.0, 0.0]), np.array([0.5])), "a2": (np.array([0.3, 0.4]), np.array([-1.0])),
          "a3": (np.array([3.0, 4.0]), np.array([0.25]))}
    assert coupling_slack(sep, xu) == pytest.approx(0.5 - 0.1)
    assert coupling_slack(budget, xu) == pytest.approx(2.0 - 1.75)
    assert np.isnan(coupling_slack(sep, {"a1": xu["a1"]}))  # until every agent has reported
