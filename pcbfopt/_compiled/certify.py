"""The branch and bound's per-cell sums over the particles (numba; imported only with it).

Reference: :func:`pcbfopt.pcbf.certify._sums_numpy` (the same sums as numpy expressions over
(cells × particles)); the tests compare both. Per cell k (threaded over cells), in
structure-of-arrays form: ℓ_j(y₀) and g_j(y₀) = M_j(a_j − y₀) with their maximum; the weights
E0_j = e^{v_j − max v} (v = log w + ℓ) and ḡ; U = g − ḡ, δ⁺, δ⁻ and the maxima of v ± δ; the
E0p/E0m-weighted features; then every (feature, channel) sum as one dot product over the
particles with the kernel row K_t[ch] (K_t = the (4, N) transpose of the kernels). fastmath
allows only reassociation/contraction (no finite-math assumptions), so the dot products
vectorise; sums then differ from the reference's order by rounding only (tested to 1e-11).
Exponents below ``flush`` are raised to it (as in the reference).
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: fastmath flags: reassociation and contraction only (NaN/inf semantics kept).
_FM = {"reassoc", "contract", "arcp", "nsz"}


@numba.njit(cache=True, fastmath=_FM, inline="always")
def _dot(a, b, N):  # pragma: no cover
    """Σ_j a_j b_j (a reduction LLVM may vectorise under reassociation)."""
    s = 0.0
    for j in range(N):
        s += a[j] * b[j]
    return s


@numba.njit(cache=True, fastmath=_FM, inline="always")
def _ell_and_g(k, y0, A, M, lwc, L, G):  # pragma: no cover
    """Cell k's centre y₀: L_j = log w_j + c_j − ½(y₀ − a_j)ᵀM_j(y₀ − a_j) = log w_j + ℓ_j(y₀)
    and G[:, j] = g_j(y₀) = M_j(a_j − y₀); returns max_j L_j."""
    n = y0.shape[1]
    m0 = -np.inf
    for j in range(A.shape[0]):
        q = 0.0
        for i in range(n):
            s = 0.0
            for l in range(n):
                s += M[j, i, l] * (y0[k, l] - A[j, l])
            G[i, j] = -s
            q += (y0[k, i] - A[j, i]) * s
        L[j] = lwc[j] - 0.5 * q
        m0 = max(m0, L[j])
    return m0


@numba.njit(parallel=True, cache=True, fastmath=_FM)
def cell_sums(y0, vl, vh, r2, A, M, lwc, dneg, dpos, norm, dnorm, Kt, flush):  # pragma: no cover
    K, n = y0.shape
    N = A.shape[0]
    F = 2 * n + 8
    X = np.zeros((K, F, 4))
    m0o = np.empty(K)
    S0o = np.empty(K)
    gbo = np.empty((K, n))
    m0po = np.empty(K)
    m0mo = np.empty(K)
    deno = np.empty(K)
    hM0o = np.empty(K)
    for k in numba.prange(K):
        L = np.empty(N)
        G = np.empty((n, N))
        W = np.empty((F, N))
        m0 = _ell_and_g(k, y0, A, M, lwc, L, G)
        S0 = 0.0
        for j in range(N):
            e0 = math.exp(max(L[j] - m0, flush))
            W[0, j] = e0
            S0 += e0
        gs = np.empty(n)
        for i in range(n):
            s = 0.0
            for j in range(N):
                t = W[0, j] * G[i, j]
                W[1 + i, j] = t
                s += t
            gs[i] = s / S0
        m0p = -np.inf
        m0m = -np.inf
        r2k = r2[k]
        for j in range(N):
            lu = 0.0
            ld = 0.0
            u2 = 0.0
            for i in range(n):
                u = G[i, j] - gs[i]
                a = u * vh[k, i]
                b = u * vl[k, i]
                lu += max(a, b)
                ld -= min(a, b)
                u2 += u * u
            tp = L[j] + lu + 0.5 * dneg[j] * r2k
            tm = L[j] - (ld + 0.5 * dpos[j] * r2k)
            W[1 + n, j] = tp  # staged: the exponents
            W[7 + 2 * n, j] = tm
            W[2 + n, j] = u2
            m0p = max(m0p, tp)
            m0m = max(m0m, tm)
        rr = math.sqrt(r2k)
        den = 0.0
        hM0 = 0.0
        for j in range(N):
            ep = math.exp(max(W[1 + n, j] - m0p, flush))
            em = math.exp(max(W[7 + 2 * n, j] - m0m, flush))
            u2 = W[2 + n, j]
            nr = norm[j] * rr
            den += em
            hM0 += ep * dnorm[j]
            W[1 + n, j] = ep
            W[2 + n, j] = ep * u2
            for i in range(n):
                W[3 + n + i, j] = ep * (G[i, j] - gs[i])
            W[3 + 2 * n, j] = ep * nr * nr
            W[4 + 2 * n, j] = ep * nr * math.sqrt(u2)
            W[5 + 2 * n, j] = ep * nr
            W[6 + 2 * n, j] = ep * dnorm[j]
            W[7 + 2 * n, j] = em
        for f in range(F):
            for ch in range(4):
                X[k, f, ch] = _dot(W[f], Kt[ch], N)
        m0o[k] = m0
        S0o[k] = S0
        for i in range(n):
            gbo[k, i] = gs[i]
        m0po[k] = m0p
        m0mo[k] = m0m
        deno[k] = den
        hM0o[k] = hM0
    return m0o, S0o, gbo, m0po, m0mo, deno, hM0o, X
