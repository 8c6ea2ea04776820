"""Interchangeable convex backends behind one call (method.md §5.5).

>>> import pcbfopt as po                                       # doctest: +SKIP
>>> po.solvers.available()                                     # doctest: +SKIP
['clarabel', 'proxsuite', 'piqp', 'daqp', 'osqp', 'casadi', 'casadi:ipopt', 'qpsolvers:quadprog']
>>> sol = po.solvers.solve(program, backend="osqp", eps_abs=1e-10)   # doctest: +SKIP

Each backend is one module ``solvers/<name>_.py`` with ``solve(program, settings) ->
Solution`` and the capability flags ``NAME``, ``PACKAGE``, ``CONES``, ``WARM_START``,
``DEFAULTS``, ``STATUS_MAP``. Availability is answered with ``importlib.util.find_spec``:
no native library is imported until a backend is used. Cone-capable backends receive the
program as it is; the others receive ``program.to_polytope(facets)`` (the inscribed polytope,
setting ``facets``, default 32), converted here, once, and cached on the program.

``qpsolvers:<solver>`` runs any solver that qpsolvers wraps (``qpsolvers:quadprog``, …) on the
polytope program. ``casadi`` is casadi's ``conic`` interface to qpOASES (polytope) and
``casadi:ipopt`` is ``nlpsol`` with IPOPT on the exact cone form.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.metadata
import importlib.util
import time
from dataclasses import dataclass
from typing import Any, Protocol

from pcbfopt.errors import ParameterError, SolverNotFound
from pcbfopt.program.cone import Program
from pcbfopt.program.solution import OPTIMAL_TOL, Solution, Status

__all__ = ["available", "known", "info", "solve", "Solver", "Backend", "BackendInfo",
           "decide_infeasible", "DEFAULT_BACKENDS", "default_backend"]

#: The default backend per program kind, as the solver benchmark recommends it
#: (benchmarks/results/report.md, "Recommended default backend per program kind": mid accuracy,
#: cold start, no wrong optimal answer, success within 1 point of the best, then the smallest
#: shifted geometric mean of the runtime). ``cone``: programs with second-order cones, solved
#: exactly (a QP backend would answer the inscribed polytope, its u off by up to 0.8 on the step
#: programs); ``qp``: linear constraints only. tests/test_default_backend.py checks this table
#: against the committed report's summary.json.
DEFAULT_BACKENDS: dict[str, str] = {"cone": "clarabel", "qp": "daqp"}


class Backend(Protocol):
    """What a backend module provides."""

    NAME: str
    PACKAGE: str
    CONES: bool
    WARM_START: bool
    DEFAULTS: dict
    STATUS_MAP: dict

    def solve(self, program: Program, settings: dict) -> Solution: ...


@dataclass(frozen=True)
class _Spec:
    module: str  # module inside pcbfopt.solvers
    solve_attr: str  # function name in that module
    flags: str  # attribute holding the flags ("" = module level)
    import_name: str  # importable package, checked with find_spec
    dist: str  # distribution name for the version
    extra: str  # pip extra of pcbfopt
    warm: str = "no"  # what a re-solve starts from (BackendInfo.warm_start_how)


_SPECS: dict[str, _Spec] = {
    "clarabel": _Spec("clarabel_", "solve", "", "clarabel", "clarabel", "clarabel",
                      "no (interior point); ClarabelSession reuses the setup"),
    "proxsuite": _Spec("proxsuite_", "solve", "", "proxsuite", "proxsuite", "proxsuite",
                       "no (its warm start gave wrong answers)"),
    "piqp": _Spec("piqp_", "solve", "", "piqp", "piqp", "piqp", "no (no initial guess)"),
    "daqp": _Spec("daqp_", "solve", "", "daqp", "daqp", "daqp", "x0"),
    "osqp": _Spec("osqp_", "solve", "", "osqp", "osqp", "osqp", "x0"),
    "casadi": _Spec("casadi_", "solve", "", "casadi", "casadi", "casadi",
                    "hot start (previous active set)"),
    "casadi:ipopt": _Spec("casadi_", "solve_ipopt", "IPOPT", "casadi", "casadi", "casadi", "x0"),
}

# qpsolvers' solver names -> the importable package that provides each (find_spec, no import).
QPSOLVERS_PACKAGES: dict[str, str] = {
    "clarabel": "clarabel",
    "cvxopt": "cvxopt",
    "daqp": "daqp",
    "ecos": "ecos",
    "gurobi": "gurobipy",
    "highs": "highspy",
    "hpipm": "hpipm_python",
    "kvxopt": "kvxopt",
    "mosek": "mosek",
    "osqp": "osqp",
    "piqp": "piqp",
    "proxqp": "proxsuite",
    "qpalm": "qpalm",
    "qpoases": "qpoases",
    "quadprog": "quadprog",
    "scs": "scs",
}

# qpsolvers' solver names -> the pip requirement that provides each (None: not on PyPI).
QPSOLVERS_DISTS: dict[str, str | None] = {
    "clarabel": "clarabel", "cvxopt": "cvxopt", "daqp": "daqp", "ecos": "ecos",
    "gurobi": "gurobipy", "highs": "highspy", "hpipm": "hpipm-python", "kvxopt": "kvxopt",
    "mosek": "mosek", "osqp": "osqp", "piqp": "piqp", "proxqp": "proxsuite", "qpalm": "qpalm",
    "qpoases": None, "quadprog": "quadprog", "scs": "scs",
}

REGISTRY_SETTINGS = frozenset({"facets", "verify"})
"""Settings that the registry itself consumes (never passed to a backend)."""

_DEFAULT_FACETS = 32


@dataclass(frozen=True)
class BackendInfo:
    """What :func:`info` reports about one backend."""

    name: str
    package: str
    installed: bool
    version: str | None
    cones: bool
    warm_start: bool
    extra: str
    warm_start_how: str = "no"
    """What a re-solve starts from: ``"x0"`` (an initial point the caller passes), ``"hot start"``
    (the solver's own state from the previous solve), or ``"no"`` with why."""
    install: str = ""
    """The command that installs the backend (``"(core)"``: installed with pcbfopt)."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _installed(import_name: str) -> bool:
    try:
        return importlib.util.find_spec(import_name) is not None
    except (ImportError, ValueError):
        return False


def known() -> list[str]:
    """Every backend name pcbfopt knows, installed or not (qpsolvers as ``qpsolvers:<s>``)."""
    return list(_SPECS) + [f"qpsolvers:{s}" for s in QPSOLVERS_PACKAGES]


def available() -> list[str]:
    """The installed backends, checked with ``find_spec`` (no native library is imported)."""
    names = [n for n, s in _SPECS.items() if _installed(s.import_name)]
    if _installed("qpsolvers"):
        names += [f"qpsolvers:{s}" for s, pkg in QPSOLVERS_PACKAGES.items() if _installed(pkg)]
    return names


def _spec(name: str) -> _Spec:
    if name in _SPECS:
        return _SPECS[name]
    if isinstance(name, str) and name.startswith("qpsolvers:"):
        sub = name.split(":", 1)[1]
        if sub in QPSOLVERS_PACKAGES:
            return _Spec("qpsolvers_", "solve", "", QPSOLVERS_PACKAGES[sub], "qpsolvers",
                         "qpsolvers", "initvals (passed to the solver)")
    raise SolverNotFound(
        f"backend = {name!r}: unknown; choices: {', '.join(known())}"
    )


def install_hint(name: str) -> str:
    """The command that installs backend ``name``: ``pip install "pcbfopt[<extra>]"``, plus the
    solver's own package for a ``qpsolvers:<solver>`` that the extra does not bring;
    ``"(core)"`` for clarabel."""
    spec = _spec(name)
    if spec.module != "qpsolvers_":
        return "(core)" if spec.extra == "clarabel" else f'pip install "pcbfopt[{spec.extra}]"'
    sub = name.split(":", 1)[1]
    dist = QPSOLVERS_DISTS.get(sub)
    if dist is None:
        return f'pip install "pcbfopt[qpsolvers]", then {sub}\'s Python interface (not on PyPI)'
    if dist in ("clarabel", "quadprog"):  # a core dependency / in the extra
        return 'pip install "pcbfopt[qpsolvers]"'
    return f'pip install "pcbfopt[qpsolvers]" {dist}'


def _not_installed(name: str, spec: _Spec) -> SolverNotFound:
    pkg = spec.import_name if spec.module != "qpsolvers_" else (
        "qpsolvers" if not _installed("qpsolvers") else spec.import_name)
    return SolverNotFound(
        f"backend {name!r} is not installed (package {pkg!r} not found); install it with "
        f'{install_hint(name)}; installed: {", ".join(available()) or "none"}'
    )


_RESOLVED: dict[str, tuple[_Spec, Any, Any]] = {}


def _module(name: str) -> tuple[_Spec, Any, Any]:
    hit = _RESOLVED.get(name)
    if hit is not None:
        return hit
    spec = _spec(name)
    if spec.module == "qpsolvers_" and not _installed("qpsolvers"):
        raise _not_installed(name, spec)
    if not _installed(spec.import_name):
        raise _not_installed(name, spec)
    mod = importlib.import_module(f"{__name__}.{spec.module}")
    flags = getattr(mod, spec.flags) if spec.flags else mod
    _RESOLVED[name] = (spec, mod, flags)
    return spec, mod, flags


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def info(name: str) -> BackendInfo:
    """Name, pip package, installed version, cone and warm-start capability of a backend.

    Reads the flags from the backend module (which imports no native library at module level).
    """
    spec = _spec(name)
    mod = importlib.import_module(f"{__name__}.{spec.module}")
    flags = getattr(mod, spec.flags) if spec.flags else mod
    installed = _installed(spec.import_name) and (
        spec.module != "qpsolvers_" or _installed("qpsolvers"))
    return BackendInfo(
        name=name, package=flags.PACKAGE, installed=installed,
        version=_version(spec.dist) if installed else None,
        cones=bool(flags.CONES), warm_start=bool(flags.WARM_START), extra=spec.extra,
        warm_start_how=spec.warm, install=install_hint(name),
    )


def _facets(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 3:
        raise ParameterError.of("facets", value, "an integer ≥ 3 (≥ 8 for 3-D balls)")
    return value


class Solver:
    """One backend with its settings resolved once, for solving many programs.

    ``Solver(backend, **settings)`` looks the backend up, imports it, validates and merges
    the settings once; :meth:`solve` then costs only the backend call and pcbfopt's checks —
    the per-step form of :func:`solve` (which builds a ``Solver`` per call). Same results as
    :func:`solve` with the same arguments.

    Examples
    --------
    >>> fast = Solver("daqp")                              # doctest: +SKIP
    >>> for prog in programs: sol = fast.solve(prog)       # doctest: +SKIP
    """

    __slots__ = ("backend", "settings", "facets", "verify", "_fn", "_merged", "_cones")

    def __init__(self, backend: str = "clarabel", **settings: Any) -> None:
        spec, mod, flags = _module(backend)
        facets = _facets(settings.pop("facets", _DEFAULT_FACETS))
        verify = bool(settings.pop("verify", True))
        if settings:
            mod.validate(backend, settings)
            merged = {**flags.DEFAULTS, **settings}
        else:
            merged = flags.DEFAULTS  # backends never mutate their settings
        fn = getattr(mod, spec.solve_attr)
        if spec.module == "qpsolvers_":
            fn = functools.partial(fn, backend=backend)
        self.backend = backend
        self.settings = dict(settings)
        self.facets = facets
        self.verify = verify
        self._fn = fn
        self._merged = merged
        self._cones = bool(flags.CONES)

    def solve(self, program: Program) -> Solution:
        """Solve ``program``; never raises for a solver failure (see :func:`solve`)."""
        if program.__class__ is not Program and not isinstance(program, Program):
            raise ParameterError.of("program", type(program).__name__, "a pcbfopt Program")
        if self._cones or not program.cones:
            prog = program
            t_conv = 0.0
        else:
            t0 = time.perf_counter()
            # Program.to_polytope's own cache entry, read directly (the call costs more)
            polys = program._polytopes
            prog = (polys is not None and polys.get(self.facets)) or program.to_polytope(
                self.facets)
            t_conv = time.perf_counter() - t0
        if prog.trivially_infeasible:
            return decide_infeasible(prog, Solution.failed(
                self.backend, "lb > ub (detected by pcbfopt)", status=Status.infeasible,
                facets=_converted_facets(prog, program)))
        try:
            sol = self._fn(prog, self._merged)
        except Exception as exc:  # noqa: BLE001 - a backend exception is a status, not a crash
            return decide_infeasible(prog, Solution.failed(
                self.backend, f"{type(exc).__name__}: {exc}",
                facets=_converted_facets(prog, program)))
        if sol.x is None or (sol.status is not Status.optimal and not sol.primal_residual
                             <= OPTIMAL_TOL * prog.rhs_scale()):
            # no solution (or a vector that violates the constraints): infeasible only with a
            # Farkas certificate that pcbfopt's check accepts
            sol = decide_infeasible(prog, sol)
        if self.verify:
            sol.verify_kkt(prog)
        if prog is not program:  # the Solution is ours until returned: record the conversion
            sol.build_time_s += t_conv
            sol.facets = prog.polytope_facets
        return sol

    def __repr__(self) -> str:
        opts = "".join(f", {k}={v!r}" for k, v in self.settings.items())
        return f"Solver({self.backend!r}{opts}, facets={self.facets}, verify={self.verify})"


def decide_infeasible(program: Program, sol: Solution) -> Solution:
    """pcbfopt's verdict on a backend answer without a solution vector.

    ``sol`` (status infeasible, error or max_iter, ``x`` None) becomes ``infeasible`` when
    :func:`pcbfopt.program.farkas.certify` finds a certificate that pcbfopt's own check accepts (it
    is
    stored in ``sol.farkas``); otherwise a backend "infeasible" becomes
    ``error`` ("backend reported infeasible; no Farkas certificate found: …") and ``error`` /
    ``max_iter`` stay. The backend's own message is kept in ``backend_status``. The backend's
    own certificate, where it gives one, is left by the backend module in
    ``program._farkas_candidate`` as ``(backend name, multipliers)`` (clarabel, osqp)
    and read (and removed) here.
    A non-optimal answer *with* a vector that violates the constraints (``max_iter`` or
    ``inaccurate`` above the residual tolerance) is also certified: with a certificate it
    becomes ``infeasible`` and the vector is dropped; without one it stays as it is.
    Modifies and returns ``sol`` (a Solution just made).
    """
    from pcbfopt.program import farkas

    hit = program._farkas_candidate
    program._farkas_candidate = None
    cand = hit[1] if hit is not None and hit[0] == sol.backend else None
    if sol.status is Status.optimal:
        return sol
    cert = farkas.certify(program, cand)
    text = sol.backend_status
    if sol.x is not None and not cert.verified:
        return sol
    sol.farkas = cert
    if cert.verified:
        sol.status = Status.infeasible
        sol.x = sol.u = sol.mu = sol.y = sol.objective = None
        sol.primal_residual = float("nan")
        sol.backend_status = f"{text}; {cert.message}" if text else cert.message
    elif sol.status is Status.infeasible:
        sol.status = Status.error
        sol.backend_status = (f"backend reported infeasible; no Farkas certificate found: "
                              f"{cert.message} (backend: {text})")
    return sol


def _converted_facets(prog: Program, program: Program) -> int | None:
    return prog.polytope_facets if prog is not program else None


def default_backend(program: Program) -> str:
    """The backend :func:`solve` uses when none is named: :data:`DEFAULT_BACKENDS` by the
    program's kind (``cone`` when it has second-order cones, else ``qp``). ``daqp`` is an
    optional extra; without it a ``qp`` program goes to ``clarabel`` (a core dependency), the
    next choice of the report's ``qp`` row that is always installed. The Solution's ``backend``
    says which one ran."""
    if not isinstance(program, Program):
        raise ParameterError.of("program", type(program).__name__, "a pcbfopt Program")
    name = DEFAULT_BACKENDS["cone" if program.cones else "qp"]
    return name if name in available() else "clarabel"


def solve(program: Program, backend: str | None = None, **settings: Any) -> Solution:
    """Solve ``program`` with ``backend``; never raises for a solver failure.

    Parameters
    ----------
    program : Program
    backend : str or None
        One of :func:`available`; None (default): :func:`default_backend` — clarabel for a
        program with cones, daqp for a QP (the solver benchmark's recommendation).
    **settings
        The backend's own settings (validated against its option names; an unknown name raises
        :class:`~pcbfopt.errors.SolverError`), plus ``facets`` (default 32) for the polytope
        that replaces each ball on a QP-only backend, and ``verify`` (default True): also record
        the legacy combined KKT figure in ``Solution.kkt_residual`` (a diagnostic only: the
        verdict is :meth:`~pcbfopt.program.solution.Solution.from_backend`'s three optimality
        figures, computed for every backend whatever ``verify`` says).

    Returns
    -------
    Solution
        ``status`` is pcbfopt's verdict (see :class:`~pcbfopt.program.solution.Solution`); an
        exception
        inside the solver is ``status = error`` with its message.

    Raises
    ------
    SolverNotFound
        Unknown or uninstalled backend (the message has the ``pip install`` line).
    SolverError
        Unknown setting.
    ProgramError
        A QP-only backend was given a cone that has no inscribed polytope (c ≠ 0 or k > 3).
    """
    if not isinstance(program, Program):
        raise ParameterError.of("program", type(program).__name__, "a pcbfopt Program")
    if backend is None:
        backend = default_backend(program)
    return Solver(backend, **settings).solve(program)


def validate(backend: str, settings: dict) -> None:
    """Raise :class:`SolverError` if ``settings`` has a name ``backend`` does not accept."""
    _, mod, _ = _module(backend)
    rest = {k: v for k, v in settings.items() if k not in REGISTRY_SETTINGS}
    if "facets" in settings:
        _facets(settings["facets"])
    if rest:
        mod.validate(backend, rest)


def __getattr__(name: str) -> Any:
    # ClarabelSession without importing clarabel until it is asked for.
    if name == "ClarabelSession":
        from .clarabel_ import ClarabelSession

        return ClarabelSession
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
