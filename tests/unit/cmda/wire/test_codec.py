"""Tests for cmda.codec: round trips of every message type and robust decoding."""

from __future__ import annotations

import dataclasses
import math
import struct
import typing

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cmda.wire import codec
from cmda.wire import messages as msg

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
ARRAYS = hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4), elements=ANY_FLOAT)
TEXT = st.text(max_size=40)
I64 = st.integers(-(2**63), 2**63 - 1)


def header_strategy(version=st.just(msg.PROTOCOL_VERSION)):
    return st.builds(msg.Header, version=version, run_id=TEXT, sender=TEXT, seq=I64, step=I64, send_time=ANY_FLOAT)


def message_strategy(cls: type) -> st.SearchStrategy:
    """Built from the dataclass annotations (independently of the codec's own field table)."""
    hints = typing.get_type_hints(cls)
    by_type = {int: I64, float: ANY_FLOAT, bool: st.booleans(), str: TEXT, np.ndarray: ARRAYS,
               bytes: st.binary(max_size=100), msg.Header: header_strategy()}
    return st.builds(cls, **{f.name: by_type[hints[f.name]] for f in dataclasses.fields(cls)})


ANY_MESSAGE = st.one_of(*[message_strategy(c) for c in msg.MESSAGE_TYPES])


def same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == np.float64 and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return a == b


def hdr(version=msg.PROTOCOL_VERSION) -> msg.Header:
    return msg.Header(version, "run-1", "a1", 17, 42, 1700000000.25)


EXAMPLES = [
    msg.Observation(hdr(), np.array([1.0, -2.0]), np.array([0.5]), 3, 1, np.array([0.25]), 1, False),
    msg.Command(hdr(), "0123456789abcdef", 9, 40, np.arange(6.0).reshape(3, 2), np.arange(8.0).reshape(4, 2),
                np.zeros(2), np.ones(2), True, 1.5, False),
    msg.AgentTelemetry(hdr(), 2.0, np.ones(2), np.zeros(2), np.ones(1), np.ones(1), np.zeros(1), np.ones(1),
                       np.arange(5.0).reshape(1, 5), 0.1, 0.2, 2, True, 3, float("nan")),
    msg.AgentInfo(hdr(), -np.ones(2), np.ones(2), -np.ones(1), np.ones(1), np.arange(5.0)[None], 0.05, 300),
    msg.DesignInfo(hdr(), "a1", -np.ones(2), np.ones(2), -np.ones(1), np.ones(1), np.zeros((101, 2)),
                   np.zeros((100, 1))),
    msg.CoordinatorTelemetry(hdr(), "a2", 1.0, 2.0, False, True, 4, 2),
    msg.LinkTelemetry(hdr(), "a1/up", 10, 8, 2, 1, 0, 0.2, float("nan")),
    msg.Event(hdr(), "warn", "coordinator lost — ünïcode ✓"),
]
if hasattr(msg, "Envelope"):
    EXAMPLES.append(msg.Envelope(hdr(), "a1/up", np.array([1.25, 1.3]), b"CM\x01\x00\xffraw"))
    EXAMPLES.append(msg.Envelope(hdr(), "a1/down", np.zeros(0), b""))
EXAMPLES += [
    msg.FallbackLaw(hdr(), "0123456789abcdef", np.zeros(2), np.ones(1), np.array([[-2.5, -3.5]]), np.eye(2),
                    280.5, 0.0, 0, np.zeros((4, 2)), np.zeros((3, 1))),
    msg.AgentStatus(hdr(), 2, 3.25, "0123456789abcdef", True, 1, 0, np.array([-10.0, 6.0]), 41, 40,
                    np.arange(20.0).reshape(20, 1), 7, 1),
    msg.FinalAck(hdr(), "0123456789abcdef"),
    msg.CoordinatorTick(hdr(), "a1,a2,a3", np.array([4.0, 5.0, 4.0]), np.array([0.1, 0.2, float("nan")]),
                        np.ones(3), np.array([1.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 1.0, 2.0]), 3, 0.7, 1, 2, 5),
    msg.ObservationBatch(hdr(), "a1,a2", np.array([5.0, 6.0]), np.array([3.0, 4.0]), np.array([1.25, 1.5]),
                         np.ones((2, 2)), np.ones((2, 1)), np.array([4.0, -1.0]), np.array([1.0, -1.0]),
                         np.zeros((2, 1)), np.array([1.0, -1.0]), np.array([0.0, 1.0])),
    msg.CommandBatch(hdr(), "0123456789abcdef", "a1", np.array([3.0]), np.array([3.0]), np.ones((1, 2, 1)),
                     np.ones((1, 3, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.ones(1), np.ones(1), np.zeros(1)),
]


def test_examples_cover_every_message_type():
    assert {type(m) for m in EXAMPLES} == set(msg.MESSAGE_TYPES)


def test_envelope_payload_round_trips_an_encoded_message():
    if not hasattr(msg, "Envelope"):
        pytest.skip("no Envelope message")
    inner = codec.encode(EXAMPLES[1])
    env = codec.decode(codec.encode(msg.Envelope(hdr(), "a1/down", np.array([2.0]), inner)), expect=msg.Envelope)
    assert env.payload == inner
    assert same(codec.decode(env.payload, expect=msg.Command), EXAMPLES[1])


@pytest.mark.parametrize("m", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_examples(m):
    data = codec.encode(m)
    assert data[:2] == b"CM"
    out = codec.decode(data)
    assert same(out, m)
    assert same(codec.decode(data, expect=type(m)), m)


@pytest.mark.parametrize("cls", msg.MESSAGE_TYPES, ids=lambda c: c.__name__)
@given(data=st.data())
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_round_trip_property(cls, data):
    m = data.draw(message_strategy(cls))
    out = codec.decode(codec.encode(m), expect=cls)
    assert same(out, m)


def test_zero_dimensional_array_round_trip():
    m = dataclasses.replace(EXAMPLES[0], x=np.array(3.5))
    assert codec.decode(codec.encode(m)).x.shape == ()


def test_decoded_arrays_are_writable_copies():
    data = codec.encode(EXAMPLES[0])
    out = codec.decode(data)
    out.x[0] = 99.0  # must not raise (frombuffer views are read-only) and must not alias the input
    assert codec.decode(data).x[0] == 1.0


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("m", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_truncation_raises_decode_error(m):
    data = codec.encode(m)
    for n in range(len(data)):
        with pytest.raises(codec.DecodeError):
            codec.decode(data[:n])


@pytest.mark.parametrize("m", EXAMPLES, ids=lambda m: type(m).__name__)
def test_trailing_bytes_rejected(m):
    with pytest.raises(codec.DecodeError, match="length"):
        codec.decode(codec.encode(m) + b"\x00")


@pytest.mark.parametrize("version", [0, 1, 3, -1, 2**40])
def test_wrong_protocol_version(version):
    m = dataclasses.replace(EXAMPLES[0], header=hdr(version))
    with pytest.raises(codec.DecodeError, match="protocol version"):
        codec.decode(codec.encode(m))


def test_wrong_expected_type():
    data = codec.encode(EXAMPLES[0])
    with pytest.raises(codec.DecodeError, match="expected Command, got Observation"):
        codec.decode(data, expect=msg.Command)


@pytest.mark.parametrize("tid", [0, len(msg.MESSAGE_TYPES) + 1, 255])
def test_unknown_type_id(tid):
    data = bytearray(codec.encode(EXAMPLES[0]))
    data[2] = tid
    with pytest.raises(codec.DecodeError, match="message type"):
        codec.decode(bytes(data))


@pytest.mark.parametrize("data", [b"", b"C", b"CM", b"XX\x01", b"cm\x01" + b"\x00" * 60, b"\x00" * 100])
def test_bad_magic_or_too_short(data):
    with pytest.raises(codec.DecodeError):
        codec.decode(data)


def _observation_x_offset(run_id: str, sender: str) -> int:
    """Byte offset of Observation.x (docs/protocol.md layout): magic, type, then the header."""
    return 3 + 8 + (2 + len(run_id.encode())) + (2 + len(sender.encode())) + 8 + 8 + 8


def test_layout_offset_matches():
    data = codec.encode(EXAMPLES[0])
    off = _observation_x_offset("run-1", "a1")
    assert data[off] == 1 and struct.unpack_from("<I", data, off + 1)[0] == 2
    assert struct.unpack_from("<2d", data, off + 5) == (1.0, -2.0)


@pytest.mark.parametrize("ndim, dims", [
    (5, (1, 1, 1, 1, 1)),                        # rank > 4
    (1, (10**9,)),                               # far more data than the buffer holds
    (4, (65536, 65536, 65536, 65536)),           # element count overflows 64 bits
    (4, (4294967295,) * 4),
    (3, (2**31, 2**31, 4)),                      # 2^64 elements: the count wraps to 0
])
def test_bad_array_header_raises_decode_error(ndim, dims):
    data = bytearray(codec.encode(EXAMPLES[0]))
    off = _observation_x_offset("run-1", "a1")
    patched = bytes(data[:off]) + struct.pack("<B", ndim) + struct.pack(f"<{len(dims)}I", *dims) + bytes(data[off + 5:])
    with pytest.raises(codec.DecodeError):
        codec.decode(patched)


def test_invalid_utf8_string():
    data = bytearray(codec.encode(msg.Event(hdr(), "info", "ab")))
    data[-2:] = b"\xff\xfe"
    with pytest.raises(codec.DecodeError):
        codec.decode(bytes(data))


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        codec.encode(hdr())
    with pytest.raises(TypeError):
        codec.encode({"x": 1})


def _decode_or_decode_error(data: bytes):
    try:
        out = codec.decode(data)
    except codec.DecodeError:
        return None
    assert type(out) in msg.MESSAGE_TYPES
    return out


@given(st.binary(max_size=300))
@settings(max_examples=400, deadline=None)
def test_random_bytes_only_raise_decode_error(data):
    _decode_or_decode_error(data)


@given(tid=st.integers(0, 255), tail=st.binary(max_size=300))
@settings(max_examples=400, deadline=None)
def test_random_bodies_after_valid_magic_only_raise_decode_error(tid, tail):
    _decode_or_decode_error(b"CM" + bytes([tid]) + tail)


@given(m=ANY_MESSAGE, data=st.data())
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_mutated_encodings_only_raise_decode_error(m, data):
    enc = bytearray(codec.encode(m))
    op = data.draw(st.sampled_from(["flip", "truncate", "insert", "overwrite"]))
    i = data.draw(st.integers(0, len(enc) - 1))
    if op == "flip":
        enc[i] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "truncate":
        enc = enc[:i]
    elif op == "insert":
        enc[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    else:
        chunk = data.draw(st.binary(min_size=1, max_size=16))
        enc[i:i + len(chunk)] = chunk
    _decode_or_decode_error(bytes(enc))
