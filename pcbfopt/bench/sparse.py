"""Sparse solves of a user's QP (:class:`pcbfopt.bench.formats.QP`) in the solver benchmark.

pcbfopt's own programs are dense (:class:`pcbfopt.program.cone.Program`); a QP read sparse
from a file (a Maros–Meszaros ``.mat``) stays sparse for the backends that take sparse
matrices:

- ``clarabel``: clarabel's native API here, ``[A; G; I_ub; −I_lb] x + s = [b; h; ub; −lb]``,
  ``s ∈ {0}^m_eq × R₊^…``, with pcbfopt's clarabel defaults (tolerances 1e-10 / 1e-11), the
  build (matrix assembly and ``DefaultSolver``) and the solve timed apart;
- ``osqp``, ``piqp``, ``proxsuite`` and ``qpsolvers:<solver>`` for qpsolvers' sparse solvers:
  ``qpsolvers.solve_problem`` with CSC matrices and the accuracy level's settings (qpsolvers
  gives one wall time: build and solve are not apart there, and only "found or not").

Every other backend is dense only: it gets the densified :class:`Program` when that is small
enough (:data:`DENSE_LIMIT` entries), else its row is skipped with the reason.

The figures are computed here from the returned x and multipliers, not read from the backend
(as ``qpsolvers.Solution`` does): with ``z_box`` positive on upper and negative on lower bounds,

- primal residual ``max(‖(Gx − h)₊‖∞, ‖Ax − b‖∞, ‖(lb − x)₊‖∞, ‖(x − ub)₊‖∞)``;
- dual residual ``‖Px + q + Gᵀz + Aᵀy + z_box‖∞``;
- duality gap ``|xᵀPx + qᵀx + hᵀz + bᵀy + ubᵀz_box₊ + lbᵀz_box₋|`` (finite bounds only),

as ``qpsolvers.Solution`` defines them (and qpbenchmark reports them).
"""

from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from pcbfopt.bench.formats import QP

__all__ = ["DENSE_LIMIT", "SparseResult", "Figures", "figures", "sparse_route", "solve"]

#: Entries of P, G and A (dense) above which a dense-only backend's row is skipped: 5e6
#: doubles are 40 MB, and a dense backend factorises matrices of that size in seconds to minutes.
DENSE_LIMIT = 5_000_000


@dataclass(frozen=True)
class SparseResult:
    """One sparse solve: the point and multipliers (None when there is none) and its times."""

    x: np.ndarray | None
    y: np.ndarray | None  # equalities
    z: np.ndarray | None  # inequalities (≥ 0)
    z_box: np.ndarray | None  # bounds: + upper, − lower
    status: str  # pcbfopt's Status value
    backend_status: str
    claimed_optimal: bool
    claimed_infeasible: bool
    build_time_s: float
    solve_time_s: float
    iterations: int | None


@dataclass(frozen=True)
class Figures:
    """The optimality figures of a point (absolute) and their scaled forms."""

    primal_residual: float
    dual_residual: float
    duality_gap: float
    objective: float
    primal_rel: float  # over 1 + the largest |right-hand side| (b, h, finite bounds)
    dual_rel: float  # over 1 + ‖q‖∞
    gap_rel: float  # over 1 + |objective|


def sparse_route(backend: str) -> str | None:
    """How ``backend`` solves a sparse QP: ``"clarabel"`` (native), a qpsolvers solver name,
    or None (dense only, or qpsolvers missing)."""
    if backend == "clarabel":
        return "clarabel"
    if importlib.util.find_spec("qpsolvers") is None:
        return None
    name = {"osqp": "osqp", "piqp": "piqp", "proxsuite": "proxqp"}.get(backend)
    if name is None and backend.startswith("qpsolvers:"):
        name = backend.split(":", 1)[1]
    if name is None:
        return None
    import qpsolvers

    return name if name in qpsolvers.sparse_solvers else None


def _rhs_scale(qp: QP) -> float:
    m = 0.0
    for a in (qp.b, qp.h, qp.lb[np.isfinite(qp.lb)], qp.ub[np.isfinite(qp.ub)]):
        if a.size:
            m = max(m, float(np.abs(a).max()))
    return 1.0 + m


def _dual(v: np.ndarray | None, n: int) -> np.ndarray | None:
    """A multiplier vector of n entries: zeros when there are no such constraints (or the
    backend returned an empty one for them), None when it is missing or misshapen."""
    if v is None or np.size(v) == 0:
        return np.zeros(n) if (n == 0 or v is not None) else None
    a = np.asarray(v, dtype=float).reshape(-1)
    return a if a.shape == (n,) else None


def figures(qp: QP, x: np.ndarray, y: np.ndarray | None, z: np.ndarray | None,
            z_box: np.ndarray | None) -> Figures:
    """The figures of the module's docstring at ``x`` (duals: nan without multipliers)."""
    x = np.asarray(x, dtype=float)
    P, G, A = qp.csc()
    Px = P @ x
    obj = float(0.5 * x @ Px + qp.q @ x)
    parts = [0.0]
    if qp.n_in:
        parts.append(float(np.maximum(G @ x - qp.h, 0.0).max()))
    if qp.n_eq:
        parts.append(float(np.abs(A @ x - qp.b).max()))
    parts.append(float(np.maximum(qp.lb - x, 0.0).max()))
    parts.append(float(np.maximum(x - qp.ub, 0.0).max()))
    pres = max(parts)
    dres = gap = math.nan
    yv, zv, zb = _dual(y, qp.n_eq), _dual(z, qp.n_in), _dual(z_box, qp.nv)
    if yv is not None and zv is not None and zb is not None:
        dres = float(np.abs(Px + qp.q + G.T @ zv + A.T @ yv + zb).max())
        up, lo = np.maximum(zb, 0.0), np.minimum(zb, 0.0)
        fu, fl = np.isfinite(qp.ub), np.isfinite(qp.lb)
        box = float(qp.ub[fu] @ up[fu] + qp.lb[fl] @ lo[fl])  # finite bounds only, as qpsolvers
        gap = abs(float(x @ Px + qp.q @ x + qp.h @ zv + qp.b @ yv) + box)
    return Figures(pres, dres, gap, obj, pres / _rhs_scale(qp),
                   dres / (1.0 + float(np.abs(qp.q).max())), gap / (1.0 + abs(obj)))


# ============================================================================ clarabel
_CLARABEL_STATUS = {"Solved": "optimal", "AlmostSolved": "inaccurate",
                    "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible",
                    "MaxIterations": "max_iter", "MaxTime": "max_iter"}


def _clarabel(qp: QP, settings: dict[str, Any]) -> SparseResult:
    import clarabel

    from pcbfopt.solvers import clarabel_

    t0 = time.perf_counter()
    P, G, A = qp.csc()
    ubi, lbi = np.flatnonzero(np.isfinite(qp.ub)), np.flatnonzero(np.isfinite(qp.lb))
    eye = sp.eye(qp.nv, format="csc")
    M = sp.vstack([A, G, eye[ubi], -eye[lbi]], format="csc")
    rhs = np.concatenate([qp.b, qp.h, qp.ub[ubi], -qp.lb[lbi]])
    cones = []
    if qp.n_eq:
        cones.append(clarabel.ZeroConeT(qp.n_eq))
    if M.shape[0] > qp.n_eq:
        cones.append(clarabel.NonnegativeConeT(M.shape[0] - qp.n_eq))
    s = clarabel.DefaultSettings()
    for k, v in {**clarabel_.DEFAULTS, **settings}.items():
        if k != "polish":
            setattr(s, k, v)
    solver = clarabel.DefaultSolver(sp.triu(P, format="csc"), qp.q, M, rhs, cones, s)
    t1 = time.perf_counter()
    sol = solver.solve()
    t2 = time.perf_counter()
    text = str(sol.status)
    status = _CLARABEL_STATUS.get(text, "error")
    x = z = y = zb = None
    if status in ("optimal", "inaccurate"):
        x = np.array(sol.x, dtype=float)
        zz = np.array(sol.z, dtype=float)
        o = np.cumsum([0, qp.n_eq, qp.n_in, ubi.size, lbi.size])
        y, z = zz[o[0]:o[1]], zz[o[1]:o[2]]
        zb = np.zeros(qp.nv)
        zb[ubi] += zz[o[2]:o[3]]
        zb[lbi] -= zz[o[3]:o[4]]
    return SparseResult(x, y, z, zb, status, text, text == "Solved",
                        text in ("PrimalInfeasible", "AlmostPrimalInfeasible"), t1 - t0, t2 - t1,
                        int(sol.iterations))


def _qpsolvers(qp: QP, solver: str, settings: dict[str, Any],
               x0: np.ndarray | None = None) -> SparseResult:
    import qpsolvers

    P, G, A = qp.csc()
    problem = qpsolvers.Problem(
        P, qp.q, G if qp.n_in else None, qp.h if qp.n_in else None,
        A if qp.n_eq else None, qp.b if qp.n_eq else None,
        qp.lb if np.isfinite(qp.lb).any() else None,
        qp.ub if np.isfinite(qp.ub).any() else None)
    t0 = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=solver, initvals=x0, **settings)
    t1 = time.perf_counter()
    found = bool(sol.found) and sol.x is not None
    x = np.array(sol.x, dtype=float) if found else None
    zb = None if not found or sol.z_box is None else np.array(sol.z_box, dtype=float)
    return SparseResult(
        x, None if not found or sol.y is None else np.array(sol.y, dtype=float),
        None if not found or sol.z is None else np.array(sol.z, dtype=float), zb,
        "optimal" if found else "error",
        f"qpsolvers {solver}: " + ("found" if found else "not found"), found, False,
        math.nan, t1 - t0, None)


def solve(qp: QP, backend: str, settings: dict[str, Any],
          x0: np.ndarray | None = None) -> SparseResult:
    """Solve ``qp`` sparse with ``backend`` (:func:`sparse_route` must not be None); ``x0``
    a warm start (qpsolvers' ``initvals``; clarabel takes none: an error)."""
    route = sparse_route(backend)
    if route is None:
        raise ValueError(f"backend {backend!r} takes no sparse matrices")
    if route == "clarabel":
        if x0 is not None:
            raise ValueError("clarabel takes no warm start")
        return _clarabel(qp, settings)
    return _qpsolvers(qp, route, settings, x0)
