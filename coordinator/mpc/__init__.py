"""Tracking MPC (paper eq. ``MPC``) on the nominal model.

    min  sum_{i<N} ||x_i - x^r_{t+i}||_Q^2 + ||u_i - u^r_{t+i}||_R^2 + beta ||x_N - x^r_{t+N}||_{Qf}^2
    s.t. x_0 = x_t,  x_{i+1} = F(x_i, u_i),  u_i + u^a_t in U

No state or terminal constraint. References beyond the governor horizon are ``(x_e, u_e)``.
The terminal cost is taken about ``x^r_{t+N}``, which is ``x_e`` whenever ``t + N >= N_gov``:
always in the paper's setting of equal horizons, which its proofs use (``x^r_{t+N} = 0``); with a
longer governor horizon it keeps the terminal cost consistent with the reference
(docs/reproduction.md, "terminal cost").
IPOPT trial points where the model is not finite (the CSTR's ``exp(theta3/z)`` for ``z <= 0``)
are rejected by its line search; CasADi's per-evaluation warnings about them are silenced.

* :class:`LinearTrackingMPC`: condensed QP, OSQP set up once (fixed sparsity); every step only
  ``q``, ``l`` and ``u`` change; OSQP warm-starts from the previous solution.
* :class:`NonlinearTrackingMPC`: multiple shooting, CasADi + IPOPT, warm-started from the
  shifted previous solution (primal and dual).

A solve that fails (status not solved, non-finite, or a plan outside ``U``) is data: the result
carries ``ok=False`` and the plan is the shifted previous plan (the caller counts it).
"""

from __future__ import annotations

from cmda.models import Box, Model
from coordinator.governor import Reference
from coordinator.mpc.base import BOUND_TOL, MpcResult, shift_plan
from coordinator.mpc.linear import LinearTrackingMPC
from coordinator.mpc.nonlinear import NonlinearTrackingMPC

__all__ = ["BOUND_TOL", "LinearTrackingMPC", "MpcResult", "NonlinearTrackingMPC", "make_mpc", "shift_plan"]


def make_mpc(model: Model, ref: Reference, N: int, Q, R, Qf, beta: float, U: Box, max_iter: int = 200):
    if model.linear:
        return LinearTrackingMPC(model, ref, N, Q, R, Qf, beta, U)
    return NonlinearTrackingMPC(model, ref, N, Q, R, Qf, beta, U, max_iter=max_iter)
