"""cmda.wire.validate.accept: the gate every node passes its input through."""

from __future__ import annotations

import numpy as np
import pytest

from cmda.wire import codec, validate
from cmda.wire import messages as m


def _obs(run: str = "r1", sender: str = "a1") -> bytes:
    h = m.Header(m.PROTOCOL_VERSION, run, sender, 1, 0, 0.0)
    return codec.encode(m.Observation(h, np.zeros(2), np.zeros(1), -1, -1, np.zeros(1), -1, False))


def test_accepts_the_expected_message():
    o = validate.accept(_obs(), expect=m.Observation, run_id="r1", sender="a1")
    assert isinstance(o, m.Observation) and o.header.sender == "a1"
    assert isinstance(validate.accept(_obs(), expect=(m.Command, m.Observation), run_id=None), m.Observation)


@pytest.mark.parametrize("payload,kwargs,exc,reason", [
    (_obs(), {"expect": m.Command, "run_id": "r1"}, validate.WrongType, "wrong-type"),
    (_obs(run="other"), {"expect": m.Observation, "run_id": "r1"}, validate.WrongRun, "wrong-run"),
    (_obs(sender="a2"), {"expect": m.Observation, "run_id": "r1", "sender": "a1"}, validate.WrongSender,
     "wrong-sender"),
    (b"garbage", {"expect": m.Observation, "run_id": "r1"}, codec.DecodeError, "undecodable"),
    (_obs()[:-3], {"expect": m.Observation, "run_id": "r1"}, codec.DecodeError, "undecodable"),
])
def test_rejections_name_their_reason(payload, kwargs, exc, reason):
    with pytest.raises(exc) as info:
        validate.accept(payload, **kwargs)
    assert isinstance(info.value, codec.DecodeError)
    assert validate.reason(info.value) == reason
