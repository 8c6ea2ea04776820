"""The sampled certificate's draws of the observer's whole step (numba; imported only with it).

Reference: the numpy path of :mod:`pcbfopt.pcbf.sampled` (``_sharp_numpy``,
``_ancestors_numpy``, ``_resampled_numpy``), itself checked against the observer's own
``update`` + ``resample`` draw by draw; the tests run every path on the same draws.

Four kernels, serial over draws (2-core machines: threads did not pay here), each inner loop
over the particles a plain loop that LLVM vectorises (the exp of :mod:`pcbfopt._compiled.vmath`):

:func:`sharp_draws`
    per draw y_i: v_j = log w_j + ℓ_j(y_i) and its maximum m (an integer max on order keys:
    vectorised); e_j = e^{v_j − m}; the sums s0 = Σ e_j, s2 = Σ e_j² and s_ν = Σ e_j k_{ν,j}
    with the kernels k_ν = e^{log γ_ν} ≤ 1 computed once per call (one exp a particle and
    draw, not five: the products keep their relative accuracy, and a sum below 1e-280, where
    they would not, is recomputed as a log-sum-exp of v + log γ_ν); log S♯_ν = log s_ν − log s0;
    q = (1 + 1e-9) s0²/s2 (N_eff = ⌊q⌋); optionally the weights w♯ = e/s0 of the draws whose
    resampling triggers (⌊q⌋ ≤ N0) and ∇b♯(y_i) = Σ_j (ŵ^f_j − w♯_j) M_j (y_i − a_j).
:func:`ancestors`
    per triggered draw, the ancestors of the observer's scheme from w♯ (method.md §2): systematic —
    cw = cumsum(w)/cw[-1], U_m = (u0 + m)/n_keep, anc_m = min(#{cw ≤ U_m}, N − 1) by a merge walk
    (:func:`pcbfopt.observer.filter.systematic_ancestors`); paper — the copies of the ⌊q⌋
    largest weights (ties to the lower index), N_a = ⌊(1 + 1e-12) w_a N / w_eff⌋, in descending
    weight order when the order matters (jitter, or fewer than N kept)
    (:func:`pcbfopt.observer.filter.paper_copies`).
:func:`copies_sums`
    per triggered draw, Σ_c K(θ_c) over its copies for per-particle values K (the jittered
    bound's f̃, f̃₂ of a check's bounded draws, :func:`pcbfopt.pcbf.sampled.draw_steps`).
:func:`resampled_log_S`
    per triggered draw, log S_ν(z') of the resampled belief (uniform weights): the copies' θ,
    jittered with the draw's normals and reflected into Θ as
    :func:`pcbfopt.observer.filter._jitter` does, then the fresh particles from π
    (:meth:`pcbfopt.params.Domain.sample`) from the draw's normals and uniforms; Σ_c γ_ν(θ'_c)
    with γ_joint = γ_x γ_r γ_t, a sum below 1e-280 again by its log-sum-exp.
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np
from numba.extending import overload

from pcbfopt._compiled import JitOptions
from pcbfopt._compiled.observer import _JIT
from pcbfopt._compiled.tiny import (
    ld_mat,
    ld_vec,
    mv,
    quad,
    sq_norm,
    vaxpy,
    vexp,
    vsub,
)
from pcbfopt._compiled.vmath import fkey, fkey_inv

__all__ = ["ancestors", "copies_sums", "resampled_log_S", "sharp_draws", "tail_levels",
           "tail_table"]

_JIT_SUM: JitOptions = {**_JIT, "fastmath": {"contract", "reassoc"}}
#: A factored sum below this is recomputed as a log-sum-exp (its terms may have lost digits).
TINY = 1e-280


# ============================================================================ b♯ at the draws
@_nb.njit(**_JIT_SUM)
def _v_pass(y, a, M, c, lw, V):  # pragma: no cover - jitted
    # V_j = log w_j + ℓ_j(y) (−inf where w_j = 0); returns max V (integer max on order keys)
    km = fkey(-np.inf)
    for j in range(c.shape[0]):
        v = lw[j] + c[j] - 0.5 * quad(ld_mat(M, j, y), vsub(y, ld_vec(a, j, y)))
        v = v if lw[j] > -np.inf else -np.inf
        V[j] = v
        km = max(km, fkey(v))
    return fkey_inv(km)


@_nb.njit(**_JIT_SUM)
def _e_pass(V, m, kx, kr, kt, kj, E):  # pragma: no cover - jitted
    # E_j = e^{V_j − m}; (Σ E, Σ E², Σ E k_ν for ν = x, r, t, joint)
    s0 = s2 = sx = sr = st = sj = 0.0
    for j in range(V.shape[0]):
        e = vexp(V[j] - m)
        E[j] = e
        s0 += e
        s2 += e * e
        sx += e * kx[j]
        sr += e * kr[j]
        st += e * kt[j]
        sj += e * kj[j]
    return s0, s2, sx, sr, st, sj


@_nb.njit(**_JIT_SUM)
def _lse_pass(V, Lch):  # pragma: no cover - jitted
    # (max, Σ e^{V + L − max}) of V_j + L_j: the exact form of a factored sum that underflowed
    km = fkey(-np.inf)
    for j in range(V.shape[0]):
        km = max(km, fkey(V[j] + Lch[j]))
    mx = fkey_inv(km)
    s = 0.0
    for j in range(V.shape[0]):
        s += vexp(V[j] + Lch[j] - mx)
    return mx, s


@_nb.njit(**_JIT_SUM)
def _coef_pass(V, E, kexp, L4, al, be, mch, exact, Cb):  # pragma: no cover - jitted
    # C_j = Σ_ν al_ν ŵ^ν_j s_ν − be E_j: al_ν = coef_ν/s_ν, ŵ^ν_j s_ν = E_j k_ν,j (factored)
    # or e^{V_j + log γ_ν,j − m_ν} (exact; then al_ν = coef_ν/s̃_ν); be = coef_4/s0
    f0 = al[0] if not exact[0] else 0.0
    f1 = al[1] if not exact[1] else 0.0
    f2 = al[2] if not exact[2] else 0.0
    f3 = al[3] if not exact[3] else 0.0
    for j in range(V.shape[0]):
        Cb[j] = E[j] * (f0 * kexp[0, j] + f1 * kexp[1, j] + f2 * kexp[2, j] + f3 * kexp[3, j] - be)
    for ch in range(4):
        if exact[ch] and al[ch] != 0.0:
            for j in range(V.shape[0]):
                Cb[j] += al[ch] * vexp(V[j] + L4[ch, j] - mch[ch])


@_nb.njit(**_JIT_SUM)
def _grad_pass(y, a, M, Cb):  # pragma: no cover - jitted
    # Σ_j C_j M_j (y − a_j) (C_j = 0 where w_j = 0; a, M finite there: the caller's)
    g = vsub(y, y)
    for j in range(Cb.shape[0]):
        g = vaxpy(Cb[j], mv(ld_mat(M, j, y), vsub(y, ld_vec(a, j, y))), g)
    return g


@_nb.njit(**_JIT)
def sharp_draws(Y, like, a, M, c, lw, kexp, L4, kind, consts, want_grad, N0, logS, q, G, W,
                trig):  # fmt: skip
    """For each of the K rows y of Y (K·n,) flat (``like`` an n-tuple: n at compile time):
    log S♯_ν(y) (ν = x, r, t, joint) into ``logS`` (K, 4), q = (1 + 1e-9)/Σ w♯² into ``q``
    (K,), ∇b♯ into ``G`` (K, n) when ``want_grad`` (kind 0 sound: the active term, ties joint,
    x, r, t; 1 joint; 2 paper: the three marginal terms; ``consts`` the bounds' constants
    (C_joint, C_x, C_r, C_t)), and, when N0 ≥ 0, for the draws with q < N0 + 1 (⌊q⌋ ≤ N0: the
    resampling triggers) w♯ into the rows of ``W`` in draw order with their indices in
    ``trig``. a (N·n,) and M (N·n²,) flat; kexp = e^{L4}, L4 the (4, N) log-kernels. Returns
    the number of triggered draws. Reference: ``pcbf.sampled._sharp_numpy``."""
    N = c.shape[0]
    K = Y.shape[0] // len(like)
    V = np.empty(N)
    Eb = np.empty(N)
    mch = np.empty(4)
    sch = np.empty(4)
    exact = np.zeros(4, dtype=np.bool_)
    coef = np.zeros(5)
    Cb = np.empty(N if want_grad else 1)
    nt = 0
    for k in range(K):
        y = ld_vec(Y, k, like)
        nt = _draw_body(k, y, a, M, c, lw, kexp, L4, kind, consts, want_grad, N0, logS, q, G,
                        W, trig, V, Eb, mch, sch, exact, coef, Cb, nt)  # fmt: skip
    return nt


@_nb.njit(**_JIT)
def _draw_body(k, y, a, M, c, lw, kexp, L4, kind, consts, want_grad, N0, logS, q, G, W, trig,
               V, Eb, mch, sch, exact, coef, Cb, nt):  # pragma: no cover - jitted  # fmt: skip
    m = _v_pass(y, a, M, c, lw, V)
    tr = N0 >= 0
    E = W[nt] if tr else Eb
    s0, s2, sx, sr, st, sj = _e_pass(V, m, kexp[0], kexp[1], kexp[2], kexp[3], E)
    qk = (1.0 + 1e-9) * s0 * s0 / s2
    q[k] = qk
    ls0 = math.log(s0)
    sums = (sx, sr, st, sj)
    for ch in range(4):
        s = sums[ch]
        if s >= TINY:
            exact[ch] = False
            mch[ch] = m
            sch[ch] = s
            logS[k, ch] = math.log(s) - ls0
        else:
            mx, se = _lse_pass(V, L4[ch])
            exact[ch] = True
            mch[ch] = mx
            sch[ch] = se
            logS[k, ch] = (mx + math.log(se)) - (m + ls0)
    if want_grad:
        for i in range(5):
            coef[i] = 0.0
        if kind == 2:  # paper: the three marginal terms
            coef[0] = coef[1] = coef[2] = 1.0
            coef[4] = 3.0
        elif kind == 1:  # joint
            coef[3] = 1.0
            coef[4] = 1.0
        else:  # sound: the active term, ties in the order joint, x, r, t (numpy's argmax)
            best = consts[0] - logS[k, 3]
            act = 3
            for ch in range(3):
                v = consts[1 + ch] - logS[k, ch]
                if v > best:
                    best = v
                    act = ch
            coef[act] = 1.0
            coef[4] = 1.0
        al = (coef[0] / sch[0], coef[1] / sch[1], coef[2] / sch[2], coef[3] / sch[3])
        _coef_pass(V, E, kexp, L4, al, coef[4] / s0, mch, exact, Cb)
        g = _grad_pass(y, a, M, Cb)
        for i in range(len(g)):
            G[k, i] = g[i]
    if tr and qk < N0 + 1.0:
        for j in range(E.shape[0]):
            E[j] = E[j] / s0
        trig[nt] = k
        nt += 1
    return nt


# ============================================================================ ancestors
@_nb.njit(**_JIT_SUM)
def _cumsum_norm(w, cw):  # pragma: no cover - jitted
    # cw = cumsum(w) / its last entry (numpy's sequential cumsum, then the division)
    N = w.shape[0]
    s = 0.0
    for j in range(N):
        s += w[j]
        cw[j] = s
    tot = cw[N - 1]
    for j in range(N):
        cw[j] = cw[j] / tot


@_nb.njit(**_JIT)
def _systematic_row(w, u0, nk, cw, src, cnt):  # pragma: no cover - jitted
    # copies of particle j = #{m : cw_{j−1} ≤ U_m < cw_j}, U_m = (u0 + m)/nk: with
    # c_j = #{m : U_m < cw_j} = clip(⌈nk cw_j − u0⌉, 0, nk), cnt_j = c_j − c_{j−1}; the U_m at
    # or above cw_{N−1} = 1 (only by rounding) go to particle N − 1, as searchsorted + min do
    N = w.shape[0]
    _cumsum_norm(w, cw)
    prev = 0
    for j in range(N):
        cj = min(max(math.ceil(nk * cw[j] - u0), 0.0), float(nk))
        ci = int(cj)
        src[j] = j
        cnt[j] = ci - prev
        prev = ci
    cnt[N - 1] += nk - prev
    return N, nk


@_nb.njit(**_JIT)
def _paper_row(w, k, nk, ordered, src, cnt):  # pragma: no cover - jitted
    # the k largest weights (ties to the lower index), N_a = ⌊(1 + 1e-12) w_a N / w_eff⌋,
    # in descending weight order when ``ordered``, the copies cut at nk
    N = w.shape[0]
    if k >= N:
        th = -1.0  # every particle is among the k largest
        need = 0
    else:
        th = np.partition(w, N - k)[N - k]  # the k-th largest weight
        above = 0
        for j in range(N):
            above += 1 if w[j] > th else 0
        need = k - above
    ns = 0
    for j in range(N):
        if w[j] > th:
            src[ns] = j
            ns += 1
        elif w[j] == th and need > 0:
            src[ns] = j
            ns += 1
            need -= 1
    if ordered:
        ws = np.empty(ns)
        for i in range(ns):
            ws[i] = -w[src[i]]
        o = np.argsort(ws, kind="mergesort")  # descending weight, ties: lower index
        tmp = src[:ns].copy()
        for i in range(ns):
            src[i] = tmp[o[i]]
    weff = 0.0
    for i in range(ns):
        weff += w[src[i]]
    L = 0
    for i in range(ns):
        c = int(math.floor((1.0 + 1e-12) * w[src[i]] * N / weff))
        c = min(c, nk - L)
        cnt[i] = c
        L += c
    return ns, L


@_nb.njit(**_JIT)
def ancestors(W, u0, q, paper, nk, ordered, src, cnt, ns, L):
    """The copies of each triggered draw (module docstring): row t of ``W`` its weights w♯,
    u0[t] its systematic uniform, q[t] its (1 + 1e-9)/Σ w♯² (paper: the k = ⌊q⌋ largest are the
    sources); the copies in the observer's order are src[t, s] repeated cnt[t, s] times,
    s < ns[t], L[t] = Σ cnt (at most nk = N − round(fresh N)). Reference:
    ``pcbf.sampled._ancestors_numpy``."""
    cw = np.empty(W.shape[1])
    for t in range(W.shape[0]):
        if paper:
            ns[t], L[t] = _paper_row(W[t], int(math.floor(q[t])), nk, ordered, src[t], cnt[t])
        else:
            ns[t], L[t] = _systematic_row(W[t], u0[t], nk, cw, src[t], cnt[t])


@_nb.njit(**_JIT_SUM)
def copies_sums(src, cnt, ns, K, out):  # pragma: no cover - jitted
    """out[t, r] = Σ_{s < ns[t]} cnt[t, s] K[src[t, s], r]: the copies' sums of per-particle
    values K (N, R) — the jittered bound's means and second moments at a draw's own counts.
    Reference: the counts (``np.bincount`` of the ancestors) times K."""
    R = K.shape[1]
    for t in range(src.shape[0]):
        for r in range(R):
            out[t, r] = 0.0
        for s in range(ns[t]):
            a, c = src[t, s], float(cnt[t, s])
            for r in range(R):
                out[t, r] += c * K[a, r]


# ============================================================================ b(z') of a draw
@_nb.njit(inline="always")
def _reflect(v, lo, hi):  # pragma: no cover - jitted
    # as observer.filter._reflect: lo + mod(v − lo, 2L) folded at L; numpy's float mod is
    # v − lo itself on [0, 2L) (fmod is exact there), Python's % (numba's) elsewhere
    Lw = hi - lo
    u = v - lo
    if not (u >= 0.0 and u < 2.0 * Lw):
        u = u % (2.0 * Lw)  # fmod, then the divisor's sign: numpy's
    return lo + (2.0 * Lw - u if u > Lw else u)


@_nb.njit(**_JIT_SUM)
def _expand(src, cnt, ns, anc):  # pragma: no cover - jitted
    # the copies' sources in order: src[s] repeated cnt[s] times
    c = 0
    for s in range(ns):
        a = src[s]
        for _ in range(cnt[s]):
            anc[c] = a
            c += 1


@_nb.njit(inline="always")
def _fold(v, lo, Lw):  # pragma: no cover - jitted
    # _reflect for v − lo ∈ [0, 2L) (where numpy's mod is v − lo itself), without a branch
    u = v - lo
    return lo + (2.0 * Lw - u if u > Lw else u)


@_nb.njit(**_JIT_SUM)
def _jittered(x, r, t, anc, gauss, L, sds, dom, xs, rs, ts, cx, cr, ct, Gx, Gr, Gt):
    # the log-kernels of the copies' jittered θ (observer.filter._jitter) into G[0:L], in a
    # vectorised loop for the values whose reflection is a fold; returns how many r or t
    # values need numpy's mod (then _jittered_fix redoes those copies)
    sx, sr, st = sds
    R, rmin, rmax, tmin, tmax = dom
    n = len(xs)
    Lr, Lt = rmax - rmin, tmax - tmin
    gr_, gt_ = gauss[L * n : L * n + L], gauss[L * n + L : L * n + 2 * L]
    z = vsub(xs, xs)
    bad = 0
    for c in range(L):
        a = anc[c]
        xp = vaxpy(sx, ld_vec(gauss, c, xs), ld_vec(x, a, xs))
        nrm = math.sqrt(sq_norm(xp))
        f = min(max(2.0 * R - nrm, 0.0), R) / nrm
        xp = vaxpy(f if nrm > R else 1.0, xp, z)  # x · 1 = x: unchanged inside the ball
        rv = r[a] + sr * gr_[c]
        tv = t[a] + st * gt_[c]
        ur, ut = rv - rmin, tv - tmin
        bad += (0 if (ur >= 0.0) & (ur < 2.0 * Lr) & (ut >= 0.0) & (ut < 2.0 * Lt) else 1)
        rp = _fold(rv, rmin, Lr)
        tp = _fold(tv, tmin, Lt)
        Gx[c] = sq_norm(vsub(xp, xs)) * cx
        Gr[c] = (rp - rs) * (rp - rs) * cr
        Gt[c] = (tp - ts) * (tp - ts) * ct
    return bad


@_nb.njit(**_JIT)
def _jittered_fix(r, t, anc, gauss, L, sds, dom, n, rs, ts, cr, ct, Gr, Gt):
    # pragma: no cover - jitted
    # the copies whose r or t left [lo, lo + 2L): the reflection with numpy's mod
    _, sr, st = sds
    _, rmin, rmax, tmin, tmax = dom
    gr_, gt_ = gauss[L * n : L * n + L], gauss[L * n + L : L * n + 2 * L]
    for c in range(L):
        a = anc[c]
        rv = r[a] + sr * gr_[c]
        tv = t[a] + st * gt_[c]
        if not (rv - rmin >= 0.0 and rv - rmin < 2.0 * (rmax - rmin)):
            rp = _reflect(rv, rmin, rmax)
            Gr[c] = (rp - rs) * (rp - rs) * cr
        if not (tv - tmin >= 0.0 and tv - tmin < 2.0 * (tmax - tmin)):
            tp = _reflect(tv, tmin, tmax)
            Gt[c] = (tp - ts) * (tp - ts) * ct


def _scale_div(g, nrm, rad):  # pragma: no cover - replaced by its overload in numba code
    raise TypeError("_scale_div runs only inside numba-compiled code")


@overload(_scale_div, inline="always")
def _scale_div_nb(g, nrm, rad):
    # (g / ‖g‖) · rad, coordinate by coordinate as numpy evaluates g /= norm; g * rad
    if g.count == 2:
        return lambda g, nrm, rad: ((g[0] / nrm) * rad, (g[1] / nrm) * rad)
    return lambda g, nrm, rad: ((g[0] / nrm) * rad, (g[1] / nrm) * rad, (g[2] / nrm) * rad)


@_nb.njit(**_JIT)
def _fresh(nf, o, gauss, unif, dom, xs, rs, ts, cx, cr, ct, Gx, Gr, Gt):  # pragma: no cover
    # π's draws as Domain.sample makes them (x = g/‖g‖ · R U^{1/n}, r and t uniform), their
    # log-kernels into G[o:o + nf]
    R, rmin, rmax, tmin, tmax = dom
    n = len(xs)
    inv_n = 1.0 / n
    for f in range(nf):
        g = ld_vec(gauss, f, xs)
        u = unif[f]
        rad = R * (math.sqrt(u) if n == 2 else u**inv_n)  # numpy's ** 0.5 is sqrt
        xp = _scale_div(g, math.sqrt(sq_norm(g)), rad)
        rp = rmin + (rmax - rmin) * unif[nf + f]
        tp = tmin + (tmax - tmin) * unif[2 * nf + f]
        Gx[o + f] = sq_norm(vsub(xp, xs)) * cx
        Gr[o + f] = (rp - rs) * (rp - rs) * cr
        Gt[o + f] = (tp - ts) * (tp - ts) * ct


@_nb.njit(**_JIT_SUM)
def _exp_sums(Gx, Gr, Gt, m):  # pragma: no cover - jitted
    # Σ γ_x, Σ γ_r, Σ γ_t, Σ γ_x γ_r γ_t over G[0:m] (vectorised)
    s0 = s1 = s2 = s3 = 0.0
    for j in range(m):
        ex, er, et = vexp(Gx[j]), vexp(Gr[j]), vexp(Gt[j])
        s0 += ex
        s1 += er
        s2 += et
        s3 += ex * er * et
    return s0, s1, s2, s3


@_nb.njit(**_JIT_SUM)
def _count_sums(kexp, src, cnt, ns):  # pragma: no cover - jitted
    # Σ_s cnt_s γ_ν(θ_src_s), ν = x, r, t, joint (copies without jitter)
    s0 = s1 = s2 = s3 = 0.0
    for s in range(ns):
        a = src[s]
        c = float(cnt[s])
        s0 += c * kexp[0, a]
        s1 += c * kexp[1, a]
        s2 += c * kexp[2, a]
        s3 += c * kexp[3, a]
    return s0, s1, s2, s3


@_nb.njit(**_JIT_SUM)
def _lse_counts(L4ch, src, cnt, ns, G, m):  # pragma: no cover - jitted
    # log(Σ_s cnt_s e^{L4ch[src_s]} + Σ_{f<m} e^{G_f}), by the largest exponent
    km = fkey(-np.inf)
    for s in range(ns):
        v = L4ch[src[s]] if cnt[s] > 0 else -np.inf
        km = max(km, fkey(v))
    for f in range(m):
        km = max(km, fkey(G[f]))
    mx = fkey_inv(km)
    tot = 0.0
    for s in range(ns):
        tot += cnt[s] * vexp(L4ch[src[s]] - mx)
    for f in range(m):
        tot += vexp(G[f] - mx)
    return mx + math.log(tot)


@_nb.njit(**_JIT)
def resampled_log_S(x, r, t, L4, kexp, src, cnt, ns, L, gauss, unif, jit, sds, dom, task,
                    coefs, logS):  # fmt: skip
    """log S_ν(z'_t) (ν = x, r, t, joint) of each triggered draw t into ``logS`` (T, 4): the
    copies (src, cnt, ns, L of :func:`ancestors`; jittered when ``jit`` with sds = (s_x, s_r,
    s_t) and the normals gauss[t, :L(n+2)]: x, then r, then t), then N − L[t] fresh particles
    from the normals after them and the uniforms unif[t] (radii, r, t); uniform weights 1/N.
    x (N·n,) flat, r, t (N,); dom = (R, r_min, r_max, t_min, t_max), task = θ* as (x*, r*, t*),
    coefs = −1/(4σ_ν²). Reference: ``pcbf.sampled._resampled_numpy``."""
    N = r.shape[0]
    xs = task[0]
    rs, ts = task[1], task[2]
    cx, cr, ct = coefs
    Gx = np.empty(N)
    Gr = np.empty(N)
    Gt = np.empty(N)
    anc = np.empty(N, dtype=np.int64)
    lN = math.log(N)
    for i in range(src.shape[0]):
        Li = L[i]
        nf = N - Li
        if jit:
            _expand(src[i], cnt[i], ns[i], anc)
            if _jittered(x, r, t, anc, gauss[i], Li, sds, dom, xs, rs, ts, cx, cr, ct, Gx, Gr,
                         Gt):  # fmt: skip
                _jittered_fix(r, t, anc, gauss[i], Li, sds, dom, len(xs), rs, ts, cr, ct, Gr, Gt)
            _fresh(nf, Li, gauss[i, Li * len(xs) + 2 * Li :], unif[i], dom, xs, rs, ts, cx, cr,
                   ct, Gx, Gr, Gt)  # fmt: skip
            sums = _exp_sums(Gx, Gr, Gt, N)
        else:
            _fresh(nf, 0, gauss[i], unif[i], dom, xs, rs, ts, cx, cr, ct, Gx, Gr, Gt)
            a0, a1, a2, a3 = _count_sums(kexp, src[i], cnt[i], ns[i])
            b0, b1, b2, b3 = _exp_sums(Gx, Gr, Gt, nf)
            sums = (a0 + b0, a1 + b1, a2 + b2, a3 + b3)
        for ch in range(4):
            if sums[ch] >= TINY:
                logS[i, ch] = math.log(sums[ch]) - lN
                continue
            if ch == 3:  # the joint exponents into Gx (x is done)
                for j in range(N if jit else nf):
                    Gx[j] = Gx[j] + Gr[j] + Gt[j]
            Gc = Gx if (ch == 0 or ch == 3) else (Gr if ch == 1 else Gt)
            if jit:
                logS[i, ch] = _lse_counts(L4[ch], src[i], cnt[i], 0, Gc, N) - lN
            else:
                logS[i, ch] = _lse_counts(L4[ch], src[i], cnt[i], ns[i], Gc, nf) - lN


# ============================================================================ the copies' tails
@_nb.njit(**_JIT)
def tail_table(D2, lpout, lgc, lgq, coef, cterm, ks, codes, slack, out):  # pragma: no cover
    """out[r, g, j] ≥ P[f_r(θ'_j) > e^{−g}] (:func:`pcbfopt.pcbf.jitter_tail.tail_table`):
    per particle j and block b (x, r, t) the log-moments log min(1, (G_k + min(P[out], H_k))
    (1 + slack)) from its squared distance D2[b, j], log P[out] lpout[b, j] and the constants
    of :func:`pcbfopt.pcbf.jitter_point.block_constants` (lgc, lgq (3, K); coef, cterm
    (3, K, B)); then per term (codes: 0 Γ, the sum of the three blocks; 1, 2, 3 one block) and
    level g the best k: min(1, e^{min_k (log m_k + k g)}); column g = 0 is 0. Reference: the
    numpy :func:`~pcbfopt.pcbf.jitter_tail.tail_table`."""
    K, B = lgc.shape[1], coef.shape[2]
    R, G, m = out.shape
    lm = np.empty((4, K))
    ls = math.log1p(slack)
    for j in range(m):
        for b in range(3):
            d2 = D2[b, j]
            for i in range(K):
                lg = lgc[b, i] - d2 * lgq[b, i]
                h = math.inf
                for q in range(B):
                    h = min(h, coef[b, i, q] * d2 + cterm[b, i, q])
                lo = min(lpout[b, j], h)
                hi_, lo_ = (lg, lo) if lg >= lo else (lo, lg)
                v = hi_ + math.log1p(math.exp(lo_ - hi_)) if lo_ > -math.inf else hi_
                lm[b + 1, i] = min(v + ls, 0.0)
        for i in range(K):
            lm[0, i] = lm[1, i] + lm[2, i] + lm[3, i]
        for r in range(R):
            c = codes[r]
            out[r, 0, j] = 0.0
            for g in range(1, G):
                best = math.inf
                for i in range(K):
                    best = min(best, lm[c, i] + ks[i] * g)
                out[r, g, j] = math.exp(min(best, 0.0))


@_nb.njit(**_JIT)
def tail_levels(src, cnt, ns, col, table, pf, F, use, eta1, g_out):  # pragma: no cover
    """g_out[t, r]: the largest g with Σ_{s < ns[t]} cnt[t, s] table[r, g, col[src[t, s]]] +
    F[t] pf[r, g] ≤ eta1, by bisection over g (the sum grows with g; g = 0, whose column is 0,
    always qualifies); 0 where use[t, r] is False. Reference:
    :func:`pcbfopt.pcbf.jitter_tail.tail_levels`."""
    R, G = table.shape[0], table.shape[1]
    for t in range(src.shape[0]):
        for r in range(R):
            lo, hi = 0, G
            if not use[t, r]:
                hi = 1
            while hi - lo > 1:
                mid = (lo + hi) // 2
                s = F[t] * pf[r, mid]
                for q in range(ns[t]):
                    s += cnt[t, q] * table[r, mid, col[src[t, q]]]
                if s <= eta1:
                    lo = mid
                else:
                    hi = mid
            g_out[t, r] = lo
