"""In-process runner: the coordinator and every agent node on one deterministic bus."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

from agent.node import AgentNode
from cmda.scenario.experiment import Experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import keys
from coordinator.design import AgentDesign
from coordinator.node import CoordinatorNode


class RunFailed(RuntimeError):
    """The run did not produce a result (a node failed, the launch failed, a solver gave up)."""


@dataclass
class InprocRun:
    coordinator: CoordinatorNode
    agents: list[AgentNode]
    bus: InprocBus


def run_inproc(exp: Experiment, run_id: str, *, adapt: bool = True, steps: int | None = None,
               observer: Callable[[str, bytes], None] | None = None,
               progress: Callable[[int], None] | None = None, replay_links: Path | None = None,
               designs: Mapping[str, AgentDesign] | None = None, unobserved: bool = False) -> InprocRun:
    """Lockstep on one bus: deliver one message, let every node handle what it was given (``poll``),
    until nothing is left to deliver. One message at a time keeps the order of the bus the order in
    which the nodes act, so a run is reproducible bit for bit. What no node and no ``observer``
    subscribes to (the telemetry of a run without a dashboard) is dropped when it is published
    (``unobserved=True``: queued and delivered to nobody, as before; the trajectories are the same)."""
    bus = InprocBus(drop_unobserved=not unobserved)
    if observer is not None:
        InprocTransport(bus, "observer").subscribe(keys.all_telemetry(run_id), observer)
    from cmda.transport.emulated import agent_uplink, coordinator_downlinks

    coord = CoordinatorNode(exp, InprocTransport(bus, "coordinator"), run_id, adapt=adapt, designs=designs,
                            downlinks=coordinator_downlinks(exp, replay_links))
    agents = [AgentNode(exp, a.id, InprocTransport(bus, a.id), run_id, adapt=adapt, steps=steps,
                        uplink=agent_uplink(exp, a.id, replay_links)) for a in exp.agents]
    for a in agents:
        a.start()
    nodes: list[CoordinatorNode | AgentNode] = [coord, *agents]
    last = -1
    while True:
        n = bus.pump(limit=1)
        for node in nodes:
            n += node.poll()
        if coord.failed:
            raise RunFailed(coord.failed)
        if progress is not None:
            done_steps = min(a.engine.step for a in agents)
            if done_steps != last:
                progress(done_steps)
                last = done_steps
        if n == 0:
            break
    stuck = [a.sender for a in agents if not a.done]
    if stuck:
        raise RunFailed(f"agents {stuck} did not finish (no message left to deliver)")
    return InprocRun(coord, agents, bus)


def save_nodes(run: InprocRun, nodes_dir: Path) -> None:
    run.coordinator.save(nodes_dir)
    for a in run.agents:
        a.save(nodes_dir)
