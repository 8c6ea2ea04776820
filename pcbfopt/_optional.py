"""Optional compiled paths: whether numba may be used, and lazy loading of numba modules.

Every numba path of pcbfopt has a numpy twin (the reference the tests compare it with).
``PCBFOPT_NO_NUMBA=1`` (or ``true``/``yes``) selects the numpy paths everywhere; without numba
installed they are used anyway. Modules that import numba are loaded on first use, so that
``import pcbfopt`` stays light.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

import numpy as np

__all__ = ["numba_allowed", "numba_module", "numba_cache_cold", "flat", "as_tuple"]

_LOADED: dict[str, ModuleType | None] = {}


def numba_allowed() -> bool:
    """False when ``PCBFOPT_NO_NUMBA`` is 1, true or yes."""
    return os.environ.get("PCBFOPT_NO_NUMBA", "").lower() not in ("1", "true", "yes")


def numba_module(name: str) -> ModuleType | None:
    """The numba-compiled module ``name`` (e.g. ``"pcbfopt._compiled.kkt"``), imported on first use;
    None when numba is missing or not allowed (then the caller's numpy path runs)."""
    if name not in _LOADED:
        mod = None
        if numba_allowed():
            try:
                mod = importlib.import_module(name)
            except ImportError:  # pragma: no cover - numba absent
                mod = None
        _LOADED[name] = mod
    return _LOADED[name]


def numba_cache_cold() -> bool:
    """True when numba's cache holds no compiled certificates' pass (pcbfopt._compiled.cloud's
    largest
    kernel, compiled by every run that computes certificates): the next such run compiles the
    kernels (the first run after an installation, or with an empty ``NUMBA_CACHE_DIR``). Only
    the cache index's presence is checked, so a kernel whose source changed reads as warm; it
    imports numba (not pcbfopt's kernels' compiled code). False without numba."""
    if numba_module("pcbfopt._compiled.cloud") is None:
        return False
    d = _LOADED["pcbfopt._compiled.cloud"]._pass_kernels[0]
    try:
        return not os.path.exists(d._cache._cache_file._index_path)
    except AttributeError:  # pragma: no cover - another numba's cache layout
        return False


# ------------------------------------------------------------ argument forms of the kernels
def flat(A: np.ndarray) -> np.ndarray:
    """A as a C-contiguous float64 1-D array (a view when it already is one): the kernels'
    form of (N, n) and (N, n, n) arrays, whose strides are then compile-time constants."""
    return np.ascontiguousarray(A, dtype=np.float64).reshape(-1)


def as_tuple(v) -> tuple:
    """A small vector or matrix as a flat tuple of floats (its length fixes n at compile
    time in the kernels)."""
    return tuple(np.asarray(v, dtype=np.float64).ravel().tolist())  # tolist: Python floats
