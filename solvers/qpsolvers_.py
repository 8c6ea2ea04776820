"""qpsolvers backend: ``qpsolvers:<solver>`` runs any QP solver qpsolvers wraps (polytope).

The polytope program goes to ``qpsolvers.solve_problem(Problem(P, q, G, h, A, b), solver)``
with the finite bounds folded into ``G`` (so that every sub-solver sees the same rows and no
infinite entries). Solvers known here: see ``pcbfopt.solvers.QPSOLVERS_PACKAGES``.

Settings are passed through to the sub-solver and validated against its option names where
pcbfopt knows them (``clarabel``, ``daqp``, ``osqp``, ``piqp``, ``proxqp`` reuse the native
backends' lists; ``quadprog`` has none; ``scs`` and ``highs`` the documented ones listed in
``SUB_SETTINGS``); every sub-solver also accepts ``initvals`` and ``verbose``. Sub-solvers with
tunable accuracy get pcbfopt's tight tolerances (``SUB_DEFAULTS``).

Limitations, kept honest:

- qpsolvers reports only ``found``. pcbfopt reads the sub-solver's own status from
  ``Solution.extras`` where qpsolvers keeps it (osqp, piqp, proxqp, clarabel, scs): a status
  that mentions infeasibility is ``infeasible``; any other not-found is ``error`` — never a
  guessed infeasibility (quadprog's "constraints are inconsistent" was measured on feasible
  random QPs, so it is not trusted either). Use the native backend when the
  difference matters (e.g. ``qpsolvers:highs``, ``qpsolvers:daqp`` say nothing more).
- Dependent equality rows are reduced by pcbfopt first (SVD), as for the native DAQP.
- ``quadprog`` needs a positive definite ``P``: a semidefinite one (rank-deficient, LP) is
  ``error`` (qpsolvers raises ``ProblemError``) or, when the factorisation passes numerically,
  a wrong point that pcbfopt's KKT check marks ``inaccurate`` (measured: 42 of 600 random
  rank-deficient QPs).
- ``proxqp`` through qpsolvers uses proxsuite's one-shot ``solve`` function, which does not
  take ``eps_primal_inf``: it runs at proxsuite's default 1e-4, which SPEC §F found to declare
  feasible programs infeasible: its "infeasible" is therefore reported as ``error``. Use the
  native ``proxsuite`` backend.
- ``scs`` is a first-order conic solver: at 1e-9 tolerances it may hit its iteration limit,
  which comes back as ``found = False``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, independent_equalities, qp_form

NAME = "qpsolvers"
PACKAGE = "qpsolvers"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {}
STATUS_MAP: dict[str, Status] = {
    "found": Status.optimal,
    "not found, sub-solver status mentions infeasibility": Status.infeasible,
    "not found, otherwise": Status.error,
}
INFEASIBLE_WHEN_NOT_FOUND: frozenset[str] = frozenset()
UNRELIABLE_INFEASIBLE = {
    "proxqp": "proxsuite's one-shot solve runs at eps_primal_inf = 1e-4, which declares "
              "feasible programs infeasible (SPEC §F); use the native 'proxsuite' backend",
}


def _sub_status(sol: Any) -> str:
    """The sub-solver's own status text, where qpsolvers keeps it in ``extras``."""
    ex = getattr(sol, "extras", None) or {}
    info = ex.get("info") if isinstance(ex, dict) else None
    for obj in (info, ex):
        if obj is None:
            continue
        st = obj.get("status") if isinstance(obj, dict) else getattr(obj, "status", None)
        if st is not None:
            return str(st)
    return ""

COMMON = frozenset({"initvals", "verbose"})
SUB_SETTINGS: dict[str, frozenset[str]] = {
    "quadprog": frozenset(),
    "scs": frozenset({"eps_abs", "eps_rel", "eps_infeas", "max_iters", "time_limit_secs",
                      "normalize", "scale", "adaptive_scale", "rho_x", "alpha",
                      "acceleration_lookback", "acceleration_interval", "warm_start"}),
    "proxqp": frozenset({"eps_abs", "eps_rel", "rho", "mu_eq", "mu_in", "max_iter",
                         "compute_preconditioner", "compute_timings", "initial_guess",
                         "check_duality_gap", "eps_duality_gap_abs", "eps_duality_gap_rel",
                         "primal_infeasibility_solving", "default_H_eigenvalue_estimate",
                         "backend"}),
    "highs": frozenset({"time_limit", "primal_feasibility_tolerance",
                        "dual_feasibility_tolerance", "qp_iteration_limit", "output_flag"}),
}
SUB_DEFAULTS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000,
             "eps_prim_inf": 1e-7, "eps_dual_inf": 1e-7},
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "highs": {"output_flag": False},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 1e-10},
    "clarabel": {"tol_feas": 1e-9, "tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9},
    "daqp": {"primal_tol": 1e-9},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100000},
}


def _native_names(sub: str) -> frozenset[str] | None:
    if sub == "clarabel":
        from . import clarabel_

        return clarabel_.setting_names()
    if sub == "osqp":
        from . import osqp_

        return osqp_.setting_names() - {"x0"}
    if sub == "piqp":
        from . import piqp_

        return piqp_.setting_names()
    if sub == "daqp":
        from . import daqp_

        return daqp_.setting_names() - {"x0"}
    return SUB_SETTINGS.get(sub)


def validate(backend: str, settings: dict) -> None:
    sub = backend.split(":", 1)[1]
    names = _native_names(sub)
    if names is None:
        names = frozenset()
        # unknown option list: only the common ones are accepted
    check_settings(backend, settings, names | COMMON)


def problem_of(program: Program) -> tuple | None:
    """(qpsolvers.Problem with the bounds as rows, U, m_eq) of ``program``, built once per
    program; None when its equalities are inconsistent. The bounds are rows ``±x ≤ ±bound``
    (not qpsolvers' lb/ub), so every solver gets them and their multipliers come back in z."""
    hit = program._cache.get("qpsolvers", False)
    if hit is not False:
        return hit
    import qpsolvers

    f = qp_form(program)
    eq = independent_equalities(f.A, f.b)
    if eq is None:
        program._cache["qpsolvers"] = None
        return None
    Ae, be, U = eq
    me = Ae.shape[0]
    eye = np.eye(program.nv)
    G = np.vstack((f.G, eye[f.ubi], -eye[f.lbi]))
    h = np.concatenate((f.h, f.ub[f.ubi], -f.lb[f.lbi]))
    problem = qpsolvers.Problem(
        np.array(f.P), np.array(f.q),
        G if G.shape[0] else None, h if G.shape[0] else None,
        Ae if me else None, be if me else None,
    )
    hit = program._cache["qpsolvers"] = (problem, U, me)
    return hit


def solve(program: Program, settings: dict, backend: str) -> Solution:
    """Solve a cone-free program with ``qpsolvers.solve_problem(..., solver=<sub>)``."""
    import qpsolvers

    sub = backend.split(":", 1)[1]
    t0 = time.perf_counter()
    f = qp_form(program)
    setup = problem_of(program)
    if setup is None:
        return Solution.failed(backend, "inconsistent equalities A x = b (detected by pcbfopt)",
                               status=Status.infeasible)
    problem, U, me = setup
    nv = program.nv
    opts = {**SUB_DEFAULTS.get(sub, {}), **settings}
    t1 = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=sub, **opts)
    t2 = time.perf_counter()
    found = bool(sol.found)
    text = _sub_status(sol)
    if found:
        status = Status.optimal
    elif sub in UNRELIABLE_INFEASIBLE:
        status = Status.error
        text = f"{text}; not trusted as infeasible: {UNRELIABLE_INFEASIBLE[sub]}"
    elif sub in INFEASIBLE_WHEN_NOT_FOUND or "infeas" in text.lower():
        status = Status.infeasible
    else:
        status = Status.error
    text = f"found={found}" + (f" ({text})" if text else "")
    x = sol.x if found else None
    y = None
    if found and sol.z is not None:
        mi = program.n_in
        z = np.asarray(sol.z, dtype=float)
        y_ub = np.zeros(nv)
        y_lb = np.zeros(nv)
        y_ub[f.ubi] = z[mi:mi + f.ubi.size]
        y_lb[f.lbi] = z[mi + f.ubi.size:]
        y = {
            "eq": U @ np.asarray(sol.y, dtype=float) if me and sol.y is not None
            else np.zeros(program.n_eq),
            "ineq": z[:mi].copy(), "lb": y_lb, "ub": y_ub, "soc": [],
        }
    return Solution.from_backend(
        program, backend, status, x, backend_status=text, y=y,
        build_time_s=t1 - t0, solve_time_s=t2 - t1,
    )
