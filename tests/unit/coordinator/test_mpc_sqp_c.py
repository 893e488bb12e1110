"""The SQP's hand-written C (coordinator.mpc.sqp_c) against the numpy path it replaces.

``cmda_sqp_condense``: the condensed QP ``H = Z' M Z``, ``h = Z' r``, the decoupling of the inputs
held at a bound by the gradient, the Cholesky test and the inertia correction by the smallest
eigenvalue (numpy/LAPACK: :meth:`CondensedSQP._positive`); non-finite data goes to the numpy path.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmda import models as M
from coordinator.mpc.sqp import CondensedSQP

N, D, MU = 12, 2, 1
Q, R, QF = 0.5 * np.eye(2), 0.5 * np.eye(1), 1e3 * np.eye(2)
XT = np.tile([0.2632, 0.6519], (N, 1))
UR = np.full((N, 1), 0.7583)
LO, HI = np.array([0.02]), np.array([2.0])


@pytest.fixture(scope="module")
def sq():
    return CondensedSQP(M.cstr_model(0.5).F, D, MU, N, Q, R, QF, compile=True)


def both(sq, X, U, lam):
    """(H, h, corrected) from C and from numpy at the same point."""
    _, _, Mb, Zt, r, *_ = sq._views["qp"](X, U, lam, XT, UR)
    lo_b, hi_b = LO + 1e-12, HI - 1e-12
    sq._condense.bounds(lo_b, hi_b)
    H, h = (a.copy() for a in sq._condensed(Mb, Zt, r, U, lo_b, hi_b))
    c_corr = sq.corrected
    cond, sq._condense = sq._condense, None
    try:
        H2, h2 = sq._condensed(Mb, Zt, r, U, lo_b, hi_b)
    finally:
        sq._condense = cond
    return (H, h, c_corr), (H2, h2, sq.corrected)


def points(sq, seed: int):
    """Iterates with defects, inputs at both bounds and multipliers large enough that the exact
    Hessian is indefinite at some of them."""
    rng = np.random.default_rng(seed)
    for _ in range(20):
        U = rng.uniform(0.0, 2.2, (N, MU)).clip(LO, HI)
        U[rng.random(N) < 0.3] = LO
        U[rng.random(N) < 0.2] = HI
        X = sq.rollout(np.array([rng.uniform(0.1, 1.0), rng.uniform(0.3, 0.9)]), U)
        X[1:] += rng.normal(0.0, 0.02, X[1:].shape)
        yield X, U, rng.normal(0.0, 10.0 ** rng.uniform(0, 3), (N, D))


@pytest.mark.parametrize("seed", [0, 1])
def test_condense_in_c_equals_the_numpy_path(sq, seed):
    corrected = 0
    for X, U, lam in points(sq, seed):
        (H, h, c1), (H2, h2, c2) = both(sq, X, U, lam)
        assert c1 == c2
        corrected += c1
        np.testing.assert_allclose(H, H2, rtol=0, atol=1e-12 * np.abs(H2).max())
        np.testing.assert_allclose(h, h2, rtol=0, atol=1e-12 * max(np.abs(h2).max(), 1.0))
        np.testing.assert_array_equal(H, H.T)
        assert np.linalg.eigvalsh(H)[0] > 0  # the QP's Hessian is positive definite either way
    assert 0 < corrected < 20  # both branches were taken


def test_non_finite_data_takes_the_numpy_path(sq):
    X, U, lam = next(points(sq, 3))
    _, _, Mb, Zt, r, *_ = sq._views["qp"](X, U, lam, XT, UR)
    Mb[4] = np.inf  # the qp function's own output buffer, which the C routine reads
    sq._condense.bounds(LO + 1e-12, HI - 1e-12)
    assert sq._condense(U) == 2
    with np.errstate(invalid="ignore"):  # inf * 0 in numpy's product: the NaN the QP then refuses
        H, _ = sq._condensed(Mb, Zt, r, U, LO + 1e-12, HI - 1e-12)
    assert not np.all(np.isfinite(H))  # propagated as before (the QP then fails and the SQP restores)
