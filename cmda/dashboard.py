"""Live Rerun dashboard: an observer of a run's telemetry (docs/dashboard.md).

This is the only cmda module that imports ``rerun``. A :class:`Dashboard` decodes telemetry
samples (``cmda/<run>/tel/<kind>/<sender>``, see :mod:`cmda.keys`) with :mod:`cmda.codec` and
logs them to ONE explicit ``rr.RecordingStream(application_id, recording_id=run_id)``, so a
run is one recording whatever the number of processes.

Cost: rows are buffered per entity group and sent with ``send_columns`` every
``flush_every`` rows (or after ``max_latency_s``, or on :meth:`Dashboard.flush`), one vector
``Scalars`` entity per quantity (never one entity per scalar). ``benchmarks/dashboard_overhead.py``
measures the overhead.

Sinks (``mode``):

* ``save``  -> ``FileSink(rrd_path)`` (with a footer once :meth:`Dashboard.close` ran);
* ``serve`` -> ``GrpcServerSink(bind_ip="127.0.0.1")`` plus a web-viewer process (the real
  ``rerun`` binary of the ``rerun_cli`` wheel, ``--serve-web --bind 127.0.0.1``); also a
  ``FileSink`` when ``rrd_path`` is given;
* ``spawn`` -> the native viewer when a display exists, otherwise ``save`` (with a message);
* ``none``  -> decode and count only.

:func:`run_dashboard` attaches a dashboard to a :class:`cmda.transport.Transport`;
``cmda dashboard`` is :mod:`cmda.commands.dashboard`.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cmda.transport.base import free_port
from cmda.wire import codec, keys
from cmda.wire import messages as msg

MODES = ("save", "serve", "spawn", "none")
SOURCE_LABEL = "source (0 fresh, 1 plan, 2 fallback)"
NEG_W_LABEL = "−W (ground truth of the simulated plant)"

# Tableau-like palette: component i of every vector gets the same colour in every agent.
_PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]])
_SAFE = re.compile(r"[^A-Za-z0-9_\-]")


_SAFE_CACHE: dict[str, str] = {}


def _safe(name: str) -> str:
    """An entity-path chunk from a free string of a payload (no ``/``, no injection)."""
    s = _SAFE_CACHE.get(name)
    if s is None:
        s = _SAFE.sub("_", str(name))[:64] or "_"
        if len(_SAFE_CACHE) < 4096:
            _SAFE_CACHE[name] = s
    return s


def _colors(n: int, *, tint: float = 0.0) -> list[list[int]]:
    """``n`` palette colours, blended towards white by ``tint`` (0: pure, 1: white)."""
    c = _PALETTE[np.arange(n) % len(_PALETTE)].astype(float)
    c = c + (255.0 - c) * tint
    return c.round().astype(int).tolist()


def _lo_hi(lo: np.ndarray, hi: np.ndarray, prefix: str) -> tuple[np.ndarray, list[str], list[int]]:
    """The finite bounds as one vector ``[lo_i..., hi_j...]``, their names and component index."""
    lo, hi = np.ravel(np.asarray(lo, float)), np.ravel(np.asarray(hi, float))
    il, ih = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    vec = np.concatenate([lo[il], hi[ih]])
    names = [f"{prefix}{i} min" for i in il] + [f"{prefix}{i} max" for i in ih]
    return vec, names, [*il.tolist(), *ih.tolist()]


try:  # loaded here, not in the forked child (dlopen after fork is not safe with threads)
    import ctypes

    _LIBC: Any = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:  # pragma: no cover - not glibc
    _LIBC = None


def _die_with_parent(parent: int) -> None:  # runs in the web viewer's child between fork and exec
    if _LIBC is not None:
        _LIBC.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: SIGTERM when the forking thread dies
    if os.getppid() != parent:  # the dashboard died before prctl: no signal will come
        os._exit(1)


def real_rerun_binary() -> str:
    """The real viewer/CLI binary (the venv's ``rerun`` console script is a Python shim)."""
    try:
        import rerun_cli

        path = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        if os.access(path, os.X_OK):
            return path
    except ImportError:  # pragma: no cover - the wheel ships it
        pass
    found = shutil.which("rerun")
    if found is None:  # pragma: no cover
        raise FileNotFoundError("no rerun binary: install rerun-sdk (it ships rerun_cli)")
    return found


def _wait_port(host: str, port: int, timeout: float, proc: subprocess.Popen | None = None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            return False
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


# --------------------------------------------------------------------------- blueprint


def _agent_views(a: str) -> list[rrb.TimeSeriesView]:
    o = f"/agents/{a}"
    lk = f"/links/{a}"
    return [
        rrb.TimeSeriesView(name=f"{a}: state x vs x_ref and bounds X, X_r", origin=o,
                           contents=["$origin/x", "$origin/x_ref", "$origin/x_bounds", "$origin/x_r_bounds"]),
        rrb.TimeSeriesView(name=f"{a}: controls u_m, u_a, u vs U and U_r", origin=o,
                           contents=["$origin/u_m", "$origin/u_a", "$origin/u", "$origin/u_bounds",
                                     "$origin/u_r_bounds"]),
        rrb.TimeSeriesView(name=f"{a}: K vs {NEG_W_LABEL}", origin=o, contents=["$origin/K", "$origin/neg_W"]),
        rrb.TimeSeriesView(name=f"{a}: ‖K+W‖_F and V_a", origin=o,
                           contents=["$origin/weight_error", "$origin/V_a"]),
        rrb.TimeSeriesView(name=f"{a}: {SOURCE_LABEL}, saturated", origin=o,
                           contents=["$origin/source", "$origin/saturated"]),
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


def build_blueprint(agent_ids: Iterable[str]) -> rrb.Blueprint:
    """The default layout: one tab per agent (a 3x3 grid of time series) plus a coordinator tab."""
    agents = sorted({_safe(a) for a in agent_ids})
    tabs: list[Any] = [rrb.Grid(*_agent_views(a), grid_columns=3, name=f"agent {a}") for a in agents]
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


# --------------------------------------------------------------------------- dashboard


@dataclass
class _AgentState:
    dims: dict[str, int] | None = None
    shapes: tuple = ()
    info: msg.AgentInfo | None = None
    design: msg.DesignInfo | None = None
    rows: list[msg.AgentTelemetry] = field(default_factory=list)
    x_bounds: np.ndarray | None = None
    u_bounds: np.ndarray | None = None
    x_r_bounds: np.ndarray | None = None
    u_r_bounds: np.ndarray | None = None
    neg_W: np.ndarray | None = None


_VECTORS = ("x", "x_ref", "u_ref", "u_m", "u_a", "u", "K")
_SCALARS = (("weight_error", "weight_error"), ("lyapunov", "V_a"), ("source", "source"),
            ("saturated", "saturated"), ("deadline_misses", "deadline_misses"),
            ("round_trip_ms", "round_trip_ms"))


class Dashboard:
    """Decodes telemetry samples and logs them to one Rerun recording (see the module doc).

    Not thread-safe: call :meth:`handle`, :meth:`flush` and :meth:`close` from one thread
    (:func:`run_dashboard` does; the in-process runner calls ``handle`` from its pump loop).
    """

    def __init__(self, run_id: str, *, mode: str = "save", rrd_path: str | None = None,
                 grpc_port: int | None = None, web_port: int | None = None, application_id: str = "cmda",
                 agent_ids: Sequence[str] = (), flush_every: int = 256, max_latency_s: float = 0.5,
                 bind_ip: str = "127.0.0.1", web_viewer: bool = True, quiet: bool = False):
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        self.run_id, self.application_id = run_id, application_id
        self.flush_every, self.max_latency_s = max(1, int(flush_every)), float(max_latency_s)
        self.quiet = quiet
        self.received = 0          # samples given to handle()
        self.dropped = 0           # undecodable (or inconsistent) samples, never raised
        self.overflow = 0          # run_dashboard: samples lost to a full inbox
        self.ignored = 0           # decodable but not for this dashboard (other run, not telemetry)
        self.samples: dict[str, int] = {}   # decoded samples per message kind
        self.blueprints_sent = 0
        self.last_error: str | None = None
        self.viewer_url: str | None = None  # serve mode: the web viewer URL
        self.grpc_url: str | None = None    # serve/spawn mode: the gRPC URL viewers connect to
        self.rrd_path: str | None = None
        self._agents: dict[str, _AgentState] = {}
        self._coord: dict[str, list[msg.CoordinatorTelemetry]] = {}
        self._links: dict[tuple[str, str], list[msg.LinkTelemetry]] = {}
        self._styled: set[str] = set()
        self._active_last_step = -1
        self._pending = 0
        self._last_flush = time.monotonic()
        self._viewer: subprocess.Popen | None = None
        self._closed = False
        self.rec: rr.RecordingStream | None = None
        self.mode = mode
        if mode == "none":
            return
        self.rec = rr.RecordingStream(application_id, recording_id=run_id)
        bp = build_blueprint(agent_ids)
        for a in agent_ids:
            self._agents.setdefault(_safe(a), _AgentState())
        if mode == "spawn" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            rrd_path = rrd_path or f"{run_id}.rrd"
            self._say(f"no DISPLAY/WAYLAND_DISPLAY: cannot spawn the native viewer; saving to {rrd_path} "
                      f"instead (replay it with `rerun {rrd_path}`, or use --viewer serve)")
            mode = self.mode = "save"
        try:
            self._open_sinks(mode, rrd_path, grpc_port, web_port, bind_ip, web_viewer, bp)
        except BaseException:
            self.rec.disconnect()
            raise
        self.blueprints_sent = 1

    def _open_sinks(self, mode: str, rrd_path: str | None, grpc_port: int | None, web_port: int | None,
                    bind_ip: str, web_viewer: bool, bp: rrb.Blueprint) -> None:
        assert self.rec is not None
        if mode == "save":
            self.rrd_path = rrd_path or f"{self.run_id}.rrd"
            self.rec.set_sinks(rr.FileSink(self.rrd_path), default_blueprint=bp)
        elif mode == "serve":
            port = grpc_port or free_port()
            sink = rr.GrpcServerSink(bind_ip=bind_ip, port=port)
            sinks: list[Any] = [sink]
            if rrd_path:
                self.rrd_path = rrd_path
                sinks.append(rr.FileSink(rrd_path))
            self.rec.set_sinks(*sinks, default_blueprint=bp)
            self.grpc_url = sink.uri
            if web_viewer:
                self._start_web_viewer(bind_ip, web_port or free_port())
        elif mode == "spawn":
            port = grpc_port or 9876
            self.rec.spawn(port=port, connect=False)
            self.grpc_url = f"rerun+http://127.0.0.1:{port}/proxy"
            sinks = [rr.GrpcSink(self.grpc_url)]
            if rrd_path:
                self.rrd_path = rrd_path
                sinks.append(rr.FileSink(rrd_path))
            self.rec.set_sinks(*sinks, default_blueprint=bp)

    # ----------------------------------------------------------------- setup helpers

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(f"dashboard: {text}", file=sys.stderr, flush=True)

    def _start_web_viewer(self, bind_ip: str, web_port: int) -> None:
        assert self.grpc_url is not None
        cmd = [real_rerun_binary(), "--serve-web", "--bind", bind_ip, "--web-viewer-port", str(web_port),
               self.grpc_url]
        parent = os.getpid()
        # own process group (stopped with killpg), and it dies with the dashboard even on SIGKILL
        self._viewer = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, start_new_session=True,
                                        preexec_fn=lambda: _die_with_parent(parent))
        host = "127.0.0.1" if bind_ip in ("0.0.0.0", "::") else bind_ip
        if not _wait_port(host, web_port, 20.0, self._viewer):
            rc = self._viewer.poll()
            self._stop_viewer()
            raise RuntimeError(f"the rerun web viewer did not come up on {host}:{web_port} (rc={rc}): {cmd}")
        self.viewer_url = f"http://{host}:{web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"
        if not self.quiet:
            print(f"dashboard: web viewer at {self.viewer_url}", flush=True)

    def _stop_viewer(self) -> None:
        p, self._viewer = self._viewer, None
        if p is None or p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(5)

    # ----------------------------------------------------------------- public API

    @property
    def agents(self) -> list[str]:
        return sorted(self._agents)

    def handle(self, key: str, payload: bytes) -> None:
        """Decode one telemetry sample and buffer/log it. Never raises (bad input -> ``dropped``)."""
        self.received += 1
        if self._closed:
            self.ignored += 1
            return
        try:
            m = codec.decode(payload)
        except Exception as exc:  # noqa: BLE001 - DecodeError and anything a hostile payload triggers
            self.dropped += 1
            self.last_error = f"{key}: {exc}"
            return
        try:
            self._dispatch(m)
        except Exception as exc:  # noqa: BLE001 - an observer must never take the caller down
            self.dropped += 1
            self.last_error = f"{key}: {type(exc).__name__}: {exc}"
            return
        if self._pending and time.monotonic() - self._last_flush > self.max_latency_s:
            self.flush()

    def tick(self) -> None:
        """Flush if the oldest buffered row is older than ``max_latency_s`` (call it when idle)."""
        if self._pending and time.monotonic() - self._last_flush > self.max_latency_s:
            self.flush()

    def flush(self) -> None:
        """Send every buffered row now."""
        for a in list(self._agents):
            self._flush_agent(a)
        for a in list(self._coord):
            self._flush_coord(a)
        for lk in list(self._links):
            self._flush_link(lk)
        self._pending = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush, close the sinks (the .rrd gets its footer) and stop the web viewer."""
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self.flush()
            except Exception as exc:  # noqa: BLE001 - still close the sinks so the file gets its footer
                self.last_error = f"flush: {type(exc).__name__}: {exc}"
                self._say(self.last_error)
            if self.rec is not None:
                try:
                    self.rec.flush(timeout_sec=10.0)
                except Exception as exc:  # noqa: BLE001 - e.g. a gRPC sink that never connected
                    self._say(f"flush: {exc}")
                self.rec.disconnect()
        finally:
            self._stop_viewer()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- dispatch

    def _count(self, kind: str) -> None:
        self.samples[kind] = self.samples.get(kind, 0) + 1

    def _agent(self, name: str) -> _AgentState:
        a = _safe(name)
        st = self._agents.get(a)
        if st is None:
            st = self._agents[a] = _AgentState()
            self._send_blueprint()
        return st

    def _send_blueprint(self) -> None:
        if self.rec is not None:
            self.rec.send_blueprint(build_blueprint(self._agents), make_active=True, make_default=True)
            self.blueprints_sent += 1

    def _dispatch(self, m: object) -> None:
        hdr = getattr(m, "header", None)
        if hdr is None or hdr.run_id != self.run_id:
            self.ignored += 1
            return
        if isinstance(m, msg.AgentTelemetry):
            self._on_agent(m)
        elif isinstance(m, msg.CoordinatorTelemetry):
            self._count("coordinator")
            if m.agent:
                self._agent(m.agent)
            self._buffer(self._coord.setdefault(_safe(m.agent), []), m, lambda: self._flush_coord(_safe(m.agent)))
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
        else:
            self.ignored += 1

    def _buffer(self, rows: list, m: object, flush: Callable[[], None]) -> None:
        rows.append(m)
        self._pending += 1
        if len(rows) >= self.flush_every:
            flush()

    def _on_agent(self, m: msg.AgentTelemetry) -> None:
        a = _safe(m.header.sender)
        st = self._agent(a)
        shapes = tuple(getattr(m, f).shape for f in _VECTORS)
        if st.dims is None:
            st.shapes = shapes
            st.dims = {f: int(np.prod(sh)) for f, sh in zip(_VECTORS, shapes)}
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
        st.x_bounds, nx, ix = _lo_hi(m.x_lo, m.x_hi, "x")
        st.u_bounds, nu, iu = _lo_hi(m.u_lo, m.u_hi, "u")
        st.neg_W = np.ravel(np.asarray(m.neg_W, float))
        if self.rec is None:
            return
        self._style_bounds(f"agents/{a}/x_bounds", "X", nx, ix, 0.55)
        self._style_bounds(f"agents/{a}/u_bounds", "U", nu, iu, 0.55)
        shape = np.shape(m.neg_W)
        self.rec.log(f"agents/{a}/neg_W", rr.SeriesLines(names=_matrix_names("−W", shape), colors=_colors(
            st.neg_W.size, tint=0.5), widths=1.0), static=True)
        self.rec.log(f"agents/{a}/info", rr.TextDocument(
            f"agent {a}: dt={m.dt} s, steps={m.steps}\n\nX = [{m.x_lo}, {m.x_hi}]\n\nU = [{m.u_lo}, {m.u_hi}]\n\n"
            f"{NEG_W_LABEL}:\n{np.asarray(m.neg_W)}"), static=True)

    def _on_design(self, m: msg.DesignInfo) -> None:
        a = _safe(m.agent)
        st = self._agent(a)
        self._flush_agent(a)
        st.design = m
        st.x_r_bounds, nx, ix = _lo_hi(m.x_r_lo, m.x_r_hi, "x")
        st.u_r_bounds, nu, iu = _lo_hi(m.u_r_lo, m.u_r_hi, "u")
        if self.rec is None:
            return
        self._style_bounds(f"agents/{a}/x_r_bounds", "X_r", nx, ix, 0.3)
        self._style_bounds(f"agents/{a}/u_r_bounds", "U_r", nu, iu, 0.3)

    def _on_event(self, m: msg.Event) -> None:
        if self.rec is None:
            return
        level = {"info": rr.TextLogLevel.INFO, "warn": rr.TextLogLevel.WARN, "warning": rr.TextLogLevel.WARN,
                 "error": rr.TextLogLevel.ERROR}.get(m.level.lower(), rr.TextLogLevel.INFO)
        self.rec.set_time("step", sequence=int(m.header.step))
        try:
            self.rec.log("events", rr.TextLog(f"[{m.header.sender}] {m.text}", level=level))
        finally:
            self.rec.reset_time()

    # ----------------------------------------------------------------- styling

    def _style_agent(self, a: str, st: _AgentState) -> None:
        if self.rec is None or a in self._styled:
            return
        self._styled.add(a)
        d = st.dims or {}
        log = self.rec.log
        base = f"agents/{a}"
        nx = d.get("x", 0)
        log(f"{base}/x", rr.SeriesLines(names=[f"x{i}" for i in range(nx)], colors=_colors(nx), widths=2.0),
            static=True)
        log(f"{base}/x_ref", rr.SeriesLines(names=[f"x_ref{i}" for i in range(d.get("x_ref", 0))],
                                            colors=_colors(d.get("x_ref", 0), tint=0.45), widths=1.0), static=True)
        log(f"{base}/u_ref", rr.SeriesLines(names=[f"u_ref{i}" for i in range(d.get("u_ref", 0))],
                                            colors=_colors(d.get("u_ref", 0), tint=0.45), widths=1.0), static=True)
        for name, tint, width in (("u_m", 0.35, 1.0), ("u_a", 0.6, 1.0), ("u", 0.0, 2.0)):
            k = d.get(name, 0)
            log(f"{base}/{name}", rr.SeriesLines(names=[f"{name}{i}" for i in range(k)], colors=_colors(k, tint=tint),
                                                 widths=width), static=True)
        nk = d.get("K", 0)
        log(f"{base}/K", rr.SeriesLines(names=[f"K{i}" for i in range(nk)], colors=_colors(nk), widths=2.0),
            static=True)
        log(f"{base}/weight_error", rr.SeriesLines(names="‖K+W‖_F", colors=[[214, 39, 40]], widths=2.0), static=True)
        log(f"{base}/V_a", rr.SeriesLines(names="V_a", colors=[[31, 119, 180]], widths=2.0), static=True)
        log(f"{base}/source", rr.SeriesPoints(names=SOURCE_LABEL, colors=[[148, 103, 189]], markers="circle",
                                              marker_sizes=2.0), static=True)
        log(f"{base}/saturated", rr.SeriesPoints(names="saturated", colors=[[214, 39, 40]], markers="cross",
                                                 marker_sizes=2.0), static=True)
        log(f"{base}/deadline_misses", rr.SeriesLines(names=f"{a} deadline misses", widths=1.5), static=True)
        log(f"{base}/round_trip_ms", rr.SeriesPoints(names="round trip [ms]", colors=[[44, 160, 44]],
                                                     markers="circle", marker_sizes=1.5), static=True)

    def _style_bounds(self, path: str, label: str, names: list[str], index: list[int], tint: float) -> None:
        if self.rec is not None and names:
            self.rec.log(path, rr.SeriesLines(names=[f"{label}: {n}" for n in names], colors=_colors_at(index, tint),
                                              widths=1.0), static=True)

    def _style_once(self, path: str, archetype: Any) -> None:
        if self.rec is not None and path not in self._styled:
            self._styled.add(path)
            self.rec.log(path, archetype, static=True)

    # ----------------------------------------------------------------- columns

    def _send(self, path: str, indexes: list[rr.TimeColumn], values: np.ndarray) -> None:
        assert self.rec is not None
        self.rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))

    def _dt_for(self, agent: str) -> float | None:
        st = self._agents.get(agent)
        if st is not None and st.info is not None and st.info.dt > 0:
            return float(st.info.dt)
        for s in self._agents.values():
            if s.info is not None and s.info.dt > 0:
                return float(s.info.dt)
        return None

    def _indexes(self, steps: np.ndarray, agent: str, t: np.ndarray | None = None) -> list[rr.TimeColumn]:
        idx = [rr.TimeColumn("step", sequence=steps)]
        if t is None:
            dt = self._dt_for(agent)
            if dt is not None:
                t = steps * dt
        if t is not None:
            idx.append(rr.TimeColumn("sim_time", duration=t))
        return idx

    def _flush_agent(self, a: str) -> None:
        st = self._agents.get(a)
        if st is None or not st.rows:
            return
        rows, st.rows = st.rows, []
        if self.rec is None:
            return
        n = len(rows)
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=n)
        t = np.fromiter((r.t for r in rows), dtype=np.float64, count=n)
        idx = self._indexes(steps, a, t)
        base = f"agents/{a}"
        for f in _VECTORS:
            vals = np.stack([np.ravel(getattr(r, f)) for r in rows]).astype(np.float64, copy=False)
            self._send(f"{base}/{f}", idx, vals)
        for f, name in _SCALARS:
            vals = np.fromiter((float(getattr(r, f)) for r in rows), dtype=np.float64, count=n)
            self._send(f"{base}/{name}", idx, vals)
        for name, vec in (("x_bounds", st.x_bounds), ("u_bounds", st.u_bounds), ("x_r_bounds", st.x_r_bounds),
                          ("u_r_bounds", st.u_r_bounds), ("neg_W", st.neg_W)):
            if vec is not None and vec.size:
                self._send(f"{base}/{name}", idx, np.tile(vec, (n, 1)))

    def _flush_coord(self, a: str) -> None:
        rows = self._coord.get(a)
        if not rows:
            return
        self._coord[a] = []
        if self.rec is None:
            return
        n = len(rows)
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=n)
        idx = self._indexes(steps, a)
        for f in ("solve_ms", "step_ms", "failures"):
            self._style_once(f"coordinator/{f}/{a}", rr.SeriesLines(names=a, widths=1.5))
            self._send(f"coordinator/{f}/{a}", idx,
                       np.fromiter((float(getattr(r, f)) for r in rows), dtype=np.float64, count=n))
        # active_agents is global: one row per new step
        keep = []
        for r in rows:
            if r.header.step > self._active_last_step:
                self._active_last_step = r.header.step
                keep.append(r)
        if keep:
            s = np.array([r.header.step for r in keep], dtype=np.int64)
            self._style_once("coordinator/active_agents", rr.SeriesLines(names="active agents", widths=1.5))
            self._send("coordinator/active_agents", self._indexes(s, a),
                       np.array([float(r.active_agents) for r in keep]))

    def _flush_link(self, lk: tuple[str, str]) -> None:
        rows = self._links.get(lk)
        if not rows:
            return
        self._links[lk] = []
        if self.rec is None:
            return
        a, direction = lk
        n = len(rows)
        steps = np.fromiter((r.header.step for r in rows), dtype=np.int64, count=n)
        idx = self._indexes(steps, a)
        base = {"up": 0, "down": 1}.get(direction, 7)
        for f in ("loss_rate", "delay_ms", "dropped", "in_flight"):
            path = f"links/{a}/{direction}/{f}"
            col = _colors_at([base], 0.5 if f == "in_flight" else 0.0)
            self._style_once(path, rr.SeriesLines(names=f"{direction} {f}", colors=col,
                                                  widths=1.0 if f == "in_flight" else 1.5))
            self._send(path, idx, np.fromiter((float(getattr(r, f)) for r in rows), dtype=np.float64, count=n))


def _colors_at(index: Sequence[int], tint: float) -> list[list[int]]:
    if not index:
        return []
    c = _PALETTE[np.asarray(index) % len(_PALETTE)].astype(float)
    return (c + (255.0 - c) * tint).round().astype(int).tolist()


def _matrix_names(prefix: str, shape: tuple[int, ...]) -> list[str]:
    if len(shape) == 2:
        return [f"{prefix}[{i},{j}]" for i in range(shape[0]) for j in range(shape[1])]
    return [f"{prefix}{i}" for i in range(int(np.prod(shape)) if shape else 1)]


# --------------------------------------------------------------------------- runner


def run_dashboard(run_id: str, *, transport: Any, mode: str = "save", rrd_path: str | None = None,
                  stop: threading.Event, on_ready: Callable[[Dashboard], None] | None = None,
                  queue_size: int = 200_000, **options: Any) -> Dashboard:
    """Attach a :class:`Dashboard` to ``transport`` until ``stop`` is set; returns it closed.

    The transport callback only enqueues (it runs on Zenoh's thread); decoding and logging
    happen on the calling thread. A full queue drops the sample and counts it in
    ``dashboard.overflow``. ``options`` go to :class:`Dashboard`.
    """
    dash = Dashboard(run_id, mode=mode, rrd_path=rrd_path, **options)
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=queue_size)
    closing = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        if closing.is_set():
            return
        try:
            inbox.put_nowait((key, payload))
        except queue.Full:
            dash.overflow += 1

    handle = None
    try:
        handle = transport.subscribe(keys.all_telemetry(run_id), on_sample)
        if on_ready is not None:
            on_ready(dash)
        while not stop.is_set():
            try:
                key, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                dash.tick()
                continue
            dash.handle(key, payload)
    finally:
        closing.set()
        if handle is not None and hasattr(handle, "undeclare"):
            try:
                handle.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be gone
                pass
        while True:
            try:
                key, payload = inbox.get_nowait()
            except queue.Empty:
                break
            dash.handle(key, payload)
        dash.close()
    return dash
