"""A deliberately overloaded coordinator in real time over Zenoh on loopback (issue #22): six wing-rock agents at
the paper's 20 Hz, each with its own Zenoh session, and a coordinator whose solve takes 15 ms per agent (a
sleep around the real solve), so it can answer about three of them per period. It degrades evenly: it
counts and reports the overload, and every agent is served about as often as the others (counts, no times)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import yaml

from cmda.node.clock import RealtimeClock
from cmda.scenario.load import load_experiment
from cmda.transport.base import free_port
from cmda.transport.zenoh import ZenohTransport

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
M, STEPS, SOLVE_S = 6, 100, 0.015


def _scenario(tmp_path: Path) -> Path:
    src = yaml.safe_load((ROOT / "scenarios" / "wingrock.yaml").read_text())
    two = src["agents"]
    src["agents"] = [{**two[i % 2], "id": f"a{i + 1}"} for i in range(M)]
    src["steps"] = STEPS
    path = tmp_path / "six.yaml"
    path.write_text(yaml.safe_dump(src, sort_keys=False))
    return path


@pytest.mark.timeout(240)
def test_an_overloaded_coordinator_serves_every_agent_in_turn_and_reports_it(tmp_path):
    from agent.node import AgentNode
    from coordinator.node import CoordinatorNode

    exp = load_experiment(str(_scenario(tmp_path)))
    run = "it-overload"
    ep = f"tcp/127.0.0.1:{free_port()}"
    clock = lambda: RealtimeClock(exp.dt, exp.runtime.deadline)  # noqa: E731
    ctr = ZenohTransport("coordinator", listen=[ep])
    coord = CoordinatorNode(exp, ctr, run, clock=clock())
    coord.prepare()
    real = coord.batcher.solve

    def slow(jobs):
        time.sleep(SOLVE_S * len(jobs))
        return real(jobs)

    coord.batcher.solve = slow
    stop = threading.Event()
    transports = [ctr]
    threads = [threading.Thread(target=coord.run, args=(stop,), daemon=True)]
    agents = []
    try:
        for a in exp.agents:
            tr = ZenohTransport(f"agent-{a.id}", listen=[], connect=[ep])
            transports.append(tr)
            node = AgentNode(exp, a.id, tr, run, clock=clock())
            agents.append(node)
            threads.append(threading.Thread(target=node.run, args=(stop,), daemon=True))
        for node in agents:
            assert node.coordinator_seen.wait(30)
        for t in threads:
            t.start()
        t_end = time.monotonic() + 180
        while not all(n.done for n in agents) and time.monotonic() < t_end:
            time.sleep(0.1)
        assert all(n.done for n in agents), [n.sender for n in agents if not n.done]
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        for tr in transports:
            tr.close()
    c = coord.counters()
    ticks = c["ticks"]
    assert ticks["overloaded_ticks"] > 0 and ticks["deferred"] > 0, ticks
    assert any("overloaded" in e["text"] for e in c["events"])
    solves = {a: v["solves"] for a, v in c["agents"].items()}
    print(f"\nserved per agent {solves}; ticks {ticks}")
    assert all(v["joined"] for v in c["agents"].values())
    # served in turn: nobody starves, nobody is served twice as often as anybody else
    assert min(solves.values()) >= 0.5 * max(solves.values()) and min(solves.values()) >= 10, solves
    assert sum(v["deferred"] for v in c["agents"].values()) == ticks["deferred"]
