"""The right-hand sides of :class:`pcbfopt.program.fast_path.StepQP`'s DAQP step in one numba call.

Filling the polytope rows' right-hand sides is a few small numpy operations around a ~5 µs
DAQP solve; :func:`rhs` does the same arithmetic in one loop; :mod:`pcbfopt.program.fast_path` uses
it when numba is importable and runs its numpy form otherwise (``tests/test_fast_step.py``
checks the two against each other). The answer becomes a Solution through
:meth:`pcbfopt.program.solution.Solution.from_backend`, as every backend's (its checks are
:func:`pcbfopt._compiled.kkt.figures`).
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np

from pcbfopt._compiled import JitOptions

__all__ = ["rhs"]

_JIT: JitOptions = {"cache": True, "error_model": "numpy"}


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
