"""DAQP backend: dual active set, QP only (polytope).

The polytope program goes to ``daqp.solve(H, f, A, bupper, blower, sense, **settings)``: the
first ``nv`` entries of ``bupper``/``blower`` are the simple bounds, then the rows
``[A; G]`` with ``sense = 5`` (equality) for ``A`` and ``0`` (inequality) for ``G``.

Settings (the keys of ``daqp.Model().settings``, DAQP's documented parameters):
``primal_tol`` (1e-6), ``dual_tol`` (1e-12), ``zero_tol``, ``pivot_tol``, ``progress_tol``,
``cycle_tol``, ``iter_limit`` (10000), ``fval_bound``, ``eps_prox`` (−1e-6: a negative value
regularises a singular ``P`` automatically), ``eta_prox``, ``rho_soft``, ``w_soft``,
``rel_subopt``, ``abs_subopt``, ``sing_tol``, ``refactor_tol``, ``time_limit``,
``eq_reduction``, ``presolve``; plus pcbfopt's ``x0`` (``primal_start``, a warm start).
pcbfopt's default tightens ``primal_tol`` to 1e-9.

Dependent equality rows are reduced first (SVD, ``_common.independent_equalities``): with
them DAQP declared a feasible LP infeasible. Inconsistent equalities are reported infeasible
by pcbfopt.

Limitation: DAQP needs a positive definite ``P``; a singular one (rank-deficient, LP) goes
through its proximal-point iteration, which ends at tolerance ``eta_prox`` — usually accurate,
and pcbfopt's residual check downgrades it otherwise.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, independent_equalities, qp_form

NAME = "daqp"
PACKAGE = "daqp"
CONES = False
WARM_START = True
DEFAULTS: dict[str, Any] = {"primal_tol": 1e-9}
STATUS_MAP: dict[int, Status] = {
    2: Status.optimal,  # soft optimal (only with soft constraints, which pcbfopt never sets)
    1: Status.optimal,
    -1: Status.infeasible,
    -2: Status.error,  # cycling
    -3: Status.error,  # unbounded
    -4: Status.max_iter,
    -5: Status.error,  # non-convex
    -6: Status.error,  # overdetermined initial active set
    -7: Status.max_iter,  # time limit
    -8: Status.error,  # unsupported
}
_TEXT = {2: "SOFT_OPTIMAL", 1: "OPTIMAL", -1: "INFEASIBLE", -2: "CYCLE", -3: "UNBOUNDED",
         -4: "ITERLIMIT", -5: "NONCONVEX", -6: "OVERDETERMINED_INITIAL", -7: "TIMELIMIT",
         -8: "UNSUPPORTED"}

_NAMES: frozenset[str] | None = None


def setting_names() -> frozenset[str]:
    """DAQP's parameter names (``daqp.Model().settings`` keys) plus ``x0``."""
    global _NAMES
    if _NAMES is None:
        import daqp

        _NAMES = frozenset(daqp.Model().settings) | {"x0"}
    return _NAMES


def validate(backend: str, settings: dict) -> None:
    check_settings(backend, settings, setting_names())


_SENSE: dict[tuple, np.ndarray] = {}
_NO_ROWS: dict[int, np.ndarray] = {}


def _sense(nv: int, me: int, m: int) -> np.ndarray:
    s = _SENSE.get((nv, me, m))
    if s is None:
        s = np.zeros(nv + m, dtype=np.int32)
        s[nv:nv + me] = 5
        _SENSE[(nv, me, m)] = s
    return s


def _form(program: Program) -> tuple | None:
    c = program.backend_cache.get("daqp", False)
    if c is False:
        nv, mi = program.nv, program.n_in
        if program.n_eq == 0:  # the common case (step programs): no SVD
            # DAQP's memoryviews need writable buffers (it does not write to them): copies
            bu = np.concatenate((program.ub, program.h))
            bl = np.concatenate((program.lb, np.full(mi, -np.inf)))
            c = (np.array(program.P), np.array(program.q), np.array(program.G), bu, bl,
                 _sense(nv, 0, mi), 0, None)
        else:
            f = qp_form(program)
            eq = independent_equalities(f.A, f.b)
            if eq is None:
                c = None
            else:
                Ae, be, U = eq
                me = Ae.shape[0]
                m = me + mi
                M = np.vstack((Ae, f.G)) if m else np.zeros((0, nv))
                bu = np.concatenate((f.ub, be, f.h))
                bl = np.concatenate((f.lb, be, np.full(mi, -np.inf)))
                c = (np.array(f.P), np.array(f.q), np.array(M), bu, bl, _sense(nv, me, m),
                     me, U)
        program.backend_cache["daqp"] = c
    return c


def solve(program: Program, settings: dict) -> Solution:
    """Solve a cone-free program with DAQP."""
    import daqp

    t0 = time.perf_counter()
    form = _form(program)
    if form is None:
        return Solution.failed(NAME, "inconsistent equalities A x = b (detected by pcbfopt)",
                               status=Status.infeasible)
    H, q, M, bu, bl, sense, me, U = form
    if "x0" in settings:
        opts = dict(settings)
        x0 = opts.pop("x0")
        kw: dict[str, Any] = {} if x0 is None else {"primal_start": np.asarray(x0, dtype=float)}
    else:
        opts, kw = settings, {}
    t1 = time.perf_counter()
    # DAQP does not write to H, f, A or the bounds (checked); the sense flags are copied
    x, _fval, flag, inf = daqp.solve(H, q, M, bu, bl, sense.copy(), **kw, **opts)
    t2 = time.perf_counter()
    flag = int(flag)
    status = STATUS_MAP.get(flag, Status.error)
    text = _TEXT.get(flag, str(flag))
    y = None
    if status is Status.infeasible or status is Status.error:
        x = None
    else:
        lam = inf["lam"]
        nv = program.nv
        b = lam[:nv]
        if U is None and x.__class__ is np.ndarray:
            # duals and pcbfopt's residual/KKT checks in one numba call where it applies, on
            # the owned copy of x that from_backend would make (DAQP's x is a memoryview's)
            if not x.flags.owndata:
                x = x.copy()
            x.setflags(write=False)
            y = program._signed_duals(x, lam[nv:], b)
        if y is None:
            y = {
                "eq": _EMPTY if U is None else U @ lam[nv:nv + me],
                "ineq": np.maximum(lam[nv + me:], 0.0),
                "lb": np.maximum(-b, 0.0),
                "ub": np.maximum(b, 0.0),
                "soc": [],
            }
    return Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1, iterations=int(inf.get("iterations", -1)),
    )


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)
