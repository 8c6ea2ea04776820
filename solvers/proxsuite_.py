"""ProxQP backend (proxsuite, dense): proximal augmented Lagrangian, QP only (polytope).

The polytope program goes to ``proxsuite.proxqp.dense.QP(nv, m_eq, m_in, box)`` as
``A x = b``, ``−∞ ≤ G x ≤ h`` and, when some bound is finite, proxsuite's box
``lb ≤ x ≤ ub``. A fresh QP is built for every solve.

Settings (``qp.settings`` attribute names; pcbfopt's defaults in ``DEFAULTS``):

================  ========  ======================================================
setting           default   meaning
================  ========  ======================================================
eps_abs           1e-9      absolute primal/dual tolerance (proxsuite: 1e-5)
eps_rel           0         relative tolerance
eps_primal_inf    1e-12     primal infeasibility tolerance (proxsuite: 1e-4)
eps_dual_inf      1e-12     dual infeasibility tolerance (proxsuite: 1e-4)
max_iter          10000     outer iterations
verbose           False
================  ========  ======================================================

Why ``eps_primal_inf = 1e-12``: method.md §5.5 records that at proxsuite's default (1e-4) feasible
programs were declared infeasible; the infeasibility test compares a certificate residual with
this tolerance, and 1e-12 (measured by tests/test_backends.py) keeps every feasible reference and
random program feasible while disjoint balls are still reported infeasible.

``WARM_START = False``: method.md §5.5 measured proxsuite's warm start returning wrong answers, and
pcbfopt builds a fresh QP per solve; no initial guess is offered.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.errors import SolverError
from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, qp_form

NAME = "proxsuite"
PACKAGE = "proxsuite"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 0.0,
    "eps_primal_inf": 1e-12,
    "eps_dual_inf": 1e-12,
    "max_iter": 10000,
    "verbose": False,
}
STATUS_MAP: dict[str, Status] = {
    "PROXQP_SOLVED": Status.optimal,
    "PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE": Status.infeasible,
    "PROXQP_MAX_ITER_REACHED": Status.max_iter,
    "PROXQP_PRIMAL_INFEASIBLE": Status.infeasible,
    "PROXQP_DUAL_INFEASIBLE": Status.error,  # unbounded
    "PROXQP_NOT_RUN": Status.error,
}

_NAMES: frozenset[str] | None = None


def setting_names() -> frozenset[str]:
    """Attribute names of a dense ProxQP ``settings`` object."""
    global _NAMES
    if _NAMES is None:
        from proxsuite import proxqp

        s = proxqp.dense.QP(1, 0, 0).settings
        _NAMES = frozenset(a for a in dir(s) if not a.startswith("_")
                           and not callable(getattr(s, a)))
    return _NAMES


def validate(backend: str, settings: dict) -> None:
    check_settings(backend, settings, setting_names())


def solve(program: Program, settings: dict) -> Solution:
    """Solve a cone-free program with dense ProxQP."""
    from proxsuite import proxqp

    t0 = time.perf_counter()
    f = qp_form(program)
    nv = program.nv
    box = bool(f.lbi.size or f.ubi.size)
    qp = proxqp.dense.QP(nv, program.n_eq, program.n_in, box)
    for k, v in settings.items():
        try:
            setattr(qp.settings, k, v)
        except (TypeError, ValueError, AttributeError) as exc:
            raise SolverError(
                f"backend 'proxsuite': setting {k} = {v!r} rejected ({exc})"
            ) from None
    A = f.A if program.n_eq else None
    b = f.b if program.n_eq else None
    C = f.G if program.n_in else None
    u = f.h if program.n_in else None
    l = np.full(program.n_in, -np.inf) if program.n_in else None
    if box:
        qp.init(f.P, f.q, A, b, C, l, u, f.lb, f.ub)
    else:
        qp.init(f.P, f.q, A, b, C, l, u)
    t1 = time.perf_counter()
    qp.solve()
    t2 = time.perf_counter()
    res = qp.results
    text = str(res.info.status).split(".")[-1]
    status = STATUS_MAP.get(text, Status.error)
    x = np.array(res.x) if status not in (Status.infeasible, Status.error) else None
    y = None
    if x is not None:
        z = np.asarray(res.z)
        zb = z[program.n_in:] if box else np.zeros(nv)
        y = {
            "eq": np.array(res.y),
            "ineq": np.maximum(z[: program.n_in], 0.0),
            "lb": np.maximum(-zb, 0.0),
            "ub": np.maximum(zb, 0.0),
            "soc": [],
        }
    return Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1, iterations=int(res.info.iter),
    )
