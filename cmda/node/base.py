"""Shared node plumbing: message headers, accept-or-drop-and-count, the inbox."""

from __future__ import annotations

import queue
import time
from typing import Any

from cmda.wire import validate
from cmda.wire.messages import PROTOCOL_VERSION, Header


class NodeBase:
    """Headers with a per-node sequence number; decoding that drops and counts bad input."""

    def __init__(self, run_id: str, sender: str):
        self.run_id, self.sender = run_id, sender
        self.seq = 0
        self.decode_errors = 0  # every dropped message
        self.rejected: dict[str, int] = {}  # dropped messages per reason
        self.events: list[dict[str, Any]] = []
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()

    def header(self, step: int) -> Header:
        self.seq += 1
        return Header(PROTOCOL_VERSION, self.run_id, self.sender, self.seq, int(step), time.time())

    def accept(self, payload: bytes, expect: type | tuple[type, ...], *, sender: str | None = None) -> Any | None:
        """The decoded, checked message (:func:`cmda.wire.validate.accept`), or None: dropped and counted."""
        try:
            return validate.accept(payload, expect=expect, run_id=self.run_id, sender=sender)
        except validate.DecodeError as exc:
            self.reject(validate.reason(exc), str(exc))
            return None

    def reject(self, reason: str, detail: str) -> None:
        """Count a dropped message under ``reason``; the first few of each reason are logged."""
        self.decode_errors += 1
        n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if n <= 5:
            self.log("warn", f"dropped a message ({reason}: {detail})")

    def log(self, level: str, text: str) -> None:
        self.events.append({"time": time.time(), "level": level, "text": text})

    def enqueue(self, key: str, payload: bytes) -> None:
        """Zenoh callback target: only enqueue, the node's thread does the work."""
        self.inbox.put((key, payload))
