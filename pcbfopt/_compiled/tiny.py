"""2×2 and 3×3 linear algebra on tuples, for the fused numba kernels (optional, numba).

A per-particle ``np.empty((n, n))`` inside a numba loop is a heap allocation per particle (it
cost the first kernels most of their 70 ns per particle). These helpers hold small vectors and
matrices in tuples of floats, which LLVM keeps in registers. A matrix is a row-major tuple of
n² floats, a vector a tuple of n floats; the dimension is read from the tuple's length at
compile time, so one kernel body serves n = 2 and n = 3 (numba compiles one specialisation per
length). Loads take a flat array and a ``like`` tuple (e.g. the Δ matrix) that fixes n.

All are ``@overload(..., inline="always")``: inlined into the calling kernel, no call, no
reference counting. The kernels that use them are tested against numpy references.
"""

from __future__ import annotations

import math

import numpy as np
from numba.extending import overload

from pcbfopt._compiled.vmath import vexp, vlog  # noqa: F401  (re-exported for the kernels)

__all__ = [
    "ld_mat",
    "st_mat",
    "ld_vec",
    "st_vec",
    "madd",
    "msub",
    "mscale",
    "add_eye",
    "mm",
    "mv",
    "vsub",
    "vadd",
    "vaxpy",
    "dot",
    "quad",
    "det",
    "inv",
    "sym",
    "sym_norm",
    "sq_norm",
    "sym_norm_bound",
    "soa3",
    "kalman_cov_post",
    "kalman_cov_post_diag",
]


def _numba_only(name: str):
    """The Python-level name of a helper: callable only from numba code (it is overloaded)."""

    def helper(*args):  # pragma: no cover
        raise TypeError(f"{name} runs only inside numba-compiled code (pcbfopt._compiled.tiny)")

    helper.__name__ = helper.__qualname__ = name
    return helper


ld_mat = _numba_only("ld_mat")
st_mat = _numba_only("st_mat")
ld_vec = _numba_only("ld_vec")
st_vec = _numba_only("st_vec")
madd = _numba_only("madd")
msub = _numba_only("msub")
mscale = _numba_only("mscale")
add_eye = _numba_only("add_eye")
mm = _numba_only("mm")
mv = _numba_only("mv")
vsub = _numba_only("vsub")
vadd = _numba_only("vadd")
vaxpy = _numba_only("vaxpy")
dot = _numba_only("dot")
quad = _numba_only("quad")
det = _numba_only("det")
inv = _numba_only("inv")
sym = _numba_only("sym")
sym_norm = _numba_only("sym_norm")
sq_norm = _numba_only("sq_norm")
sym_norm_bound = _numba_only("sym_norm_bound")


def _dim(tup) -> int:
    """n of a tuple type: a vector holds n floats, a matrix n² (n = 2, 3)."""
    c = tup.count
    return {2: 2, 3: 3, 4: 2, 9: 3}[c]


# ------------------------------------------------------------------ loads and stores
# Arrays are passed flat (``A.reshape(-1)`` of a C-contiguous (N, n, n) or (N, n) array): the
# index j n² + k then has a compile-time stride, which LLVM turns into vector loads; the
# strides of a 3-D numba array are run-time values and keep the loop scalar.
@overload(ld_mat, inline="always")
def _ld_mat(A, j, like):
    if A.ndim == 2:  # structure of arrays: row k holds entry k of every matrix (soa3)
        if _dim(like) == 2:
            return lambda A, j, like: (A[0, j], A[1, j], A[2, j], A[3, j])
        return lambda A, j, like: (
            A[0, j], A[1, j], A[2, j], A[3, j], A[4, j], A[5, j], A[6, j], A[7, j], A[8, j]
        )  # fmt: skip
    if _dim(like) == 2:

        def impl(A, j, like):
            b = 4 * j
            return (A[b], A[b + 1], A[b + 2], A[b + 3])

        return impl

    def impl3(A, j, like):
        b = 9 * j
        return (
            A[b],
            A[b + 1],
            A[b + 2],
            A[b + 3],
            A[b + 4],
            A[b + 5],
            A[b + 6],
            A[b + 7],
            A[b + 8],
        )

    return impl3


@overload(st_mat, inline="always")
def _st_mat(A, j, T):
    if T.count == 4:

        def impl(A, j, T):
            b = 4 * j
            A[b] = T[0]
            A[b + 1] = T[1]
            A[b + 2] = T[2]
            A[b + 3] = T[3]

        return impl

    def impl3(A, j, T):
        b = 9 * j
        A[b] = T[0]
        A[b + 1] = T[1]
        A[b + 2] = T[2]
        A[b + 3] = T[3]
        A[b + 4] = T[4]
        A[b + 5] = T[5]
        A[b + 6] = T[6]
        A[b + 7] = T[7]
        A[b + 8] = T[8]

    return impl3


@overload(ld_vec, inline="always")
def _ld_vec(a, j, like):
    if a.ndim == 2:  # structure of arrays (soa3)
        if _dim(like) == 2:
            return lambda a, j, like: (a[0, j], a[1, j])
        return lambda a, j, like: (a[0, j], a[1, j], a[2, j])
    if _dim(like) == 2:

        def impl(a, j, like):
            b = 2 * j
            return (a[b], a[b + 1])

        return impl

    def impl3(a, j, like):
        b = 3 * j
        return (a[b], a[b + 1], a[b + 2])

    return impl3


@overload(st_vec, inline="always")
def _st_vec(a, j, v):
    if v.count == 2:

        def impl(a, j, v):
            b = 2 * j
            a[b] = v[0]
            a[b + 1] = v[1]

        return impl

    def impl3(a, j, v):
        b = 3 * j
        a[b] = v[0]
        a[b + 1] = v[1]
        a[b + 2] = v[2]

    return impl3


# ------------------------------------------------------------------ elementwise
@overload(madd, inline="always")
def _madd(A, B):
    if A.count == 4:
        return lambda A, B: (A[0] + B[0], A[1] + B[1], A[2] + B[2], A[3] + B[3])
    return lambda A, B: (
        A[0] + B[0], A[1] + B[1], A[2] + B[2],
        A[3] + B[3], A[4] + B[4], A[5] + B[5],
        A[6] + B[6], A[7] + B[7], A[8] + B[8],
    )  # fmt: skip


@overload(msub, inline="always")
def _msub(A, B):
    if A.count == 4:
        return lambda A, B: (A[0] - B[0], A[1] - B[1], A[2] - B[2], A[3] - B[3])
    return lambda A, B: (
        A[0] - B[0], A[1] - B[1], A[2] - B[2],
        A[3] - B[3], A[4] - B[4], A[5] - B[5],
        A[6] - B[6], A[7] - B[7], A[8] - B[8],
    )  # fmt: skip


@overload(mscale, inline="always")
def _mscale(A, f):
    if A.count == 4:
        return lambda A, f: (f * A[0], f * A[1], f * A[2], f * A[3])
    return lambda A, f: (
        f * A[0], f * A[1], f * A[2],
        f * A[3], f * A[4], f * A[5],
        f * A[6], f * A[7], f * A[8],
    )  # fmt: skip


@overload(add_eye, inline="always")
def _add_eye(A, s):
    """A + s I."""
    if A.count == 4:
        return lambda A, s: (A[0] + s, A[1], A[2], A[3] + s)
    return lambda A, s: (A[0] + s, A[1], A[2], A[3], A[4] + s, A[5], A[6], A[7], A[8] + s)


@overload(sym, inline="always")
def _sym(A):
    """(A + Aᵀ)/2."""
    if A.count == 4:

        def impl(A):
            o = 0.5 * (A[1] + A[2])
            return (A[0], o, o, A[3])

        return impl

    def impl3(A):
        o01 = 0.5 * (A[1] + A[3])
        o02 = 0.5 * (A[2] + A[6])
        o12 = 0.5 * (A[5] + A[7])
        return (A[0], o01, o02, o01, A[4], o12, o02, o12, A[8])

    return impl3


@overload(vsub, inline="always")
def _vsub(a, b):
    if a.count == 2:
        return lambda a, b: (a[0] - b[0], a[1] - b[1])
    return lambda a, b: (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@overload(vadd, inline="always")
def _vadd(a, b):
    if a.count == 2:
        return lambda a, b: (a[0] + b[0], a[1] + b[1])
    return lambda a, b: (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@overload(vaxpy, inline="always")
def _vaxpy(s, a, b):
    """s a + b."""
    if a.count == 2:
        return lambda s, a, b: (s * a[0] + b[0], s * a[1] + b[1])
    return lambda s, a, b: (s * a[0] + b[0], s * a[1] + b[1], s * a[2] + b[2])


@overload(dot, inline="always")
def _dot(a, b):
    if a.count == 2:
        return lambda a, b: a[0] * b[0] + a[1] * b[1]
    return lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@overload(sq_norm, inline="always")
def _sq_norm(a):
    if a.count == 2:
        return lambda a: a[0] * a[0] + a[1] * a[1]
    return lambda a: a[0] * a[0] + a[1] * a[1] + a[2] * a[2]


# ------------------------------------------------------------------ products
@overload(mm, inline="always")
def _mm(A, B):
    if A.count == 4:
        return lambda A, B: (
            A[0] * B[0] + A[1] * B[2],
            A[0] * B[1] + A[1] * B[3],
            A[2] * B[0] + A[3] * B[2],
            A[2] * B[1] + A[3] * B[3],
        )
    return lambda A, B: (
        A[0] * B[0] + A[1] * B[3] + A[2] * B[6],
        A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
        A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[3] + A[5] * B[6],
        A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
        A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[3] + A[8] * B[6],
        A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
        A[6] * B[2] + A[7] * B[5] + A[8] * B[8],
    )


@overload(mv, inline="always")
def _mv(A, v):
    if A.count == 4:
        return lambda A, v: (A[0] * v[0] + A[1] * v[1], A[2] * v[0] + A[3] * v[1])
    return lambda A, v: (
        A[0] * v[0] + A[1] * v[1] + A[2] * v[2],
        A[3] * v[0] + A[4] * v[1] + A[5] * v[2],
        A[6] * v[0] + A[7] * v[1] + A[8] * v[2],
    )


@overload(quad, inline="always")
def _quad(A, d):
    """dᵀ A d."""
    if A.count == 4:
        return lambda A, d: d[0] * (A[0] * d[0] + A[1] * d[1]) + d[1] * (A[2] * d[0] + A[3] * d[1])
    return lambda A, d: (
        d[0] * (A[0] * d[0] + A[1] * d[1] + A[2] * d[2])
        + d[1] * (A[3] * d[0] + A[4] * d[1] + A[5] * d[2])
        + d[2] * (A[6] * d[0] + A[7] * d[1] + A[8] * d[2])
    )


@overload(det, inline="always")
def _det(A):
    """det A."""
    if A.count == 4:
        return lambda A: A[0] * A[3] - A[1] * A[2]
    return lambda A: (
        A[0] * (A[4] * A[8] - A[5] * A[7])
        + A[1] * (A[5] * A[6] - A[3] * A[8])
        + A[2] * (A[3] * A[7] - A[4] * A[6])
    )


# (A⁻¹ and det A are two helpers, not one returning (tuple, float): numba's parfor array
# analysis fails on unpacking such a nested tuple inside a prange loop)
@overload(inv, inline="always")
def _inv(A, d):
    """A⁻¹ in closed form: the adjugate times 1/d, d = det A (one division, not n²: a division
    costs several multiplications, and the scalar loops that call this are bound by them)."""
    if A.count == 4:

        def impl(A, d):
            q = 1.0 / d
            return (A[3] * q, -A[1] * q, -A[2] * q, A[0] * q)

        return impl

    def impl3(A, d):
        q = 1.0 / d
        return (
            (A[4] * A[8] - A[5] * A[7]) * q,
            (A[2] * A[7] - A[1] * A[8]) * q,
            (A[1] * A[5] - A[2] * A[4]) * q,
            (A[5] * A[6] - A[3] * A[8]) * q,
            (A[0] * A[8] - A[2] * A[6]) * q,
            (A[2] * A[3] - A[0] * A[5]) * q,
            (A[3] * A[7] - A[4] * A[6]) * q,
            (A[1] * A[6] - A[0] * A[7]) * q,
            (A[0] * A[4] - A[1] * A[3]) * q,
        )

    return impl3


# products by 1/3 and 1/6, not divisions: a division costs about as much as the rest of the
# bound in the vectorised curvature-norm loop (n = 3, N = 1e5: 0.41 against 0.22 ms)
_THIRD = 1.0 / 3.0
_SIXTH = 1.0 / 6.0


@overload(sym_norm_bound, inline="always")
def _sym_norm_bound(A):
    """An upper bound of :func:`sym_norm` without transcendental calls: exact for n = 2; for
    n = 3, |q| + 2p with q = tr/3, p = ‖A − qI‖_F/√6 (the eigenvalues are q + 2p cos(φ + 2πk/3)).
    """
    if A.count == 4:

        def impl(A):
            o = 0.5 * (A[1] + A[2])
            h = 0.5 * (A[0] - A[3])
            return abs(0.5 * (A[0] + A[3])) + math.sqrt(h * h + o * o)

        return impl

    def impl3(A):
        a01 = 0.5 * (A[1] + A[3])
        a02 = 0.5 * (A[2] + A[6])
        a12 = 0.5 * (A[5] + A[7])
        q = (A[0] + A[4] + A[8]) * _THIRD
        b00 = A[0] - q
        b11 = A[4] - q
        b22 = A[8] - q
        p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)
        return abs(q) + 2.0 * math.sqrt(p2 * _SIXTH)

    return impl3


@overload(sym_norm, inline="always")
def _sym_norm(A):
    """Spectral norm max |λ| of the symmetric part of A (closed form: n = 2 by the quadratic
    formula, n = 3 by the trigonometric solution of the characteristic cubic)."""
    if A.count == 4:
        return _sym_norm_bound(A)  # exact for n = 2

    def impl3(A):
        a01 = 0.5 * (A[1] + A[3])
        a02 = 0.5 * (A[2] + A[6])
        a12 = 0.5 * (A[5] + A[7])
        q = (A[0] + A[4] + A[8]) * _THIRD  # as in the bound, so the bound is ≥ it bit for bit
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        b00 = A[0] - q
        b11 = A[4] - q
        b22 = A[8] - q
        p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
        p = math.sqrt(p2 * _SIXTH)
        if p == 0.0:
            return abs(q)
        det = (
            b00 * (b11 * b22 - a12 * a12)
            - a01 * (a01 * b22 - a12 * a02)
            + a02 * (a01 * a12 - b11 * a02)
        )
        rr = min(1.0, max(-1.0, det / (2.0 * p * p * p)))
        phi = math.acos(rr) / 3.0
        lmax = q + 2.0 * p * math.cos(phi)
        lmin = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
        return max(abs(lmax), abs(lmin))

    return impl3


soa3 = _numba_only("soa3")


@overload(soa3, inline="always")
def _soa3(a, M, x, like):
    """(a, M, x) of one chunk for the loops over it: for n = 3 copied into structure-of-arrays
    buffers ((3, m), (9, m), (3, m); ld_vec / ld_mat read them), for n = 2 the flat views
    themselves. LLVM vectorises the n = 3 loops poorly over stride-9 matrices (the certificates'
    sums loop ran 2× faster on such buffers); stride 4 (n = 2) it handles well."""
    if _dim(like) == 2:
        return lambda a, M, x, like: (a, M, x)

    def impl3(a, M, x, like):
        m = a.shape[0] // 3
        A = np.empty((3, m))
        X = np.empty((3, m))
        B = np.empty((9, m))
        a0, a1, a2, x0, x1, x2 = A[0], A[1], A[2], X[0], X[1], X[2]
        for j in range(m):
            b = 3 * j
            a0[j] = a[b]
            a1[j] = a[b + 1]
            a2[j] = a[b + 2]
            x0[j] = x[b]
            x1[j] = x[b + 1]
            x2[j] = x[b + 2]
        m0, m1, m2, m3, m4, m5, m6, m7, m8 = B[0], B[1], B[2], B[3], B[4], B[5], B[6], B[7], B[8]
        for j in range(m):
            b = 9 * j
            m0[j] = M[b]
            m1[j] = M[b + 1]
            m2[j] = M[b + 2]
            m3[j] = M[b + 3]
            m4[j] = M[b + 4]
            m5[j] = M[b + 5]
            m6[j] = M[b + 6]
            m7[j] = M[b + 7]
            m8[j] = M[b + 8]
        return A, B, X

    return impl3


kalman_cov_post = _numba_only("kalman_cov_post")


@overload(kalman_cov_post, inline="always")
def _kalman_cov_post(P, K):
    """P − K P for the Kalman gain K = P S⁻¹ (S symmetric): K P = P S⁻¹ P is symmetric, so its
    upper triangle is computed and mirrored — the symmetrised covariance update in 6 of 9
    entries (n = 3; 3 of 4 for n = 2), without the average of the two triangles."""
    if P.count == 4:

        def impl(P, K):
            p00 = P[0] - (K[0] * P[0] + K[1] * P[2])
            p01 = P[1] - (K[0] * P[1] + K[1] * P[3])
            p11 = P[3] - (K[2] * P[1] + K[3] * P[3])
            return (p00, p01, p01, p11)

        return impl

    def impl3(P, K):
        p00 = P[0] - (K[0] * P[0] + K[1] * P[3] + K[2] * P[6])
        p01 = P[1] - (K[0] * P[1] + K[1] * P[4] + K[2] * P[7])
        p02 = P[2] - (K[0] * P[2] + K[1] * P[5] + K[2] * P[8])
        p11 = P[4] - (K[3] * P[1] + K[4] * P[4] + K[5] * P[7])
        p12 = P[5] - (K[3] * P[2] + K[4] * P[5] + K[5] * P[8])
        p22 = P[8] - (K[6] * P[2] + K[7] * P[5] + K[8] * P[8])
        return (p00, p01, p02, p01, p11, p12, p02, p12, p22)

    return impl3


kalman_cov_post_diag = _numba_only("kalman_cov_post_diag")


@overload(kalman_cov_post_diag, inline="always")
def _kalman_cov_post_diag(K, dg):
    """(I − K) P⁻ for a diagonal Δ = diag(dg), as K Δ: with S = P⁻ + Δ and K = P⁻S⁻¹,
    (I − K) P⁻ = P⁻ S⁻¹ (S − P⁻) = P⁻ S⁻¹ Δ = K Δ — a column scaling, the upper triangle
    mirrored (K Δ = P⁻S⁻¹Δ is symmetric). Exact in exact arithmetic; in floating point no
    cancellation when P⁻ ≫ Δ (P⁻ − K P⁻ loses the digits of Δ there)."""
    if K.count == 4:

        def impl(K, dg):
            p01 = K[1] * dg[1]
            return (K[0] * dg[0], p01, p01, K[3] * dg[1])

        return impl

    def impl3(K, dg):
        p01 = K[1] * dg[1]
        p02 = K[2] * dg[2]
        p12 = K[5] * dg[2]
        return (K[0] * dg[0], p01, p02, p01, K[4] * dg[1], p12, p02, p12, K[8] * dg[2])

    return impl3
