"""cmda.dashboard.app: synthetic telemetry -> one .rrd that the real rerun binary verifies."""

from __future__ import annotations

import importlib.util
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from cmda.dashboard.app import Dashboard, run_dashboard
from cmda.dashboard.sinks import NullRecording, RerunRecording, real_rerun_binary
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import codec, keys
from cmda.wire import messages as msg

_FIX = Path(__file__).resolve().parents[3] / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", _FIX)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]

RUN = "unit-run"
AGENTS = ["a1", "a2"]
STEPS = 100
AGENT_ENTITIES = ["x", "x_ref", "u_ref", "x_bounds", "x_r_bounds", "u_m", "u_a", "u", "u_bounds", "u_r_bounds",
                  "K", "neg_W", "weight_error", "V_a", "source", "saturated", "deadline_misses", "round_trip_ms"]
LINK_ENTITIES = ["loss_rate", "delay_ms", "dropped", "in_flight"]
COORD_ENTITIES = ["solve_ms", "step_ms", "failures"]


def _garbage(valid: bytes) -> list[bytes]:
    return [b"", b"garbage", b"CM", b"CM\xff" + b"\0" * 40, valid[:-3], valid + b"\0", b"XX" + valid[2:],
            bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8))]


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([real_rerun_binary(), "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=60)


def _temporal_steps(path: Path) -> dict[str, list[int]]:
    """entity path -> every ``step`` index value of its temporal rows (all chunks)."""
    out: dict[str, list[int]] = {}
    for c in RrdReader(path).stream():
        if c.is_static or "step" not in c.timeline_names:
            continue
        out.setdefault(c.entity_path, []).extend(c.to_record_batch().column("step").to_pylist())
    return out


def _blueprint_names(path: Path) -> list[set[str]]:
    """The display names (tabs, views) of every blueprint store in the file."""
    stores = []
    r = RrdReader(path)
    for bp in r.blueprints():
        names: set[str] = set()
        for c in r.stream(store=bp):
            rb = c.to_record_batch()
            for col in rb.schema.names:
                if col.endswith(":display_name"):
                    for v in rb.column(col).to_pylist():
                        names.update(v if isinstance(v, list) else [v])
        stores.append(names)
    return stores


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Dashboard, int]:
    path = tmp_path_factory.mktemp("dash") / "run.rrd"
    stream = fixture.synthetic_stream(RUN, AGENTS, STEPS)
    bad = _garbage(stream[-1][1])
    dash = Dashboard(RUN, mode="save", rrd_path=str(path), quiet=True, flush_every=16)
    for i, (key, payload) in enumerate(stream):
        dash.handle(key, payload)
        if i % 97 == 0 and bad:
            dash.handle(keys.telemetry(RUN, "agent", "a1"), bad.pop())
    for b in bad:
        dash.handle("cmda/x/tel/agent/a1", b)
    dash.close()
    return path, dash, len(stream)


@pytest.mark.timeout(60)
def test_rrd_verifies_with_the_real_rerun_binary(saved: tuple[Path, Dashboard, int]) -> None:
    path, _, _ = saved
    res = _verify(path)
    assert res.returncode == 0, res.stderr
    assert "verified without error" in res.stderr + res.stdout


@pytest.mark.timeout(60)
def test_garbage_is_counted_not_raised(saved: tuple[Path, Dashboard, int]) -> None:
    _, dash, n = saved
    assert dash.dropped == len(_garbage(b"CM" + b"\0" * 50))
    assert dash.received == n + dash.dropped
    assert dash.ignored == 0
    assert dash.samples["agent"] == len(AGENTS) * STEPS
    assert dash.samples["link"] == 2 * len(AGENTS) * STEPS
    assert dash.agents == AGENTS


@pytest.mark.timeout(60)
def test_one_recording_with_every_entity_once_per_step(saved: tuple[Path, Dashboard, int]) -> None:
    path, _, _ = saved
    r = RrdReader(path)
    recs = r.recordings()
    assert [(e.application_id, e.recording_id) for e in recs] == [("cmda", RUN)]
    steps = _temporal_steps(path)
    expected = list(range(STEPS))
    for a in AGENTS:
        for e in AGENT_ENTITIES:
            assert sorted(steps.get(f"/agents/{a}/{e}", [])) == expected, f"/agents/{a}/{e}"
        for d in ("up", "down"):
            for e in LINK_ENTITIES:
                assert sorted(steps.get(f"/links/{a}/{d}/{e}", [])) == expected, f"/links/{a}/{d}/{e}"
        for e in COORD_ENTITIES:
            assert sorted(steps.get(f"/coordinator/{e}/{a}", [])) == expected, f"/coordinator/{e}/{a}"
    assert sorted(steps["/coordinator/active_agents"]) == expected
    assert len(steps["/events"]) == len(AGENTS) + 1


@pytest.mark.timeout(60)
def test_vectors_are_logged_as_vectors(saved: tuple[Path, Dashboard, int]) -> None:
    path, _, _ = saved
    widths = {}
    for c in RrdReader(path).stream():
        if not c.is_static and c.entity_path in ("/agents/a1/x", "/agents/a1/K", "/agents/a1/x_bounds",
                                                 "/agents/a1/neg_W", "/agents/a1/u"):
            col = c.to_record_batch().column("Scalars:scalars").to_pylist()
            widths[c.entity_path] = {len(v) for v in col}
    # x (2), K and -W (1x2 flattened), x bounds: only the finite ones (x0 min/max), u (1)
    assert widths == {"/agents/a1/x": {2}, "/agents/a1/K": {2}, "/agents/a1/neg_W": {2},
                      "/agents/a1/x_bounds": {2}, "/agents/a1/u": {1}}


@pytest.mark.timeout(60)
def test_blueprint_is_saved_in_the_file(saved: tuple[Path, Dashboard, int]) -> None:
    path, dash, _ = saved
    stores = _blueprint_names(path)
    assert len(stores) == dash.blueprints_sent == 1 + len(AGENTS)  # initial + one per new agent
    # RrdReader lists blueprint stores in no particular order: take the one with every agent
    last = max(stores, key=len)
    assert {"agent a1", "agent a2", "coordinator", "events"} <= last
    assert "a1: K vs −W (ground truth of the simulated plant)" in last
    assert "coordinator: solve time [ms] per agent" in last


@pytest.mark.timeout(60)
def test_late_agent_rebuilds_the_blueprint(tmp_path: Path) -> None:
    path = tmp_path / "late.rrd"
    dash = Dashboard("late", mode="save", rrd_path=str(path), agent_ids=["a1"], quiet=True, flush_every=7)
    for k in range(30):
        for key, p in fixture.per_step("late", ["a1"] + (["a9"] if k >= 20 else []), k):
            dash.handle(key, p)
    dash.close()
    assert _verify(path).returncode == 0
    stores = _blueprint_names(path)
    tabs = sorted(sorted(n for n in s if n.startswith("agent ")) for s in stores)
    assert tabs == [["agent a1"], ["agent a1", "agent a9"]]
    steps = _temporal_steps(path)
    assert sorted(steps["/agents/a9/x"]) == list(range(20, 30))
    # no AgentInfo/DesignInfo: the bounds are simply absent, sim_time comes from the telemetry
    assert "/agents/a9/x_bounds" not in steps


@pytest.mark.timeout(30)
def test_handle_never_raises_on_mutations() -> None:
    dash = Dashboard("fuzz", mode="none")
    rng = np.random.default_rng(1)
    good = fixture.synthetic_stream("fuzz", ["a1"], 5)
    n_bad = 0
    for _ in range(400):
        key, p = good[rng.integers(len(good))]
        b = bytearray(p)
        for _ in range(rng.integers(1, 6)):
            b[rng.integers(len(b))] = rng.integers(256)
        if rng.random() < 0.3:
            b = b[: rng.integers(len(b))]
        dash.handle(key, bytes(b))
        n_bad += 1
    assert dash.received == n_bad
    assert dash.dropped + dash.ignored + sum(dash.samples.values()) == n_bad
    assert dash.dropped > 0
    dash.close()


@pytest.mark.timeout(30)
def test_other_runs_and_non_telemetry_are_ignored() -> None:
    dash = Dashboard("mine", mode="none")
    for key, p in fixture.per_step("theirs", ["a1"], 0):
        dash.handle(key, p)
    hdr = msg.Header(msg.PROTOCOL_VERSION, "mine", "a1", 0, 0, 0.0)
    obs = msg.Observation(hdr, np.zeros(2), np.zeros(1), -1, -1, np.zeros(1), -1, False)
    dash.handle(keys.obs("mine", "a1"), codec.encode(obs))
    assert dash.ignored == 5 and dash.dropped == 0 and dash.samples == {}
    dash.close()


@pytest.mark.timeout(30)
def test_spawn_without_display_falls_back_to_save(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    path = tmp_path / "spawned.rrd"
    dash = Dashboard("sp", mode="spawn", rrd_path=str(path))
    for key, p in fixture.synthetic_stream("sp", ["a1"], 10):
        dash.handle(key, p)
    dash.close()
    assert dash.mode == "save" and dash.rrd_path == str(path)
    assert "no DISPLAY" in capsys.readouterr().err
    assert _verify(path).returncode == 0


def test_bad_mode_is_rejected() -> None:
    with pytest.raises(ValueError, match="mode"):
        Dashboard("r", mode="bogus", rrd_path=None)


@pytest.mark.timeout(60)
def test_run_dashboard_over_the_inproc_transport(tmp_path: Path) -> None:
    bus = InprocBus()
    pub = InprocTransport(bus, "pub")
    stop = threading.Event()
    ready = threading.Event()
    result: dict[str, Dashboard] = {}
    path = tmp_path / "inproc.rrd"

    def target() -> None:
        result["d"] = run_dashboard("ip", transport=InprocTransport(bus, "dash"), mode="save",
                                    rrd_path=str(path), stop=stop, on_ready=lambda d: ready.set(), quiet=True)

    th = threading.Thread(target=target)
    th.start()
    assert ready.wait(10)
    stream = fixture.synthetic_stream("ip", AGENTS, 20)
    for key, p in stream:
        pub.publish(key, p)
    pub.publish(keys.telemetry("ip", "agent", "a1"), b"not a message")
    pub.publish(keys.obs("ip", "a1"), b"not telemetry: not subscribed")
    bus.pump()
    deadline = time.monotonic() + 10
    while th.is_alive() and time.monotonic() < deadline:
        stop.set()
        th.join(0.1)
    assert not th.is_alive()
    d = result["d"]
    assert d.received == len(stream) + 1 and d.dropped == 1 and d.overflow == 0
    assert _verify(path).returncode == 0
    assert sorted(_temporal_steps(path)["/agents/a2/x"]) == list(range(20))


@pytest.mark.timeout(30)
def test_mode_none_records_nothing_and_knows_only_the_agents_it_saw() -> None:
    dash = Dashboard("none", mode="none", agent_ids=["a1", "a7"])
    assert isinstance(dash.recording, NullRecording)
    for key, p in fixture.synthetic_stream("none", ["a1", "a2"], 5):
        dash.handle(key, p)
    dash.close()
    assert dash.mode == "none" and dash.rrd_path is None and dash.grpc_url is None and dash.viewer_url is None
    assert dash.blueprints_sent == 0
    assert dash.agents == ["a1", "a2"]
    assert dash.samples["agent"] == 10 and dash.dropped == 0
    assert dash.mapper.drain(force=True) == []


@pytest.mark.timeout(60)
def test_the_file_holds_exactly_the_rows_the_mapping_produced(saved: tuple[Path, Dashboard, int]) -> None:
    from cmda.dashboard.mapping import ColumnBatch, TelemetryMapper

    path, dash, _ = saved
    assert isinstance(dash.recording, RerunRecording)
    mapper = TelemetryMapper(RUN, flush_every=16)
    for _key, p in fixture.synthetic_stream(RUN, AGENTS, STEPS):
        mapper.add(codec.decode(p))
    rows: dict[str, list[int]] = {}
    for b in mapper.drain(force=True):
        if isinstance(b, ColumnBatch):
            rows.setdefault("/" + b.path, []).extend(b.steps.tolist())
    file_rows = {e: s for e, s in _temporal_steps(path).items() if e != "/events"}
    assert {e: sorted(s) for e, s in file_rows.items()} == {e: sorted(s) for e, s in rows.items()}
