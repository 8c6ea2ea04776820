"""The certificates' fused passes over the particles (optional, numba; imported only with it).

:func:`pcbfopt.pcbf.fused._stats_numpy` is the reference; :func:`cloud_pass` computes the same
quantities in one pass over memory: chunks of :data:`pcbfopt._compiled.observer.CHUNK` particles
(threaded from :data:`pcbfopt._compiled.observer.PARALLEL_MIN_N` particles on), in loops that LLVM
vectorises, with the exp of :mod:`pcbfopt._compiled.vmath`. Per chunk: the maxima of the eleven
exponent
families below, max/min of ℓ_j(ȳ), the support size and finiteness flags; Σ_j exp(e_j − k) for
each family and Σ exp(2(v_j − k)) for Σ w♯²; (mode sound) the curvature norms max ‖M_j‖,
max ‖M_j − M_j1‖; and v_j itself, stored (z♯'s weights are then exp(v_j − lse) each: the
Lemma-2 path does not stream a, M, c again). For n = 3 each chunk's a, M, x are first copied
into structure-of-arrays buffers (:func:`pcbfopt._compiled.tiny.soa3`): LLVM vectorises loads of
stride 9 poorly (the pass ran 3.2 ms against 2.5 ms with the copies, at N = 1e5).

The shift k of the sums: chunk 0 is swept twice (its maxima, then its sums at them), and its
maxima are the shift of every other chunk, which is then swept once (maxima and sums together).
The shift is a value some particle attains, so no family's sum loses its largest terms to
underflow; a chunk where a term overflowed (a sum is not finite) is swept again, for its maxima
and then its sums at them. The chunks are combined exactly:
Σ_ch s_ch e^{k_ch − max k}. (A log-sum-exp is the same at every shift up to rounding; the
shift only keeps the terms in range.) When chunk 0 shows that the kernel factors are moderate
(γ_ν within e^50 of the weighted maxima), the eight kernel families are summed as products
exp(lw − k)·exp(g_ν − h_ν), G_joint = G_x G_r G_t: 6 exponentials a particle instead of 11
(:func:`_sums_product`).

Families, per particle j with log-weight lw = log w_j, ℓ(y) = c_j − ½(y − a_j)ᵀM_j(y − a_j),
v = lw + ℓ_j(y0) (the unnormalised log w♯_j at z♯(y0)) and g_ν = log γ_ν(θ_j):
0 lw; 1 lw + ℓ_j(ȳ) (paper mode: −½(ȳ − x̂_j)ᵀΔ⁻¹(ȳ − x̂_j)); 2 v; 3–6 lw + g_x, g_r, g_t,
g_joint (log S_ν(z)); 7–10 v + g_x, g_r, g_t, g_joint (log S_ν(z♯(y0))). Particles with w_j = 0
(lw = −inf) drop out of every family.

With ``grad`` (:func:`cloud_pass`; the step program's b♯(y0) and ∇b♯(y0), method.md §5) the sums'
loop also stores, per particle, the weights of families 2, 7–10 (E_v and its products with the
kernel factors, which it computes anyway) in a chunk buffer, and a short loop of its own over
the chunk (in the cache) accumulates Σ_j weight·(m_j − m_ref), m_j = M_j (y0 − a_j), for the
five: the gradients of the bound terms are differences of their weighted means. Inside the sums'
loop the 10–15 extra accumulators cost it 1.5× (register spills; on AVX2 that loop is scalar),
this way 1.05–1.08× per chunk. The flag is a type (the empty tuple or not, :func:`_wstore`),
so without it the pass compiles to the code it was.

The curvature norms are the spectral norms of 2×2 / 3×3 symmetric matrices (closed forms, with
acos/cos for n = 3). A vectorised loop takes the maximum of a cheap upper bound
(:func:`pcbfopt._compiled.tiny.sym_norm_bound`, exact for n = 2) on order keys (:func:`_vmath.fkey`:
an integer max reduction, which LLVM vectorises; it does not vectorise a float one, nor an
integer one beside the float sums, so the light loops are separate); for n = 3 the exact norm
is then computed only where a particle's bound exceeds the running maximum, which leaves the
exact maximum unchanged and skips most of them.
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np
from numba.extending import overload

from pcbfopt._compiled import JitOptions
from pcbfopt._compiled import observer as _kernels
from pcbfopt._compiled.observer import _chunks, _threaded
from pcbfopt._compiled.tiny import (
    ld_mat,
    ld_vec,
    msub,
    mv,
    quad,
    soa3,
    sq_norm,
    sym_norm,
    sym_norm_bound,
    vaxpy,
    vexp,
    vsub,
)  # fmt: skip
from pcbfopt._compiled.vmath import fkey, fkey_inv
from pcbfopt._optional import as_tuple as _tup
from pcbfopt._optional import flat as _flat

__all__ = [
    "FAMILIES", "cloud_pass", "copies_kernel_sums", "sharp_weights", "sharp_weights_from_v",
    "log_kernel_sums",
]  # fmt: skip

FAMILIES = 11
"""Number of exponent families of :func:`cloud_pass` (see the module docstring)."""

_JIT = _kernels._JIT
_JIT_SUM: JitOptions = {**_JIT, "fastmath": {"contract", "reassoc"}}


@_nb.njit(inline="always")
def _exponents(j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0):
    """(lw, ℓ_j(ȳ) [paper: the Δ form], ℓ_j(y0), g_x, g_r, g_t) of particle j."""
    lw = logw[j]
    av = ld_vec(a, j, xs)
    Mj = ld_mat(M, j, Dinv)
    cj = c[j]
    if paper:
        lb = -0.5 * quad(Dinv, vsub(ybar, ld_vec(xh, j, xs)))
    else:
        lb = cj - 0.5 * quad(Mj, vsub(ybar, av))
    l0 = cj - 0.5 * quad(Mj, vsub(y0, av))
    gx = sq_norm(vsub(ld_vec(x, j, xs), xs)) * cx
    dr = r[j] - rs
    dt = t[j] - ts
    return lw, lb, l0, gx, dr * dr * cr, dt * dt * ct


def _wstore(gf, W, j, w):  # pragma: no cover - overloaded below, numba only
    raise TypeError("_wstore runs only inside numba-compiled code")


@overload(_wstore, inline="always")
def _wstore_ov(gf, W, j, w):
    """W[:, j] = the weights w of the five gradient families of particle j (families 2, 7–10:
    z♯ and its x, r, t, joint kernel products), or nothing when ``gf`` is the empty tuple: the
    flag is a type, so the pass without a gradient is compiled without these stores."""
    if len(gf) == 0:
        return lambda gf, W, j, w: None

    def impl(gf, W, j, w):
        W[0, j] = w[0]
        W[1, j] = w[1]
        W[2, j] = w[2]
        W[3, j] = w[3]
        W[4, j] = w[4]

    return impl


def _wbuf(gf, m):  # pragma: no cover - overloaded below, numba only
    raise TypeError("_wbuf runs only inside numba-compiled code")


@overload(_wbuf, inline="always")
def _wbuf_ov(gf, m):
    """The chunk's (5, m) buffer of gradient weights ((5, 0) without a gradient)."""
    if len(gf) == 0:
        return lambda gf, m: np.empty((5, 0))
    return lambda gf, m: np.empty((5, m))


def _gloop(gf, W, a, M, Dinv, xs, y0, mref):  # pragma: no cover - overloaded below
    raise TypeError("_gloop runs only inside numba-compiled code")


@overload(_gloop, inline="always")
def _gloop_ov(gf, W, a, M, Dinv, xs, y0, mref):
    """The five gradient sums Σ_j W[f, j] (m_j − m_ref), m_j = M_j (y0 − a_j) = −∇ℓ_j(y0), over
    the chunk (zeros without a gradient). A loop of its own after the sums' loop (the chunk is
    in the cache): in that loop, ten or fifteen more accumulators beside the sums' cost 1.5× its
    time (register spills), here they are a few multiply-adds a particle."""
    if len(gf) == 0:
        return lambda gf, W, a, M, Dinv, xs, y0, mref: _gzero(y0)

    def impl(gf, W, a, M, Dinv, xs, y0, mref):
        g0 = g1 = g2 = g3 = g4 = _vzero(y0)
        for j in range(W.shape[1]):
            dm = vsub(mv(ld_mat(M, j, Dinv), vsub(y0, ld_vec(a, j, xs))), mref)
            g0 = vaxpy(W[0, j], dm, g0)
            g1 = vaxpy(W[1, j], dm, g1)
            g2 = vaxpy(W[2, j], dm, g2)
            g3 = vaxpy(W[3, j], dm, g3)
            g4 = vaxpy(W[4, j], dm, g4)
        return (g0, g1, g2, g3, g4)

    return impl


def _vzero(like):  # pragma: no cover - overloaded below, numba only
    raise TypeError("_vzero runs only inside numba-compiled code")


@overload(_vzero, inline="always")
def _vzero_ov(like):
    """The zero n-vector (n from the length of ``like``)."""
    if len(like) == 2:
        return lambda like: (0.0, 0.0)
    return lambda like: (0.0, 0.0, 0.0)


@_nb.njit(inline="always")
def _gzero(like):
    z = _vzero(like)
    return (z, z, z, z, z)


# One pass over memory. Chunk 0 is swept twice: its maxima, then its sums relative to them.
# Every other chunk is swept once, for its sums relative to chunk 0's maxima k (values that
# particles attain, so no family's sum loses its largest terms to underflow), with a light loop
# for ℓ(ȳ)'s max/min; a chunk where a term overflowed or is not finite is swept again, for its
# maxima (and flags) and then its sums at them. (Mode sound) the curvature norms after. The
# chunks are combined exactly afterwards: Σ_ch s_ch e^{k_ch − max k}, k_ch the shift a chunk's
# sums were taken at. Row layout of ``out`` (one row per chunk):
_MAX, _LB, _CNT, _NRM, _SUM, _SHIFT, _GRAD = 0, 11, 13, 16, 19, 31, 42  # maxima | lb max/
_ROW = 57  # min | cnt, bad, dead_bad | mn, md, bad | 11 sums, Σ e^{2(v − k)} | 11 shifts |
# the 5 gradient sums Σ_j E_f,j (m_j − m_ref), f = families 2, 7, 8, 9, 10, 3 columns each
_GFAM = (2, 7, 8, 9, 10)
_GFAM_IDX = np.array(_GFAM)


@_nb.njit(inline="always")
def _fam(lw, lb, l0, gx, gr, gt):
    """The eleven exponents (module docstring) of one particle."""
    gj = gx + gr + gt
    v = lw + l0
    return (lw, lw + lb, v, lw + gx, lw + gr, lw + gt, lw + gj, v + gx, v + gr, v + gt, v + gj)


@_nb.njit(inline="always")
def _vmax(e, m):
    # select-form maxima (vectorised); a NaN of a dead particle never wins
    return (
        e[0] if e[0] > m[0] else m[0], e[1] if e[1] > m[1] else m[1],
        e[2] if e[2] > m[2] else m[2], e[3] if e[3] > m[3] else m[3],
        e[4] if e[4] > m[4] else m[4], e[5] if e[5] > m[5] else m[5],
        e[6] if e[6] > m[6] else m[6], e[7] if e[7] > m[7] else m[7],
        e[8] if e[8] > m[8] else m[8], e[9] if e[9] > m[9] else m[9],
        e[10] if e[10] > m[10] else m[10],
    )  # fmt: skip


@_nb.njit(inline="always")
def _vsum(e, k, s):
    # Σ exp(e − k) per family; a particle with w = 0 has every exponent −inf, so vexp gives 0
    # (the maxima sent the belief to the reference path if any of its terms was NaN or +inf)
    return (
        s[0] + vexp(e[0] - k[0]), s[1] + vexp(e[1] - k[1]), s[2] + vexp(e[2] - k[2]),
        s[3] + vexp(e[3] - k[3]), s[4] + vexp(e[4] - k[4]), s[5] + vexp(e[5] - k[5]),
        s[6] + vexp(e[6] - k[6]), s[7] + vexp(e[7] - k[7]), s[8] + vexp(e[8] - k[8]),
        s[9] + vexp(e[9] - k[9]), s[10] + vexp(e[10] - k[10]),
    )  # fmt: skip


@_nb.njit(inline="always")
def _sq(v, k2):
    e2 = vexp(v - k2)
    e2 = e2 if v - k2 > -350.0 else 0.0  # e2² would be subnormal (a microcode assist)
    return e2 * e2


_NEG = (-np.inf,) * FAMILIES
_ZERO = (0.0,) * FAMILIES


@_nb.njit(inline="always")
def _store_grad(o, G):
    for f in range(5):
        g = G[f]
        for i in range(len(g)):
            o[_GRAD + 3 * f + i] = g[i]


@_nb.njit(**_JIT_SUM)  # not inlined: numba 0.68's inliner lost stores of such functions
# inlined at several call sites, so the chunk-level functions are plain calls
def _store_chunk(o, m, lbmax, lbmin, cnt, bad, dead_bad, s, sq, k, G):
    for q in range(FAMILIES):
        o[_MAX + q] = m[q]
        o[_SUM + q] = s[q]
        o[_SHIFT + q] = k[q]
    _store_grad(o, G)
    o[_LB], o[_LB + 1] = lbmax, lbmin
    o[_CNT], o[_CNT + 1], o[_CNT + 2] = float(cnt), float(bad), float(dead_bad)
    o[_SUM + FAMILIES] = sq


@_nb.njit(**_JIT_SUM)  # a call per chunk; see _store_chunk
def _chunk_max(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
               y0, o, vo):  # fmt: skip
    # maxima, ℓ(ȳ) max/min, support size, finiteness flags; vo ← v = log w + ℓ(y0) (−inf where
    # w = 0)
    m = _NEG
    lbmax = -np.inf
    lbmin = np.inf
    cnt = 0
    bad = 0
    dead_bad = 0
    for j in range(logw.shape[0]):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        e = _fam(lw, lb, l0, gx, gr, gt)
        m = _vmax(e, m)
        alive = lw > -np.inf
        vo[j] = lw + l0 if alive else -np.inf
        u = lb if alive else -np.inf
        lbmax = u if u > lbmax else lbmax
        u = lb if alive else np.inf
        lbmin = u if u < lbmin else lbmin
        cnt += 1 if alive else 0
        tot = lb + l0 + gx + gr + gt
        # tot − tot ≠ 0 iff tot is ±inf or NaN: bad (w > 0) or dead_bad (w = 0, whose NaN would
        # reach the sums)
        fin = tot - tot == 0.0
        bad += 0 if fin or not alive else 1
        dead_bad += 0 if fin or alive else 1
    _store_chunk(o, m, lbmax, lbmin, cnt, bad, dead_bad, _ZERO, 0.0, _ZERO, _gzero(ybar))



_FLUSH = -340.0  # a factor of a product below e^−340 is 0: no product is ever subnormal
_BOUND = 50.0  # the product form's margins (see _pass_py)


@_nb.njit(inline="always")
def _sums_direct(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
                 y0, k, gf, W):  # fmt: skip
    # Σ exp(e_f − k_f) per family (11 exponentials a particle), Σ exp(2(v − k_2)), the support
    # size and chk = Σ (f − f) over every particle's terms (0 iff all are finite); with gf, the
    # weights exp(e_f − k_f) of families 2, 7–10 stored in W (_wstore)
    s = _ZERO
    sq = 0.0
    cnt = 0.0
    chk = 0.0
    for j in range(logw.shape[0]):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        e = _fam(lw, lb, l0, gx, gr, gt)
        x2, x7, x8 = vexp(e[2] - k[2]), vexp(e[7] - k[7]), vexp(e[8] - k[8])
        x9, x10 = vexp(e[9] - k[9]), vexp(e[10] - k[10])
        s = (
            s[0] + vexp(e[0] - k[0]), s[1] + vexp(e[1] - k[1]), s[2] + x2,
            s[3] + vexp(e[3] - k[3]), s[4] + vexp(e[4] - k[4]), s[5] + vexp(e[5] - k[5]),
            s[6] + vexp(e[6] - k[6]), s[7] + x7, s[8] + x8, s[9] + x9, s[10] + x10,
        )  # fmt: skip
        _wstore(gf, W, j, (x2, x7, x8, x9, x10))
        sq += _sq(e[2], k[2])
        cnt += 1.0 if lw > -np.inf else 0.0
        tot = lb + l0 + gx + gr + gt
        chk += tot - tot
    return s, sq, cnt, chk


@_nb.njit(inline="always")
def _fexp(e):
    return vexp(e) if e > _FLUSH else 0.0


@_nb.njit(inline="always")
def _sums_product(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct,
                  ybar, y0, k, h, gf, W):  # fmt: skip
    # The same sums with 6 exponentials a particle instead of 11: the kernel families as
    # products E·G, E = exp(lw − k_0) or exp(v − k_2), G = exp(g_ν − h_ν) (ν = x, r, t, joint),
    # i.e. at the shifts k_0 + h_ν, k_2 + h_ν (_pass_py checks that they are within _BOUND of
    # the families' attained maxima and that G ≤ e^_BOUND; the caller that E ≤ e^_BOUND);
    # with gf the weights of families 2, 7–10 at the same shifts stored in W (_wstore).
    s = _ZERO
    sq = 0.0
    cnt = 0.0
    chk = 0.0
    hx, hr, ht, hj = h
    for j in range(logw.shape[0]):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        gj = gx + gr + gt
        v = lw + l0
        Ew = _fexp(lw - k[0])
        Ev = _fexp(v - k[2])
        Gx = _fexp(gx - hx)
        Gr = _fexp(gr - hr)
        Gt = _fexp(gt - ht)
        # G_joint = G_x G_r G_t (h_joint = h_x + h_r + h_t): one exponential fewer; 0 below
        # e^_FLUSH, as the others (a product of three factors could be subnormal)
        ej = (gx - hx) + (gr - hr) + (gt - ht)
        Gj = Gx * Gr * Gt if ej > _FLUSH else 0.0
        s = (
            s[0] + Ew, s[1] + vexp(lw + lb - k[1]), s[2] + Ev, s[3] + Ew * Gx, s[4] + Ew * Gr,
            s[5] + Ew * Gt, s[6] + Ew * Gj, s[7] + Ev * Gx, s[8] + Ev * Gr, s[9] + Ev * Gt,
            s[10] + Ev * Gj,
        )  # fmt: skip
        _wstore(gf, W, j, (Ev, Ev * Gx, Ev * Gr, Ev * Gt, Ev * Gj))
        sq += Ev * Ev
        cnt += 1.0 if lw > -np.inf else 0.0
        tot = lb + l0 + gj
        chk += tot - tot
    return s, sq, cnt, chk


@_nb.njit(**_JIT_SUM)  # a call per chunk; see _store_chunk
def _chunk_one(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
               y0, k, h, prod, o, vo, gf, mref):  # fmt: skip
    # One sweep of the sums at shifts k (prod: the product form at k_0 + h, k_2 + h), then a
    # light loop for ℓ(ȳ)'s max/min and vo ← v = log w + ℓ(y0) (a max or a store in the sums'
    # loop keeps LLVM from vectorising it; here the chunk is in the cache, and the sharp
    # weights need not stream the belief again). False when the chunk must be swept again
    # (_chunk_max, _chunk_sums): a sum is not finite (a term overflowed), some term of a
    # particle is ±inf or NaN (chk ≠ 0; the flags are _chunk_max's), or (prod) an E factor may
    # exceed e^_BOUND.
    W = _wbuf(gf, logw.shape[0])
    if prod:
        s, sq, cnt, chk = _sums_product(logw, a, M, c, xh, Dinv, paper, x, r, t, xs,
                                        rs, ts, cx, cr, ct, ybar, y0, k, h, gf, W)  # fmt: skip
        kk = (k[0], k[1], k[2], k[0] + h[0], k[0] + h[1], k[0] + h[2], k[0] + h[3],
              k[2] + h[0], k[2] + h[1], k[2] + h[2], k[2] + h[3])  # fmt: skip
    else:
        s, sq, cnt, chk = _sums_direct(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs,
                                       ts, cx, cr, ct, ybar, y0, k, gf, W)  # fmt: skip
        kk = k
    G = _gloop(gf, W, a, M, Dinv, xs, y0, mref)
    kmax = fkey(-np.inf)  # order keys (_vmath.fkey): a float max or min keeps a loop scalar
    kmin = fkey(np.inf)
    for j in range(logw.shape[0]):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        alive = lw > -np.inf  # w = 0 (or a NaN weight): never the max or the min
        kmax = max(kmax, fkey(lb if alive else -np.inf))
        kmin = min(kmin, fkey(lb if alive else np.inf))
        vo[j] = lw + l0 if alive else -np.inf
    _store_chunk(o, _NEG, fkey_inv(kmax), fkey_inv(kmin), cnt, 0.0, 0.0, s, sq, kk, G)
    tot = chk
    for f in range(FAMILIES + 1):
        tot += s[f] if f < FAMILIES else sq
    big = math.exp(_BOUND)
    return tot - tot == 0.0 and not (prod and (s[0] > big or s[2] > big))


@_nb.njit(**_JIT_SUM)  # a call per chunk; see _store_chunk
def _chunk_sums(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
                y0, o, gf, mref):  # fmt: skip
    # the sums of the chunk relative to its own maxima (row o's maxima columns)
    k = (
        _shift(o[0]), _shift(o[1]), _shift(o[2]), _shift(o[3]), _shift(o[4]), _shift(o[5]),
        _shift(o[6]), _shift(o[7]), _shift(o[8]), _shift(o[9]), _shift(o[10]),
    )  # fmt: skip
    W = _wbuf(gf, logw.shape[0])
    s, sq, _, _ = _sums_direct(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr,
                               ct, ybar, y0, k, gf, W)  # fmt: skip
    _store_grad(o, _gloop(gf, W, a, M, Dinv, xs, y0, mref))
    for f in range(FAMILIES):
        o[_SUM + f] = s[f]
        o[_SHIFT + f] = o[_MAX + f]  # −inf for an empty family (its sum is 0)
    o[_SUM + FAMILIES] = sq


@_nb.njit(**_JIT_SUM)  # a call per chunk; see _store_chunk
def _chunk_norms(logw, M, R, like, o):
    # max ‖M_j‖ and max ‖M_j − M_j1‖ over the support. One vectorised loop of the bounds
    # (sym_norm_bound, exact for n = 2) with their maxima taken on order keys (_vmath.fkey:
    # LLVM vectorises an integer max reduction but not a float one; a float max kept this loop
    # scalar: 1.0 against 0.2 ms at N = 1e5, n = 2). n = 3: the exact norms after, starting
    # from the particle of the largest bound and computed only where a particle's bound exceeds
    # the running maximum.
    m = logw.shape[0]
    three = len(like) == 9
    ia = fkey(0.0)
    idd = fkey(0.0)
    bad = 0
    ba = np.empty(m if three else 0)
    bd = np.empty(m if three else 0)
    for j in range(m):
        A = ld_mat(M, j, like)
        ua = sym_norm_bound(A)
        ud = sym_norm_bound(msub(A, R))
        alive = logw[j] > -np.inf
        fin = (ua - ua == 0.0) & (ud - ud == 0.0)  # both finite (no short circuit)
        bad += 1 if alive & (not fin) else 0
        ok = alive & fin
        ua = ua if ok else 0.0  # dead or flagged particles do not count
        ud = ud if ok else 0.0
        ia = max(ia, fkey(ua))
        idd = max(idd, fkey(ud))
        if three:
            ba[j] = ua
            bd[j] = ud
    mn = fkey_inv(ia)
    md = fkey_inv(idd)
    if three:
        # a largest bound > 0 belongs to a support particle (the others' are 0)
        la = 0.0
        ld = 0.0
        for j in range(m):
            if mn > 0.0 and ba[j] == mn:
                la = sym_norm(ld_mat(M, j, like))
                break
        for j in range(m):
            if md > 0.0 and bd[j] == md:
                ld = sym_norm(msub(ld_mat(M, j, like), R))
                break
        for j in range(m):
            if ba[j] > la:
                la = max(la, sym_norm(ld_mat(M, j, like)))
            if bd[j] > ld:
                ld = max(ld, sym_norm(msub(ld_mat(M, j, like), R)))
        mn, md = la, ld
    o[_NRM], o[_NRM + 1], o[_NRM + 2] = mn, md, float(bad)


@_nb.njit(inline="always")
def _shift(m):
    return m if m > -np.inf else 0.0  # an empty family sums to 0 (no −inf − (−inf))


@_nb.njit(inline="always")
def _views(lo, hi, n, logw, a, M, c, xh, x, r, t):
    """Particles lo..hi − 1 of the (flat) arrays, as views: every chunk-level loop runs from 0.
    (A loop from a run-time offset lo kept LLVM from vectorising the sharp weights' loop: 0.84
    against 0.26 ms at N = 1e5.)"""
    nn = n * n
    return (logw[lo:hi], a[lo * n : hi * n], M[lo * nn : hi * nn], c[lo:hi],
            xh[lo * n : hi * n], x[lo * n : hi * n], r[lo:hi], t[lo:hi])  # fmt: skip


def _pass_py(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, sound,
             j1, out, v, nch, gf):  # fmt: skip
    N = logw.shape[0]
    n = len(ybar)
    step = (N + nch - 1) // nch
    R = ld_mat(M, j1, Dinv)
    mref = mv(R, vsub(y0, ld_vec(a, j1, y0)))  # m_j1: the gradient sums' shift (cloud_pass)
    # chunk 0: maxima, then sums at them; its maxima are every other chunk's shift
    o = out[0]
    lw_, a0, M0, c_, xh_, x0, r_, t_ = _views(0, min(N, step), n, logw, a, M, c, xh, x, r, t)
    a_, M_, x_ = soa3(a0, M0, x0, Dinv)
    _chunk_max(lw_, a_, M_, c_, xh_, Dinv, paper, x_, r_, t_, xs, rs, ts, cx, cr, ct, ybar, y0,
               o, v[0 : min(N, step)])  # fmt: skip
    _chunk_sums(lw_, a_, M_, c_, xh_, Dinv, paper, x_, r_, t_, xs, rs, ts, cx, cr, ct, ybar,
                y0, o, gf, mref)  # fmt: skip
    k = (o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7], o[8], o[9], o[10])
    one = o[_CNT] > 0.0  # one sweep needs finite shifts: chunk 0 has a particle with w > 0
    for f in range(FAMILIES):
        one = one and k[f] - k[f] == 0.0
    # The product form's component shifts h_ν = k_{3..5} − k_0 (h_joint their sum): fine when
    # every G = e^{g − h} ≤ e^_BOUND (g ≤ 0: −h ≤ _BOUND) and the product families' shifts
    # k_0 + h, k_2 + h are within _BOUND of chunk 0's maxima. A factor flushed below e^_FLUSH
    # then loses a term below e^{_FLUSH + _BOUND} of the shift, below e^{_FLUSH + 2 _BOUND} of
    # the family's sum: nothing at double precision.
    hx, hr, ht = k[3] - k[0], k[4] - k[0], k[5] - k[0]
    h = (hx, hr, ht, hx + hr + ht)  # h_joint: their sum, as G_joint = G_x G_r G_t
    prod = one
    for q in range(4):
        prod = prod and -_BOUND <= h[q] <= 0.0 and cx <= 0.0 and cr <= 0.0 and ct <= 0.0
    if prod:
        kk = (k[0] + h[3], k[2] + h[0], k[2] + h[1], k[2] + h[2], k[2] + h[3])
        for q in range(5):
            prod = prod and abs(kk[q] - k[6 + q]) <= _BOUND
    o[_NRM], o[_NRM + 1], o[_NRM + 2] = 0.0, 0.0, 0.0
    if sound:
        _chunk_norms(lw_, M_, R, Dinv, o)
    for ch in _nb.prange(1, nch):
        o = out[ch]
        lw_, a1, M1, c_, xh_, x1, r_, t_ = _views(ch * step, min(N, (ch + 1) * step), n, logw,
                                                  a, M, c, xh, x, r, t)  # fmt: skip
        a_, M_, x_ = soa3(a1, M1, x1, Dinv)
        v_ = v[ch * step : min(N, (ch + 1) * step)]
        if not (one and _chunk_one(lw_, a_, M_, c_, xh_, Dinv, paper, x_, r_, t_, xs, rs, ts,
                                   cx, cr, ct, ybar, y0, k, h, prod, o, v_, gf,
                                   mref)):  # fmt: skip
            _chunk_max(lw_, a_, M_, c_, xh_, Dinv, paper, x_, r_, t_, xs, rs, ts, cx, cr, ct,
                       ybar, y0, o, v_)  # fmt: skip
            _chunk_sums(lw_, a_, M_, c_, xh_, Dinv, paper, x_, r_, t_, xs, rs, ts, cx, cr, ct,
                        ybar, y0, o, gf, mref)  # fmt: skip
        o[_NRM], o[_NRM + 1], o[_NRM + 2] = 0.0, 0.0, 0.0
        if sound:
            _chunk_norms(lw_, M_, R, Dinv, o)


def _sharp_py(logw, a, M, c, y0, like, shift, out, nch):
    # out_j = w_j p_j(y0) e^{−shift} = exp(log w_j + ℓ_j(y0) − shift) (0 where w_j = 0)
    N = logw.shape[0]
    n = len(y0)
    step = (N + nch - 1) // nch
    for ch in _nb.prange(nch):
        lo, hi = ch * step, min(N, (ch + 1) * step)
        lw_, a_, M_, c_ = logw[lo:hi], a[lo * n : hi * n], M[lo * n * n : hi * n * n], c[lo:hi]
        o_ = out[lo:hi]  # views: loops from 0 (see _views)
        for j in range(hi - lo):
            lw = lw_[j]
            e = lw + c_[j] - 0.5 * quad(ld_mat(M_, j, like), vsub(y0, ld_vec(a_, j, y0))) - shift
            o_[j] = vexp(e if lw > -np.inf else -np.inf)


def _copies_py(w, th, k, N, x, r, t, xs, rs, ts, cx, cr, ct, out):
    # The paper scheme's copies of the top-k weights (w > th, and the first k − #{w > th} ties
    # w = th) and their kernel sums, in serial passes (see copies_kernel_sums).
    n = w.shape[0]
    above = 0
    km = fkey(-np.inf)  # the largest weight's order key (an integer max: vectorised)
    for j in range(n):
        above += 1 if w[j] > th else 0
        km = max(km, fkey(w[j]))
    need = k - above
    jmax = 0  # the heaviest particle: the first attaining the largest weight (numpy's argmax)
    for j in range(n):
        if fkey(w[j]) == km:
            jmax = j
            break
    jcut = -1  # the index of the last tie taken (ties to the lower index)
    seen = 0
    if need > 0:
        for j in range(n):
            if w[j] == th:
                seen += 1
                if seen == need:
                    jcut = j
                    break
    # shifts: the log-kernels of the heaviest particle, which has a copy (N_a ≥ ⌊N/k⌋ ≥ 1)
    hx = sq_norm(vsub(ld_vec(x, jmax, xs), xs)) * cx
    hr = (r[jmax] - rs) * (r[jmax] - rs) * cr
    ht = (t[jmax] - ts) * (t[jmax] - ts) * ct
    hj = hx + hr + ht
    # w_eff in a vectorised loop of its own (partial sums, about as accurate as numpy's pairwise
    # sum); the copies' indices compacted without a branch (a store every step: a branch on the
    # set would mispredict on about a third of the particles); then the kernels of the copies
    weff = 0.0
    for j in range(n):
        wj = w[j]
        inset = (wj > th) | ((wj == th) & (j <= jcut))  # no short circuit: vectorisable
        weff += wj * inset
    sel = np.empty(n, dtype=np.int64)
    k = 0
    for j in range(n):
        wj = w[j]
        sel[k] = j
        k += 1 if (wj > th) | ((wj == th) & (j <= jcut)) else 0
    tot = 0.0
    s0 = s1 = s2 = s3 = 0.0
    for q in range(k):
        j = sel[q]
        cj = np.floor((1.0 + 1e-12) * w[j] * N / weff)  # the reference's expression
        gx = sq_norm(vsub(ld_vec(x, j, xs), xs)) * cx
        gr = (r[j] - rs) * (r[j] - rs) * cr
        gt = (t[j] - ts) * (t[j] - ts) * ct
        tot += cj
        s0 += cj * vexp(gx - hx)
        s1 += cj * vexp(gr - hr)
        s2 += cj * vexp(gt - ht)
        s3 += cj * vexp(gx + gr + gt - hj)
    out[0], out[1], out[2], out[3] = hx, hr, ht, hj
    out[4], out[5], out[6], out[7], out[8] = s0, s1, s2, s3, tot


def _ksum_py(lc, idx, x, r, t, xs, rs, ts, cx, cr, ct, out, nch):
    # per chunk, for f = x, r, t, joint: max and Σ exp(· − max) of lc_k + log γ_f(θ_idx[k])
    K = lc.shape[0]
    step = (K + nch - 1) // nch
    for ch in _nb.prange(nch):
        lo, hi = ch * step, min(K, (ch + 1) * step)
        m0 = m1 = m2 = m3 = -np.inf
        for k in range(lo, hi):
            j = idx[k]
            gx = sq_norm(vsub(ld_vec(x, j, xs), xs)) * cx
            gr = (r[j] - rs) * (r[j] - rs) * cr
            gt = (t[j] - ts) * (t[j] - ts) * ct
            e = lc[k] + gx
            m0 = e if e > m0 else m0
            e = lc[k] + gr
            m1 = e if e > m1 else m1
            e = lc[k] + gt
            m2 = e if e > m2 else m2
            e = lc[k] + gx + gr + gt
            m3 = e if e > m3 else m3
        s0 = s1 = s2 = s3 = 0.0
        for k in range(lo, hi):
            j = idx[k]
            gx = sq_norm(vsub(ld_vec(x, j, xs), xs)) * cx
            gr = (r[j] - rs) * (r[j] - rs) * cr
            gt = (t[j] - ts) * (t[j] - ts) * ct
            s0 += vexp(lc[k] + gx - m0)
            s1 += vexp(lc[k] + gr - m1)
            s2 += vexp(lc[k] + gt - m2)
            s3 += vexp(lc[k] + gx + gr + gt - m3)
        o = out[ch]
        o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7] = m0, m1, m2, m3, s0, s1, s2, s3


def _builds(f, jit):
    return _nb.njit(**jit)(f), _nb.njit(parallel=True, **jit)(f)


_pass_kernels = _builds(_pass_py, _JIT_SUM)
_sharp_kernels = _builds(_sharp_py, _JIT_SUM)
_copies_kernel = _nb.njit(**_JIT_SUM)(_copies_py)
_ksum_kernels = _builds(_ksum_py, _JIT_SUM)


def cloud_pass(
    logw, a, M, c, xhat, Dinv, paper, sound, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, j1,
    grad=False,
):
    """The pass (module docstring). Returns (shifts (11,), sums (11,), extras, v, gterms),
    log Σ_j exp(family_j) = shift + log(sum) (−inf for an empty family), v_j = log w_j +
    ℓ_j(y0) (−inf where w_j = 0: :func:`sharp_weights_from_v`), gterms (grad only, else None):
    the (4, n) gradients ∇_y log S_ν(z♯(y))|_{y0}·(−1) = Σ_j (ŵ^ν_j − w♯_j) M_j (y0 − a_j) for
    ν = x, r, t, joint (rows in that order; ŵ^ν ∝ w♯ γ_ν), i.e. the gradient of the bound
    term C_ν − log S_ν(z♯(y)) at y0 (numpy reference: :func:`pcbfopt.pcbf.sharp.
    barrier_sharp_gradient`), from the weighted sums Σ_j E_j (m_j − m_ref) of the same pass,
    m_j = M_j (y0 − a_j), m_ref = m_j1 (the shift keeps the difference of the two weighted
    means free of cancellation when the m_j are close); or None
    when a particle with w = 0 has a non-finite ℓ or log-kernel (then the numpy reference,
    which drops such particles before any arithmetic, is used). extras =
    [max ℓ(ȳ), min ℓ(ȳ), max ‖M_j‖, max ‖M_j − M_j1‖, support size, bad flag,
    Σ exp(2(v − k)) / (Σ exp(v − k))² = Σ w♯²]; the sums are skipped (NaN) when the
    flag is set or the support is empty."""
    N = logw.shape[0]
    nch = _chunks(N)
    part = np.empty((nch, _ROW))
    v = np.empty(N)
    n = len(y0)
    gf = (0.0,) if grad else ()  # the flag is the tuple's length (see _wstore)
    _pass_kernels[int(_threaded(N))](
        logw, _flat(a), _flat(M), c, _flat(xhat), _tup(Dinv), bool(paper), _flat(x), r, t,
        _tup(xs), float(rs), float(ts), float(cx), float(cr), float(ct), _tup(ybar), _tup(y0),
        bool(sound), int(j1), part, v, nch, gf,
    )  # fmt: skip
    if part[:, _CNT + 2].any():
        return None  # a particle with w = 0 has non-finite terms: the caller's reference path
    mx = np.full(FAMILIES, -np.inf)
    lbmax, lbmin = float(part[:, _LB].max()), float(part[:, _LB + 1].min())
    cnt = int(part[:, _CNT].sum())
    bad = int(part[:, _CNT + 1].sum() + part[:, _NRM + 2].sum())
    mn, md = float(part[:, _NRM].max()), float(part[:, _NRM + 1].max())
    sums = np.full(FAMILIES, math.nan)
    z2 = math.nan
    gterms = np.full((4, n), math.nan) if grad else None
    if not bad and cnt:
        # the shift each chunk summed at (−inf: the family is empty in that chunk)
        ks = part[:, _SHIFT : _SHIFT + FAMILIES]
        kx = ks.max(axis=0)  # finite: some chunk has a particle with w > 0
        sc = np.exp(ks - kx)
        cs = part[:, _SUM : _SUM + FAMILIES]
        sums = (cs * sc).sum(axis=0)
        sq = float((part[:, _SUM + FAMILIES] * sc[:, 2] ** 2).sum())
        z2 = sq / (sums[2] * sums[2]) if sums[2] > 0 else 0.0
        mx = kx  # log Σ = shift + log(sum)
        if grad:
            # Σ_ch G_ch e^{k_ch − max k} per gradient family; its weighted mean of m − m_ref
            if nch == 1:  # one chunk: summed at the shifts kx already (a few µs of calls less)
                gsum = part[0, _GRAD : _GRAD + 15].reshape(5, 3)[:, :n]
            else:
                gs = part[:, _GRAD : _GRAD + 15].reshape(nch, 5, 3)[:, :, :n]
                gsum = (gs * sc[:, _GFAM_IDX][:, :, None]).sum(axis=0)
            means = gsum / sums[_GFAM_IDX][:, None]
            gterms = means[1:] - means[0]
    extras = np.array([lbmax, lbmin, mn, md, float(cnt), float(bad), z2])
    return mx, sums, extras, v, gterms



def _expshift_py(v, shift, out, nch):
    N = v.shape[0]
    step = (N + nch - 1) // nch
    for ch in _nb.prange(nch):
        v_, o_ = v[ch * step : min(N, (ch + 1) * step)], out[ch * step : min(N, (ch + 1) * step)]
        for j in range(v_.shape[0]):
            o_[j] = vexp(v_[j] - shift)


_expshift_kernels = _builds(_expshift_py, _JIT)


@_nb.njit(**_JIT_SUM)
def _scan_py(logw):
    # one vectorised pass: the first particle with w > 0 (−1 if none), whether all have w > 0
    alive = 0
    first = logw.shape[0]
    for j in range(logw.shape[0]):
        ok = logw[j] > -np.inf
        alive += 1 if ok else 0
        first = min(first, j if ok else logw.shape[0])
    return (first if first < logw.shape[0] else -1), alive == logw.shape[0]


def support_scan(logw: np.ndarray) -> tuple[int, bool]:
    """(index of the first particle with w > 0 or −1, all w > 0) in one pass: the support
    checks of :func:`pcbfopt.pcbf.step.certificates` without numpy's temporaries (the cloud's
    finiteness comes with its extremes: :func:`pcbfopt.pcbf.chebyshev.extremes_and_finite`)."""
    return _scan_py(logw)


def sharp_weights_from_v(v: np.ndarray, shift: float) -> np.ndarray:
    """exp(v_j − shift) for the v = log w + ℓ(y0) that :func:`cloud_pass` returns (−inf where
    w = 0, whose weight is 0): with shift = log Σ_j w_j p_j(y0), the weights of z♯(y0)."""
    N = v.shape[0]
    out = np.empty(N)
    _expshift_kernels[int(_threaded(N))](v, float(shift), out, _chunks(N))
    return out


def sharp_weights(logw, a, M, c, y0, shift: float) -> np.ndarray:
    """exp(log w_j + ℓ_j(y0) − shift) for every particle (0 where w_j = 0), one fused pass:
    with shift = log Σ_j w_j p_j(y0), the weights of z♯(y0)."""
    N = logw.shape[0]
    out = np.empty(N)
    y = _tup(y0)
    like = (0.0,) * (len(y) * len(y))
    _sharp_kernels[int(_threaded(N))](logw, _flat(a), _flat(M), c, y, like, float(shift), out,
                                      _chunks(N))  # fmt: skip
    return out


def copies_kernel_sums(w, k: int, N: int, x, r, t, xs, rs, ts, cx, cr, ct):
    """The paper scheme's copies of the k largest weights and their kernel sums, fused.

    The copies: M♯ = the k largest w (ties to the lower index), w_eff = Σ_{M♯} w,
    N_a = ⌊(1 + 1e-12) w_a N / w_eff⌋ (:func:`pcbfopt.observer.filter.paper_copies`). Returns
    (Σ_a N_a, log Σ_a N_a γ_f(θ_a) for f = x, r, t, joint), or None when a sum is not finite (a
    log-kernel exceeds the heaviest copy's by more than ~709, or is NaN: the caller's gather
    path). The k-th largest weight by one partition of w; then serial passes: the count above it
    with the heaviest particle, the tie cut, w_eff, the copies' indices (compacted), and over the
    k copies only the counts with the sums at the heaviest copy's log-kernels."""
    n = w.shape[0]
    if k >= n:
        th, k = -np.inf, n  # every particle (w ≥ 0 > −inf): no tie to cut
    else:
        th = float(np.partition(w, n - k)[n - k])  # the k-th largest weight
    out = np.empty(9)
    _copies_kernel(w, th, int(k), float(N), _flat(x), r, t, _tup(xs), float(rs), float(ts),
                   float(cx), float(cr), float(ct), out)  # fmt: skip
    sums = out[4:8]
    if not np.all(np.isfinite(sums)):
        return None
    with np.errstate(divide="ignore"):
        return int(out[8]), out[:4] + np.log(sums)


def log_kernel_sums(lc, idx, x, r, t, xs, rs, ts, cx, cr, ct) -> np.ndarray:
    """log Σ_k exp(lc_k + log γ_f(θ_idx[k])) for f = x, r, t, joint ((4,) array; −inf when
    empty): the log of a weighted kernel sum over a subset of particles (e.g. Lemma 2's
    copies, lc = log N_a), in one fused pass per chunk."""
    K = lc.shape[0]
    if K == 0:
        return np.full(4, -np.inf)
    nch = _chunks(K)
    part = np.empty((nch, 8))
    _ksum_kernels[int(_threaded(K))](
        np.ascontiguousarray(lc, dtype=np.float64), np.ascontiguousarray(idx, dtype=np.int64),
        _flat(x), r, t, _tup(xs), float(rs), float(ts), float(cx), float(cr), float(ct), part,
        nch,
    )  # fmt: skip
    return _combine4(part)


def _combine4(part: np.ndarray) -> np.ndarray:
    """log Σ over chunks of (max m_ch, sum s_ch) pairs, columns 0–3 and 4–7 of ``part``."""
    m = part[:, :4].max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tot = (part[:, 4:8] * np.where(np.isfinite(part[:, :4]), np.exp(part[:, :4] - m), 0.0)).sum(
            axis=0
        )
        return np.where(np.isfinite(m), m + np.log(tot), m)
