"""Rerun's inline notebook viewer (the ``rerun-notebook`` package), through Rerun's public API only.

Live: a :class:`LiveViewer` is a ``rerun.notebook.Viewer`` bound to its own ``rr.RecordingStream``
(``Viewer(recording=...)``: every chunk logged from then on is sent to the widget), shown in the cell
that makes it. The widget takes data only once its JavaScript has loaded and said so, and a Jupyter
kernel handles that message between cells, not while a cell runs (ipykernel 7 has no way to poll it
meanwhile); so the run that streams into it runs in the background (:func:`cmda.start`) and waits,
bounded, until the viewer reports that it opened the recording (``Viewer.on_event``:
``RecordingOpenEvent``) before its first step. :class:`NotebookRecording` is the dashboard's recording
for mode ``notebook``: the live viewer's stream plus a second stream with a ``FileSink``
(``run.rrd``), the saved form of the same recording. Without a viewer given (``cmda.run`` in a cell)
it makes one and does not wait: the widget then gets the rows when the cell ends.

After the run: :func:`show_recording` shows a saved ``run.rrd`` (bytes) in a new widget: the file is
read with ``rerun.chunk.RrdReader`` and its chunks are sent with ``RecordingStream.send_chunks``; the
layout is rebuilt from the agents (a blueprint is not a chunk of the recording).

The widget loads its JavaScript from Rerun's CDN unless ``RERUN_NOTEBOOK_ASSET`` says otherwise
(``serve-local``: from the kernel, offline).
"""

from __future__ import annotations

import os
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import rerun as rr

from cmda.dashboard.blueprint import build_blueprint
from cmda.dashboard.mapping import ColumnBatch, LogLine
from cmda.dashboard.sinks import RerunRecording, StreamLog
from cmda.scenario.experiment import Signals

DEFAULT_HEIGHT = 640


OPEN_TIMEOUT_S = 15.0  # how long a run waits for the viewer to report that it opened the recording


def _in_kernel() -> bool:
    """True inside an IPython kernel (a notebook), where a widget can answer."""
    try:
        from IPython import get_ipython
    except ImportError:  # pragma: no cover - rerun-notebook needs IPython
        return False
    ip = get_ipython()
    return ip is not None and getattr(ip, "kernel", None) is not None


def _viewer(rec: rr.RecordingStream, blueprint: Any, width: int | str, height: int | str) -> Any:
    try:
        from rerun.notebook import Viewer
    except ImportError as exc:  # pragma: no cover - the notebook extra
        raise RuntimeError("viewer 'notebook': needs the rerun-notebook package (pip install -e '.[notebook]')") \
            from exc
    return Viewer(width=width, height=height, recording=rec, blueprint=blueprint)  # type: ignore[arg-type]


class LiveViewer:
    """An inline viewer shown in the calling cell, with its own recording stream (``rec``), that says
    when it has opened the recording (``opened``, set from the widget's ``RecordingOpenEvent``)."""

    def __init__(self, name: str, *, width: int | str = "auto", height: int | str = DEFAULT_HEIGHT,
                 application_id: str = "cmda"):
        from rerun.notebook import RecordingOpenEvent

        self.recording_id = str(uuid.uuid4())
        self.rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        self.opened = threading.Event()
        self.viewer = _viewer(self.rec, None, width, height)
        self.viewer.on_event(lambda e: self.opened.set() if isinstance(e, RecordingOpenEvent) else None)
        self.rec.send_recording_name(name)  # the first data: the widget opens the recording on it
        self.viewer.display()

    def wait_open(self, timeout: float = OPEN_TIMEOUT_S) -> bool:
        """Wait (at most ``timeout`` s) until the widget opened the recording; outside a Jupyter kernel
        no widget will ever say so: False at once."""
        return self.opened.wait(timeout) if _in_kernel() else False

    def _ipython_display_(self) -> None:
        self.viewer.display()


class NotebookRecording:
    """The live notebook viewer plus ``run.rrd`` (a :class:`~cmda.dashboard.sinks.Recording`)."""

    mode = "notebook"
    grpc_url: str | None = None
    viewer_url: str | None = None

    def __init__(self, run_id: str, *, rrd_path: str, blueprint: Any, live: LiveViewer | None = None,
                 application_id: str = "cmda", open_timeout: float = OPEN_TIMEOUT_S,
                 say: Callable[[str], None] = lambda text: None):
        self.file = RerunRecording(run_id, mode="save", rrd_path=rrd_path, application_id=application_id,
                                   blueprint=blueprint, say=say)
        self.rrd_path = self.file.rrd_path
        waits = live is not None and _in_kernel()
        self.live_viewer = live if live is not None else LiveViewer(run_id, application_id=application_id)
        self.live = StreamLog(self.live_viewer.rec)
        self.live.send_blueprint(blueprint)
        if waits and not self.live_viewer.wait_open(open_timeout):
            say(f"the notebook viewer did not report within {open_timeout:g} s that it opened the recording; "
                f"running anyway (it gets the rows once it has loaded)")

    @property
    def viewer(self) -> Any:
        return self.live_viewer.viewer

    @property
    def blueprints_sent(self) -> int:
        return self.file.blueprints_sent

    def send(self, batch: ColumnBatch) -> None:
        self.file.send(batch)
        self.live.send(batch)

    def send_fleet(self, item: Any) -> None:
        self.file.send_fleet(item)
        self.live.send_fleet(item)

    def log_static(self, path: str, archetype: Any) -> None:
        self.file.log_static(path, archetype)
        self.live.log_static(path, archetype)

    def log_event(self, line: LogLine) -> None:
        self.file.log_event(line)
        self.live.log_event(line)

    def send_blueprint(self, blueprint: Any) -> None:
        self.file.send_blueprint(blueprint)
        self.live.send_blueprint(blueprint)

    def close(self) -> None:
        """Flush both streams (the widget gets the last rows; ``run.rrd`` its footer)."""
        try:
            self.live.rec.flush(timeout_sec=10.0)
        finally:
            self.file.close()


def show_recording(rrd: bytes, agent_ids: Iterable[str], signals: Mapping[str, Signals] | None = None, *,
                   width: int | str = "auto", height: int | str = DEFAULT_HEIGHT,
                   application_id: str = "cmda") -> None:
    """Show a saved recording (the bytes of a ``run.rrd``) in a new inline viewer, in the calling cell."""
    from rerun.chunk import RrdReader

    fd, path = tempfile.mkstemp(suffix=".rrd", prefix="cmda-show-")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(rrd)
        chunks = RrdReader(path).stream().collect()
    finally:
        os.unlink(path)
    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
    viewer = _viewer(rec, build_blueprint(agent_ids, signals), width, height)
    viewer.display()
    rec.send_chunks(chunks)
    rec.flush(timeout_sec=10.0)
