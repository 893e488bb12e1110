"""Many agents per process (issue #22): the batched core step equals the per-agent step, and a host of
many agents on one transport gives every agent the trajectory it has alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent import core
from agent.core import AgentParams, AgentState
from agent.host import AgentHost
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from coordinator.node import CoordinatorNode

SWARM = Path(__file__).parents[3] / "scenarios" / "swarm.yaml"


def _params(exp, adapt=True):
    return [AgentParams(a.model, a.features, a.W, a.U, exp.Gamma, exp.epsilon, exp.dt, adapt) for a in exp.agents]


@pytest.mark.parametrize("adapt", [True, False])
def test_batched_step_equals_the_per_agent_step(adapt):
    exp = load_experiment(SWARM, "a1-a64")
    ps = _params(exp, adapt)
    rng = np.random.default_rng(3)
    # states across X, weights far from and near -W, inputs that saturate and that do not
    ss = [AgentState(int(rng.integers(0, 500)), a.X.lo + rng.uniform(size=2) * (a.X.hi - a.X.lo),
                     -a.W * rng.uniform(0, 1.5)) for a in exp.agents]
    u_m = rng.uniform(-90, 90, (len(ps), 1))
    apply = rng.uniform(size=len(ps)) < 0.7
    assert core.batch_key(ps[0]) is not None and len({core.batch_key(p) for p in ps}) == 1
    batch = core.step_batch(ps, ss, u_m, apply)
    sat = 0
    for p, s, u, a, (s1, o1) in zip(ps, ss, u_m, apply, batch):
        s2, o2 = core.step(p, s, u, bool(a))
        assert s1.step == s2.step
        for x, y in ((s1.x, s2.x), (s1.K, s2.K), (o1.u, o2.u), (o1.u_a, o2.u_a), (o1.phi, o2.phi),
                     (o1.x_next, o2.x_next), (o1.K_next, o2.K_next)):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-10 * max(1.0, float(np.max(np.abs(y)))))
        assert o1.saturated == o2.saturated
        sat += o1.saturated
    assert 0 < sat < len(ps)  # both branches of the saturation were exercised


def test_agents_without_a_shared_key_step_one_by_one():
    exp = load_experiment(SWARM, "a1-a3")
    ps = _params(exp)
    ps[1] = AgentParams(ps[1].model, ps[1].features, ps[1].W, ps[1].U, exp.Gamma, exp.epsilon * 2, exp.dt)
    ss = [AgentState(0, a.x0, np.zeros_like(a.W)) for a in exp.agents]
    out = core.step_batch(ps, ss, np.zeros((3, 1)), np.ones(3, bool))
    for p, s, (s1, _) in zip(ps, ss, out):
        np.testing.assert_array_equal(s1.x, core.step(p, s, np.zeros(1))[0].x)  # the per-agent path, exactly


def _hosted(exp, run_id, steps):
    bus = InprocBus()
    coord = CoordinatorNode(exp, InprocTransport(bus, "coordinator"), run_id)
    host = AgentHost(exp, [a.id for a in exp.agents], InprocTransport(bus, "host"), run_id,
                     clock=lambda: None, steps=steps)
    host.start()
    while True:
        n = bus.pump() + coord.poll() + bus.pump() + host.poll()  # all at once: the host batches what came
        if n == 0:
            break
    return host


def test_a_host_gives_each_agent_its_trajectory_alone():
    exp = load_experiment(SWARM, "a1-a8")
    steps = 40
    alone = run_inproc(exp, "swarm-unit", steps=steps)
    host = _hosted(exp, "swarm-unit", steps)
    assert host.done and host.batches > 0 and host.batched_steps > host.single_steps
    for a, b in zip(alone.agents, host.nodes):
        xa, xb = a.arrays(), b.arrays()
        assert xa["x"].shape == xb["x"].shape == (steps + 1, 2)
        for k in ("x", "K", "u"):
            scale = max(1.0, float(np.max(np.abs(xa[k]))))
            np.testing.assert_allclose(xb[k], xa[k], rtol=0, atol=1e-10 * scale, err_msg=f"{a.sender} {k}")
