"""The certificates' fused passes over the particles (optional, numba; imported only with it).

:func:`pcbfopt.pcbf._stats_numpy` is the reference; :func:`cloud_pass` computes the same
quantities in one pass over memory: chunks of :data:`pcbfopt._kernels.CHUNK` particles
(threaded from :data:`pcbfopt._kernels.PARALLEL_MIN_N` particles on), each swept three times
while it is in the cache, in loops that LLVM vectorises, with the exp of :mod:`pcbfopt._vmath`:

sweep 1 — the maxima of the eleven exponent families below, max/min of ℓ_j(ȳ), the support size,
    a finiteness flag; sweep 2 (mode sound) — the curvature norms max ‖M_j‖, max ‖M_j − M_j1‖;
sweep 3 — Σ_j exp(v_j − m) for each family, m the chunk's maximum, and Σ exp(2(v − m)) for
    Σ w♯². The chunks are combined exactly: Σ_ch s_ch e^{m_ch − max m}.

Families, per particle j with log-weight lw = log w_j, ℓ(y) = c_j − ½(y − a_j)ᵀM_j(y − a_j),
v = lw + ℓ_j(y0) (the unnormalised log w♯_j at z♯(y0)) and g_ν = log γ_ν(θ_j):
0 lw; 1 lw + ℓ_j(ȳ) (paper mode: −½(ȳ − x̂_j)ᵀΔ⁻¹(ȳ − x̂_j)); 2 v; 3–6 lw + g_x, g_r, g_t,
g_joint (log S_ν(z)); 7–10 v + g_x, g_r, g_t, g_joint (log S_ν(z♯(y0))). Particles with w_j = 0
(lw = −inf) drop out of every family.

The curvature norms are the spectral norms of 2×2 / 3×3 symmetric matrices (closed forms, with
acos/cos for n = 3): each is computed only when a cheap upper bound
(:func:`pcbfopt._tiny.sym_norm_bound`) exceeds the running maximum, which leaves the exact
maximum unchanged and skips most of them.
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np

from . import _kernels
from ._kernels import _chunks, _threaded
from ._optional import as_tuple as _tup
from ._optional import flat as _flat
from ._tiny import ld_mat, ld_vec, msub, quad, sq_norm, sym_norm, sym_norm_bound, vexp, vsub

__all__ = ["FAMILIES", "cloud_pass", "sharp_log_weights", "log_kernel_sums"]

FAMILIES = 11
"""Number of exponent families of :func:`cloud_pass` (see the module docstring)."""

_JIT = _kernels._JIT
_JIT_SUM = {**_JIT, "fastmath": {"contract", "reassoc"}}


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


# One pass: every chunk is swept three times while it is in the cache — its maxima, (mode
# sound) its curvature norms, then its sums relative to its own maxima; the chunks are combined
# exactly afterwards (Σ_ch s_ch e^{m_ch − max m}). Row layout of ``out`` (one row per chunk):
_MAX, _LB, _CNT, _NRM, _SUM = 0, 11, 13, 16, 19  # maxima | lb max/min | cnt, bad, dead_bad |
_ROW = 31  # mn, md, bad | 11 sums, Σ e^{2(v − m)}


@_nb.njit(inline="always")
def _chunk_max(lo, hi, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
               y0, o):  # fmt: skip
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = m8 = m9 = m10 = -np.inf
    lbmax = -np.inf
    lbmin = np.inf
    cnt = 0
    bad = 0
    dead_bad = 0
    for j in range(lo, hi):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        alive = lw > -np.inf
        gj = gx + gr + gt
        v = lw + l0
        # select-form maxima (vectorised); a NaN of a dead particle never wins
        m0 = lw if lw > m0 else m0
        e = lw + lb
        m1 = e if e > m1 else m1
        m2 = v if v > m2 else m2
        e = lw + gx
        m3 = e if e > m3 else m3
        e = lw + gr
        m4 = e if e > m4 else m4
        e = lw + gt
        m5 = e if e > m5 else m5
        e = lw + gj
        m6 = e if e > m6 else m6
        e = v + gx
        m7 = e if e > m7 else m7
        e = v + gr
        m8 = e if e > m8 else m8
        e = v + gt
        m9 = e if e > m9 else m9
        e = v + gj
        m10 = e if e > m10 else m10
        e = lb if alive else -np.inf
        lbmax = e if e > lbmax else lbmax
        e = lb if alive else np.inf
        lbmin = e if e < lbmin else lbmin
        cnt += 1 if alive else 0
        f = lb + l0 + gj
        # f − f ≠ 0 iff f is ±inf or NaN: bad (w > 0) or dead_bad (w = 0, whose NaN would
        # reach the sums)
        fin = f - f == 0.0
        bad += 0 if fin or not alive else 1
        dead_bad += 0 if fin or alive else 1
    o[0], o[1], o[2], o[3], o[4], o[5] = m0, m1, m2, m3, m4, m5
    o[6], o[7], o[8], o[9], o[10] = m6, m7, m8, m9, m10
    o[_LB], o[_LB + 1] = lbmax, lbmin
    o[_CNT], o[_CNT + 1], o[_CNT + 2] = float(cnt), float(bad), float(dead_bad)


@_nb.njit(inline="always")
def _chunk_norms(lo, hi, logw, M, R, like, o):
    # max ‖M_j‖ and max ‖M_j − M_j1‖ over the support, pruned by an upper bound
    mn = 0.0
    md = 0.0
    bad = 0
    for j in range(lo, hi):
        if not logw[j] > -np.inf:
            continue
        A = ld_mat(M, j, like)
        D = msub(A, R)
        ua = sym_norm_bound(A)
        ud = sym_norm_bound(D)
        if not (ua < np.inf and ud < np.inf):
            bad = 1
            continue
        if ua > mn:
            mn = max(mn, sym_norm(A))
        if ud > md:
            md = max(md, sym_norm(D))
    o[_NRM], o[_NRM + 1], o[_NRM + 2] = mn, md, float(bad)


@_nb.njit(inline="always")
def _shift(m):
    return m if m > -np.inf else 0.0  # an empty family sums to 0 (no −inf − (−inf))


@_nb.njit(inline="always")
def _chunk_sums(lo, hi, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar,
                y0, o):  # fmt: skip
    k0, k1, k2, k3, k4, k5 = _shift(o[0]), _shift(o[1]), _shift(o[2]), _shift(o[3]), \
        _shift(o[4]), _shift(o[5])  # fmt: skip
    k6, k7, k8, k9, k10 = _shift(o[6]), _shift(o[7]), _shift(o[8]), _shift(o[9]), _shift(o[10])
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = sq = 0.0
    for j in range(lo, hi):
        lw, lb, l0, gx, gr, gt = _exponents(
            j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
        )
        gj = gx + gr + gt
        v = lw + l0
        # a particle with w = 0 has every exponent −inf, so vexp gives 0 (the max sweep sent
        # the belief to the reference path if any of its terms was NaN or +inf)
        s0 += vexp(lw - k0)
        s1 += vexp(lw + lb - k1)
        e2 = vexp(v - k2)
        s2 += e2
        e2 = e2 if v - k2 > -350.0 else 0.0  # e2² would be subnormal (a microcode assist)
        sq += e2 * e2
        s3 += vexp(lw + gx - k3)
        s4 += vexp(lw + gr - k4)
        s5 += vexp(lw + gt - k5)
        s6 += vexp(lw + gj - k6)
        s7 += vexp(v + gx - k7)
        s8 += vexp(v + gr - k8)
        s9 += vexp(v + gt - k9)
        s10 += vexp(v + gj - k10)
    b = _SUM
    o[b], o[b + 1], o[b + 2], o[b + 3], o[b + 4], o[b + 5] = s0, s1, s2, s3, s4, s5
    o[b + 6], o[b + 7], o[b + 8], o[b + 9], o[b + 10], o[b + 11] = s6, s7, s8, s9, s10, sq


def _pass_py(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, sound,
             j1, out, nch):  # fmt: skip
    N = logw.shape[0]
    step = (N + nch - 1) // nch
    R = ld_mat(M, j1, Dinv)
    for ch in _nb.prange(nch):
        lo, hi = ch * step, min(N, (ch + 1) * step)
        o = out[ch]
        _chunk_max(lo, hi, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct,
                   ybar, y0, o)  # fmt: skip
        o[_NRM], o[_NRM + 1], o[_NRM + 2] = 0.0, 0.0, 0.0
        if sound:
            _chunk_norms(lo, hi, logw, M, R, Dinv, o)
        _chunk_sums(lo, hi, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct,
                    ybar, y0, o)  # fmt: skip


def _sharp_py(logw, a, M, c, y0, like, shift, out, nch):
    # out_j = log w_j + ℓ_j(y0) − shift (−inf where w_j = 0)
    N = logw.shape[0]
    step = (N + nch - 1) // nch
    for ch in _nb.prange(nch):
        for j in range(ch * step, min(N, (ch + 1) * step)):
            lw = logw[j]
            e = lw + c[j] - 0.5 * quad(ld_mat(M, j, like), vsub(y0, ld_vec(a, j, y0))) - shift
            out[j] = e if lw > -np.inf else -np.inf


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
_ksum_kernels = _builds(_ksum_py, _JIT_SUM)


def cloud_pass(
    logw, a, M, c, xhat, Dinv, paper, sound, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, j1
):
    """The two sweeps (module docstring). Returns (maxima (11,), sums (11,), extras), or None
    when a particle with w = 0 has a non-finite ℓ or log-kernel (then the numpy reference,
    which drops such particles before any arithmetic, is used). extras =
    [max ℓ(ȳ), min ℓ(ȳ), max ‖M_j‖, max ‖M_j − M_j1‖, support size, bad flag,
    Σ exp(2(v − max v)) / (Σ exp(v − max v))² = Σ w♯²]; the sums are skipped (NaN) when the
    flag is set or the support is empty."""
    N = logw.shape[0]
    nch = _chunks(N)
    part = np.empty((nch, _ROW))
    _pass_kernels[int(_threaded(N))](
        logw, _flat(a), _flat(M), c, _flat(xhat), _tup(Dinv), bool(paper), _flat(x), r, t,
        _tup(xs), float(rs), float(ts), float(cx), float(cr), float(ct), _tup(ybar), _tup(y0),
        bool(sound), int(j1), part, nch,
    )  # fmt: skip
    if part[:, _CNT + 2].any():
        return None  # a particle with w = 0 has non-finite terms: the caller's reference path
    cm = part[:, :FAMILIES]
    mx = cm.max(axis=0)
    lbmax, lbmin = float(part[:, _LB].max()), float(part[:, _LB + 1].min())
    cnt = int(part[:, _CNT].sum())
    bad = int(part[:, _CNT + 1].sum() + part[:, _NRM + 2].sum())
    mn, md = float(part[:, _NRM].max()), float(part[:, _NRM + 1].max())
    sums = np.full(FAMILIES, math.nan)
    z2 = math.nan
    if not bad and cnt:
        with np.errstate(invalid="ignore"):  # −inf − (−inf) of empty families: weight 0
            sc = np.where(np.isfinite(cm), np.exp(cm - mx), 0.0)
        cs = part[:, _SUM : _SUM + FAMILIES]
        sums = (cs * sc).sum(axis=0)
        sq = float((part[:, _SUM + FAMILIES] * sc[:, 2] ** 2).sum())
        z2 = sq / (sums[2] * sums[2]) if sums[2] > 0 else 0.0
    return mx, sums, np.array([lbmax, lbmin, mn, md, float(cnt), float(bad), z2])


def sharp_log_weights(logw, a, M, c, y0, shift: float) -> np.ndarray:
    """log w_j + ℓ_j(y0) − shift for every particle (−inf where w_j = 0), one fused pass."""
    N = logw.shape[0]
    out = np.empty(N)
    y = _tup(y0)
    like = (0.0,) * (len(y) * len(y))
    _sharp_kernels[int(_threaded(N))](logw, _flat(a), _flat(M), c, y, like, float(shift), out,
                                      _chunks(N))  # fmt: skip
    return out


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
