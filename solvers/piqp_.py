"""PIQP backend (dense): proximal interior point, QP only (polytope).

The polytope program goes to ``piqp.DenseSolver().setup(P, c, A, b, G, h_l, h_u, x_l, x_u)``
with ``h_l = −∞``. A fresh solver is built for every solve.

Settings (``DenseSolver().settings`` attribute names; pcbfopt's defaults in ``DEFAULTS``):

=================  ========  ===================================================
setting            default   meaning
=================  ========  ===================================================
eps_abs            1e-9      absolute tolerance (piqp: 1e-8)
eps_rel            1e-10     relative tolerance (piqp: 1e-9)
max_iter           250       iterations
verbose            False
=================  ========  ===================================================

``WARM_START = False``: piqp's Python API has no initial guess.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.errors import SolverError
from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, qp_form

NAME = "piqp"
PACKAGE = "piqp"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-10,
    "max_iter": 250,
    "verbose": False,
}
STATUS_MAP: dict[str, Status] = {
    "PIQP_SOLVED": Status.optimal,
    "PIQP_MAX_ITER_REACHED": Status.max_iter,
    "PIQP_PRIMAL_INFEASIBLE": Status.infeasible,
    "PIQP_DUAL_INFEASIBLE": Status.error,  # unbounded
    "PIQP_NUMERICS": Status.inaccurate,
    "PIQP_UNSOLVED": Status.error,
    "PIQP_INVALID_SETTINGS": Status.error,
}

_NAMES: frozenset[str] | None = None


def setting_names() -> frozenset[str]:
    """Attribute names of ``piqp.DenseSolver().settings``."""
    global _NAMES
    if _NAMES is None:
        import piqp

        s = piqp.DenseSolver().settings
        _NAMES = frozenset(a for a in dir(s) if not a.startswith("_")
                           and not callable(getattr(s, a)))
    return _NAMES


def validate(backend: str, settings: dict) -> None:
    check_settings(backend, settings, setting_names())


def solve(program: Program, settings: dict) -> Solution:
    """Solve a cone-free program with dense PIQP."""
    import piqp

    t0 = time.perf_counter()
    args = program.backend_cache.get("piqp")
    if args is None:  # PIQP's dense arrays (Fortran order), converted once per program
        f = qp_form(program)
        has_eq, has_in = program.n_eq > 0, program.n_in > 0
        args = program.backend_cache["piqp"] = (
            np.asfortranarray(f.P), f.q,
            np.asfortranarray(f.A) if has_eq else None, f.b if has_eq else None,
            np.asfortranarray(f.G) if has_in else None,
            np.full(program.n_in, -np.inf) if has_in else None, f.h if has_in else None,
            f.lb, f.ub,
        )  # fmt: skip
    has_eq, has_in = args[2] is not None, args[4] is not None
    solver = piqp.DenseSolver()
    for k, v in settings.items():
        try:
            setattr(solver.settings, k, v)
        except (TypeError, ValueError, AttributeError) as exc:
            raise SolverError(f"backend 'piqp': setting {k} = {v!r} rejected ({exc})") from None
    solver.setup(*args)
    t1 = time.perf_counter()
    raw = solver.solve()
    t2 = time.perf_counter()
    text = raw.name if hasattr(raw, "name") else str(raw).split(".")[-1]
    status = STATUS_MAP.get(text, Status.error)
    res = solver.result
    x = np.array(res.x) if status not in (Status.infeasible, Status.error) else None
    y: dict | None = None
    if x is not None:
        y = {
            "eq": np.array(res.y) if has_eq else np.zeros(0),
            "ineq": np.array(res.z_u) if has_in else np.zeros(0),
            "lb": np.array(res.z_bl),
            "ub": np.array(res.z_bu),
            "soc": [],
        }
    return Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1, iterations=int(res.info.iter),
    )
