"""A tick's solves with the scenario's couplings (issue #27): a coupled group in one QP per tick, the rest as
before (:class:`coordinator.batching.BatchSolver`).

The one hook in the serving path is :func:`batcher` (``coordinator/serving.py``, ``_init_serving``): without
couplings it returns the :class:`BatchSolver` itself, so nothing changes for an uncoupled scenario. With
couplings, the jobs of a tick that belong to a coupled group (:func:`coordinator.coupling.groups`) are
solved in one :class:`coordinator.coupling.CoupledSolver` QP over the whole group: the members of the tick
from their reported states; a member already answered at this step fixed at the plan it was given (what
it applies); every other member free, from the state its last plan predicts for this step (its scenario
``x0`` before it joins) and its last ``u^a``, so the group keeps room for it. Those free plans are
proposals: each member is solved again from its own report when its observation comes. The in-process
lockstep delivers one observation per tick, so there each member replans against the others' given plans
in turn (the sequential scheme of Richards & How 2007); a realtime turn collects a step's observations
into one tick and solves the group at once. Every solve's least slack per coupling: :attr:`slack`.

Not here (docs/coupling.md, limits): the hedge against a command lost on its way (the in-process closed
loop, cmda.harness.coupled_loop, has it): the serving path does not know which plan an agent is on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from coordinator.batching import BatchSolver, Job
from coordinator.controller import CommandPlan
from coordinator.coupling import CoupledSolver, Member, groups
from coordinator.mpc import LinearMPC, MpcResult


def batcher(exp: Any, designs: dict, base: BatchSolver, *, adapt: bool = True) -> Any:
    """The tick solver of a node: ``base`` when ``exp`` has no couplings, else :class:`CoupledBatches` on it."""
    if not getattr(exp, "couplings", ()):
        return base
    return CoupledBatches(exp, designs, base, adapt=adapt)


def _padded(a: np.ndarray, age: int, rows: int) -> np.ndarray:
    out = a[min(age, a.shape[0] - 1):]
    return np.vstack([out, np.repeat(out[-1:], rows - out.shape[0], axis=0)]) if out.shape[0] < rows else out[:rows]


class CoupledBatches:
    def __init__(self, exp: Any, designs: dict, base: BatchSolver, *, adapt: bool = True):
        from cmda.models import ancillary_gain

        self.base, self.designs = base, designs
        ids = [a.id for a in exp.agents]
        gains = {}
        for a in exp.agents:
            g = ancillary_gain(a.model, a.x_e, a.u_e, a.mpc.Q, a.mpc.R)
            if g is not None:
                gains[a.id] = np.asarray(g[0], float)
        self.solvers = [CoupledSolver(exp.couplings, designs, g, adapt=adapt, gains=gains,
                                      plan_feedback=exp.runtime.plan_feedback) for g in groups(exp.couplings, ids)]
        self.of = {aid: s for s in self.solvers for aid in s.group}
        self._last: dict[str, tuple[MpcResult, int]] = {}  # each member's last plan and its step
        self.slack: dict[str, float] = {}
        self._mpc: dict[str, Any] = {}            # each member's Joined (its MPC and reference)
        self._ua: dict[str, np.ndarray] = {}       # each member's last reported u^a
        self.coupled = 0     # coupled solves
        self.uncoupled = 0   # agent-steps of a group solved alone (a member without a plan yet)

    def __getattr__(self, name: str) -> Any:  # the base's counters (batches, batched, resolved)
        return getattr(self.base, name)

    def solve(self, jobs: list[Job]) -> list[CommandPlan]:
        out: list[CommandPlan | None] = [None] * len(jobs)
        by_group: dict[int, list[int]] = {}
        for i, j in enumerate(jobs):
            s = self.of.get(j.aid)
            if s is not None and isinstance(j.joined.mpc, LinearMPC):
                by_group.setdefault(id(s), []).append(i)
        for s in self.solvers:
            idx = by_group.get(id(s), [])
            by_step: dict[int, list[int]] = {}
            for i in idx:  # members a step apart (lockstep over Zenoh): one solve per step, the earlier first
                by_step.setdefault(jobs[i].step, []).append(i)
            for step in sorted(by_step):
                sub = by_step[step]
                for i, plan in zip(sub, self._group(s, [jobs[i] for i in sub])):
                    out[i] = plan
                    if plan is not None:
                        self._last[jobs[i].aid] = (plan.result, step)
        rest = [i for i, p in enumerate(out) if p is None]
        for i, plan in zip(rest, self.base.solve([jobs[i] for i in rest])):
            out[i] = plan
        for j, p in zip(jobs, out):
            if j.aid in self.of and p is not None:
                self._last[j.aid] = (p.result, j.step)
        return out  # type: ignore[return-value]

    def _group(self, s: CoupledSolver, jobs: list[Job]) -> list[CommandPlan | None]:
        """One QP over the whole group: the members of this tick with their reported states; the members
        already answered at this step fixed at the plan they were given; the others free, from the state
        their last plan predicts for this step (or their scenario x0 before they join) and their last u^a,
        so they keep room for themselves (their plans here are proposals: each is solved again, from its
        reported state, when its own observation comes)."""
        here = {j.aid: j for j in jobs}
        step = max(j.step for j in jobs)
        for j in jobs:
            self._mpc[j.aid] = j.joined
        members: dict[str, Member] = {}
        for aid in s.group:
            j = here.get(aid)
            if j is not None:
                members[aid] = Member(j.joined.mpc, j.step - j.joined.offset, np.asarray(j.x, float),
                                      np.asarray(j.u_a, float), j.previous)
                continue
            joined = self._joined(aid)
            last = self._last.get(aid)
            k = step - joined.offset
            if last is not None and last[1] >= step:  # answered at this step: what it applies (a member already
                # a step ahead, lockstep over Zenoh: its newer plan, a step late; docs/coupling.md, limits)
                res = last[0]
                members[aid] = Member(joined.mpc, k, res.x_plan[0], self._ua[aid], None,  # the u^a it adds
                                      fixed=(res.u_plan, res.x_plan))
                continue
            if last is not None:
                res, at = last
                age = min(step - at, res.x_plan.shape[0] - 1)
                x, prev = res.x_plan[age], res
            else:
                x, prev = np.asarray(self.designs[aid].agent.x0, float), None
            members[aid] = Member(joined.mpc, k, x, self._ua.get(aid, np.zeros(joined.mpc.lo.size)), prev)
        for j in jobs:
            self._ua[j.aid] = np.asarray(j.u_a, float)
        res = s.solve(members)
        self.coupled += 1
        for name, v in res.slack.items():
            self.slack[name] = v
        plans: list[CommandPlan | None] = []
        for j in jobs:
            k = j.step - j.joined.offset
            plans.append(CommandPlan(j.step, res.results[j.aid], j.joined.ref.x_at(k), j.joined.ref.u_at(k)))
        return plans

    def _joined(self, aid: str) -> Any:
        """The member's joined MPC: the one its jobs carried, or (before it joins) the one its join from the
        scenario's x0 builds (the same reference: coordinator.controller.AgentController.join)."""
        if aid not in self._mpc:
            from coordinator.controller import AgentController

            d = self.designs[aid]
            self._mpc[aid] = AgentController(d).join(np.asarray(d.agent.x0, float))
        return self._mpc[aid]
