"""Shared node plumbing: message headers, decode-and-count, the inbox."""

from __future__ import annotations

import queue
import time
from typing import Any

from cmda.wire import codec
from cmda.wire.messages import PROTOCOL_VERSION, Header


class NodeBase:
    """Headers with a per-node sequence number; decoding that drops and counts bad input."""

    def __init__(self, run_id: str, sender: str):
        self.run_id, self.sender = run_id, sender
        self.seq = 0
        self.decode_errors = 0
        self.events: list[dict[str, Any]] = []
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()

    def header(self, step: int) -> Header:
        self.seq += 1
        return Header(PROTOCOL_VERSION, self.run_id, self.sender, self.seq, int(step), time.time())

    def decode(self, payload: bytes, expect: type | None = None) -> Any | None:
        try:
            return codec.decode(payload, expect)
        except codec.DecodeError as exc:
            self.decode_errors += 1
            if self.decode_errors <= 5:
                self.log("warn", f"dropped an undecodable message ({exc})")
            return None

    def log(self, level: str, text: str) -> None:
        self.events.append({"time": time.time(), "level": level, "text": text})

    def enqueue(self, key: str, payload: bytes) -> None:
        """Zenoh callback target: only enqueue, the node's thread does the work."""
        self.inbox.put((key, payload))
