"""Clarabel's active-set polish (:func:`pcbfopt.solvers.clarabel_.polish`) as one numba call.

The numpy form is a few dozen small array operations (~10 µs for a step program, a quarter of
clarabel's own solve); this is the same algorithm, step for step, on the same dense data, used
when numba is importable. The residual check that ends the polish stays in Python (it is
pcbfopt's :meth:`~pcbfopt.program.cone.Program.residual`). ``tests/test_backends.py`` checks the two
forms against each other.
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np

from pcbfopt._compiled.kkt import primal_kkt as _primal_kkt

__all__ = ["polish_core", "cone_duals"]


@_nb.njit(cache=True)
def _norm(v):
    s = 0.0
    for e in v:
        s += e * e
    return math.sqrt(s)


@_nb.njit(cache=True)
def _mv(M, v):
    """M @ v by loops: BLAS calls cost more than the products of these tiny matrices."""
    out = np.empty(M.shape[0])
    for i in range(M.shape[0]):
        e = 0.0
        for j in range(M.shape[1]):
            e += M[i, j] * v[j]
        out[i] = e
    return out


@_nb.njit(cache=True)
def _gesv(K, rhs):
    """(ok, x) with K x = rhs by Gaussian elimination with partial pivoting (the algorithm of
    LAPACK's dgesv, without its call overhead); ok False on an exactly zero pivot (singular,
    where dgesv reports info > 0)."""
    n = K.shape[0]
    M = K.copy()
    x = rhs.copy()
    for c in range(n):
        p = c
        best = abs(M[c, c])
        for r in range(c + 1, n):
            a = abs(M[r, c])
            if a > best:
                best = a
                p = r
        if best == 0.0:
            return False, x
        if p != c:
            for j in range(n):
                t = M[c, j]
                M[c, j] = M[p, j]
                M[p, j] = t
            t = x[c]
            x[c] = x[p]
            x[p] = t
        inv = 1.0 / M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] * inv
            if f != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        t = x[c]
        for j in range(c + 1, n):
            t -= M[c, j] * x[j]
        x[c] = t / M[c, c]
    return True, x


@_nb.njit(cache=True)
def polish_core(A, b, P, q, x, z, m_eq, m_nn, soc_dims, tau, gscale):  # noqa: C901
    """(ok, x, z) of the polish before its residual check; ok False: keep the IPM answer."""
    nv = x.shape[0]
    sl = b - _mv(A, x)
    n_act = 0
    act = np.empty(m_nn, dtype=np.int64)
    for i in range(m_eq, m_eq + m_nn):
        if sl[i] <= tau:
            act[n_act] = i
            n_act += 1
    act = act[:n_act]
    nlin = m_eq + n_act
    ncone = soc_dims.shape[0]
    quad_i = np.empty(ncone, dtype=np.int64)
    quad_k = np.empty(ncone, dtype=np.int64)
    apex_i = np.empty(ncone, dtype=np.int64)
    apex_k = np.empty(ncone, dtype=np.int64)
    nq = 0
    na = 0
    n_apex_rows = 0
    i = m_eq + m_nn
    for c in range(ncone):
        k = soc_dims[c]
        nvv = _norm(sl[i + 1:i + k])
        if sl[i] - nvv <= tau:
            if nvv > 1e3 * tau:
                quad_i[nq] = i
                quad_k[nq] = k
                nq += 1
            else:
                apex_i[na] = i
                apex_k[na] = k
                na += 1
                n_apex_rows += k
        i += k
    nl = nlin + n_apex_rows
    m = nl + nq
    if m == 0:
        return False, x, z
    rows = np.empty(nl, dtype=np.int64)
    for r in range(m_eq):
        rows[r] = r
    rows[m_eq:nlin] = act
    p = nlin
    for c in range(na):
        for r in range(apex_k[c]):
            rows[p] = apex_i[c] + r
            p += 1
    L = np.empty((nl, nv))
    bL = np.empty(nl)
    mu = np.empty(m)
    for r in range(nl):
        L[r] = A[rows[r]]
        bL[r] = b[rows[r]]
        mu[r] = z[rows[r]]
    for j in range(nq):
        mu[nl + j] = z[quad_i[j]] / max(sl[quad_i[j]], 1e-300)
    xk = x.copy()
    K = np.zeros((nv + m, nv + m))
    K[nv:nv + nl, :nv] = L
    K[:nv, nv:nv + nl] = L.T
    err = math.inf
    prev = math.inf
    c_ = np.empty(m)
    for _ in range(4):
        c_[:nl] = _mv(L, xk) - bL
        H = P.copy()
        for j in range(nq):
            i0, k = quad_i[j], quad_k[j]
            Aq = A[i0:i0 + k]
            si = b[i0:i0 + k] - _mv(Aq, xk)
            ds = si.copy()
            ds[0] = -ds[0]
            dot = 0.0
            for r in range(k):
                dot += si[r] * ds[r]
            c_[nl + j] = 0.5 * dot
            w = mu[nl + j]
            for a in range(nv):
                Jja = 0.0
                for r in range(k):
                    Jja -= Aq[r, a] * ds[r]
                K[nv + nl + j, a] = Jja
                K[a, nv + nl + j] = Jja
                for c2 in range(nv):  # H += w · Aqᵀ diag(−1, 1, …, 1) Aq
                    e = -Aq[0, a] * Aq[0, c2]
                    for r in range(1, k):
                        e += Aq[r, a] * Aq[r, c2]
                    H[a, c2] += w * e
        r_stat = _mv(P, xk) + q
        for r in range(nv):
            for j in range(m):
                r_stat[r] += K[r, nv + j] * mu[j]
        err = max(np.abs(r_stat).max(), np.abs(c_).max())
        if err <= 1e-13 * gscale or err > 0.1 * prev:  # converged, or at the rounding floor
            break
        prev = err
        K[:nv, :nv] = H
        rhs = -np.concatenate((r_stat, c_))
        ok, step = _gesv(K, rhs)
        if not ok:  # singular: least squares, as the numpy form
            step = np.linalg.lstsq(K, rhs, rcond=np.finfo(np.float64).eps * (nv + m))[0]
        xk = xk + step[:nv]
        mu = mu + step[nv:]
    if not err <= 1e-10 * gscale:
        return False, x, z
    for e in xk:
        if not math.isfinite(e):
            return False, x, z
    if np.abs(xk - x).max() > 1e-3 * (1.0 + np.abs(x).max()):
        return False, x, z
    scale_mu = 1.0 + np.abs(mu).max()
    for r in range(m_eq, nlin):
        if mu[r] < -1e-9 * scale_mu:
            return False, x, z
    for r in range(nl, m):
        if mu[r] < -1e-9 * scale_mu:
            return False, x, z
    zn = np.zeros_like(z)
    for r in range(nlin):
        zn[rows[r]] = mu[r]
    for r in act:
        zn[r] = max(zn[r], 0.0)
    pos = nlin
    for c in range(na):
        i0, k = apex_i[c], apex_k[c]
        zi = mu[pos:pos + k].copy()
        pos += k
        if not np.any(A[i0] != 0.0):  # a ball's constant t-row: its multiplier is free
            zi[0] = _norm(zi[1:])
        if zi[0] < _norm(zi[1:]) - 1e-9 * scale_mu:
            return False, x, z
        zn[i0:i0 + k] = zi
    sl = b - _mv(A, xk)
    for j in range(nq):
        i0, k = quad_i[j], quad_k[j]
        lam = max(mu[nl + j], 0.0)
        zn[i0] = lam * sl[i0]
        for r in range(i0 + 1, i0 + k):
            zn[r] = -lam * sl[r]
    return True, xk, zn


@_nb.njit(cache=True)
def cone_duals(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1, z, m_eq, m_in, ubi, lbi):
    """pcbfopt's bound duals from clarabel's stacked ``z = (eq, ineq, ub, lb, cones…)`` (the
    finite bounds' entries scattered into zeros of length nv, as ``clarabel_._duals``) and
    :func:`pcbfopt._compiled.kkt.primal_kkt` on ``(x, y)``: ``(ub, lb, residual, objective, worst,
    ymax)``."""
    nv = x.shape[0]
    ub = np.zeros(nv)
    lb = np.zeros(nv)
    o = m_eq + m_in
    for j in range(ubi.shape[0]):
        ub[ubi[j]] = z[o + j]
    o += ubi.shape[0]
    for j in range(lbi.shape[0]):
        lb[lbi[j]] = z[o + j]
    o += lbi.shape[0]
    res, obj, worst, ymax = _primal_kkt(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1,
                                        z[:m_eq], z[m_eq:m_eq + m_in], ub, lb, z[o:])
    return ub, lb, res, obj, worst, ymax
