"""The certificates' fused passes over the particles (optional, numba; imported only with it).

:func:`pcbfopt.pcbf._stats_numpy` is the reference; :func:`cloud_pass` computes the same
quantities in two sweeps over the particles, each a chunked loop (threaded from
:data:`pcbfopt._kernels.PARALLEL_MIN_N` particles on) that LLVM vectorises, with the exp of
:mod:`pcbfopt._vmath`:

sweep 1 — the maxima of the eleven exponent families below, max/min of ℓ_j(ȳ), the support size,
    a finiteness flag, and (mode sound) the curvature norms max ‖M_j‖, max ‖M_j − M_j1‖;
sweep 2 — Σ_j exp(v_j − max v) for each family, and Σ exp(2(v − max v)) for Σ w♯².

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
from ._kernels import _chunks, _flat, _threaded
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


def _max_py(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, out, nch):
    N = logw.shape[0]
    step = (N + nch - 1) // nch
    for ch in _nb.prange(nch):
        m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = m8 = m9 = m10 = -np.inf
        lbmax = -np.inf
        lbmin = np.inf
        cnt = 0
        bad = 0
        dead_bad = 0
        for j in range(ch * step, min(N, (ch + 1) * step)):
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
            # reach sweep 2's sums)
            fin = f - f == 0.0
            bad += 0 if fin or not alive else 1
            dead_bad += 0 if fin or alive else 1
        o = out[ch]
        o[0], o[1], o[2], o[3], o[4], o[5] = m0, m1, m2, m3, m4, m5
        o[6], o[7], o[8], o[9], o[10] = m6, m7, m8, m9, m10
        o[11], o[12], o[13], o[14], o[15] = lbmax, lbmin, float(cnt), float(bad), float(dead_bad)


def _norms_py(logw, M, j1, Dinv, out, nch):
    # max ‖M_j‖ and max ‖M_j − M_j1‖ over the support, pruned by the Frobenius norm
    N = logw.shape[0]
    step = (N + nch - 1) // nch
    R = ld_mat(M, j1, Dinv)
    for ch in _nb.prange(nch):
        mn = 0.0
        md = 0.0
        bad = 0
        for j in range(ch * step, min(N, (ch + 1) * step)):
            if not logw[j] > -np.inf:
                continue
            A = ld_mat(M, j, Dinv)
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
        out[ch, 0] = mn
        out[ch, 1] = md
        out[ch, 2] = bad


def _sum_py(logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0, mx, out,
            nch):  # fmt: skip
    N = logw.shape[0]
    step = (N + nch - 1) // nch
    for ch in _nb.prange(nch):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = sq = 0.0
        for j in range(ch * step, min(N, (ch + 1) * step)):
            lw, lb, l0, gx, gr, gt = _exponents(
                j, logw, a, M, c, xh, Dinv, paper, x, r, t, xs, rs, ts, cx, cr, ct, ybar, y0
            )
            gj = gx + gr + gt
            v = lw + l0
            # a particle with w = 0 has every exponent −inf, so vexp gives 0 (sweep 1 sent the
            # belief to the reference path if any of its terms was NaN or +inf)
            s0 += vexp(lw - mx[0])
            s1 += vexp(lw + lb - mx[1])
            e2 = vexp(v - mx[2])
            s2 += e2
            sq += e2 * e2 if v - mx[2] > -350.0 else 0.0  # no subnormal products
            s3 += vexp(lw + gx - mx[3])
            s4 += vexp(lw + gr - mx[4])
            s5 += vexp(lw + gt - mx[5])
            s6 += vexp(lw + gj - mx[6])
            s7 += vexp(v + gx - mx[7])
            s8 += vexp(v + gr - mx[8])
            s9 += vexp(v + gt - mx[9])
            s10 += vexp(v + gj - mx[10])
        o = out[ch]
        o[0], o[1], o[2], o[3], o[4], o[5] = s0, s1, s2, s3, s4, s5
        o[6], o[7], o[8], o[9], o[10], o[11] = s6, s7, s8, s9, s10, sq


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


_max_kernels = _builds(_max_py, _JIT)
_norm_kernels = _builds(_norms_py, _JIT)
_sum_kernels = _builds(_sum_py, _JIT_SUM)
_sharp_kernels = _builds(_sharp_py, _JIT_SUM)
_ksum_kernels = _builds(_ksum_py, _JIT_SUM)


def _tup(v) -> tuple:
    return tuple(float(e) for e in np.asarray(v, dtype=np.float64).ravel())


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
    th = int(_threaded(N))
    args = (
        logw, _flat(a), _flat(M), c, _flat(xhat), _tup(Dinv), bool(paper), _flat(x), r, t,
        _tup(xs), float(rs), float(ts), float(cx), float(cr), float(ct), _tup(ybar), _tup(y0),
    )  # fmt: skip
    part = np.empty((nch, 16))
    _max_kernels[th](*args, part, nch)
    if part[:, 15].any():
        return None  # a particle with w = 0 has non-finite terms: the caller's reference path
    mx = part[:, :FAMILIES].max(axis=0)
    lbmax, lbmin = float(part[:, 11].max()), float(part[:, 12].min())
    cnt, bad = int(part[:, 13].sum()), int(part[:, 14].sum())
    mn = md = 0.0
    if sound and not bad and cnt:
        nrm = np.empty((nch, 3))
        _norm_kernels[th](logw, _flat(M), int(j1), _tup(Dinv), nrm, nch)
        mn, md = float(nrm[:, 0].max()), float(nrm[:, 1].max())
        bad = int(nrm[:, 2].sum())
    sums = np.full(FAMILIES, math.nan)
    z2 = math.nan
    if not bad and cnt:
        sp = np.empty((nch, FAMILIES + 1))
        _sum_kernels[th](*args, mx, sp, nch)
        tot = sp.sum(axis=0)
        sums = tot[:FAMILIES]
        z2 = float(tot[FAMILIES] / (tot[2] * tot[2])) if tot[2] > 0 else 0.0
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
    m = part[:, :4].max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tot = (part[:, 4:] * np.exp(part[:, :4] - m)).sum(axis=0)
        return np.where(np.isfinite(m), m + np.log(tot), m)
