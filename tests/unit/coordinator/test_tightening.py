"""Tests for coordinator.tightening (RPI-set support functions and constraint tightening).

The reference values are computed independently of the implementation: polygons of
F_s are built by explicit Minkowski sums (vertex enumeration + convex hull), and
disturbance sequences are simulated through the error dynamics.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, QhullError

from coordinator.tightening import (
    RpiSupport,
    Tightening,
    lqr_gain,
    rpi_support,
    tighten_box,
)

# Wing-rock model of the paper's Example 2 (dt = 0.05 s), Q = I, R = 0.1.
A_WR = np.array([[1.0, 0.05], [0.0, 1.0]])
B_WR = np.array([[0.0], [0.05]])
Q_WR = np.eye(2)
R_WR = np.array([[0.1]])


@pytest.fixture(scope="module")
def wing_rock():
    K, P = lqr_gain(A_WR, B_WR, Q_WR, R_WR)
    return K, P, A_WR + B_WR @ K


# --------------------------------------------------------------------------- #
# Independent reference computations
# --------------------------------------------------------------------------- #


def minkowski_polygon(A_K: np.ndarray, w_vertices: np.ndarray, terms: int) -> np.ndarray:
    """Vertices of F_s = (+)_{i<s} A_K^i conv(w_vertices): pairwise vertex sums + convex hull."""
    P = np.zeros((1, 2))
    M = np.eye(2)
    for _ in range(terms):
        gen = w_vertices @ M.T  # vertices of A_K^i W
        pts = (P[:, None, :] + gen[None, :, :]).reshape(-1, 2)
        try:
            P = pts[ConvexHull(pts).vertices]
        except QhullError:  # flat W: the first partial sums are segments
            P = pts
        M = A_K @ M
    return P


def minkowski_polygon_edges(A_K: np.ndarray, w_vertices: np.ndarray, terms: int) -> np.ndarray:
    """Same set for a centrally symmetric convex polygon W, in O(total edges) by merging
    the edge vectors of all A_K^i W sorted by angle (the pairwise-sum version is quadratic)."""
    edges = []
    M = np.eye(2)
    for _ in range(terms):
        v = w_vertices @ M.T
        v = v[ConvexHull(v).vertices]  # counter-clockwise
        edges.append(np.roll(v, -1, axis=0) - v)
        M = A_K @ M
    e = np.vstack(edges)
    e = e[np.argsort(np.arctan2(e[:, 1], e[:, 0]), kind="stable")]
    P = np.cumsum(e, axis=0)
    return P - P.mean(axis=0)  # symmetric edge multiset => vertex mean is the centre (origin)


def polygon_support(vertices: np.ndarray, directions: np.ndarray) -> np.ndarray:
    return np.max(directions @ vertices.T, axis=1)


def box_vertices(r: np.ndarray) -> np.ndarray:
    return np.array([[sx * r[0], sy * r[1]] for sx in (-1, 1) for sy in (-1, 1)])


def regular_polygon(radius: float, n: int) -> np.ndarray:
    th = 2 * np.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(th), np.sin(th)])


def random_directions(rng: np.random.Generator, n: int, d: int = 2) -> np.ndarray:
    return rng.normal(size=(n, d)) * rng.uniform(0.1, 10.0, size=(n, 1))


def simulate_max_projection(A_K, draw_w, directions, n_traj, steps, rng):
    """max over trajectories and time of a_j . e_t for e+ = A_K e + w, e_0 = 0."""
    e = np.zeros((n_traj, A_K.shape[0]))
    best = np.full(directions.shape[0], -np.inf)
    for _ in range(steps):
        e = e @ A_K.T + draw_w(rng, n_traj)
        best = np.maximum(best, np.max(e @ directions.T, axis=0))
    return best


def adversarial_final_projection(A_K, worst_w, a, steps):
    """a . e_T under the worst-case sequence for a at time T (w_k maximises w . (A^{T-1-k})^T a)."""
    # (A^{T-1-k})^T a for k = 0..T-1
    v = [a]
    for _ in range(steps - 1):
        v.append(A_K.T @ v[-1])
    e = np.zeros(A_K.shape[0])
    for k in range(steps):
        e = A_K @ e + worst_w(v[steps - 1 - k])
    return float(a @ e)


# --------------------------------------------------------------------------- #
# 0. LQR gain
# --------------------------------------------------------------------------- #


def test_lqr_gain_matches_riccati_iteration(wing_rock):
    K, P, A_K = wing_rock
    assert K.shape == (1, 2) and P.shape == (2, 2)
    # Independent: iterate the Riccati recursion to convergence.
    Pi = np.eye(2)
    for _ in range(20_000):
        Ki = -np.linalg.solve(R_WR + B_WR.T @ Pi @ B_WR, B_WR.T @ Pi @ A_WR)
        Pn = Q_WR + A_WR.T @ Pi @ A_WR + A_WR.T @ Pi @ B_WR @ Ki
        if np.max(np.abs(Pn - Pi)) < 1e-13:
            break
        Pi = Pn
    np.testing.assert_allclose(P, Pn, rtol=1e-8)
    np.testing.assert_allclose(K, Ki, rtol=1e-8)
    assert np.max(np.abs(np.linalg.eigvals(A_K))) < 1


# --------------------------------------------------------------------------- #
# 1. Brute force against polygons and simulation (wing-rock)
# --------------------------------------------------------------------------- #


def test_box_support_equals_minkowski_polygon(wing_rock):
    _, _, A_K = wing_rock
    r = np.array([0.3, 0.7])
    rng = np.random.default_rng(1)
    dirs = np.vstack([np.eye(2), -np.eye(2), random_directions(rng, 200)])
    sup = rpi_support(A_K, dirs, box_radius=r, alpha=1e-3)
    assert isinstance(sup, RpiSupport)
    ref = polygon_support(minkowski_polygon(A_K, box_vertices(r), sup.terms), dirs)
    np.testing.assert_allclose(sup.inner, ref, rtol=1e-9)
    np.testing.assert_allclose(sup.outer, sup.inner / (1 - 1e-3), rtol=1e-15)

    # s is the smallest integer with A_K^s W ⊆ alpha W (checked on vertices of the box).
    def inside(power):
        verts = box_vertices(r) @ np.linalg.matrix_power(A_K, power).T
        return np.all(np.abs(verts) <= 1e-3 * r + 1e-15)

    assert inside(sup.terms) and not inside(sup.terms - 1)


def test_box_bound_contains_simulations_and_is_tight(wing_rock):
    _, _, A_K = wing_rock
    r = np.array([0.3, 0.7])
    rng = np.random.default_rng(2)
    axes = np.vstack([np.eye(2), -np.eye(2)])
    dirs = np.vstack([axes, random_directions(rng, 60)])
    sup = rpi_support(A_K, dirs, box_radius=r)

    def draw(rng, n):  # random vertices of W
        return r * rng.choice([-1.0, 1.0], size=(n, 2))

    reached = simulate_max_projection(A_K, draw, dirs, n_traj=2000, steps=400, rng=rng)
    assert np.all(reached <= sup.outer * (1 + 1e-12))
    # Worst-case vertex sequences attain the inner value (and more) in ±e_j.
    for j, a in enumerate(axes):
        val = adversarial_final_projection(A_K, lambda v: r * np.sign(v), a, sup.terms + 300)
        assert sup.inner[j] * (1 - 1e-2) <= val <= sup.outer[j] * (1 + 1e-12)


def long_sum_support(A_K, directions, h_w, terms=20_000):
    """h_{F_terms}(a) summed term by term: a proxy for h_inf (tail < 1e-300 here)."""
    total = np.zeros(directions.shape[0])
    V = directions.T.copy()
    for _ in range(terms):
        total += h_w(V)
        V = A_K.T @ V
    return total


@pytest.mark.parametrize(
    "kw, h_w",
    [
        ({"box_radius": [0.3, 0.7]}, lambda V: np.array([0.3, 0.7]) @ np.abs(V)),
        ({"ball_radius": 0.5}, lambda V: 0.5 * np.linalg.norm(V, axis=0)),
        ({"box_radius": [0.0, 0.05]}, lambda V: 0.05 * np.abs(V[1])),  # w = B u~, |u~| <= 1
    ],
    ids=["box", "ball", "flat-box"],
)
def test_outer_bounds_long_sum(wing_rock, kw, h_w):
    _, _, A_K = wing_rock
    rng = np.random.default_rng(5)
    dirs = np.vstack([np.eye(2), -np.eye(2), random_directions(rng, 100)])
    for alpha in (0.3, 1e-3):
        sup = rpi_support(A_K, dirs, alpha=alpha, **kw)
        h_inf = long_sum_support(A_K, dirs, h_w)
        assert np.all(sup.inner <= h_inf * (1 + 1e-12))
        assert np.all(h_inf <= sup.outer * (1 + 1e-12))
        assert np.all(sup.outer - h_inf <= alpha / (1 - alpha) * sup.inner * (1 + 1e-9))


def test_flat_box_support_equals_minkowski_polygon_and_simulation(wing_rock):
    """Matched disturbance w = B u~ (box radius [0, r]): W' is a segment."""
    _, _, A_K = wing_rock
    r = np.array([0.0, 0.05])
    rng = np.random.default_rng(6)
    axes = np.vstack([np.eye(2), -np.eye(2)])
    dirs = np.vstack([axes, random_directions(rng, 200)])
    sup = rpi_support(A_K, dirs, box_radius=r)
    segment = np.array([[0.0, -r[1]], [0.0, r[1]]])
    ref = polygon_support(minkowski_polygon(A_K, segment, sup.terms), dirs)
    np.testing.assert_allclose(sup.inner, ref, rtol=1e-9)

    def draw(rng, n):
        return np.column_stack([np.zeros(n), r[1] * rng.choice([-1.0, 1.0], size=n)])

    reached = simulate_max_projection(A_K, draw, dirs, n_traj=2000, steps=400, rng=rng)
    assert np.all(reached <= sup.outer * (1 + 1e-12))
    for j, a in enumerate(axes):
        val = adversarial_final_projection(A_K, lambda v: r * np.sign(v), a, sup.terms + 300)
        assert sup.inner[j] * (1 - 1e-2) <= val <= sup.outer[j] * (1 + 1e-12)


def test_edge_merge_minkowski_matches_hull_version(wing_rock):
    _, _, A_K = wing_rock
    rng = np.random.default_rng(7)
    dirs = random_directions(rng, 100)
    poly = regular_polygon(0.5, 16)
    a = polygon_support(minkowski_polygon(A_K, poly, 12), dirs)
    b = polygon_support(minkowski_polygon_edges(A_K, poly, 12), dirs)
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_ball_support_between_polygon_approximations(wing_rock):
    _, _, A_K = wing_rock
    radius, n = 0.5, 64
    rng = np.random.default_rng(3)
    dirs = np.vstack([np.eye(2), -np.eye(2), random_directions(rng, 200)])
    sup = rpi_support(A_K, dirs, ball_radius=radius)
    inscribed = minkowski_polygon_edges(A_K, regular_polygon(radius, n), sup.terms)
    circumscribed = minkowski_polygon_edges(
        A_K, regular_polygon(radius / np.cos(np.pi / n), n), sup.terms
    )
    lo = polygon_support(inscribed, dirs)
    hi = polygon_support(circumscribed, dirs)
    assert np.all(lo <= sup.inner * (1 + 1e-12))
    assert np.all(sup.inner <= hi * (1 + 1e-12))
    # The sandwich is informative: the gap is the polygon's, ~0.1 %.
    assert np.all(hi / lo <= 1 / np.cos(np.pi / n) + 1e-9)


def test_ball_bound_contains_simulations_and_is_tight(wing_rock):
    _, _, A_K = wing_rock
    radius = 0.5
    rng = np.random.default_rng(4)
    axes = np.vstack([np.eye(2), -np.eye(2)])
    dirs = np.vstack([axes, random_directions(rng, 60)])
    sup = rpi_support(A_K, dirs, ball_radius=radius)

    def draw(rng, n):  # random points on the sphere ||w|| = radius
        th = rng.uniform(0, 2 * np.pi, size=n)
        return radius * np.column_stack([np.cos(th), np.sin(th)])

    reached = simulate_max_projection(A_K, draw, dirs, n_traj=2000, steps=400, rng=rng)
    assert np.all(reached <= sup.outer * (1 + 1e-12))
    for j, a in enumerate(axes):
        val = adversarial_final_projection(
            A_K, lambda v: radius * v / np.linalg.norm(v), a, sup.terms + 300
        )
        assert sup.inner[j] * (1 - 1e-2) <= val <= sup.outer[j] * (1 + 1e-12)


# --------------------------------------------------------------------------- #
# 2. Scalar closed form
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("a", [0.9, -0.7, 0.3, 0.0, 0.99])
@pytest.mark.parametrize("alpha", [1e-1, 1e-3, 1e-6])
@pytest.mark.parametrize("kind", ["box", "ball"])
def test_scalar_closed_form(a, alpha, kind):
    r = 0.4
    kw = {"box_radius": r} if kind == "box" else {"ball_radius": r}
    sup = rpi_support(np.array([[a]]), np.array([[1.0], [-1.0], [2.5]]), alpha=alpha, **kw)
    exact = r / (1 - abs(a)) * np.array([1.0, 1.0, 2.5])
    assert np.all(sup.inner <= exact * (1 + 1e-12))
    assert np.all(exact <= sup.outer * (1 + 1e-12))
    assert np.all(sup.outer - exact <= alpha / (1 - alpha) * sup.inner + 1e-12 * exact)
    # s = smallest s >= 1 with |a|^s <= alpha, and inner = r (1 - |a|^s) / (1 - |a|)
    s = 1
    while abs(a) ** s > alpha:
        s += 1
    assert sup.terms == s
    np.testing.assert_allclose(sup.inner[0], r * (1 - abs(a) ** s) / (1 - abs(a)), rtol=1e-12)


def test_zero_disturbance_gives_zero_support(wing_rock):
    _, _, A_K = wing_rock
    for kw in ({"ball_radius": 0.0}, {"box_radius": [0.0, 0.0]}):
        sup = rpi_support(A_K, np.eye(2), **kw)
        assert np.all(sup.inner == 0) and np.all(sup.outer == 0)


# --------------------------------------------------------------------------- #
# 3. Properties (hypothesis)
# --------------------------------------------------------------------------- #


@st.composite
def stable_systems(draw):
    d = draw(st.sampled_from([2, 3]))
    entries = st.floats(-1.0, 1.0, allow_nan=False)
    M = np.array(draw(st.lists(entries, min_size=d * d, max_size=d * d))).reshape(d, d)
    rho = np.max(np.abs(np.linalg.eigvals(M)))
    assume(rho > 1e-3)
    A_K = M * (draw(st.floats(0.05, 0.9)) / rho)
    kind = draw(st.sampled_from(["ball", "box", "flat-box"]))
    if kind == "ball":
        kw = {"ball_radius": draw(st.floats(0.01, 10.0))}
    else:
        r = np.array(draw(st.lists(st.floats(0.01, 10.0), min_size=d, max_size=d)))
        if kind == "flat-box":  # one zero component; needs a well-excited (controllable) pair
            r[draw(st.integers(0, d - 1))] = 0.0
            ctrb = np.hstack([np.linalg.matrix_power(A_K, i) @ np.diag(r) for i in range(d)])
            sv = np.linalg.svd(ctrb, compute_uv=False)
            assume(sv[-1] > 1e-3 * sv[0])
        kw = {"box_radius": r}
    vec = st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=d, max_size=d)
    a, b = np.array(draw(vec)), np.array(draw(vec))
    c = draw(st.floats(0.01, 100.0))
    return A_K, kw, a, b, c


@settings(max_examples=60, deadline=None)
@given(stable_systems())
def test_support_properties(system):
    A_K, kw, a, b, c = system
    dirs = np.vstack([a, b, a + b, c * a, -a, np.zeros_like(a)])
    sup = rpi_support(A_K, dirs, alpha=1e-3, **kw)
    h = sup.inner
    scale = 1e-9 * (1 + np.max(np.abs(h)))
    assert np.all(h >= 0) and h[5] == 0
    assert abs(h[3] - c * h[0]) <= 1e-9 * (1 + c * h[0])  # positive homogeneity
    assert h[2] <= h[0] + h[1] + scale  # subadditivity
    assert abs(h[4] - h[0]) <= scale  # W' symmetric => F symmetric
    assert np.all(sup.inner <= sup.outer)
    np.testing.assert_allclose(sup.outer, sup.inner / (1 - 1e-3), rtol=1e-14)
    # Both brackets contain h_inf, so any inner is below any outer, whatever alpha.
    coarse = rpi_support(A_K, dirs, alpha=0.5, **kw)
    fine = rpi_support(A_K, dirs, alpha=1e-8, **kw)
    assert coarse.terms <= sup.terms <= fine.terms
    assert np.all(coarse.inner <= fine.outer + scale)
    assert np.all(fine.inner <= coarse.outer + scale)
    assert np.all(fine.inner <= sup.outer + scale) and np.all(sup.inner <= coarse.outer + scale)


# --------------------------------------------------------------------------- #
# tighten_box
# --------------------------------------------------------------------------- #


def test_tighten_box_wing_rock(wing_rock):
    K, _, A_K = wing_rock
    t = tighten_box(A_WR, B_WR, K, [-30, -15], [30, 15], -60, 60, ball_radius=0.25)
    assert isinstance(t, Tightening)
    dirs = np.vstack([np.eye(2), -np.eye(2), K, -K])
    sup = rpi_support(A_K, dirs, ball_radius=0.25)
    np.testing.assert_allclose(t.z_x, sup.outer[:4].reshape(2, 2), rtol=1e-15)
    np.testing.assert_allclose(t.z_u, sup.outer[4:].reshape(2, 1), rtol=1e-15)
    np.testing.assert_allclose(t.x_hi, [30, 15] - t.z_x[0])
    np.testing.assert_allclose(t.x_lo, [-30, -15] + t.z_x[1])
    np.testing.assert_allclose(t.u_hi, 60 - t.z_u[0])
    np.testing.assert_allclose(t.u_lo, -60 + t.z_u[1])
    assert t.terms == sup.terms and t.alpha == 1e-3
    assert t.max_relative_error == pytest.approx(1e-3 / (1 - 1e-3))
    assert not t.empty
    np.testing.assert_array_equal(t.K, K)
    # frozen dataclass with read-only arrays
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.empty = True  # type: ignore[misc]
    with pytest.raises(ValueError):
        t.x_lo[0] = 0.0
    # Support scales linearly with the radius; a unit ball in R^2 already empties X
    # (z_x ~ [27.6, 23.3] against half-widths [30, 15]).
    t1 = tighten_box(A_WR, B_WR, K, [-30, -15], [30, 15], -60, 60, ball_radius=1.0)
    np.testing.assert_allclose(t.z_x, 0.25 * t1.z_x, rtol=1e-12)
    np.testing.assert_allclose(t.z_u, 0.25 * t1.z_u, rtol=1e-12)
    assert t1.empty and t1.x_lo[1] > t1.x_hi[1]


def test_tighten_box_empty_and_infinite_bounds(wing_rock):
    K, _, _ = wing_rock
    t = tighten_box(A_WR, B_WR, K, [-30, -15], [30, 15], -60, 60, ball_radius=50.0)
    assert t.empty  # reported, not raised
    t = tighten_box(
        A_WR, B_WR, K, [-np.inf, -15], [np.inf, 15], -np.inf, np.inf, box_radius=[0.1, 0.1]
    )
    assert t.x_lo[0] == -np.inf and t.x_hi[0] == np.inf
    assert np.isinf(t.u_lo[0]) and np.isinf(t.u_hi[0])
    assert np.isfinite(t.x_hi[1]) and t.x_hi[1] < 15 and not t.empty


# --------------------------------------------------------------------------- #
# 4. Error paths
# --------------------------------------------------------------------------- #


def test_unstable_ancillary_gain_rejected(wing_rock):
    with pytest.raises(ValueError, match=r"spectral radius of A\+BK expected < 1, got 1.03"):
        rpi_support(np.array([[1.03]]), np.array([[1.0]]), ball_radius=1.0)
    with pytest.raises(ValueError, match="expected < 1, got 1"):
        tighten_box(A_WR, B_WR, np.zeros((1, 2)), -1, 1, -1, 1, ball_radius=0.1)


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan"), "x"])
def test_bad_alpha_rejected(alpha, wing_rock):
    K, _, A_K = wing_rock
    with pytest.raises(ValueError, match="expected"):
        rpi_support(A_K, np.eye(2), ball_radius=1.0, alpha=alpha)
    with pytest.raises(ValueError, match="expected"):
        tighten_box(A_WR, B_WR, K, -1, 1, -1, 1, ball_radius=0.1, alpha=alpha)


def test_bad_inputs_rejected(wing_rock):
    K, _, A_K = wing_rock
    bad_calls = [
        lambda: rpi_support(np.ones((2, 3)), np.eye(2), ball_radius=1.0),
        lambda: rpi_support(A_K, np.eye(3), ball_radius=1.0),
        lambda: rpi_support(A_K, np.ones(3), ball_radius=1.0),
        lambda: rpi_support(A_K, np.eye(2)),
        lambda: rpi_support(A_K, np.eye(2), ball_radius=1.0, box_radius=1.0),
        lambda: rpi_support(A_K, np.eye(2), ball_radius=-1.0),
        lambda: rpi_support(A_K, np.eye(2), ball_radius=[1.0, 2.0]),
        lambda: rpi_support(A_K, np.eye(2), box_radius=[1.0, 2.0, 3.0]),
        # flat box that does not excite x_1: RPI set is flat, no relative outer bound
        lambda: rpi_support(0.5 * np.eye(2), np.eye(2), box_radius=[0.0, 1.0]),
        lambda: rpi_support(A_K, np.eye(2), box_radius=[0.0, 1.0], max_terms=5),
        lambda: rpi_support(A_K, np.eye(2), box_radius=[-1.0, 1.0]),
        lambda: rpi_support(A_K, [[np.nan, 0.0]], ball_radius=1.0),
        lambda: rpi_support(A_K, [[1.0], [1.0, 2.0]], ball_radius=1.0),  # ragged
        lambda: rpi_support("A", np.eye(2), ball_radius=1.0),
        lambda: rpi_support(np.array([[0.999]]), [[1.0]], ball_radius=1.0, max_terms=10),
        lambda: rpi_support(A_K, np.eye(2), ball_radius=1.0, max_terms=0),
        lambda: lqr_gain(A_WR, B_WR.T, Q_WR, R_WR),
        lambda: lqr_gain(A_WR, B_WR, np.eye(3), R_WR),
        lambda: lqr_gain(A_WR, B_WR, Q_WR, np.eye(2)),
        lambda: lqr_gain(A_WR, B_WR, Q_WR, [[-0.1]]),
        lambda: lqr_gain(np.array([[2.0]]), np.array([[0.0]]), [[1.0]], [[1.0]]),
        lambda: tighten_box(A_WR, B_WR, K.T, -1, 1, -1, 1, ball_radius=0.1),
        lambda: tighten_box(A_WR, B_WR, K, [-1, -1, -1], 1, -1, 1, ball_radius=0.1),
        lambda: tighten_box(A_WR, B_WR, K, -1, 1, [-1, -1], 1, ball_radius=0.1),
        lambda: tighten_box(A_WR, B_WR, K, 1, -1, -1, 1, ball_radius=0.1),
        lambda: tighten_box(A_WR, B_WR, K, -1, 1, -1, 1),
    ]
    for i, call in enumerate(bad_calls):
        with pytest.raises(ValueError, match="expected"):
            call()
            pytest.fail(f"bad call #{i} did not raise")
