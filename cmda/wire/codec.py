"""Binary codec for :mod:`cmda.messages` (docs/protocol.md gives the byte layout).

Layout: ``b"CM"`` magic, ``u8`` message type (the class's ``TYPE_ID``), then the fields in declaration order,
little-endian: ``int`` -> i64, ``float`` -> f64, ``bool`` -> u8, ``str`` -> u16 length + UTF-8,
``ndarray`` -> u8 ndim, ndim x u32 dims, f64 data, ``bytes`` -> u32 length + raw bytes, and the
nested ``Header`` inline.

Chosen by measurement (benchmarks/codec.py, docs/protocol.md): it is the smallest on the wire
(0.4x JSON), as fast as JSON for an observation and about 3x faster for a command, exact for
floats including NaN, safe on untrusted bytes (unlike pickle, which is a little faster) and
simple to implement in any language. Anything that does not decode raises
:class:`DecodeError` (callers drop and count it).
"""

from __future__ import annotations

import dataclasses
import math
import struct
import typing

import numpy as np

from cmda.wire import messages as msg

MAGIC = b"CM"
_TYPE_ID = {cls: cls.TYPE_ID for cls in msg.MESSAGE_TYPES}
_BY_ID = {i: cls for cls, i in _TYPE_ID.items()}
if len(_BY_ID) != len(_TYPE_ID):  # pragma: no cover - guarded by the unit tests
    raise TypeError("cmda.wire.messages: two message types share a TYPE_ID")
_I64, _F64, _U8, _U16, _U32 = (struct.Struct(f) for f in ("<q", "<d", "<B", "<H", "<I"))


class DecodeError(ValueError):
    pass


def _kinds(cls: type) -> list[tuple[str, str]]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        h = hints[f.name]
        kind = {int: "i", float: "f", bool: "b", str: "s", np.ndarray: "a", bytes: "y", msg.Header: "h"}.get(h)
        if kind is None:  # pragma: no cover - guarded by the unit tests
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported field type {h}")
        out.append((f.name, kind))
    return out


_FIELDS = {cls: _kinds(cls) for cls in (*msg.MESSAGE_TYPES, msg.Header)}


def _enc(obj: object, parts: list[bytes]) -> None:
    for name, kind in _FIELDS[type(obj)]:
        v = getattr(obj, name)
        if kind == "i":
            parts.append(_I64.pack(int(v)))
        elif kind == "f":
            parts.append(_F64.pack(float(v)))
        elif kind == "b":
            parts.append(_U8.pack(1 if v else 0))
        elif kind == "s":
            b = str(v).encode()
            parts.append(_U16.pack(len(b)))
            parts.append(b)
        elif kind == "y":
            parts.append(_U32.pack(len(v)))
            parts.append(bytes(v))
        elif kind == "a":
            a = np.asarray(v, dtype="<f8")  # tobytes() is C order; keeps 0-d arrays 0-d
            parts.append(_U8.pack(a.ndim))
            parts.append(struct.pack(f"<{a.ndim}I", *a.shape))
            parts.append(a.tobytes())
        else:
            _enc(v, parts)


def encode(message: object) -> bytes:
    tid = _TYPE_ID.get(type(message))
    if tid is None:
        raise TypeError(f"encode: expected one of the cmda.messages types, got {type(message).__name__}")
    parts = [MAGIC, _U8.pack(tid)]
    _enc(message, parts)
    return b"".join(parts)


def _dec(cls: type, buf: memoryview, off: int) -> tuple[object, int]:
    vals = {}
    for name, kind in _FIELDS[cls]:
        if kind == "i":
            vals[name] = _I64.unpack_from(buf, off)[0]
            off += 8
        elif kind == "f":
            vals[name] = _F64.unpack_from(buf, off)[0]
            off += 8
        elif kind == "b":
            vals[name] = bool(_U8.unpack_from(buf, off)[0])
            off += 1
        elif kind == "s":
            n = _U16.unpack_from(buf, off)[0]
            off += 2
            if off + n > len(buf):
                raise DecodeError("truncated string")
            vals[name] = bytes(buf[off:off + n]).decode()
            off += n
        elif kind == "y":
            n = _U32.unpack_from(buf, off)[0]
            off += 4
            if off + n > len(buf):
                raise DecodeError("truncated bytes")
            vals[name] = bytes(buf[off:off + n])
            off += n
        elif kind == "a":
            nd = _U8.unpack_from(buf, off)[0]
            off += 1
            if nd > 4:
                raise DecodeError(f"array rank: expected <= 4, got {nd}")
            shape = struct.unpack_from(f"<{nd}I", buf, off)
            off += 4 * nd
            count = math.prod(shape)
            end = off + 8 * count
            if end > len(buf):
                raise DecodeError("truncated array")
            vals[name] = np.frombuffer(buf[off:end], dtype="<f8").reshape(shape).copy()
            off = end
        else:
            vals[name], off = _dec(msg.Header, buf, off)
    return cls(**vals), off


def decode(data: bytes, expect: type | None = None) -> object:
    """Decode one message; checks magic, type, protocol version and length."""
    buf = memoryview(data)
    if len(buf) < 3 or bytes(buf[:2]) != MAGIC:
        raise DecodeError("bad magic: expected b'CM'")
    cls = _BY_ID.get(buf[2])
    if cls is None:
        raise DecodeError(f"message type: expected one of {sorted(_BY_ID)}, got {buf[2]}")
    if expect is not None and cls is not expect:
        raise DecodeError(f"message type: expected {expect.__name__}, got {cls.__name__}")
    try:
        obj, off = _dec(cls, buf, 3)
    except (struct.error, UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError(f"malformed {cls.__name__}: {exc}") from None
    if off != len(buf):
        raise DecodeError(f"length: expected {off} bytes, got {len(buf)}")
    hdr = obj.header  # type: ignore[attr-defined]
    if hdr.version != msg.PROTOCOL_VERSION:
        raise DecodeError(f"protocol version: expected {msg.PROTOCOL_VERSION}, got {hdr.version}")
    return obj
