"""Telemetry messages -> the fleet view's entities, as plain NumPy data (imports no rerun).

:class:`FleetMapper` feeds a :class:`~cmda.dashboard.fleet.FleetAggregator` from today's per-agent
telemetry (``AgentTelemetry``: tracking error ‖x − x_ref‖, ‖K+W‖_F, deadline misses, round trip;
``LinkTelemetry``: the worse loss rate of an agent's two directions; ``CoordinatorTelemetry``: solve
time) and closes a fleet step when the first ``AgentTelemetry`` of a later step arrives: the row of
step ``s`` is the distribution over agents of each one's latest value at that moment (an agent that
has not reported step ``s`` yet counts with its previous value). A feed with one message per tick for
all agents would call :meth:`FleetAggregator.observe` with vectors and :meth:`close_step` itself.
With ``every = k`` the rows are made at the steps that are multiples of ``k`` only (the dashboard then
decodes the unfocused agents' rows of those steps only: ``Dashboard(fleet_every=k)``).

Outputs (for :mod:`cmda.dashboard.app`, like :mod:`cmda.dashboard.mapping`'s):

* ``fleet/<metric>``: :class:`~cmda.dashboard.mapping.ColumnBatch` of ``(n, 3)``: p50, p90, max over agents;
* ``fleet/agents``: agents known, and agents with a finite tracking error (a fresh reference);
* ``fleet/deadline_misses_total``: the sum over agents of their cumulative deadline misses;
* ``fleet/hist/<metric>``: :class:`Bars`, a histogram over agents every ``hist_every`` steps;
* ``fleet/worst``: :class:`Texts`, a Markdown table of the worst agents per metric, as often;
* ``fleet/coupling/<name>``: a run with couplings (issue #27): each coupling constraint's least true slack
  at the step (separation: the least ``||C x_i - C x_j|| - d_min`` over its pairs; budget: ``total -
  sum_i ||u_i||_1``), from the agents' latest reported ``x`` and applied ``u`` (< 0: broken);
* :class:`Focus`: the agents whose own panels are logged changed (named ones, the first agents, and
  every agent that has been among the ``focus_worst`` worst by tracking error, up to ``focus_max``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from cmda.dashboard.fleet import FleetAggregator, FleetTick
from cmda.dashboard.mapping import ColumnBatch, SeriesStyle, entity_name
from cmda.wire import messages as msg

FLEET_THRESHOLD = 12  # view "auto": the fleet view once more agents than this are known
METRICS = ("tracking_error", "weight_error", "deadline_misses", "link_loss", "round_trip_ms", "solve_ms")
LABELS = {"tracking_error": "tracking error ‖x − x_ref‖", "weight_error": "‖K+W‖_F",
          "deadline_misses": "deadline misses (cumulative)", "link_loss": "link loss rate (worse direction)",
          "round_trip_ms": "round trip [ms]", "solve_ms": "coordinator solve time [ms]"}
HISTOGRAMS = ("tracking_error", "weight_error", "deadline_misses", "link_loss")
_STAT_COLORS = [[31, 119, 180], [255, 127, 14], [214, 39, 40]]   # p50, p90, max


@dataclass(frozen=True)
class Bars:
    """A bar chart (histogram) of ``path`` at ``step``: ``values[i]`` over ``[edges[i], edges[i+1])``."""

    path: str
    step: int
    sim_time: float | None
    values: np.ndarray   # (bins,) counts
    edges: np.ndarray    # (bins + 1,)


@dataclass(frozen=True)
class Texts:
    """A text document (Markdown) of ``path`` over time: ``texts[i]`` at ``steps[i]``."""

    path: str
    steps: np.ndarray
    sim_time: np.ndarray | None
    texts: list[str]


@dataclass(frozen=True)
class Focus:
    """The agents whose own panels (``agents/<a>/...``) are logged and shown, sorted."""

    agents: tuple[str, ...]


class FleetMapper:
    """One run's telemetry -> the fleet entities (module doc). ``focus``: agents always detailed."""

    def __init__(self, run_id: str, *, focus: Iterable[str] = (), focus_worst: int = 3, focus_max: int = 32,
                 worst_k: int = 8, hist_every: int = 10, bins: int = 20, flush_every: int = 64, every: int = 1,
                 couplings: Iterable[object] = ()):
        self.run_id = run_id
        self.couplings = [c for c in couplings if getattr(c, "is_constraint", False)]
        self._xu: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # agent -> latest (x, u), for the couplings
        self._slack: list[list[float]] = []   # per closed step: each coupling's least true slack
        self.agg = FleetAggregator(METRICS, bins=bins, worst_k=worst_k, hist_every=hist_every)
        self.focus_worst, self.focus_max = int(focus_worst), max(0, int(focus_max))
        self.flush_every = max(1, int(flush_every))
        self.every = max(1, int(every))           # a fleet row at the steps that are multiples of this
        self.focus: set[str] = {entity_name(a) for a in focus}
        self._open: int | None = None          # the fleet step being filled
        self._dt: float | None = None
        self._links: dict[str, list[float]] = {}   # agent -> [up, down] loss rates
        self._ticks: list[FleetTick] = []
        self._out: list[object] = []
        self._styled = False
        self._coupling_styled = False
        self.pending = 0

    def detailed(self, agent: str) -> bool:
        return entity_name(agent) in self.focus

    def add_focus(self, agents: Iterable[str]) -> None:
        """Detail these agents from now on (within ``focus_max``, named ones always)."""
        new = [entity_name(a) for a in agents if entity_name(a) not in self.focus]
        if new:
            self.focus.update(new)
            self._out.append(Focus(tuple(sorted(self.focus))))

    def add(self, m: object) -> bool:
        """Take one decoded message of this run; False if it carries nothing for the fleet view."""
        hdr = getattr(m, "header", None)
        if hdr is None or hdr.run_id != self.run_id:
            return False
        agg = self.agg
        if isinstance(m, msg.AgentTelemetry):
            step = int(hdr.step)
            if self._open is None:
                self._open = step
            elif step > self._open:
                if self._open % self.every == 0:
                    self.close_step(self._open)
                self._open = step
            if self.couplings:
                self._xu[entity_name(hdr.sender)] = (np.asarray(m.x, float).ravel(), np.asarray(m.u, float).ravel())
            x, ref = m.x.ravel().tolist(), m.x_ref.ravel().tolist()
            agg.observe_agent(entity_name(hdr.sender), (
                ("tracking_error", math.dist(x, ref) if len(ref) == len(x) else math.nan),  # NaN if no reference
                ("weight_error", m.weight_error), ("deadline_misses", m.deadline_misses),
                ("round_trip_ms", m.round_trip_ms)))
        elif isinstance(m, msg.CoordinatorTelemetry):
            if not m.agent:
                return False
            agg.observe_agent(entity_name(m.agent), (("solve_ms", m.solve_ms),))
        elif isinstance(m, msg.LinkTelemetry):
            agent, _, direction = m.link.partition("/")
            a = entity_name(agent)
            loss = self._links.setdefault(a, [np.nan, np.nan])
            loss[0 if direction == "up" else 1] = float(m.loss_rate)
            agg.observe("link_loss", a, np.nanmax(loss) if np.isfinite(loss).any() else np.nan)
        elif isinstance(m, msg.AgentInfo):
            if self._dt is None and m.dt > 0:
                self._dt = float(m.dt)
            agg.index((entity_name(hdr.sender),))
        else:
            return False
        return True

    def close_step(self, step: int) -> None:
        """A fleet row at ``step`` from the latest values now (call it per tick for a per-tick feed)."""
        tick = self.agg.tick(step)
        self._ticks.append(tick)
        if self.couplings:
            self._slack.append([coupling_slack(c, self._xu) for c in self.couplings])
        self.pending += 1
        if tick.worst and self.focus_max and len(self.focus) < self.focus_max:
            worst = [a for a, _ in tick.worst.get("tracking_error", [])[: self.focus_worst] if a not in self.focus]
            self.add_focus(worst[: self.focus_max - len(self.focus)])
        if len(self._ticks) >= self.flush_every:
            self._flush()

    def finish(self) -> None:
        """Close the open step (at the end of the stream)."""
        if self._open is not None and self._open % self.every == 0:
            self.close_step(self._open)
        self._open = None

    def drain(self, force: bool = False) -> list[object]:
        """What is ready, in order (``force``: the buffered fleet rows too; the open step stays open)."""
        if force:
            self._flush()
        out, self._out = self._out, []
        return out

    # ----------------------------------------------------------------- columns

    def _flush(self) -> None:
        ticks, self._ticks = self._ticks, []
        self.pending = 0
        if not ticks:
            return
        if not self._styled:
            self._styled = True
            self._out += styles()
        steps = np.array([t.step for t in ticks], dtype=np.int64)
        sim = steps * self._dt if self._dt else None
        put = self._out.append
        for m in METRICS:
            vals = np.array([t.stats[m][1:] for t in ticks], dtype=np.float64)
            put(ColumnBatch(f"fleet/{m}", steps, sim, vals))
        put(ColumnBatch("fleet/agents", steps, sim,
                        np.array([[t.agents, t.stats["tracking_error"][0]] for t in ticks], dtype=np.float64)))
        put(ColumnBatch("fleet/deadline_misses_total", steps, sim,
                        np.array([t.sums["deadline_misses"] for t in ticks], dtype=np.float64)))
        if self.couplings:
            slack, self._slack = np.array(self._slack, dtype=np.float64), []
            for k, c in enumerate(self.couplings):
                name = getattr(c, "name")
                if not self._coupling_styled:
                    put(SeriesStyle(f"fleet/coupling/{name}", "lines", [f"{name}: least true slack"], widths=1.5))
                put(ColumnBatch(f"fleet/coupling/{name}", steps, sim, slack[:, k:k + 1]))
            self._coupling_styled = True
        docs = [(t, _worst_table(t)) for t in ticks if t.worst]
        for t in ticks:
            for m in HISTOGRAMS:
                h = t.hist.get(m)
                if h is not None:
                    put(Bars(f"fleet/hist/{m}", t.step, t.step * self._dt if self._dt else None,
                             h.counts.astype(np.float64), h.edges))
        if docs:
            s = np.array([t.step for t, _ in docs], dtype=np.int64)
            put(Texts("fleet/worst", s, s * self._dt if self._dt else None, [d for _, d in docs]))


def coupling_slack(c: object, xu: dict[str, tuple[np.ndarray, np.ndarray]]) -> float:
    """A coupling constraint's least true slack from the agents' latest ``(x, u)`` (NaN until all reported)."""
    ids = [entity_name(a) for a in getattr(c, "agents")]
    if any(a not in xu for a in ids):
        return math.nan
    if getattr(c, "kind") == "separation":
        C = np.asarray(getattr(c, "C"), float)
        y = [C @ xu[a][0] for a in ids]
        return float(min(np.linalg.norm(y[i] - y[j]) for i, j in getattr(c, "pairs")) - getattr(c, "d_min"))
    return float(getattr(c, "total") - sum(np.abs(xu[a][1]).sum() for a in ids))


def styles() -> list[SeriesStyle]:
    """The static styles of the fleet's time series (p50, p90, max in three fixed colours)."""
    out = [SeriesStyle(f"fleet/{m}", "lines", [f"p50 {LABELS[m]}", f"p90 {LABELS[m]}", f"max {LABELS[m]}"],
                       colors=_STAT_COLORS, widths=1.5) for m in METRICS]
    out.append(SeriesStyle("fleet/agents", "lines", ["agents", "agents with a fresh reference"],
                           colors=[[127, 127, 127], [44, 160, 44]], widths=1.5))
    out.append(SeriesStyle("fleet/deadline_misses_total", "lines", "deadline misses, all agents",
                           colors=[[214, 39, 40]], widths=1.5))
    return out


def _fmt(v: float) -> str:
    return "–" if not np.isfinite(v) else (f"{v:.0f}" if float(v).is_integer() and abs(v) < 1e6 else f"{v:.4g}")


def _worst_table(t: FleetTick) -> str:
    """Markdown: per metric, the worst agents with their value."""
    lines = [f"## Worst agents at step {t.step} ({t.agents} agents)", ""]
    for m in METRICS:
        rows = t.worst.get(m)
        if not rows:
            continue
        lines += [f"**{LABELS[m]}**", "", "| agent | value |", "|---|---|"]
        lines += [f"| {a} | {_fmt(v)} |" for a, v in rows]
        lines.append("")
    return "\n".join(lines)
