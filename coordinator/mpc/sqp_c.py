"""Hand-written C of the SQP's per-iteration linear algebra, compiled into the SQP's generated library.

``cmda_sqp_condense``: the condensed QP ``H = Z' M Z``, ``h = Z' r`` (:mod:`coordinator.mpc.sqp_functions`'
``qp`` outputs), then (``exact``) the decoupling of the inputs held at a bound by the gradient and the
Cholesky test of ``H - eps I`` (:meth:`coordinator.mpc.sqp.CondensedSQP._positive`): the same
arithmetic as the numpy path it replaces (only the order of the sums differs), in one call instead of
about twenty numpy and LAPACK calls (measured: docs/performance.md, the profile). It uses the
structure of ``Z``: the block ``Z_k = [S_k; E_k]`` of stage ``k`` depends on the inputs ``U_0..U_k``
only, so its columns from ``(k+1) m`` on are zero and are skipped (about a third of the dense
product's work). Non-finite values anywhere in ``M``, ``Z`` or ``r``, or an overflow in ``H`` or ``h``
(a node outside the model's domain) return 2 and the caller takes the numpy path, which propagates
them as before.

Return: 0 positive definite with the margin, 1 not (the caller shifts by the smallest eigenvalue),
2 non-finite input. ``info = [eps, max |H_jj|]`` of the returned ``H``.
"""

from __future__ import annotations

import ctypes

import numpy as np

SOURCE = r"""
#include <math.h>
#include <float.h>
/* the number of eigenvalues below x of the symmetric tridiagonal (dg, e) (Sturm: the negative pivots of LDL') */
static int cmda_sqp_sturm(int n, const double* dg, const double* e, double x) {
  int i, c = 0;
  double q = dg[0] - x;
  for (i = 0;; ++i) {
    if (q == 0.0) q = -DBL_MIN;
    if (q < 0.0) ++c;
    if (i + 1 >= n) break;
    q = (dg[i + 1] - x) - e[i] * e[i] / q;
  }
  return c;
}
/* the smallest eigenvalue of the symmetric n x n A (row-major): Householder's reduction to tridiagonal
   form (in work, n * n + 3 n doubles; A is not changed), then bisection on the Sturm count to the last bits */
static double cmda_sqp_min_eig(int n, const double* A, double* work) {
  double *T = work, *dg = work + n * n, *e = dg + n, *v = e + n, *p = v + n;
  int i, j, k;
  double amax = 0.0; /* scaled to max |A_ij| = 1 (as LAPACK's dsyevr: no overflow in the squares) */
  for (i = 0; i < n * n; ++i) if (fabs(A[i]) > amax) amax = fabs(A[i]);
  if (amax == 0.0) return 0.0;
  for (i = 0; i < n * n; ++i) T[i] = A[i] / amax;
  for (k = 0; k + 2 < n; ++k) {
    int r = n - k - 1; /* the trailing block: rows and columns k+1 .. n-1 */
    double nx = 0.0;
    for (i = 0; i < r; ++i) { v[i] = T[(k + 1 + i) * n + k]; nx += v[i] * v[i]; }
    nx = sqrt(nx);
    if (nx == 0.0) { e[k] = 0.0; continue; }
    double alpha = v[0] > 0 ? -nx : nx;
    v[0] -= alpha;
    double vv = 0.0;
    for (i = 0; i < r; ++i) vv += v[i] * v[i];
    e[k] = alpha;
    if (vv == 0.0) continue;
    double beta = 2.0 / vv, vp = 0.0;
    for (i = 0; i < r; ++i) {
      const double* Ti = T + (k + 1 + i) * n + k + 1;
      double s = 0.0;
      for (j = 0; j < r; ++j) s += Ti[j] * v[j];
      p[i] = beta * s;
      vp += v[i] * p[i];
    }
    double K = 0.5 * beta * vp;
    for (i = 0; i < r; ++i) p[i] -= K * v[i]; /* q = p - K v; T22 -= v q' + q v' */
    for (i = 0; i < r; ++i) {
      double* Ti = T + (k + 1 + i) * n + k + 1;
      for (j = 0; j < r; ++j) Ti[j] -= v[i] * p[j] + p[i] * v[j];
    }
  }
  for (i = 0; i < n; ++i) dg[i] = T[i * n + i];
  if (n >= 2) e[n - 2] = T[(n - 1) * n + n - 2];
  double lo = dg[0], hi = dg[0];
  for (i = 0; i < n; ++i) {
    double rad = (i > 0 ? fabs(e[i - 1]) : 0.0) + (i + 1 < n ? fabs(e[i]) : 0.0);
    if (dg[i] - rad < lo) lo = dg[i] - rad;
    if (dg[i] + rad > hi) hi = dg[i] + rad;
  }
  for (i = 0; i < 200; ++i) {
    double mid = 0.5 * (lo + hi);
    if (!(mid > lo && mid < hi)) break; /* adjacent doubles: converged */
    if (cmda_sqp_sturm(n, dg, e, mid) >= 1) hi = mid; else lo = mid;
  }
  return 0.5 * (lo + hi) * amax;
}
int cmda_sqp_condense(int N, int d, int m, int exact, const double* M, const double* Zt, const double* r,
                      const double* Uw, const double* lo_b, const double* hi_b, double* H, double* h,
                      double* work, double* info) {
  int z = d + m, n = N * m, rows = z * (N + 1), i, j, a, b, k;
  for (i = 0; i < rows * n; ++i) if (!isfinite(Zt[i])) return 2;
  for (i = 0; i < z * rows; ++i) if (!isfinite(M[i])) return 2;
  for (i = 0; i < rows; ++i) if (!isfinite(r[i])) return 2;
  for (i = 0; i < n * n; ++i) H[i] = 0.0;
  for (i = 0; i < n; ++i) {
    double s = 0.0;
    for (a = 0; a < rows; ++a) s += Zt[a * n + i] * r[a];
    h[i] = s;
  }
  double* P = work + n * n; /* z x n: M_k Z_k */
  for (k = 0; k <= N; ++k) {
    int nk = k < N ? (k + 1) * m : n;
    const double* Zk = Zt + (k * z) * n;
    const double* Mk = M + k * z * z;
    for (a = 0; a < z; ++a)
      for (j = 0; j < nk; ++j) {
        double s = 0.0;
        for (b = 0; b < z; ++b) s += Mk[b * z + a] * Zk[b * n + j];
        P[a * n + j] = s;
      }
    for (i = 0; i < nk; ++i)
      for (a = 0; a < z; ++a) {
        double zi = Zk[a * n + i];
        if (zi == 0.0) continue;
        const double* Pa = P + a * n;
        double* Hi = H + i * n;
        for (j = i; j < nk; ++j) Hi[j] += zi * Pa[j];
      }
  }
  for (i = 0; i < n; ++i)
    for (j = i + 1; j < n; ++j) H[j * n + i] = H[i * n + j];
  for (i = 0; i < n * n; ++i) if (!isfinite(H[i])) return 2; /* overflow: the numpy path, as before */
  for (i = 0; i < n; ++i) if (!isfinite(h[i])) return 2;
  double dmax = 0.0;
  for (i = 0; i < n; ++i) if (fabs(H[i * n + i]) > dmax) dmax = fabs(H[i * n + i]);
  double eps = 1e-8 * (dmax > 1.0 ? dmax : 1.0);
  info[0] = eps;
  if (!exact) { info[1] = dmax; return 0; }
  for (i = 0; i < n; ++i) {
    if (!((Uw[i] <= lo_b[i] && h[i] > 0) || (Uw[i] >= hi_b[i] && h[i] < 0))) continue;
    double dg = fabs(H[i * n + i]);
    if (dg < eps) dg = eps;
    for (j = 0; j < n; ++j) { H[i * n + j] = 0.0; H[j * n + i] = 0.0; }
    H[i * n + i] = dg;
  }
  dmax = 0.0;
  for (i = 0; i < n; ++i) if (fabs(H[i * n + i]) > dmax) dmax = fabs(H[i * n + i]);
  info[1] = dmax;
  /* Cholesky of H - eps I (lower, in work): fails at a pivot that is not > 0 (as LAPACK's dpotrf) */
  double* L = work;
  for (i = 0; i < n * n; ++i) L[i] = H[i];
  for (i = 0; i < n; ++i) L[i * n + i] -= eps;
  for (j = 0; j < n; ++j) {
    double s = L[j * n + j];
    for (k = 0; k < j; ++k) s -= L[j * n + k] * L[j * n + k];
    if (!(s > 0.0)) {
      /* not positive definite: H + (2 eps - lambda_min(H)) I (IPOPT's inertia correction) */
      double w0 = cmda_sqp_min_eig(n, H, work);
      for (i = 0; i < n; ++i) H[i * n + i] += 2.0 * eps - w0;
      info[1] = 0.0;
      for (i = 0; i < n; ++i) if (fabs(H[i * n + i]) > info[1]) info[1] = fabs(H[i * n + i]);
      info[2] = w0;
      return 1;
    }
    double p = sqrt(s);
    L[j * n + j] = p;
    for (i = j + 1; i < n; ++i) {
      double t = L[i * n + j];
      for (k = 0; k < j; ++k) t -= L[i * n + k] * L[j * n + k];
      L[i * n + j] = t / p;
    }
  }
  return 0;
}
"""


class Condense:
    """``cmda_sqp_condense`` with its buffers: ``H``, ``h`` (outputs, overwritten every call), ``info``."""

    def __init__(self, cdll: ctypes.CDLL, N: int, d: int, m: int, exact: bool, M: np.ndarray, Zt: np.ndarray,
                 r: np.ndarray):
        n = N * m
        self.N, self.d, self.m, self.exact = N, d, m, int(exact)
        self.H, self.h = np.zeros((n, n)), np.zeros(n)
        self.U, self.lo_b, self.hi_b = np.zeros((N, m)), np.zeros((N, m)), np.zeros((N, m))
        self._work = np.zeros(2 * n * n + (d + m) * n + 4 * n)
        self.info = np.zeros(3)
        dp = ctypes.POINTER(ctypes.c_double)
        f = cdll.cmda_sqp_condense
        f.argtypes = [ctypes.c_int] * 4 + [dp] * 10
        f.restype = ctypes.c_int
        self._f = f
        # M, Zt, r: the qp function's own output buffers (fixed arrays, rewritten by each of its calls)
        self._args = (N, d, m, int(exact), *(a.ctypes.data_as(dp) for a in (
            M, Zt, r, self.U, self.lo_b, self.hi_b, self.H, self.h, self._work, self.info)))

    def bounds(self, lo_b: np.ndarray, hi_b: np.ndarray) -> None:
        """The inputs' bounds of this solve, less the margin of "at a bound" (broadcast to ``N x m``)."""
        self.lo_b[...] = lo_b
        self.hi_b[...] = hi_b

    def __call__(self, Uw: np.ndarray) -> int:
        self.U[...] = Uw
        return int(self._f(*self._args))
