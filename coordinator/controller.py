"""The coordinator's per-agent numerics: governor at join, tracking MPC per step.

``AgentController`` holds the compiled solvers of one agent (built once) and its reference.
It sees only nominal information (:class:`coordinator.design.NominalAgent`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coordinator.design import AgentDesign
from coordinator.governor import Reference, solve_governor
from coordinator.mpc import MpcResult, make_mpc


@dataclass(frozen=True)
class CommandPlan:
    step: int
    result: MpcResult
    x_ref: np.ndarray
    u_ref: np.ndarray


class AgentController:
    def __init__(self, design: AgentDesign, *, adapt: bool = True):
        self.design, self.adapt = design, adapt
        self.agent = design.agent
        self.ref: Reference | None = None
        self.mpc = None
        self.failures = 0

    def join(self, x0: np.ndarray) -> Reference:
        """Solve the reference governor from the state the agent reports (raises GovernorInfeasible)."""
        d, a = self.design, self.agent
        self.ref = solve_governor(a.model, np.asarray(x0, float), a.x_e, a.u_e, a.governor.horizon, d.Q_gov, d.R_gov,
                                  d.X_r, d.U_r, max_horizon=a.governor.max_horizon)
        self.mpc = make_mpc(a.model, self.ref, a.mpc.horizon, d.Q_mpc, d.R_mpc, d.Qf, a.mpc.beta, a.U,
                            a.mpc.max_iter)
        return self.ref

    def command(self, step: int, x: np.ndarray, u_a: np.ndarray) -> CommandPlan:
        if self.mpc is None or self.ref is None:
            raise RuntimeError("command before join")
        res = self.mpc.solve(np.asarray(x, float), step, np.asarray(u_a, float))
        if not res.ok:
            self.failures += 1
        return CommandPlan(step, res, self.ref.x_at(step), self.ref.u_at(step))
