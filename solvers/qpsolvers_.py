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
  ``Solution.extras`` where qpsolvers keeps it (osqp, piqp, proxqp, clarabel, scs) for the
  message, but the verdict on a not-found answer is pcbfopt's: the registry
  (:func:`pcbfopt.solvers.decide_infeasible`) looks for a Farkas certificate
  (:mod:`pcbfopt.program.farkas`) and says ``infeasible`` only when pcbfopt's check accepts one, and
  ``error`` otherwise — whatever the sub-solver's text says (quadprog's "constraints are
  inconsistent" was measured on feasible random QPs; ``qpsolvers:highs`` and
  ``qpsolvers:daqp`` say nothing at all).
- Dependent equality rows are reduced by pcbfopt first (SVD), as for the native DAQP.
- ``quadprog`` needs a positive definite ``P``: a semidefinite one (rank-deficient, LP) is
  ``error`` (qpsolvers raises ``ProblemError``) or, when the factorisation passes numerically,
  a wrong point that pcbfopt's KKT check marks ``inaccurate`` (measured: 42 of 600 random
  rank-deficient QPs).
- ``proxqp`` through qpsolvers uses proxsuite's one-shot ``solve`` function, which does not
  take ``eps_primal_inf``: it runs at proxsuite's default 1e-4, which method.md §5.5 found to
  declare feasible programs infeasible; such a claim finds no certificate and is reported ``error``.
- ``scs`` is a first-order conic solver: at 1e-9 tolerances it may hit its iteration limit,
  which comes back as ``found = False``.

Matrix format and output: each sub-solver gets the format qpsolvers hands it without
conversion (:func:`wants_sparse`: CSC for the sparse-only solvers, dense arrays for the others),
so qpsolvers raises no ``SparseConversionWarning``; ``osqp`` gets ``raise_error = False``
(OSQP's default, stated, which silences its ``PendingDeprecationWarning``). What remains —
qpsolvers' own warnings on a not-found answer ("Clarabel.rs terminated with status …"), text a
sub-solver prints through Python (OSQP's "Polishing not needed …") and, for sub-solvers not in
``SILENT_AT_FDS``, what native code writes to fds 1/2 (e.g. qpOASES' banner) — is captured
around the call (:mod:`pcbfopt.solvers._quiet`) and kept in ``Solution.solver_output``.
With ``verbose = True`` nothing is captured.
"""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, csc, independent_equalities, qp_form
from ._quiet import capture

NAME = "qpsolvers"
PACKAGE = "qpsolvers"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {}
STATUS_MAP: dict[str, Status] = {
    "found": Status.optimal,
    # not found: a claim only; the registry's Farkas check decides infeasible vs error
    "not found, sub-solver status mentions infeasibility": Status.infeasible,
    "not found, otherwise": Status.error,
}
INFEASIBLE_WHEN_NOT_FOUND: frozenset[str] = frozenset()
UNRELIABLE_INFEASIBLE = {
    "proxqp": "proxsuite's one-shot solve runs at eps_primal_inf = 1e-4, which declares "
              "feasible programs infeasible (method.md §5.5); use the native 'proxsuite' backend",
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
CAPTURE_OUTPUT: dict[str, bool] | None = {"streams": True, "warns": True}
"""How ``solve`` captures the call (``_quiet.capture`` keywords; fds unless the sub-solver is in
``SILENT_AT_FDS``); None: never."""
SILENT_AT_FDS = frozenset({"clarabel", "daqp", "highs", "osqp", "piqp", "proxqp", "quadprog",
                           "scs"})
"""Sub-solvers measured to write nothing to fds 1/2 with ``verbose`` off (tests/test_quiet.py
checks every installed one in a subprocess): their calls skip the fd redirection (~30 µs of
syscalls on this machine) and capture only the Python streams and warnings."""
_SPARSE: dict[str, bool] = {}  # wants_sparse per sub-solver, asked once
_NO_CAPTURE = nullcontext()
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
    # raise_error=False: OSQP's own default, stated (osqp 1.x warns that it will change)
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000,
             "eps_prim_inf": 1e-7, "eps_dual_inf": 1e-7, "raise_error": False},
    # the duality gap checked too: with eps_abs alone proxqp stops on the residuals and a tight
    # step program came back with gap 1.4e-5 (inaccurate by pcbfopt's verdict)
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "check_duality_gap": True,
               "eps_duality_gap_abs": 1e-9},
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


def wants_sparse(sub: str) -> bool:
    """True when qpsolvers hands ``sub`` CSC matrices only (it is in qpsolvers'
    ``sparse_solvers`` and not in its ``dense_solvers``: clarabel, highs, osqp, scs, …); qpsolvers
    converts a dense matrix for these with a ``SparseConversionWarning`` on every call. Solvers
    in both lists (piqp, proxqp) pick their dense or sparse backend from the matrix type: they get
    dense matrices, as do the dense-only ones (daqp, quadprog) and any solver in neither list."""
    import qpsolvers

    return sub in qpsolvers.sparse_solvers and sub not in qpsolvers.dense_solvers


def problem_of(program: Program, sparse: bool = False) -> tuple | None:
    """(qpsolvers.Problem with the bounds as rows, U, m_eq) of ``program``, built once per
    program and matrix format; None when its equalities are inconsistent. The bounds are rows
    ``±x ≤ ±bound`` (not qpsolvers' lb/ub), so every solver gets them and their multipliers come
    back in z. ``sparse``: ``P``, ``G``, ``A`` as ``scipy.sparse.csc_matrix`` (see
    :func:`wants_sparse`), otherwise dense arrays."""
    key = "qpsolvers_csc" if sparse else "qpsolvers"
    hit = program.backend_cache.get(key, False)
    if hit is not False:
        return hit
    import qpsolvers

    f = qp_form(program)
    eq = independent_equalities(f.A, f.b)
    if eq is None:
        program.backend_cache[key] = None
        return None
    Ae, be, U = eq
    me = Ae.shape[0]
    eye = np.eye(program.nv)
    G = np.vstack((f.G, eye[f.ubi], -eye[f.lbi]))
    h = np.concatenate((f.h, f.ub[f.ubi], -f.lb[f.lbi]))
    mat = csc if sparse else np.array
    problem = qpsolvers.Problem(
        mat(f.P), np.array(f.q),
        mat(G) if G.shape[0] else None, h if G.shape[0] else None,
        mat(Ae) if me else None, be if me else None,
    )
    hit = program.backend_cache[key] = (problem, U, me)
    return hit


def own_setup_seconds(sub: str, extras: dict, wall: float) -> float:
    """The sub-solver's own setup time (factorisation, workspace) inside ``solve_problem``'s call.

    qpsolvers times nothing itself; some sub-solvers say in ``Solution.extras`` how long their
    setup took: osqp (``info.setup_time``, seconds), scs (``setup_time``, milliseconds), clarabel
    (``solve_time``, seconds, the iterations only: its setup is the rest of the call). Others
    report nothing (or zeros unless asked for timings): 0, and their setup stays in the solve
    time, as the benchmark report says. Clamped to [0, wall].
    """
    if sub == "osqp":
        info = extras.get("info")
        setup = float(getattr(info, "setup_time", 0.0) or 0.0)
    elif sub == "scs":
        setup = float(extras.get("setup_time", 0.0) or 0.0) * 1e-3
    elif sub == "clarabel" and "solve_time" in extras:
        setup = wall - float(extras["solve_time"])
    else:
        setup = 0.0
    return min(max(setup, 0.0), wall) if math.isfinite(setup) else 0.0


def solve(program: Program, settings: dict, backend: str) -> Solution:
    """Solve a cone-free program with ``qpsolvers.solve_problem(..., solver=<sub>)``."""
    import qpsolvers

    sub = backend.split(":", 1)[1]
    t0 = time.perf_counter()
    f = qp_form(program)
    sparse = _SPARSE.get(sub)
    if sparse is None:
        sparse = _SPARSE[sub] = wants_sparse(sub)
    setup = problem_of(program, sparse)
    if setup is None:
        return Solution.failed(backend, "inconsistent equalities A x = b (detected by pcbfopt)",
                               status=Status.infeasible)
    problem, U, me = setup
    nv = program.nv
    opts = {**SUB_DEFAULTS.get(sub, {}), **settings}
    # verbose: the user asked for the sub-solver's log, nothing is captured
    out = None if CAPTURE_OUTPUT is None or opts.get("verbose") else capture(
        fds=sub not in SILENT_AT_FDS, **CAPTURE_OUTPUT)
    with out or _NO_CAPTURE:
        t1 = time.perf_counter()
        sol = qpsolvers.solve_problem(problem, solver=sub, **opts)
        t2 = time.perf_counter()
    found = bool(sol.found)
    text = _sub_status(sol)
    # not found: x is None and the registry's Farkas check decides (solvers.decide_infeasible)
    if found:
        status = Status.optimal
    elif sub in UNRELIABLE_INFEASIBLE:
        status = Status.error
        text = f"{text}; its own infeasibility claim is not used: {UNRELIABLE_INFEASIBLE[sub]}"
    elif sub in INFEASIBLE_WHEN_NOT_FOUND or "infeas" in text.lower():
        status = Status.infeasible
    else:
        status = Status.error
    text = f"found={found}" + (f" ({text})" if text else "")
    x = sol.x if found else None
    own_setup = own_setup_seconds(sub, sol.extras if isinstance(sol.extras, dict) else {}, t2 - t1)
    y: dict | None = None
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
    result = Solution.from_backend(
        program, backend, status, x, backend_status=text, y=y,
        build_time_s=t1 - t0 + own_setup, solve_time_s=t2 - t1 - own_setup,
    )
    if out is not None and out.text:  # what the sub-solver and qpsolvers said, kept
        result.solver_output = out.text
    return result
