"""The branch and bound's per-cell sums over the particles (numba; imported only with it).

Reference: :func:`pcbfopt.pcbf.certify._sums_numpy` (the same sums as numpy expressions over
(cells × particles)); the tests compare both. Per cell k (threaded over cells), in
structure-of-arrays form: ℓ_j(y₀) and g_j(y₀) = M_j(a_j − y₀) with their maximum; the weights
E0_j = e^{v_j − max v} (v = log w + ℓ) and ḡ; U = g − ḡ, δ⁺, δ⁻ and the maxima of v ± δ; the
E0p/E0m-weighted features; then every (feature, channel) sum as one dot product over the
particles with the kernel row K_t[ch] (K_t = the (4, N) transpose of the kernels). fastmath
allows only reassociation/contraction (no finite-math assumptions), so the dot products
vectorise; sums then differ from the reference's order by rounding only (tested to 1e-11).
Exponents below ``flush`` are raised to it (as in the reference). Every pass runs over a
contiguous row of particles, with the exponentials and maxima of :mod:`pcbfopt._compiled.vmath`
(``vexp``, order keys), so the passes vectorise: 14–18 ns a (cell, particle) pair on one core
against 39–45 ns with libm's ``exp`` and a particle's n coordinates in the inner loop.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pcbfopt._compiled.vmath import fkey, fkey_inv, vexp

#: fastmath flags: reassociation and contraction only (NaN/inf semantics kept; never "nsz" with
#: ``vexp`` inlined: LLVM then folds its rounding step away, :mod:`pcbfopt._compiled.vmath`).
_FM = {"reassoc", "contract"}


@numba.njit(cache=True)
def particle_rows(A, M):  # pragma: no cover
    """The particles' centres A (N, n) and curvatures M (N, n, n) with the particle index last,
    (n, N) and (n, n, N): every pass of :func:`centre_brackets` is then a loop over contiguous
    rows, which LLVM vectorises."""
    N, n = A.shape
    AT = np.empty((n, N))
    MT = np.empty((n, n, N))
    for j in range(N):
        for i in range(n):
            AT[i, j] = A[j, i]
            for l in range(n):
                MT[i, l, j] = M[j, i, l]
    return AT, MT


@numba.njit(cache=True, inline="always")
def _row_max(x, N):  # pragma: no cover
    """max_j x_j, on order keys (an integer max reduction vectorises, a float one does not)."""
    m = fkey(-np.inf)
    for j in range(N):
        m = max(m, fkey(x[j]))
    return fkey_inv(m)


# not inlined: one call per cell, compiled with its own fastmath flags whatever the caller's
@numba.njit(cache=True, fastmath=_FM)
def centre_brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, G, U, L, e0, tp,
                    tm):  # pragma: no cover
    """Cell k (centre y₀, half-widths vl ≤ 0 ≤ vh, r2 its squared radius) against the particles
    (AT, MT of :func:`particle_rows`, lwc = log w + c, dneg/dpos the curvature bounds), into
    the (n, N) and (N,) buffers: G_j = g_j(y₀) = M_j(a_j − y₀), U_j = g_j − ḡ,
    L_j = log w_j + ℓ_j(y₀) = lwc_j − ½(y₀ − a_j)ᵀM_j(y₀ − a_j), e0_j = e^{max(L_j − max L,
    flush)}, and the brackets of log w_j + ℓ_j(y) on the cell tp = L + δ⁺, tm = L − δ⁻, with
    Σ_i max(U vh, U vl) = a + b and −Σ_i min(U vh, U vl) = a − b for a = Σ_i |U_i| (vh − vl)_i/2,
    b = Σ_i U_i (vh + vl)_i/2 (as the reference). Returns (max L, Σ e0, ḡ (n,), max tp,
    max tm)."""
    n, N = AT.shape
    for i in range(n):  # U = y₀ − a first
        c = y0[k, i]
        for j in range(N):
            U[i, j] = c - AT[i, j]
    L[:] = 0.0
    for i in range(n):
        G[i] = 0.0
        for l in range(n):
            for j in range(N):
                G[i, j] -= MT[i, l, j] * U[l, j]
        for j in range(N):
            L[j] += U[i, j] * G[i, j]
    for j in range(N):
        L[j] = lwc[j] + 0.5 * L[j]
    m0 = _row_max(L, N)
    S0 = 0.0
    for j in range(N):
        e = vexp(max(L[j] - m0, flush))
        e0[j] = e
        S0 += e
    gs = np.empty(n)
    for i in range(n):
        s = 0.0
        for j in range(N):
            s += e0[j] * G[i, j]
        gs[i] = s / S0
    tp[:] = 0.0  # a, then the brackets
    tm[:] = 0.0  # b
    for i in range(n):
        hw = 0.5 * (vh[k, i] - vl[k, i])
        hs = 0.5 * (vh[k, i] + vl[k, i])
        g = gs[i]
        for j in range(N):
            u = G[i, j] - g
            U[i, j] = u
            tp[j] += abs(u) * hw
            tm[j] += u * hs
    r2k = r2[k]
    for j in range(N):
        a = tp[j]
        b = tm[j]
        tp[j] = L[j] + (a + b) + 0.5 * dneg[j] * r2k
        tm[j] = L[j] - ((a - b) + 0.5 * dpos[j] * r2k)
    return m0, S0, gs, _row_max(tp, N), _row_max(tm, N)


@numba.njit(parallel=True, cache=True, fastmath=_FM)
def cell_sums(y0, vl, vh, r2, A, M, lwc, dneg, dpos, norm, dnorm, Kt, flush):  # pragma: no cover
    K, n = y0.shape
    N = A.shape[0]
    F = 2 * n + 8
    AT, MT = particle_rows(A, M)
    X = np.zeros((K, F, 4))
    m0o = np.empty(K)
    S0o = np.empty(K)
    gbo = np.empty((K, n))
    m0po = np.empty(K)
    m0mo = np.empty(K)
    deno = np.empty(K)
    hM0o = np.empty(K)
    for k in numba.prange(K):
        G = np.empty((n, N))
        U = np.empty((n, N))
        L = np.empty(N)
        W = np.empty((F, N))
        # W[0] = E0; W[1 + n], W[7 + 2n] the exponents v + δ⁺, v − δ⁻ (staged)
        m0, S0, gs, m0p, m0m = centre_brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos,
                                               flush, G, U, L, W[0], W[1 + n], W[7 + 2 * n])
        for i in range(n):
            for j in range(N):
                W[1 + i, j] = W[0, j] * G[i, j]
        W[2 + n] = 0.0  # ‖U_j‖²
        for i in range(n):
            for j in range(N):
                W[2 + n, j] += U[i, j] * U[i, j]
        rr = math.sqrt(r2[k])
        den = 0.0
        hM0 = 0.0
        for j in range(N):
            ep = vexp(max(W[1 + n, j] - m0p, flush))
            em = vexp(max(W[7 + 2 * n, j] - m0m, flush))
            u2 = W[2 + n, j]
            nr = norm[j] * rr
            den += em
            hM0 += ep * dnorm[j]
            W[1 + n, j] = ep
            W[2 + n, j] = ep * u2
            W[3 + 2 * n, j] = ep * nr * nr
            W[4 + 2 * n, j] = ep * nr * math.sqrt(u2)
            W[5 + 2 * n, j] = ep * nr
            W[6 + 2 * n, j] = ep * dnorm[j]
            W[7 + 2 * n, j] = em
        for i in range(n):
            for j in range(N):
                W[3 + n + i, j] = W[1 + n, j] * U[i, j]
        for f in range(F):  # the four channels' dot products in one pass over the row
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for j in range(N):
                w = W[f, j]
                s0 += w * Kt[0, j]
                s1 += w * Kt[1, j]
                s2 += w * Kt[2, j]
                s3 += w * Kt[3, j]
            X[k, f, 0] = s0
            X[k, f, 1] = s1
            X[k, f, 2] = s2
            X[k, f, 3] = s3
        m0o[k] = m0
        S0o[k] = S0
        for i in range(n):
            gbo[k, i] = gs[i]
        m0po[k] = m0p
        m0mo[k] = m0m
        deno[k] = den
        hM0o[k] = hM0
    return m0o, S0o, gbo, m0po, m0mo, deno, hM0o, X
