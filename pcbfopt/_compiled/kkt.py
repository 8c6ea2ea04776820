"""The residual and KKT checks of :meth:`pcbfopt.program.cone.Program._check` as two numba calls.

Every solve runs the primal residual check (method.md §5.6) and, with ``verify``, the KKT check of
the returned duals. For a step program (2–3 variables, a few dozen rows) the numpy form is a
dozen array operations of about 1 µs each, which is most of pcbfopt's overhead over a fast
backend (DAQP solves one in 5 µs). These kernels compute the same quantities in one loop each;
:meth:`Program._check` uses them when numba is importable (loaded on the first check, so
``import pcbfopt`` stays light) and falls back to numpy otherwise; the tests run both.

The layout is :meth:`Program._vform`'s: ``E``/``r`` the inequality rows and right-hand sides,
``K``/``k`` the cones' stacked ``(cᵀ; F)``/``(d; g)``, ``spans`` (s, 3) the cones' offsets
``(o, o + 1, o + 1 + k)`` into ``K x + k``, ``Z`` the stationarity map of the stacked vector
``v = (x, y_eq, y_ineq, y_ub, y_lb, λ_1, …)``.
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np

from pcbfopt._compiled import JitOptions

__all__ = ["primal", "kkt", "stack", "primal_kkt", "kkt_parts", "signed_qp", "figures"]

_JIT: JitOptions = {"cache": True, "error_model": "numpy"}


@_nb.njit(**_JIT)
def primal(E, r, A, b, K, k, spans, x, P, q):
    """(residual, s = r − E x, sv = K x + k, objective ½xᵀPx + qᵀx); residual inf when x is
    not finite."""
    nv = x.shape[0]
    m = E.shape[0]
    s = np.empty(m)
    sv = np.empty(K.shape[0])
    tot = 0.0
    for j in range(nv):
        tot += x[j]
    if not math.isfinite(tot):
        return math.inf, s, sv, math.nan
    res = 0.0
    for i in range(m):
        e = r[i]
        for j in range(nv):
            e -= E[i, j] * x[j]
        s[i] = e
        res = max(res, -e)
    for i in range(A.shape[0]):
        e = -b[i]
        for j in range(nv):
            e += A[i, j] * x[j]
        res = max(res, abs(e))
    for i in range(K.shape[0]):
        e = k[i]
        for j in range(nv):
            e += K[i, j] * x[j]
        sv[i] = e
    for c in range(spans.shape[0]):
        o, o1, o2 = spans[c, 0], spans[c, 1], spans[c, 2]
        n2 = 0.0
        for i in range(o1, o2):
            n2 += sv[i] * sv[i]
        res = max(res, math.sqrt(n2) - sv[o])
    obj = 0.0  # xᵀ(½ P x + q), as Solution.from_backend's numpy form
    for i in range(nv):
        e = 0.0
        for j in range(nv):
            e += P[i, j] * x[j]
        obj += x[i] * (0.5 * e + q[i])
    return res, s, sv, obj


@_nb.njit(**_JIT)
def kkt(Z, q, v, s, sv, spans, w0, w1):
    """(worst unscaled KKT violation, max |dual|) at the stacked vector v (see the module)."""
    nv = q.shape[0]
    tot = 0.0
    for j in range(v.shape[0]):
        tot += v[j]
    if tot != tot:  # a nan multiplier (or ±inf ones): nan, as the numpy form, never a pass
        return math.nan, math.nan
    worst = 0.0
    for i in range(nv):  # stationarity
        e = q[i]
        for j in range(v.shape[0]):
            e += Z[i, j] * v[j]
        worst = max(worst, abs(e))
    for j in range(w0, w1):  # complementarity and sign of the linear multipliers
        worst = max(worst, abs(v[j] * s[j - w0]), -v[j])
    ymax = 0.0
    for j in range(nv, v.shape[0]):
        ymax = max(ymax, abs(v[j]))
    for c in range(spans.shape[0]):  # the cones' multipliers: in the dual cone, complementary
        o, o1, o2 = spans[c, 0], spans[c, 1], spans[c, 2]
        q2 = 0.0
        dot = v[w1 + o] * sv[o]
        for i in range(o1, o2):
            q2 += v[w1 + i] * v[w1 + i]
            dot += v[w1 + i] * sv[i]
        worst = max(worst, math.sqrt(q2) - v[w1 + o], abs(dot))
    return worst, ymax


@_nb.njit(**_JIT)
def stack(x, eq, ineq, ub, lb, lam, w0, w1, size):
    """(ok, v): the stacked vector ``(x, y_eq, y_ineq, y_ub, y_lb, λ…)`` of :func:`kkt`; ok
    False when a piece has the wrong size (the sizes follow from ``w0 = nv + m_eq``,
    ``w1 = w0 + m_in + 2 nv`` and ``size``)."""
    nv = x.shape[0]
    ok = (eq.shape[0] == w0 - nv and ineq.shape[0] == w1 - w0 - 2 * nv and ub.shape[0] == nv
          and lb.shape[0] == nv and lam.shape[0] == size - w1)
    v = np.empty(size if ok else 0)
    if not ok:
        return False, v
    m_in = ineq.shape[0]
    v[:nv] = x
    v[nv:w0] = eq
    v[w0:w0 + m_in] = ineq
    v[w0 + m_in:w0 + m_in + nv] = ub
    v[w1 - nv:w1] = lb
    v[w1:] = lam
    return True, v


@_nb.njit(**_JIT)
def primal_kkt(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1, eq, ineq, ub, lb, lam):
    """:func:`primal` and :func:`kkt` in one call (a solve that has duals needs both), the
    duals as their pieces (``lam`` the cones' multipliers, concatenated):
    ``(residual, objective, worst, ymax)``, floats only (returning the slack arrays would cost
    more than the check); worst is nan when x is not finite or a piece has the wrong size."""
    res, s, sv, obj = primal(E, r, A, b, K, k, spans, x, P, q)
    ok, v = stack(x, eq, ineq, ub, lb, lam, w0, w1, Z.shape[1])
    if res == math.inf or not ok:
        return res, obj, math.nan, 0.0
    worst, ymax = kkt(Z, q, v, s, sv, spans, w0, w1)
    return res, obj, worst, ymax


@_nb.njit(**_JIT)
def kkt_parts(Z, q, x, eq, ineq, ub, lb, lam, s, sv, spans, w0, w1):
    """:func:`kkt` with the duals as their pieces (as :func:`primal_kkt`); worst nan when a
    piece has the wrong size."""
    ok, v = stack(x, eq, ineq, ub, lb, lam, w0, w1, Z.shape[1])
    if not ok:
        return math.nan, 0.0
    return kkt(Z, q, v, s, sv, spans, w0, w1)


@_nb.njit(**_JIT)
def signed_qp(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1, lrow, lbnd):
    """A cone- and equality-free QP backend's signed multipliers (``lrow`` of the rows
    ``G x ≤ h``, ``lbnd`` of the bounds: + upper active, − lower active) as pcbfopt's duals
    ``(ineq, lb, ub)`` = ``(max(lrow, 0), max(−lbnd, 0), max(lbnd, 0))`` (nan kept), with
    :func:`primal_kkt` on them: ``(ineq, lb, ub, residual, objective, worst, ymax)``."""
    nv = x.shape[0]
    ineq = np.empty(lrow.shape[0])
    lb = np.empty(nv)
    ub = np.empty(nv)
    for i in range(lrow.shape[0]):
        e = lrow[i]
        ineq[i] = 0.0 if e < 0.0 else e  # nan stays nan, as np.maximum
    for j in range(nv):
        e = lbnd[j]
        ub[j] = 0.0 if e < 0.0 else e
        lb[j] = 0.0 if -e < 0.0 else -e
    none = np.empty(0)
    res, obj, worst, ymax = primal_kkt(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1, none,
                                       ineq, ub, lb, none)
    return ineq, lb, ub, res, obj, worst, ymax


@_nb.njit(**_JIT)
def figures(E, r, A, b, K, k, spans, x, P, q, Z, w0, w1, eq, ineq, ub, lb, lam):
    """The three optimality figures of :meth:`pcbfopt.program.cone.Program._figures` in one loop
    (its numpy form, :func:`pcbfopt.program.checks._figures_np`, is the reference):
    ``(residual, objective, dual residual, dual scale, gap, gap scale)``.

    - residual, objective: :func:`primal` (inf / nan when x is not finite);
    - dual residual: ``max(‖Z v + q‖∞, max(−w)⁺, max_i (‖λ_i1‖ − λ_i0)⁺)`` — stationarity,
      the sign of the linear multipliers w = (y_ineq, y_ub, y_lb), the cones' dual membership;
      its scale ``1 + max_i (|q_i| + Σ_j |Z_ij v_j|)``, the size of the terms row i sums;
    - gap: ``|xᵀ(Z v + q) + Σ w_j s_j + Σ_i λ_iᵀ(K x + k)_i − y_eqᵀ(A x − b)|``, which equals
      ``|primal − dual objective|`` (the dual objective ``−½xᵀPx − bᵀy_eq − rᵀw − Σ λ_iᵀk_i``)
      written in slacks; its scale ``1 + max(|primal objective|, |dual objective|)``.

    The dual figures are nan when a piece has the wrong size, a multiplier is not finite or x
    is not finite (nan never passes a ``≤`` test)."""
    res, s, sv, obj = primal(E, r, A, b, K, k, spans, x, P, q)
    ok, v = stack(x, eq, ineq, ub, lb, lam, w0, w1, Z.shape[1])
    nan = math.nan
    if res == math.inf or not ok:
        return res, obj, nan, nan, nan, nan
    tot = 0.0
    for j in range(v.shape[0]):
        tot += v[j]
    if not math.isfinite(tot):
        return res, obj, nan, nan, nan, nan
    nv = q.shape[0]
    dres = 0.0
    dsc = 0.0
    gap = 0.0
    for i in range(nv):  # stationarity and its scale
        e = q[i]
        a = abs(q[i])
        for j in range(v.shape[0]):
            t = Z[i, j] * v[j]
            e += t
            a += abs(t)
        dres = max(dres, abs(e))
        dsc = max(dsc, a)
        gap += x[i] * e
    for j in range(w0, w1):  # sign of the linear multipliers, their complementarity
        dres = max(dres, -v[j])
        gap += v[j] * s[j - w0]
    for i in range(A.shape[0]):
        e = -b[i]
        for j in range(nv):
            e += A[i, j] * x[j]
        gap -= v[nv + i] * e
    for c in range(spans.shape[0]):  # the cones' multipliers: dual membership, complementarity
        o, o1, o2 = spans[c, 0], spans[c, 1], spans[c, 2]
        q2 = 0.0
        gap += v[w1 + o] * sv[o]
        for i in range(o1, o2):
            q2 += v[w1 + i] * v[w1 + i]
            gap += v[w1 + i] * sv[i]
        dres = max(dres, math.sqrt(q2) - v[w1 + o])
    dobj = obj - gap
    return res, obj, dres, 1.0 + dsc, abs(gap), 1.0 + max(abs(obj), abs(dobj))
