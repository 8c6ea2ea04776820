"""Small problem files in the Maros-Meszaros layout qpbenchmark reads, written by
scipy.io.savemat (shared by the loader and the benchmark tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io
import scipy.sparse as sp


def hs21_mat(path: Path) -> Path:
    """Hock-Schittkowski 21 in the Maros-Meszaros layout qpbenchmark reads (``sif2mat``):
    min 0.01 x1² + x2² (− 100) s.t. 10 x1 − x2 ≥ 10, 2 ≤ x1 ≤ 50, −50 ≤ x2 ≤ 50, with the
    bounds as the identity's rows under A and 1e20 for infinity. Optimum x = (2, 0), f = 0.04
    (without the constant r)."""
    scipy.io.savemat(path, {
        "P": sp.csc_matrix(np.diag([0.02, 2.0])), "q": np.zeros((2, 1)),
        "r": np.array([[-100.0]]),
        "A": sp.csc_matrix(np.array([[10.0, -1.0], [1.0, 0.0], [0.0, 1.0]])),
        "l": np.array([[10.0], [2.0], [-50.0]]), "u": np.array([[1e20], [50.0], [50.0]]),
        "n": np.array([[2]]), "m": np.array([[3]])})
    return path


def equality_mat(path: Path) -> Path:
    """min ½‖x‖² − x1 s.t. x1 + x2 = 1 (l = u), 0 ≤ x ≤ 1: x = (1, 0), f = −0.5."""
    scipy.io.savemat(path, {
        "P": sp.eye(2, format="csc"), "q": np.array([[-1.0], [0.0]]),
        "A": sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])),
        "l": np.array([[1.0], [0.0], [0.0]]), "u": np.array([[1.0], [1.0], [1.0]]),
        "n": np.array([[2]]), "m": np.array([[3]])})
    return path
