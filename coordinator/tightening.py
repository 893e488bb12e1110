"""Automatic constraint tightening for tube MPC on a linear nominal model.

Size: one algorithm (the RPI support-function bound and the box tightening built on it) with
its input checks; splitting it would scatter one derivation over several files.

The nominal system is ``x+ = A x + B u``; the ancillary (tube) controller is
``u = u_nominal + K e`` with ``e = x - x_nominal``, so the error obeys

    e+ = A_K e + w,    A_K = A + B K,    w in W'.

``W'`` is either a Euclidean ball ``{||w||_2 <= r}`` (the paper's ``W'`` with
``r = w'_max`` from Remark 1) or a box ``{|w_i| <= r_i}``.  The minimal robust
positively invariant (RPI) set is ``F_inf = (+)_{i>=0} A_K^i W'`` and its support
function is ``h_inf(a) = sum_i h_W((A_K^i)^T a)``.

Following Rakovic et al. (2005), "Invariant approximations of the minimal robust
positively invariant set", IEEE TAC 50(3), we pick the smallest ``s >= 1`` with
``A_K^s W' ⊆ alpha W'``.  Then ``F_s ⊆ F_inf ⊆ (1 - alpha)^-1 F_s`` where
``F_s = (+)_{i=0}^{s-1} A_K^i W'``, hence

    h_s(a) <= h_inf(a) <= h_s(a) / (1 - alpha),

and the over-approximation error of the outer value is at most
``alpha / (1 - alpha) * h_s(a)``.  A box with some zero radii (a flat ``W'``, e.g.
the matched disturbance ``B u~``) can never satisfy ``A_K^s W' ⊆ alpha W'``; for it
``s`` is certified by the weaker ``A_K^s F_s ⊆ alpha F_s`` (``_flat_box_terms``),
which gives the same two bounds.  Tightening (Mayne et al. 2011, Section 7) uses
the outer value, which is on the safe side:

    X_r = X ⊖ F,   U_r = U ⊖ K F.

Pure numpy/scipy; no I/O and no module state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = [
    "RpiSupport",
    "Tightening",
    "lqr_gain",
    "rpi_support",
    "tighten_box",
]


# --------------------------------------------------------------------------- #
# Validation helpers
# --------------------------------------------------------------------------- #


def _as_float(value, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"expected {name} to be a numeric array, got {value!r}") from None


def _matrix(value, name: str, shape: tuple[int | None, int | None]) -> np.ndarray:
    """Return ``value`` as a finite float 2-D array with the given shape (None = any)."""
    arr = np.atleast_2d(_as_float(value, name))
    if arr.ndim != 2:
        raise ValueError(f"expected {name} to be a 2-D matrix, got shape {np.shape(value)}")
    rows, cols = shape
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        want = f"({'any' if rows is None else rows}, {'any' if cols is None else cols})"
        raise ValueError(f"expected {name} of shape {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"expected {name} to be finite, got non-finite entries")
    return arr


def _vector(value, name: str, length: int, *, allow_inf: bool = False) -> np.ndarray:
    """Return ``value`` as a float vector of ``length`` (scalars are broadcast)."""
    arr = _as_float(value, name)
    if arr.ndim == 0:
        arr = np.full(length, float(arr))
    if arr.shape != (length,):
        raise ValueError(f"expected {name} of shape ({length},), got shape {np.shape(value)}")
    if np.any(np.isnan(arr)) or (not allow_inf and not np.all(np.isfinite(arr))):
        raise ValueError(f"expected {name} to be {'non-NaN' if allow_inf else 'finite'}, got {arr}")
    return arr


def _check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"expected alpha to be a number in (0, 1), got {alpha!r}") from None
    if not (0.0 < a < 1.0):
        raise ValueError(f"expected alpha in (0, 1), got {alpha!r}")
    return a


def _spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def _check_schur(A_K: np.ndarray) -> None:
    rho = _spectral_radius(A_K)
    if not rho < 1.0:
        shown = f"{rho:.6g}"
        if shown == "1":  # make e.g. 1.0000000002 visibly >= 1
            shown = f"{rho:.15g}"
        raise ValueError(
            f"ancillary gain does not stabilise: spectral radius of A+BK expected < 1, got {shown}"
        )


def _disturbance(d: int, ball_radius, box_radius) -> tuple[str, np.ndarray]:
    """Validate the disturbance description; returns ('ball', r[1]) or ('box', r[d])."""
    if (ball_radius is None) == (box_radius is None):
        raise ValueError(
            "expected exactly one of ball_radius or box_radius, got "
            f"ball_radius={ball_radius!r}, box_radius={box_radius!r}"
        )
    if ball_radius is not None:
        r = _as_float(ball_radius, "ball_radius")
        if r.ndim != 0 or not np.isfinite(r) or r < 0:
            raise ValueError(f"expected ball_radius to be a finite scalar >= 0, got {ball_radius!r}")
        return "ball", r.reshape(1)
    r = _vector(box_radius, "box_radius", d)
    if np.any(r < 0):
        raise ValueError(f"expected box_radius >= 0 componentwise, got {r}")
    return "box", r


def _freeze(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------- #
# Public API
# --------------------------------------------------------------------------- #


def lqr_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR gain.

    Returns ``(K, P)`` with ``P`` the stabilising DARE solution and
    ``K = -(R + B^T P B)^{-1} B^T P A`` (``m x d``), so that ``u = K x``.
    """
    A = _matrix(A, "A", (None, None))
    d = A.shape[0]
    if A.shape != (d, d):
        raise ValueError(f"expected A to be square, got shape {A.shape}")
    B = _matrix(B, "B", (d, None))
    m = B.shape[1]
    Q = _matrix(Q, "Q", (d, d))
    R = _matrix(R, "R", (m, m))
    if not np.allclose(Q, Q.T):
        raise ValueError("expected Q symmetric, got Q != Q^T")
    if not np.allclose(R, R.T):
        raise ValueError("expected R symmetric, got R != R^T")
    if np.min(np.linalg.eigvalsh(R)) <= 0:
        raise ValueError(f"expected R positive definite, got eigenvalues {np.linalg.eigvalsh(R)}")
    if np.min(np.linalg.eigvalsh(Q)) < -1e-12 * max(1.0, float(np.max(np.abs(Q)))):
        raise ValueError(
            f"expected Q positive semi-definite, got eigenvalues {np.linalg.eigvalsh(Q)}"
        )
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            f"expected (A, B) stabilisable and (A, Q) detectable, got DARE failure: {exc}"
        ) from None
    P = 0.5 * (P + P.T)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    _check_schur(A + B @ K)
    return K, P


@dataclass(frozen=True)
class RpiSupport:
    """Support values of the Rakovic outer/inner approximation of the minimal RPI set.

    ``inner[j] = h_{F_s}(a_j) <= h_{F_inf}(a_j) <= outer[j] = inner[j] / (1 - alpha)``.
    """

    inner: np.ndarray  # h_{F_s}(a_j) per direction row
    outer: np.ndarray  # inner / (1 - alpha)
    terms: int  # s
    alpha: float


def _term_support(kind: str, r: np.ndarray, V: np.ndarray) -> np.ndarray:
    """h_W of each column of ``V`` (d x n)."""
    if kind == "ball":
        return r[0] * np.linalg.norm(V, axis=0)
    return r @ np.abs(V)


def _contained(kind: str, r: np.ndarray, M: np.ndarray, alpha: float) -> bool:
    """Whether ``M W ⊆ alpha W``."""
    if kind == "ball":
        # M B_r ⊆ alpha B_r  <=>  ||M||_2 <= alpha
        return float(np.linalg.norm(M, 2)) <= alpha
    # M W ⊆ alpha W for a box  <=>  h_{MW}(e_j) = sum_i r_i |M_ji| <= alpha r_j for all j
    return bool(np.all(np.abs(M) @ r <= alpha * r))


def _flat_box_terms(A_K: np.ndarray, D: np.ndarray, alpha: float, max_terms: int) -> list:
    """Powers ``[A_K^i D for i < s]`` for a box with some zero radii (``W' = D [-1, 1]^k``).

    Such a ``W'`` (e.g. a matched disturbance ``B u~``) has empty interior, so
    ``A_K^s W' ⊆ alpha W'`` never holds.  Rakovic's argument only needs
    ``A_K^s F_s ⊆ alpha F_s`` (then ``F_inf = (+)_k A_K^{ks} F_s ⊆ F_s / (1 - alpha)``),
    which we certify through the ellipsoid ``E_s = {x : x^T G_s^-1 x <= 1}``,
    ``G_s = sum_{i<s} A_K^i D D^T A_K^iT`` (finite controllability Gramian):
    ``h_{E_s}(a) = ||[A_K^i D]_i^T a||_2 <= ||[A_K^i D]_i^T a||_1 = h_{F_s}(a)`` so
    ``E_s ⊆ F_s``, and ``A_K^s F_s ⊆ alpha E_s`` holds if
    ``sum_{i<s} sum_c ||C^-1 A_K^{s+i} D e_c||_2 <= alpha`` with ``G_s = C C^T``.
    Candidates ``s = d, ceil(1.1 s), ...`` keep the cost linear in ``s``.
    """
    d = A_K.shape[0]
    powers = [D]

    def upto(n: int) -> None:
        while len(powers) < n:
            powers.append(A_K @ powers[-1])

    s = min(d, max_terms)
    while True:
        upto(2 * s)
        head = np.hstack(powers[:s])
        gram = head @ head.T
        eig = np.linalg.eigvalsh(gram)
        ok = eig[0] > 1e-12 * eig[-1]
        if not ok and s >= d:
            raise ValueError(
                "expected box_radius to excite every state of A_K (the pair "
                "(A_K, diag(box_radius)) controllable, so that the RPI set is full-dimensional), "
                f"got a disturbance Gramian with eigenvalues {eig}"
            )
        if ok:
            C = np.linalg.cholesky(gram)
            tail = scipy.linalg.solve_triangular(C, np.hstack(powers[s : 2 * s]), lower=True)
            if float(np.linalg.norm(tail, axis=0).sum()) <= alpha:
                return powers[:s]
        if s >= max_terms:
            raise ValueError(
                f"expected A_K^s F_s ⊆ alpha F_s for some s <= max_terms={max_terms} "
                f"(alpha={alpha}), got no such s; increase max_terms or alpha"
            )
        s = min(max_terms, max(s + 1, int(np.ceil(1.1 * s))))


def rpi_support(
    A_K,
    directions,
    *,
    ball_radius=None,
    box_radius=None,
    alpha: float = 1e-3,
    max_terms: int = 10_000,
) -> RpiSupport:
    """Support function of the minimal RPI set of ``e+ = A_K e + w``, ``w in W'``.

    ``directions`` is ``(n, d)`` (one direction per row) or ``(d,)`` (treated as
    one row).  Exactly one of ``ball_radius`` (scalar) or ``box_radius`` (scalar
    or ``(d,)``) describes ``W'``.  ``s`` is the smallest integer ``>= 1`` with
    ``A_K^s W' ⊆ alpha W'``; a ``ValueError`` is raised if it exceeds ``max_terms``.
    A box with some zero radii (flat ``W'``, e.g. ``B u~``) uses the weaker
    certificate ``A_K^s F_s ⊆ alpha F_s`` instead (see ``_flat_box_terms``); the
    same bounds ``inner <= h_inf <= outer = inner / (1 - alpha)`` hold.
    """
    A_K = _matrix(A_K, "A_K", (None, None))
    d = A_K.shape[0]
    if A_K.shape != (d, d):
        raise ValueError(f"expected A_K to be square, got shape {A_K.shape}")
    dirs = _as_float(directions, "directions")
    if dirs.ndim == 1:
        dirs = dirs.reshape(1, -1)
    if dirs.ndim != 2 or dirs.shape[1] != d:
        raise ValueError(
            f"expected directions of shape (n, {d}) or ({d},), got shape {np.shape(directions)}"
        )
    if not np.all(np.isfinite(dirs)):
        raise ValueError("expected directions to be finite, got non-finite entries")
    alpha = _check_alpha(alpha)
    if isinstance(max_terms, bool) or not isinstance(max_terms, (int, np.integer)) or max_terms < 1:
        raise ValueError(f"expected max_terms to be a positive integer, got {max_terms!r}")
    kind, r = _disturbance(d, ball_radius, box_radius)
    _check_schur(A_K)

    n = dirs.shape[0]
    if not np.any(r > 0):  # W' = {0}: F_inf = {0}
        zeros = _freeze(np.zeros(n))
        return RpiSupport(inner=zeros, outer=zeros, terms=1, alpha=alpha)
    if kind == "box" and np.any(r == 0):  # flat box: generalised criterion
        powers = _flat_box_terms(A_K, np.diag(r)[:, r > 0], alpha, max_terms)
        inner = np.abs(dirs @ np.hstack(powers)).sum(axis=1)
        return RpiSupport(
            inner=_freeze(inner),
            outer=_freeze(inner / (1.0 - alpha)),
            terms=len(powers),
            alpha=alpha,
        )

    # V holds (A_K^i)^T a_j as columns; M = A_K^i.
    V = dirs.T.copy()
    M = np.eye(d)
    inner = np.zeros(n)
    s = 0
    while True:
        inner += _term_support(kind, r, V)
        s += 1
        M = A_K @ M
        if _contained(kind, r, M, alpha):
            break
        if s >= max_terms:
            raise ValueError(
                f"expected A_K^s W' ⊆ alpha W' for some s <= max_terms={max_terms} "
                f"(alpha={alpha}), got no such s; increase max_terms or alpha"
            )
        V = A_K.T @ V
    return RpiSupport(
        inner=_freeze(inner), outer=_freeze(inner / (1.0 - alpha)), terms=s, alpha=alpha
    )


@dataclass(frozen=True)
class Tightening:
    """Tightened box constraints ``X_r = X ⊖ F`` and ``U_r = U ⊖ K F``.

    ``F`` is the outer RPI approximation ``(1 - alpha)^-1 F_s``; ``z_x[0, j]`` and
    ``z_x[1, j]`` are its support values in ``+e_j`` and ``-e_j`` (so
    ``x_hi_r = x_hi - z_x[0]`` and ``x_lo_r = x_lo + z_x[1]``), likewise ``z_u``
    for ``K F``.  The outer values exceed the exact ``F_inf`` support by at most
    ``max_relative_error = alpha / (1 - alpha)`` of the inner value.
    """

    K: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    z_x: np.ndarray  # (2, d): [support in +e_j, support in -e_j]
    z_u: np.ndarray  # (2, m)
    terms: int
    alpha: float
    max_relative_error: float
    empty: bool  # True if any tightened lo > hi


def tighten_box(
    A,
    B,
    K,
    x_lo,
    x_hi,
    u_lo,
    u_hi,
    *,
    ball_radius=None,
    box_radius=None,
    alpha: float = 1e-3,
) -> Tightening:
    """Tighten box state/input constraints by the (outer) minimal RPI set of ``A + B K``.

    Bounds may be scalars (broadcast) or vectors; infinite bounds stay infinite.
    An empty tightened set is reported via ``empty=True``, not raised.
    """
    A = _matrix(A, "A", (None, None))
    d = A.shape[0]
    if A.shape != (d, d):
        raise ValueError(f"expected A to be square, got shape {A.shape}")
    B = _matrix(B, "B", (d, None))
    m = B.shape[1]
    K = _matrix(K, "K", (m, d))
    x_lo = _vector(x_lo, "x_lo", d, allow_inf=True)
    x_hi = _vector(x_hi, "x_hi", d, allow_inf=True)
    u_lo = _vector(u_lo, "u_lo", m, allow_inf=True)
    u_hi = _vector(u_hi, "u_hi", m, allow_inf=True)
    if np.any(x_lo > x_hi):
        raise ValueError(f"expected x_lo <= x_hi, got x_lo={x_lo}, x_hi={x_hi}")
    if np.any(u_lo > u_hi):
        raise ValueError(f"expected u_lo <= u_hi, got u_lo={u_lo}, u_hi={u_hi}")
    alpha = _check_alpha(alpha)
    A_K = A + B @ K
    _check_schur(A_K)

    eye_d = np.eye(d)
    # h_{KF}(a) = h_F(K^T a); rows of K are K^T e_j.
    dirs = np.vstack([eye_d, -eye_d, K, -K])
    sup = rpi_support(A_K, dirs, ball_radius=ball_radius, box_radius=box_radius, alpha=alpha)
    z_x = sup.outer[: 2 * d].reshape(2, d)
    z_u = sup.outer[2 * d :].reshape(2, m)

    x_lo_r = x_lo + z_x[1]
    x_hi_r = x_hi - z_x[0]
    u_lo_r = u_lo + z_u[1]
    u_hi_r = u_hi - z_u[0]
    empty = bool(np.any(x_lo_r > x_hi_r) or np.any(u_lo_r > u_hi_r))
    return Tightening(
        K=_freeze(K),
        x_lo=_freeze(x_lo_r),
        x_hi=_freeze(x_hi_r),
        u_lo=_freeze(u_lo_r),
        u_hi=_freeze(u_hi_r),
        z_x=_freeze(z_x),
        z_u=_freeze(z_u),
        terms=sup.terms,
        alpha=alpha,
        max_relative_error=alpha / (1.0 - alpha),
        empty=empty,
    )
