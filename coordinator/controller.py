"""The coordinator's per-agent numerics: governor at join, tracking MPC per step.

``AgentController`` holds one agent's design (built offline, nominal information only:
:class:`coordinator.design.NominalAgent`). :meth:`AgentController.join` solves the reference
governor from the state the agent reports and builds its tracking MPC once: the result is a
:class:`Joined` value, and :meth:`AgentController.command` needs one, so there is no command
before the join. A failed solve is data (``MpcResult.ok`` False, the shifted previous plan):
the caller counts it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.design import AgentDesign
from coordinator.governor import Reference, solve_governor
from coordinator.mpc import LinearTrackingMPC, MpcResult, NonlinearTrackingMPC, make_mpc


@dataclass(frozen=True)
class CommandPlan:
    step: int
    result: MpcResult
    x_ref: np.ndarray
    u_ref: np.ndarray


@dataclass(frozen=True)
class Joined:
    """An agent the coordinator has joined: its governor reference and its tracking MPC (the compiled
    solver and its warm start, a resource built once)."""

    ref: Reference
    mpc: LinearTrackingMPC | NonlinearTrackingMPC


class AgentController:
    def __init__(self, design: AgentDesign, *, adapt: bool = True):
        self.design, self.adapt = design, adapt
        self.agent = design.agent

    def join(self, x0: np.ndarray) -> Joined:
        """Solve the reference governor from the state the agent reports (raises GovernorInfeasible)."""
        d, a = self.design, self.agent
        ref = solve_governor(a.model, np.asarray(x0, float), a.x_e, a.u_e, a.governor.horizon, d.Q_gov, d.R_gov,
                             d.X_r, d.U_r, max_horizon=a.governor.max_horizon)
        mpc = make_mpc(a.model, ref, a.mpc.horizon, d.Q_mpc, d.R_mpc, d.Qf, a.mpc.beta, a.U, a.mpc.max_iter)
        return Joined(ref, mpc)

    def command(self, joined: Joined, step: int, x: np.ndarray, u_a: np.ndarray) -> CommandPlan:
        """The tracking MPC's plan from ``x_t`` (``u + u^a_t`` in ``U``) and the reference at ``step``."""
        res = joined.mpc.solve(np.asarray(x, float), step, np.asarray(u_a, float))
        return CommandPlan(step, res, joined.ref.x_at(step), joined.ref.u_at(step))
