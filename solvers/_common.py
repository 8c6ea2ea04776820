"""Helpers shared by the backends: cached matrix forms of a program, fast CSC, dual splitting.

Nothing here imports a native solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pcbfopt.program import Program

__all__ = ["QPForm", "qp_form", "csc", "triu_csc", "check_settings"]


def csc(M: np.ndarray) -> Any:
    """A ``scipy.sparse.csc_matrix`` of a dense matrix, built from its arrays directly.

    Structural zeros are dropped. Cheaper than ``csc_matrix(M)`` for the tiny matrices of a
    step program, which is what dominates pcbfopt's overhead.
    """
    from scipy.sparse import csc_matrix

    m, n = M.shape
    mask = M.T != 0.0  # column-major traversal
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(mask.sum(axis=1), out=indptr[1:])
    rows = np.nonzero(mask)[1]
    data = M.T[mask]
    out = csc_matrix((m, n))
    out.data = np.ascontiguousarray(data, dtype=float)
    out.indices = rows.astype(np.int32)
    out.indptr = indptr.astype(np.int32)
    out.has_sorted_indices = True
    return out


def triu_csc(P: np.ndarray) -> Any:
    """Upper triangle of ``P`` as CSC (what clarabel and OSQP read)."""
    return csc(np.triu(P))


@dataclass(frozen=True)
class QPForm:
    """A cone-free program as ``A x = b``, ``G x ≤ h`` and the finite bounds only.

    ``lbi`` / ``ubi`` are the indices of the finite lower / upper bounds.
    """

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    lbi: np.ndarray
    ubi: np.ndarray


def qp_form(program: Program) -> QPForm:
    """The cached :class:`QPForm` of a cone-free program."""
    form = program._cache.get("qp_form")
    if form is None:
        if program.has_cones:
            raise ValueError("qp_form needs a cone-free program (use Program.to_polytope)")
        form = QPForm(
            program.P, program.q, program.A, program.b, program.G, program.h,
            program.lb, program.ub,
            np.flatnonzero(np.isfinite(program.lb)), np.flatnonzero(np.isfinite(program.ub)),
        )
        program._cache["qp_form"] = form
    return form


def split_box_duals(
    program: Program, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Split a signed bound multiplier (``+`` upper active, ``−`` lower active) into (lb, ub)."""
    z = np.asarray(z, dtype=float)
    return np.maximum(-z, 0.0), np.maximum(z, 0.0)


def check_settings(backend: str, settings: dict, accepted: frozenset[str] | set[str]) -> None:
    """Raise SolverError naming the backend and the accepted names for an unknown setting."""
    from pcbfopt.errors import SolverError

    unknown = sorted(k for k in settings if k not in accepted)
    if unknown:
        raise SolverError(
            f"backend {backend!r}: unknown setting(s) {unknown}; accepted: "
            f"{', '.join(sorted(accepted))}"
        )
