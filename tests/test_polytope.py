"""The inscribed polytope of method.md §5.4: vertices on the sphere, polytope ⊂ ball,
exact k = 1."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcbfopt.errors import ProgramError
from pcbfopt.program.polytope import (
    ball_halfspaces,
    fibonacci_sphere,
    inscribed_gap,
    unit_ball_polytope,
)


def _vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Brute-force vertices: every k-subset of facets whose intersection is feasible."""
    k = A.shape[1]
    out = []
    for rows in itertools.combinations(range(A.shape[0]), k):
        M = A[list(rows)]
        if abs(np.linalg.det(M)) < 1e-9:
            continue
        v = np.linalg.solve(M, b[list(rows)])
        if (A @ v <= b + 1e-9).all():
            out.append(v)
    return np.array(out)


@pytest.mark.parametrize("m", [3, 4, 7, 32, 100])
def test_polygon_regular_and_inscribed(m):
    A, b = unit_ball_polytope(2, m)
    assert A.shape == (m, 2)
    np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(b, np.cos(np.pi / m), atol=1e-15)
    V = _vertices(A, b)
    assert len(V) == m
    np.testing.assert_allclose(np.linalg.norm(V, axis=1), 1.0, atol=1e-12)
    # consecutive vertices are 2π/m apart
    ang = np.sort(np.mod(np.arctan2(V[:, 1], V[:, 0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / m, atol=1e-10)
    assert inscribed_gap(2, m) == pytest.approx(1 - np.cos(np.pi / m))


@pytest.mark.parametrize("m", [8, 32, 64])
def test_sphere_hull_vertices_on_sphere(m):
    A, b = unit_ball_polytope(3, m)
    np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0, atol=1e-12)
    assert (b > 0).all() and (b < 1).all()
    pts = fibonacci_sphere(m)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1.0, atol=1e-14)
    # every Fibonacci point lies on the polytope's boundary (a vertex): some facet is tight
    slack = b[None, :] - pts @ A.T
    assert (slack >= -1e-12).all()
    assert (np.abs(slack).min(axis=1) < 1e-12).all()
    # the facet count is the hull's (triangulated: 2m − 4), not m
    assert A.shape[0] == 2 * m - 4


def test_interval_exact():
    A, b = unit_ball_polytope(1, 32)
    np.testing.assert_array_equal(A, [[1.0], [-1.0]])
    np.testing.assert_array_equal(b, [1.0, 1.0])
    assert inscribed_gap(1) == 0.0


def test_cached_and_read_only():
    A1, b1 = unit_ball_polytope(3, 32)
    A2, b2 = unit_ball_polytope(3, 32)
    assert A1 is A2 and b1 is b2
    with pytest.raises(ValueError):
        A1[0, 0] = 2.0


@pytest.mark.parametrize("k,m", [(0, 32), (4, 32), (2, 2), (3, 5)])
def test_bad_dimension_or_facets(k, m):
    with pytest.raises(ProgramError):
        unit_ball_polytope(k, m)


@settings(max_examples=40, deadline=None)
@given(
    k=st.sampled_from([1, 2, 3]),
    m=st.sampled_from([3, 8, 16, 32]),
    v=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
)
def test_polytope_feasible_points_are_in_ball(k, m, v):
    if k == 3 and m < 8:
        m = 8
    A, b = unit_ball_polytope(k, m)
    v = np.array(v[:k])
    if (A @ v <= b).all():
        assert np.linalg.norm(v) <= 1.0 + 1e-12
    # and the ball of radius min(b) is inside the polytope
    r_in = float(b.min())
    # scale first: the norm of a tiny v underflows (v² subnormal) and v/‖v‖ is then not unit
    s = float(np.abs(v).max())
    u = v / s if s > 0 else v
    n = np.linalg.norm(u)
    w = u / n * r_in if n > 0 else v
    assert (A @ w <= b + 1e-12).all()


@settings(max_examples=30, deadline=None)
@given(
    c=st.lists(st.floats(-3, 3), min_size=2, max_size=2),
    r=st.floats(0.1, 3.0),
    x=st.lists(st.floats(-6, 6), min_size=2, max_size=2),
    scale=st.floats(0.1, 2.0),
)
def test_ball_halfspaces_scaled(c, r, x, scale):
    S = scale * np.eye(2)
    c, x = np.array(c), np.array(x)
    G, h = ball_halfspaces(S, c, r, 16)
    if (G @ x <= h).all():
        assert np.linalg.norm(S @ x - c) <= r * (1 + 1e-12)
