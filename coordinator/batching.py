"""The tracking MPCs of every agent served in one tick, in as few solves as possible (issue #22). Pure numpy.

Agents whose MPC is a per-agent DAQP :class:`~coordinator.mpc.linear.LinearMPC` on one shared
:class:`~coordinator.mpc.linear.CondensedQP` (same ``A``, ``B``, horizon, weights, ``beta``) have the same
Hessian; what differs per agent is the linear term (its state and its reference at its own step) and the
input box ``U - u^a`` (its own ``u^a``). When at least ``min_batch`` of them are due in a tick they are
solved together by :func:`coordinator.mpc.batched.solve_box_qp_batch` (exact primal-dual active set,
vectorized; DAQP for a lane that does not settle), each lane warm-started from the shifted active set of
its own last batched result. Everything else (nonlinear MPCs, OSQP, a group below ``min_batch``) is
solved per agent as before (:meth:`coordinator.controller.AgentController.command`).

A lane whose batched plan is not valid (non-finite, or outside ``U - u^a`` by more than ``BOUND_TOL``) is
solved again by its own per-agent MPC, so it fails (or not) exactly as a per-agent solve does: the
solver's status and the defined fallback are the per-agent ones. The batched plans equal DAQP's up to
rounding (``tests/unit/coordinator/test_batching.py``: at most ~1e-13 of the plan's scale on the shipped
wing-rock designs over closed loops, against the golden tests' 1e-10).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from coordinator.controller import AgentController, CommandPlan, Joined
from coordinator.mpc import BOUND_TOL, LinearMPC, MpcResult, solve_box_qp_batch

BATCH_MIN = 8  # agents of one design due in a tick from which they are solved together (docs/performance.md)


@dataclass(frozen=True)
class Job:
    aid: str
    ctrl: AgentController
    joined: Joined
    step: int
    x: np.ndarray
    u_a: np.ndarray
    previous: MpcResult | None


def batchable(joined: Joined) -> bool:
    """Can this agent's MPC be solved in a batch (a per-agent DAQP linear MPC)?"""
    mpc = joined.mpc
    return isinstance(mpc, LinearMPC) and mpc.qp_name == "daqp"


class BatchSolver:
    """Solves the jobs of a tick (see the module docstring); keeps, per agent, the active set of its last
    batched result (its warm start, used only when that result is handed back as ``previous``)."""

    def __init__(self, min_batch: int = BATCH_MIN, *, tol: float = 1e-9, max_iter: int = 30):
        self.min_batch, self.tol, self.max_iter = max(int(min_batch), 2), tol, max_iter
        self._warm: dict[str, tuple[MpcResult, np.ndarray, np.ndarray]] = {}
        self.batches = 0        # batched solves
        self.batched = 0        # agent-steps solved in a batch
        self.resolved = 0       # lanes solved again per agent (their batched plan was not valid)

    def solve(self, jobs: list[Job]) -> list[CommandPlan]:
        """One plan per job, in the jobs' order."""
        out: list[CommandPlan | None] = [None] * len(jobs)
        groups: dict[int, list[int]] = {}
        for i, j in enumerate(jobs):
            if batchable(j.joined):
                groups.setdefault(id(j.joined.mpc.design), []).append(i)
        for idx in groups.values():
            if len(idx) >= self.min_batch:
                for i, plan in zip(idx, self._batch([jobs[i] for i in idx])):
                    out[i] = plan
        for i, j in enumerate(jobs):
            if out[i] is None:
                self._warm.pop(j.aid, None)
                out[i] = j.ctrl.command(j.joined, j.step, j.x, j.u_a, j.previous)
        return out  # type: ignore[return-value]

    def _batch(self, jobs: list[Job]) -> list[CommandPlan]:
        t0 = time.perf_counter()
        mpcs: list[LinearMPC] = [j.joined.mpc for j in jobs]  # type: ignore[misc]
        D = mpcs[0].design
        K, N, m, n = len(jobs), D.N, D.m, D.n
        ks = [j.step - j.joined.offset for j in jobs]
        X = np.stack([np.asarray(j.x, float) for j in jobs])
        q = X @ D.Fx.T + np.stack([mpc._qref[min(mpc.L, k)] for mpc, k in zip(mpcs, ks)])
        UA = np.stack([np.asarray(j.u_a, float) for j in jobs])
        lo = np.tile(np.stack([mpc.lo for mpc in mpcs]) - UA, (1, N))  # stage-major, as u
        hi = np.tile(np.stack([mpc.hi for mpc in mpcs]) - UA, (1, N))
        up0 = np.zeros((K, n), dtype=bool)
        lw0 = np.zeros((K, n), dtype=bool)
        for r, j in enumerate(jobs):
            w = self._warm.get(j.aid)
            if w is not None and j.previous is not None and j.previous is w[0]:
                up0[r], lw0[r] = w[1], w[2]
        up0 = np.concatenate([up0[:, m:], up0[:, -m:]], axis=1)  # the shifted working set
        lw0 = np.concatenate([lw0[:, m:], lw0[:, -m:]], axis=1)
        sol = solve_box_qp_batch(D.H, D.Hinv, q, lo, hi, up0, lw0, tol=self.tol, max_iter=self.max_iter)
        u = sol.u
        ok = np.maximum(lo - u, u - hi).max(axis=1) <= BOUND_TOL  # False for NaN too
        XP = np.empty((K, N + 1, D.d))
        XP[:, 0] = X
        XP[:, 1:] = (X @ D.Sx.T + u @ D.Su.T).reshape(K, N, D.d)
        U = u.reshape(K, N, m)
        share = (time.perf_counter() - t0) * 1e3 / K
        self.batches += 1
        self.batched += K
        status = "pdas" if sol.n_fallback_qp == 0 else f"pdas ({sol.n_fallback_qp} by daqp)"
        plans = []
        its, oks = sol.iterations.tolist(), ok.tolist()
        for r, (j, k) in enumerate(zip(jobs, ks)):
            if not oks[r]:  # exactly what a per-agent solve does, its failure and fallback included
                self.resolved += 1
                self._warm.pop(j.aid, None)
                plans.append(j.ctrl.command(j.joined, j.step, j.x, j.u_a, j.previous))
                continue
            res = MpcResult(U[r], XP[r], True, status, share, int(its[r]))
            self._warm[j.aid] = (res, sol.upper[r], sol.lower[r])
            plans.append(CommandPlan(j.step, res, j.joined.ref.x_at(k), j.joined.ref.u_at(k)))
        return plans
