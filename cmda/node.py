"""Shared node plumbing: message headers, decode-and-count, the inbox, recording to disk."""

from __future__ import annotations

import json
import os
import queue
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cmda import codec
from cmda.messages import PROTOCOL_VERSION, Header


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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_record(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """One node's record: ``<path>.npz`` (arrays) and ``<path>.json`` (counters, events)."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path.with_suffix(".npz"), buf.getvalue())
    atomic_write_bytes(path.with_suffix(".json"), json.dumps(meta, indent=2, default=_json_default).encode())


def load_record(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path.with_suffix(".npz")) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(path.with_suffix(".json").read_text())
    return arrays, meta


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def percentiles(values: list[float] | np.ndarray) -> dict[str, float | None]:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}
