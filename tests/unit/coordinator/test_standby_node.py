"""coordinator.standby over the in-process bus: a standby publishes nothing, takes over with the next term and
re-sends what it held; an active one that hears a higher term stands down (issue #26)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import codec, keys
from cmda.wire.messages import PROTOCOL_VERSION, Command, Header, Observation
from coordinator.design import design_all
from coordinator.standby import LeasedCoordinator

ROOT = Path(__file__).resolve().parents[3]
RUN = "t-standby"


@pytest.fixture(scope="module")
def exp():
    return load_experiment(str(ROOT / "scenarios" / "wingrock.yaml"))


@pytest.fixture(scope="module")
def designs(exp):
    return design_all(exp)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _setup(exp, designs):
    bus, clock = InprocBus(), Clock()
    got: list[Command] = []
    agent = InprocTransport(bus, "a1")
    agent.subscribe(keys.cmd(RUN, "a1"), lambda k, p: got.append(codec.decode(p)))
    a = LeasedCoordinator(exp, InprocTransport(bus, "coordinator"), RUN, standby=False, designs=designs,
                          monotonic=clock)
    b = LeasedCoordinator(exp, InprocTransport(bus, "coordinator-1"), RUN, standby=True, name="coordinator-1",
                          designs=designs, monotonic=clock)
    return bus, clock, agent, got, a, b


def _observe(bus, agent, exp, step: int) -> None:
    spec = exp.agent("a1")
    obs = Observation(Header(PROTOCOL_VERSION, RUN, "a1", step + 1, step, 0.0), spec.x0, np.zeros(1), -1, -1,
                      np.zeros(1), -1, False)
    agent.publish(keys.obs(RUN, "a1"), codec.encode(obs))
    bus.pump()


def _turn(bus, *nodes) -> None:
    for n in nodes:
        n.poll()
        n.housekeeping()
    bus.pump()


def test_the_standby_holds_its_commands_and_takes_over_when_the_token_goes(exp, designs):
    bus, clock, agent, got, a, b = _setup(exp, designs)
    _observe(bus, agent, exp, 0)
    _turn(bus, a, b)
    cmds = [c for c in got if isinstance(c, Command)]
    assert [(c.incarnation, c.term) for c in cmds] == [(a.incarnation, 1)]  # the standby's solve stayed home
    assert list(b.gated.held) == [keys.cmd(RUN, "a1")] and b.served["a1"].solves == 1
    a.tr.inner.close()  # the active one's session goes: its token with it
    bus.pump()
    b.poll()
    bus.pump()
    assert b.active and b.term == 2 and "token" in b.takeovers[0]["why"] and b.takeovers[0]["resent"] == 1
    last = [c for c in got if isinstance(c, Command)][-1]
    assert (last.incarnation, last.term, last.start_step) == (b.incarnation, 2, 0)  # the held plan, re-sent


def test_a_stalled_active_one_is_superseded_after_the_lease_and_stands_down(exp, designs):
    bus, clock, agent, got, a, b = _setup(exp, designs)
    _observe(bus, agent, exp, 0)
    _turn(bus, a, b)
    b.poll()  # b hears a's beat
    assert b.lease.holder == a.incarnation and b.lease.term == 1
    clock.t += b.lease.lease_s + 0.01  # a is frozen: no beat for the lease
    _turn(bus, b)
    assert b.active and b.term == 2 and "no lease beat" in b.takeovers[0]["why"]
    old = a.incarnation
    _turn(bus, a)  # a comes back and hears b's term-2 beat
    assert not a.active and a.standdowns[0]["term"] == 2 and a.incarnation != old
    n = len(got)
    _observe(bus, agent, exp, 1)
    _turn(bus, a, b)
    new = [c for c in got[n:] if isinstance(c, Command)]
    assert [(c.incarnation, c.term) for c in new] == [(b.incarnation, 2)]  # only the holder of the lease speaks
