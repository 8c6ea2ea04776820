"""Clarabel backend: interior point, exact second-order cones (the default backend).

The program goes to clarabel's native API as ``A x + s = b, s ∈ K`` with
``K = ZeroConeT(m_eq) × NonnegativeConeT(m_in + finite bounds) × SecondOrderConeT(k_i + 1)…``;
a cone ``‖F x + g‖ ≤ cᵀx + d`` is the rows ``−[cᵀ; F] x + s = [d; g]``. Nothing is approximated.

Settings (``clarabel.DefaultSettings`` attribute names; pcbfopt's defaults in ``DEFAULTS``):

=====================  =========  =====================================================
setting                default    meaning
=====================  =========  =====================================================
tol_feas               1e-10      primal/dual feasibility tolerance (clarabel: 1e-8)
tol_gap_abs/rel        1e-11      duality gap tolerances (clarabel: 1e-8)
tol_ktratio            1e-8       κ/τ ratio (clarabel: 1e-6)
max_iter               200        iterations
presolve_enable        False      off, so that :class:`ClarabelSession` may ``update``
verbose                False      clarabel prints nothing
polish                 True       pcbfopt's Newton refinement on the active set (below)
=====================  =========  =====================================================

``polish`` (pcbfopt's own setting, see :func:`polish`): 1–3 Newton steps on the KKT equations
of the interior-point answer's active set (active linear rows, active cones as
``½(‖v‖² − t²) = 0``, apex cones as equalities), kept only if they converge with correctly
signed multipliers and no larger residual. Measured on 600 random step programs: largest
‖x − x_exact‖∞ 2.2e-6 → 1e-9, and the 1.5 % ``AlmostSolved`` answers become exact. Cost
0–110 µs (see benchmarks/results/solvers_report.md); ``polish=False`` skips it.

Why so tight: an interior point method's error in ``x`` along an active cone's boundary
scales like the square root of the gap (the objective is flat to first order there). At
clarabel's defaults a projection onto a ball was off by 3e-6 tangentially; at 1e-11 the error
is ≈1e-7, for one or two extra iterations.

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

from pcbfopt._compiled import kernels
from pcbfopt.errors import SolverError
from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, light_csc

NAME = "clarabel"
PACKAGE = "clarabel"
CONES = True
WARM_START = False
DEFAULTS: dict[str, Any] = {
    "tol_feas": 1e-10,
    "tol_gap_abs": 1e-11,
    "tol_gap_rel": 1e-11,
    "tol_ktratio": 1e-8,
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


PCBFOPT_SETTINGS = frozenset({"polish"})


def validate(backend: str, settings: dict) -> None:
    """Raise SolverError for a name that is not a ``DefaultSettings`` attribute (or polish)."""
    check_settings(backend, settings, setting_names() | PCBFOPT_SETTINGS)


_BY_ID: dict[int, tuple] = {}


def _settings(settings: dict) -> Any:
    # the Solver passes the same (never mutated) dict at every call: found by identity first
    hit = _BY_ID.get(id(settings))
    if hit is not None and hit[0] is settings:
        return hit[1]
    import clarabel

    key: tuple | None
    try:
        key = tuple(settings.items())
        hit = _SETTINGS_CACHE.get(key)
    except TypeError:
        key = hit = None
    if hit is not None:
        if len(_BY_ID) >= 64:
            _BY_ID.clear()
        _BY_ID[id(settings)] = (settings, hit)
        return hit
    check_settings(NAME, settings, setting_names() | PCBFOPT_SETTINGS)
    s = clarabel.DefaultSettings()
    for k, v in settings.items():
        if k in PCBFOPT_SETTINGS:
            continue
        try:
            setattr(s, k, v)
        except (TypeError, ValueError) as exc:
            raise SolverError(f"backend 'clarabel': setting {k} = {v!r} rejected ({exc})") from None
    if key is not None:
        _SETTINGS_CACHE[key] = s
        if len(_BY_ID) >= 64:
            _BY_ID.clear()
        _BY_ID[id(settings)] = (settings, s)  # keeps settings alive: its id is not reused
    return s


class _Form:
    """Clarabel's matrices of one program (cached on the program)."""

    __slots__ = ("P", "q", "A", "Adense", "b", "cones", "dims", "m_eq", "m_in", "lbi", "ubi",
                 "soc_dims", "soc_array", "scales", "slices")

    def __init__(self, program: Program) -> None:
        import clarabel

        nv = program.nv
        lbi = np.flatnonzero(np.isfinite(program.lb))
        ubi = np.flatnonzero(np.isfinite(program.ub))
        blocks = [program.A, program.G]
        rhs = [program.b, program.h]
        if ubi.size or lbi.size:
            eye = np.eye(nv)
            blocks += [eye[ubi], -eye[lbi]]
            rhs += [program.ub[ubi], -program.lb[lbi]]
        soc_dims = []
        for cone in program.cones:
            blocks.append(-np.vstack((cone.c[None, :], cone.F)))
            rhs.append(np.concatenate(([cone.d], cone.g)))
            soc_dims.append(cone.k + 1)
        Ad = np.vstack(blocks)
        self.Adense = Ad
        self.P = light_csc(np.triu(program.P))
        self.q = np.array(program.q)
        self.A = light_csc(Ad)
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
        self.soc_array = np.array(soc_dims, dtype=np.int64)
        self.scales: tuple | None = None  # polish's (tau, gscale, residual bound), on use
        # the blocks of z = (eq, ineq, ub, lb, cones…) as slices, for _duals
        o = np.cumsum([0, program.n_eq, program.n_in, ubi.size, lbi.size, *soc_dims])
        self.slices = (slice(o[0], o[1]), slice(o[1], o[2]), slice(o[2], o[3]),
                       slice(o[3], o[4]), [slice(o[4 + j], o[5 + j]) for j in range(len(soc_dims))])


def _with_data(tmpl: _Form, q: np.ndarray, b: np.ndarray) -> _Form:
    """A form of ``tmpl``'s structure (matrices, cones, index sets shared) with new ``q`` and
    right-hand sides ``b``; its per-program polish scales are left to be computed."""
    f = object.__new__(_Form)
    f.P, f.A, f.Adense, f.cones, f.dims = tmpl.P, tmpl.A, tmpl.Adense, tmpl.cones, tmpl.dims
    f.m_eq, f.m_in, f.lbi, f.ubi = tmpl.m_eq, tmpl.m_in, tmpl.lbi, tmpl.ubi
    f.soc_dims, f.soc_array, f.slices = tmpl.soc_dims, tmpl.soc_array, tmpl.slices
    f.q, f.b, f.scales = q, b, None
    return f


def _form(program: Program) -> _Form:
    f = program.backend_cache.get("clarabel")
    if f is None:
        f = _Form(program)
        program.backend_cache["clarabel"] = f
    return f


def _duals(program: Program, f: _Form, z: np.ndarray) -> dict:
    s_eq, s_in, s_ub, s_lb, s_soc = f.slices
    nv = program.nv
    y_ub = np.zeros(nv)
    if f.ubi.size:
        y_ub[f.ubi] = z[s_ub]
    y_lb = np.zeros(nv)
    if f.lbi.size:
        y_lb[f.lbi] = z[s_lb]
    return {"eq": z[s_eq], "ineq": z[s_in], "lb": y_lb, "ub": y_ub,
            "soc": [z[sl] for sl in s_soc]}


def polish(program: Program, f: _Form, x: np.ndarray, z: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Newton refinement of an interior-point answer on its active set (None if it fails).

    Rows ``s = b − A x`` of the stacked cone form. The active set is: every zero-cone row, the
    nonnegative rows with slack ≤ 1e-7·rhs_scale, and the second-order cones with
    ``t − ‖v‖ ≤ 1e-7·rhs_scale`` — as ``φ = ½(‖v‖² − t²) = 0`` when ``‖v‖`` is not small, or as
    the equalities ``s_i = 0`` at the apex. Newton's method on the KKT equations
    ``P x + q + Σ μ_j ∇c_j(x) = 0, c(x) = 0`` (2–4 steps, quadratic from the IPM point) gives
    ``(x, z)``; it is accepted only if it converged, its multipliers have the right sign, and
    pcbfopt's residual did not grow. Otherwise the IPM answer stands. One numba call
    (:mod:`pcbfopt.solvers._polish_nb`) when numba is importable, else numpy.
    """
    kern = _polish_kernel()
    if kern is not None:
        out = _candidate(kern, program, f, x, z)
        # an owned read-only x: Program._check caches its primal part, which the Solution's
        # residual check (from_backend) then reuses instead of recomputing it
        # (f.scales: set by _candidate whenever it returns a point)
        if out is None or program._check(out[0], None)[0] > f.scales[2]:  # type: ignore[index]
            return None
        return out
    return _polish_numpy(program, f, x, z)


def _candidate(kern: Any, program: Program, f: _Form, x: np.ndarray, z: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The numba polish before its residual check: (x as an owned read-only copy, z) or
    None."""
    scales = f.scales
    if scales is None:  # per program: tau, the gradient scale, the residual bound
        rs = program.rhs_scale()
        scales = f.scales = (1e-7 * rs, (1.0 + float(np.abs(program.q).max())) * rs,
                             1e-9 * rs)
    ok, xk, zn = kern.polish_core(f.Adense, f.b, program.P, program.q, x, z, f.m_eq,
                                  f.dims[1], f.soc_array, scales[0], scales[1])  # fmt: skip
    if not ok:
        return None
    # a numpy-made copy: numba's arrays carry a dtype that is equal but not numpy's own
    # instance, and np.asarray(x, dtype=float) in from_backend would copy such an x again
    xk = xk.astype(np.float64)
    xk.setflags(write=False)
    return xk, zn


def _checked_duals(kern: Any, program: Program, f: _Form, x: np.ndarray, z: np.ndarray
                   ) -> tuple[dict, float]:
    """(y, residual): :func:`_duals` of ``z`` made in one numba call with pcbfopt's residual
    and KKT checks of ``(x, y)`` (:func:`pcbfopt.solvers._polish_nb.cone_duals`), which the
    program keeps for ``from_backend`` and ``verify_kkt``. ``x``: owned, read-only."""
    E, r, A, b, K, k, sa, P, q, Z, w0, w1 = program._kernel_args()
    ub, lb, res, obj, worst, ymax = kern.cone_duals(E, r, A, b, K, k, sa, x, P, q, Z, w0, w1,
                                                    z, f.m_eq, f.m_in, f.ubi, f.lbi)
    s_eq, s_in, _, _, s_soc = f.slices
    y = {"eq": z[s_eq], "ineq": z[s_in], "lb": lb, "ub": ub, "soc": [z[sl] for sl in s_soc]}
    program._keep_checks(x, y, res, obj, worst, ymax)
    return y, res


def _polish_kernel() -> Any:
    """:mod:`pcbfopt.solvers._polish_nb`, or None (then numpy): see
    :func:`pcbfopt._compiled.kernels`."""
    return kernels("polish")


def _polish_numpy(program: Program, f: _Form, x: np.ndarray, z: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The numpy form of :func:`polish` (the reference of the numba one)."""
    A, b = f.Adense, f.b
    P, q = program.P, program.q
    nv = program.nv
    tau = 1e-7 * program.rhs_scale()
    sl = b - A @ x
    m_nn = f.dims[1]
    nn = np.arange(f.m_eq, f.m_eq + m_nn)
    act_nn = nn[sl[nn] <= tau]
    lin = np.concatenate((np.arange(f.m_eq), act_nn)).astype(int)
    quad = []  # (row slice) of cones handled by φ
    apex = []
    i = f.m_eq + m_nn
    for k in f.soc_dims:
        t, v = sl[i], sl[i + 1:i + k]
        nvv = float(np.linalg.norm(v))
        if t - nvv <= tau:
            if nvv > 1e3 * tau:
                quad.append((i, k))
            else:
                apex.append((i, k))
        i += k
    apex_rows = [r for (i0, k) in apex for r in range(i0, i0 + k)]
    L = A[np.concatenate((lin, np.array(apex_rows, dtype=int))).astype(int)]
    bL = b[np.concatenate((lin, np.array(apex_rows, dtype=int))).astype(int)]
    nl, nqc = L.shape[0], len(quad)
    m = nl + nqc
    if m == 0:
        return None
    sgn = [np.r_[-1.0, np.ones(k - 1)] for _, k in quad]
    Aq = [A[i0:i0 + k] for i0, k in quad]
    bq = [b[i0:i0 + k] for i0, k in quad]
    rows = np.concatenate((lin, np.array(apex_rows, dtype=int))).astype(int)
    # initial multipliers from clarabel's z: linear rows z_j, cones λ = z_i0 / t_i
    mu = np.empty(m)
    mu[:nl] = z[rows]
    for j, (i0, _k) in enumerate(quad):
        mu[nl + j] = z[i0] / max(sl[i0], 1e-300)
    xk = np.array(x, dtype=float)
    K = np.zeros((nv + m, nv + m))
    K[nv:nv + nl, :nv] = L
    K[:nv, nv:nv + nl] = L.T
    gscale = (1.0 + float(np.abs(q).max())) * program.rhs_scale()
    err = prev = np.inf
    for _ in range(4):
        c = np.empty(m)
        c[:nl] = L @ xk - bL
        H = P.copy()
        for j in range(nqc):
            si = bq[j] - Aq[j] @ xk
            ds = sgn[j] * si
            c[nl + j] = 0.5 * (si @ ds)
            Jj = -(Aq[j].T @ ds)
            K[nv + nl + j, :nv] = Jj
            K[:nv, nv + nl + j] = Jj
            H += mu[nl + j] * ((Aq[j].T * sgn[j]) @ Aq[j])
        r_stat = P @ xk + q + K[:nv, nv:] @ mu
        err = max(float(np.abs(r_stat).max()), float(np.abs(c).max()))
        if err <= 1e-13 * gscale or err > 0.1 * prev:  # converged, or at the rounding floor
            break
        prev = err
        K[:nv, :nv] = H
        rhs = -np.concatenate((r_stat, c))
        try:
            step = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(K, rhs, rcond=None)[0]
        xk = xk + step[:nv]
        mu = mu + step[nv:]
    if not err <= 1e-10 * gscale:
        return None
    if not np.isfinite(xk).all() or np.abs(xk - x).max() > 1e-3 * (1 + np.abs(x).max()):
        return None
    scale_mu = 1.0 + float(np.abs(mu).max())
    n_eq = f.m_eq
    if (mu[n_eq:len(lin)] < -1e-9 * scale_mu).any() or (mu[nl:] < -1e-9 * scale_mu).any():
        return None
    if program.residual(xk) > 1e-9 * program.rhs_scale():
        return None
    zn = np.zeros_like(z)
    zn[lin] = mu[:len(lin)]
    zn[act_nn] = np.maximum(zn[act_nn], 0.0)
    pos = len(lin)
    for i0, k in apex:
        zi = mu[pos:pos + k].copy()
        pos += k
        if not A[i0].any():  # a ball's constant t-row: its multiplier is free, put it in K
            zi[0] = np.linalg.norm(zi[1:])
        if zi[0] < np.linalg.norm(zi[1:]) - 1e-9 * scale_mu:
            return None
        zn[i0:i0 + k] = zi
    sl = b - A @ xk
    for j, (i0, k) in enumerate(quad):
        lam = max(float(mu[nl + j]), 0.0)
        zn[i0] = lam * sl[i0]
        zn[i0 + 1:i0 + k] = -lam * sl[i0 + 1:i0 + k]
    return xk, zn


def _solution(program: Program, f: _Form, res: Any, t_build: float, t_solve: float,
              do_polish: bool = True) -> Solution:
    text = str(res.status)
    status = STATUS_MAP.get(text, Status.error)
    polished = None
    x = y = None
    if status is Status.infeasible and text.endswith("PrimalInfeasible"):
        # clarabel's z is its certificate: Aᵀz = 0, bᵀz < 0, z ∈ K* — in _Form's row order,
        # which is pcbfopt.program.farkas's stacking; checked by pcbfopt (solvers.decide_infeasible)
        z = np.asarray(res.z, dtype=float)
        if z.shape[0] == f.b.shape[0]:
            program._farkas_candidate = (NAME, _duals(program, f, z))
    if status is not Status.infeasible and status is not Status.error:
        x = np.asarray(res.x, dtype=float)  # new arrays (clarabel returns lists)
        z = np.asarray(res.z, dtype=float)
        kern = _polish_kernel()
        if kern is None or x.shape[0] != f.P.shape[0] or z.shape[0] != f.b.shape[0]:
            if do_polish and status in (Status.optimal, Status.inaccurate) and x.size:
                t0 = time.perf_counter()
                out = polish(program, f, x, z)
                polished = out is not None
                if out is not None:
                    x, z = out
                    if status is Status.inaccurate:  # AlmostSolved made exact
                        status = Status.optimal
                t_solve += time.perf_counter() - t0
            y = _duals(program, f, z)
        else:
            # numba: the polish, then the duals with pcbfopt's residual and KKT checks in one
            # kernel call — the polish's own residual check is that call's residual
            x.setflags(write=False)
            y = None
            if do_polish and (status is Status.optimal or status is Status.inaccurate):
                t0 = time.perf_counter()
                out = _candidate(kern, program, f, x, z)
                if out is not None:
                    yk, rk = _checked_duals(kern, program, f, out[0], out[1])
                    if rk <= f.scales[2]:  # type: ignore[index]  # set by _candidate
                        x, y = out[0], yk
                        if status is Status.inaccurate:  # AlmostSolved made exact
                            status = Status.optimal
                polished = y is not None
                t_solve += time.perf_counter() - t0
            if y is None:
                y = _checked_duals(kern, program, f, x, z)[0]
    sol = Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t_build,
        solve_time_s=t_solve, iterations=res.iterations,
    )
    sol.polished = polished
    return sol


_SOLVER: Any = None


def _solver_class() -> Any:
    """``clarabel.DefaultSolver``, imported on first use (no native import at module level)."""
    global _SOLVER
    import clarabel

    _SOLVER = clarabel.DefaultSolver
    return _SOLVER


def solve(program: Program, settings: dict) -> Solution:
    """Solve ``program`` (cones exact) with clarabel; see the module docstring for settings."""
    t0 = time.perf_counter()
    do_polish = bool(settings.get("polish", True))
    s = _settings(settings)
    f = program.backend_cache.get("clarabel") or _form(program)
    solver = (_SOLVER or _solver_class())(f.P, f.q, f.A, f.b, f.cones, s)
    t1 = time.perf_counter()
    res = solver.solve()
    t2 = time.perf_counter()
    return _solution(program, f, res, t1 - t0, t2 - t1, do_polish)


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
        self._polish = bool(merged.get("polish", True))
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
        return _solution(program, f, res, t1 - t0, t2 - t1, self._polish).verify_kkt(program)
