"""The header of a telemetry payload without decoding its body: the fleet view's sampling (no rerun).

With ``fleet_every = k > 1`` the fleet view decodes the rows of agents that are not focused only
at every k-th step; the other rows are accounted for (counted, their step and agent) from their
header alone. :func:`peek` reads what :mod:`cmda.wire.codec` puts first (docs/protocol.md): the
magic, the type id, the header's version, run id, sender, seq and step, and for a coordinator or
link row the string field right after the header (its agent, its link). It checks the magic, the
version and the lengths and returns None on anything else, so a caller falls back to the full
:func:`cmda.wire.validate.accept` (which drops what is bad). If the message layout ever changes so
that these fields are not first, :data:`USABLE` is False and nothing is peeked.
"""

from __future__ import annotations

import dataclasses
import struct

from cmda.wire import messages as msg

_I64, _U16 = struct.Struct("<q"), struct.Struct("<H")
AGENT, COORDINATOR, LINK = msg.AgentTelemetry.TYPE_ID, msg.CoordinatorTelemetry.TYPE_ID, msg.LinkTelemetry.TYPE_ID


def _layout_ok() -> bool:
    head = [(f.name, f.type) for f in dataclasses.fields(msg.Header)][:5]
    first = [[f.name for f in dataclasses.fields(c)][:2] for c in (msg.AgentTelemetry, msg.CoordinatorTelemetry,
                                                                   msg.LinkTelemetry)]
    return ([n for n, _ in head] == ["version", "run_id", "sender", "seq", "step"]
            and first == [["header", "t"], ["header", "agent"], ["header", "link"]])


USABLE = _layout_ok()


def peek(payload: bytes, run_id: str) -> tuple[int, str, int, str] | None:
    """(type id, sender, step, agent or link string or "") of a row of run ``run_id``, else None."""
    if not USABLE:
        return None
    try:
        if payload[:2] != b"CM":
            return None
        tid = payload[2]
        if tid not in (AGENT, COORDINATOR, LINK) or _I64.unpack_from(payload, 3)[0] != msg.PROTOCOL_VERSION:
            return None
        off = 11
        strings = []
        for _ in range(2):  # run_id, sender
            n = _U16.unpack_from(payload, off)[0]
            off += 2
            if off + n > len(payload):
                return None
            strings.append(payload[off:off + n].decode())
            off += n
        if strings[0] != run_id:
            return None
        step = _I64.unpack_from(payload, off + 8)[0]  # after seq
        off += 8 + 8 + 8  # seq, step, send_time
        extra = ""
        if tid != AGENT:
            n = _U16.unpack_from(payload, off)[0]
            if off + 2 + n > len(payload):
                return None
            extra = payload[off + 2:off + 2 + n].decode()
        return tid, strings[1], int(step), extra
    except (struct.error, UnicodeDecodeError, IndexError):
        return None
