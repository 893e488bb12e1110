"""One state file per host (issue #22, agent/hoststate.py): what a host writes is what each of its agents
restores, bad files are refused with the file named, and a host writes far fewer files than its agents
would alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent import hoststate
from agent.host import AgentHost
from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from coordinator.node import CoordinatorNode

SWARM = Path(__file__).parents[3] / "scenarios" / "swarm.yaml"


def _snap(rng, d, m, q, step):
    return {"step": step, "x": rng.normal(size=d), "K": rng.normal(size=(m, q)), "last_u_m": rng.normal(size=m),
            "join_step": step // 2, "join_x": rng.normal(size=d)}


def test_the_file_holds_every_agent_of_any_shape(tmp_path):
    rng = np.random.default_rng(0)
    snaps = [("a1", _snap(rng, 2, 1, 3, 10)), ("b7", _snap(rng, 3, 2, 4, 0)), ("a2", _snap(rng, 2, 1, 3, 99))]
    path = tmp_path / "host-h1.npz"
    hoststate.write(path, snaps)
    back = hoststate.read(path)
    assert list(back) == ["a1", "b7", "a2"]
    for aid, s in snaps:
        for k in ("step", "join_step"):
            assert back[aid][k] == s[k]
        for k in ("x", "K", "last_u_m", "join_x"):
            np.testing.assert_array_equal(back[aid][k], np.ravel(s[k]))


@pytest.mark.parametrize("content", [b"", b"not a zip", b"PK\x03\x04 truncated"])
def test_a_file_that_is_not_one_is_refused_with_its_name(tmp_path, content):
    path = tmp_path / "host-h1.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="host-h1.npz"):
        hoststate.read(path)


def test_lengths_that_do_not_add_up_are_refused(tmp_path):
    rng = np.random.default_rng(1)
    arrays = hoststate.pack([("a1", _snap(rng, 2, 1, 3, 5))])
    arrays["x_len"] = np.array([3])
    path = tmp_path / "host-h1.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="x: expected 1 lengths"):
        hoststate.read(path)


def _run_host(exp, run_id, steps, state_file, *, resume=False):
    bus = InprocBus()
    coord = CoordinatorNode(exp, InprocTransport(bus, "coordinator"), run_id)
    host = AgentHost(exp, [a.id for a in exp.agents], InprocTransport(bus, "host"), run_id,
                     clock=lambda: None, steps=steps, state_file=state_file)
    resumed = host.resume() if resume else []
    host.start()
    while True:
        n = bus.pump() + coord.poll() + bus.pump() + host.poll()
        if n == 0:
            break
    return host, resumed


def test_a_host_writes_one_file_and_its_agents_resume_from_it(tmp_path):
    exp = load_experiment(SWARM, "a1-a6")
    path = tmp_path / "state" / "host-h1.npz"
    host, _ = _run_host(exp, "hoststate-unit", 30, path)
    assert host.done and path.exists() and not list(path.parent.glob("agent-*"))
    # lockstep in-process: far fewer writes than agent-steps (6 x 30); at least the final one
    assert 1 <= host.state_writes < 6 * 30
    back = hoststate.read(path)
    for n in host.nodes:
        snap = n.engine.snapshot()
        assert back[n.sender]["step"] == snap["step"] == 30  # the last write holds the end of the run
        np.testing.assert_array_equal(back[n.sender]["K"], np.ravel(snap["K"]))
    # a new host resumes every agent at the step and with the weights of the file
    again, resumed = _run_host(exp, "hoststate-unit", 30, path, resume=True)
    assert [n.sender for n in resumed] == [a.id for a in exp.agents]
    for n in resumed:
        assert n.resumed_from == 30


def test_a_file_of_another_shape_is_refused_naming_the_agent(tmp_path):
    exp = load_experiment(SWARM, "a1-a2")
    path = tmp_path / "host-h1.npz"
    rng = np.random.default_rng(2)
    hoststate.write(path, [("a1", _snap(rng, 3, 1, 3, 4))])  # d = 3: the wing rock has d = 2
    host = AgentHost(exp, ["a1", "a2"], InprocTransport(InprocBus(), "host"), "hoststate-unit", clock=lambda: None,
                     state_file=path)
    with pytest.raises(ValueError, match="agent a1"):
        host.resume()
