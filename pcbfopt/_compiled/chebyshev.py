"""The Chebyshev centre's passes over the N points, compiled with numba (private).

Each kernel must equal the numpy branch of the function of :mod:`pcbfopt.pcbf.chebyshev` that
calls it (tests/test_chebyshev.py runs both paths on the same clouds): ``_far_nb`` ↔ ``_far``,
``_select_nb`` ↔ ``_select``, ``_far_select_nb`` ↔ ``_far_select``, ``_extremes_nb`` ↔
``_extremes``, ``_meb_nb`` / ``_mtf_nb`` ↔ ``_meb`` / ``_welzl``, ``_pairwise_nb`` ↔
``_pairwise_max``, ``_pruned_nb`` ↔ ``_pruned_pairs``. Importing this module imports numba
(the caller catches the ImportError); the kernels compile on first call and are cached.
"""

from __future__ import annotations

import math

import numba as _numba
import numpy as np
from numba.extending import overload as _overload

# The passes take the points flat (P.reshape(-1) of a C-contiguous (N, n) array) and
# the centre as a tuple, whose length fixes n at compile time: the strides are then
# constants and the per-point work is straight-line code (40 % faster than (N, n) indexing
# with a run-time n).
from pcbfopt._compiled.tiny import ld_vec as _ld_vec
from pcbfopt._compiled.tiny import vsub as _vsub
from pcbfopt._compiled.vmath import fkey as _fkey
from pcbfopt._compiled.vmath import fkey_inv as _fkey_inv

# The passes are vectorised: their maxima are taken on order keys (pcbfopt._compiled.vmath.fkey;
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
