"""The coordinator node over the in-process transport, driven by ``poll()`` (and ``run(stop)``)."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import codec, keys
from cmda.wire.messages import (
    PROTOCOL_VERSION,
    Command,
    CoordinatorTelemetry,
    CoordinatorTick,
    DesignInfo,
    Envelope,
    Event,
    Header,
    Observation,
)
from coordinator.controller import AgentController, Joined
from coordinator.design import design_all
from coordinator.mpc import Attempt
from coordinator.node import CoordinatorNode

ROOT = Path(__file__).resolve().parents[3]
RUN = "t-coord"


@pytest.fixture(scope="module")
def exp():
    return load_experiment(str(ROOT / "scenarios" / "wingrock.yaml"))


@pytest.fixture(scope="module")
def designs(exp):
    return design_all(exp)


class FakeAgent:
    """An agent's end of the bus: publishes observations, keeps the commands it is sent."""

    def __init__(self, bus: InprocBus, exp, aid: str):
        self.tr, self.aid, self.exp = InprocTransport(bus, aid), aid, exp
        self.seq = 0
        self.got: list[object] = []
        self.tr.subscribe(keys.cmd(RUN, aid), lambda k, p: self.got.append(codec.decode(p)))

    def observe(self, step: int, x: np.ndarray | None = None, *, final: bool = False) -> None:
        self.seq += 1
        spec = self.exp.agent(self.aid)
        m = spec.model.m
        obs = Observation(Header(PROTOCOL_VERSION, RUN, self.aid, self.seq, step, 0.0),
                          spec.x0 if x is None else x, np.zeros(m), -1, -1, np.zeros(m), -1, final)
        self.tr.publish(keys.obs(RUN, self.aid), codec.encode(obs))

    def commands(self) -> list[Command]:
        return [m for m in self.got if isinstance(m, Command)]


class Setup:
    def __init__(self, exp, designs, **kw):
        self.bus = InprocBus()
        self.tel: list[object] = []
        spy = InprocTransport(self.bus, "spy")
        spy.subscribe(keys.all_telemetry(RUN), lambda k, p: self.tel.append(codec.decode(p)))
        self.coord = CoordinatorNode(exp, InprocTransport(self.bus, "coordinator"), RUN, designs=designs, **kw)
        self.agents = {a.id: FakeAgent(self.bus, exp, a.id) for a in exp.agents}

    def step(self) -> int:
        """Deliver what is queued, let the coordinator handle it, deliver its answers."""
        self.bus.pump()
        n = self.coord.poll()
        self.bus.pump()
        return n

    def of(self, cls):
        """The telemetry of type ``cls`` (a coordinator tick's rows count as CoordinatorTelemetry)."""
        flat = [r for m in self.tel for r in (m.rows() if isinstance(m, CoordinatorTick) else (m,))]
        return [m for m in flat if isinstance(m, cls)]


def test_serves_an_observation_with_a_command(exp, designs):
    s = Setup(exp, designs)
    assert s.step() == 0  # nothing to do
    a1 = s.agents["a1"]
    a1.observe(0)
    assert s.step() == 1
    (cmd,) = a1.commands()
    N, m = exp.agent("a1").mpc.horizon, exp.agent("a1").model.m
    assert cmd.start_step == 0 and cmd.u_plan.shape == (N, m) and cmd.ok and not cmd.predicted
    assert len(s.of(DesignInfo)) == 1 and s.of(CoordinatorTelemetry)[-1].failures == 0
    a1.observe(0)  # a duplicate: ignored
    assert s.step() == 1 and len(a1.commands()) == 1
    a1.observe(1, cmd.x_plan[1])
    s.step()
    assert [c.start_step for c in a1.commands()] == [0, 1]
    c = s.coord.counters()["agents"]["a1"]
    assert c["joined"] and c["mpc_failures"] == 0 and c["governor_ms"] is not None
    assert not s.coord.counters()["agents"]["a2"]["joined"]
    arr = s.coord.arrays()
    assert list(arr["a1/steps"]) == [0, 1] and arr["a2/steps"].size == 0 and arr["a2/gov_x"].shape[0] == 0


class _FailedDaqp:
    """DAQP's answer replaced by a failure flag (the linear MPC's QP back end)."""

    def __init__(self, inner):
        self.inner = inner

    def update(self, **k):
        self.inner.update(**k)

    def solve(self):
        u, f, _, info = self.inner.solve()
        return u, f, -3, info


def test_mpc_failures_are_counted_once_from_ok(exp, designs):
    s = Setup(exp, designs)
    a1 = s.agents["a1"]
    a1.observe(0)
    s.step()
    joined = s.coord.served["a1"].joined
    assert isinstance(joined, Joined)
    real = joined.mpc._m
    joined.mpc._m = _FailedDaqp(real)
    a1.observe(1)
    a1.observe(2)
    s.step()
    joined.mpc._m = real
    a1.observe(3)
    s.step()
    assert [c.ok for c in a1.commands()] == [True, False, False, True]
    assert s.coord.counters()["agents"]["a1"]["mpc_failures"] == 2
    assert [t.failures for t in s.of(CoordinatorTelemetry)] == [0, 1, 2, 2]
    assert not hasattr(joined.mpc, "failures") and not hasattr(s.coord.served["a1"].ctrl, "failures")


def test_retried_and_failed_solves_are_events_with_the_solvers_status(exp, designs):
    """A solve that needed a retry is counted and reported (info); one whose every attempt failed is a
    failure (warn) with each attempt's own status, in the node's events (metrics.json)."""
    s = Setup(exp, designs)
    a1 = s.agents["a1"]
    a1.observe(0)
    s.step()
    mpc = s.coord.served["a1"].joined.mpc
    real = mpc.solve
    stop = Attempt("ipopt", "warm", "ipopt Maximum_Iterations_Exceeded", 200, 250.0, False)
    cold = Attempt("ipopt", "cold", "ipopt Solve_Succeeded", 30, 20.0, True)
    fail = Attempt("sqp", "cold", "sqp line search failed (3 it)", 3, 1.0, False)

    def with_attempts(*attempts):
        def solve(x, t, u_a, previous):
            r = real(x, t, u_a, previous)
            return dataclasses.replace(r, ok=attempts[-1].ok, attempts=attempts)
        return solve

    mpc.solve = with_attempts(stop, cold)
    a1.observe(1)
    s.step()
    mpc.solve = with_attempts(stop, fail)
    a1.observe(2)
    s.step()
    c = s.coord.counters()
    assert c["agents"]["a1"]["mpc_retries"] == 2 and c["agents"]["a1"]["mpc_failures"] == 1
    texts = [(e["level"], e["text"]) for e in c["events"] if "MPC" in e["text"]]
    assert texts[0][0] == "info" and "step 1" in texts[0][1] and "ipopt Maximum_Iterations_Exceeded" in texts[0][1]
    assert texts[1][0] == "warn" and "step 2" in texts[1][1] and "sqp line search failed" in texts[1][1]
    assert "Maximum_Iterations_Exceeded (200 it" in texts[1][1]


def test_join_returns_a_value_and_command_needs_it(exp, designs):
    ctrl = AgentController(designs["a1"])
    joined = ctrl.join(exp.agent("a1").x0)
    assert isinstance(joined, Joined) and joined.ref.x.shape[1] == 2
    plan = ctrl.command(joined, 0, exp.agent("a1").x0, np.zeros(1), None)
    assert plan.result.ok
    again = ctrl.command(joined, 1, plan.result.x_plan[1], np.zeros(1), plan.result)  # the previous result back
    assert again.result.ok
    np.testing.assert_array_equal(plan.x_ref, joined.ref.x_at(0))
    with pytest.raises(TypeError):
        ctrl.command(0, exp.agent("a1").x0, np.zeros(1), None)  # type: ignore[call-arg]


def test_prepare_solves_the_governor_ahead_and_a_join_from_x0_takes_it_once(exp, designs):
    """The coordinator prepares before it serves (cmda coordinator): a join from the scenario's x0 takes the
    prepared reference and MPC (the same reference a fresh join solves); the next join solves again, and a
    join from another state never takes them."""
    x0 = exp.agent("a1").x0
    fresh = AgentController(designs["a1"]).join(x0)
    ctrl = AgentController(designs["a1"])
    ctrl.prepare()
    pre = ctrl._prepared
    first = ctrl.join(x0, offset=0)
    assert pre is not None and first.ref is pre[1] and first.mpc is pre[2]
    np.testing.assert_array_equal(first.ref.x, fresh.ref.x)
    np.testing.assert_array_equal(first.ref.u, fresh.ref.u)
    second = ctrl.join(x0)
    assert second.ref is not first.ref and second.mpc is not first.mpc
    np.testing.assert_array_equal(second.ref.x, fresh.ref.x)
    ctrl.prepare()
    pre = ctrl._prepared
    other = ctrl.join(x0 + 0.05)
    assert pre is not None and other.ref is not pre[1] and other.mpc is not pre[2] and ctrl._prepared is None
    assert np.max(np.abs(other.ref.x[0] - (x0 + 0.05))) < 1e-12


class Wall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_lost_agent_is_waited_for_then_given_up(exp, designs):
    """Lost is not finished (issue #20): the coordinator waits for a1 to come back, re-admits it, and gives
    it up only after runtime.rejoin_timeout."""
    wall = Wall()
    s = Setup(exp, designs, monotonic=wall)
    a1, a2 = s.agents["a1"], s.agents["a2"]
    tok = keys.alive(RUN, "agent", "a1")
    a1.tr.declare_token(tok)
    a1.observe(0)
    s.step()
    s.bus.token(tok, False)  # a1's token goes away
    s.step()
    assert s.coord.served["a1"].lost and not s.coord.done
    assert any("agent a1 disappeared" in e.text for e in s.of(Event))
    a2.observe(0)
    s.step()
    a2.observe(1, final=True)
    s.step()
    wall.t += exp.runtime.rejoin_timeout / 2
    s.coord.housekeeping()
    assert not s.coord.done  # a2 finished, a1 may still come back
    s.bus.token(tok, True)
    s.step()
    assert not s.coord.served["a1"].lost and any("agent a1 is back after" in e.text for e in s.of(Event))
    s.bus.token(tok, False)
    s.step()
    wall.t += exp.runtime.rejoin_timeout + 1
    s.coord.housekeeping()
    assert s.coord.done and "rejoin_timeout" in s.coord.served["a1"].given_up
    c = s.coord.counters()["agents"]["a1"]
    assert c["losses"] == 2 and c["lost_s"] >= exp.runtime.rejoin_timeout / 2 and c["fallback"]["certificate"]


def test_an_agent_that_never_joins_is_given_up(exp, designs):
    wall = Wall()
    s = Setup(exp, designs, monotonic=wall)
    s.agents["a2"].observe(0)
    s.agents["a2"].observe(1, final=True)
    s.step()
    s.step()
    s.coord.housekeeping()
    assert not s.coord.done
    wall.t += exp.runtime.join_timeout + 1
    s.coord.housekeeping()
    assert s.coord.done and "never joined" in s.coord.served["a1"].given_up


def test_lockstep_downlink_envelopes_and_link_telemetry(exp, designs):
    from netem import DelayConfig, Link, LinkConfig

    links = {a.id: Link(LinkConfig(clock="step", delay=DelayConfig(base=0.01)), 0, f"{a.id}/down") for a in exp.agents}
    s = Setup(exp, designs, downlinks=links)
    a1 = s.agents["a1"]
    a1.observe(0)
    s.step()
    (env,) = [m for m in a1.got if isinstance(m, Envelope)]
    np.testing.assert_allclose(env.deliver_at, [0.01])  # sent at tick_at(0) = 0, 10 ms on the link
    assert isinstance(codec.decode(env.payload), Command)
    assert any(getattr(m, "link", None) == "a1/down" for m in s.tel)


@pytest.mark.timeout(30)
def test_run_serves_until_stopped(exp, designs):
    s = Setup(exp, designs)
    stop = threading.Event()
    th = threading.Thread(target=s.coord.run, args=(stop,), kwargs={"wake": 0.01}, daemon=True)
    th.start()
    try:
        s.agents["a1"].observe(0)
        s.bus.pump()  # enqueue into the coordinator's inbox; its thread serves it
        for _ in range(1000):
            if s.coord.served["a1"].solves:
                break
            threading.Event().wait(0.01)
        assert s.coord.served["a1"].solves == 1
    finally:
        stop.set()
        th.join(5.0)
    assert not th.is_alive()
