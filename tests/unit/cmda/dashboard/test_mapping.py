"""cmda.dashboard.mapping: telemetry -> column batches and presentation data, plain NumPy asserts (no rerun)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cmda.dashboard.mapping import (
    ColumnBatch,
    Document,
    Layout,
    LogLine,
    SeriesStyle,
    TelemetryMapper,
    entity_name,
)
from cmda.wire import codec
from cmda.wire import messages as msg

_FIX = Path(__file__).resolve().parents[3] / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", _FIX)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]

RUN = "map-run"
AGENTS = ["a1", "a2"]
STEPS = 100
DT = 0.01
AGENT_ENTITIES = ["x", "x_ref", "u_ref", "x_bounds", "x_r_bounds", "u_m", "u_a", "u", "u_bounds", "u_r_bounds",
                  "K", "neg_W", "weight_error", "V_a", "source", "saturated", "deadline_misses", "round_trip_ms"]
LINK_ENTITIES = ["loss_rate", "delay_ms", "dropped", "in_flight"]
COORD_ENTITIES = ["solve_ms", "step_ms", "failures"]


def _feed(mapper: TelemetryMapper, stream: list[tuple[str, bytes]]) -> list:
    out = []
    for _key, p in stream:
        assert mapper.add(codec.decode(p))
        out += mapper.drain()
    return out + mapper.drain(force=True)


def _batches(out: list) -> dict[str, list[ColumnBatch]]:
    by: dict[str, list[ColumnBatch]] = {}
    for b in out:
        if isinstance(b, ColumnBatch):
            by.setdefault(b.path, []).append(b)
    return by


@pytest.fixture(scope="module")
def mapped() -> list:
    return _feed(TelemetryMapper(RUN, flush_every=16), fixture.synthetic_stream(RUN, AGENTS, STEPS, dt=DT))


def test_importing_the_mapping_does_not_import_rerun() -> None:
    code = "import sys, cmda.dashboard.mapping; assert 'rerun' not in sys.modules, sorted(sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr


def test_every_entity_once_per_step(mapped: list) -> None:
    by = _batches(mapped)
    expected = list(range(STEPS))

    def steps(path: str) -> list[int]:
        return sorted(int(s) for b in by.get(path, []) for s in b.steps)

    for a in AGENTS:
        for e in AGENT_ENTITIES:
            assert steps(f"agents/{a}/{e}") == expected, e
        for d in ("up", "down"):
            for e in LINK_ENTITIES:
                assert steps(f"links/{a}/{d}/{e}") == expected, (d, e)
        for e in COORD_ENTITIES:
            assert steps(f"coordinator/{e}/{a}") == expected, e
    assert steps("coordinator/active_agents") == expected
    assert len(by) == len(AGENTS) * (len(AGENT_ENTITIES) + 2 * len(LINK_ENTITIES) + len(COORD_ENTITIES)) + 1
    lines = [o for o in mapped if isinstance(o, LogLine)]
    assert len(lines) == len(AGENTS) + 1


def test_batches_are_column_arrays_of_one_length(mapped: list) -> None:
    for b in mapped:
        if isinstance(b, ColumnBatch):
            n = len(b.steps)
            assert b.steps.dtype == np.int64 and b.values.dtype == np.float64 and len(b.values) == n
            assert b.sim_time is not None and b.sim_time.shape == (n,)  # dt is known from the AgentInfo
            assert n <= 16 or b.path == "coordinator/active_agents"


def test_vectors_are_vectors(mapped: list) -> None:
    by = _batches(mapped)
    widths = {p: {b.values.shape[1] for b in by[p]} for p in
              ("agents/a1/x", "agents/a1/K", "agents/a1/neg_W", "agents/a1/x_bounds", "agents/a1/u")}
    # x (2), K and -W (1x2 flattened), x bounds: only the finite ones (x0 min/max), u (1)
    assert widths == {"agents/a1/x": {2}, "agents/a1/K": {2}, "agents/a1/neg_W": {2},
                      "agents/a1/x_bounds": {2}, "agents/a1/u": {1}}
    assert all(b.values.ndim == 1 for b in by["agents/a1/V_a"])


def test_values_follow_the_telemetry(mapped: list) -> None:
    by = _batches(mapped)
    first = by["agents/a2/x"][0]
    tel = codec.decode(fixture.per_step(RUN, AGENTS, int(first.steps[0]), dt=DT)[4][1])
    assert isinstance(tel, msg.AgentTelemetry) and tel.header.sender == "a2"
    np.testing.assert_array_equal(first.values[0], tel.x)
    np.testing.assert_allclose(first.sim_time, first.steps * DT)
    bounds = np.concatenate([b.values for b in by["agents/a1/x_bounds"]])
    np.testing.assert_array_equal(bounds, np.tile([-2.0, 2.0], (STEPS, 1)))  # x1's bounds are infinite
    np.testing.assert_array_equal(np.concatenate([b.values for b in by["agents/a1/neg_W"]]),
                                  np.tile([0.8, -0.4], (STEPS, 1)))
    active = np.concatenate([b.values for b in by["coordinator/active_agents"]])
    np.testing.assert_array_equal(active, np.full(STEPS, len(AGENTS)))


def test_rows_before_the_info_go_without_bounds_and_without_sim_time() -> None:
    m = TelemetryMapper("late", flush_every=100)
    out = []
    for k in range(5):
        for _key, p in fixture.per_step("late", ["a1"], k, dt=DT):
            m.add(codec.decode(p))
    for _key, p in fixture.preamble("late", ["a1"], dt=DT):
        m.add(codec.decode(p))  # the info flushes a1's rows first (without bounds)
    out += m.drain()
    for k in range(5, 8):
        for _key, p in fixture.per_step("late", ["a1"], k, dt=DT):
            m.add(codec.decode(p))
    out += m.drain(force=True)
    by = _batches(out)
    assert [b.steps.tolist() for b in by["agents/a1/x"]] == [[0, 1, 2, 3, 4], [5, 6, 7]]
    assert [b.steps.tolist() for b in by["agents/a1/x_bounds"]] == [[5, 6, 7]]
    # the coordinator's rows were still buffered at the info: all get sim_time from its dt
    (solve,) = by["coordinator/solve_ms/a1"]
    np.testing.assert_allclose(solve.sim_time, np.arange(8) * DT)


def test_no_sim_time_without_any_agent_info() -> None:
    m = TelemetryMapper("r", flush_every=100)
    for _key, p in fixture.per_step("r", ["a1"], 0):
        m.add(codec.decode(p))
    by = _batches(m.drain(force=True))
    assert by["coordinator/solve_ms/a1"][0].sim_time is None
    assert by["links/a1/up/delay_ms"][0].sim_time is None
    assert by["agents/a1/x"][0].sim_time is not None  # the agent's own t


def test_flush_every_and_pending() -> None:
    m = TelemetryMapper("r", flush_every=3)
    per_step = [codec.decode(p) for _k, p in fixture.per_step("r", ["a1"], 0)]
    for k in range(2):
        for item in fixture.per_step("r", ["a1"], k):
            m.add(codec.decode(item[1]))
    assert not any(isinstance(o, ColumnBatch) for o in m.drain()) and m.pending == 2 * len(per_step)
    for _key, p in fixture.per_step("r", ["a1"], 2):
        m.add(codec.decode(p))
    ready = _batches(m.drain())
    assert {b.steps.tolist()[-1] for bs in ready.values() for b in bs} == {2}
    assert m.pending == 3 * len(per_step)  # rows sent by the threshold still count until a forced drain
    assert m.drain(force=True) == [] and m.pending == 0


def test_active_agents_is_one_row_per_new_step() -> None:
    m = TelemetryMapper("r", flush_every=1)
    for k in (0, 1, 1, 2):
        for a in ("a1", "a2"):
            hdr = msg.Header(msg.PROTOCOL_VERSION, "r", "coordinator", k, k, 0.0)
            m.add(msg.CoordinatorTelemetry(hdr, a, 1.0, 1.0, True, False, 0, 2))
    active = _batches(m.drain(force=True))["coordinator/active_agents"]
    assert [int(s) for b in active for s in b.steps] == [0, 1, 2]


def test_entity_names() -> None:
    assert entity_name("a1") == "a1" and entity_name("a-1_b") == "a-1_b"
    assert entity_name("a/b c") == "a_b_c" and entity_name("") == "_"
    assert entity_name("x" * 100) == "x" * 64
    m = TelemetryMapper("r", agent_ids=["ok", "../etc"])
    assert m.agents == ["___etc", "ok"]


def test_layout_on_each_new_agent_only() -> None:
    m = TelemetryMapper("r", agent_ids=["a1"])
    for k in range(2):
        for _key, p in fixture.per_step("r", ["a1", "a9"], k):
            m.add(codec.decode(p))
    layouts = [o for o in m.drain() if isinstance(o, Layout)]
    assert layouts == [Layout(("a1", "a9"))]


def test_styles_once_per_entity_as_plain_data(mapped: list) -> None:
    styles = [o for o in mapped if isinstance(o, SeriesStyle)]
    paths = [s.path for s in styles]
    assert len(paths) == len(set(paths))  # a single AgentInfo/DesignInfo per agent: each entity styled once
    by = {s.path: s for s in styles}
    x = by["agents/a1/x"]
    assert x.kind == "lines" and x.names == ["x0", "x1"] and x.widths == 2.0
    assert x.colors == [[31, 119, 180], [255, 127, 14]]
    assert by["agents/a1/x_bounds"].names == ["X: x0 min", "X: x0 max"]
    assert by["agents/a1/neg_W"].names == ["−W[0,0]", "−W[0,1]"]
    sat = by["agents/a1/saturated"]
    assert sat.kind == "points" and sat.markers == "cross" and sat.marker_sizes == 2.0
    assert by["links/a1/up/delay_ms"].colors == [[31, 119, 180]]
    assert by["links/a1/down/in_flight"].colors == [[255, 191, 134]]  # palette[1] half-way to white
    assert by["coordinator/solve_ms/a2"] == SeriesStyle("coordinator/solve_ms/a2", "lines", "a2", widths=1.5)
    assert all(s.path in {b.path for b in mapped if isinstance(b, ColumnBatch)} for s in styles)
    docs = [o for o in mapped if isinstance(o, Document)]
    assert [d.path for d in docs] == ["agents/a1/info", "agents/a2/info"]
    assert "dt=0.01 s" in docs[0].text


def test_event_levels() -> None:
    m = TelemetryMapper("r")
    hdr = msg.Header(msg.PROTOCOL_VERSION, "r", "c", 0, 7, 0.0)
    for level in ("info", "Warning", "ERROR", "debug"):
        m.add(msg.Event(hdr, level, "t"))
    assert m.drain() == [LogLine(7, "[c] t", lv) for lv in ("INFO", "WARN", "ERROR", "INFO")]


def test_other_runs_and_non_telemetry_are_not_taken() -> None:
    m = TelemetryMapper("mine")
    for _key, p in fixture.per_step("theirs", ["a1"], 0):
        assert not m.add(codec.decode(p))
    hdr = msg.Header(msg.PROTOCOL_VERSION, "mine", "a1", 0, 0, 0.0)
    assert not m.add(msg.Observation(hdr, np.zeros(2), np.zeros(1), -1, -1, np.zeros(1), -1, False))
    assert not m.add(object())
    assert m.samples == {} and m.agents == [] and m.drain(force=True) == []


def test_a_shape_change_raises_and_keeps_the_rows_before() -> None:
    m = TelemetryMapper("r", flush_every=100)
    tel = [codec.decode(p) for _k, p in fixture.per_step("r", ["a1"], 0)][0]
    m.add(tel)
    bad = msg.AgentTelemetry(**{**tel.__dict__, "x": np.zeros(3)})
    with pytest.raises(ValueError, match="shapes changed"):
        m.add(bad)
    assert m.samples == {"agent": 1}
    assert _batches(m.drain(force=True))["agents/a1/x"][0].values.shape == (1, 2)


def test_build_false_counts_and_tracks_but_outputs_nothing() -> None:
    m = TelemetryMapper(RUN, flush_every=4, agent_ids=["a7"], build=False)
    stream = fixture.synthetic_stream(RUN, AGENTS, 10)
    assert _feed(m, stream) == []
    assert m.agents == ["a1", "a2", "a7"]
    assert sum(m.samples.values()) == len(stream) and m.samples["agent"] == 20


def test_series_are_named_with_the_scenarios_names_and_units() -> None:
    from cmda.dashboard.blueprint import build_blueprint
    from cmda.scenario.experiment import Signal, Signals

    sig = Signals((Signal("phi", "roll angle", "deg"), Signal("p", "roll rate", "deg/s")),
                  (Signal("u", unit="deg/s^2"),), (Signal("phi", unit="rad"), Signal("p", unit="rad/s")))
    out = _feed(TelemetryMapper(RUN, flush_every=16, signals={"a1": sig}),
                fixture.synthetic_stream(RUN, AGENTS, 5, dt=DT))
    by = {s.path: s for s in out if isinstance(s, SeriesStyle)}
    assert by["agents/a1/x"].names == ["phi [deg]", "p [deg/s]"]
    assert by["agents/a1/x_ref"].names == ["x_ref: phi [deg]", "x_ref: p [deg/s]"]
    assert by["agents/a1/u"].names == ["u [deg/s^2]"] and by["agents/a1/u_m"].names == ["u_m: u [deg/s^2]"]
    assert by["agents/a1/K"].names == ["K[u, phi]", "K[u, p]"]
    assert by["agents/a1/neg_W"].names == ["−W[u, phi]", "−W[u, p]"]
    assert by["agents/a1/x_bounds"].names == ["X: phi min [deg]", "X: phi max [deg]"]
    assert by["agents/a2/x"].names == ["x0", "x1"] and by["agents/a2/K"].names == ["K0", "K1"]  # a2: not named
    assert by["agents/a1/x"].colors == by["agents/a2/x"].colors  # names change no colour
    titles = [v.name for tab in build_blueprint(AGENTS, {"a1": sig}).root_container.contents[:2]
              for v in tab.contents]
    assert "a1: state phi [deg], p [deg/s] vs x_ref and bounds X, X_r" in str(titles)
    assert "a1: controls u_m, u_a, u (u [deg/s^2]) vs U and U_r" in str(titles)
    assert "a2: state x vs x_ref and bounds X, X_r" in str(titles)  # as before names existed


def test_an_agents_status_becomes_lost_and_region_points() -> None:
    """AgentStatus (issue #20): one point of ``lost_s`` and ``region`` at the status's step, styled once."""
    mapper = TelemetryMapper(RUN)
    for step, lost, region in ((3, 0.0, 2), (40, 1.25, 0)):
        st = msg.AgentStatus(msg.Header(msg.PROTOCOL_VERSION, RUN, "a1", step, step, 0.0), 2, lost, "", True, region,
                             0, np.zeros(2), -1, -1, np.zeros((20, 1)), 0, 0)
        assert mapper.add(st)
    out = mapper.drain(force=True)
    by = {}
    for b in out:
        if isinstance(b, ColumnBatch):
            by.setdefault(b.path, []).append(b)
    assert [list(b.steps) for b in by["agents/a1/lost_s"]] == [[3], [40]]
    assert [float(b.values[0]) for b in by["agents/a1/lost_s"]] == [0.0, 1.25]
    assert [float(b.values[0]) for b in by["agents/a1/region"]] == [2.0, 0.0]
    styles = [s.path for s in out if isinstance(s, SeriesStyle)]
    assert styles.count("agents/a1/lost_s") == 1 and mapper.samples["status"] == 2


def test_an_agents_status_says_which_coordinator_it_follows() -> None:
    """Hot standbys (issue #26): ``agents/<a>/coordinator`` is 1, 2, ... in the order the incarnations appear."""
    mapper = TelemetryMapper(RUN)
    for sender, step, inc in (("a1", 3, "a" * 16), ("a2", 4, "a" * 16), ("a1", 104, "b" * 16), ("a2", 110, "")):
        assert mapper.add(msg.AgentStatus(msg.Header(msg.PROTOCOL_VERSION, RUN, sender, step, step, 0.0), 0, 0.0,
                                          inc, True, 2, 0, np.zeros(2), -1, -1, np.zeros((20, 1)), 0, 0))
    by = {}
    for b in mapper.drain(force=True):
        if isinstance(b, ColumnBatch):
            by.setdefault(b.path, []).append((int(b.steps[0]), float(b.values[0])))
    assert by["agents/a1/coordinator"] == [(3, 1.0), (104, 2.0)]
    assert by["agents/a2/coordinator"] == [(4, 1.0)]  # following none: no point
