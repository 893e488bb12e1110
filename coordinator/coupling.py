"""Couplings between agents in the central MPC (issue #27): one QP per coupled group. Pure numpy/scipy + OSQP.

The agents of a group (connected by the scenario's couplings, :func:`groups`) are linear and each has
its condensed QP (:class:`coordinator.mpc.linear.CondensedQP`): predicted states ``x_i,k = Sx_k x_i +
Su_k u_i``. The group's QP is over every member's ``u_i`` (``N m`` each) and, with a budget, the slacks
``s_i >= |u_i + a_i|``:

    min  sum_i 1/2 u_i' H_i u_i + q_i' u_i  +  1/2 sum_pairs w sum_k ||C(x_i,k - x_j,k) - (o_i - o_j)||^2
    s.t. lo_i - u^a_i <= u_i,k <= hi_i - u^a_i                           (each agent's own box, as alone)
         sum_i 1' s_i,k <= U_total - mu^b_k,   -s <= u_i,k + a_i,k <= s    (input budget, 1-norms)
         n_ij,k' C (x_i,k - x_j,k) >= d_min + mu_i,k + mu_j,k            (separation, linearized)

``a_i,0 = u^a_i`` (the adaptive input the agent adds to this step, reported with its state), ``a_i,k = 0``
beyond. Separation ``||C x_i - C x_j|| >= d`` is nonconvex; ``n_ij,k`` is the unit direction between
the two agents' previous plans at that time (shifted; the current states at the first solve). Since
``||v|| >= n'v`` for a unit ``n``, the half-plane implies the separation (conservative, never unsafe),
and the shifted previous plan satisfies it (``n'v = ||v||``), so the linearization never cuts off the
plan the group already had. The choice of this convexified QP over a joint NLP is a measurement
(benchmarks/coupling.py, docs/coupling.md).

Tightening (``tighten=True``) by every involved agent's adaptive bounds: the true state differs from
the nominal prediction by ``e_k = sum_{j<k} A_K^j B r_j`` with the matched residual ``r = u^a + W phi``,
``||r|| <= r_max = sqrt(lmax/lmin(Gamma)) w_bound delta_phi`` (Remark 1 without ``delta_g``; without
adaptation ``w_bound delta_phi``), ``A_K = A + B K_f`` (the agent applies a buffered element about its
planned state) or ``A`` (``runtime.plan_feedback`` false). So ``mu_i,k = sum_{j<k} ||C A_K^j B|| r_max,i``
and the budget's ``mu^b_k = sum_i sqrt(m) (u^a_max,i [k>=1] + ||K_f,i|| e_i,k)``: at ``k = 0`` only the
agent's known ``u^a`` enters; at ``k >= 1`` the unknown ``u^a`` and the plan feedback are bounded.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from coordinator.design import AgentDesign
from coordinator.mpc import LinearMPC, MpcResult, fallback

SOLVER_MARGIN = 1e-6  # added to every coupling row: OSQP's residual (eps 1e-9, polished) stays inside it
CHECK_TOL = 1e-9      # a plan that misses a coupling row (with its tightening) by more is refused
def _osqp(P: Any, c: np.ndarray, A: Any, lo: np.ndarray, hi: np.ndarray, eps: float) -> tuple[Any, ...]:
    import osqp

    solver = osqp.OSQP()
    solver.setup(sp.triu(P, format="csc"), c, A, lo, hi, verbose=False, eps_abs=eps, eps_rel=eps,
                 max_iter=200_000, polishing=False, warm_starting=False)
    r = solver.solve(raise_error=False)
    ok = r.info.status_val == 1 and r.x is not None
    x = r.x if r.x is not None else np.full(P.shape[0], np.nan)
    return x, ok, f"osqp {r.info.status}", int(r.info.iter)


@dataclass(frozen=True)
class Margins:
    """One agent's tightening along the horizon: ``sep[k]`` (added to ``d_min`` per agent, ``k = 0..N``),
    ``budget[k]`` (taken from ``U_total``), ``r_max`` and ``ua_max`` it came from."""

    sep: np.ndarray
    budget: np.ndarray
    r_max: float
    ua_max: float


def margins(design: AgentDesign, C: np.ndarray | None, *, adapt: bool = True, plan_feedback: bool = True,
            K_f: np.ndarray | None = None) -> Margins:
    """:class:`Margins` of one agent for an output ``C`` (module docstring)."""
    a = design.agent
    A, B, N = np.asarray(a.model.A, float), np.asarray(a.model.B, float), a.mpc.horizon
    m = B.shape[1]
    Gamma_kappa = float(design.ua_max / (a.w_bound * design.delta_phi) - 1.0) if a.w_bound * design.delta_phi > 0 \
        else 1.0
    r_max = (Gamma_kappa if adapt else 1.0) * a.w_bound * design.delta_phi
    ua_max = design.ua_max if adapt else 0.0
    A_K = A + B @ K_f if (plan_feedback and K_f is not None) else A
    Cm = np.eye(A.shape[0]) if C is None else np.asarray(C, float)
    sep, err, bud = np.zeros(N + 1), np.zeros(N + 1), np.zeros(N + 1)
    P = np.eye(A.shape[0])
    kf = float(np.linalg.norm(K_f, 2)) if (plan_feedback and K_f is not None) else 0.0
    for k in range(1, N + 1):
        sep[k] = sep[k - 1] + float(np.linalg.norm(Cm @ P @ B, 2)) * r_max
        err[k] = err[k - 1] + float(np.linalg.norm(P @ B, 2)) * r_max
        bud[k] = np.sqrt(m) * (ua_max + kf * err[k])
        P = A_K @ P
    return Margins(sep, bud, r_max, ua_max)


def groups(couplings: Sequence[Any], ids: Sequence[str] | None = None) -> list[tuple[str, ...]]:
    """The connected groups of agents under the couplings (union-find), each in scenario order."""
    parent: dict[str, str] = {}

    def find(a: str) -> str:
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for c in couplings:
        for aid in c.agents[1:]:
            ra, rb = find(c.agents[0]), find(aid)
            if ra != rb:
                parent[rb] = ra
    order = {aid: i for i, aid in enumerate(ids)} if ids is not None else None
    out: dict[str, list[str]] = {}
    for aid in parent:
        out.setdefault(find(aid), []).append(aid)
    gs = [tuple(sorted(g, key=(order.__getitem__ if order else None))) for g in out.values()]
    return sorted(gs, key=lambda g: order[g[0]] if order else g[0])


@dataclass(frozen=True)
class Member:
    """One agent's part of a coupled solve: its MPC (a :class:`LinearMPC`), reference index, state, ``u^a``
    and last result (the linearization point and the fallback); ``fixed``: a plan it keeps (not replanned:
    an agent not served this tick or on its buffered plan), ``(U (N, m), X (N+1, d))`` from this step on."""

    mpc: LinearMPC
    k: int
    x: np.ndarray
    u_a: np.ndarray
    previous: MpcResult | None
    fixed: tuple[np.ndarray, np.ndarray] | None = None
    held: tuple[np.ndarray, np.ndarray, int] | None = None  # the buffered plan (U, X from now on, its age)


@dataclass
class CoupledResult:
    results: dict[str, MpcResult]
    slack: dict[str, float]          # per coupling: least slack of the plans (>= 0: kept, with its tightening)
    ok: bool
    status: str
    ms: float
    iterations: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class CoupledSolver:
    """The QP of one coupled group (module docstring). ``couplings``: the resolved
    :class:`cmda.scenario.experiment.Coupling` objects touching the group; ``designs``: every member's."""

    def __init__(self, couplings: Sequence[Any], designs: Mapping[str, AgentDesign], group: Sequence[str], *,
                 tighten: bool = True, adapt: bool = True, plan_feedback: bool = True,
                 gains: Mapping[str, np.ndarray] | None = None, eps: float = 1e-9):
        self.group = tuple(group)
        self.index = {aid: i for i, aid in enumerate(self.group)}
        self.couplings = [c for c in couplings if set(c.agents) & set(self.group)]
        self.designs, self.tighten, self.eps = designs, tighten, eps
        self.margins: dict[tuple[str, str], Margins] = {}
        for c in self.couplings:
            for aid in c.agents:
                K_f = None if gains is None else gains.get(aid)
                self.margins[(c.name, aid)] = margins(designs[aid], c.C if c.kind == "separation" else None,
                                                      adapt=adapt, plan_feedback=plan_feedback, K_f=K_f)

    def margin(self, name: str, aid: str) -> Margins:
        return self.margins[(name, aid)]

    # ------------------------------------------------------------------ assembly
    def _blocks(self, members: Mapping[str, Member]) -> dict[str, Any]:
        M = len(self.group)
        D0 = members[self.group[0]].mpc.design
        N, m, d = D0.N, D0.m, D0.d
        n = N * m
        budget = [c for c in self.couplings if c.kind == "input_budget"]
        slacked = sorted({aid for c in budget for aid in c.agents}, key=self.index.__getitem__)
        sidx = {aid: M * n + r * n for r, aid in enumerate(slacked)}
        return dict(M=M, N=N, m=m, d=d, n=n, budget=budget, sidx=sidx, nv=M * n + len(slacked) * n)

    def _qp(self, members: Mapping[str, Member]) -> tuple[Any, ...]:
        b = self._blocks(members)
        M, N, m, n, nv = b["M"], b["N"], b["m"], b["n"], b["nv"]
        Pblocks: dict[tuple[int, int], np.ndarray] = {}
        c = np.zeros(nv)
        lo_v, hi_v = np.full(nv, -np.inf), np.full(nv, np.inf)
        free0: dict[str, np.ndarray] = {}   # x-part of the prediction: Sx x (N d) for everyone
        for aid in self.group:
            mem, i = members[aid], self.index[aid]
            D = mem.mpc.design
            Pblocks[(i, i)] = D.H.copy()
            c[i * n:(i + 1) * n] = D.Fx @ mem.x + mem.mpc._qref[min(mem.mpc.L, mem.k)]
            if mem.fixed is not None:
                lo_v[i * n:(i + 1) * n] = hi_v[i * n:(i + 1) * n] = mem.fixed[0].reshape(-1)
            else:
                lo_v[i * n:(i + 1) * n] = np.tile(mem.mpc.lo - mem.u_a, N)
                hi_v[i * n:(i + 1) * n] = np.tile(mem.mpc.hi - mem.u_a, N)
            free0[aid] = D.Sx @ mem.x
        rows: list[sp.spmatrix] = []
        rlo: list[np.ndarray] = []
        rhi: list[np.ndarray] = []
        tags: list[tuple[str, int]] = []  # (coupling name, count) for the slack report
        for cp in self.couplings:
            if cp.kind in ("formation", "consensus"):
                Cb = sp.kron(sp.eye(N), sp.csr_matrix(cp.C))
                for (a, bb) in cp.pairs:
                    ia, ib = self.index[cp.agents[a]], self.index[cp.agents[bb]]
                    Ga = (Cb @ members[cp.agents[a]].mpc.design.Su)
                    Gb = (Cb @ members[cp.agents[bb]].mpc.design.Su)
                    g = (Cb @ (free0[cp.agents[a]] - free0[cp.agents[bb]])
                         - np.tile(cp.offsets[a] - cp.offsets[bb], N))
                    w = cp.weight
                    for (r, Gr, s1) in ((ia, Ga, 1.0), (ib, Gb, -1.0)):
                        for (q, Gq, s2) in ((ia, Ga, 1.0), (ib, Gb, -1.0)):
                            Pblocks[(r, q)] = Pblocks.get((r, q), 0) + w * s1 * s2 * (Gr.T @ Gq)
                        c[r * n:(r + 1) * n] += w * s1 * (Gr.T @ g)
            elif cp.kind == "input_budget":
                for aid in cp.agents:
                    i, s0 = self.index[aid], b["sidx"][aid]
                    mem = members[aid]
                    a0 = np.zeros(n)
                    a0[:m] = mem.u_a
                    # u + s >= -a ;  s - u >= a
                    cols = np.r_[np.arange(i * n, (i + 1) * n), np.arange(s0, s0 + n)]
                    if mem.held is not None:  # the agent may stay on its buffered plan: s >= what that applies
                        hu, _, age = mem.held
                        mg = self.margin(cp.name, aid)
                        L = min(N, hu.shape[0])
                        extra = np.zeros(N)
                        if self.tighten:
                            extra[:L] = mg.budget[age:age + L] - mg.budget[:L]
                        need = np.zeros(n)
                        need[:L * m] = np.repeat(np.abs(hu[:L]).sum(axis=1) + extra[:L], m) / m
                        lo_v[s0:s0 + n] = np.maximum(np.where(np.isfinite(lo_v[s0:s0 + n]), lo_v[s0:s0 + n], 0.0),
                                                     need)
                    for sign in (1.0, -1.0):
                        R = sp.csr_matrix((np.r_[np.full(n, sign), np.ones(n)],
                                           (np.r_[np.arange(n), np.arange(n)], cols)), shape=(n, nv))
                        rows.append(R)
                        rlo.append(sign * (-a0) if sign > 0 else a0)
                        rhi.append(np.full(n, np.inf))
                mu = np.zeros(N)
                if self.tighten:
                    for aid in cp.agents:
                        mu += self.margin(cp.name, aid).budget[:N]
                R = sp.lil_matrix((N, nv))
                for aid in cp.agents:
                    s0 = b["sidx"][aid]
                    for k in range(N):
                        R[k, s0 + k * m:s0 + (k + 1) * m] = 1.0
                rows.append(R.tocsr())
                rlo.append(np.full(N, -np.inf))
                rhi.append(cp.total - mu - SOLVER_MARGIN)
                tags.append((cp.name, N))
            else:  # separation
                self._separation(cp, members, free0, b, rows, rlo, rhi, tags)
        P = sp.bmat([[sp.csc_matrix(Pblocks[(r, q)]) if (r, q) in Pblocks else None for q in range(M)]
                     for r in range(M)], format="csc")
        if nv > M * n:
            P = sp.block_diag([P, sp.csc_matrix((nv - M * n, nv - M * n))], format="csc")
        A = sp.vstack([sp.eye(nv, format="csr"), *rows], format="csc")
        lo = np.r_[lo_v, *rlo] if rlo else lo_v
        hi = np.r_[hi_v, *rhi] if rhi else hi_v
        return P, c, A, lo, hi, nv, tags, b

    def _separation(self, cp: Any, members: Mapping[str, Member], free0: dict[str, np.ndarray], b: dict[str, Any],
                    rows: list, rlo: list, rhi: list, tags: list) -> None:
        N, d, n, nv = b["N"], b["d"], b["n"], b["nv"]
        C = np.asarray(cp.C, float)
        p = C.shape[0]
        pos = {aid: self._linearization_point(members[aid], C) for aid in cp.agents}  # (N, p) at k = 1..N
        Y = np.stack([pos[a] for a in cp.agents])                                  # (K, N, p)
        Su = np.stack([members[a].mpc.design.Su.reshape(N, d, n) for a in cp.agents])  # (K, N, d, n)
        F = np.stack([free0[a].reshape(N, d) for a in cp.agents])                  # (K, N, d)
        mu = np.stack([self.margin(cp.name, a).sep[1:] if self.tighten else np.zeros(N) for a in cp.agents])
        # reach: every plan's C x_k lies in a box about C (Sx x + Su u_mid) of half-widths |C Su_k| halfwidth(u)
        mid = np.stack([self._box(members[a])[0] for a in cp.agents])              # (K, n)
        half = np.stack([self._box(members[a])[1] for a in cp.agents])
        CSu = np.einsum("pd,kjdn->kjpn", C, Su)                                    # (K, N, p, n)
        centre = np.einsum("pd,kjd->kjp", C, F) + np.einsum("kjpn,kn->kjp", CSu, mid)
        reach = np.einsum("kjpn,kn->kjp", np.abs(CSu), half)
        ia = np.array([q[0] for q in cp.pairs], dtype=int)
        ib = np.array([q[1] for q in cp.pairs], dtype=int)
        d_eff = cp.d_min + mu[ia] + mu[ib] + SOLVER_MARGIN                          # (P, N)
        gap = np.maximum(np.abs(centre[ia] - centre[ib]) - reach[ia] - reach[ib], 0.0)
        keep = np.linalg.norm(gap, axis=2) < d_eff + 1e-9   # elsewhere no plan can come within d_eff: no row
        diff = Y[ia] - Y[ib]
        nrm = np.linalg.norm(diff, axis=2, keepdims=True)
        nvec = np.where(nrm > 1e-12, diff / np.maximum(nrm, 1e-300), np.eye(p)[0])
        rowc = nvec @ C                                                             # (P, N, d)
        pk = np.nonzero(keep)
        rc = rowc[pk]                                                               # (R, d)
        la = np.einsum("rd,rdn->rn", rc, Su[ia[pk[0]], pk[1]])
        lb = np.einsum("rd,rdn->rn", rc, Su[ib[pk[0]], pk[1]])
        const = np.einsum("rd,rd->r", rc, F[ia[pk[0]], pk[1]] - F[ib[pk[0]], pk[1]])
        R = la.shape[0]
        gi = np.array([self.index[a] for a in cp.agents])
        cols_a = gi[ia[pk[0]]][:, None] * n + np.arange(n)
        cols_b = gi[ib[pk[0]]][:, None] * n + np.arange(n)
        rr = np.repeat(np.arange(R), n)
        data = [la.ravel(), -lb.ravel()]
        ri = [rr, rr]
        ci = [cols_a.ravel(), cols_b.ravel()]
        rhs = list(d_eff[pk] - const)
        r = R
        self.last_rows = (R, len(cp.pairs) * N)  # rows kept of all pairs x steps (benchmarks/coupling.py)
        for (a, bb) in cp.pairs:
            A_id, B_id = cp.agents[a], cp.agents[bb]
            mu_a = self.margin(cp.name, A_id).sep if self.tighten else np.zeros(N + 1)
            mu_b = self.margin(cp.name, B_id).sep if self.tighten else np.zeros(N + 1)
            if members[A_id].held is None and members[B_id].held is None:
                continue
            # hedges: each new plan also against the other's buffered plan (a lost command), for its age
            for me, other in ((A_id, B_id), (B_id, A_id)):
                h = members[other].held
                if h is None or members[me].fixed is not None:
                    continue
                _, hx, age = h
                i_me = self.index[me]
                mu_me = mu_a if me == A_id else mu_b
                mu_o = self.margin(cp.name, other).sep if self.tighten else np.zeros(N + 1)
                Su_me = members[me].mpc.design.Su
                for k in range(N):
                    if age + k + 1 > N or k + 1 >= hx.shape[0]:
                        break
                    y_o = C @ hx[k + 1]
                    dv = pos[me][k] - y_o
                    nn = np.linalg.norm(dv)
                    nv_ = dv / nn if nn > 1e-12 else np.eye(p)[0]
                    row_c = nv_ @ C
                    data.append(row_c @ Su_me[k * d:(k + 1) * d])
                    ri.append(np.full(n, r))
                    ci.append(np.arange(i_me * n, (i_me + 1) * n))
                    const = row_c @ free0[me][k * d:(k + 1) * d] - nv_ @ y_o
                    rhs.append(cp.d_min + mu_me[k + 1] + mu_o[age + k + 1] + SOLVER_MARGIN - const)
                    r += 1
        if r:
            S = sp.csr_matrix((np.concatenate(data), (np.concatenate(ri), np.concatenate(ci))), shape=(r, nv))
            S.eliminate_zeros()  # Su is block lower triangular
            rows.append(S)
            rlo.append(np.asarray(rhs))
            rhi.append(np.full(r, np.inf))
            tags.append((cp.name, r))

    @staticmethod
    def _box(mem: Member) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half-widths of the member's admissible ``u`` (its box ``U - u^a``, or its fixed plan)."""
        if mem.fixed is not None:
            u = mem.fixed[0].reshape(-1)
            return u, np.zeros_like(u)
        N = mem.mpc.design.N
        lo, hi = np.tile(mem.mpc.lo - mem.u_a, N), np.tile(mem.mpc.hi - mem.u_a, N)
        return 0.5 * (lo + hi), 0.5 * (hi - lo)

    @staticmethod
    def _linearization_point(mem: Member, C: np.ndarray) -> np.ndarray:
        """``C x`` at ``k = 1..N`` of the plan the agent had: its fixed plan, else its previous plan shifted
        by one step (the last state repeated), else its current state."""
        N = mem.mpc.design.N
        if mem.fixed is not None:
            X = mem.fixed[1][1:]
        elif mem.previous is not None and mem.previous.ok:
            xp = np.asarray(mem.previous.x_plan, float)
            X = np.vstack([xp[2:], xp[-1:]])
        else:
            X = np.tile(mem.x, (N, 1))
        return X @ C.T

    # ------------------------------------------------------------------ solve
    def solve(self, members: Mapping[str, Member]) -> CoupledResult:
        """Every member's plan from one QP; on failure (solver status, or a plan outside a box or coupling
        row), each member's shifted previous plan (the per-agent fallback, :func:`coordinator.mpc.fallback`)."""
        t0 = time.perf_counter()
        P, c, A, lo, hi, nv, tags, b = self._qp(members)
        x, ok, status, iters = _osqp(P, c, A, lo, hi, self.eps)
        ok = ok and np.all(np.isfinite(x))
        r = type("R", (), {"x": x})
        slack: dict[str, float] = {}
        if ok:
            z = np.minimum(np.maximum(r.x, lo[:nv]), hi[:nv])
            Az = A[nv:] @ z
            off = 0
            worst = 0.0
            for name, cnt in tags:
                lo_r, hi_r = lo[nv + off:nv + off + cnt], hi[nv + off:nv + off + cnt]
                s_r = np.minimum(Az[off:off + cnt] - lo_r, hi_r - Az[off:off + cnt]) + SOLVER_MARGIN
                slack[name] = min(slack.get(name, np.inf), float(s_r.min()))
                worst = min(worst, float(s_r.min()))
                off += cnt
            if worst < -CHECK_TOL:
                ok, status = False, f"{status} (a coupling row missed by {-worst:.3g})"
        ms = (time.perf_counter() - t0) * 1e3
        out: dict[str, MpcResult] = {}
        n, N, m, d = b["n"], b["N"], b["m"], b["d"]
        for aid in self.group:
            mem, i = members[aid], self.index[aid]
            D = mem.mpc.design
            if not ok:
                lo_a, hi_a = mem.mpc.lo - mem.u_a, mem.mpc.hi - mem.u_a
                ur = mem.mpc._UR[min(mem.mpc.L, mem.k):min(mem.mpc.L, mem.k) + N]
                out[aid] = fallback(mem.previous, np.asarray(mem.x, float), ur, lo_a, hi_a, status, ms, iters)
                continue
            u = z[i * n:(i + 1) * n]
            xp = np.empty((N + 1, d))
            xp[0] = mem.x
            xp[1:] = (D.Sx @ mem.x + D.Su @ u).reshape(N, d)
            out[aid] = MpcResult(u.reshape(N, m), xp, True, status, ms / len(self.group), iters)
        return CoupledResult(out, slack, bool(ok), status, ms, iters)
