"""The branch and bound's per-cell sums over the particles (numba; imported only with it).

Reference: :func:`pcbfopt.pcbf.certify._sums_numpy` (the same sums as numpy expressions over
(cells × particles)); the tests compare both. Per cell k (threaded over cells), four sweeps
over the particles: ℓ_j(y₀) and g_j(y₀) = M_j(a_j − y₀) with their maximum; the weights
E0_j = e^{v_j − max v} (v = log w + ℓ), ḡ and the E0-sums against the kernels; U = g − ḡ,
δ⁺, δ⁻ and the maxima of v ± δ; then the E0p/E0m-sums. Exponents below ``flush`` are raised
to it (as in the reference).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(parallel=True, cache=True, fastmath=False)
def cell_sums(y0, vl, vh, r2, A, M, lwc, dneg, dpos, norm, dnorm, Kexp, flush):  # pragma: no cover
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
        acc = np.zeros((F, 4))
        L = np.empty(N)
        G = np.empty((N, n))
        Tp = np.empty(N)
        Tm = np.empty(N)
        U2 = np.empty(N)
        m0 = -np.inf
        for j in range(N):
            q = 0.0
            for i in range(n):
                s = 0.0
                for l in range(n):
                    s += M[j, i, l] * (y0[k, l] - A[j, l])
                G[j, i] = -s
                q += (y0[k, i] - A[j, i]) * s
            L[j] = lwc[j] - 0.5 * q
            if L[j] > m0:
                m0 = L[j]
        S0 = 0.0
        gs = np.zeros(n)
        for j in range(N):
            e0 = math.exp(max(L[j] - m0, flush))
            S0 += e0
            for i in range(n):
                gs[i] += e0 * G[j, i]
            for ch in range(4):
                kv = e0 * Kexp[j, ch]  # noqa: E501
                acc[0, ch] += kv
                for i in range(n):
                    acc[1 + i, ch] += kv * G[j, i]
        for i in range(n):
            gs[i] /= S0
        m0p = -np.inf
        m0m = -np.inf
        for j in range(N):
            lu = 0.0
            ld = 0.0
            u2 = 0.0
            for i in range(n):
                u = G[j, i] - gs[i]
                a = u * vh[k, i]
                b = u * vl[k, i]
                lu += max(a, b)
                ld -= min(a, b)
                u2 += u * u
            U2[j] = u2
            Tp[j] = L[j] + lu + 0.5 * dneg[j] * r2[k]
            Tm[j] = L[j] - (ld + 0.5 * dpos[j] * r2[k])
            if Tp[j] > m0p:
                m0p = Tp[j]
            if Tm[j] > m0m:
                m0m = Tm[j]
        den = 0.0
        hM0 = 0.0
        rr = math.sqrt(r2[k])
        for j in range(N):
            ep = math.exp(max(Tp[j] - m0p, flush))
            em = math.exp(max(Tm[j] - m0m, flush))
            den += em
            hM0 += ep * dnorm[j]
            nr = norm[j] * rr
            un = math.sqrt(U2[j])
            for ch in range(4):
                kv = Kexp[j, ch]
                pk = ep * kv
                acc[1 + n, ch] += pk
                acc[2 + n, ch] += pk * U2[j]
                for i in range(n):
                    acc[3 + n + i, ch] += pk * (G[j, i] - gs[i])
                acc[3 + 2 * n, ch] += pk * nr * nr
                acc[4 + 2 * n, ch] += pk * nr * un
                acc[5 + 2 * n, ch] += pk * nr
                acc[6 + 2 * n, ch] += pk * dnorm[j]
                acc[7 + 2 * n, ch] += em * kv
        for f in range(F):
            for ch in range(4):
                X[k, f, ch] = acc[f, ch]
        m0o[k] = m0
        S0o[k] = S0
        for i in range(n):
            gbo[k, i] = gs[i]
        m0po[k] = m0p
        m0mo[k] = m0m
        deno[k] = den
        hM0o[k] = hM0
    return m0o, S0o, gbo, m0po, m0mo, deno, hM0o, X
