"""Clarabel backend: interior point, exact second-order cones (the default backend).

The program goes to clarabel's native API as ``A x + s = b, s ∈ K`` with
``K = ZeroConeT(m_eq) × NonnegativeConeT(m_in + finite bounds) × SecondOrderConeT(k_i + 1)…``;
a cone ``‖F x + g‖ ≤ cᵀx + d`` is the rows ``−[cᵀ; F] x + s = [d; g]``. Nothing is approximated.

Settings (``clarabel.DefaultSettings`` attribute names; pcbfopt's defaults in ``DEFAULTS``):

=====================  =========  =====================================================
setting                default    meaning
=====================  =========  =====================================================
tol_feas               1e-9       primal/dual feasibility tolerance (clarabel: 1e-8)
tol_gap_abs/rel        1e-9       duality gap tolerances (clarabel: 1e-8)
tol_ktratio            1e-7       κ/τ ratio (clarabel: 1e-6)
max_iter               200        iterations
presolve_enable        False      off, so that :class:`ClarabelSession` may ``update``
verbose                False      clarabel prints nothing
=====================  =========  =====================================================

Re-solving: :class:`ClarabelSession` keeps one ``clarabel.DefaultSolver`` and, when a new
program differs only in ``q`` and right-hand sides (``b``, ``h``, bounds, cone ``g``/``d``),
calls ``solver.update(q=..., b=...)`` (available in clarabel ≥ 0.7's Python API, checked with
``is_data_update_allowed()``) instead of building a new solver. An interior-point method does
not warm start, so ``WARM_START`` is False: the saving is the setup, not iterations.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pcbfopt.errors import SolverError
from pcbfopt.program import Program
from pcbfopt.solution import Solution, Status

from ._common import check_settings, csc

NAME = "clarabel"
PACKAGE = "clarabel"
CONES = True
WARM_START = False
DEFAULTS: dict[str, Any] = {
    "tol_feas": 1e-9,
    "tol_gap_abs": 1e-9,
    "tol_gap_rel": 1e-9,
    "tol_ktratio": 1e-7,
    "max_iter": 200,
    "presolve_enable": False,
    "verbose": False,
}
STATUS_MAP: dict[str, Status] = {
    "Solved": Status.optimal,
    "AlmostSolved": Status.inaccurate,
    "PrimalInfeasible": Status.infeasible,
    "AlmostPrimalInfeasible": Status.infeasible,
    "DualInfeasible": Status.error,  # unbounded below: no optimal point exists
    "AlmostDualInfeasible": Status.error,
    "MaxIterations": Status.max_iter,
    "MaxTime": Status.max_iter,
    "NumericalError": Status.inaccurate,
    "InsufficientProgress": Status.inaccurate,
    "Unsolved": Status.error,
    "CallbackTerminated": Status.error,
}

_NAMES: frozenset[str] | None = None
_SETTINGS_CACHE: dict[tuple, Any] = {}


def setting_names() -> frozenset[str]:
    """The attribute names of ``clarabel.DefaultSettings`` (the accepted settings)."""
    global _NAMES
    if _NAMES is None:
        import clarabel

        s = clarabel.DefaultSettings()
        _NAMES = frozenset(a for a in dir(s) if not a.startswith("_") and a != "default"
                           and not callable(getattr(s, a)))
    return _NAMES


def validate(backend: str, settings: dict) -> None:
    """Raise SolverError for a name that is not a ``DefaultSettings`` attribute."""
    check_settings(backend, settings, setting_names())


def _settings(settings: dict) -> Any:
    import clarabel

    try:
        key = tuple(sorted(settings.items()))
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _SETTINGS_CACHE:
        return _SETTINGS_CACHE[key]
    check_settings(NAME, settings, setting_names())
    s = clarabel.DefaultSettings()
    for k, v in settings.items():
        try:
            setattr(s, k, v)
        except (TypeError, ValueError) as exc:
            raise SolverError(f"backend 'clarabel': setting {k} = {v!r} rejected ({exc})") from None
    if key is not None:
        _SETTINGS_CACHE[key] = s
    return s


class _Form:
    """Clarabel's matrices of one program (cached on the program)."""

    __slots__ = ("P", "q", "A", "Adense", "b", "cones", "dims", "m_eq", "m_in", "lbi", "ubi",
                 "soc_dims")

    def __init__(self, program: Program) -> None:
        import clarabel

        nv = program.nv
        lbi = np.flatnonzero(np.isfinite(program.lb))
        ubi = np.flatnonzero(np.isfinite(program.ub))
        eye = np.eye(nv)
        blocks = [program.A, program.G, eye[ubi], -eye[lbi]]
        rhs = [program.b, program.h, program.ub[ubi], -program.lb[lbi]]
        soc_dims = []
        for cone in program.cones:
            blocks.append(-np.vstack((cone.c[None, :], cone.F)))
            rhs.append(np.concatenate(([cone.d], cone.g)))
            soc_dims.append(cone.k + 1)
        Ad = np.vstack(blocks)
        self.Adense = Ad
        self.P = csc(np.triu(program.P))
        self.q = np.array(program.q)
        self.A = csc(Ad)
        self.b = np.concatenate(rhs)
        m_nn = program.n_in + ubi.size + lbi.size
        cones: list[Any] = []
        if program.n_eq:
            cones.append(clarabel.ZeroConeT(program.n_eq))
        if m_nn:
            cones.append(clarabel.NonnegativeConeT(m_nn))
        cones.extend(clarabel.SecondOrderConeT(k) for k in soc_dims)
        self.cones = cones
        self.dims = (program.n_eq, m_nn, tuple(soc_dims))
        self.m_eq, self.m_in = program.n_eq, program.n_in
        self.lbi, self.ubi = lbi, ubi
        self.soc_dims = soc_dims


def _form(program: Program) -> _Form:
    f = program._cache.get("clarabel")
    if f is None:
        f = _Form(program)
        program._cache["clarabel"] = f
    return f


def _duals(program: Program, f: _Form, z: np.ndarray) -> dict:
    nv = program.nv
    i = 0
    y_eq = z[i:i + f.m_eq]
    i += f.m_eq
    y_in = z[i:i + f.m_in]
    i += f.m_in
    y_ub = np.zeros(nv)
    y_ub[f.ubi] = z[i:i + f.ubi.size]
    i += f.ubi.size
    y_lb = np.zeros(nv)
    y_lb[f.lbi] = z[i:i + f.lbi.size]
    i += f.lbi.size
    soc = []
    for k in f.soc_dims:
        soc.append(z[i:i + k])
        i += k
    return {"eq": y_eq, "ineq": y_in, "lb": y_lb, "ub": y_ub, "soc": soc}


def _solution(program: Program, f: _Form, res: Any, t_build: float, t_solve: float) -> Solution:
    text = str(res.status)
    status = STATUS_MAP.get(text, Status.error)
    x = np.asarray(res.x) if status not in (Status.infeasible, Status.error) else None
    y = _duals(program, f, np.asarray(res.z)) if x is not None else None
    return Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t_build,
        solve_time_s=t_solve, info={"iterations": res.iterations},
    )


def solve(program: Program, settings: dict) -> Solution:
    """Solve ``program`` (cones exact) with clarabel; see the module docstring for settings."""
    import clarabel

    t0 = time.perf_counter()
    s = _settings(settings)
    f = _form(program)
    solver = clarabel.DefaultSolver(f.P, f.q, f.A, f.b, f.cones, s)
    t1 = time.perf_counter()
    res = solver.solve()
    t2 = time.perf_counter()
    return _solution(program, f, res, t1 - t0, t2 - t1)


class ClarabelSession:
    """A persistent clarabel solver for a sequence of programs of one structure.

    ``session.solve(program)`` updates the kept solver with ``q`` and the right-hand sides when
    ``P``, the constraint matrix and the cone sizes are those of the previous program (checked
    by value, which is cheap for step programs), and builds a new solver otherwise.
    ``rebuilds`` / ``updates`` count what happened.

    Examples
    --------
    >>> session = ClarabelSession()                       # doctest: +SKIP
    >>> for prog in programs: sol = session.solve(prog)   # doctest: +SKIP
    """

    def __init__(self, **settings: Any) -> None:
        merged = dict(DEFAULTS)
        merged.update(settings)
        if merged.get("presolve_enable"):
            raise SolverError("ClarabelSession needs presolve_enable = False (data updates)")
        self._settings = _settings(merged)
        self._solver: Any = None
        self._form: _Form | None = None
        self.rebuilds = 0
        self.updates = 0

    def _same_structure(self, f: _Form) -> bool:
        g = self._form
        return (
            g is not None
            and g.dims == f.dims
            and g.Adense.shape == f.Adense.shape
            and np.array_equal(g.Adense, f.Adense)
            and np.array_equal(g.P.data, f.P.data)
            and np.array_equal(g.P.indices, f.P.indices)
        )

    def solve(self, program: Program) -> Solution:
        import clarabel

        if program.trivially_infeasible:
            return Solution.failed(NAME, "lb > ub (detected by pcbfopt)",
                                   status=Status.infeasible)
        t0 = time.perf_counter()
        try:
            f = _form(program)
            if self._same_structure(f) and self._solver.is_data_update_allowed():
                self._solver.update(q=f.q, b=f.b)
                self.updates += 1
            else:
                self._solver = clarabel.DefaultSolver(f.P, f.q, f.A, f.b, f.cones,
                                                      self._settings)
                self.rebuilds += 1
            self._form = f
            t1 = time.perf_counter()
            res = self._solver.solve()
            t2 = time.perf_counter()
        except Exception as exc:  # noqa: BLE001 - a backend exception is a status
            self._solver = self._form = None
            return Solution.failed(NAME, f"{type(exc).__name__}: {exc}")
        return _solution(program, f, res, t1 - t0, t2 - t1)
