"""A deliberately overloaded coordinator in real time over Zenoh on loopback (issue #22): six wing-rock agents at
the paper's 20 Hz, each with its own Zenoh session, and a coordinator whose solve takes 15 ms per agent (a
sleep around the real solve), so it can answer about three of them per period. It degrades evenly: it
counts and reports the overload, and while all six run every agent is served about as often as the others
(counts from the coordinator's per-tick telemetry, no times)."""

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
from cmda.wire import codec, keys
from cmda.wire.messages import CoordinatorTick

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
    ticks_seen: list[CoordinatorTick] = []
    obs = ZenohTransport("observer", listen=[], connect=[ep])
    k_tel = keys.telemetry(run, "coordinator", keys.COORDINATOR)
    obs.subscribe(k_tel, lambda k, p: ticks_seen.append(codec.decode(p)))
    t_end = time.monotonic() + 30
    while not ctr.has_subscribers(k_tel) and time.monotonic() < t_end:
        time.sleep(0.01)
    stop = threading.Event()
    transports = [ctr, obs]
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
    assert all(v["joined"] for v in c["agents"].values()) and min(solves.values()) >= 10, solves
    # while all six are running (they join one after another and finish one after another), every agent is
    # served about as often as the others: by the coordinator's per-tick telemetry
    rows = [[r.agent for r in t.rows()] for t in ticks_seen]
    first = max(min(i for i, r in enumerate(rows) if a in r) for a in solves)
    last = min(max(i for i, r in enumerate(rows) if a in r) for a in solves)
    together = dict.fromkeys(solves, 0)
    for r in rows[first:last + 1]:
        for a in r:
            together[a] += 1
    overloaded = sum(1 for t in ticks_seen[first:last + 1] if t.deferred > 0)
    print(f"\nserved per agent {solves}; while all ran ({last - first + 1} ticks, {overloaded} overloaded) {together}; "
          f"ticks {ticks}")
    assert overloaded > 0
    # nobody starves, and an agent whose observations arrive when the others' do not is not served more (its
    # ticks are not crowded, but fair shares hold it back: coordinator.ticks.ahead); before them, a quiet run
    # here gave 96 and 83 against 26-28, after them 39-42 each
    assert min(together.values()) >= 5 and min(together.values()) >= 0.75 * max(together.values()), together
    assert sum(v["deferred"] for v in c["agents"].values()) == ticks["deferred"]
