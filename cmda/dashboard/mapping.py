"""Telemetry messages -> column batches and presentation data, as plain NumPy (imports no rerun).

:meth:`TelemetryMapper.add` buffers one run's decoded telemetry (:mod:`cmda.wire.messages`) per
entity group (an agent, the coordinator's rows of an agent, a link direction). A group that reaches
``flush_every`` rows, or an ``AgentInfo`` / ``DesignInfo`` (the rows before it go without the new
bounds), becomes :class:`ColumnBatch` es, one vector per quantity. :meth:`TelemetryMapper.drain`
hands them out in order with the static presentation data (:class:`SeriesStyle`, :class:`Document`),
the events (:class:`LogLine`) and agent set changes (:class:`Layout`). Entity paths:
``agents/<a>/<quantity>`` (from an agent's status: ``agents/<a>/lost_s``, seconds it has been without
its coordinator, ``agents/<a>/region``, where it stands in its fallback law's level sets, and
``agents/<a>/coordinator``, which coordinator incarnation it follows: 1, 2, ... in the order they appear),
``coordinator/<solve_ms|step_ms|failures>/<a>``,
``coordinator/active_agents``, ``links/<a>/<up|down>/<quantity>``, ``events`` (``<a>``:
:func:`entity_name` of the payload's free string). No clock, no I/O: latency flushes are the
caller's (:mod:`cmda.dashboard.app`). Series are named with the scenario's names and units when the
mapper is given them (``signals``, per agent: ``phi [deg]``, ``x_ref: phi [deg]``, ``K[u, phi]``),
otherwise by component index (``x0``, ``x_ref0``, ``K0``).

Size: one class turns every telemetry type into columns (one dispatch, one buffer per entity group);
split by message type it would spread that dispatch and its shared buffering over several modules.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from cmda.dashboard.labels import lo_hi as _lo_hi
from cmda.dashboard.labels import matrix_names as _matrix_names
from cmda.dashboard.labels import vector_names
from cmda.scenario.experiment import Signals
from cmda.wire import messages as msg

SOURCE_LABEL = "source (0 fresh, 1 plan, 2 fallback)"
NEG_W_LABEL = "−W (ground truth of the simulated plant)"
REGION_LABEL = "fallback region (2 robust, 1 nominal, 0 outside, -1 no law)"

# Tableau-like palette: component i of every vector gets the same colour in every agent.
_PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]])
_SAFE = re.compile(r"[^A-Za-z0-9_\-]")
_SAFE_CACHE: dict[str, str] = {}

# AgentTelemetry fields sent as one vector entity each, and (field, entity) of its scalars
_VECTORS = ("x", "x_ref", "u_ref", "u_m", "u_a", "u", "K")
_SCALARS = (("weight_error", "weight_error"), ("lyapunov", "V_a"), ("source", "source"),
            ("saturated", "saturated"), ("deadline_misses", "deadline_misses"),
            ("round_trip_ms", "round_trip_ms"))
_BOUNDS = ("x_bounds", "u_bounds", "x_r_bounds", "u_r_bounds", "neg_W")
_COORD = ("solve_ms", "step_ms", "failures")
_LINK = ("loss_rate", "delay_ms", "dropped", "in_flight")
_LEVEL = {"info": "INFO", "warn": "WARN", "warning": "WARN", "error": "ERROR"}


def _safe(name: str) -> str:
    """An entity-path chunk from a free string of a payload (no ``/``, no injection)."""
    s = _SAFE_CACHE.get(name)
    if s is None:
        s = _SAFE.sub("_", str(name))[:64] or "_"
        if len(_SAFE_CACHE) < 4096:
            _SAFE_CACHE[name] = s
    return s


entity_name = _safe


def _colors_at(index: Sequence[int], tint: float = 0.0) -> list[list[int]]:
    """The palette colours of components ``index``, blended towards white by ``tint`` (0: pure, 1: white)."""
    if not len(index):
        return []
    c = _PALETTE[np.asarray(index) % len(_PALETTE)].astype(float)
    return (c + (255.0 - c) * tint).round().astype(int).tolist()


def _colors(n: int, *, tint: float = 0.0) -> list[list[int]]:
    return _colors_at(range(n), tint)


@dataclass(frozen=True)
class ColumnBatch:
    """``values[i]`` of entity ``path`` at step ``steps[i]`` (and ``sim_time[i]`` seconds, if known).

    ``values`` is ``(n,)`` for a scalar quantity, ``(n, k)`` for a vector. The batches of one
    flush of a group share their ``steps`` and ``sim_time`` arrays (a sink may reuse its index).
    """

    path: str
    steps: np.ndarray              # (n,) int64
    sim_time: np.ndarray | None    # (n,) float64 seconds, or None when no dt is known yet
    values: np.ndarray             # (n,) or (n, k) float64


@dataclass(frozen=True)
class SeriesStyle:
    """Static style of a time series entity: what a sink turns into SeriesLines / SeriesPoints.

    ``None`` means "not given" (the viewer's default), which is not the same as an empty list.
    """

    path: str
    kind: str                                  # "lines" or "points"
    names: str | list[str]
    colors: list[list[int]] | None = None      # RGB per component
    widths: float | None = None                # lines
    markers: str | None = None                 # points
    marker_sizes: float | None = None          # points


@dataclass(frozen=True)
class Document:  # a static text document (the agent's info panel)
    path: str
    text: str


@dataclass(frozen=True)
class LogLine:  # one line of the ``events`` log at ``step``; level INFO, WARN or ERROR
    step: int
    text: str
    level: str


@dataclass(frozen=True)
class Layout:  # the set of agents changed: the layout should now show these entity names
    agents: tuple[str, ...]


Output = ColumnBatch | SeriesStyle | Document | LogLine | Layout


@dataclass
class _AgentState:
    dims: dict[str, int] | None = None
    shapes: tuple = ()
    info: msg.AgentInfo | None = None
    rows: list[msg.AgentTelemetry] = field(default_factory=list)
    x_bounds: np.ndarray | None = None
    u_bounds: np.ndarray | None = None
    x_r_bounds: np.ndarray | None = None
    u_r_bounds: np.ndarray | None = None
    neg_W: np.ndarray | None = None


class TelemetryMapper:
    """One run's decoded telemetry -> :data:`Output` s (module doc); ``agent_ids`` are known from the start.

    ``build=False``: validate, count and track the agents only; rows are dropped, nothing is output.
    """

    def __init__(self, run_id: str, *, flush_every: int = 256, agent_ids: Iterable[str] = (), build: bool = True,
                 signals: Mapping[str, Signals] | None = None):
        self.run_id = run_id
        self.signals = {_safe(a): s for a, s in (signals or {}).items()}  # names and units per agent entity
        self.flush_every = max(1, int(flush_every))
        self.build = build
        self.samples: dict[str, int] = {}   # messages of this run per kind (counted before they are processed)
        self.pending = 0                    # rows buffered since the last drain(force=True)
        self._agents: dict[str, _AgentState] = {_safe(a): _AgentState() for a in agent_ids}
        self._coord: dict[str, list[msg.CoordinatorTelemetry]] = {}
        self._links: dict[tuple[str, str], list[msg.LinkTelemetry]] = {}
        self._styled: set[str] = set()
        self._active_last_step = -1
        self._out: list[Output] = []
        self._incarnations: dict[str, int] = {}  # coordinator incarnation -> 1, 2, ... in the order agents follow

    @property
    def agents(self) -> list[str]:
        """The entity names of the agents seen (or given), sorted."""
        return sorted(self._agents)

    def add(self, m: object) -> bool:
        """Take one decoded message; False if it is not telemetry of this run (nothing done).

        Raises on inconsistent input (``ValueError``); what was counted and buffered before stays.
        """
        hdr = getattr(m, "header", None)
        if hdr is None or hdr.run_id != self.run_id:
            return False
        if isinstance(m, msg.AgentTelemetry):
            self._on_agent(m)
        elif isinstance(m, msg.CoordinatorTelemetry):
            self._count("coordinator")
            if m.agent:
                self._agent(m.agent)
            a = _safe(m.agent)
            self._buffer(self._coord.setdefault(a, []), m, lambda: self._flush_coord(a))
        elif isinstance(m, msg.LinkTelemetry):
            self._count("link")
            agent, _, direction = m.link.partition("/")
            lk = (_safe(agent), _safe(direction or "link"))
            self._agent(agent)
            self._buffer(self._links.setdefault(lk, []), m, lambda: self._flush_link(lk))
        elif isinstance(m, msg.AgentInfo):
            self._count("agent_info")
            self._on_info(m)
        elif isinstance(m, msg.DesignInfo):
            self._count("design")
            self._on_design(m)
        elif isinstance(m, msg.Event):
            self._count("event")
            self._on_event(m)
        elif isinstance(m, msg.AgentStatus):
            self._count("status")
            self._on_status(m)
        else:
            return False
        return True

    def drain(self, force: bool = False) -> list[Output]:
        """What is ready, in order (and with ``force``, every buffered row first turned into batches)."""
        if force:
            for a in list(self._agents):
                self._flush_agent(a)
            for a in list(self._coord):
                self._flush_coord(a)
            for lk in list(self._links):
                self._flush_link(lk)
            self.pending = 0
        out, self._out = self._out, []
        return out

    # ----------------------------------------------------------------- dispatch

    def _put(self, item: Output) -> None:
        if self.build:
            self._out.append(item)

    def _count(self, kind: str) -> None:
        self.samples[kind] = self.samples.get(kind, 0) + 1

    def _agent(self, name: str) -> _AgentState:
        a = _safe(name)
        st = self._agents.get(a)
        if st is None:
            st = self._agents[a] = _AgentState()
            self._put(Layout(tuple(self._agents)))
        return st

    def _buffer(self, rows: list, m: object, flush: Callable[[], None]) -> None:
        rows.append(m)
        self.pending += 1
        if len(rows) >= self.flush_every:
            flush()

    def _on_agent(self, m: msg.AgentTelemetry) -> None:
        a = _safe(m.header.sender)
        st = self._agent(a)
        shapes = tuple(getattr(m, f).shape for f in _VECTORS)
        if st.dims is None:
            st.shapes = shapes
            st.dims = {f: int(np.prod(sh)) for f, sh in zip(_VECTORS, shapes, strict=True)}
            self._style_agent(a, st)
        elif shapes != st.shapes:
            raise ValueError(f"agent {a}: vector shapes changed from {st.shapes} to {shapes}")
        self._count("agent")
        self._buffer(st.rows, m, lambda: self._flush_agent(a))

    def _on_info(self, m: msg.AgentInfo) -> None:
        a = _safe(m.header.sender)
        st = self._agent(a)
        self._flush_agent(a)  # rows before the info are sent without bounds
        st.info = m
        sig = self.signals.get(a)
        st.x_bounds, nx, ix = _lo_hi(m.x_lo, m.x_hi, "x", sig and sig.states)
        st.u_bounds, nu, iu = _lo_hi(m.u_lo, m.u_hi, "u", sig and sig.inputs)
        st.neg_W = np.ravel(np.asarray(m.neg_W, float))
        if not self.build:
            return
        self._style_bounds(f"agents/{a}/x_bounds", "X", nx, ix, 0.55)
        self._style_bounds(f"agents/{a}/u_bounds", "U", nu, iu, 0.55)
        shape = np.shape(m.neg_W)
        self._put(SeriesStyle(f"agents/{a}/neg_W", "lines",
                              _matrix_names("−W", shape, sig and sig.inputs, sig and sig.features),
                              colors=_colors(st.neg_W.size, tint=0.5), widths=1.0))
        self._put(Document(f"agents/{a}/info",
                           f"agent {a}: dt={m.dt} s, steps={m.steps}\n\nX = [{m.x_lo}, {m.x_hi}]\n\n"
                           f"U = [{m.u_lo}, {m.u_hi}]\n\n{NEG_W_LABEL}:\n{np.asarray(m.neg_W)}"))

    def _on_design(self, m: msg.DesignInfo) -> None:
        a = _safe(m.agent)
        st = self._agent(a)
        self._flush_agent(a)
        sig = self.signals.get(a)
        st.x_r_bounds, nx, ix = _lo_hi(m.x_r_lo, m.x_r_hi, "x", sig and sig.states)
        st.u_r_bounds, nu, iu = _lo_hi(m.u_r_lo, m.u_r_hi, "u", sig and sig.inputs)
        if not self.build:
            return
        self._style_bounds(f"agents/{a}/x_r_bounds", "X_r", nx, ix, 0.3)
        self._style_bounds(f"agents/{a}/u_r_bounds", "U_r", nu, iu, 0.3)

    def _on_status(self, m: msg.AgentStatus) -> None:
        """A status is rare (on changes, and every second while lost): one point per series, unbuffered."""
        a = _safe(m.header.sender)
        self._agent(a)
        if not self.build:
            return
        steps = np.array([m.header.step], dtype=np.int64)
        for f, label, v in (("lost_s", "lost [s]", m.lost_for), ("region", REGION_LABEL, m.region)):
            self._style_once(SeriesStyle(f"agents/{a}/{f}", "lines", label, widths=1.5))
            self._put(ColumnBatch(f"agents/{a}/{f}", steps, self._sim_time(steps, a), np.array([float(v)])))
        if m.incarnation:  # which coordinator it follows (a status on every switch: issue #26, hot standbys)
            n = self._incarnations.setdefault(m.incarnation, len(self._incarnations) + 1)
            self._style_once(SeriesStyle(f"agents/{a}/coordinator", "lines", "coordinator followed (1st, 2nd, ...)",
                                         widths=1.5))
            self._put(ColumnBatch(f"agents/{a}/coordinator", steps, self._sim_time(steps, a), np.array([float(n)])))

    def _on_event(self, m: msg.Event) -> None:
        if self.build:
            self._put(LogLine(int(m.header.step), f"[{m.header.sender}] {m.text}", _LEVEL.get(m.level.lower(), "INFO")))

    def _style_agent(self, a: str, st: _AgentState) -> None:
        if not self.build or a in self._styled:
            return
        self._styled.add(a)
        d = st.dims or {}
        base = f"agents/{a}"
        put = self._put
        for name, tint, width in (("x", 0.0, 2.0), ("x_ref", 0.45, 1.0), ("u_ref", 0.45, 1.0), ("u_m", 0.35, 1.0),
                                  ("u_a", 0.6, 1.0), ("u", 0.0, 2.0), ("K", 0.0, 2.0)):
            k = d.get(name, 0)
            put(SeriesStyle(f"{base}/{name}", "lines", vector_names(name, k, self.signals.get(a)),
                            colors=_colors(k, tint=tint), widths=width))
        put(SeriesStyle(f"{base}/weight_error", "lines", "‖K+W‖_F", colors=[[214, 39, 40]], widths=2.0))
        put(SeriesStyle(f"{base}/V_a", "lines", "V_a", colors=[[31, 119, 180]], widths=2.0))
        put(SeriesStyle(f"{base}/source", "points", SOURCE_LABEL, colors=[[148, 103, 189]], markers="circle",
                        marker_sizes=2.0))
        put(SeriesStyle(f"{base}/saturated", "points", "saturated", colors=[[214, 39, 40]], markers="cross",
                        marker_sizes=2.0))
        put(SeriesStyle(f"{base}/deadline_misses", "lines", f"{a} deadline misses", widths=1.5))
        put(SeriesStyle(f"{base}/round_trip_ms", "points", "round trip [ms]", colors=[[44, 160, 44]],
                        markers="circle", marker_sizes=1.5))

    def _style_bounds(self, path: str, label: str, names: list[str], index: list[int], tint: float) -> None:
        if names:
            self._put(SeriesStyle(path, "lines", [f"{label}: {n}" for n in names], colors=_colors_at(index, tint),
                                  widths=1.0))

    def _style_once(self, style: SeriesStyle) -> None:
        if style.path not in self._styled:
            self._styled.add(style.path)
            self._put(style)

    # ----------------------------------------------------------------- columns

    def _sim_time(self, steps: np.ndarray, agent: str) -> np.ndarray | None:
        """``steps * dt`` with the dt of ``agent``'s AgentInfo, else of any agent's; None before any."""
        st = self._agents.get(agent)
        for s in ([st] if st is not None else []) + list(self._agents.values()):
            if s.info is not None and s.info.dt > 0:
                return steps * float(s.info.dt)
        return None

    def _flush_agent(self, a: str) -> None:
        st = self._agents.get(a)
        if st is None or not st.rows:
            return
        rows, st.rows = st.rows, []
        if not self.build:
            return
        n = len(rows)
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=n)
        t = np.fromiter((r.t for r in rows), dtype=np.float64, count=n)
        base = f"agents/{a}"
        for f in _VECTORS:
            vals = np.stack([np.ravel(getattr(r, f)) for r in rows]).astype(np.float64, copy=False)
            self._put(ColumnBatch(f"{base}/{f}", steps, t, vals))
        for f, name in _SCALARS:
            vals = np.fromiter((float(getattr(r, f)) for r in rows), dtype=np.float64, count=n)
            self._put(ColumnBatch(f"{base}/{name}", steps, t, vals))
        for name in _BOUNDS:
            vec = getattr(st, name)
            if vec is not None and vec.size:
                self._put(ColumnBatch(f"{base}/{name}", steps, t, np.tile(vec, (n, 1))))

    def _scalars(self, rows: list, steps: np.ndarray, t: np.ndarray | None, fields: Sequence[str],
                 style: Callable[[str], SeriesStyle]) -> None:
        n = len(rows)
        for f in fields:
            s = style(f)
            self._style_once(s)
            self._put(ColumnBatch(s.path, steps, t,
                                  np.fromiter((float(getattr(r, f)) for r in rows), dtype=np.float64, count=n)))

    def _flush_coord(self, a: str) -> None:
        rows = self._coord.get(a)
        if not rows:
            return
        self._coord[a] = []
        if not self.build:
            return
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=len(rows))
        self._scalars(rows, steps, self._sim_time(steps, a), _COORD,
                      lambda f: SeriesStyle(f"coordinator/{f}/{a}", "lines", a, widths=1.5))
        # active_agents is global: one row per new step
        keep = []
        for r in rows:
            if r.header.step > self._active_last_step:
                self._active_last_step = r.header.step
                keep.append(r)
        if keep:
            s = np.array([r.header.step for r in keep], dtype=np.int64)
            self._style_once(SeriesStyle("coordinator/active_agents", "lines", "active agents", widths=1.5))
            self._put(ColumnBatch("coordinator/active_agents", s, self._sim_time(s, a),
                                  np.array([float(r.active_agents) for r in keep])))

    def _flush_link(self, lk: tuple[str, str]) -> None:
        rows = self._links.get(lk)
        if not rows:
            return
        self._links[lk] = []
        if not self.build:
            return
        a, direction = lk
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=len(rows))
        base = {"up": 0, "down": 1}.get(direction, 7)
        self._scalars(rows, steps, self._sim_time(steps, a), _LINK,
                      lambda f: SeriesStyle(f"links/{a}/{direction}/{f}", "lines", f"{direction} {f}",
                                            colors=_colors_at([base], 0.5 if f == "in_flight" else 0.0),
                                            widths=1.0 if f == "in_flight" else 1.5))
