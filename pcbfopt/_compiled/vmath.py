"""exp and log that the compiler can vectorise, for the fused numba kernels (optional, numba).

A call to libm's ``exp``/``log`` inside a numba loop is opaque to LLVM: the loop stays scalar
(about 6.6 ns per ``exp`` on the benchmark machine, against 1.1 ns for numpy's SIMD ``np.exp``).
These are the textbook algorithms written in plain arithmetic and bit casts, so a loop that
calls them is vectorised (AVX2/AVX-512) like any other arithmetic:

``vexp(x)``
    Cody–Waite reduction x = k ln 2 + r, |r| ≤ ln 2 / 2, with ln 2 split in two parts; e^r by
    its Taylor polynomial of degree 13 (truncation < 5e-18); 2^k placed in the exponent bits.
    Accurate to about 1 ulp for −708 < x ≤ log(DBL_MAX) ≈ 709.78; no intermediate is ever
    subnormal (that would cost a microcode assist, 10× the whole call). **Results for x ≤ −708
    (below 3.3e-308) are flushed to 0**: the kernels only take exp(v − max v) ≤ 1 inside sums
    that contain the term 1, where such a term changes nothing. Larger x gives +inf, NaN gives NaN.
    **A kernel that inlines it must not allow fastmath "nsz" together with "reassoc"**: LLVM
    then folds (x + 1.5·2^52) − 1.5·2^52 to x, the reduction is lost and results are off by up
    to 40 % ("reassoc" and "contract" alone are safe; ``tests/test_vmath.py`` checks both).
``vlog(x)``
    x = 2^e m with m ∈ [√½, √2); log m = 2 atanh(f), f = (m − 1)/(m + 1), by its series to
    f^23 (truncation < 1e-18 relative); subnormal x rescaled by 2^54 first. Accurate to a few
    ulp for x > 0; 0 gives −inf, x < 0 or NaN gives NaN, +inf gives +inf.

``fkey(x)`` / ``fkey_inv(k)``
    An int64 whose order is the order of the doubles (−inf < … < −0.0 < +0.0 < … < +inf; NaN
    with its sign bit clear above +inf, with it set below −inf), and back. LLVM vectorises an
    integer max/min reduction but not a float one (a float max kept whole loops scalar), so the
    kernels take ``max(m, fkey(v))`` and convert once at the end.

All are tested against numpy (``tests/test_vmath.py``; vexp and vlog over their whole ranges).

Development note: numba's on-disk cache of a kernel is keyed on the kernel's own source file, so
after editing this module (or :mod:`pcbfopt._compiled.tiny`) delete the
``__pycache__/*.nbi``/``*.nbc``
files, or the kernels keep the old inlined code. (An installation writes every file anew, which
invalidates every cache.)
"""

from __future__ import annotations

import math

import numba as _nb
from llvmlite import ir as _ir
from numba.core import types as _types
from numba.extending import intrinsic as _intrinsic

__all__ = ["vexp", "vlog", "fkey", "fkey_inv"]


# numba's stubs type a call of an intrinsic with its typing function's parameters (typingctx
# too, which numba supplies in a kernel) and as raising (it does, called from Python): the calls
# below carry `type: ignore[call-arg]`, and the code after one is unreachable to mypy
@_intrinsic
def _bits_to_f64(typingctx, x):
    """Reinterpret the bits of an int64 as a float64 (a free bit cast)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.DoubleType())

    return _types.float64(_types.int64), codegen


@_intrinsic
def _f64_to_bits(typingctx, x):
    """Reinterpret the bits of a float64 as an int64."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.IntType(64))

    return _types.int64(_types.float64), codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # ln 2 to 32 bits: k * _LN2_HI is exact for |k| < 2^20
_LN2_LO = 1.90821492927058770002e-10
_ROUND = 6755399441055744.0  # 1.5 · 2^52: adding it rounds to an integer held in the low bits
_ROUND_BITS = 0x4338000000000000  # the bits of _ROUND
_SQRT2 = 1.4142135623730951
_MANT = (1 << 52) - 1
_ONE_BITS = 1023 << 52
_XMAX = 709.782712893384  # log of the largest double


@_nb.njit(cache=True, inline="always")
def vexp(x: float) -> float:
    """e^x (see the module docstring for range and accuracy)."""
    xc = min(max(x, -708.0), _XMAX)
    kf = xc * _LOG2E + _ROUND
    k: int = _f64_to_bits(kf) - _f64_to_bits(_ROUND)  # type: ignore[call-arg]  # round(x log2 e)
    kf = kf - _ROUND
    r = (xc - kf * _LN2_HI) - kf * _LN2_LO
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    # 2^k as 2 · 2^(k−1) (k may be 1024), the factor 2 first: p · 2^(k−1) alone is subnormal
    # near k = −1021, and a subnormal intermediate costs a ~100-cycle microcode assist
    v = (p * 2.0) * _bits_to_f64((k + 1022) << 52)
    v = v if x > -708.0 else 0.0
    v = v if x <= _XMAX else math.inf
    return v if x == x else x


@_nb.njit(cache=True, inline="always")
def vlog(x: float) -> float:
    """log x (see the module docstring for range and accuracy)."""
    sub = x < 2.2250738585072014e-308
    xs = x * 18014398509481984.0 if sub else x  # 2^54
    b: int = _f64_to_bits(xs)  # type: ignore[call-arg]  # see the intrinsics
    e = (b >> 52) - (1077 if sub else 1023)
    m = _bits_to_f64((b & _MANT) | _ONE_BITS)  # in [1, 2)
    big = m > _SQRT2
    m = 0.5 * m if big else m
    e = e + 1 if big else e
    f = (m - 1.0) / (m + 1.0)
    s = f * f
    p = 1.0 / 23.0
    p = p * s + 1.0 / 21.0
    p = p * s + 1.0 / 19.0
    p = p * s + 1.0 / 17.0
    p = p * s + 1.0 / 15.0
    p = p * s + 1.0 / 13.0
    p = p * s + 1.0 / 11.0
    p = p * s + 1.0 / 9.0
    p = p * s + 1.0 / 7.0
    p = p * s + 1.0 / 5.0
    p = p * s + 1.0 / 3.0
    p = p * s + 1.0
    ef = _bits_to_f64(e + _ROUND_BITS) - _ROUND  # float(e) without a scalar conversion
    v = ef * _LN2_HI + (2.0 * f * p + ef * _LN2_LO)
    v = v if x > 0.0 else (-math.inf if x == 0.0 else math.nan)
    v = v if x < math.inf else x
    return v if x == x else x


_MAG = 0x7FFFFFFFFFFFFFFF


@_nb.njit(cache=True, inline="always")
def fkey(x: float) -> int:
    """The order key of a double (module docstring): its bits, the magnitude bits flipped when
    the sign bit is set."""
    b: int = _f64_to_bits(x)  # type: ignore[call-arg]  # see the intrinsics
    return b ^ ((b >> 63) & _MAG)


@_nb.njit(cache=True, inline="always")
def fkey_inv(k: int) -> float:
    """The double of an order key (the transform is its own inverse on the bits)."""
    return _bits_to_f64(k ^ ((k >> 63) & _MAG))  # type: ignore[call-arg]  # see the intrinsics
