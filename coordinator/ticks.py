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


@dataclass(frozen=True)
class TickPlan:
    serve: tuple[str, ...]     # in this order
    late: tuple[str, ...]      # past their deadline already, in an overloaded tick: dropped
    deferred: tuple[str, ...]  # would miss their deadline behind the served ones: not served this tick
    tardy: tuple[str, ...] = ()  # past their deadline already, served last (the tail of ``serve``)

    @property
    def overloaded(self) -> bool:
        return bool(self.deferred)


def schedule(due: Sequence[Due], now: float) -> TickPlan:
    """The plan of one tick started at ``now`` (see the module docstring). Deterministic: ties in
    ``served_at`` are broken by agent id."""
    past: list[str] = []
    serve: list[str] = []
    deferred: list[str] = []
    t = now
    for d in sorted(due, key=lambda d: (d.served_at, d.aid)):
        if d.deadline is not None and d.deadline <= now:
            past.append(d.aid)
        elif d.deadline is None or not serve or t + d.cost <= d.deadline:
            serve.append(d.aid)
            t += max(d.cost, 0.0)
        else:
            deferred.append(d.aid)
    if deferred:
        return TickPlan(tuple(serve), tuple(past), tuple(deferred))
    return TickPlan(tuple(serve + past), (), (), tuple(past))


def ewma(old: float | None, new: float, weight: float = 0.2) -> float:
    """An exponentially weighted mean of the costs measured so far (the first measurement as it is)."""
    return new if old is None else (1.0 - weight) * old + weight * new
