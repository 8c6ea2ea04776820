"""pcbfopt's own arithmetic on a backend's answer (method.md §5.6): the stacked dual vector and the
three optimality figures — primal residual, dual residual, duality gap — of
:meth:`pcbfopt.program.cone.Program._figures`. :func:`_figures_np` is the numpy reference of
the compiled :func:`pcbfopt._compiled.kkt.figures` (tests/test_verdicts.py checks both).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pcbfopt._compiled import kernels

_SPANS: dict[tuple, np.ndarray] = {}
_EMPTY = np.zeros(0)


def _kernels() -> Any:
    """The numba residual/KKT kernels (:mod:`pcbfopt._compiled.kkt`), or None (then
    :meth:`Program._check` uses numpy): see :func:`pcbfopt._compiled.kernels`."""
    return kernels("kkt")


def _span_array(spans: tuple) -> np.ndarray:
    """The cones' spans as an (s, 3) int64 array (cached per spans tuple)."""
    a = _SPANS.get(spans)
    if a is None:
        a = _SPANS[spans] = np.array(spans, dtype=np.int64).reshape(-1, 3)
    return a
_F64 = np.dtype(np.float64)


def _pieces(y: dict, spans: tuple) -> tuple | None:
    """``(eq, ineq, ub, lb, λ)`` of the duals ``y`` (λ the cones' multipliers concatenated),
    or None when ``y`` is malformed (a missing key, a cone multiplier of the wrong size)."""
    try:
        soc = y["soc"]
        if soc or spans:
            if len(soc) != len(spans):
                return None
            for (o, _, o2), ls in zip(spans, soc, strict=True):
                if len(ls) != o2 - o:
                    return None
            lam = np.concatenate(soc) if soc else _EMPTY
        else:
            lam = _EMPTY
        return y["eq"], y["ineq"], y["ub"], y["lb"], lam
    except (KeyError, ValueError, TypeError, IndexError):
        return None


def _stack(x: np.ndarray, parts: tuple, w0: int, w1: int, size: int) -> np.ndarray | None:
    """The stacked vector ``(x, y_eq, y_ineq, y_ub, y_lb, λ_1, …)`` of :meth:`Program._check`
    (float) from :func:`_pieces`, or None when a piece has the wrong size or type."""
    nv = x.shape[0]
    want = (w0 - nv, w1 - w0 - 2 * nv, nv, nv, size - w1)
    try:
        arrs = [np.asarray(a) for a in parts]
        if any(a.ndim != 1 or a.shape[0] != n for a, n in zip(arrs, want, strict=True)):
            return None
        v = np.concatenate((x, *arrs))
    except (ValueError, TypeError):
        return None
    if v.dtype != _F64:
        if v.dtype.kind not in "biuf":
            return None
        v = v.astype(float)
    return v


def _float_parts(parts: tuple) -> tuple | None:
    """The pieces as 1-D float64 arrays (what the numba kernels take), or None."""
    out = []
    for a in parts:
        if a.__class__ is not np.ndarray or a.dtype != _F64:
            try:
                a = np.asarray(a)
            except (ValueError, TypeError):
                return None
            if a.dtype.kind not in "biuf":
                return None
            a = a.astype(float)
        if a.ndim != 1:
            return None
        out.append(np.ascontiguousarray(a))
    return tuple(out)


def _figures_np(p: Any, x: np.ndarray, parts: tuple | None) -> tuple:
    """The numpy form of :func:`pcbfopt._compiled.kkt.figures` (the reference of the kernel, and the
    path without numba): ``(residual, objective, dual residual, dual scale, gap, gap scale)``,
    the dual four nan without usable duals (``parts`` None or malformed)."""
    nan = math.nan
    if x.shape != (p.nv,) or not math.isfinite(float(x.sum())):
        return math.inf, nan, nan, nan, nan, nan
    E, r, K, k, spans, Z, w0, w1, big, me, sa = p._form or p._vform()
    s = r - E @ x
    res = max(0.0, -float(s.min())) if s.size else 0.0
    eqr = p.A @ x - p.b
    if me:
        res = max(res, float(np.abs(eqr).max()))
    sv = K @ x + k
    for o, o1, o2 in spans:
        res = max(res, float(np.linalg.norm(sv[o1:o2])) - float(sv[o]))
    obj = float(x @ (0.5 * (p.P @ x) + p.q))
    v = None if parts is None else _stack(x, parts, w0, w1, Z.shape[1])
    if v is None or not np.isfinite(v).all():
        return res, obj, nan, nan, nan, nan
    nv = p.nv
    terms = Z * v  # row i: the terms of the stationarity sum
    st = p.q + terms.sum(axis=1)
    dsc = 1.0 + float((np.abs(p.q) + np.abs(terms).sum(axis=1)).max())
    w = v[w0:w1]
    lam = v[w1:]
    dres = max(float(np.abs(st).max()), -float(w.min()) if w.size else 0.0)
    gap = float(x @ st) + float(w @ s) - float(v[nv:w0] @ eqr) + float(lam @ sv)
    for o, o1, o2 in spans:
        dres = max(dres, float(np.linalg.norm(lam[o1:o2])) - float(lam[o]))
    return res, obj, dres, dsc, abs(gap), 1.0 + max(abs(obj), abs(obj - gap))

