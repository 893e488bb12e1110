"""Where the dashboard's data goes: one Rerun recording per run, and the web viewer process.

A :class:`Recording` takes column batches, static archetypes, event lines and blueprints.
:class:`RerunRecording` logs them to ONE explicit ``rr.RecordingStream(application_id,
recording_id=run_id)``, so a run is one recording whatever the number of processes; its sinks
(``mode``):

* ``save``  -> ``FileSink(rrd_path)`` (with a footer once :meth:`RerunRecording.close` ran);
* ``serve`` -> ``GrpcServerSink(bind_ip="127.0.0.1")`` plus a :class:`WebViewer` process (the real
  ``rerun`` binary of the ``rerun_cli`` wheel, ``--serve-web --bind 127.0.0.1``); also a
  ``FileSink`` when ``rrd_path`` is given;
* ``spawn`` -> the native viewer when a display exists, otherwise ``save`` (with a message).

:class:`NullRecording` is mode ``none``: it records nothing. The notebook viewer (mode ``notebook``,
Python only) is :mod:`cmda.dashboard.notebook`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import rerun as rr

from cmda.dashboard.fleetmap import Bars, Texts
from cmda.dashboard.mapping import ColumnBatch, LogLine
from cmda.transport.base import free_port

MODES = ("save", "serve", "spawn", "none")
_LEVELS = {"INFO": rr.TextLogLevel.INFO, "WARN": rr.TextLogLevel.WARN, "ERROR": rr.TextLogLevel.ERROR}


class Recording(Protocol):
    """Where a dashboard sends what its mapping produces (one recording of one run)."""

    mode: str                   # the sinks actually opened (spawn without a display is "save")
    rrd_path: str | None        # the .rrd written, if any
    grpc_url: str | None        # serve/spawn: the gRPC URL viewers connect to
    viewer_url: str | None      # serve: the web viewer's URL
    blueprints_sent: int        # the initial blueprint counts

    def send(self, batch: ColumnBatch) -> None: ...
    def send_fleet(self, item: Bars | Texts) -> None: ...  # a fleet histogram, or the worst-agents table
    def log_static(self, path: str, archetype: Any) -> None: ...
    def log_event(self, line: LogLine) -> None: ...
    def send_blueprint(self, blueprint: Any) -> None: ...
    def close(self) -> None: ...


class NullRecording:
    """Mode ``none``: records nothing (the dashboard only decodes and counts)."""

    mode = "none"
    rrd_path: str | None = None
    grpc_url: str | None = None
    viewer_url: str | None = None
    blueprints_sent = 0

    def send(self, batch: ColumnBatch) -> None:
        pass

    def send_fleet(self, item: Bars | Texts) -> None:
        pass

    def log_static(self, path: str, archetype: Any) -> None:
        pass

    def log_event(self, line: LogLine) -> None:
        pass

    def send_blueprint(self, blueprint: Any) -> None:
        pass

    def close(self) -> None:
        pass


class StreamLog:
    """Logs the mapping's outputs to one ``rr.RecordingStream`` (whatever its sinks): column batches,
    static archetypes, event lines, blueprints. :class:`RerunRecording` adds the sinks of a mode; the
    notebook viewer (:mod:`cmda.dashboard.notebook`) logs a second stream bound to its widget."""

    def __init__(self, rec: rr.RecordingStream):
        self.rec = rec
        self.blueprints_sent = 0
        self._index_key: tuple[Any, Any] | None = None
        self._index: list[rr.TimeColumn] = []

    def _indexes(self, batch: ColumnBatch) -> list[rr.TimeColumn]:
        # the batches of one flush share their index arrays: build the time columns once for them
        key = (batch.steps, batch.sim_time)
        if self._index_key is None or key[0] is not self._index_key[0] or key[1] is not self._index_key[1]:
            idx = [rr.TimeColumn("step", sequence=batch.steps)]
            if batch.sim_time is not None:
                idx.append(rr.TimeColumn("sim_time", duration=batch.sim_time))
            self._index_key, self._index = key, idx
        return self._index

    def send(self, batch: ColumnBatch) -> None:
        self.rec.send_columns(batch.path, indexes=self._indexes(batch),
                              columns=rr.Scalars.columns(scalars=batch.values))

    def send_fleet(self, item: Bars | Texts) -> None:
        """A histogram (one ``BarChart`` row: rare, every few steps) or the worst-agents table (columns)."""
        if isinstance(item, Texts):
            idx = [rr.TimeColumn("step", sequence=item.steps)]
            if item.sim_time is not None:
                idx.append(rr.TimeColumn("sim_time", duration=item.sim_time))
            self.rec.send_columns(item.path, indexes=idx,
                                  columns=rr.TextDocument.columns(text=item.texts, media_type=["text/markdown"]
                                                                  * len(item.texts)))
            return
        self.rec.set_time("step", sequence=item.step)
        if item.sim_time is not None:
            self.rec.set_time("sim_time", duration=item.sim_time)
        try:
            e = item.edges
            self.rec.log(item.path, rr.BarChart(item.values, abscissa=(e[:-1] + e[1:]) / 2, widths=np.diff(e)))
        finally:
            self.rec.reset_time()

    def log_static(self, path: str, archetype: Any) -> None:
        self.rec.log(path, archetype, static=True)

    def log_event(self, line: LogLine) -> None:
        self.rec.set_time("step", sequence=line.step)
        try:
            self.rec.log("events", rr.TextLog(line.text, level=_LEVELS.get(line.level, rr.TextLogLevel.INFO)))
        finally:
            self.rec.reset_time()

    def send_blueprint(self, blueprint: Any) -> None:
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)
        self.blueprints_sent += 1


class RerunRecording(StreamLog):
    """One ``rr.RecordingStream`` with the sinks of ``mode`` (see the module doc).

    ``blueprint`` is the default layout the sinks start with; ``say`` reports what the user
    should know (the spawn fallback, a flush that failed on close).
    """

    def __init__(self, run_id: str, *, mode: str = "save", rrd_path: str | None = None,
                 grpc_port: int | None = None, web_port: int | None = None, application_id: str = "cmda",
                 bind_ip: str = "127.0.0.1", web_viewer: bool = True, blueprint: Any = None,
                 say: Callable[[str], None] = lambda text: None):
        if mode not in MODES or mode == "none":
            raise ValueError(f"mode: expected one of {MODES[:-1]}, got {mode!r}")
        self._say = say
        self.rrd_path: str | None = None
        self.grpc_url: str | None = None
        self.viewer_url: str | None = None
        self._stack = contextlib.ExitStack()  # the web viewer, stopped on close
        super().__init__(rr.RecordingStream(application_id, recording_id=run_id))
        if mode == "spawn" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            rrd_path = rrd_path or f"{run_id}.rrd"
            say(f"no DISPLAY/WAYLAND_DISPLAY: cannot spawn the native viewer; saving to {rrd_path} "
                f"instead (replay it with `rerun {rrd_path}`, or use --viewer serve)")
            mode = "save"
        self.mode = mode
        try:
            self._open_sinks(run_id, mode, rrd_path, grpc_port, web_port, bind_ip, web_viewer, blueprint)
        except BaseException:
            try:
                self._stack.close()
            finally:
                self.rec.disconnect()
            raise
        self.blueprints_sent = 1

    def _open_sinks(self, run_id: str, mode: str, rrd_path: str | None, grpc_port: int | None,
                    web_port: int | None, bind_ip: str, web_viewer: bool, bp: Any) -> None:
        if mode == "save":
            self.rrd_path = rrd_path or f"{run_id}.rrd"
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
                viewer = self._stack.enter_context(WebViewer(self.grpc_url, bind_ip=bind_ip,
                                                             port=web_port or free_port()))
                self.viewer_url = viewer.url
        elif mode == "spawn":
            port = grpc_port or 9876
            self.rec.spawn(port=port, connect=False)
            self.grpc_url = f"rerun+http://127.0.0.1:{port}/proxy"
            sinks = [rr.GrpcSink(self.grpc_url)]
            if rrd_path:
                self.rrd_path = rrd_path
                sinks.append(rr.FileSink(rrd_path))
            self.rec.set_sinks(*sinks, default_blueprint=bp)

    def close(self) -> None:
        """Flush and disconnect (the .rrd gets its footer), then stop the web viewer."""
        try:
            try:
                self.rec.flush(timeout_sec=10.0)
            except Exception as exc:  # noqa: BLE001 - e.g. a gRPC sink that never connected
                self._say(f"flush: {exc}")
            self.rec.disconnect()
        finally:
            self._stack.close()


# --------------------------------------------------------------------------- web viewer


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


class WebViewer:
    """The Rerun web viewer of ``grpc_url`` as a child process, for ``with``.

    Entering starts it and waits (up to ``timeout`` s) until its port accepts connections
    (``RuntimeError`` otherwise); ``url`` is then the page to open. It runs in its own process
    group (stopped with ``killpg``) and dies with the process that started it, even on SIGKILL.
    """

    def __init__(self, grpc_url: str, *, bind_ip: str = "127.0.0.1", port: int, timeout: float = 20.0):
        self.grpc_url, self.bind_ip, self.port, self.timeout = grpc_url, bind_ip, port, timeout
        self.url: str | None = None
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> WebViewer:
        cmd = [real_rerun_binary(), "--serve-web", "--bind", self.bind_ip, "--web-viewer-port", str(self.port),
               self.grpc_url]
        parent = os.getpid()
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True,
                                      preexec_fn=lambda: _die_with_parent(parent))  # noqa: PLW1509 - see _LIBC
        host = "127.0.0.1" if self.bind_ip in ("0.0.0.0", "::") else self.bind_ip
        if not _wait_port(host, self.port, self.timeout, self._proc):
            rc = self._proc.poll()
            self.stop()
            raise RuntimeError(f"the rerun web viewer did not come up on {host}:{self.port} (rc={rc}): {cmd}")
        self.url = f"http://{host}:{self.port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        p, self._proc = self._proc, None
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
