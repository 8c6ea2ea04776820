"""Fused single-pass kernels for the observer's hot path (optional, numba).

The numpy implementation in :mod:`pcbfopt.observer.filter` is the reference; these kernels compute
the
same quantities in one pass over the particles, with the 2×2 / 3×3 inverses in closed form, and
are used when numba is importable (the ``[fast]`` extra) unless ``PCBFOPT_NO_NUMBA=1``. The tests
check both paths against a per-particle loop and against each other.
"""

from __future__ import annotations

import math
import os

import numpy as np

from pcbfopt._compiled import ENABLED, JitOptions
from pcbfopt._optional import as_tuple as _tup
from pcbfopt._optional import flat as _flat
from pcbfopt.errors import ParameterError

__all__ = ["HAVE_NUMBA", "enabled", "predict_fused", "update_fused"]

try:  # pragma: no cover - exercised when numba is installed
    import numba as _nb

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _nb = None  # type: ignore[assignment]  # then no kernel is defined nor _threaded called
    HAVE_NUMBA = False


def _parallel_min_n() -> int:
    env = os.environ.get("PCBFOPT_PARALLEL_MIN_N", "")
    if env:
        try:
            return max(0, int(env))
        except ValueError:
            raise ParameterError.of(
                "PCBFOPT_PARALLEL_MIN_N", env, "a particle count (integer >= 0)"
            ) from None
    # on 2–3 CPUs (e.g. this project's 2-vCPU CI machines) threads gained at most 1.25× on a
    # trivially parallel loop and, interleaved with numpy work, their spinning pool slowed the
    # kernels by several times: serial there by default
    return 1_000_000 if (os.cpu_count() or 1) >= 4 else 2**62


PARALLEL_MIN_N = _parallel_min_n()
"""Particle count from which the threaded kernels are used (when numba has > 1 thread):
``PCBFOPT_PARALLEL_MIN_N`` if set, else 10⁶ on machines with ≥ 4 CPUs and never below."""


def _threaded(N: int) -> bool:
    # numba.config sets its options in a function, by name: unknown to a type checker
    return N >= PARALLEL_MIN_N and _nb.config.NUMBA_NUM_THREADS > 1  # type: ignore[attr-defined]


def enabled() -> bool:
    """True when the switch of :mod:`pcbfopt._compiled` allows the fused kernels."""
    return HAVE_NUMBA and ENABLED


if HAVE_NUMBA:
    from pcbfopt._compiled.tiny import (
        add_eye,
        det,
        inv,
        kalman_cov_post,
        kalman_cov_post_diag,
        ld_mat,
        ld_vec,
        madd,
        mm,
        mscale,
        mv,
        quad,
        st_mat,
        st_vec,
        vadd,
        vaxpy,
        vexp,
        vlog,
        vsub,
    )

    _LOG2PI = float(np.log(2.0 * np.pi))
    # error_model="numpy": float division by zero gives inf/nan instead of a Python exception
    # check, which keeps the loops vectorisable; fastmath "contract" allows fused multiply-adds.
    _JIT: JitOptions = {"cache": True, "error_model": "numpy", "fastmath": {"contract"}}
    _JIT_SUM: JitOptions = {**_JIT, "fastmath": {"contract", "reassoc"}}  # the sums' loops

    def _predict_py(x, r, t, xhat, P, dt, dbar, logR, sig2, Dt, paper, xi, a, scl, Sinv, M, c,
                    nch):  # fmt: skip
        # vectors and matrices flat (see pcbfopt._compiled.tiny); n from Δ's tuple. Per chunk three
        # loops over views of the chunk (loops from 0: from a run-time offset LLVM did not
        # vectorise them): the logarithms in loops of one or three arrays; the matrix loop.
        # c holds λ, then det S, then the log-normaliser. P⁻ = scl·P + e I is not stored, only
        # its scale scl (n² doubles a particle less to write; the update forms P⁻ from it).
        N = r.shape[0]
        n = 2 if len(Dt) == 4 else 3
        nn = n * n
        step = (N + nch - 1) // nch
        for ch in _nb.prange(nch):
            lo, hi = ch * step, min(N, (ch + 1) * step)
            m = hi - lo
            r_, t_, c_ = r[lo:hi], t[lo:hi], c[lo:hi]
            xh_, x_, a_ = xhat[lo * n : hi * n], x[lo * n : hi * n], a[lo * n : hi * n]
            P_, s_, Si_ = P[lo * nn : hi * nn], scl[lo:hi], Sinv[lo * nn : hi * nn]
            xi_ = xi[lo * n : hi * n] if paper else xi
            M_ = M[lo * nn : hi * nn] if paper else M
            for j in range(m):
                c_[j] = max(dbar / r_[j], (logR - vlog(r_[j])) / t_[j])
            for j in range(m):
                lam = c_[j]
                g = dt * lam
                xh = ld_vec(xh_, j, Dt)
                av = vaxpy(-g, vsub(xh, ld_vec(x_, j, Dt)), xh)
                if paper:
                    av = vadd(av, ld_vec(xi_, j, Dt))
                    f = lam * lam
                    e = sig2
                else:
                    f = (1.0 - g) * (1.0 - g)
                    e = dt * dt * sig2
                pm = add_eye(mscale(ld_mat(P_, j, Dt), f), e)  # as the update forms it again
                st_vec(a_, j, av)
                s_[j] = f
                S = madd(pm, Dt)
                dS = det(S)
                si = inv(S, dS)
                st_mat(Si_, j, si)
                if paper:
                    st_mat(M_, j, mm(mm(si, Dt), si))
                else:
                    c_[j] = dS
            if not paper:
                for j in range(m):
                    c_[j] = -0.5 * (n * _LOG2PI + vlog(c_[j]))

    def _update_py(a, M, c, Pb, scl, e, Sinv, logw, y, xhat, P, ell, mx, Dt, dg, diag, nch):
        # P⁻_j = scl_j Pb_j + e I, formed as predict formed it (Pb = P⁻, scl = 1, e = 0 for a
        # given P⁻); diag: Δ = diag(dg) (n-tuple), and P♯ = KΔ (kalman_cov_post_diag); else
        # P⁻ − KP⁻
        N = c.shape[0]
        n = 2 if len(Dt) == 4 else 3
        nn = n * n
        step = (N + nch - 1) // nch
        yv = ld_vec(y, 0, Dt)
        for ch in _nb.prange(nch):
            lo, hi = ch * step, min(N, (ch + 1) * step)
            a_, xh_ = a[lo * n : hi * n], xhat[lo * n : hi * n]  # views: loops from 0
            M_, Pb_, Si_, P_ = (M[lo * nn : hi * nn], Pb[lo * nn : hi * nn],
                                Sinv[lo * nn : hi * nn], P[lo * nn : hi * nn])  # fmt: skip
            c_, lw_, ell_, s_ = c[lo:hi], logw[lo:hi], ell[lo:hi], scl[lo:hi]
            m = -np.inf
            for j in range(hi - lo):
                av = ld_vec(a_, j, Dt)
                d = vsub(yv, av)
                pm = add_eye(mscale(ld_mat(Pb_, j, Dt), s_[j]), e)
                K = mm(pm, ld_mat(Si_, j, Dt))
                st_vec(xh_, j, vadd(av, mv(K, d)))
                if diag:
                    st_mat(P_, j, kalman_cov_post_diag(K, dg))  # KΔ = (I − K)P⁻
                else:
                    st_mat(P_, j, kalman_cov_post(pm, K))  # P − KP, symmetric by construction
                v = lw_[j] + c_[j] - 0.5 * quad(ld_mat(M_, j, Dt), d)
                ell_[j] = v
                m = max(m, v)
            mx[ch] = m

    def _sumexp_py(v, shift, out, nch):
        N = v.shape[0]
        step = (N + nch - 1) // nch
        for ch in _nb.prange(nch):
            v_ = v[ch * step : min(N, (ch + 1) * step)]
            s = 0.0
            for j in range(v_.shape[0]):
                s += vexp(v_[j] - shift)
            out[ch] = s

    def _shift_py(v, s, nch):
        N = v.shape[0]
        step = (N + nch - 1) // nch
        for ch in _nb.prange(nch):
            v_ = v[ch * step : min(N, (ch + 1) * step)]
            for j in range(v_.shape[0]):
                v_[j] -= s

    # Each kernel in two builds: serial, and threaded (prange over chunks) for large N only —
    # on a loaded 2-core machine the thread pool costs tens of microseconds per call, which
    # small N cannot repay. The chunk loops are plain, so LLVM vectorises them.
    _predict_serial = _nb.njit(**_JIT)(_predict_py)
    _predict_parallel = _nb.njit(parallel=True, **_JIT)(_predict_py)
    _update_serial = _nb.njit(**_JIT)(_update_py)
    _update_parallel = _nb.njit(parallel=True, **_JIT)(_update_py)
    _sumexp_serial = _nb.njit(**_JIT_SUM)(_sumexp_py)
    _sumexp_parallel = _nb.njit(parallel=True, **_JIT_SUM)(_sumexp_py)
    _shift_serial = _nb.njit(**_JIT)(_shift_py)
    _shift_parallel = _nb.njit(parallel=True, **_JIT)(_shift_py)


CHUNK = 4096
"""Particles per chunk of the kernels' loops: a chunk's arrays stay in the L1/L2 cache between
the loops of one chunk."""


def _chunks(N: int) -> int:
    """Number of chunks of CHUNK particles (the threads take chunks from the pool)."""
    return max(1, -(-N // CHUNK))


def predict_fused(x, r, t, xhat, P, dt, dbar, R, sig2, Delta, paper, xi):
    """Fused predict: (a, M, c, (scale, e), Sinv) with P⁻_j = scale_j P_j + e I (not formed);
    M is Sinv itself for the consistent filter."""
    N, n = x.shape
    a = np.empty((N, n))
    scl = np.empty(N)
    Sinv = np.empty((N, n, n))
    if paper:
        M = np.empty((N, n, n))
    else:
        M = Sinv
    c = np.empty(N)
    xi_arr = xi if paper else np.empty((0, n))
    Dt = tuple(float(v) for v in np.asarray(Delta, dtype=np.float64).ravel())
    kernel = _predict_parallel if _threaded(N) else _predict_serial
    kernel(
        _flat(x), r, t, _flat(xhat), _flat(P), dt, dbar, float(np.log(R)), sig2, Dt, paper,
        _flat(xi_arr), a.reshape(-1), scl, Sinv.reshape(-1), M.reshape(-1), c, _chunks(N),
    )  # fmt: skip
    if paper:
        c.fill(-0.5 * (n * np.log(2 * np.pi) + np.linalg.slogdet(Delta)[1]))
    e = float(sig2) if paper else float(dt * dt * sig2)
    return a, M, c, (scl, e), Sinv


def normalise_log_weights(v: np.ndarray, vmax: float | None = None) -> None:
    """v ← v − logsumexp(v) in place (the fused path's normalisation; vmax = max v if known)."""
    N = v.shape[0]
    nch = _chunks(N)
    th = _threaded(N)
    if vmax is None:
        vmax = float(v.max())
    sums = np.empty(nch)
    (_sumexp_parallel if th else _sumexp_serial)(v, vmax, sums, nch)
    (_shift_parallel if th else _shift_serial)(v, vmax + math.log(float(sums.sum())), nch)


def update_fused(a, M, c, Pm, Sinv, logw, y, Delta=None, scale=None, add=0.0):
    """Fused update: returns (xhat♯, P♯, logw♯ normalised). P⁻_j = scale_j Pm_j + add·I
    (predict's form: Pm the belief's P; by default Pm is P⁻ itself). With ``Delta`` diagonal,
    P♯ is computed as KΔ (equal to (I − K)P⁻; :func:`pcbfopt._compiled.tiny.kalman_cov_post_diag`: 6
    products instead of 18 for n = 3, and no cancellation when P⁻ ≫ Δ), else as P⁻ − KP⁻."""
    N, n = a.shape
    xhat = np.empty((N, n))
    P = np.empty((N, n, n))
    lw = np.empty(N)
    nch = _chunks(N)
    mx = np.empty(nch)
    Dt = (0.0,) * (n * n)  # only its length is used: it fixes n for the tuple helpers
    dg, diag = (0.0,) * n, False  # an n-tuple either way: its length types the kernel
    if Delta is not None:
        D = np.asarray(Delta, dtype=np.float64)
        if not np.any(D - np.diag(np.diag(D))):
            dg, diag = _tup(np.diag(D)), True
    scl = np.ones(N) if scale is None else np.ascontiguousarray(scale, dtype=np.float64)
    kernel = _update_parallel if _threaded(N) else _update_serial
    kernel(
        _flat(a), _flat(M), c, _flat(Pm), scl, float(add), _flat(Sinv), logw, _flat(y),
        xhat.reshape(-1), P.reshape(-1), lw, mx, Dt, dg, diag, nch,
    )  # fmt: skip
    normalise_log_weights(lw, float(mx.max()))
    return xhat, P, lw
