"""Chebyshev centre (minimum enclosing ball) and diameter of a point cloud (paper §4.2).

The paper's ȳ(z) = argmin_y max_j ‖y − x̂_j‖ is the centre of the cloud's minimum enclosing ball
(MEB) [Boyd & Vandenberghe, §8.5.1], and D(z) its diameter (eq. lip). Both are computed exactly
(to rounding) for n = 2 and 3, and never by an O(N²) pass over all N points:

* MEB — a core-set iteration. The exact MEB of a small subset S is found by Welzl's algorithm in
  Gärtner's move-to-front form (numba, or pure Python without it; |S| is a few dozen at most);
  one vectorised pass of
  squared distances over all N points finds the farthest point outside the ball; it joins S and
  the subset's ball is recomputed, until no point lies outside radius·(1 + 1e-12). The radius
  strictly grows at every round, so the loop ends. S starts from the extreme points of the cloud
  along a few fixed directions. (numba: the rounds after the first pass over only the points
  that a later round can still select — a few per cent of a particle cloud — by a lemma on
  nested balls, with a final check; see _meb.)
* Diameter — a pair at distance D ≥ L (L = the largest distance within S, raised by one
  farthest-point pass from an endpoint of that pair) has both points at distance ≥ L − ρ from
  the centre; only those candidates are kept (collected in the same pass; a second pass only
  when more than a few thousand qualify; numba: both over the points that the MEB's first-round
  distances and the triangle inequality do not rule out), their convex hull is taken
  (scipy.spatial.ConvexHull) and the diameter is found over the hull's vertices: by antipodal
  pairs (rotating calipers, vectorised, O(h log h)) in the plane, by a blocked, pruned pairwise
  search in space (O(h²) worst case in the number h of hull vertices, reached only by nearly
  co-spherical clouds). Degenerate clouds (collinear, coplanar, repeated points) are reduced to
  their affine hull.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import NamedTuple

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt._optional import as_tuple as _tup
from pcbfopt._optional import flat as _flat
from pcbfopt.errors import ParameterError

__all__ = ["chebyshev_center", "diameter", "cloud_geometry", "CloudGeometry"]

_EPS = np.finfo(np.float64).eps
_REL = 1e-12  # a point is inside the ball when its distance is <= radius (1 + _REL) (+ rounding)
_SMALL = 48  # below this many candidate points the diameter is found by brute force
_MAX_ROUNDS = 200


class CloudGeometry(NamedTuple):
    """Minimum enclosing ball and diameter of a point cloud.

    Attributes
    ----------
    center : (n,) array, the Chebyshev centre ȳ.
    radius : float, the MEB radius ρ_c.
    diameter : float, the exact diameter D (max pairwise distance).
    support : (k,) int array, indices of the points on the ball's boundary (k ≤ n + 1) whose
        circumball is the MEB; None when not asked for (the certificates' internal geometry).
    """

    center: np.ndarray
    radius: float
    diameter: float
    support: np.ndarray | None


# ----------------------------------------------------------------------------- validation
def _check_points(points: object) -> np.ndarray:
    try:
        P = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(
            "points", points, "a real array of shape (N, n), n in (2, 3)"
        ) from None
    if P.ndim != 2 or P.shape[1] not in (2, 3) or P.shape[0] < 1:
        raise ParameterError(
            f"points has shape {P.shape}: an array of shape (N, n), N >= 1, n in (2, 3)"
            " is accepted",
            "points",
        )
    if not np.all(np.isfinite(P)):
        raise ParameterError("points contains non-finite values: finite numbers only", "points")
    return P


# ----------------------------------------------------------------------------- small exact MEB
def _solve_small(G: list[list[float]], b: list[float]) -> list[float] | None:
    """Solve G λ = b (k ≤ 3) by Gaussian elimination with partial pivoting; None if singular."""
    k = len(b)
    A = [row[:] + [b[i]] for i, row in enumerate(G)]
    scale = max((abs(A[i][i]) for i in range(k)), default=0.0)
    if scale == 0.0:
        return None
    for col in range(k):
        piv = max(range(col, k), key=lambda r: abs(A[r][col]))
        if abs(A[piv][col]) <= 1e-14 * scale:
            return None
        A[col], A[piv] = A[piv], A[col]
        for r in range(col + 1, k):
            f = A[r][col] / A[col][col]
            if f:
                for c in range(col, k + 1):
                    A[r][c] -= f * A[col][c]
    lam = [0.0] * k
    for r in range(k - 1, -1, -1):
        s = A[r][k] - sum(A[r][c] * lam[c] for c in range(r + 1, k))
        lam[r] = s / A[r][r]
    return lam


def _d2(p: tuple, c: tuple) -> float:
    return sum((pi - ci) * (pi - ci) for pi, ci in zip(p, c, strict=True))


def _circumball(B: list[tuple]) -> tuple[tuple | None, float]:
    """Smallest ball with every point of B on its boundary (circumball within aff(B))."""
    if not B:
        return None, -1.0
    p0 = B[0]
    if len(B) == 1:
        return p0, 0.0
    Q = [tuple(pi - qi for pi, qi in zip(p, p0, strict=True)) for p in B[1:]]
    G = [[sum(a * b for a, b in zip(qi, ql, strict=True)) for ql in Q] for qi in Q]
    rhs = [0.5 * G[i][i] for i in range(len(Q))]
    lam = _solve_small(G, rhs)
    if lam is None:  # affinely dependent boundary set: take the smallest ball of B instead
        return _ball_of_few(B)
    c = tuple(p0[d] + sum(lam[i] * Q[i][d] for i in range(len(Q))) for d in range(len(p0)))
    return c, max(_d2(p, c) for p in B)


def _ball_of_few(B: list[tuple]) -> tuple[tuple | None, float]:
    """MEB of at most n + 1 points by brute force over their subsets (degenerate fallback)."""
    from itertools import combinations

    best: tuple[tuple | None, float] = (None, math.inf)
    for k in range(1, len(B)):
        for sub in combinations(B, k):
            c, r2 = _circumball(list(sub))
            if c is None:  # no subset of sub enclosed it: not so, its MEB's support is one
                raise RuntimeError(f"no enclosing ball among the subsets of {sub}")
            if all(_d2(p, c) <= r2 * (1 + 1e-12) + 1e-300 for p in B) and r2 < best[1]:
                best = (c, r2)
    return best


def _mtf(
    L: list[tuple], end: int, B: list[tuple], d: int, tol: float
) -> tuple[tuple | None, float]:
    """Welzl's MEB in Gärtner's move-to-front form: MEB of L[:end] with B on the boundary."""
    c, r2 = _circumball(B)
    if len(B) == d + 1:
        return c, r2
    i = 0
    while i < end:
        p = L[i]
        if c is None or _d2(p, c) > r2 * (1.0 + 0.1 * _REL) + tol:
            c, r2 = _mtf(L, i, B + [p], d, tol)
            L.insert(0, L.pop(i))
        i += 1
    return c, r2


def _welzl(Q: np.ndarray, tol: float, nbk: ModuleType | None) -> tuple[np.ndarray, float]:
    """MEB (centre, r²) of the few points Q (shifted near the origin) by Welzl's algorithm."""
    if nbk is not None:
        m, d = Q.shape
        c = np.zeros(d)
        r2 = nbk._mtf_nb(np.ascontiguousarray(Q), np.arange(m), m, np.zeros(d + 1, dtype=np.int64),
                     0, tol, 0.1 * _REL, c)  # fmt: skip
        return c, r2
    L = [tuple(map(float, q)) for q in Q]
    cq, r2 = _mtf(L, len(L), [], Q.shape[1], tol)
    return np.asarray(cq), r2


def _shifted(P: np.ndarray, idx: list[int]) -> tuple[np.ndarray, np.ndarray, float]:
    """(o = P[idx[0]], Q = P[idx] − o (shifted for conditioning), Welzl's tolerance)."""
    o = P[idx[0]]
    Q = P[idx] - o
    return o, Q, (1e-15 * max(float(np.abs(Q).max()), 1e-300)) ** 2


def _ball_of_subset(P: np.ndarray, idx: list[int]) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Exact MEB of the points P[idx]: (centre, r², Q = P[idx] − P[idx[0]], tolerance); the
    numpy rounds' subset ball (the compiled MEB loop has its own)."""
    o, Q, tol = _shifted(P, idx)
    c, r2 = _welzl(Q, tol, None)
    return o + c, r2, Q, tol


def _support(P: np.ndarray, idx: list[int], center: np.ndarray, r2: float, Q, tol) -> np.ndarray:
    """Support of the MEB of P[idx]: boundary points whose convex hull contains the centre
    (the optimality certificate of the MEB), reduced to at most n + 1 points by a basic NNLS
    solution; indices into P."""
    cq = center - P[idx[0]]
    d2 = ((Q - cq) ** 2).sum(axis=1)
    on = np.flatnonzero(d2 >= r2 * (1 - 1e-9) - 1e-9 * tol)
    ids = np.asarray(idx)[on]
    ids, first = np.unique(ids, return_index=True)
    S = Q[on][first]
    n = P.shape[1]
    if len(ids) > 1:
        from scipy.optimize import nnls

        w = 1e3 * max(float(np.abs(Q).max()), 1e-300)
        lam, _ = nnls(np.vstack([S.T, np.full(len(S), w)]), np.concatenate([cq, [w]]))
        keep = np.argsort(-lam, kind="stable")[: n + 1]
        keep = keep[lam[keep] > 1e-12]
        ids = np.sort(ids[keep]) if len(keep) else ids[: n + 1]
    return ids


# ----------------------------------------------------------------------------- passes over N
# Each pass over all N points is one fused loop when numba is installed (no temporaries, no
# BLAS threads: a threaded gemv on a busy 2-core machine was 50x slower than this loop), and the
# equivalent numpy expression otherwise; tests check both give the same results. Which of the
# two runs is decided once per geometry (``nbk``: kernels("chebyshev") at the start of the
# public call, None when the switch of pcbfopt._compiled is off or its kernels are not compiled
# yet) and handed down, so one call never mixes the two.


def _sqdist(P: np.ndarray, c: np.ndarray) -> np.ndarray:
    X = P - c
    return np.einsum("ij,ij->i", X, X)


def _far(P: np.ndarray, c: np.ndarray, nbk: ModuleType | None) -> tuple[np.ndarray, np.ndarray]:
    """In each of the 2n half-spaces around c ({(p − c)_k > 0} at 2k, {(p − c)_k ≤ 0} at
    2k + 1), the largest squared distance from c and its first index.

    Returns (d2 (2n,), index (2n,)); an empty half-space has d2 = −1.
    """
    if nbk is not None:
        return nbk._far_nb(_flat(P), _tup(c))
    X = P - c
    d2 = np.einsum("ij,ij->i", X, X)
    m = 2 * P.shape[1]
    best = np.full(m, -1.0)
    bi = np.zeros(m, dtype=np.int64)
    for o in range(m):
        side = X[:, o // 2] > 0
        idx = np.flatnonzero(side if o % 2 == 0 else ~side)
        if idx.size:
            k = int(np.argmax(d2[idx]))
            best[o], bi[o] = d2[idx[k]], idx[k]
    return best, bi


def _extremes(P: np.ndarray, nbk: ModuleType | None) -> set[int]:
    """Indices of the points with the smallest and largest value of each coordinate."""
    if nbk is not None:
        ihi, ilo, _ = nbk._extremes_nb(_flat(P), (0.0,) * P.shape[1])
    else:
        ihi, ilo = np.argmax(P, axis=0), np.argmin(P, axis=0)
    return set(ihi.tolist()) | set(ilo.tolist())


def extremes_and_finite(P: np.ndarray, nbk: ModuleType | None) -> tuple[set[int], bool]:
    """(:func:`_extremes`, whether every coordinate of P is finite) in one pass (numba path;
    the certificates' check of the cloud and the MEB's first core). The extremes are valid
    only when P is finite."""
    if nbk is not None:
        ihi, ilo, fin = nbk._extremes_nb(_flat(P), (0.0,) * P.shape[1])
        return set(ihi.tolist()) | set(ilo.tolist()), bool(fin)
    fin = bool(np.all(np.isfinite(P)))
    return (_extremes(P, None) if fin else set()), fin


def _select(P: np.ndarray, c: np.ndarray, lim2: float, nbk: ModuleType | None) -> np.ndarray:
    """Indices of the points at squared distance >= lim2 from c."""
    if nbk is not None:
        return nbk._select_nb(_flat(P), _tup(c), lim2)
    return np.flatnonzero(_sqdist(P, c) >= lim2)


def _far_select(
    P: np.ndarray, a: np.ndarray, c: np.ndarray, lim2: float, cap: int, nbk: ModuleType | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`_far` around a, and in the same pass the indices of the points at squared
    distance ≥ lim2 from c: (d2, index, candidates (at most cap), their full count)."""
    if nbk is not None:
        best, bi, cand, cnt = nbk._far_select_nb(_flat(P), _tup(a), _tup(c), lim2, cap)
        return best, bi, cand, int(cnt)
    best, bi = _far(P, a, None)
    cand = np.flatnonzero(_sqdist(P, c) >= lim2)
    return best, bi, cand[:cap], int(cand.size)


# ----------------------------------------------------------------------------- the MEB loop
class _Pruned(NamedTuple):
    """What the numba MEB loop knows after its first pass over all points: the first round's
    centre c1, every point's squared distance D2 from it, and the points it kept for the later
    rounds (those with ‖p − c1‖ > tau; tau < 0 and ids empty when it kept all)."""

    c1: np.ndarray
    D2: np.ndarray
    tau: float
    ids: np.ndarray


def _meb(
    P: np.ndarray, want_support: bool, core0: set[int] | None, nbk: ModuleType | None
) -> tuple[np.ndarray, float, np.ndarray | None, list[int], _Pruned | None]:
    """Core-set MEB: centre, radius, support indices (None unless ``want_support``), final core
    set, and (numba path) the first round's distances (:class:`_Pruned`, for the diameter).
    ``core0``: :func:`_extremes` of P if already known (:func:`extremes_and_finite`).

    The core set starts from the coordinate-wise extreme points; each round adds, in each of
    the 2n half-spaces {±(p − c)_k > 0} around the centre, the farthest point if it lies
    outside the ball (the farthest point of all is among them). MEB(core ∪ new)
    has a strictly larger radius, so no ball repeats and the loop ends (it also stops if rounding
    stalls the growth). The support is extracted once, from the last core.

    The numba loop passes over all N points once (after the extremes): the rounds after the
    first run over the points farther than τ = r1 − ρ from the first centre c1 only (a few per
    cent of a particle cloud), ρ = √(D1² − r1²), D1 = max_p ‖p − c1‖. Why the others cannot be
    selected again: the cores grow, and for MEBs of nested sets S1 ⊂ S, ‖c − c1‖² ≤ r² − r1²
    (the ball of S contains S1, and c1 lies in the convex hull of S1's boundary points), with
    r ≤ R* ≤ D1 (R* the radius of all points). So a point within τ of c1 lies within
    τ + ρ = r1 ≤ r of every later centre: never outside a later ball, never a farthest point
    that is selected, and the rounds are those of the full passes. The last round also checks,
    without the lemma, that τ + ‖c − c1‖ ≤ r (the points left out are inside the final ball);
    were it not so (rounding), one more round runs over all points.
    """
    N, n = P.shape
    if N == 1:
        return P[0].copy(), 0.0, np.array([0]), [0], None
    core = sorted(_extremes(P, nbk) if core0 is None else core0)
    if nbk is not None:
        c, r, r2, cr, c1, D2, tau, ids = nbk._meb_nb(
            _flat(P), (0.0,) * n, np.asarray(core, dtype=np.int64), _MAX_ROUNDS, _REL, _EPS, 0.0
        )
        core = cr.tolist()
        hint = _Pruned(c1, D2, float(tau), ids)
        if not want_support:
            return c, r, None, core, hint
        _, Q, tol = _shifted(P, core)
        return c, r, _support(P, core, c, r2, Q, tol), core, hint
    r_prev = -1.0
    for _ in range(_MAX_ROUNDS):
        c, r2, Q, tol = _ball_of_subset(P, core)
        r = math.sqrt(max(r2, 0.0))
        thr = (r * (1 + _REL) + 4 * _EPS * (float(np.abs(c).max()) + r)) ** 2
        best, bi = _far(P, c, None)
        have = set(core)
        new = sorted(
            {int(j) for d2, j in zip(best.tolist(), bi.tolist(), strict=True) if d2 > thr} - have
        )
        if not new or r <= r_prev:  # all inside (or no growth: the rounding floor)
            break
        r_prev = r
        core = core + new
    return c, r, (_support(P, core, c, r2, Q, tol) if want_support else None), core, None


# ----------------------------------------------------------------------------- the diameter
def _pairwise_max(A: np.ndarray, nbk: ModuleType | None) -> tuple[float, int, int]:
    """max ‖a − b‖ over pairs of A, blocked; returns (D, i, j)."""
    # the core, small candidate sets: no temporaries
    if len(A) <= 256 and nbk is not None:
        best, i, j = nbk._pairwise_nb(np.ascontiguousarray(A, dtype=np.float64))
        return math.sqrt(best), int(i), int(j)
    B = A
    best, bi, bj = -1.0, 0, 0
    step = max(1, 2_000_000 // max(len(B), 1))
    for s in range(0, len(A), step):
        blk = A[s : s + step]
        d2 = ((blk[:, None, :] - B[None, :, :]) ** 2).sum(axis=2)
        k = int(np.argmax(d2))
        i, j = divmod(k, len(B))
        if d2[i, j] > best:
            best, bi, bj = float(d2[i, j]), s + i, j
    return math.sqrt(max(best, 0.0)), bi, bj


def _calipers(V: np.ndarray) -> tuple[float, int, int]:
    """Diameter of a convex polygon with vertices V (h, 2) in counter-clockwise order.

    Every antipodal pair is (an endpoint of edge i, the vertex extreme in the direction opposite
    to edge i's outward normal); the extreme vertex is found by binary search over the monotone
    normal angles, and its neighbours are included against rounding.
    """
    h = len(V)
    E = np.roll(V, -1, axis=0) - V
    phi = np.arctan2(E[:, 1], E[:, 0]) - np.pi / 2  # outward normal of edge i (CCW polygon)
    phi_u = phi[0] + np.mod(phi - phi[0], 2 * np.pi)
    phi_u = np.maximum.accumulate(phi_u)
    target = phi[0] + np.mod(phi + np.pi - phi[0], 2 * np.pi)
    k = np.searchsorted(phi_u, target)
    cand = (k[:, None] + np.arange(-2, 3)[None, :]) % h  # (h, 5)
    ends = np.stack([np.arange(h), (np.arange(h) + 1) % h], axis=1)  # (h, 2)
    I = np.broadcast_to(ends[:, :, None], (h, 2, 5)).reshape(-1)
    J = np.broadcast_to(cand[:, None, :], (h, 2, 5)).reshape(-1)
    d2 = ((V[I] - V[J]) ** 2).sum(axis=1)
    m = int(np.argmax(d2))
    return math.sqrt(float(d2[m])), int(I[m]), int(J[m])


def _pruned_pairs(
    V: np.ndarray, c: np.ndarray, lb: float, nbk: ModuleType | None
) -> tuple[float, int, int]:
    """Diameter of a point set V by a pairwise search pruned with the bound ‖p−c‖ + ‖q−c‖.

    Returns (D, i, j), or (lb, −1, −1) when no pair is longer than lb. O(h²) at worst (nearly
    co-spherical sets), usually far less.
    """
    rad = np.sqrt(_sqdist(V, c))
    order = np.argsort(-rad, kind="stable")
    V, rad = np.ascontiguousarray(V[order]), rad[order]
    if nbk is not None:
        best, bi, bj = nbk._pruned_nb(V, rad, lb)
    else:
        best, bi, bj = lb, -1, -1
        step = max(1, 1_000_000 // max(len(V), 1))
        for s in range(0, len(V), step):
            if rad[s] + rad[0] <= best:
                break
            # partners q must satisfy rad_q > best − rad_p >= best − rad[s]
            m = int(np.searchsorted(-rad, -(best - rad[s]), side="right"))
            W = V[: max(m, 1)]
            blk = V[s : s + step]
            d2 = ((blk[:, None, :] - W[None, :, :]) ** 2).sum(axis=2)
            k = int(np.argmax(d2))
            i, j = divmod(k, W.shape[0])
            if math.sqrt(float(d2[i, j])) > best:
                best, bi, bj = math.sqrt(float(d2[i, j])), s + i, j
    if bi < 0:
        return float(best), -1, -1
    return float(best), int(order[bi]), int(order[bj])


def _diameter_of(Q: np.ndarray, nbk: ModuleType | None) -> tuple[float, int, int]:
    """Exact diameter of the candidate points Q (m, d), d ≤ 3; returns (D, i, j) into Q."""
    m, d = Q.shape
    if m <= _SMALL:
        return _pairwise_max(Q, nbk)
    if d == 1:
        i, j = int(np.argmin(Q[:, 0])), int(np.argmax(Q[:, 0]))
        return float(Q[j, 0] - Q[i, 0]), i, j
    from scipy.spatial import ConvexHull, QhullError

    mean = Q.mean(axis=0)
    try:
        hull = ConvexHull(Q)
    except (QhullError, ValueError):
        # degenerate: reduce to the affine hull (collinear / coplanar candidates)
        X = Q - mean
        _, s, Vt = np.linalg.svd(X, full_matrices=False)
        rank = int(np.sum(s > s[0] * 1e-10)) if s[0] > 0 else 0
        if rank == 0:
            return 0.0, 0, 0
        rank = min(rank, d - 1)
        _, i, j = _diameter_of(X @ Vt[:rank].T, nbk)
        return float(np.linalg.norm(Q[i] - Q[j])), i, j
    vid = hull.vertices
    V = Q[vid]
    if len(V) <= _SMALL:
        D, i, j = _pairwise_max(V, nbk)
    elif d == 2:
        D, i, j = _calipers(V)
    else:
        lb, i0, j0 = _pairwise_max(V[:: max(1, len(V) // _SMALL)], nbk)
        D, i, j = _pruned_pairs(V, mean, lb, nbk)
        if i < 0:
            step = max(1, len(V) // _SMALL)
            i, j = i0 * step, j0 * step
    return float(np.linalg.norm(Q[vid[i]] - Q[vid[j]])), int(vid[i]), int(vid[j])


_CAND_CAP = 4096  # candidates collected during the double-normal pass (more: one more pass)


def _lim(lb: float, r: float) -> float:
    """A pair at distance ≥ lb has both points at distance ≥ lb − r·(1 + slack) from c."""
    return max(lb - r * (1 + 1e-9) - 1e-12 * (lb + 1e-300), 0.0)


def _far_candidates(h: _Pruned, c: np.ndarray, lim0: float) -> np.ndarray | None:
    """The indices (ascending) of the points that may lie at distance ≥ lim0 from c — every
    point whose computed ‖p − c‖² ≥ lim0²(1 − 1e-12) is among them — from the MEB's first-round
    distances: ‖p − c1‖ ≥ ‖p − c‖ − ‖c − c1‖ (the triangle inequality, with margins for
    rounding). None (all points) when that would keep more than half of them."""
    N = h.D2.shape[0]
    scale = float(np.abs(c).max()) + lim0
    dc = float(np.sqrt(np.sum((c - h.c1) ** 2)))
    lo = lim0 * (1 - 1e-12) - dc * (1 + 1e-12) - 1e-12 * scale
    if not lo > 0.0:
        return None
    thr = lo * lo * (1 - 1e-12)
    if h.tau >= 0.0 and thr > h.tau * h.tau:  # within the points the MEB kept
        ids = h.ids[h.D2[h.ids] >= thr]
    else:
        ids = np.flatnonzero(h.D2 >= thr)
    return None if 2 * ids.size > N else ids


def _geometry(
    P: np.ndarray, want_diameter: bool, want_support: bool = True,
    core0: set[int] | None = None, *, nbk: ModuleType | None,
) -> CloudGeometry:
    """MEB and (if asked) diameter; ``want_support=False`` leaves ``support`` None (the
    certificates use the centre, radius and diameter only; the support costs an NNLS);
    ``core0``: the extreme points' indices if known. ``nbk``: the compiled passes
    (kernels("chebyshev"), decided once by the caller) or None, the numpy reference."""
    c, r, sup, core, hint = _meb(P, want_support, core0, nbk)
    if not want_diameter:
        return CloudGeometry(c, r, math.nan, sup)
    if len(P) == 1 or r == 0.0:  # one point, or all points equal
        return CloudGeometry(c, r, 0.0, sup)
    lb, i, _ = _pairwise_max(P[core], nbk)
    # one farthest-point ("double normal") pass from an endpoint q of the core's longest pair
    # raises the lower bound; the same pass collects the candidates for the core's bound. A
    # point p farther than lb from q has ‖p − c‖ ≥ lb − ‖q − c‖ ≥ lim0, so both may run over
    # any subset V holding every point at distance ≥ lim0 from c (_far_candidates)
    lim0 = _lim(lb, r)
    ids = None if hint is None else _far_candidates(hint, c, lim0)
    V = P if ids is None else P[ids]
    best, bi, cand, count = _far_select(V, P[core[i]], c, lim0 * lim0 * (1 - 1e-12), _CAND_CAP,
                                     nbk)
    lb = max(lb, math.sqrt(float(best.max())))
    lim = _lim(lb, r)
    if lim <= 0:
        Q = P
    elif count > _CAND_CAP:  # too many for the core's bound: select again with the better one
        Q = V[_select(V, c, lim * lim * (1 - 1e-12), nbk)]
    else:  # lim ≥ lim0: the candidates of lim are among those of lim0
        Q = V[cand]
        Q = Q[_sqdist(Q, c) >= lim * lim * (1 - 1e-12)]
    if Q.shape[0] < 2 or r <= 1e-8 * float(np.abs(P).max()):
        # a cloud at the scale of rounding (points within ulps of each other): the MEB radius
        # is then itself mostly rounding and the candidate filter's margins fail; all points
        Q = P
    D = _diameter_of(Q, nbk)[0]
    return CloudGeometry(c, r, max(D, lb), sup)


# ----------------------------------------------------------------------------- public API
def chebyshev_center(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Chebyshev centre ȳ and radius of a point cloud (paper §4.2, both modes).

    ȳ = argmin_y max_j ‖y − p_j‖ is the centre of the minimum enclosing ball, computed exactly
    (to rounding: every point lies within radius·(1 + 1e-12)) by a core-set iteration with
    Welzl's algorithm on the core set; O(N) per round, a handful of rounds.

    Parameters
    ----------
    points : (N, n) array, n ∈ {2, 3}, finite.

    Returns
    -------
    center : (n,) array
    radius : float
    """
    P = _check_points(points)
    g = _geometry(P, want_diameter=False, nbk=kernels("chebyshev"))
    return g.center, g.radius


def diameter(points: np.ndarray) -> float:
    """Exact diameter max_{i,j} ‖p_i − p_j‖ of a point cloud (paper eq. lip, D(z)), n ∈ {2, 3}.

    Computed over the convex-hull vertices of the points that can belong to a diametral pair
    (never an O(N²) pass over all points).
    """
    P = _check_points(points)
    return _geometry(P, want_diameter=True, nbk=kernels("chebyshev")).diameter


def cloud_geometry(points: np.ndarray) -> CloudGeometry:
    """Chebyshev centre, MEB radius, diameter and support of a point cloud in one go.

    Shares the passes over the points between :func:`chebyshev_center` and :func:`diameter`
    (the diameter's candidate filter reuses the MEB's last distance pass).
    """
    P = _check_points(points)
    return _geometry(P, want_diameter=True, nbk=kernels("chebyshev"))
