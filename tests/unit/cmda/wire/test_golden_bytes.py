"""Golden bytes: the encoding of one fixed instance of every message type is pinned.

The type tag (``TYPE_ID``) and the field order are the protocol: a change here is a protocol
change and needs a new ``PROTOCOL_VERSION`` (and these bytes regenerated on purpose). Version 2
(issue #12) added ``Command.incarnation`` after the header; every message's version field changed.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmda.wire import codec
from cmda.wire import messages as m

HEADER = m.Header(2, "r1", "a1", 7, 3, 1.5)

BUILD = {
    "Observation": lambda h: m.Observation(h, np.array([1.0, -2.0]), np.array([0.5]), 4, 1, np.array([0.25]), 1, False),
    "Command": lambda h: m.Command(h, "00112233aabbccdd", 3, 3, np.array([[1.0], [2.0]]),
                                   np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]]), np.array([0.0, 0.0]),
                                   np.array([0.0]), True, 1.25, False),
    "AgentTelemetry": lambda h: m.AgentTelemetry(h, 0.15, np.array([1.0, 2.0]), np.array([0.0, 0.0]), np.array([0.0]),
                                                 np.array([1.0]), np.array([0.5]), np.array([1.5]),
                                                 np.array([[0.1, 0.2]]), 0.3, 0.4, 0, False, 2, 1.75),
    "AgentInfo": lambda h: m.AgentInfo(h, np.array([-1.0]), np.array([1.0]), np.array([-2.0]), np.array([2.0]),
                                       np.array([[0.5]]), 0.05, 300),
    "DesignInfo": lambda h: m.DesignInfo(h, "a1", np.array([-1.0]), np.array([1.0]), np.array([-2.0]), np.array([2.0]),
                                         np.array([[1.0], [0.0]]), np.array([[0.5]])),
    "CoordinatorTelemetry": lambda h: m.CoordinatorTelemetry(h, "a1", 0.5, 0.75, True, False, 0, 2),
    "LinkTelemetry": lambda h: m.LinkTelemetry(h, "a1/up", 10, 9, 1, 0, 0, 0.1, 12.5),
    "Event": lambda h: m.Event(h, "warn", "hello"),
    "Envelope": lambda h: m.Envelope(h, "a1/up", np.array([0.15]), b"\x01\x02"),
    "FallbackLaw": lambda h: m.FallbackLaw(h, "00112233aabbccdd", np.array([0.0, 0.0]), np.array([0.5]),
                                           np.array([[-2.0, -3.0]]), np.array([[2.0, 0.5], [0.5, 1.0]]), 100.0, 25.0,
                                           1, np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.5]])),
    "AgentStatus": lambda h: m.AgentStatus(h, 1, 0.5, "00112233aabbccdd", True, 2, 0, np.array([-1.0, 1.0]), 3, 2,
                                           np.array([[1.0], [2.0]]), 4, 0),
    "FinalAck": lambda h: m.FinalAck(h, "00112233aabbccdd"),
    "CoordinatorTick": lambda h: m.CoordinatorTick(h, "a1,a2", np.array([3.0, 4.0]), np.array([0.5, 0.25]),
                                                   np.array([0.75, 1.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]),
                                                   np.array([0.0, 2.0]), 2, 1.5, 1, 0, 1),
    "ObservationBatch": lambda h: m.ObservationBatch(
        h, "a1,a2", np.array([5.0, 6.0]), np.array([3.0, 4.0]), np.array([1.25, 1.5]),
        np.array([[1.0, -2.0], [0.5, 0.0]]), np.array([[0.5], [0.25]]), np.array([4.0, -1.0]), np.array([1.0, -1.0]),
        np.array([[0.25], [0.0]]), np.array([1.0, -1.0]), np.array([0.0, 1.0])),
    "CommandBatch": lambda h: m.CommandBatch(
        h, "00112233aabbccdd", "a1,a2", np.array([3.0, 4.0]), np.array([3.0, 4.0]),
        np.array([[[1.0], [2.0]], [[0.5], [0.0]]]), np.arange(12.0).reshape(2, 3, 2), np.zeros((2, 2)),
        np.zeros((2, 1)), np.array([1.0, 0.0]), np.array([1.25, 0.5]), np.array([0.0, 1.0])),
}

GOLDEN = {
    "Observation": (
        "434d010200000000000000020072310200613107000000000000000300000000000000000000000000f83f0102000000"
        "000000000000f03f00000000000000c00101000000000000000000e03f04000000000000000100000000000000010100"
        "0000000000000000d03f010000000000000000"
    ),
    "Command": (
        "434d020200000000000000020072310200613107000000000000000300000000000000000000000000f83f1000303031"
        "3132323333616162626363646403000000000000000300000000000000020200000001000000000000000000f03f0000"
        "0000000000400203000000020000000000000000000000000000000000f03f000000000000f03f000000000000000000"
        "0000000000e03f000000000000e03f010200000000000000000000000000000000000000010100000000000000000000"
        "0001000000000000f43f00"
    ),
    "AgentTelemetry": (
        "434d030200000000000000020072310200613107000000000000000300000000000000000000000000f83f3333333333"
        "33c33f0102000000000000000000f03f0000000000000040010200000000000000000000000000000000000000010100"
        "000000000000000000000101000000000000000000f03f0101000000000000000000e03f0101000000000000000000f8"
        "3f0201000000020000009a9999999999b93f9a9999999999c93f333333333333d33f9a9999999999d93f000000000000"
        "0000000200000000000000000000000000fc3f"
    ),
    "AgentInfo": (
        "434d040200000000000000020072310200613107000000000000000300000000000000000000000000f83f0101000000"
        "000000000000f0bf0101000000000000000000f03f010100000000000000000000c00101000000000000000000004002"
        "0100000001000000000000000000e03f9a9999999999a93f2c01000000000000"
    ),
    "DesignInfo": (
        "434d050200000000000000020072310200613107000000000000000300000000000000000000000000f83f0200613101"
        "01000000000000000000f0bf0101000000000000000000f03f010100000000000000000000c001010000000000000000"
        "000040020200000001000000000000000000f03f0000000000000000020100000001000000000000000000e03f"
    ),
    "CoordinatorTelemetry": (
        "434d060200000000000000020072310200613107000000000000000300000000000000000000000000f83f0200613100"
        "0000000000e03f000000000000e83f010000000000000000000200000000000000"
    ),
    "LinkTelemetry": (
        "434d070200000000000000020072310200613107000000000000000300000000000000000000000000f83f050061312f"
        "75700a0000000000000009000000000000000100000000000000000000000000000000000000000000009a9999999999"
        "b93f0000000000002940"
    ),
    "Event": (
        "434d080200000000000000020072310200613107000000000000000300000000000000000000000000f83f0400776172"
        "6e050068656c6c6f"
    ),
    "Envelope": (
        "434d090200000000000000020072310200613107000000000000000300000000000000000000000000f83f050061312f"
        "75700101000000333333333333c33f020000000102"
    ),
    "FallbackLaw": (
        "434d0a0200000000000000020072310200613107000000000000000300000000000000000000000000f83f1000303031"
        "313232333361616262636364640102000000000000000000000000000000000000000101000000000000000000e03f02"
        "010000000200000000000000000000c000000000000008c00202000000020000000000000000000040000000000000e0"
        "3f000000000000e03f000000000000f03f00000000000059400000000000003940010000000000000002020000000200"
        "0000000000000000f03f0000000000000000000000000000000000000000000000000201000000010000000000000000"
        "00e03f"
    ),
    "AgentStatus": (
        "434d0b0200000000000000020072310200613107000000000000000300000000000000000000000000f83f0100000000"
        "000000000000000000e03f10003030313132323333616162626363646401020000000000000000000000000000000102"
        "000000000000000000f0bf000000000000f03f0300000000000000020000000000000002020000000100000000000000"
        "0000f03f000000000000004004000000000000000000000000000000"
    ),
    "FinalAck": (
        "434d0c0200000000000000020072310200613107000000000000000300000000000000000000000000f83f1000303031"
        "31323233336161626263636464"
    ),
    "CoordinatorTick": (
        "434d0d0200000000000000020072310200613107000000000000000300000000000000000000000000f83f050061312c"
        "61320102000000000000000000084000000000000010400102000000000000000000e03f000000000000d03f01020000"
        "00000000000000e83f000000000000f03f0102000000000000000000f03f000000000000000001020000000000000000"
        "000000000000000000f03f0102000000000000000000000000000000000000400200000000000000000000000000f83f"
        "010000000000000000000000000000000100000000000000"
    ),
    "ObservationBatch": (
        "434d0e0200000000000000020072310200613107000000000000000300000000000000000000000000f83f050061312c"
        "613201020000000000000000001440000000000000184001020000000000000000000840000000000000104001020000"
        "00000000000000f43f000000000000f83f020200000002000000000000000000f03f00000000000000c0000000000000"
        "e03f0000000000000000020200000001000000000000000000e03f000000000000d03f01020000000000000000001040"
        "000000000000f0bf0102000000000000000000f03f000000000000f0bf020200000001000000000000000000d03f0000"
        "0000000000000102000000000000000000f03f000000000000f0bf01020000000000000000000000000000000000f03f"
    ),
    "CommandBatch": (
        "434d0f0200000000000000020072310200613107000000000000000300000000000000000000000000f83f1000303031"
        "31323233336161626263636464050061312c613201020000000000000000000840000000000000104001020000000000"
        "000000000840000000000000104003020000000200000001000000000000000000f03f00000000000000400000000000"
        "00e03f0000000000000000030200000003000000020000000000000000000000000000000000f03f0000000000000040"
        "00000000000008400000000000001040000000000000144000000000000018400000000000001c400000000000002040"
        "000000000000224000000000000024400000000000002640020200000002000000000000000000000000000000000000"
        "000000000000000000000000000000000002020000000100000000000000000000000000000000000000010200000000"
        "0000000000f03f00000000000000000102000000000000000000f43f000000000000e03f010200000000000000000000"
        "00000000000000f03f"
    ),
}


def test_every_message_type_is_pinned():
    assert sorted(BUILD) == sorted(GOLDEN) == sorted(t.__name__ for t in m.MESSAGE_TYPES)
    assert sorted(t.TYPE_ID for t in m.MESSAGE_TYPES) == list(range(1, len(m.MESSAGE_TYPES) + 1))


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_bytes(name):
    message = BUILD[name](HEADER)
    data = codec.encode(message)
    assert data.hex() == GOLDEN[name]
    assert data[2] == type(message).TYPE_ID
    back = codec.decode(bytes.fromhex(GOLDEN[name]))
    assert type(back) is type(message) and back.header == HEADER
    for f in back.__dataclass_fields__:
        a, b = getattr(back, f), getattr(message, f)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, f


def test_a_coordinator_tick_gives_each_agents_coordinator_telemetry():
    tick = BUILD["CoordinatorTick"](HEADER)
    rows = tick.rows()
    assert [r.agent for r in rows] == ["a1", "a2"] and [r.header.step for r in rows] == [3, 4]
    assert rows[1] == m.CoordinatorTelemetry(m.Header(2, "r1", "a1", 7, 4, 1.5), "a2", 0.25, 1.0, False, True, 2, 2)
    empty = m.CoordinatorTick(HEADER, "", *(np.zeros(0),) * 6, 0, 0.1, 3, 0, 1)
    assert empty.rows() == ()



def test_a_host_batch_gives_each_agent_the_message_it_sends_or_gets_alone():
    obs = [m.Observation(m.Header(2, "r1", a, seq, step, t), np.array([x, -x]), np.array([x / 2]), pid, idx,
                         np.array([0.25 * x]), src, fin)
           for a, seq, step, t, x, pid, idx, src, fin in (("a1", 5, 3, 1.25, 1.0, 4, 1, 1, False),
                                                          ("b2", 9, 40, 2.5, -3.0, -1, -1, -1, True))]
    batch = m.ObservationBatch.of(m.Header(2, "r1", "h1", 1, 40, 3.0), obs)
    back = codec.decode(codec.encode(batch)).rows()
    for a, b in zip(back, obs):
        assert a.header == b.header and a.final == b.final and a.applied_source == b.applied_source
        assert a.applied_plan_id == b.applied_plan_id and a.applied_index == b.applied_index
        for f in ("x", "u_a", "applied_u_m"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    cmds = [BUILD["Command"](m.Header(2, "r1", "coordinator", 7, s, 1.5)) for s in (3, 3)]
    cmds[1] = m.Command(cmds[1].header, cmds[1].incarnation, 8, 5, cmds[1].u_plan * 2, cmds[1].x_plan, cmds[1].x_ref,
                        cmds[1].u_ref, False, 0.5, True)
    cb = m.CommandBatch.of(m.Header(2, "r1", "coordinator", 7, 5, 1.5), cmds[0].incarnation, ["a1", "a2"], cmds)
    rows = codec.decode(codec.encode(cb)).rows()
    assert [a for a, _ in rows] == ["a1", "a2"]
    for (_, a), b in zip(rows, cmds):
        assert (a.plan_id, a.start_step, a.ok, a.predicted, a.solve_ms, a.incarnation) == (
            b.plan_id, b.start_step, b.ok, b.predicted, b.solve_ms, b.incarnation)
        assert a.header.step == b.start_step and a.header.sender == "coordinator"
        np.testing.assert_array_equal(a.u_plan, b.u_plan)
        np.testing.assert_array_equal(a.x_plan, b.x_plan)
