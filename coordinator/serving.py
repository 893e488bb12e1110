"""Serving in ticks (issue #22): the agents due in one turn of the coordinator's loop, scheduled
(:mod:`coordinator.ticks`), solved together (:mod:`coordinator.batching`), answered, recorded, and reported
once per tick.

A mixin of :class:`coordinator.node.CoordinatorNode` (it uses the node's transport, clock, served agents,
recorder and events). The node turns each observation it accepts into a :class:`Request`; one turn of its
process driver serves all of them in one :meth:`Serving._serve_tick` (the in-process driver, one message at
a time, serves each alone). In a tick:

1. :func:`coordinator.ticks.schedule` orders the agents longest-unserved first; under overload it defers
   those that would be answered after their deadline (``deferred``; a tick with any is *overloaded*) and drops
   the observations already past their deadline (``late``); without overload those are served last
   (``tardy``). Realtime only: the deadline is the agent's send time plus ``runtime.deadline`` of a period, on
   the wall clock (nodes on several hosts need synchronised clocks). Each kind is counted per agent and in
   all (:meth:`tick_counters`, ``metrics.json``); late and deferred ones are reported as an event (the first
   at once, then at most every :data:`cmda.node.base.LOG_INTERVAL` seconds with the counts since).
2. The MPCs of the served agents are solved, those of one linear design in one batch.
3. Each agent gets its command; the record gets its row.
4. One :class:`~cmda.wire.messages.CoordinatorTick` carries every served agent's solve, only when some
   observer subscribes to it (:meth:`cmda.transport.base.Transport.has_subscribers`).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from cmda.node.base import LOG_INTERVAL
from cmda.records import percentiles
from cmda.wire import codec, keys
from cmda.wire.messages import Command, CoordinatorTick
from coordinator.batching import BATCH_MIN, BatchSolver, Job
from coordinator.controller import CommandPlan, Joined
from coordinator.coupled_batching import batcher as coupled_batcher
from coordinator.served import KEPT, Served
from coordinator.ticks import Due, ahead, ewma, schedule

INTERNAL = "internal-error"
FAIR_HOLD_S = 1.0  # fair shares (coordinator.ticks.ahead) hold this long after the last overloaded tick
ACTIVE_PERIODS = 3  # an agent is active (counts for the fair share) while it sent within this many periods
JOIN_BUDGET_S = 0.02  # joins (governor, MPC) per turn of run(), the others wait for the next turn: serving goes on
IDS_BYTES = 60_000  # agent ids per CoordinatorTick (its ``agents`` string has a u16 length)


@dataclass(frozen=True)
class Request:
    """One agent due in a tick: what its command is computed from."""

    aid: str
    s: Served
    joined: Joined
    step: int
    x: np.ndarray
    u_a: np.ndarray
    predicted: bool
    arrival: float | None   # lockstep emulated uplink: the observation's virtual arrival time
    t_in: float             # perf_counter when its handling began (the record's step_ms)
    deadline: float | None  # wall clock; None: none (lockstep, a join)


class Serving:
    """Methods of the coordinator node that serve a tick (see the module docstring)."""

    def _init_serving(self, batch_min: int = BATCH_MIN) -> None:
        self.batcher = coupled_batcher(self.exp, self.designs, BatchSolver(batch_min), adapt=self.adapt)  # issue #27
        self._collect: list[Request] | None = None  # a turn of run(): requests wait here for its tick
        self._backlog: dict[str, tuple[Any, float | None]] = {}  # joins left for the next turn: (observation, arrival)
        self._join_spent = 0.0  # seconds of joins in this turn
        self.join_budget_s = JOIN_BUDGET_S
        self._unprepared = list(reversed(self.served))  # prepared ahead of their join, in the scenario's order
        self._wall = time.time
        self._k_cmd: dict[str, str] = {}  # agent -> its command key
        self.ticks = 0
        self._served_n = 0  # agent-steps served: the order of service (the scheduler's round robin)
        self.overloaded_ticks = 0
        self.late = 0
        self.deferred = 0
        self.tardy = 0
        self.tick_ms: deque[float] = deque(maxlen=KEPT)
        self._overload_note: tuple[float, int, int] | None = None  # (when last reported, late, deferred then)
        self._fair_until = 0.0  # wall clock: fair shares apply until then (FAIR_HOLD_S after an overloaded tick)
        self._fair_serves: dict[str, int] = {}  # serves per active agent since this overload began
        self._fair_floor = 0  # the least of them

    def _ahead(self, wall: float) -> set[str]:
        """While overloaded: the agents served more often than the least-served active one (coordinator.ticks)."""
        if wall >= self._fair_until:
            return set()
        period = getattr(self.clock, "period", None) or 0.0
        active = {a for a, s in self.served.items()
                  if s.active and wall - s.last_seen <= ACTIVE_PERIODS * period}
        self._fair_serves = {a: n for a, n in self._fair_serves.items() if a in active}
        held, self._fair_floor = ahead(self._fair_serves, active)
        return held

    def _deadline(self, step: int, send_time: float) -> float | None:
        """When the agent closes the window of ``step`` (realtime; the join has no deadline)."""
        period = getattr(self.clock, "period", None)
        if period is None or step <= 0:
            return None
        return send_time + self.clock.deadline_frac * period

    def _request(self, r: Request) -> None:
        if self._collect is not None:
            self._collect.append(r)
        else:
            self._serve_tick([r])

    def _serve_tick(self, reqs: list[Request]) -> None:
        t0 = time.perf_counter()
        wall = self._wall()
        held_back = self._ahead(wall)
        plan = schedule([Due(r.aid, r.deadline, r.s.served_order, r.s.cost_s or 0.0, r.aid in held_back)
                         for r in reqs], wall)
        if plan.overloaded or plan.late:
            if wall >= self._fair_until:  # a new overload: fair shares counted from here
                self._fair_serves, self._fair_floor = {}, 0
            self._fair_until = wall + FAIR_HOLD_S
        by = {r.aid: r for r in reqs}
        for aid in plan.late:
            by[aid].s.late += 1
        for aid in plan.deferred + plan.held:
            by[aid].s.deferred += 1
        self.deferred += len(plan.held)
        for aid in plan.tardy:
            by[aid].s.tardy += 1
        self.tardy += len(plan.tardy)
        self.late += len(plan.late)
        self.deferred += len(plan.deferred)
        self.overloaded_ticks += int(plan.overloaded)
        if plan.late or plan.deferred:
            self._note_overload(len(plan.late), len(plan.deferred), len(reqs))
        served = [by[a] for a in plan.serve]
        now = self._monotonic()
        for r in served:
            s = r.s
            self._fair_serves[r.aid] = self._fair_serves.get(r.aid, self._fair_floor) + 1  # a newcomer: at the floor
            self._served_n += 1
            s.last_step, s.served_at, s.served_order = r.step, now, self._served_n
            s.x_hat, s.u_a = np.asarray(r.x, float), np.asarray(r.u_a, float)
        t_solve = self._wall()  # costs on the scheduler's clock (a test's fake one)
        try:
            plans: list[CommandPlan | None] = list(self.batcher.solve(
                [Job(r.aid, r.s.ctrl, r.joined, r.step, r.x, r.u_a, r.s.last_result) for r in served]))
        except Exception:  # noqa: BLE001 - each agent is then solved (and fails, if it does) on its own
            plans = [None] * len(served)
        share = (self._wall() - t_solve) / max(len(served), 1)
        tel = self.tr.has_subscribers(self._k_tel)
        rows: list[tuple[Any, ...]] = []
        for r, p in zip(served, plans):
            t_out = self._wall()
            try:
                rows.append(self._answer(r, p))
            except Exception as exc:  # noqa: BLE001 - no agent's failure ends the tick of the others
                self.reject(INTERNAL, f"{type(exc).__name__}: {str(exc)[:200]}", level="error")
            r.s.cost_s = ewma(r.s.cost_s, share + self._wall() - t_out)
        self.flush_hosts()
        self.ticks += 1
        tick_ms = (time.perf_counter() - t0) * 1e3
        self.tick_ms.append(tick_ms)
        if tel and (rows or plan.late or plan.deferred):
            self._publish_tick(rows, tick_ms, len(plan.late), len(plan.deferred))

    def _answer(self, r: Request, p: CommandPlan | None) -> tuple[Any, ...]:
        """The command of one served agent, its record row; returns its telemetry row."""
        s, aid, step = r.s, r.aid, r.step
        if p is None:
            p = s.ctrl.command(r.joined, step, r.x, r.u_a, s.last_result)
        res = s.last_result = p.result
        self._count_solve(aid, s, step, res)
        s.u_m = res.u_plan[0]
        cmd = Command(self.header(step), self.incarnation, step, step, res.u_plan, res.x_plan, p.x_ref, p.u_ref,
                      res.ok, res.solve_ms, r.predicted)
        link = self.downlinks.get(aid)
        if link is None:
            if not self.queue_command(aid, cmd):  # its host's batch of this tick (coordinator/hostwire.py)
                k = self._k_cmd.get(aid)
                if k is None:
                    k = self._k_cmd[aid] = keys.cmd(self.run_id, aid)
                self.tr.publish(k, codec.encode(cmd))
        else:
            data = codec.encode(cmd)
            at = self.clock.tick_at(step)  # lockstep: sent when the observation (or its virtual arrival) is in
            if link.send(data, step, at if r.arrival is None else max(at, r.arrival)):
                from cmda.transport.emulated import link_telemetry

                k = keys.telemetry(self.run_id, "link", f"{aid}-down")
                if self.tr.has_subscribers(k):
                    self.tr.publish(k, codec.encode(link_telemetry(self.header(step), link)))
        step_ms = (time.perf_counter() - r.t_in) * 1e3
        self.recorder.append({f"{aid}/steps": step, f"{aid}/x_ref": p.x_ref, f"{aid}/u_ref": p.u_ref,
                              f"{aid}/solve_ms": res.solve_ms, f"{aid}/step_ms": step_ms, f"{aid}/ok": res.ok,
                              f"{aid}/predicted": r.predicted})
        s.solves += 1
        s.solve_ms.append(res.solve_ms)
        s.step_ms.append(step_ms)
        return aid, step, res.solve_ms, step_ms, res.ok, r.predicted, s.mpc_failures

    def _publish_tick(self, rows: list[tuple[Any, ...]], tick_ms: float, late: int, deferred: int) -> None:
        active = sum(1 for v in self.served.values() if v.active)
        chunks: list[list[tuple[Any, ...]]] = [[]]
        size = 0
        for row in rows:
            if size + len(row[0]) + 1 > IDS_BYTES:
                chunks.append([])
                size = 0
            chunks[-1].append(row)
            size += len(row[0]) + 1
        for chunk in chunks:
            cols = list(zip(*chunk)) if chunk else [()] * 7
            step = max(cols[1], default=0)
            tick = CoordinatorTick(self.header(step), ",".join(cols[0]), *(np.asarray(c, float) for c in cols[1:]),
                                   active, tick_ms, late, deferred, self.overloaded_ticks)
            self.tr.publish(self._k_tel, codec.encode(tick))

    def _note_overload(self, late: int, deferred: int, due: int) -> None:
        """The overload event: the first at once, then at most every LOG_INTERVAL s with the counts since."""
        now = self._monotonic()
        last = self._overload_note
        if last is None:
            self.event("warn", f"overloaded: of {due} agents due in a tick, {late} were past their deadline "
                               f"(dropped) and {deferred} could not be answered in time (served first next tick)")
        elif now - last[0] >= LOG_INTERVAL:
            self.event("warn", f"overloaded: {self.late - last[1]} late and {self.deferred - last[2]} deferred "
                               f"observations in the last {now - last[0]:.0f} s ({self.overloaded_ticks} overloaded "
                               f"ticks of {self.ticks} in all)")
        else:
            return
        self._overload_note = (now, self.late, self.deferred)

    def tick_counters(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "overloaded_ticks": self.overloaded_ticks, "late": self.late,
                "deferred": self.deferred, "tardy": self.tardy, "tick_ms": percentiles(self.tick_ms),
                "batched_solves": self.batcher.batches, "batched_agent_steps": self.batcher.batched,
                "batch_lanes_resolved": self.batcher.resolved}
