"""Shared node plumbing: message headers, accept-or-drop-and-count, the inbox.

Every dropped message is counted per reason (``rejected``; ``decode_errors`` is their total) and
reported at most once per reason per :data:`LOG_INTERVAL` seconds: the first drop of a reason at
once, later ones as one line with the count since the last report. Reports go through
:meth:`NodeBase.event`, which a node overrides to also publish them (``tel/event/<node>``), so
they are visible in telemetry as well as in the node's record (``metrics.json``).
"""

from __future__ import annotations

import queue
import time
from typing import Any, Callable

from cmda.wire import validate
from cmda.wire.messages import PROTOCOL_VERSION, Header

LOG_INTERVAL = 10.0  # seconds between two reports of the same drop reason
_DETAIL = 200        # characters of a rejection's detail kept in a report


class NodeBase:
    """Headers with a per-node sequence number; decoding that drops and counts bad input."""

    def __init__(self, run_id: str, sender: str, *, monotonic: Callable[[], float] = time.monotonic):
        self.run_id, self.sender = run_id, sender
        self.seq = 0
        self.decode_errors = 0  # every dropped message
        self.rejected: dict[str, int] = {}  # dropped messages per reason
        self.events: list[dict[str, Any]] = []
        # SimpleQueue (C): a put/get handoff between the transport's thread and the node's costs a quarter of
        # queue.Queue's (43 vs 160 us measured here at load 9, benchmarks/roundtrip.py, issue #22)
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._monotonic = monotonic
        self._reported: dict[str, tuple[float, int]] = {}  # reason -> (when last reported, count then)

    def header(self, step: int) -> Header:
        self.seq += 1
        return Header(PROTOCOL_VERSION, self.run_id, self.sender, self.seq, int(step), time.time())

    def accept(self, payload: bytes, expect: type | tuple[type, ...], *, sender: str | None = None,
               max_bytes: int | None = None) -> Any | None:
        """The decoded, checked message (:func:`cmda.wire.validate.accept`), or None: dropped and counted."""
        try:
            return validate.accept(payload, expect=expect, run_id=self.run_id, sender=sender, max_bytes=max_bytes)
        except validate.DecodeError as exc:
            self.reject(validate.reason(exc), str(exc))
            return None

    def reject(self, reason: str, detail: str, *, level: str = "warn") -> None:
        """Count a dropped message under ``reason``; reported once per reason per :data:`LOG_INTERVAL`."""
        self.decode_errors += 1
        n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        now = self._monotonic()
        last = self._reported.get(reason)
        if last is None:
            self._reported[reason] = (now, n)
            self.event(level, f"dropped a message ({reason}: {detail[:_DETAIL]})")
        elif now - last[0] >= LOG_INTERVAL:
            self._reported[reason] = (now, n)
            self.event(level, f"dropped {n - last[1]} more messages ({reason}) in the last {now - last[0]:.0f} s, "
                               f"{n} in all; the latest: {detail[:_DETAIL]}")

    def log(self, level: str, text: str) -> None:
        self.events.append({"time": time.time(), "level": level, "text": text})

    def event(self, level: str, text: str) -> None:
        """Record an event; nodes override this to publish it as telemetry too."""
        self.log(level, text)

    def enqueue(self, key: str, payload: bytes) -> None:
        """Zenoh callback target: only enqueue, the node's thread does the work."""
        self.inbox.put((key, payload))
