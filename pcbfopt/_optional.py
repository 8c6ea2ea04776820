"""The argument forms of the compiled kernels (flat arrays, tuples of floats).

Whether compiled code runs at all is decided once, in :mod:`pcbfopt._compiled`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["flat", "as_tuple"]


# ------------------------------------------------------------ argument forms of the kernels
def flat(A: np.ndarray) -> np.ndarray:
    """A as a C-contiguous float64 1-D array (a view when it already is one): the kernels'
    form of (N, n) and (N, n, n) arrays, whose strides are then compile-time constants."""
    return np.ascontiguousarray(A, dtype=np.float64).reshape(-1)


def as_tuple(v) -> tuple:
    """A small vector or matrix as a flat tuple of floats (its length fixes n at compile
    time in the kernels)."""
    return tuple(np.asarray(v, dtype=np.float64).ravel().tolist())  # tolist: Python floats
