"""The generated functions of the multiple-shooting SQP (:mod:`coordinator.mpc.sqp`), built once per model.

All inputs and outputs are dense and column-major (:mod:`coordinator.mpc.codegen` calls them). With
``z = d + m`` and the blocks ``k = 0..N`` of the variables ``dz_k = [dX_k; dU_k]`` (``dX_0 = 0``,
``dU_N`` absent):

* ``qp(X, U, lam, XT, UR) -> (J, theta, M, Zt, r, g, z0, A)`` at the nodes ``X`` (``d x N+1``,
  ``X_0 = x_t``), inputs ``U`` (``m x N``) and multipliers ``lam`` (``d x N``, ``lam_{i+1}`` of the
  dynamics of stage ``i``):

  - ``J``: half the objective; ``theta = sum_i |c_i|_1`` with the defects ``c_i = F(X_i, U_i) - X_{i+1}``;
  - ``M`` (``z x z(N+1)``): the QP's blocks ``blkdiag(W_k, R) + nabla^2_{(x,u)} (lam_{k+1}' F)(X_k, U_k)``
    (``exact``; the second term left out otherwise), ``W_k = Q`` (``beta Qf`` at ``k = N``), no x part at
    ``k = 0``;
  - ``Zt`` (``Nm x z(N+1)``): ``Z' `` with ``Z_k = d dz_k / dU = [S_k; E_k]``, the sensitivities
    ``S_{k+1} = A_k S_k + [0 .. B_k .. 0]`` of the linearised dynamics (condensing) and the selectors
    ``E_k``; ``z0`` (``z(N+1)``): the free responses ``[s_k; 0]``, ``s_{k+1} = A_k s_k + c_k``;
  - ``g`` (``z(N+1)``): the gradient of ``J``; ``r = M z0 + g`` (so the condensed QP is
    ``H = Z' M Z``, ``h = Z' r``); ``A = [A_0 .. A_{N-1}]``;

* ``adjoint(A, w) -> lam``: ``lam_N = w_N``, ``lam_i = w_i + A_i' lam_{i+1}``;
* ``merit(X, U, XT, UR) -> (J, theta)``; ``rollout(x_t, U) -> X``.

Stage kernels are SX functions mapped (``map``) or accumulated (``mapaccum``) over the horizon, so
the generated C is loops around small straight-line kernels (it compiles in seconds). The stage's
map, Jacobians and Hessian are one kernel: they share subexpressions (3925 instructions for the
CSTR's RK4 against 1309 + 2946 as two functions, 56 against 88 us per horizon).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def sx_model(F: ca.Function) -> ca.Function:
    """``F`` as an SX function (``expand``ed if it is MX) so that everything below is one flat SX graph."""
    return F if F.is_a("SXFunction") else F.expand()


def build_functions(F: ca.Function, d: int, m: int, N: int, Q: np.ndarray, R: np.ndarray, Qf_beta: np.ndarray,
                    exact: bool = True, prefix: str = "cmda_sqp") -> dict[str, ca.Function]:
    Fs = sx_model(F)
    n, z = N * m, d + m
    xs, us, ls = ca.SX.sym("x", d), ca.SX.sym("u", m), ca.SX.sym("lam", d)
    fx = Fs(xs, us)
    outs = [fx, ca.jacobian(fx, xs), ca.jacobian(fx, us)]
    if exact:
        outs.append(ca.hessian(ca.dot(ls, fx), ca.vertcat(xs, us))[0])
    stage = ca.Function(f"{prefix}_stage", [xs, us, ls], outs)
    s_k, G_k = ca.SX.sym("s", d), ca.SX.sym("G", d, n)
    A_k, B_k, c_k, e_k = ca.SX.sym("A", d, d), ca.SX.sym("B", d, m), ca.SX.sym("c", d), ca.SX.sym("e", 1, N)
    cond = ca.Function(f"{prefix}_cond", [ca.vertcat(s_k, ca.vec(G_k)), A_k, B_k, c_k, e_k],
                       [ca.vertcat(ca.mtimes(A_k, s_k) + c_k, ca.vec(ca.mtimes(A_k, G_k) + ca.kron(e_k, B_k)))])
    Qd, Rd, Qfd = ca.DM(Q), ca.DM(R), ca.DM(Qf_beta)
    X, U, Lam = ca.MX.sym("X", d, N + 1), ca.MX.sym("U", m, N), ca.MX.sym("L", d, N)
    XT, UR = ca.MX.sym("XT", d, N), ca.MX.sym("UR", m, N)
    E, dU = X[:, 1:] - XT, U - UR
    gx = ca.horzcat(ca.mtimes(Qd, E[:, :N - 1]), ca.mtimes(Qfd, E[:, N - 1]))
    gu = ca.mtimes(Rd, dU)
    J = 0.5 * (ca.sum1(ca.sum2(E * gx)) + ca.sum1(ca.sum2(dU * gu)))
    f_all, A_all, B_all, *H_all = stage.map(N)(X[:, :N], U, Lam)
    c = f_all - X[:, 1:]
    theta = ca.sum1(ca.sum2(ca.fabs(c)))
    out = cond.mapaccum(f"{prefix}_acc", N)(ca.MX.zeros(d + d * n, 1), A_all, B_all, c,
                                            ca.reshape(ca.DM.eye(N), 1, N * N))
    G = ca.reshape(out[d:, :], d, n * N)  # [S_1 .. S_N]
    Zero = ca.DM.zeros
    Ms, Zs, z0s, gs = [], [], [], []
    for k in range(N + 1):
        Ek = ca.DM.zeros(m, n)
        if k < N:
            Ek[:, k * m:(k + 1) * m] = ca.DM.eye(m)
        Sk = Zero(d, n) if k == 0 else G[:, (k - 1) * n:k * n]
        Wk = Zero(d, d) if k == 0 else (Qd if k < N else Qfd)
        Mk = ca.diagcat(Wk, Rd if k < N else Zero(m, m))
        if exact and k < N:
            Hk = H_all[0][:, k * z:(k + 1) * z]
            Mk = Mk + (ca.diagcat(Zero(d, d), Hk[d:, d:]) if k == 0 else Hk)
        Ms.append(Mk)
        Zs.append(ca.horzcat(Sk.T, Ek.T))
        z0s.append(ca.vertcat(Zero(d, 1) if k == 0 else out[:d, k - 1], Zero(m, 1)))
        gs.append(ca.vertcat(Zero(d, 1) if k == 0 else gx[:, k - 1], gu[:, k] if k < N else Zero(m, 1)))
    Mall, z0, g = ca.horzcat(*Ms), ca.vertcat(*z0s), ca.vertcat(*gs)
    r = ca.vertcat(*[ca.mtimes(Ms[k], z0s[k]) + gs[k] for k in range(N + 1)])
    qp = ca.Function(f"{prefix}_qp", [X, U, Lam, XT, UR],
                     [ca.densify(v) for v in (J, theta, Mall, ca.horzcat(*Zs), r, g, z0, A_all)])
    Aa, w = ca.MX.sym("A", d, d * N), ca.MX.sym("w", d, N)
    if N > 1:
        w_k = ca.SX.sym("w", d)
        back = ca.Function(f"{prefix}_back", [ls, A_k, w_k], [w_k + ca.mtimes(A_k.T, ls)]).mapaccum(f"{prefix}_bacc",
                                                                                                    N - 1)
        rev = list(range(N - 1, 0, -1))
        lr = back(w[:, N - 1], ca.horzcat(*[Aa[:, i * d:(i + 1) * d] for i in rev]),
                  ca.horzcat(*[w[:, i - 1] for i in rev]))
        lam = ca.horzcat(*[lr[:, j] for j in range(N - 2, -1, -1)], w[:, N - 1])
    else:
        lam = w
    adjoint = ca.Function(f"{prefix}_adjoint", [Aa, w], [ca.densify(lam)])
    # after the QP, one call: the step dz = Z dU + z0, the QP's multipliers of the dynamics
    # lam_k = g_x_k + (M dz)_x_k + A_k' lam_{k+1}, the directional derivative g' dz, max |dz|, max |dU|
    Zt_in, z0_in, g_in = ca.MX.sym("Zt", n, z * (N + 1)), ca.MX.sym("z0", z * (N + 1)), ca.MX.sym("g", z * (N + 1))
    M_in, dU_in = ca.MX.sym("M", z, z * (N + 1)), ca.MX.sym("dU", n)
    dz = ca.mtimes(Zt_in.T, dU_in) + z0_in
    dzm = ca.reshape(dz, z, N + 1)
    gm = ca.reshape(g_in, z, N + 1)
    wx = ca.horzcat(*[gm[:d, k] + ca.mtimes(M_in[:d, k * z:(k + 1) * z], dzm[:, k]) for k in range(1, N + 1)])
    post = ca.Function(f"{prefix}_post", [Zt_in, z0_in, g_in, M_in, Aa, dU_in],
                       [ca.densify(v) for v in (dz, adjoint(Aa, wx), ca.dot(g_in, dz), ca.mmax(ca.fabs(dz)),
                                                ca.mmax(ca.fabs(dU_in)))])
    fmap = ca.Function(f"{prefix}_f", [xs, us], [fx]).map(N)
    merit = ca.Function(f"{prefix}_merit", [X, U, XT, UR],
                        [ca.densify(J), ca.densify(ca.sum1(ca.sum2(ca.fabs(fmap(X[:, :N], U) - X[:, 1:]))))])
    # a line-search trial in one call: (X, U) + alpha (dX, dU) and its merit (J, theta)
    dz_in, al = ca.MX.sym("dz", z * (N + 1)), ca.MX.sym("alpha")
    dzr = ca.reshape(dz_in, z, N + 1)
    Xa = ca.horzcat(X[:, 0], X[:, 1:] + al * dzr[:d, 1:])
    Ua = U + al * ca.reshape(dU_in, m, N)
    Jm, thm = merit(Xa, Ua, XT, UR)
    trial = ca.Function(f"{prefix}_trial", [X, U, dz_in, dU_in, al, XT, UR],
                        [ca.densify(v) for v in (Jm, thm, Xa, Ua)])
    xt = ca.MX.sym("xt", d)
    roll = ca.Function(f"{prefix}_step", [xs, us], [fx]).mapaccum(f"{prefix}_roll", N)
    rollout = ca.Function(f"{prefix}_rollout", [xt, U], [ca.densify(ca.horzcat(xt, roll(xt, U)))])
    return {"qp": qp, "adjoint": adjoint, "post": post, "merit": merit, "trial": trial, "rollout": rollout}
