"""The exact KL's summands in one parallel loop (reference: the numpy engine of
:func:`pcbfopt.leakage.bounds.exact_kl`; the tests compare both)."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["kl_summands"]


@numba.njit(parallel=True, cache=True)
def kl_summands(eps, delta, b, cut):  # pragma: no cover - jitted
    """For each sample ε_s (parallel over samples): a_j = b_j + ε_s·δ_j into one (U,) buffer,
    m = max_j a_j, then −(m + log Σ exp(a_j − m)) over the terms with a_j ≥ m − cut (each term
    left out is < e^−cut)."""
    S, d = eps.shape
    U = delta.shape[0]
    f = np.empty(S)
    dT = np.ascontiguousarray(delta.T)
    for s in numba.prange(S):
        a = b.copy()
        for k in range(d):
            ek = eps[s, k]
            for j in range(U):
                a[j] += ek * dT[k, j]
        m = a[0]
        for j in range(1, U):
            if a[j] > m:
                m = a[j]
        lo = m - cut
        acc = 0.0
        for j in range(U):
            if a[j] >= lo:
                acc += np.exp(a[j] - m)
        f[s] = -(m + np.log(acc))
    return f
