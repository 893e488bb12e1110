"""Per-host batched messages (issue #22, runtime.host_messages): a host's agents get the trajectories they get
alone, over one observation batch per turn and one command batch per coordinator tick; a batch that is not
well formed, or speaks for an agent its host does not have, is dropped and counted."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from agent.host import AgentHost
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import codec, keys
from cmda.wire.messages import PROTOCOL_VERSION, CommandBatch, Header, Observation, ObservationBatch
from coordinator.node import CoordinatorNode

SWARM = Path(__file__).parents[3] / "scenarios" / "swarm.yaml"
RUN = "hostwire-unit"


def _batched(exp):
    return dataclasses.replace(exp, runtime=dataclasses.replace(exp.runtime, host_messages=True))


def _coordinator_turn(coord) -> int:
    """What the coordinator's process driver does with its inbox: every message waiting, in one turn (tick)."""
    batch = []
    while not coord.inbox.empty():
        batch.append(coord.inbox.get_nowait())
    if batch:
        coord._turn(batch)
    return len(batch)


def _pump(bus, coord, host):
    while bus.pump() + _coordinator_turn(coord) + bus.pump() + host.poll():
        pass


def test_batched_messages_give_each_agent_its_trajectory_alone():
    exp = load_experiment(SWARM, "a1-a8")
    steps = 40
    alone = run_inproc(exp, RUN, steps=steps)
    bexp = _batched(exp)
    bus = InprocBus()
    seen: list[str] = []  # what went over the bus: key chunk and message type
    InprocTransport(bus, "spy").subscribe(f"cmda/{RUN}/*/*", lambda k, p: seen.append(
        f"{k.split('/')[2]} {type(codec.decode(p)).__name__}"))
    coord = CoordinatorNode(bexp, InprocTransport(bus, "coordinator"), RUN, hosts={"h1": [a.id for a in exp.agents]})
    host = AgentHost(bexp, [a.id for a in exp.agents], InprocTransport(bus, "host"), RUN, clock=lambda: None,
                     steps=steps, host="h1")
    host.start()
    _pump(bus, coord, host)
    assert host.done and coord.batches_in > 0 and coord.batches_out > 0 and coord.decode_errors == 0
    assert host.link.batches_out == coord.batches_in and host.link.batches_in == coord.batches_out
    # observations went in batches, commands came back in batches: only the final observations went alone
    assert seen.count("obs Observation") == len(exp.agents) and seen.count("obsb ObservationBatch") == coord.batches_in
    assert seen.count("cmd Command") == 0 and seen.count("cmdb CommandBatch") == coord.batches_out
    # one per tick, in which every agent is served (but the joins, budgeted per turn: up to one turn each)
    assert steps <= coord.batches_out <= steps + len(exp.agents)
    for a, b in zip(alone.agents, host.nodes):
        xa, xb = a.arrays(), b.arrays()
        for k in ("x", "K", "u"):
            scale = max(1.0, float(np.max(np.abs(xa[k]))))
            np.testing.assert_allclose(xb[k], xa[k], rtol=0, atol=1e-10 * scale, err_msg=f"{a.sender} {k}")


def _obs(aid, step=0, x=(1.0, 2.0)):
    return Observation(Header(PROTOCOL_VERSION, RUN, aid, 1, step, 1.0), np.array(x), np.zeros(1), -1, -1,
                       np.zeros(1), -1, False)


def test_the_coordinator_drops_a_row_its_host_does_not_speak_for_and_a_malformed_batch():
    exp = _batched(load_experiment(SWARM, "a1-a4"))
    bus = InprocBus()
    coord = CoordinatorNode(exp, InprocTransport(bus, "coordinator"), RUN, hosts={"h1": ["a1", "a2"], "h2": ["a3"]})
    rogue = InprocTransport(bus, "h1")
    k = keys.obs_batch(RUN, "h1")
    b = ObservationBatch.of(Header(PROTOCOL_VERSION, RUN, "h1", 1, 0, 1.0), [_obs("a1"), _obs("a3"), _obs("zz9")])
    rogue.publish(k, codec.encode(b))
    bad = dataclasses.replace(b, steps=np.array([0.5, 0.0, 0.0]))  # a step that is no integer
    rogue.publish(k, codec.encode(bad))
    short = dataclasses.replace(b, x=np.ones((2, 2)))  # two rows of x for three agents
    rogue.publish(k, codec.encode(short))
    rogue.publish(k, codec.encode(dataclasses.replace(b, header=dataclasses.replace(b.header, sender="h2"))))
    bus.pump()
    coord.poll()
    assert coord.rejected == {"not-hosted": 1, "unknown-agent": 1, "bad-value": 1, "wrong-shape": 1,
                              "wrong-sender": 1}, coord.rejected
    assert coord.served["a1"].joined is not None and coord.served["a3"].joined is None  # only a1 came in


def test_a_host_drops_a_command_row_for_an_agent_it_does_not_host():
    exp = _batched(load_experiment(SWARM, "a1-a3"))
    bus = InprocBus()
    host = AgentHost(exp, ["a1", "a2"], InprocTransport(bus, "host"), RUN, clock=lambda: None, host="h1")
    N = exp.agents[0].mpc.horizon
    cb = CommandBatch(Header(PROTOCOL_VERSION, RUN, keys.COORDINATOR, 1, 0, 1.0), "0123456789abcdef", "a1,a3",
                      np.zeros(2), np.zeros(2), np.zeros((2, N, 1)), np.zeros((2, N + 1, 2)), np.zeros((2, 2)),
                      np.zeros((2, 1)), np.ones(2), np.zeros(2), np.zeros(2))
    forger = InprocTransport(bus, "forger")
    forger.publish(keys.cmd_batch(RUN, "h1"), codec.encode(cb))
    forger.publish(keys.cmd_batch(RUN, "h1"), codec.encode(dataclasses.replace(cb, ok=np.array([2.0, 1.0]))))
    forger.publish(keys.cmd_batch(RUN, "h1"), codec.encode(dataclasses.replace(
        cb, header=dataclasses.replace(cb.header, sender="a2"))))
    bus.pump()
    delivered = host.link.distribute(host._inboxes)
    assert delivered == 1 and host.link.rejected == {"not-hosted": 1, "bad-value": 1, "wrong-sender": 1}
    key, cmd = host.nodes[0].inbox.get_nowait()
    assert cmd.start_step == 0 and cmd.incarnation == "0123456789abcdef"  # then a1 checks it as any command
