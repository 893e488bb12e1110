"""Trace persistence and exact replay.

Format: JSON (optionally gzip when the path ends in ``.gz``).  Chosen over npz because
  * Python's json writes floats with repr(), so sent_at/deliver_at round-trip bit-exactly;
  * records mix ints, floats, None (step, deliver_at) and short strings (fate, reason), which
    JSON holds natively while npz would need sentinels or object arrays (pickle);
  * it is diffable and readable by any tool; ~60 bytes/record, fine for 10^6 records gzipped.

Layout: {"format": "cmda.netem.trace", "version": 1, "meta": {...}, "fields": [...],
         "records": [[seq, sent_at, step, fate, deliver_at, reason, duplicate, size], ...]}
"""

from __future__ import annotations

import gzip
import io
import json
import os
from collections import defaultdict
from dataclasses import fields
from typing import IO, Any, Iterable

from .link import Link, TraceRecord, _LinkCore

__all__ = ["save_trace", "load_trace", "ReplayLink", "TRACE_FORMAT"]

TRACE_FORMAT = "cmda.netem.trace"
_FIELDS = [f.name for f in fields(TraceRecord)]


def _to_doc(trace: Link | Iterable[TraceRecord], meta: dict[str, Any] | None) -> dict[str, Any]:
    m: dict[str, Any] = {}
    if isinstance(trace, Link):
        m.update(name=trace.name, seed=trace.seed, config=trace.config.model_dump(mode="json"))
        records = trace.trace
    elif isinstance(trace, _LinkCore):
        m.update(name=trace.name)
        records = trace.trace
    else:
        records = list(trace)
    if meta:
        m.update(meta)
    rows = [[getattr(r, k) for k in _FIELDS] for r in records]
    return {"format": TRACE_FORMAT, "version": 1, "meta": m, "fields": _FIELDS, "records": rows}


def save_trace(
    path_or_file: str | os.PathLike[str] | IO[Any],
    trace: Link | Iterable[TraceRecord],
    *,
    meta: dict[str, Any] | None = None,
) -> None:
    """Write a Link's trace (adds name/seed/config to meta) or a list of TraceRecords."""
    text = json.dumps(_to_doc(trace, meta), separators=(",", ":"), allow_nan=False)
    if isinstance(path_or_file, (str, os.PathLike)):
        p = os.fspath(path_or_file)
        if p.endswith(".gz"):
            with gzip.open(p, "wt", encoding="utf-8") as f:
                f.write(text)
        else:
            with open(p, "w", encoding="utf-8") as f:
                f.write(text)
    elif isinstance(path_or_file, io.TextIOBase):
        path_or_file.write(text)
    else:
        path_or_file.write(text.encode("utf-8"))


def load_trace(
    path_or_file: str | os.PathLike[str] | IO[Any], *, with_meta: bool = False
) -> list[TraceRecord] | tuple[list[TraceRecord], dict[str, Any]]:
    if isinstance(path_or_file, (str, os.PathLike)):
        p = os.fspath(path_or_file)
        opener = gzip.open if p.endswith(".gz") else open
        with opener(p, "rt", encoding="utf-8") as f:
            text = f.read()
    else:
        data = path_or_file.read()
        text = data.decode("utf-8") if isinstance(data, bytes) else data
    doc = json.loads(text)
    if doc.get("format") != TRACE_FORMAT:
        raise ValueError(f"expected format {TRACE_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != 1:
        raise ValueError(f"expected trace version 1, got {doc.get('version')!r}")
    idx = [doc["fields"].index(k) for k in _FIELDS]
    records = [TraceRecord(*(row[i] for i in idx)) for row in doc["records"]]
    return (records, doc.get("meta", {})) if with_meta else records


class ReplayLink(_LinkCore):
    """Same interface as Link; the k-th ``send`` replays the recorded fates of message seq k.

    A delivered copy gets deliver_at = now + (recorded deliver_at - recorded sent_at), which is the
    recorded deliver_at bit-for-bit when now equals the recorded sent_at.  ``strict=True``
    additionally requires now (and step) to match the recording.
    """

    def __init__(
        self,
        trace: Iterable[TraceRecord],
        name: str = "replay",
        *,
        strict: bool = False,
        record_trace: bool = True,
    ) -> None:
        super().__init__(name, record_trace)
        self.strict = strict
        self._by_seq: dict[int, list[TraceRecord]] = defaultdict(list)
        for r in trace:
            self._by_seq[r.seq].append(r)
        self._n_recorded = (max(self._by_seq) + 1) if self._by_seq else 0

    @classmethod
    def from_file(cls, path_or_file: Any, **kw: Any) -> "ReplayLink":
        records, meta = load_trace(path_or_file, with_meta=True)
        kw.setdefault("name", meta.get("name", "replay"))
        return cls(records, **kw)

    def tick(self, now: float, step: int | None = None) -> None:
        self._check_now(now)

    def send(self, payload: object, now: float, *, size: int = 0, step: int | None = None) -> None:
        now = self._check_now(now)
        seq = self._seq
        recs = self._by_seq.get(seq)
        if not recs:
            raise IndexError(f"replay trace {self.name!r} exhausted: no record for message seq {seq}")
        self._seq += 1
        self._sent += 1
        for r in recs:
            if self.strict and (r.sent_at != now or r.step != step):
                raise ValueError(
                    f"expected send at sent_at={r.sent_at!r}, step={r.step!r} for seq {seq}, "
                    f"got now={now!r}, step={step!r}"
                )
            if r.duplicate:
                self._duplicated += 1
            else:
                self._note_original(r.fate == "dropped")
            if r.fate == "dropped":
                self._drop(seq, now, step, size, r.duplicate, r.reason)
            else:
                assert r.deliver_at is not None
                tts = r.deliver_at if now == r.sent_at else now + (r.deliver_at - r.sent_at)
                if r.reason == "reorder":
                    self._gap_reordered += 1
                self._schedule(payload, seq, now, step, size, r.duplicate, tts, r.reason)
