"""Inscribed polytopes of the unit ball (method.md §5.4): how a ball reaches a QP-only backend.

A ball ``‖S x − center‖ ≤ radius`` (a second-order cone with ``c = 0``) is replaced by the
polytope ``A (S x − center) ≤ radius · b``, where ``{v : A v ≤ b}`` is *inscribed* in the unit
ball of R^k. Inscribed means every polytope-feasible point is ball-feasible, so a QP backend
never returns a point outside the ball; the price is a gap of at most ``1 − b_min`` (relative
to the radius) between the ball and the polytope.

- k = 1: the interval ``|v| ≤ 1`` — exact, no gap.
- k = 2: the regular m-gon with its m vertices on the circle; m facets with unit normals
  ``a_i`` at angles ``2π(i + ½)/m`` and offsets ``cos(π/m)``.
- k = 3: the convex hull (``scipy.spatial.ConvexHull``) of m Fibonacci-sphere points, whose
  halfspaces come from the hull's equations. The facet count is the hull's (≈ 2m − 4), not m.

Matrices are cached per (k, m) and returned read-only.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pcbfopt.errors import ProgramError

__all__ = [
    "unit_ball_polytope",
    "fibonacci_sphere",
    "ball_halfspaces",
    "inscribed_gap",
]


def fibonacci_sphere(m: int) -> np.ndarray:
    """Return ``m`` nearly uniform points on the unit sphere S² (shape ``(m, 3)``).

    The golden-angle spiral: ``z_i = 1 − (2i + 1)/m`` and azimuth ``i · π(3 − √5)``.
    """
    i = np.arange(m, dtype=float)
    z = 1.0 - (2.0 * i + 1.0) / m
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.column_stack((r * np.cos(phi), r * np.sin(phi), z))


@lru_cache(maxsize=64)
def _polytope(k: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    if k == 1:
        A = np.array([[1.0], [-1.0]])
        b = np.ones(2)
    elif k == 2:
        ang = 2.0 * np.pi * (np.arange(m) + 0.5) / m
        A = np.column_stack((np.cos(ang), np.sin(ang)))
        b = np.full(m, np.cos(np.pi / m))
    else:
        from scipy.spatial import ConvexHull

        hull = ConvexHull(fibonacci_sphere(m))
        # Rows are (unit normal, offset) with normal·v + offset ≤ 0 inside the hull.
        A = np.ascontiguousarray(hull.equations[:, :3])
        b = np.ascontiguousarray(-hull.equations[:, 3])
    A.setflags(write=False)
    b.setflags(write=False)
    return A, b


def unit_ball_polytope(k: int, m: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Halfspaces ``(A, b)`` of a polytope ``{v : A v ≤ b}`` inscribed in the unit ball of R^k.

    Parameters
    ----------
    k : int
        Dimension, 1, 2 or 3.
    m : int
        Number of facets (k = 2) or of Fibonacci points on the sphere (k = 3); ignored for
        k = 1. At least 3 (k = 2) or 8 (k = 3).

    Returns
    -------
    A : ndarray (f, k), unit rows; b : ndarray (f,), offsets in (0, 1]. Read-only, cached.
    """
    k = int(k)
    m = int(m)
    if k not in (1, 2, 3):
        raise ProgramError(f"ball dimension k = {k}: an inscribed polytope needs k in 1..3")
    if k == 2 and m < 3:
        raise ProgramError(f"facets = {m}: a polygon needs at least 3 facets")
    if k == 3 and m < 8:
        raise ProgramError(f"facets = {m}: a 3-D inscribed polytope needs at least 8 points")
    if k == 1:
        m = 2
    return _polytope(k, m)


def inscribed_gap(k: int, m: int = 32) -> float:
    """Largest relative distance ``1 − min_i b_i`` between the unit ball and its polytope.

    A point on the polytope's boundary is at least ``min b`` from the centre, so the optimum of a
    projection onto the polytope is within ``radius · inscribed_gap`` of the ball's optimum
    along the boundary normal.
    """
    _, b = unit_ball_polytope(k, m)
    return float(1.0 - b.min())


def ball_halfspaces(
    S: np.ndarray, center: np.ndarray, radius: float, m: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """The polytope ``A(S x − center) ≤ radius·b`` as ``G x ≤ h`` with ``G = A S``.

    Parameters
    ----------
    S : ndarray (k, nv); center : ndarray (k,); radius : float ≥ 0; m : facets (see
    :func:`unit_ball_polytope`).
    """
    A, b = unit_ball_polytope(S.shape[0], m)
    return A @ S, radius * b + A @ center
