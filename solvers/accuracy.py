"""Accuracy levels mapped to each backend's own parameter names (method.md §5.5).

Three levels: ``low`` 1e-3, ``mid`` 1e-6, ``high`` 1e-9. :func:`accuracy_settings` returns the
settings that ask a backend for that tolerance, in the backend's own vocabulary, to pass to
:class:`pcbfopt.solvers.Solver` on top of pcbfopt's defaults (every other setting — clarabel's
polish, OSQP's polishing, the infeasibility tolerances — stays at pcbfopt's default). The
names were looked up in each solver's documentation and checked against the installed
package's settings object (``setting_names()`` of each backend module):

====================  ==========================================================================
backend               parameters set to the level's tolerance ``tol``
====================  ==========================================================================
clarabel              ``tol_feas``, ``tol_gap_abs``, ``tol_gap_rel`` (primal/dual feasibility and
                      duality gap of the interior point method)
osqp                  ``eps_abs``, ``eps_rel`` (ADMM's primal and dual residual test)
daqp                  ``primal_tol`` (the largest constraint violation it accepts; an active-set
                      method's stationarity is exact to rounding)
piqp                  ``eps_abs``, ``eps_rel``, ``eps_duality_gap_abs``, ``eps_duality_gap_rel``
proxsuite             ``eps_abs`` and, with ``check_duality_gap = True``, ``eps_duality_gap_abs``
                      (``eps_rel`` stays 0, pcbfopt's default)
casadi (qpOASES)      ``terminationTolerance`` (qpOASES' relative termination tolerance)
casadi:ipopt          ``ipopt.tol``, ``ipopt.constr_viol_tol``, ``ipopt.compl_inf_tol``
qpsolvers:clarabel    as clarabel;  qpsolvers:osqp as osqp;  qpsolvers:daqp as daqp;
qpsolvers:piqp        as piqp;  qpsolvers:proxqp ``eps_abs``, ``check_duality_gap``,
                      ``eps_duality_gap_abs``
qpsolvers:highs       ``primal_feasibility_tolerance``, ``dual_feasibility_tolerance``
qpsolvers:scs         ``eps_abs``, ``eps_rel``
qpsolvers:quadprog    none: Goldfarb–Idnani's dual active set has no tolerance parameter; it runs
                      the same at every level (:data:`NO_TOLERANCE`), solving to rounding
cvxpy (CLARABEL)      as clarabel, passed as solver keywords
====================  ==========================================================================

A backend without any such parameter (quadprog) is not an error: :func:`accuracy_settings`
returns ``{}`` and :func:`has_tolerance` says False, so a benchmark can mark its rows.

Time limits (:func:`time_limit_settings`): clarabel ``time_limit`` (s), osqp ``time_limit`` (s),
daqp ``time_limit`` (s; 0 = none), qpOASES ``CPUtime`` (CPU s), IPOPT ``ipopt.max_cpu_time``
(CPU s), HiGHS ``time_limit`` (s), SCS ``time_limit_secs`` (s), qpsolvers:clarabel/osqp/daqp as
the native ones. piqp, proxsuite, qpsolvers:piqp/proxqp and quadprog have none: a runaway solve
there is stopped only from outside (the benchmark runs every solve in a worker process it can
kill, :mod:`pcbfopt.bench.runner`).
"""

from __future__ import annotations

import math
from typing import Any

from pcbfopt.errors import ParameterError

__all__ = ["LEVELS", "NO_TOLERANCE", "accuracy_settings", "has_tolerance",
           "time_limit_settings", "tolerance"]

#: The accuracy levels and their tolerances.
LEVELS: dict[str, float] = {"low": 1e-3, "mid": 1e-6, "high": 1e-9}

_CLARABEL = ("tol_feas", "tol_gap_abs", "tol_gap_rel")
_OSQP = ("eps_abs", "eps_rel")
_PIQP = ("eps_abs", "eps_rel", "eps_duality_gap_abs", "eps_duality_gap_rel")

#: backend -> the parameters set to the tolerance (flags: True-valued extras in _EXTRA)
_TOL: dict[str, tuple[str, ...]] = {
    "clarabel": _CLARABEL,
    "osqp": _OSQP,
    "daqp": ("primal_tol",),
    "piqp": _PIQP,
    "proxsuite": ("eps_abs", "eps_duality_gap_abs"),
    "casadi": ("terminationTolerance",),
    "casadi:ipopt": ("ipopt.tol", "ipopt.constr_viol_tol", "ipopt.compl_inf_tol"),
    "qpsolvers:clarabel": _CLARABEL,
    "qpsolvers:osqp": _OSQP,
    "qpsolvers:daqp": ("primal_tol",),
    "qpsolvers:piqp": _PIQP,
    "qpsolvers:proxqp": ("eps_abs", "eps_duality_gap_abs"),
    "qpsolvers:highs": ("primal_feasibility_tolerance", "dual_feasibility_tolerance"),
    "qpsolvers:scs": ("eps_abs", "eps_rel"),
    "qpsolvers:quadprog": (),
    "cvxpy": _CLARABEL,
}
_EXTRA: dict[str, dict[str, Any]] = {
    "proxsuite": {"check_duality_gap": True},
    "qpsolvers:proxqp": {"check_duality_gap": True},
}
_TIME: dict[str, str] = {
    "clarabel": "time_limit",
    "osqp": "time_limit",
    "daqp": "time_limit",
    "casadi": "CPUtime",
    "casadi:ipopt": "ipopt.max_cpu_time",
    "qpsolvers:clarabel": "time_limit",
    "qpsolvers:osqp": "time_limit",
    "qpsolvers:daqp": "time_limit",
    "qpsolvers:highs": "time_limit",
    "qpsolvers:scs": "time_limit_secs",
    "cvxpy": "time_limit",
}

#: Backends that have no tolerance parameter (one run serves every level).
NO_TOLERANCE = frozenset(b for b, names in _TOL.items() if not names)


def tolerance(level: str) -> float:
    """The tolerance of an accuracy level (``low`` 1e-3, ``mid`` 1e-6, ``high`` 1e-9)."""
    if level not in LEVELS:
        raise ParameterError.of("accuracy", level, "one of " + ", ".join(LEVELS))
    return LEVELS[level]


def _known(backend: str) -> None:
    if backend not in _TOL:
        raise ParameterError.of("backend", backend, "one of " + ", ".join(_TOL))


def has_tolerance(backend: str) -> bool:
    """False for a backend without a tolerance parameter (its settings ignore the level)."""
    _known(backend)
    return bool(_TOL[backend])


def accuracy_settings(backend: str, level: str) -> dict[str, Any]:
    """The settings asking ``backend`` for the tolerance of ``level``, in its own names.

    ``{}`` for a backend without a tolerance parameter (:data:`NO_TOLERANCE`).
    """
    _known(backend)
    tol = tolerance(level)
    out: dict[str, Any] = {name: tol for name in _TOL[backend]}
    if out:
        out.update(_EXTRA.get(backend, {}))
    return out


def time_limit_settings(backend: str, seconds: float) -> dict[str, Any]:
    """The backend's own time-limit setting at ``seconds`` (``{}`` where it has none)."""
    _known(backend)
    if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not (
            math.isfinite(seconds) and seconds > 0):
        raise ParameterError.of("time_limit", seconds, "a finite number of seconds > 0")
    name = _TIME.get(backend)
    return {} if name is None else {name: float(seconds)}
