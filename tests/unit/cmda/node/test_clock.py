"""The node clocks: virtual lockstep time, monotonic realtime ticks, and the link senders they build."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from cmda.node.clock import LockstepClock, RealtimeClock, make_clock
from cmda.transport.emulated import LockstepSender, RealtimeSender
from cmda.wire import codec
from cmda.wire.messages import PROTOCOL_VERSION, Envelope, Header
from netem import BernoulliLoss, DelayConfig, Link, LinkConfig


class FakeTime:
    def __init__(self, t: float = 50.0) -> None:
        self.t = t
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.slept.append(dt)
        self.t += dt


def hdr(step: int) -> Header:
    return Header(PROTOCOL_VERSION, "r", "coordinator", 7, step, 0.0)


def test_lockstep_is_virtual_time_without_deadlines():
    c = LockstepClock(0.05, 0.5)
    assert [c.tick_at(t) for t in (0, 1, 4)] == [0.0, 0.05, 0.2]
    assert c.deadline(3) is None
    assert c.cutoff(3) == pytest.approx(0.175)
    assert c.until(1e9) == 0.0  # nothing is ever waited for
    c.sleep_until(0.3)
    c.sleep_until(0.1)  # time does not go back
    assert c.now() == 0.3
    c.start(2)
    assert c.now() == pytest.approx(0.1)


def test_realtime_ticks_from_its_anchor():
    ft = FakeTime()
    c = RealtimeClock(0.1, 0.4, monotonic=ft, sleep=ft.sleep)
    c.start(3)  # the tick of step 3 is now
    assert c.tick_at(3) == pytest.approx(50.0)
    assert c.tick_at(5) == pytest.approx(50.2)
    assert c.deadline(5) == pytest.approx(50.24) and c.cutoff(5) == c.deadline(5)
    assert c.until(c.deadline(3)) == pytest.approx(0.04)
    c.sleep_until(c.tick_at(4))
    assert ft.slept == [pytest.approx(0.1)] and c.now() == pytest.approx(50.1)
    c.sleep_until(c.tick_at(2))  # in the past: no sleep
    assert len(ft.slept) == 1
    with pytest.raises(ValueError, match="period"):
        RealtimeClock(0.0, 0.5)


def test_make_clock():
    assert isinstance(make_clock("lockstep", 0.05, 0.5), LockstepClock)
    rt = make_clock("realtime", 0.05, 0.5, time_scale=2.0)
    assert isinstance(rt, RealtimeClock) and rt.period == pytest.approx(0.025)
    with pytest.raises(ValueError, match="expected one of lockstep, realtime"):
        make_clock("wall", 0.05, 0.5)
    with pytest.raises(ValueError, match="time scale"):
        make_clock("realtime", 0.05, 0.5, time_scale=0.0)


def test_lockstep_sender_publishes_an_envelope_with_the_fate_decided_at_send():
    link = Link(LinkConfig(clock="step", loss=BernoulliLoss(p=0.5), delay=DelayConfig(base=0.01)), 3, "a1/down")
    out: list[bytes] = []
    snd = LockstepClock(0.05, 0.5).link_sender(link, out.append, hdr)
    assert isinstance(snd, LockstepSender) and snd.name == "a1/down"
    lost = delivered = 0
    for t in range(40):
        assert snd.send(b"payload", t, t * 0.05) is True
        env = codec.decode(out[-1])
        assert isinstance(env, Envelope) and env.header.step == t and env.link == "a1/down"
        if env.deliver_at.size:
            delivered += 1
            assert env.payload == b"payload"
            np.testing.assert_allclose(env.deliver_at, t * 0.05 + 0.01)
        else:
            lost += 1
            assert env.payload == b""
    assert len(out) == 40 and lost > 5 and delivered > 5  # every message gets an Envelope, lost or not
    assert snd.counters()["sent"] == 40


@pytest.mark.timeout(30)
def test_realtime_sender_publishes_the_payload_when_it_is_due():
    link = Link(LinkConfig(delay=DelayConfig(base=0.02)), 0, "a1/up")
    got: list[bytes] = []
    arrived = threading.Event()

    def publish(data: bytes) -> None:
        got.append(data)
        arrived.set()

    snd = RealtimeClock(0.05, 0.5).link_sender(link, publish, hdr)
    try:
        assert isinstance(snd, RealtimeSender)
        assert snd.send(b"obs", 1, 0.0) is False  # the fate is the dispatcher's, later
        assert arrived.wait(10.0)
        assert got == [b"obs"]  # the raw payload, no Envelope
    finally:
        snd.finish(0.0)
    assert not snd._thread.is_alive()


def test_an_aligned_realtime_clock_ticks_on_its_grid_from_the_next_start():
    """A host's agents tick together (agent/host.py with runtime.host_messages): each start waits for the next
    point of the grid origin + k * period, less than one period, whenever its join was answered."""
    from cmda.node.clock import RealtimeClock

    now = [100.0]
    ticks = []
    for joined_at in (100.013, 100.049, 100.05, 100.2):
        c = RealtimeClock(0.05, 0.5, monotonic=lambda: now[0])
        c.align(99.99)
        now[0] = joined_at
        c.start(1)  # the join's answer: step 1 is due now, or (aligned) at the next grid point
        t1 = c.tick_at(1)
        assert joined_at - 1e-9 <= t1 < joined_at + 0.05
        k = (t1 - 99.99) / 0.05
        assert abs(k - round(k)) < 1e-6, (joined_at, t1)
        ticks.append(round(k))
    assert ticks == [1, 2, 2, 5]  # 100.013 -> 100.04, 100.049 and 100.05 -> 100.09, 100.2 -> 100.24
    unaligned = RealtimeClock(0.05, 0.5, monotonic=lambda: 100.013)
    unaligned.start(1)
    assert unaligned.tick_at(1) == 100.013  # without align: step 1 now (as before)
