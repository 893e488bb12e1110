"""How the dashboard looks: the default blueprint and the static styles, pure functions of names.

:func:`build_blueprint` lays out the entity paths that :mod:`cmda.dashboard.mapping` produces
(one tab per agent, a 3x3 grid of time series, plus a coordinator tab);
:func:`series_style` and :func:`text_document` turn the mapping's plain presentation data
(:class:`~cmda.dashboard.mapping.SeriesStyle`, :class:`~cmda.dashboard.mapping.Document`) into
Rerun archetypes. Nothing here logs: :mod:`cmda.dashboard.sinks` does.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from cmda.dashboard.fleetmap import HISTOGRAMS, LABELS, METRICS
from cmda.dashboard.labels import listing
from cmda.dashboard.mapping import NEG_W_LABEL, SOURCE_LABEL, Document, SeriesStyle, entity_name
from cmda.scenario.experiment import Signals


def agent_views(a: str, signals: Signals | None = None) -> list[rrb.TimeSeriesView]:
    """The nine time series views of agent entity ``a`` (titles with its names and units, if given)."""
    o = f"/agents/{a}"
    lk = f"/links/{a}"
    states = listing(signals and signals.states, "x")
    inputs = listing(signals and signals.inputs, "")
    return [
        rrb.TimeSeriesView(name=f"{a}: state {states} vs x_ref and bounds X, X_r", origin=o,
                           contents=["$origin/x", "$origin/x_ref", "$origin/x_bounds", "$origin/x_r_bounds"]),
        rrb.TimeSeriesView(name=f"{a}: controls u_m, u_a, u{f' ({inputs})' if inputs else ''} vs U and U_r",
                           origin=o,
                           contents=["$origin/u_m", "$origin/u_a", "$origin/u", "$origin/u_bounds",
                                     "$origin/u_r_bounds"]),
        rrb.TimeSeriesView(name=f"{a}: K vs {NEG_W_LABEL}", origin=o, contents=["$origin/K", "$origin/neg_W"]),
        rrb.TimeSeriesView(name=f"{a}: ‖K+W‖_F and V_a", origin=o,
                           contents=["$origin/weight_error", "$origin/V_a"]),
        rrb.TimeSeriesView(name=f"{a}: {SOURCE_LABEL}, saturated, lost [s], fallback region", origin=o,
                           contents=["$origin/source", "$origin/saturated", "$origin/lost_s", "$origin/region"]),
        rrb.TimeSeriesView(name=f"{a}: round trip [ms], deadline misses", origin=o,
                           contents=["$origin/round_trip_ms", "$origin/deadline_misses"]),
        rrb.TimeSeriesView(name=f"{a}: link loss rate (up, down)", origin=lk,
                           contents=["$origin/up/loss_rate", "$origin/down/loss_rate"]),
        rrb.TimeSeriesView(name=f"{a}: link delay [ms] (up, down)", origin=lk,
                           contents=["$origin/up/delay_ms", "$origin/down/delay_ms"]),
        rrb.TimeSeriesView(name=f"{a}: link buffer: in flight, dropped (up, down)", origin=lk,
                           contents=["$origin/up/in_flight", "$origin/down/in_flight",
                                     "$origin/up/dropped", "$origin/down/dropped"]),
    ]


def fleet_views(coupled: bool = False) -> list[Any]:
    """The fleet tab's views: p50/p90/max over agents per metric, histograms, the worst agents (and, ``coupled``,
    each coupling constraint's least true slack)."""
    views: list[Any] = [rrb.TimeSeriesView(name=f"fleet: {LABELS[m]}, p50 / p90 / max over agents",
                                           origin=f"/fleet/{m}") for m in METRICS]
    views.append(rrb.TimeSeriesView(name="fleet: agents, deadline misses of all agents", origin="/fleet",
                                    contents=["$origin/agents", "$origin/deadline_misses_total"]))
    views += [rrb.BarChartView(name=f"fleet: histogram of {LABELS[m]} (agents per bin)",
                               origin=f"/fleet/hist/{m}") for m in HISTOGRAMS]
    views.append(rrb.TextDocumentView(name="fleet: worst agents", origin="/fleet/worst"))
    if coupled:
        views.append(rrb.TimeSeriesView(name="fleet: coupling slack (least true slack per coupling; < 0: broken)",
                                        origin="/fleet/coupling"))
    return views


def build_blueprint(agent_ids: Iterable[str], signals: Mapping[str, Signals] | None = None, *,
                    fleet: bool = False, coupled: bool = False) -> rrb.Blueprint:
    """The default layout: one tab per agent (a 3x3 grid of time series) plus a coordinator tab.

    ``signals``: names and units per agent id (the scenario's), shown in the views' titles. ``fleet``:
    the fleet view first (a 4x3 grid of distributions over agents), and tabs only for ``agent_ids``
    (the focused agents, docs/dashboard.md)."""
    named = {entity_name(a): s for a, s in (signals or {}).items()}
    agents = sorted({entity_name(a) for a in agent_ids})
    tabs: list[Any] = [rrb.Grid(*fleet_views(coupled), grid_columns=4, name="fleet")] if fleet else []
    tabs += [rrb.Grid(*agent_views(a, named.get(a)), grid_columns=3, name=f"agent {a}") for a in agents]
    misses = [f"/agents/{a}/deadline_misses" for a in agents] or ["/agents/*/deadline_misses"]
    tabs.append(rrb.Grid(
        rrb.TimeSeriesView(name="coordinator: solve time [ms] per agent", origin="/coordinator/solve_ms"),
        rrb.TimeSeriesView(name="coordinator: step time [ms] per agent", origin="/coordinator/step_ms"),
        rrb.TimeSeriesView(name="agents: deadline misses", origin="/", contents=misses),
        rrb.TimeSeriesView(name="coordinator: solver failures per agent", origin="/coordinator/failures"),
        rrb.TimeSeriesView(name="coordinator: active agents", origin="/coordinator/active_agents"),
        rrb.TextLogView(name="events", origin="/events"),
        grid_columns=3, name="coordinator"))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="step", state="collapsed"),
    )


def series_style(style: SeriesStyle) -> rr.SeriesLines | rr.SeriesPoints:
    """The static archetype of ``style`` (only the fields it gives, the viewer's defaults otherwise)."""
    if style.kind == "lines":
        return rr.SeriesLines(**_given(names=style.names, colors=style.colors, widths=style.widths))
    if style.kind == "points":
        return rr.SeriesPoints(**_given(names=style.names, colors=style.colors, markers=style.markers,
                                        marker_sizes=style.marker_sizes))
    raise ValueError(f"series style kind: expected 'lines' or 'points', got {style.kind!r}")


def text_document(doc: Document) -> rr.TextDocument:
    return rr.TextDocument(doc.text)


def _given(**kw: Any) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}
