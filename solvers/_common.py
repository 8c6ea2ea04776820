"""Helpers shared by the backends: cached matrix forms of a program, fast CSC, dual splitting.

Nothing here imports a native solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program

__all__ = ["QPForm", "qp_form", "csc", "light_csc", "triu_csc", "check_settings"]


class LightCSC:
    """The CSC arrays of a dense matrix without scipy's constructor checks.

    clarabel's Python API reads ``data``, ``indices``, ``indptr``, ``shape`` (and the format
    flags) from the object it is given, so this duck type is accepted; building it costs a few
    µs where ``scipy.sparse.csc_matrix`` costs tens, which dominated pcbfopt's overhead on
    step programs. Only for solvers that read the arrays (clarabel); OSQP gets scipy's type.
    """

    __slots__ = ("data", "indices", "indptr", "shape", "nnz")
    has_canonical_format = True
    has_sorted_indices = True
    format = "csc"

    def __init__(self, M: np.ndarray) -> None:
        m, n = M.shape
        MT = M.T
        mask = MT != 0.0
        counts = mask.sum(axis=1)
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        self.indices = np.nonzero(mask)[1].astype(np.int64)
        self.data = np.ascontiguousarray(MT[mask], dtype=float)
        self.indptr = indptr
        self.shape = (m, n)
        self.nnz = int(indptr[-1])


def light_csc(M: np.ndarray) -> LightCSC:
    return LightCSC(M)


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
    form = program.backend_cache.get("qp_form")
    if form is None:
        if program.has_cones:
            raise ValueError("qp_form needs a cone-free program (use Program.to_polytope)")
        form = QPForm(
            program.P, program.q, program.A, program.b, program.G, program.h,
            program.lb, program.ub,
            np.flatnonzero(np.isfinite(program.lb)), np.flatnonzero(np.isfinite(program.ub)),
        )
        program.backend_cache["qp_form"] = form
    return form


def independent_equalities(
    A: np.ndarray, b: np.ndarray, rtol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Full-row-rank equalities ``A' x = b'`` with the solutions of ``A x = b``, by SVD.

    ``A = U Σ Vᵀ``; with the r singular values above ``rtol · σ_max``, ``A' = U_rᵀ A`` and
    ``b' = U_rᵀ b``. Returns ``(A', b', U_r)`` (a multiplier ``y'`` of ``A'`` is ``U_r y'`` for
    ``A``), or None when ``A x = b`` is inconsistent (``b`` has a component outside the range).
    Active-set and NLP solvers (DAQP, quadprog, IPOPT) fail or misreport on dependent rows.
    """
    m = A.shape[0]
    if m == 0:
        return A, b, np.zeros((0, 0))
    U, sv, _ = np.linalg.svd(A, full_matrices=False)
    r = int((sv > rtol * max(sv[0], 1e-300)).sum()) if sv.size else 0
    Ur = U[:, :r]
    resid = b - Ur @ (Ur.T @ b)
    if np.abs(resid).max(initial=0.0) > 1e-9 * (1.0 + np.abs(b).max(initial=0.0)):
        return None
    if r == m:
        return A, b, np.eye(m)
    return Ur.T @ A, Ur.T @ b, Ur




def check_settings(backend: str, settings: dict, accepted: frozenset[str] | set[str]) -> None:
    """Raise SolverError naming the backend and the accepted names for an unknown setting."""
    from pcbfopt.errors import SolverError

    unknown = sorted(k for k in settings if k not in accepted)
    if unknown:
        raise SolverError(
            f"backend {backend!r}: unknown setting(s) {unknown}; accepted: "
            f"{', '.join(sorted(accepted))}"
        )
