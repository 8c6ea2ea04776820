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
from typing import NamedTuple

import numpy as np

from ._optional import as_tuple as _tup
from ._optional import flat as _flat
from ._optional import numba_allowed
from .errors import ParameterError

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
        circumball is the MEB.
    """

    center: np.ndarray
    radius: float
    diameter: float
    support: np.ndarray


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


def _welzl(Q: np.ndarray, tol: float) -> tuple[np.ndarray, float]:
    """MEB (centre, r²) of the few points Q (shifted near the origin) by Welzl's algorithm."""
    if _use_numba:
        m, d = Q.shape
        c = np.zeros(d)
        r2 = _mtf_nb(np.ascontiguousarray(Q), np.arange(m), m, np.zeros(d + 1, dtype=np.int64),
                     0, tol, 0.1 * _REL, c)  # fmt: skip
        return c, r2
    L = [tuple(map(float, q)) for q in Q]
    c, r2 = _mtf(L, len(L), [], Q.shape[1], tol)
    return np.asarray(c), r2


def _shifted(P: np.ndarray, idx: list[int]) -> tuple[np.ndarray, np.ndarray, float]:
    """(o = P[idx[0]], Q = P[idx] − o (shifted for conditioning), Welzl's tolerance)."""
    o = P[idx[0]]
    Q = P[idx] - o
    return o, Q, (1e-15 * max(float(np.abs(Q).max()), 1e-300)) ** 2


def _ball_of_subset(P: np.ndarray, idx: list[int]) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Exact MEB of the points P[idx]: (centre, r², Q = P[idx] − P[idx[0]], tolerance)."""
    o, Q, tol = _shifted(P, idx)
    c, r2 = _welzl(Q, tol)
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


def _meb_of_subset(P: np.ndarray, idx: list[int]) -> tuple[np.ndarray, float, np.ndarray]:
    """Exact MEB of the points P[idx]; returns (centre, radius, support indices into P)."""
    center, r2, Q, tol = _ball_of_subset(P, idx)
    return center, math.sqrt(max(r2, 0.0)), _support(P, idx, center, r2, Q, tol)


# ----------------------------------------------------------------------------- passes over N
# Each pass over all N points is one fused loop when numba is installed (no temporaries, no
# BLAS threads: a threaded gemv on a busy 2-core machine was 50x slower than this loop), and the
# equivalent numpy expression otherwise; tests check both give the same results.
try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
    from numba.extending import overload as _overload

    # The passes take the points flat (P.reshape(-1) of a C-contiguous (N, n) array) and
    # the centre as a tuple, whose length fixes n at compile time: the strides are then
    # constants and the per-point work is straight-line code (40 % faster than (N, n) indexing
    # with a run-time n).
    from ._tiny import ld_vec as _ld_vec
    from ._tiny import vsub as _vsub
    from ._vmath import fkey as _fkey
    from ._vmath import fkey_inv as _fkey_inv

    # The passes are vectorised: their maxima are taken on order keys (pcbfopt._vmath.fkey;
    # LLVM vectorises an integer max reduction, not a float one or a branch), block by block of
    # _BLK points; a block that raises a maximum is remembered, and the index of the maximum is
    # found afterwards by a scalar scan of that block alone (the first point attaining it, as
    # the numpy path's argmax). The distances are computed without fused multiply-adds, so the
    # scan recomputes them bit for bit.
    _BLK = 256

    def _side_max(d, key, acc):  # noqa: ANN001, ANN202 - numba only (overloaded below)
        raise TypeError("numba only")

    @_overload(_side_max, inline="always")
    def _side_max_ov(d, key, acc):  # noqa: ANN001, ANN202
        # acc[2k] = max(acc[2k], key) if d[k] > 0, acc[2k + 1] if d[k] ≤ 0 (the 2n half-spaces
        # around the centre; 2n selects a point, against 2ⁿ + … for the orthants: n = 3 runs
        # 35 % faster)
        if d.count == 2:

            def impl2(d, key, acc):  # noqa: ANN001, ANN202
                return (
                    max(acc[0], key if d[0] > 0 else -1), max(acc[1], -1 if d[0] > 0 else key),
                    max(acc[2], key if d[1] > 0 else -1), max(acc[3], -1 if d[1] > 0 else key),
                )  # fmt: skip

            return impl2

        def impl3(d, key, acc):  # noqa: ANN001, ANN202
            return (
                max(acc[0], key if d[0] > 0 else -1), max(acc[1], -1 if d[0] > 0 else key),
                max(acc[2], key if d[1] > 0 else -1), max(acc[3], -1 if d[1] > 0 else key),
                max(acc[4], key if d[2] > 0 else -1), max(acc[5], -1 if d[2] > 0 else key),
            )  # fmt: skip

        return impl3

    def _no_side(c):  # noqa: ANN001, ANN202 - numba only (overloaded below)
        raise TypeError("numba only")

    @_overload(_no_side, inline="always")
    def _no_side_ov(c):  # noqa: ANN001, ANN202
        if c.count == 2:
            return lambda c: (-1, -1, -1, -1)
        return lambda c: (-1, -1, -1, -1, -1, -1)

    @_numba.njit(inline="always")
    def _sq_nb(d):  # noqa: ANN001, ANN202
        s = 0.0
        for k in range(len(d)):
            s += d[k] * d[k]
        return s

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _side_block(P, a, lo, hi, acc):  # noqa: ANN001, ANN202
        # per half-space around a, the largest key of ‖p − a‖² over the points lo..hi − 1
        V = P[lo * len(a) : hi * len(a)]  # a view: the loop runs from 0 (vectorised)
        for i in range(hi - lo):
            d = _vsub(_ld_vec(V, i, a), a)
            acc = _side_max(d, _fkey(_sq_nb(d)), acc)
        return acc

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _side_find(P, a, blk, best, bi):  # noqa: ANN001, ANN202
        # the first point of each half-space's remembered block attaining its maximum
        n = len(a)
        N = P.shape[0] // n
        for o in range(best.shape[0]):
            if best[o] < 0.0:
                continue
            k, pos = o // 2, o % 2 == 0
            for i in range(blk[o] * _BLK, min(N, (blk[o] + 1) * _BLK)):
                d = _vsub(_ld_vec(P, i, a), a)
                if (d[k] > 0) == pos and _sq_nb(d) == best[o]:
                    bi[o] = i
                    break

    @_numba.njit(inline="always")
    def _merge_sides(acc, b, best, blk):  # noqa: ANN001, ANN202
        # block b's maxima (keys; −1: none there) into the running maxima, remembering the block
        for o in range(best.shape[0]):
            if acc[o] >= 0:
                v = _fkey_inv(acc[o])
                if v > best[o]:
                    best[o] = v
                    blk[o] = b

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _side_block_d2(P, a, lo, hi, acc, D2):  # noqa: ANN001, ANN202
        # _side_block, storing each point's ‖p − a‖² into D2
        V = P[lo * len(a) : hi * len(a)]
        W = D2[lo:hi]
        for i in range(hi - lo):
            d = _vsub(_ld_vec(V, i, a), a)
            s = _sq_nb(d)
            W[i] = s
            acc = _side_max(d, _fkey(s), acc)
        return acc

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _far_d2_nb(P, c, D2):  # noqa: ANN001, ANN202
        # _far_nb, storing every point's squared distance from c into D2
        n = len(c)
        N = P.shape[0] // n
        best = np.full(2 * n, -1.0)
        bi = np.zeros(2 * n, dtype=np.int64)
        blk = np.zeros(2 * n, dtype=np.int64)
        for b in range(-(-N // _BLK)):
            _merge_sides(_side_block_d2(P, c, b * _BLK, min(N, (b + 1) * _BLK), _no_side(c),
                                        D2), b, best, blk)  # fmt: skip
        _side_find(P, c, blk, best, bi)
        return best, bi

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _far_nb(P, c):  # noqa: ANN001, ANN202
        return _far_d2_nb(P, c, np.empty(P.shape[0] // len(c)))  # the distances discarded

    def _kinit(v):  # noqa: ANN001, ANN202 - numba only: the keys of a point's coordinates
        raise TypeError("numba only")

    def _kext(kh, kl, v):  # noqa: ANN001, ANN202 - numba only: (max, min) of keys, by coordinate
        raise TypeError("numba only")

    @_overload(_kinit, inline="always")
    def _kinit_ov(v):  # noqa: ANN001, ANN202
        if v.count == 2:
            return lambda v: (_fkey(v[0]), _fkey(v[1]))
        return lambda v: (_fkey(v[0]), _fkey(v[1]), _fkey(v[2]))

    @_overload(_kext, inline="always")
    def _kext_ov(kh, kl, v):  # noqa: ANN001, ANN202
        if v.count == 2:

            def impl2(kh, kl, v):  # noqa: ANN001, ANN202
                k0, k1 = _fkey(v[0]), _fkey(v[1])
                return (max(kh[0], k0), max(kh[1], k1)), (min(kl[0], k0), min(kl[1], k1))

            return impl2

        def impl3(kh, kl, v):  # noqa: ANN001, ANN202
            k0, k1, k2 = _fkey(v[0]), _fkey(v[1]), _fkey(v[2])
            return (max(kh[0], k0), max(kh[1], k1), max(kh[2], k2)), (
                min(kl[0], k0), min(kl[1], k1), min(kl[2], k2))  # fmt: skip

        return impl3

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _extremes_nb(P, like):  # noqa: ANN001, ANN202
        # first indices of each coordinate's largest and smallest value, and whether every
        # coordinate is finite (from the same keys: ±inf and NaN of either sign have keys at
        # or beyond those of ±inf)
        n = len(like)
        N = P.shape[0] // n
        hi = np.full(n, _fkey(-np.inf))
        lo = np.full(n, _fkey(np.inf))
        bhi = np.zeros(n, dtype=np.int64)
        blo = np.zeros(n, dtype=np.int64)
        for b in range(-(-N // _BLK)):
            V = P[b * _BLK * n : min(N, (b + 1) * _BLK) * n]
            kh = _kinit(_ld_vec(V, 0, like))
            kl = kh
            for i in range(V.shape[0] // n):
                kh, kl = _kext(kh, kl, _ld_vec(V, i, like))
            for k in range(n):
                if kh[k] > hi[k]:
                    hi[k] = kh[k]
                    bhi[k] = b
                if kl[k] < lo[k]:
                    lo[k] = kl[k]
                    blo[k] = b
        ihi = np.zeros(n, dtype=np.int64)
        ilo = np.zeros(n, dtype=np.int64)
        for k in range(n):
            for i in range(bhi[k] * _BLK, min(N, (bhi[k] + 1) * _BLK)):
                if _fkey(P[i * n + k]) == hi[k]:
                    ihi[k] = i
                    break
            for i in range(blo[k] * _BLK, min(N, (blo[k] + 1) * _BLK)):
                if _fkey(P[i * n + k]) == lo[k]:
                    ilo[k] = i
                    break
        fin = True
        for k in range(n):
            fin = fin and hi[k] < _fkey(np.inf) and lo[k] > _fkey(-np.inf)
        return ihi, ilo, fin

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _select_nb(P, c, lim2):  # noqa: ANN001, ANN202
        n = len(c)
        N = P.shape[0] // n
        out = np.empty(N, dtype=np.int64)
        m = 0
        for i in range(N):
            if _sq_nb(_vsub(_ld_vec(P, i, c), c)) >= lim2:
                out[m] = i
                m += 1
        return out[:m]

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _count_block(P, c, lo, hi, lim2):  # noqa: ANN001, ANN202
        V = P[lo * len(c) : hi * len(c)]
        cnt = 0
        for i in range(hi - lo):
            cnt += 1 if _sq_nb(_vsub(_ld_vec(V, i, c), c)) >= lim2 else 0
        return cnt

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _far_select_nb(P, a, c, lim2, cap):  # noqa: ANN001, ANN202
        n = len(c)
        m = 2 * n
        N = P.shape[0] // n
        best = np.full(m, -1.0)
        bi = np.zeros(m, dtype=np.int64)
        blk = np.zeros(m, dtype=np.int64)
        out = np.empty(cap, dtype=np.int64)
        cnt = 0
        for b in range(-(-N // _BLK)):
            lo, hi = b * _BLK, min(N, (b + 1) * _BLK)
            _merge_sides(_side_block(P, a, lo, hi, _no_side(a)), b, best, blk)
            if _count_block(P, c, lo, hi, lim2) > 0:  # rare: the points near the sphere
                for i in range(lo, hi):
                    if _sq_nb(_vsub(_ld_vec(P, i, c), c)) >= lim2:
                        if cnt < cap:
                            out[cnt] = i
                        cnt += 1
        _side_find(P, a, blk, best, bi)
        return best, bi, out[: min(cnt, cap)], cnt

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _pairwise_nb(A):  # noqa: ANN001, ANN202
        # _pairwise_max(A) of a small set: the same squared distances (no fused multiply-adds),
        # the first maximum in row-major order (numpy's argmax of the full matrix)
        m, d = A.shape
        best, bi, bj = -1.0, 0, 0
        for i in range(m):
            for j in range(m):
                s = 0.0
                for e in range(d):
                    x = A[i, e] - A[j, e]
                    s += x * x
                if s > best:
                    best, bi, bj = s, i, j
        return best, bi, bj

    @_numba.njit(cache=True, nogil=True)
    def _pruned_nb(V, rad, lb):  # noqa: ANN001, ANN202
        # V sorted by rad = ‖v − c‖ descending; a pair (i, j) can beat `best` only if
        # rad[i] + rad[j] > best, so both loops stop at the first failing index.
        h = V.shape[0]
        n = V.shape[1]
        best = lb
        best2 = lb * lb
        bi = -1
        bj = -1
        for i in range(h):
            if rad[i] + rad[0] <= best:
                break
            for j in range(i + 1, h):
                if rad[i] + rad[j] <= best:
                    break
                s = 0.0
                for d in range(n):
                    x = V[i, d] - V[j, d]
                    s += x * x
                if s > best2:
                    best2 = s
                    best = np.sqrt(s)
                    bi = i
                    bj = j
        return best, bi, bj

    # ---- Welzl's algorithm (move-to-front) on a small subset, as _mtf/_circumball above
    @_numba.njit(cache=True)
    def _circum_nb(Q, B, nb, c):  # noqa: ANN001, ANN202
        # circumball of Q[B[:nb]] within their affine hull into c; r² or −1 if singular
        d = Q.shape[1]
        p0 = Q[B[0]]
        if nb == 1:
            c[:] = p0
            return 0.0
        k = nb - 1
        A = np.empty((k, k + 1))
        V = np.empty((k, d))
        for i in range(k):
            V[i] = Q[B[i + 1]] - p0
        for i in range(k):
            for j in range(k):
                s = 0.0
                for e in range(d):
                    s += V[i, e] * V[j, e]
                A[i, j] = s
        for i in range(k):
            A[i, k] = 0.5 * A[i, i]
        scale = 0.0
        for i in range(k):
            scale = max(scale, abs(A[i, i]))
        if scale == 0.0:
            return -1.0
        for col in range(k):  # Gaussian elimination, partial pivoting (as _solve_small)
            piv = col
            for rr in range(col + 1, k):
                if abs(A[rr, col]) > abs(A[piv, col]):
                    piv = rr
            if abs(A[piv, col]) <= 1e-14 * scale:
                return -1.0
            if piv != col:
                for e in range(k + 1):
                    A[col, e], A[piv, e] = A[piv, e], A[col, e]
            for rr in range(col + 1, k):
                f = A[rr, col] / A[col, col]
                if f != 0.0:
                    for e in range(col, k + 1):
                        A[rr, e] -= f * A[col, e]
        lam = np.empty(k)
        for rr in range(k - 1, -1, -1):
            s = A[rr, k]
            for e in range(rr + 1, k):
                s -= A[rr, e] * lam[e]
            lam[rr] = s / A[rr, rr]
        for e in range(d):
            s = p0[e]
            for i in range(k):
                s += lam[i] * V[i, e]
            c[e] = s
        r2 = 0.0
        for i in range(nb):
            s = 0.0
            for e in range(d):
                x = Q[B[i], e] - c[e]
                s += x * x
            r2 = max(r2, s)
        return r2

    @_numba.njit(cache=True)
    def _ball_nb(Q, B, nb, c):  # noqa: ANN001, ANN202
        # smallest ball with Q[B[:nb]] on its boundary (the circumball), or, when they are
        # affinely dependent, the smallest enclosing circumball of a subset (as _ball_of_few)
        if nb == 0:
            return -1.0
        r2 = _circum_nb(Q, B, nb, c)
        if r2 >= 0.0:
            return r2
        d = Q.shape[1]
        best = np.inf
        cb = np.empty(d)
        cs = np.empty(d)
        S = np.empty(nb, dtype=np.int64)
        for mask in range(1, (1 << nb) - 1):
            m = 0
            for i in range(nb):
                if mask & (1 << i):
                    S[m] = B[i]
                    m += 1
            q2 = _circum_nb(Q, S, m, cs)
            if q2 < 0.0 or q2 >= best:
                continue
            ok = True
            for i in range(nb):
                s = 0.0
                for e in range(d):
                    x = Q[B[i], e] - cs[e]
                    s += x * x
                if s > q2 * (1 + 1e-12) + 1e-300:
                    ok = False
                    break
            if ok:
                best = q2
                cb[:] = cs
        c[:] = cb
        return best

    @_numba.njit(cache=True)
    def _mtf_nb(Q, L, end, B, nb, tol, rel, c):  # noqa: ANN001, ANN202
        # MEB of Q[L[:end]] with Q[B[:nb]] on the boundary; L is reordered (move-to-front)
        d = Q.shape[1]
        r2 = _ball_nb(Q, B, nb, c)
        if nb == d + 1:
            return r2
        i = 0
        while i < end:
            p = L[i]
            s = 0.0
            for e in range(d):
                x = Q[p, e] - c[e]
                s += x * x
            if r2 < 0.0 or s > r2 * (1.0 + rel) + tol:
                B[nb] = p
                r2 = _mtf_nb(Q, L, i, B, nb + 1, tol, rel, c)
                for k in range(i, 0, -1):
                    L[k] = L[k - 1]
                L[0] = p
            i += 1
        return r2

    def _as_tup(v, like):  # noqa: ANN001, ANN202 - numba only: a (n,) array as an n-tuple
        raise TypeError("numba only")

    @_overload(_as_tup, inline="always")
    def _as_tup_ov(v, like):  # noqa: ANN001, ANN202
        if like.count == 2:
            return lambda v, like: (v[0], v[1])
        return lambda v, like: (v[0], v[1], v[2])

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _above_nb(D2, lim2):  # noqa: ANN001, ANN202
        # the indices i with D2[i] > lim2, ascending (compacted without a branch)
        out = np.empty(D2.shape[0], dtype=np.int64)
        m = 0
        for i in range(D2.shape[0]):
            out[m] = i
            m += 1 if D2[i] > lim2 else 0
        return out[:m]

    @_numba.njit(cache=True, nogil=True, error_model="numpy")
    def _meb_nb(P, like, core0, rounds, rel, eps, grow):  # noqa: ANN001, ANN202
        # the loop of _meb (its docstring) without a return to Python per round: the exact MEB of
        # the core by _mtf_nb, one farthest-point pass, the new farthest points appended in
        # index order. The first pass (around c1, r1) also stores D2 = ‖p − c1‖²; every later
        # pass runs over the points with ‖p − c1‖ > τ = r1 − ρ only, ρ = √(D1² − r1²), D1 the
        # largest distance from c1 (see _meb on why the others cannot be selected again);
        # grow > 0 (tests only) widens τ beyond what is safe, to exercise the final check
        n = len(like)
        N = P.shape[0] // n
        core = np.empty(core0.shape[0] + rounds * 2 * n, dtype=np.int64)
        k = core0.shape[0]
        core[:k] = core0
        c = np.zeros(n)
        c1 = np.zeros(n)
        D2 = np.empty(N)
        r = 0.0
        r2 = 0.0
        r_prev = -1.0
        tau = -1.0
        sub = False
        ids = np.empty(0, dtype=np.int64)
        Ps = P
        for it in range(rounds):
            b0 = core[0] * n
            Q = np.empty((k, n))
            scale = 0.0
            for i in range(k):
                for e in range(n):
                    Q[i, e] = P[core[i] * n + e] - P[b0 + e]
                    scale = max(scale, abs(Q[i, e]))
            tol = (1e-15 * max(scale, 1e-300)) ** 2
            cq = np.zeros(n)
            # nb = k − k, an int64 as from Python, not the literal 0: a literal makes numba
            # compile a second specialisation of the recursive kernel, which its cache cannot
            # link (a cached _meb_nb then crashed in a new process; numba issues 6061, 6713)
            r2 = _mtf_nb(Q, np.arange(k), k, np.zeros(n + 1, dtype=np.int64), k - k, tol,
                         0.1 * rel, cq)  # fmt: skip
            cmax = 0.0
            for e in range(n):
                c[e] = P[b0 + e] + cq[e]
                cmax = max(cmax, abs(c[e]))
            r = math.sqrt(max(r2, 0.0))
            thr = (r * (1 + rel) + 4 * eps * (cmax + r)) ** 2
            if it == 0:
                best, bi = _far_d2_nb(P, _as_tup(c, like), D2)
                c1[:] = c
                D1 = math.sqrt(max(max(best[0], best[1]), 0.0))
                tau = r - math.sqrt(max(D1 * D1 - r * r, 0.0)) - 1e-9 * D1 + grow
                if tau > 0.0:
                    ids = _above_nb(D2, tau * tau)
                    sub = ids.shape[0] <= N // 2
                    if sub:
                        Ps = P.reshape((N, n))[ids].ravel()
            else:
                best, bi = _far_nb(Ps, _as_tup(c, like))
                if sub:
                    for o in range(best.shape[0]):
                        bi[o] = ids[bi[o]] if best[o] >= 0.0 else 0
            new = np.empty(best.shape[0], dtype=np.int64)
            m = 0
            for o in range(best.shape[0]):
                j = bi[o]
                if not best[o] > thr:
                    continue
                dup = False
                for i in range(k):
                    dup = dup or core[i] == j
                for i in range(m):
                    dup = dup or new[i] == j
                if not dup:
                    new[m] = j
                    m += 1
            if m == 0 and sub:
                # the points left out lie within τ of c1, so within τ + ‖c − c1‖ of c: inside
                # the ball when that is below r (with margins for rounding); otherwise (never
                # seen) one more round over all points, at the same centre
                dc = 0.0
                for e in range(n):
                    dc += (c[e] - c1[e]) * (c[e] - c1[e])
                if (tau + math.sqrt(dc)) * (1 + 1e-12) + 4 * eps * (cmax + r) <= r:
                    break
                sub = False
                Ps = P
                continue
            if m == 0 or r <= r_prev:  # all inside (or no growth: the rounding floor)
                break
            r_prev = r
            new = np.sort(new[:m])
            core[k : k + m] = new
            k += m
        if not sub:
            tau = -1.0
            ids = ids[:0]
        return c, r, r2, core[:k].copy(), c1, D2, tau, ids

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba absent
    _HAVE_NUMBA = False

# the fused loops are used when numba is importable unless PCBFOPT_NO_NUMBA=1 (as the observer);
# tests switch this flag to check the numpy path gives the same results
_use_numba = _HAVE_NUMBA and numba_allowed()


def _sqdist(P: np.ndarray, c: np.ndarray) -> np.ndarray:
    X = P - c
    return np.einsum("ij,ij->i", X, X)


def _far(P: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In each of the 2n half-spaces around c ({(p − c)_k > 0} at 2k, {(p − c)_k ≤ 0} at
    2k + 1), the largest squared distance from c and its first index.

    Returns (d2 (2n,), index (2n,)); an empty half-space has d2 = −1.
    """
    if _use_numba:
        return _far_nb(_flat(P), _tup(c))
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


def _extremes(P: np.ndarray) -> set[int]:
    """Indices of the points with the smallest and largest value of each coordinate."""
    if _use_numba:
        ihi, ilo, _ = _extremes_nb(_flat(P), (0.0,) * P.shape[1])
    else:
        ihi, ilo = np.argmax(P, axis=0), np.argmin(P, axis=0)
    return set(ihi.tolist()) | set(ilo.tolist())


def extremes_and_finite(P: np.ndarray) -> tuple[set[int], bool]:
    """(:func:`_extremes`, whether every coordinate of P is finite) in one pass (numba path;
    the certificates' check of the cloud and the MEB's first core). The extremes are valid
    only when P is finite."""
    if _use_numba:
        ihi, ilo, fin = _extremes_nb(_flat(P), (0.0,) * P.shape[1])
        return set(ihi.tolist()) | set(ilo.tolist()), bool(fin)
    fin = bool(np.all(np.isfinite(P)))
    return (_extremes(P) if fin else set()), fin


def _select(P: np.ndarray, c: np.ndarray, lim2: float) -> np.ndarray:
    """Indices of the points at squared distance >= lim2 from c."""
    if _use_numba:
        return _select_nb(_flat(P), _tup(c), lim2)
    return np.flatnonzero(_sqdist(P, c) >= lim2)


def _far_select(
    P: np.ndarray, a: np.ndarray, c: np.ndarray, lim2: float, cap: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`_far` around a, and in the same pass the indices of the points at squared
    distance ≥ lim2 from c: (d2, index, candidates (at most cap), their full count)."""
    if _use_numba:
        best, bi, cand, cnt = _far_select_nb(_flat(P), _tup(a), _tup(c), lim2, cap)
        return best, bi, cand, int(cnt)
    best, bi = _far(P, a)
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
    P: np.ndarray, want_support: bool = True, core0: set[int] | None = None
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
    core = sorted(_extremes(P) if core0 is None else core0)
    if _use_numba:
        c, r, r2, cr, c1, D2, tau, ids = _meb_nb(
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
        best, bi = _far(P, c)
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
def _pairwise_max(A: np.ndarray, B: np.ndarray | None = None) -> tuple[float, int, int]:
    """max ‖a − b‖ over A × B (B = A if None), blocked; returns (D, i, j)."""
    if B is None:
        if _use_numba and len(A) <= 256:  # the core, small candidate sets: no temporaries
            best, i, j = _pairwise_nb(np.ascontiguousarray(A, dtype=np.float64))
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
    return math.sqrt(best), bi, bj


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


def _pruned_pairs(V: np.ndarray, c: np.ndarray, lb: float) -> tuple[float, int, int]:
    """Diameter of a point set V by a pairwise search pruned with the bound ‖p−c‖ + ‖q−c‖.

    Returns (D, i, j), or (lb, −1, −1) when no pair is longer than lb. O(h²) at worst (nearly
    co-spherical sets), usually far less.
    """
    rad = np.sqrt(_sqdist(V, c))
    order = np.argsort(-rad, kind="stable")
    V, rad = np.ascontiguousarray(V[order]), rad[order]
    if _use_numba:
        best, bi, bj = _pruned_nb(V, rad, lb)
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


def _diameter_of(Q: np.ndarray) -> tuple[float, int, int]:
    """Exact diameter of the candidate points Q (m, d), d ≤ 3; returns (D, i, j) into Q."""
    m, d = Q.shape
    if m <= _SMALL:
        return _pairwise_max(Q)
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
        _, i, j = _diameter_of(X @ Vt[:rank].T)
        return float(np.linalg.norm(Q[i] - Q[j])), i, j
    vid = hull.vertices
    V = Q[vid]
    if len(V) <= _SMALL:
        D, i, j = _pairwise_max(V)
    elif d == 2:
        D, i, j = _calipers(V)
    else:
        lb, i0, j0 = _pairwise_max(V[:: max(1, len(V) // _SMALL)])
        D, i, j = _pruned_pairs(V, mean, lb)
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
    P: np.ndarray, want_diameter: bool, want_support: bool = True, core0: set[int] | None = None
) -> CloudGeometry:
    """MEB and (if asked) diameter; ``want_support=False`` leaves ``support`` None (the
    certificates use the centre, radius and diameter only; the support costs an NNLS);
    ``core0``: the extreme points' indices if known."""
    c, r, sup, core, hint = _meb(P, want_support, core0)
    if not want_diameter:
        return CloudGeometry(c, r, math.nan, sup)
    if len(P) == 1 or r == 0.0:  # one point, or all points equal
        return CloudGeometry(c, r, 0.0, sup)
    lb, i, _ = _pairwise_max(P[core])
    # one farthest-point ("double normal") pass from an endpoint q of the core's longest pair
    # raises the lower bound; the same pass collects the candidates for the core's bound. A
    # point p farther than lb from q has ‖p − c‖ ≥ lb − ‖q − c‖ ≥ lim0, so both may run over
    # any subset V holding every point at distance ≥ lim0 from c (_far_candidates)
    lim0 = _lim(lb, r)
    ids = None if hint is None else _far_candidates(hint, c, lim0)
    V = P if ids is None else P[ids]
    best, bi, cand, count = _far_select(V, P[core[i]], c, lim0 * lim0 * (1 - 1e-12), _CAND_CAP)
    lb = max(lb, math.sqrt(float(best.max())))
    lim = _lim(lb, r)
    if lim <= 0:
        Q = P
    elif count > _CAND_CAP:  # too many for the core's bound: select again with the better one
        Q = V[_select(V, c, lim * lim * (1 - 1e-12))]
    else:  # lim ≥ lim0: the candidates of lim are among those of lim0
        Q = V[cand]
        Q = Q[_sqdist(Q, c) >= lim * lim * (1 - 1e-12)]
    D, i, j = _diameter_of(Q)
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
    g = _geometry(P, want_diameter=False)
    return g.center, g.radius


def diameter(points: np.ndarray) -> float:
    """Exact diameter max_{i,j} ‖p_i − p_j‖ of a point cloud (paper eq. lip, D(z)), n ∈ {2, 3}.

    Computed over the convex-hull vertices of the points that can belong to a diametral pair
    (never an O(N²) pass over all points).
    """
    P = _check_points(points)
    return _geometry(P, want_diameter=True).diameter


def cloud_geometry(points: np.ndarray) -> CloudGeometry:
    """Chebyshev centre, MEB radius, diameter and support of a point cloud in one go.

    Shares the passes over the points between :func:`chebyshev_center` and :func:`diameter`
    (the diameter's candidate filter reuses the MEB's last distance pass).
    """
    P = _check_points(points)
    return _geometry(P, want_diameter=True)
