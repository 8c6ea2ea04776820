"""The vectorisable exp/log of the fused kernels against numpy, over their whole ranges, and
the order keys of doubles against numpy's ordering."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

numba = pytest.importorskip("numba")

from pcbfopt._compiled.vmath import fkey, fkey_inv, vexp, vlog  # noqa: E402

ULP = np.finfo(np.float64).eps


@numba.njit(error_model="numpy", fastmath={"contract"})
def _exp_loop(x, out):
    for i in range(x.shape[0]):
        out[i] = vexp(x[i])


@numba.njit(error_model="numpy", fastmath={"contract"})
def _log_loop(x, out):
    for i in range(x.shape[0]):
        out[i] = vlog(x[i])


def _apply(loop, x):
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    loop(x, out)
    return out


def test_vexp_within_two_ulp_over_its_range():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [np.linspace(-707.99, 709.78, 400_001), rng.normal(size=20_000) * 3, [0.0, -0.0, 1e-300]]
    )
    got, want = _apply(_exp_loop, x), np.exp(x)
    assert np.all(np.abs(got - want) <= 2 * ULP * want)


def test_vexp_inlined_under_the_kernels_fastmath_flags_and_the_nsz_trap():
    """The summing kernels inline vexp under fastmath "reassoc" + "contract": still within 2 ulp.
    With "nsz" added LLVM folds the rounding step away (the module docstring's warning): this
    test fails the day that stops being true, and the warning can go."""
    x = np.linspace(-600.0, 0.0, 20_001)
    want = np.exp(x)

    def loop(flags):
        @numba.njit(fastmath=flags)
        def f(x, out):
            for i in range(x.shape[0]):
                out[i] = vexp(x[i])

        return f

    from pcbfopt._compiled import certify, cloud

    for flags in (certify._FM, cloud._JIT_SUM["fastmath"]):
        assert "nsz" not in flags
        assert np.all(np.abs(_apply(loop(flags), x) - want) <= 2 * ULP * want)
    assert np.max(np.abs(_apply(loop({"reassoc", "contract", "nsz"}), x) / want - 1)) > 1e-3


def test_vexp_flushes_below_minus_708_and_handles_specials():
    x = np.array([-708.0, -708.3, -745.2, -1e300, -np.inf, 709.79, 1e10, np.inf, np.nan])
    got = _apply(_exp_loop, x)
    assert np.all(got[:5] == 0.0)
    assert np.all(np.isposinf(got[5:8]))
    assert np.isnan(got[8])


def test_vlog_within_three_ulp_including_subnormals():
    rng = np.random.default_rng(1)
    x = np.concatenate(
        [
            np.exp(rng.uniform(-744, 709, 200_000)),
            rng.uniform(0.5, 2.0, 50_000),
            1.0 + rng.normal(size=10_000) * 1e-8,
            [5e-324, 1e-310, 2.0**-1022, np.finfo(np.float64).max, 1.0, 2.0],
        ]
    )
    got, want = _apply(_log_loop, x), np.log(x)
    # relative to |log x| away from 1, absolute (≈ ulp of x − 1) near 1
    tol = 3 * ULP * np.maximum(np.abs(want), 1.0)
    assert np.all(np.abs(got - want) <= tol)
    assert got[-2] == 0.0


def test_vlog_specials():
    got = _apply(_log_loop, [0.0, -0.0, -1.0, np.inf, np.nan, -np.inf])
    assert got[0] == -np.inf and got[1] == -np.inf
    assert np.isnan(got[2]) and np.isposinf(got[3]) and np.isnan(got[4]) and np.isnan(got[5])


@given(st.floats(min_value=-707.9, max_value=709.7))
def test_vexp_property(v):
    got = _apply(_exp_loop, [v])[0]
    assert abs(got - np.exp(v)) <= 2 * ULP * np.exp(v)


@given(st.floats(min_value=5e-324, max_value=1.7e308))
def test_vlog_property(v):
    got = _apply(_log_loop, [v])[0]
    assert abs(got - np.log(v)) <= 3 * ULP * max(abs(np.log(v)), 1.0)


@numba.njit
def _key_max_min(x):
    hi = fkey(-np.inf)
    lo = fkey(np.inf)
    for i in range(x.shape[0]):
        hi = max(hi, fkey(x[i]))
        lo = min(lo, fkey(x[i]))
    return fkey_inv(hi), fkey_inv(lo)


@numba.njit
def _keys(x, out):
    for i in range(x.shape[0]):
        out[i] = fkey(x[i])


@numba.njit
def _unkeys(k, out):
    for i in range(k.shape[0]):
        out[i] = fkey_inv(k[i])


@given(st.lists(st.floats(allow_nan=False), min_size=1, max_size=40))
def test_fkey_orders_as_the_doubles(v):
    """max/min of the keys give numpy's max/min (bit for bit, −0.0 below +0.0), and the keys'
    order is the values' order."""
    x = np.asarray(v, dtype=np.float64)
    hi, lo = _key_max_min(x)
    assert hi == x.max() and lo == x.min()
    keys = np.empty(x.shape[0], dtype=np.int64)
    _keys(x, keys)
    i, j = np.meshgrid(np.arange(x.size), np.arange(x.size))
    strict = (x[i] < x[j]) | ((x[i] == x[j]) & np.signbit(x[i]) & ~np.signbit(x[j]))
    assert np.array_equal(keys[i] < keys[j], strict)
    back = np.empty_like(x)
    _unkeys(keys, back)
    assert np.array_equal(back.view(np.int64), x.view(np.int64))  # bit for bit


def test_fkey_roundtrip_specials():
    x = np.array([-np.inf, -1e308, -5e-324, -0.0, 0.0, 5e-324, 1.0, np.inf])
    keys = np.empty(x.size, dtype=np.int64)
    _keys(x, keys)
    assert np.all(np.diff(keys) > 0)
    hi, lo = _key_max_min(x[::-1].copy())
    assert hi == np.inf and lo == -np.inf
    assert np.signbit(_key_max_min(np.array([0.0, -0.0]))[1])
