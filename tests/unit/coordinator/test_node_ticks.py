"""The coordinator node serving in ticks (coordinator.serving) over the in-process bus, driven turn by turn
as its process driver does (``_turn``), on a fake wall clock: a deliberately slow solve overloads it; it drops
what is late, serves the longest-unserved first, counts and reports the overload, and starves nobody."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmda.node.clock import RealtimeClock
from cmda.scenario.load import load_experiment
from cmda.transport.inproc import InprocBus, InprocTransport
from cmda.wire import codec, keys
from cmda.wire.messages import PROTOCOL_VERSION, Command, CoordinatorTick, Event, Header, Observation
from coordinator.design import design_all
from coordinator.node import CoordinatorNode

ROOT = Path(__file__).resolve().parents[3]
RUN = "t-ticks"
PERIOD, COST = 0.05, 0.004  # a solve costs 4 ms of the fake clock; the window closes 25 ms after the tick


class Wall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def fleet():
    exp = load_experiment(str(ROOT / "scenarios" / "wingrock.yaml"))
    base = list(design_all(exp).values())
    return exp, {f"a{i}": base[i % 2] for i in range(16)}


class Fleet:
    def __init__(self, exp, designs, *, spy: bool = True, batch_min: int = 8):
        self.bus, self.wall = InprocBus(), Wall()
        self.tel: list[object] = []
        if spy:
            InprocTransport(self.bus, "spy").subscribe(keys.all_telemetry(RUN),
                                                       lambda k, p: self.tel.append(codec.decode(p)))
        self.coord = CoordinatorNode(exp, InprocTransport(self.bus, "coordinator"), RUN, designs=designs,
                                     clock=RealtimeClock(PERIOD, 0.5), batch_min=batch_min)
        self.coord._wall = self.wall
        self.coord.join_budget_s = 60.0  # every join in its turn (a test of the budget sets its own)
        real = self.coord.batcher.solve

        def slow(jobs):  # every solve costs COST on the fake clock
            self.wall.t += COST * len(jobs)
            return real(jobs)

        self.coord.batcher.solve = slow
        self.designs = designs
        self.got: dict[str, list[Command]] = {a: [] for a in designs}
        self.seq = dict.fromkeys(designs, 0)
        tr = InprocTransport(self.bus, "agents")
        for a in designs:
            tr.subscribe(keys.cmd(RUN, a), lambda k, p, a=a: self._got(a, p))
        self.tr = tr

    def _got(self, aid, payload):
        m = codec.decode(payload)
        if isinstance(m, Command):
            self.got[aid].append(m)

    def observe(self, aid: str, step: int, sent: float) -> None:
        self.seq[aid] += 1
        a = self.designs[aid].agent
        x = np.asarray(a.x0, float) * (1 - 0.005 * step)
        obs = Observation(Header(PROTOCOL_VERSION, RUN, aid, self.seq[aid], step, sent), x, np.zeros(1), -1, -1,
                          np.zeros(1), -1, False)
        self.tr.publish(keys.obs(RUN, aid), codec.encode(obs))

    def turn(self) -> None:
        """What one turn of CoordinatorNode.run does with everything waiting in the inbox."""
        self.bus.pump()
        batch = []
        while not self.coord.inbox.empty():
            batch.append(self.coord.inbox.get_nowait())
        self.coord._turn(batch)
        self.bus.pump()


def test_an_overloaded_coordinator_serves_everyone_in_turn_and_says_so(fleet):
    exp, designs = fleet
    f = Fleet(exp, designs)
    for a in designs:  # the joins (no deadline): everyone is served, a few each turn
        f.observe(a, 0, f.wall.t)
    for _ in range(len(designs)):
        f.turn()
        if all(f.got.values()):
            break
    assert all(len(c) == 1 for c in f.got.values())
    joins_tel = len([m for m in f.tel if isinstance(m, CoordinatorTick)])
    ticks = 40
    for step in range(1, ticks + 1):
        f.wall.t = 1000.0 + step * PERIOD
        for a in designs:
            f.observe(a, step, f.wall.t)
        f.turn()
    served = {a: len(c) - 1 for a, c in f.got.items()}
    # 25 ms of slack, 4 ms a solve: 6 or 7 of 16 agents per tick, and every agent in turn
    assert 5 * ticks <= sum(served.values()) <= 8 * ticks
    assert max(served.values()) - min(served.values()) <= 2, served
    t = f.coord.counters()["ticks"]
    assert t["overloaded_ticks"] == ticks and t["deferred"] == 16 * ticks - sum(served.values()) and t["late"] == 0
    per = f.coord.counters()["agents"]
    assert sum(per[a]["deferred"] for a in designs) == t["deferred"]
    assert any("overloaded" in e.text for e in f.tel if isinstance(e, Event))
    ticks_tel = [m for m in f.tel if isinstance(m, CoordinatorTick)]
    assert len(ticks_tel) == ticks + joins_tel and all(m.deferred > 0 for m in ticks_tel[joins_tel:])
    assert sum(len(m.rows()) for m in ticks_tel) == sum(len(c) for c in f.got.values())


def test_an_observation_past_its_deadline_is_served_last_or_dropped_when_overloaded(fleet):
    exp, designs = fleet
    f = Fleet(exp, {a: designs[a] for a in ("a0", "a1", "a2")})
    for a in ("a0", "a1"):
        f.observe(a, 0, f.wall.t)
    f.turn()
    f.wall.t += PERIOD
    f.observe("a0", 1, f.wall.t - 0.8 * PERIOD)  # sent 40 ms ago: its window closed 15 ms ago
    f.observe("a1", 1, f.wall.t)
    f.turn()
    assert [len(f.got[a]) for a in ("a0", "a1")] == [2, 2]  # not overloaded: served, after a1
    assert f.got["a0"][-1].header.seq > f.got["a1"][-1].header.seq
    c = f.coord.counters()
    assert c["ticks"]["tardy"] == 1 and c["agents"]["a0"]["tardy"] == 1 and c["ticks"]["late"] == 0
    f.wall.t += PERIOD
    for a in ("a0", "a1"):
        f.observe(a, 2, f.wall.t)
    f.coord.served["a1"].cost_s = f.coord.served["a0"].cost_s = 0.02  # two cannot both make it: overloaded
    f.observe("a2", 0, f.wall.t)  # a join (no deadline)
    f.turn()
    f.wall.t += PERIOD
    f.observe("a2", 1, f.wall.t - 0.9 * PERIOD)  # late, in an overloaded tick: dropped
    for a in ("a0", "a1"):
        f.observe(a, 3, f.wall.t)
    f.turn()
    c = f.coord.counters()
    assert c["ticks"]["overloaded_ticks"] == 2 and c["agents"]["a2"]["late"] == 1 and len(f.got["a2"]) == 1


def test_one_batched_solve_per_tick_and_no_telemetry_without_an_observer(fleet):
    exp, designs = fleet
    f = Fleet(exp, designs, spy=False, batch_min=4)
    f.coord.batcher.solve = type(f.coord.batcher).solve.__get__(f.coord.batcher)  # not slowed
    for step in range(3):
        for a in designs:
            f.observe(a, step, f.wall.t)
        f.turn()
        f.wall.t += PERIOD
    assert all(len(c) == 3 for c in f.got.values())
    assert f.coord.batcher.batches == 3 and f.coord.batcher.batched == 16 * 3  # a1, a2 share one QP: one batch a tick
    assert not any(k.startswith(f"cmda/{RUN}/tel/") for k, _ in f.bus._queue)
    assert f.bus.delivered == 16 * 3 * 2 + 16  # observations, commands, fallback laws: no telemetry sent


def test_joins_wait_for_later_turns_while_the_joined_agents_are_served(fleet):
    exp, designs = fleet
    f = Fleet(exp, designs)
    f.coord.batcher.solve = type(f.coord.batcher).solve.__get__(f.coord.batcher)  # not slowed
    f.coord.join_budget_s = 0.0  # one join per turn
    f.observe("a0", 0, f.wall.t)
    f.turn()
    assert len(f.got["a0"]) == 1
    new = [a for a in designs if a != "a0"]
    for step in range(1, 4):
        f.wall.t += PERIOD
        f.observe("a0", step, f.wall.t)
        for a in new if step == 1 else ():
            f.observe(a, 0, f.wall.t)
        f.turn()
        assert len(f.got["a0"]) == 1 + step  # served every turn, whoever waits to join
        assert sum(1 for a in new if f.got[a]) == step  # one join a turn
    while f.coord._backlog:
        f.turn()  # what run() does while joins wait: a turn without waiting for the inbox
    assert all(len(f.got[a]) == 1 for a in new)
    assert f.coord.counters()["agents"]["a5"]["joined"]
