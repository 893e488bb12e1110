"""Command buffer and fallback: which MPC component the agent applies at a step.

The agent keeps the newest command packet (plan id, start step, planned sequence
``u^m_{s|s} .. u^m_{s+N-1|s}``). At step ``t`` it applies the element ``t - s`` of that plan; a
plan that has run out (or none at all) gives the fallback:

* ``zero``: ``u = 0`` (neither component is applied),
* ``hold``: the last applied ``u^m`` again, with ``u^a`` applied,
* ``adaptive-only``: ``u^m = 0`` with ``u^a`` applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRESH, PLAN, FALLBACK = 0, 1, 2
SOURCE_NAMES = {FRESH: "fresh", PLAN: "plan", FALLBACK: "fallback"}


@dataclass(frozen=True)
class Plan:
    plan_id: int
    start_step: int
    u: np.ndarray  # (N, m)


@dataclass(frozen=True)
class Selection:
    u_m: np.ndarray
    apply_adaptive: bool
    source: int
    plan_id: int      # -1 when no plan element was used
    plan_index: int   # -1 when no plan element was used


def newer(current: Plan | None, incoming: Plan) -> bool:
    return current is None or incoming.plan_id > current.plan_id


def select(plan: Plan | None, step: int, fallback: str, last_u_m: np.ndarray, m: int,
           use_buffer: bool = True) -> Selection:
    if plan is not None:
        i = step - plan.start_step
        if i == 0:
            return Selection(plan.u[0], True, FRESH, plan.plan_id, 0)
        if use_buffer and 0 < i < plan.u.shape[0]:
            return Selection(plan.u[i], True, PLAN, plan.plan_id, i)
    if fallback == "zero":
        return Selection(np.zeros(m), False, FALLBACK, -1, -1)
    if fallback == "hold":
        return Selection(np.array(last_u_m, dtype=float), True, FALLBACK, -1, -1)
    if fallback == "adaptive-only":
        return Selection(np.zeros(m), True, FALLBACK, -1, -1)
    raise ValueError(f"fallback: expected zero, hold or adaptive-only, got {fallback!r}")
