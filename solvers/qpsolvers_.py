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

- qpsolvers reports only ``found``; pcbfopt maps ``found = False`` to ``infeasible``
  (``backend_status`` says that qpsolvers does not distinguish infeasibility from a solver
  failure). Use the native backend when the difference matters.
- ``quadprog`` needs a positive definite ``P``: a semidefinite one (rank-deficient, LP) is
  ``error`` (qpsolvers raises ``ProblemError``).
- ``proxqp`` through qpsolvers uses proxsuite's one-shot ``solve`` function, which does not
  take ``eps_primal_inf``: it runs at proxsuite's default 1e-4, which SPEC §F found to declare
  feasible programs infeasible. Use the native ``proxsuite`` backend.
- ``scs`` is a first-order conic solver: at 1e-9 tolerances it may hit its iteration limit,
  which comes back as ``found = False``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.program import Program
from pcbfopt.solution import Solution, Status

from ._common import check_settings, qp_form

NAME = "qpsolvers"
PACKAGE = "qpsolvers"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {}
STATUS_MAP: dict[bool, Status] = {True: Status.optimal, False: Status.infeasible}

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


def solve(program: Program, settings: dict, backend: str) -> Solution:
    """Solve a cone-free program with ``qpsolvers.solve_problem(..., solver=<sub>)``."""
    import qpsolvers

    sub = backend.split(":", 1)[1]
    t0 = time.perf_counter()
    f = qp_form(program)
    nv = program.nv
    eye = np.eye(nv)
    G = np.vstack((f.G, eye[f.ubi], -eye[f.lbi]))
    h = np.concatenate((f.h, f.ub[f.ubi], -f.lb[f.lbi]))
    problem = qpsolvers.Problem(
        np.array(f.P), np.array(f.q),
        G if G.shape[0] else None, h if G.shape[0] else None,
        np.array(f.A) if program.n_eq else None, np.array(f.b) if program.n_eq else None,
    )
    opts = {**SUB_DEFAULTS.get(sub, {}), **settings}
    t1 = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=sub, **opts)
    t2 = time.perf_counter()
    found = bool(sol.found)
    status = STATUS_MAP[found]
    text = "found" if found else (
        "found=False (infeasible or solver failure: qpsolvers does not distinguish)")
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
            "eq": np.asarray(sol.y, dtype=float) if program.n_eq and sol.y is not None
            else np.zeros(program.n_eq),
            "ineq": z[:mi].copy(), "lb": y_lb, "ub": y_ub, "soc": [],
        }
    return Solution.from_backend(
        program, backend, status, x, backend_status=text, y=y,
        build_time_s=t1 - t0, solve_time_s=t2 - t1,
    )
