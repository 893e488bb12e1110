"""cmda.dashboard.blueprint: the layout covers what the mapping produces; styles as Rerun archetypes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import rerun as rr

from cmda.dashboard.blueprint import build_blueprint, series_style, text_document
from cmda.dashboard.mapping import ColumnBatch, Document, SeriesStyle, TelemetryMapper
from cmda.wire import codec

_FIX = Path(__file__).resolve().parents[3] / "integration" / "_telemetry_fixture.py"
_spec = importlib.util.spec_from_file_location("_telemetry_fixture", _FIX)
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)  # type: ignore[union-attr]


def _values(batch: object) -> list | None:
    return None if batch is None else batch.as_arrow_array().to_pylist()  # type: ignore[attr-defined]


def test_build_blueprint_with_and_without_agents() -> None:
    assert build_blueprint([]) is not None
    assert build_blueprint(["a2", "a1", "a1"]) is not None


def test_one_tab_per_agent_sorted_with_entity_names_then_the_coordinator() -> None:
    tabs = build_blueprint(["a2", "a1", "a1", "b/x"]).root_container
    assert [t.name for t in tabs.contents] == ["agent a1", "agent a2", "agent b_x", "coordinator"]
    assert all(len(t.contents) == 9 for t in tabs.contents[:-1])
    assert [v.origin for v in tabs.contents[0].contents][:6] == ["/agents/a1"] * 6


def test_every_agent_entity_of_the_mapping_is_in_a_view_of_its_tab() -> None:
    mapper = TelemetryMapper("bp", flush_every=1000)
    for _key, p in fixture.synthetic_stream("bp", ["a1"], 3):
        mapper.add(codec.decode(p))
    paths = {"/" + b.path for b in mapper.drain(force=True) if isinstance(b, ColumnBatch)}
    per_agent = {p for p in paths if p.startswith(("/agents/a1/", "/links/a1/"))}
    assert len(per_agent) == 18 + 2 * 4
    tab = build_blueprint(["a1"]).root_container.contents[0]
    shown = {c.replace("$origin", v.origin) for v in tab.contents for c in v.contents}
    # u_ref is recorded but no view plots it (as before the split; the controls view shows u_m, u_a, u)
    assert per_agent - shown == {"/agents/a1/u_ref"}
    assert "/agents/a1/info" not in shown  # the info document is selected, not plotted


def test_series_style_passes_only_the_given_fields() -> None:
    lines = series_style(SeriesStyle("p", "lines", "a1", widths=1.5))
    assert isinstance(lines, rr.SeriesLines)
    assert _values(lines.names) == ["a1"] and _values(lines.widths) == [1.5] and lines.colors is None
    pts = series_style(SeriesStyle("p", "points", "saturated", colors=[[214, 39, 40]], markers="cross",
                                   marker_sizes=2.0))
    assert isinstance(pts, rr.SeriesPoints)
    assert _values(pts.names) == ["saturated"] and _values(pts.marker_sizes) == [2.0]
    assert _values(pts.colors) == [(214 << 24) | (39 << 16) | (40 << 8) | 0xFF]
    assert _values(pts.markers) == [_values(rr.SeriesPoints(markers="cross").markers)[0]]
    empty = series_style(SeriesStyle("p", "lines", [], colors=[], widths=1.0))  # an empty vector: [] is given
    assert _values(empty.names) == [] and _values(empty.colors) == []


def test_series_style_rejects_an_unknown_kind() -> None:
    with pytest.raises(ValueError, match="kind"):
        series_style(SeriesStyle("p", "bars", "x"))


def test_text_document() -> None:
    assert _values(text_document(Document("agents/a1/info", "hello")).text) == ["hello"]
