"""The one gate every node passes its input through: decode, then check, or reject with a reason.

:func:`accept` decodes a payload (magic, type, protocol version, exact length: :mod:`cmda.wire.codec`)
and checks what the codec cannot: the message type the receiver expects on that key, the run id,
and the sender the key names. Anything else raises a :class:`cmda.wire.codec.DecodeError`
whose :func:`reason` names why, so that a node drops the message and counts it per reason.
"""

from __future__ import annotations

from typing import TypeVar

from cmda.wire import codec
from cmda.wire.codec import DecodeError

M = TypeVar("M")

__all__ = ["DecodeError", "Rejected", "WrongRun", "WrongSender", "WrongType", "accept", "reason"]


class Rejected(DecodeError):
    """A message that decodes but is not acceptable here."""

    reason = "invalid"


class WrongType(Rejected):
    reason = "wrong-type"


class WrongRun(Rejected):
    reason = "wrong-run"


class WrongSender(Rejected):
    reason = "wrong-sender"


def reason(exc: DecodeError) -> str:
    """The counter name of a rejection (``undecodable`` for what the codec refused)."""
    return getattr(exc, "reason", "undecodable")


def accept(payload: bytes, *, expect: type[M] | tuple[type, ...], run_id: str | None,
           sender: str | None = None) -> M:
    """Decode ``payload`` and check it; raises :class:`DecodeError` (a :class:`Rejected` subclass if it decoded).

    ``expect``: the accepted message type(s); ``run_id``: the receiver's run (None: any);
    ``sender``: the sender the key expression names (None: any).
    """
    msg = codec.decode(payload)
    if not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else " or ".join(t.__name__ for t in expect)
        raise WrongType(f"message type: expected {names}, got {type(msg).__name__}")
    hdr = msg.header  # type: ignore[attr-defined]
    if run_id is not None and hdr.run_id != run_id:
        raise WrongRun(f"run id: expected {run_id!r}, got {hdr.run_id!r}")
    if sender is not None and hdr.sender != sender:
        raise WrongSender(f"sender: expected {sender!r} (the key's), got {hdr.sender!r}")
    return msg  # type: ignore[return-value]
