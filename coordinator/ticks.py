"""The coordinator's tick scheduler (issue #22): which of the agents due in a tick are served, in which order. Pure.

A *tick* is one turn of the coordinator's loop: it takes everything waiting in its inbox and keeps, per
agent, only the newest observation (:meth:`coordinator.node.CoordinatorNode._turn`). :func:`schedule`
then decides, from each due agent's deadline, when it was last served and what serving it costs:

* **served**, oldest-served first (the agent that has waited longest since its last command goes first),
  each while it can still be answered before its deadline given what the agents before it cost;
* **deferred**: it would be answered after its deadline behind those served first. The tick is then
  *overloaded*; a deferred agent has the oldest service time at the next tick, so it is served first
  there: under overload every agent loses steps in turn, none starves;
* **late**: its deadline has passed already (the agent has closed that step's window and plays its
  buffered plan). In an overloaded tick it is dropped (counted ``late``); otherwise it is served after
  all the others (``tardy``): the agent buffers the plan and plays its next element at the next step.

The first agent in that order is always served (even when its cost estimate is larger than its
slack): a tick always makes progress, and an estimate that is too pessimistic cannot starve anyone.
Agents without a deadline (lockstep, an agent's join) are never late nor deferred.

* **held** (fair shares under overload): oldest-served-first is fair only among the agents of one tick.
  An agent whose observations arrive between the others' gets ticks of its own and is served nearly
  every step while the crowded ones share what is left (measured: 96 and 83 serves against 26-28 of six
  agents at 20 Hz with a 15 ms solve). So while the coordinator is overloaded the caller marks an agent
  ``ahead`` when it has been served more than once more often than the least-served active agent since
  the overload began (:func:`ahead`), and such an agent is not served (``held``, counted as deferred)
  even when the coordinator would be idle: that time goes to the agents behind it, whose observations
  come next.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Due:
    """One agent due in a tick."""

    aid: str
    deadline: float | None  # by when its command must be out (the caller's clock); None: no deadline
    served_at: float        # when it was last served (any clock, or an order of service: only the order matters)
    cost: float             # estimated time to serve it (seconds; 0 when unknown)
    ahead: bool = False     # overloaded, and served over once more than the least-served active agent (ahead)


@dataclass(frozen=True)
class TickPlan:
    serve: tuple[str, ...]     # in this order
    late: tuple[str, ...]      # past their deadline already, in an overloaded tick: dropped
    deferred: tuple[str, ...]  # would miss their deadline behind the served ones: not served this tick
    tardy: tuple[str, ...] = ()  # past their deadline already, served last (the tail of ``serve``)
    held: tuple[str, ...] = ()   # ahead of their fair share while overloaded: not served this tick

    @property
    def overloaded(self) -> bool:
        """Capacity ran out in this tick (deferred); holding an agent back for fairness is not overload."""
        return bool(self.deferred)


def schedule(due: Sequence[Due], now: float) -> TickPlan:
    """The plan of one tick started at ``now`` (see the module docstring). Deterministic: ties in
    ``served_at`` are broken by agent id."""
    past: list[str] = []
    serve: list[str] = []
    deferred: list[str] = []
    held = tuple(d.aid for d in sorted(due, key=lambda d: d.aid) if d.ahead and d.deadline is not None)
    t = now
    for d in sorted(due, key=lambda d: (d.served_at, d.aid)):
        if d.aid in held:
            continue
        if d.deadline is not None and d.deadline <= now:
            past.append(d.aid)
        elif d.deadline is None or not serve or t + d.cost <= d.deadline:
            serve.append(d.aid)
            t += max(d.cost, 0.0)
        else:
            deferred.append(d.aid)
    if deferred:
        return TickPlan(tuple(serve), tuple(past), tuple(deferred), (), held)
    return TickPlan(tuple(serve + past), (), (), tuple(past), held)


def ahead(serves: dict[str, int], active: set[str], slack: int = 1) -> tuple[set[str], int]:
    """The agents served more than ``slack`` times more often than the least-served one since the overload
    began, and that least count. ``serves`` holds only active agents (the caller drops an agent that stopped
    sending, and a newcomer starts at the least count: neither holds the others back)."""
    counts = [n for a, n in serves.items() if a in active]
    if not counts:
        return set(), 0
    floor = min(counts)
    return {a for a, n in serves.items() if a in active and n > floor + slack}, floor


def ewma(old: float | None, new: float, weight: float = 0.2) -> float:
    """An exponentially weighted mean of the costs measured so far (the first measurement as it is)."""
    return new if old is None else (1.0 - weight) * old + weight * new
