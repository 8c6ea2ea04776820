"""The per-step work of :class:`pcbfopt.program.fast_path.StepQP` on DAQP as two numba calls.

A step of the fast path is a few dozen small numpy operations around a ~5 µs DAQP solve:
filling the right-hand sides of the polytope rows, and after the solve mapping DAQP's signed
multipliers to pcbfopt's duals, the primal residual of SPEC §F and the objective. These
kernels do the same arithmetic in one loop each; :mod:`pcbfopt.program.fast_path` uses them when
numba is importable and runs its numpy form otherwise (``tests/test_fast_step.py`` checks the
two against each other).
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np

__all__ = ["rhs", "post"]

_JIT = {"cache": True, "error_model": "numpy"}


@_nb.njit(**_JIT)
def rhs(A, b, ub, c1, r1, c2, r2, k, q):
    """``(bu, finite)``: DAQP's upper bounds ``(ub, h)`` with ``h`` the right-hand sides of
    ``k`` (1 or 2) balls' inscribed polytopes ``A u ≤ r_i b + A c_i`` (ball ``(c_i, r_i)`` in
    u-space); finite: ``h`` and ``q`` are finite."""
    n = ub.shape[0]
    f = A.shape[0]
    bu = np.empty(n + k * f)
    for j in range(n):
        bu[j] = ub[j]
    tot = 0.0
    for i in range(k):
        c = c1 if i == 0 else c2
        r = r1 if i == 0 else r2
        o = n + i * f
        for row in range(f):
            e = r * b[row]
            for j in range(n):
                e += A[row, j] * c[j]
            bu[o + row] = e
            tot += e
    for j in range(q.shape[0]):
        tot += q[j]
    return bu, math.isfinite(tot)


@_nb.njit(**_JIT)
def post(x, lam, G, h, u_max, pdiag, P, q):
    """``(ineq, lb, ub, residual, finite, objective)`` of a DAQP answer on the polytope step
    program: the duals ``max(lam_rows, 0)``, ``max(−lam_bounds, 0)``, ``max(lam_bounds, 0)``
    (nan kept, as ``np.maximum``), the largest violation of ``G x ≤ h`` and ``|x_i| ≤ u_max``
    (``u_max`` nan: no box) floored at 0, and ``½xᵀPx + qᵀx`` (``pdiag`` not nan: ``P = pdiag
    I``); finite False (and no residual) when x is not finite."""
    n = x.shape[0]
    m = G.shape[0]
    ineq = np.empty(m)
    lb = np.empty(n)
    ub = np.empty(n)
    for i in range(m):
        e = lam[n + i]
        ineq[i] = 0.0 if e < 0.0 else e
    for j in range(n):
        e = lam[j]
        ub[j] = 0.0 if e < 0.0 else e
        lb[j] = 0.0 if -e < 0.0 else -e
    tot = 0.0
    for j in range(n):
        tot += x[j]
    if not math.isfinite(tot):
        return ineq, lb, ub, math.nan, False, math.nan
    res = 0.0
    for i in range(m):
        e = -h[i]
        for j in range(n):
            e += G[i, j] * x[j]
        res = max(res, e)
    if u_max == u_max:
        for j in range(n):
            res = max(res, abs(x[j]) - u_max)
    obj = 0.0
    if pdiag == pdiag:
        for j in range(n):
            obj += x[j] * (0.5 * pdiag * x[j] + q[j])
    else:
        for i in range(n):
            e = 0.0
            for j in range(n):
                e += P[i, j] * x[j]
            obj += x[i] * (0.5 * e + q[i])
    return ineq, lb, ub, res, True, obj
