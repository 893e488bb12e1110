"""The live dashboard: an observer of a run's telemetry (docs/dashboard.md).

A :class:`Dashboard` decodes telemetry samples (``cmda/<run>/tel/<kind>/<sender>``, see
:mod:`cmda.wire.keys`) through :func:`cmda.wire.validate.accept` (the message type the key's kind
carries, this run's id, and the sender the key names; other runs are ``ignored``, anything else
that fails is ``dropped`` and counted per reason), accounts for them per agent
(:class:`~cmda.dashboard.coverage.Coverage`: what arrived, and what a late dashboard missed), maps
them with a
:class:`~cmda.dashboard.mapping.TelemetryMapper` and sends what the mapping produces to a
:class:`~cmda.dashboard.sinks.Recording`: a :class:`~cmda.dashboard.sinks.RerunRecording` for the
modes ``save``, ``serve`` and ``spawn``, a :class:`~cmda.dashboard.sinks.NullRecording` for
``none`` (decode and count only), a :class:`~cmda.dashboard.notebook.NotebookRecording` for ``notebook``
(Rerun's inline viewer in a Jupyter kernel, live). The blueprint and styles come from
:mod:`cmda.dashboard.blueprint`.

Cost: rows are buffered per entity group and sent with ``send_columns`` every ``flush_every``
rows (or after ``max_latency_s``, or on :meth:`Dashboard.flush`), one vector ``Scalars`` entity
per quantity (never one entity per scalar). ``benchmarks/dashboard_overhead.py`` measures the
overhead.

:func:`run_dashboard` attaches a dashboard to a :class:`cmda.transport.base.Transport`;
``cmda dashboard`` is :mod:`cmda.commands.dashboard`.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from cmda.dashboard import peek as peek_mod
from cmda.dashboard.blueprint import build_blueprint, series_style, text_document
from cmda.dashboard.coverage import Coverage
from cmda.dashboard.fleetmap import FLEET_THRESHOLD, Bars, FleetMapper, Focus, Texts
from cmda.dashboard.mapping import (
    ColumnBatch,
    Document,
    Layout,
    LogLine,
    Output,
    SeriesStyle,
    TelemetryMapper,
)
from cmda.dashboard.peek import peek
from cmda.dashboard.sinks import MODES, NullRecording, Recording, RerunRecording
from cmda.scenario.experiment import Signals
from cmda.wire import keys, validate
from cmda.wire import messages as msg

TELEMETRY = (msg.AgentTelemetry, msg.CoordinatorTelemetry, msg.CoordinatorTick, msg.LinkTelemetry, msg.AgentInfo,
             msg.DesignInfo, msg.Event)
VIEWS = ("auto", "fleet", "agents")
# the per-agent rows the fleet view details only for focused agents: type -> (telemetry kind, agent of the message)
_ROWS: dict[type, tuple[str, Callable[[Any], str]]] = {
    msg.AgentTelemetry: ("agent", lambda m: m.header.sender), msg.AgentStatus: ("status", lambda m: m.header.sender),
    msg.CoordinatorTelemetry: ("coordinator", lambda m: m.agent),
    msg.LinkTelemetry: ("link", lambda m: m.link.partition("/")[0]),
}
_PEEKED = {peek_mod.AGENT: "agent", peek_mod.COORDINATOR: "coordinator", peek_mod.LINK: "link"}  # type id -> kind
# telemetry kind -> (the message type it carries, its sender: "key" = the key's last chunk, None = not checked)
KINDS: dict[str, tuple[type | tuple[type, ...], str | None]] = {
    "agent": (msg.AgentTelemetry, "key"), "agent_info": (msg.AgentInfo, "key"), "event": (msg.Event, "key"),
    "coordinator": ((msg.CoordinatorTelemetry, msg.CoordinatorTick), keys.COORDINATOR),
    "design": (msg.DesignInfo, keys.COORDINATOR),
    "link": (msg.LinkTelemetry, None),  # <agent>-up comes from the agent, <agent>-down from the coordinator
}


def _expectation(run_id: str, key: str) -> tuple[type | tuple[type, ...], str | None, bool]:
    """(accepted types, sender, is a telemetry key of this run) for a sample on ``key``."""
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == keys.ROOT and parts[2] == "tel" and parts[3] in KINDS:
        typ, sender = KINDS[parts[3]]
        return typ, (parts[4] if sender == "key" else sender), parts[1] == run_id
    return TELEMETRY, None, False


class Dashboard:
    """Decodes telemetry samples and logs them to one Rerun recording (see the module doc).

    Not thread-safe: call :meth:`handle`, :meth:`flush` and :meth:`close` from one thread
    (:func:`run_dashboard` does; the in-process runner calls ``handle`` from its pump loop).
    """

    def __init__(self, run_id: str, *, mode: str = "save", rrd_path: str | None = None,
                 grpc_port: int | None = None, web_port: int | None = None, application_id: str = "cmda",
                 agent_ids: Sequence[str] = (), flush_every: int = 256, max_latency_s: float = 0.5,
                 bind_ip: str = "127.0.0.1", web_viewer: bool = True, quiet: bool = False,
                 signals: Mapping[str, Signals] | None = None, notebook: Any = None, view: str = "auto",
                 focus: Sequence[str] = (), focus_max: int = 32, fleet_threshold: int = FLEET_THRESHOLD,
                 fleet_every: int = 1, couplings: Sequence[Any] = ()):
        if mode not in (*MODES, "notebook"):
            raise ValueError(f"mode: expected one of {(*MODES, 'notebook')}, got {mode!r}")
        if view not in VIEWS:
            raise ValueError(f"view: expected one of {VIEWS}, got {view!r}")
        self.view, self.fleet_threshold = view, int(fleet_threshold)
        self.couplings = tuple(c for c in couplings if getattr(c, "is_constraint", False))  # issue #27
        self._focus, self._focus_max = tuple(focus), int(focus_max)
        self.fleet_every = max(1, int(fleet_every))  # fleet view: decode unfocused rows of every n-th step only
        self.sampled_out = 0  # rows accounted for from their header only (fleet_every > 1)
        self._sizes: dict[tuple[int, str], int] = {}  # (type id, agent) -> payload size of its last decoded row
        self.fleet: FleetMapper | None = None  # the fleet view's mapping, once it is on
        self.run_id, self.application_id = run_id, application_id
        self.flush_every, self.max_latency_s = max(1, int(flush_every)), float(max_latency_s)
        self.quiet = quiet
        self.signals = dict(signals or {})  # names and units per agent id (series names, view titles)
        self.received = 0          # samples given to handle()
        self.dropped = 0           # undecodable (or inconsistent) samples, never raised
        self.overflow = 0          # run_dashboard: samples lost to a full inbox
        self.ignored = 0           # decodable but not for this dashboard (other run, not telemetry)
        self.rejected: dict[str, int] = {}  # dropped samples per reason (validate.reason, or "invalid")
        self.coverage = Coverage()  # per agent: what arrived (summary()), and what a late dashboard missed
        self.last_error: str | None = None
        self._last_flush = time.monotonic()
        self._closed = False
        known = max(len(set(agent_ids)), len(self.signals))  # the scenario's agents, when given
        crowd = known > self.fleet_threshold or bool(self.couplings)  # a coupled run: the fleet view's slack
        if mode != "none" and (view == "fleet" or (view == "auto" and crowd)):
            self._start_fleet(())
            agent_ids = sorted(self.fleet.focus)  # type: ignore[union-attr]
        self.recording: Recording
        if mode == "none":  # records nothing; its agents are only those seen (agent_ids are for the layout)
            self.mapper = TelemetryMapper(run_id, flush_every=self.flush_every, build=False)
            self.recording = NullRecording()
        elif mode == "notebook":  # Rerun's inline viewer in this (Jupyter) process, live, plus rrd_path
            from cmda.dashboard.notebook import NotebookRecording

            self.mapper = TelemetryMapper(run_id, flush_every=self.flush_every, agent_ids=agent_ids,
                                          signals=self.signals)
            self.recording = NotebookRecording(run_id, rrd_path=rrd_path or f"{run_id}.rrd",
                                               application_id=application_id, live=notebook,
                                               blueprint=self._blueprint(agent_ids), say=self._say)
        else:
            self.mapper = TelemetryMapper(run_id, flush_every=self.flush_every, agent_ids=agent_ids,
                                          signals=self.signals)
            self.recording = RerunRecording(run_id, mode=mode, rrd_path=rrd_path, grpc_port=grpc_port,
                                            web_port=web_port, application_id=application_id, bind_ip=bind_ip,
                                            web_viewer=web_viewer, blueprint=self._blueprint(agent_ids),
                                            say=self._say)
        self.samples: dict[str, int] = self.mapper.samples  # decoded samples of this run per message kind
        self.mode = self.recording.mode
        self.rrd_path = self.recording.rrd_path
        self.grpc_url = self.recording.grpc_url        # serve/spawn mode: the gRPC URL viewers connect to
        self.viewer_url = self.recording.viewer_url    # serve mode: the web viewer URL
        if self.viewer_url and not self.quiet:
            print(f"dashboard: web viewer at {self.viewer_url}", flush=True)

    # ----------------------------------------------------------------- public API

    @property
    def agents(self) -> list[str]:
        return self.coverage.agents if self.fleet is not None else self.mapper.agents

    def _start_fleet(self, detailed: Iterable[str]) -> None:
        """The fleet view on: the named agents and ``detailed`` (those already shown) keep their panels."""
        self.fleet = FleetMapper(self.run_id, focus=(*self._focus, *detailed), focus_max=self._focus_max,
                                 every=self.fleet_every, couplings=self.couplings)

    def _blueprint(self, agents: Iterable[str]) -> Any:
        return build_blueprint(agents, self.signals, fleet=self.fleet is not None, coupled=bool(self.couplings))

    @property
    def blueprints_sent(self) -> int:
        return self.recording.blueprints_sent

    def summary(self) -> dict[str, Any]:
        """The closing report as JSON data: the counters and, per agent, :meth:`Coverage.summary`."""
        return {"run_id": self.run_id, "mode": self.mode, "rrd": self.rrd_path, "received": self.received,
                "sampled_out": self.sampled_out, "dropped": self.dropped, "rejected": dict(self.rejected),
                "ignored": self.ignored,
                "overflow": self.overflow, "samples": dict(self.samples), "events": self.coverage.events,
                "agents": self.coverage.summary()}

    def handle(self, key: str, payload: bytes) -> None:
        """Decode one telemetry sample and buffer/log it. Never raises (bad input -> ``dropped``)."""
        self.received += 1
        if self._closed:
            self.ignored += 1
            return
        if self.fleet is not None and self.fleet_every > 1 and self._sampled_out(key, payload):
            return
        expect, sender, ours = _expectation(self.run_id, key)
        try:
            m = validate.accept(payload, expect=expect, run_id=self.run_id, sender=sender)
        except validate.DecodeError as exc:
            why = validate.reason(exc)
            if why == "wrong-run" or (why == "wrong-type" and not ours):
                self.ignored += 1  # another run's, or not telemetry at all
            else:
                self._drop(why, f"{key}: {exc}")
            return
        except Exception as exc:  # noqa: BLE001 - anything a hostile payload triggers
            self._drop("undecodable", f"{key}: {type(exc).__name__}: {exc}")
            return
        try:  # a coordinator tick holds the CoordinatorTelemetry of every agent it served (issue #22)
            parts = m.rows() if isinstance(m, msg.CoordinatorTick) else (m,)
            size = len(payload) // max(len(parts), 1)
            for part in parts:
                self._add(part, size)
        except Exception as exc:  # noqa: BLE001 - an observer must never take the caller down
            self._drop("invalid", f"{key}: {type(exc).__name__}: {exc}")
            return
        self.tick()

    def _sampled_out(self, key: str, payload: bytes) -> bool:
        """Fleet view, ``fleet_every > 1``: an unfocused agent's row of a step between two samples is only
        accounted for (from its header: :mod:`cmda.dashboard.peek`); anything unusual is left to ``accept``."""
        head = peek(payload, self.run_id)
        if head is None or head[2] % self.fleet_every == 0:
            return False
        tid, sender, step, extra = head
        parts = key.split("/")
        if len(parts) != 5 or parts[1] != self.run_id or parts[3] != _PEEKED.get(tid):
            return False
        if tid == peek_mod.AGENT:
            agent = sender
            if sender != parts[4]:
                return False
        elif tid == peek_mod.COORDINATOR:
            agent = extra
            if sender != keys.COORDINATOR or not agent:
                return False
        else:
            agent = extra.partition("/")[0]
        # an agent's rows have one size (fixed shapes and names): a row of another size is decoded (and checked)
        size = self._sizes.get((tid, extra if tid == peek_mod.LINK else agent))
        if size != len(payload) or self.fleet.detailed(agent):  # type: ignore[union-attr]
            return False
        kind = parts[3]
        self.mapper.samples[kind] = self.mapper.samples.get(kind, 0) + 1
        self.sampled_out += 1
        for note in self.coverage.add_row(kind, agent, step):
            self._say(note.text.removeprefix("[dashboard] "))
            self.recording.log_event(note)
        return True

    def _add(self, m: Any, size: int) -> None:
        """One decoded row of this run (``size``: its share of the payload's bytes)."""
        fleet = self.fleet
        row = _ROWS.get(type(m)) if fleet is not None else None
        if row is not None and self.fleet_every > 1:  # (type id, agent or link) as _sampled_out reads it
            self._sizes[(m.TYPE_ID, m.link if isinstance(m, msg.LinkTelemetry) else row[1](m))] = size
        if row is not None and not fleet.detailed(row[1](m)):  # type: ignore[union-attr]
            # the fleet view: aggregated, not detailed (a row of this run: accept() checked the run id)
            fleet.add(m)  # type: ignore[union-attr]
            took = True
            self.mapper.samples[row[0]] = self.mapper.samples.get(row[0], 0) + 1
        else:
            took = self.mapper.add(m)
            if took and fleet is not None:
                fleet.add(m)
        if took:
            notes = self.coverage.add(m)
            if fleet is None and self.view == "auto" and len(self.coverage) > self.fleet_threshold \
                    and self.mode != "none":
                self._start_fleet(self.mapper.agents)
                self._emit([Focus(tuple(sorted(self.fleet.focus)))])  # type: ignore[union-attr]
                self.fleet.add(m)  # type: ignore[union-attr]
            self._emit(self.mapper.drain())
            if self.fleet is not None:
                self._emit(self.fleet.drain())
            for note in notes:
                self._say(note.text.removeprefix("[dashboard] "))
                self.recording.log_event(note)
        else:
            self.ignored += 1

    def tick(self) -> None:
        """Flush if the oldest buffered row is older than ``max_latency_s`` (call it when idle)."""
        pending = self.mapper.pending or (self.fleet is not None and self.fleet.pending)
        if pending and time.monotonic() - self._last_flush > self.max_latency_s:
            self.flush()

    def flush(self) -> None:
        """Send every buffered row now (the fleet's open step stays open until a later step or close)."""
        self._emit(self.mapper.drain(force=True))
        if self.fleet is not None:
            self._emit(self.fleet.drain(force=True))
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush, close the recording (the .rrd gets its footer) and stop the web viewer."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.fleet is not None:
                self.fleet.finish()
            self.flush()
        except Exception as exc:  # noqa: BLE001 - still close the sinks so the file gets its footer
            self.last_error = f"flush: {type(exc).__name__}: {exc}"
            self._say(self.last_error)
        finally:
            self.recording.close()

    def __enter__(self) -> Dashboard:  # noqa: PYI034 - not subclassed
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- helpers

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(f"dashboard: {text}", file=sys.stderr, flush=True)

    def _drop(self, reason: str, detail: str) -> None:
        self.dropped += 1
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_error = detail

    def _emit(self, items: Iterable[Output]) -> None:
        rec = self.recording
        for item in items:
            if isinstance(item, ColumnBatch):
                rec.send(item)
            elif isinstance(item, SeriesStyle):
                rec.log_static(item.path, series_style(item))
            elif isinstance(item, Document):
                rec.log_static(item.path, text_document(item))
            elif isinstance(item, LogLine):
                rec.log_event(item)
            elif isinstance(item, Layout):
                if self.fleet is None:  # the fleet view's layout follows its focus, not every new agent
                    rec.send_blueprint(build_blueprint(item.agents, self.signals))
            elif isinstance(item, (Bars, Texts)):
                rec.send_fleet(item)
            elif isinstance(item, Focus):
                rec.send_blueprint(build_blueprint(item.agents, self.signals, fleet=True))
            else:  # pragma: no cover - every Output is handled above
                raise TypeError(f"not a mapping output: {type(item).__name__}")


# --------------------------------------------------------------------------- runner


def run_dashboard(run_id: str, *, transport: Any, mode: str = "save", rrd_path: str | None = None,
                  stop: threading.Event, on_ready: Callable[[Dashboard], None] | None = None,
                  token: str | None = None, queue_size: int = 200_000, **options: Any) -> Dashboard:
    """Attach a :class:`Dashboard` to ``transport`` until ``stop`` is set; returns it closed.

    The transport callback only enqueues (it runs on Zenoh's thread); decoding and logging
    happen on the calling thread. A full queue drops the sample and counts it in
    ``dashboard.overflow``. ``token``: a liveliness key declared right after the subscriber
    (``keys.alive(run, "dashboard", id)``: the launcher waits for it before it starts the
    agents, which then wait for their own publisher's matching status). ``options`` go to
    :class:`Dashboard`.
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
        if token is not None:
            transport.declare_token(token)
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
            except Exception:  # noqa: BLE001, S110 - the session may already be gone
                pass
        while True:
            try:
                key, payload = inbox.get_nowait()
            except queue.Empty:
                break
            dash.handle(key, payload)
        dash.close()
    return dash
