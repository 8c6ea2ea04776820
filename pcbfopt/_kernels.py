"""Fused single-pass kernels for the observer's hot path (optional, numba).

The numpy implementation in :mod:`pcbfopt.observer` is the reference; these kernels compute the
same quantities in one pass over the particles, with the 2×2 / 3×3 inverses in closed form, and
are used when numba is importable (the ``[fast]`` extra) unless ``PCBFOPT_NO_NUMBA=1``. The tests
check both paths against a per-particle loop and against each other.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["HAVE_NUMBA", "enabled", "predict_fused", "update_fused"]

try:  # pragma: no cover - exercised when numba is installed
    import numba as _nb

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _nb = None
    HAVE_NUMBA = False


PARALLEL_MIN_N = 50_000
"""Particle count from which the threaded kernels are used (when numba has > 1 thread)."""


def _threaded(N: int) -> bool:
    return N >= PARALLEL_MIN_N and _nb.config.NUMBA_NUM_THREADS > 1


def enabled() -> bool:
    """True when the fused kernels are used (numba present and not disabled)."""
    return HAVE_NUMBA and os.environ.get("PCBFOPT_NO_NUMBA", "") not in ("1", "true", "yes")


if HAVE_NUMBA:
    _LOG2PI = float(np.log(2.0 * np.pi))

    @_nb.njit(cache=True, inline="always")
    def _inv_logdet(S, Si):
        """Closed-form inverse and log-determinant of an SPD 2×2 or 3×3 matrix."""
        n = S.shape[0]
        if n == 2:
            det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
            Si[0, 0] = S[1, 1] / det
            Si[1, 1] = S[0, 0] / det
            Si[0, 1] = -S[0, 1] / det
            Si[1, 0] = -S[1, 0] / det
            return np.log(det)
        c00 = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
        c01 = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
        c02 = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
        det = S[0, 0] * c00 + S[0, 1] * c01 + S[0, 2] * c02
        Si[0, 0] = c00 / det
        Si[1, 0] = c01 / det
        Si[2, 0] = c02 / det
        Si[0, 1] = (S[0, 2] * S[2, 1] - S[0, 1] * S[2, 2]) / det
        Si[1, 1] = (S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]) / det
        Si[2, 1] = (S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]) / det
        Si[0, 2] = (S[0, 1] * S[1, 2] - S[0, 2] * S[1, 1]) / det
        Si[1, 2] = (S[0, 2] * S[1, 0] - S[0, 0] * S[1, 2]) / det
        Si[2, 2] = (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]) / det
        return np.log(det)

    def _predict_py(x, r, t, xhat, P, dt, dbar, R, sig2, Delta, paper, xi, a, Pm, Sinv, M, c):
        N, n = x.shape
        logR = np.log(R)
        for j in _nb.prange(N):
            lam = max(dbar / r[j], (logR - np.log(r[j])) / t[j])
            for i in range(n):
                a[j, i] = xhat[j, i] - dt * lam * (xhat[j, i] - x[j, i])
                if paper:
                    a[j, i] += xi[j, i]
            if paper:
                f = lam * lam
                add = sig2
            else:
                f = (1.0 - lam * dt) ** 2
                add = dt * dt * sig2
            S = np.empty((n, n))
            for i in range(n):
                for k in range(n):
                    v = f * P[j, i, k]
                    if i == k:
                        v += add
                    Pm[j, i, k] = v
                    S[i, k] = v + Delta[i, k]
            Si = Sinv[j]
            logdet = _inv_logdet(S, Si)
            if paper:
                # M = Si Δ Si
                T = np.zeros((n, n))
                for i in range(n):
                    for k in range(n):
                        s = 0.0
                        for m in range(n):
                            s += Si[i, m] * Delta[m, k]
                        T[i, k] = s
                for i in range(n):
                    for k in range(n):
                        s = 0.0
                        for m in range(n):
                            s += T[i, m] * Si[m, k]
                        M[j, i, k] = s
            else:
                c[j] = -0.5 * (n * _LOG2PI + logdet)

    def _update_py(a, M, c, Pm, Sinv, logw, y, xhat, P, ell):
        N, n = a.shape
        for j in _nb.prange(N):
            d = np.empty(n)
            for i in range(n):
                d[i] = y[i] - a[j, i]
            # K = Pm Sinv
            K = np.empty((n, n))
            for i in range(n):
                for k in range(n):
                    s = 0.0
                    for m in range(n):
                        s += Pm[j, i, m] * Sinv[j, m, k]
                    K[i, k] = s
            q = 0.0
            for i in range(n):
                s = 0.0
                sm = 0.0
                for k in range(n):
                    s += K[i, k] * d[k]
                    sm += M[j, i, k] * d[k]
                xhat[j, i] = a[j, i] + s
                q += d[i] * sm
            # P = Pm − K Pm, symmetrised
            for i in range(n):
                for k in range(i, n):
                    s1 = 0.0
                    s2 = 0.0
                    for m in range(n):
                        s1 += K[i, m] * Pm[j, m, k]
                        s2 += K[k, m] * Pm[j, m, i]
                    v = 0.5 * ((Pm[j, i, k] - s1) + (Pm[j, k, i] - s2))
                    P[j, i, k] = v
                    P[j, k, i] = v
            ell[j] = logw[j] + c[j] - 0.5 * q

    # Each kernel in two builds: serial, and threaded (prange) for large N only — on a loaded
    # 2-core machine the thread pool costs milliseconds per call, which small N cannot repay.
    _predict_serial = _nb.njit(cache=True)(_predict_py)
    _predict_parallel = _nb.njit(cache=True, parallel=True)(_predict_py)
    _update_serial = _nb.njit(cache=True)(_update_py)
    _update_parallel = _nb.njit(cache=True, parallel=True)(_update_py)

    @_nb.njit(cache=True)
    def _normalise(lw):
        N = lw.shape[0]
        mx = -np.inf
        for j in range(N):
            if lw[j] > mx:
                mx = lw[j]
        s = 0.0
        for j in range(N):
            s += np.exp(lw[j] - mx)
        lse = mx + np.log(s)
        for j in range(N):
            lw[j] -= lse


def predict_fused(x, r, t, xhat, P, dt, dbar, R, sig2, Delta, paper, xi):
    """Fused predict: (a, M, c, Pminus, Sinv); M is Sinv itself for the consistent filter."""
    N, n = x.shape
    a = np.empty((N, n))
    Pm = np.empty((N, n, n))
    Sinv = np.empty((N, n, n))
    if paper:
        M = np.empty((N, n, n))
        c = np.full(N, -0.5 * (n * np.log(2 * np.pi) + np.linalg.slogdet(Delta)[1]))
    else:
        M = Sinv
        c = np.empty(N)
    xi_arr = xi if paper else np.empty((0, n))
    kernel = _predict_parallel if _threaded(N) else _predict_serial
    kernel(x, r, t, xhat, P, dt, dbar, R, sig2, Delta, paper, xi_arr, a, Pm, Sinv, M, c)
    return a, M, c, Pm, Sinv


def update_fused(a, M, c, Pm, Sinv, logw, y):
    """Fused update: returns (xhat♯, P♯, logw♯ normalised)."""
    N, n = a.shape
    xhat = np.empty((N, n))
    P = np.empty((N, n, n))
    lw = np.empty(N)
    kernel = _update_parallel if _threaded(N) else _update_serial
    kernel(a, M, c, Pm, Sinv, logw, y, xhat, P, lw)
    _normalise(lw)
    return xhat, P, lw
