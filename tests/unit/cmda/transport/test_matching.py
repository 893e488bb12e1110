"""``Transport.has_subscribers``: the in-process bus answers from its subscriptions, Zenoh from its publisher
matching status (two sessions on loopback)."""

from __future__ import annotations

import time

import pytest

from cmda.transport.base import free_port
from cmda.transport.inproc import InprocBus, InprocTransport

KEY = "cmda/r1/tel/coordinator/coordinator"


def test_inproc_answers_from_the_bus_subscriptions():
    bus = InprocBus()
    pub, obs = InprocTransport(bus, "coordinator"), InprocTransport(bus, "dashboard")
    assert not pub.has_subscribers(KEY)
    obs.subscribe("cmda/r1/tel/agent/*", lambda k, p: None)
    assert not pub.has_subscribers(KEY)  # another kind of telemetry
    obs.subscribe("cmda/r1/tel/**", lambda k, p: None)
    assert pub.has_subscribers(KEY) and not pub.has_subscribers("cmda/r2/tel/coordinator/coordinator")


def _until(pred, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_zenoh_follows_the_matching_status_of_a_remote_subscriber():
    pytest.importorskip("zenoh")
    from cmda.transport.zenoh import ZenohTransport

    port = free_port()
    a = ZenohTransport("coordinator", listen=[f"tcp/127.0.0.1:{port}"])
    b = ZenohTransport("dashboard", listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    try:
        assert _until(a.linked)
        assert not a.has_subscribers(KEY)  # nobody subscribes yet
        got: list[bytes] = []
        h = b.subscribe("cmda/r1/tel/**", lambda k, p: got.append(p))
        assert _until(lambda: a.has_subscribers(KEY))
        a.publish(KEY, b"x")
        assert _until(lambda: got == [b"x"])
        h.undeclare()
        assert _until(lambda: not a.has_subscribers(KEY))
    finally:
        b.close()
        a.close()
