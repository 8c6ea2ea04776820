"""OSQP backend (1.x API): ADMM, QP only (polytope).

The polytope program goes to ``osqp.OSQP().setup(P, q, A, l, u, **settings)`` with
``A = [A_eq; G; I_finite-bounds]``, ``l = [b; −∞; lb]``, ``u = [b; h; ub]`` (upper triangle of
``P``, CSC).

OSQP's defaults are not accurate enough for pcbfopt's check (method.md §5.5 measured errors up to
0.09 and, when infeasible, ``x`` filled with 2.1e9), so pcbfopt sets:

================  ========  =====================================================
setting           default   meaning (OSQP default)
================  ========  =====================================================
eps_abs           1e-9      absolute tolerance (1e-3)
eps_rel           1e-9      relative tolerance (1e-3)
polishing         True      active-set polish after ADMM (off)
polish_refine_iter 10       iterative refinement steps of the polish (3)
max_iter          200000    ADMM iterations (4000)
eps_prim_inf      1e-7      primal infeasibility tolerance (1e-4)
eps_dual_inf      1e-7      dual infeasibility tolerance (1e-4)
verbose           False
================  ========  =====================================================

Limitation: ADMM converges slowly on degenerate, LP-like programs (``P`` = 0 or rank-deficient
with many active constraints); at 1e-9 it can hit ``max_iter`` there — reported as
``max_iter``, never as optimal.

Accepted names: the fields of OSQP's settings object (``OSQPSettings``) plus ``x0`` (pcbfopt's
warm start: ``warm_start(x=x0)``). On any infeasible status ``x`` is None.

Output: OSQP 1.x prints "Polishing not needed - no active set detected at optimal point" on
every polished solve without active constraints, even with ``verbose = False`` (an open upstream
bug). Its Python module prints through ``PySys_WriteStdout`` (the ``sys.stdout`` object, not fd
1), so with ``verbose`` off the setup and solve run inside ``_quiet.capture`` of the Python
streams (``CAPTURE_OUTPUT``; no fd redirection, which costs ~4 syscalls per descriptor); what
was printed is kept in ``Solution.solver_output``. With ``verbose = True`` nothing is
captured: OSQP's log is printed as usual.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, csc, qp_form
from ._quiet import capture

NAME = "osqp"
PACKAGE = "osqp"
CONES = False
WARM_START = True
DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": True,
    "polish_refine_iter": 10,
    "max_iter": 200000,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "verbose": False,
}
CAPTURE_OUTPUT: dict[str, bool] | None = {"fds": False, "streams": True}
"""How ``solve`` captures what OSQP prints with ``verbose`` off (``_quiet.capture`` keywords)."""
STATUS_MAP: dict[str, Status] = {
    "solved": Status.optimal,
    "solved inaccurate": Status.inaccurate,
    "primal infeasible": Status.infeasible,
    "primal infeasible inaccurate": Status.infeasible,
    "dual infeasible": Status.error,
    "dual infeasible inaccurate": Status.error,
    "maximum iterations reached": Status.max_iter,
    "run time limit reached": Status.max_iter,
    "problem non convex": Status.error,
    "interrupted": Status.error,
    "unsolved": Status.error,
}

_NAMES: frozenset[str] | None = None
_NO_CAPTURE = nullcontext()


def setting_names() -> frozenset[str]:
    """Fields of OSQP's settings object, plus ``x0``."""
    global _NAMES
    if _NAMES is None:
        import osqp

        s = osqp.OSQP().ext.OSQPSettings()
        _NAMES = frozenset(a for a in dir(s) if not a.startswith("_")
                           and not callable(getattr(s, a))) | {"x0"}
    return _NAMES


def validate(backend: str, settings: dict) -> None:
    check_settings(backend, settings, setting_names())


def _form(program: Program) -> tuple:
    c = program.backend_cache.get("osqp")
    if c is None:
        f = qp_form(program)
        nv = program.nv
        eye = np.eye(nv)
        idx = np.union1d(f.lbi, f.ubi)
        M = np.vstack((f.A, f.G, eye[idx]))
        lo = np.concatenate((f.b, np.full(program.n_in, -np.inf), f.lb[idx]))
        hi = np.concatenate((f.b, f.h, f.ub[idx]))
        if M.shape[0] == 0:  # OSQP needs a constraint: add 0 ≤ 0·x ≤ 0... as a free row
            M = np.zeros((1, nv))
            lo, hi = np.array([-np.inf]), np.array([np.inf])
        c = (csc(np.triu(f.P)), np.array(f.q), csc(M), lo, hi, idx)
        program.backend_cache["osqp"] = c
    return c


def solve(program: Program, settings: dict) -> Solution:
    """Solve a cone-free program with OSQP."""
    import osqp

    t0 = time.perf_counter()
    P, q, M, lo, hi, idx = _form(program)
    opts = dict(settings)
    x0 = opts.pop("x0", None)
    solver = osqp.OSQP()
    # verbose: the user asked for OSQP's log, nothing is captured
    out = None if CAPTURE_OUTPUT is None or opts.get("verbose") else capture(**CAPTURE_OUTPUT)
    with out or _NO_CAPTURE:
        solver.setup(P, q, M, lo, hi, **opts)
        if x0 is not None:
            solver.warm_start(x=np.asarray(x0, dtype=float))
        t1 = time.perf_counter()
        res = solver.solve(raise_error=False)
        t2 = time.perf_counter()
    text = str(res.info.status)
    status = STATUS_MAP.get(text, Status.error)
    x = np.array(res.x) if status not in (Status.infeasible, Status.error) else None
    y = None
    cert = getattr(res, "prim_inf_cert", None)
    if status is Status.infeasible and cert is not None:
        # OSQP's δy (Mᵀδy ≈ 0, uᵀδy₊ + lᵀδy₋ < 0) in pcbfopt's layout, checked by pcbfopt
        # (solvers.decide_infeasible): bound rows split into their ub (δy > 0) and lb parts
        dy = np.asarray(cert, dtype=float)
        me, mi = program.n_eq, program.n_in
        if dy.shape[0] == me + mi + idx.size:
            wb = np.zeros(program.nv)
            wb[idx] = dy[me + mi:]
            program._farkas_candidate = (NAME, {
                "eq": dy[:me].copy(), "ineq": dy[me:me + mi].copy(),
                "lb": np.maximum(-wb, 0.0), "ub": np.maximum(wb, 0.0), "soc": []})
    if x is not None and res.y is not None:
        z = np.asarray(res.y, dtype=float)
        me, mi = program.n_eq, program.n_in
        zb = np.zeros(program.nv)
        if idx.size:
            zb[idx] = z[me + mi:me + mi + idx.size]
        y = {"eq": z[:me].copy(), "ineq": np.maximum(z[me:me + mi], 0.0),
             "lb": np.maximum(-zb, 0.0), "ub": np.maximum(zb, 0.0), "soc": []}
    sol = Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1, iterations=int(res.info.iter),
    )
    if out is not None and out.text:  # what OSQP printed, kept (with verbose off)
        sol.solver_output = out.text
    return sol
