"""The per-step fast path of the step program (method.md §5.7): constant matrices built once.

At every control step the step program has the same structure: with p(u) = x_k + Δt u, a ball
‖p(u) − c‖ ≤ ρ is ‖u − (c − x_k)/Δt‖ ≤ ρ/Δt in u-space, whose inscribed polytope (method.md §5.7) is
``A u ≤ (ρ/Δt) b + A (c − x_k)/Δt`` with the unit polytope ``(A, b)`` of
:func:`~pcbfopt.program.polytope.unit_ball_polytope` — the constraint *matrix* is the same at every
step (it depends only on n and the facet count), only the right-hand side changes (one small
matvec per ball). The objective's ``P`` is I (``"track"``) or ε I (``"privacy"``), the
linearised privacy halfspace is one more row, the input box is bounds.

:class:`StepQP` builds those matrices once per (scenario shape, backend, facets, settings) and
its :meth:`StepQP.solve` fills the right-hand sides from a
:class:`~pcbfopt.program.builder.StepData`
and calls the backend's native API directly:

- ``daqp``: the polytope program of the normal path on one kept ``daqp.Model`` workspace per
  structure (``setup`` once with the settings, then ``update(f=, bupper=)`` and ``solve``);
- ``clarabel``: one kept ``clarabel.DefaultSolver`` per constraint structure, re-solved after
  ``update(q=, b=)`` (exact cones; polish and KKT check as in ``solvers/clarabel_.py``);
- any other backend, and the ``interpolation`` family: the normal path
  (:func:`~pcbfopt.program.solve.solve_data` with a :class:`pcbfopt.solvers.Solver`).

Privacy "tight" (method.md §6) is a ball like the certified one (centre (c − x_k)/Δt, radius
ρ_tight/Δt), so it takes the same native paths; privacy "sampled" is refused with a
:class:`~pcbfopt.errors.ParameterError` (its K rows change at every round of
:func:`~pcbfopt.program.sampled.solve_sampled`, which solves them on the normal path).

Every formula comes from :mod:`pcbfopt.program.builder` (:func:`step_objective`,
:func:`linearised_row`, :func:`step_balls`, :meth:`StepData.empty_reason`) and the result is
made by :meth:`Solution.from_backend` on the same program the normal path solves (one way to
build a Solution), so the rules of method.md §5.6 hold unchanged: ``optimal`` only when pcbfopt's
primal residual, dual residual and duality gap pass (:mod:`pcbfopt.program.solution`), otherwise
``inaccurate``; ``infeasible`` gives ``u = None``; an empty constraint (ρ_priv undefined or
< 0, ϱ(t_{k+1}) < d̄Δt, Δ_r uncertified) is ``infeasible`` without a backend call, with the
same ``backend_status``.

What the fast path skips: the cone → polytope conversion and the backend's matrix form. The
three checks run at every step as on the normal path (one numba call); ``verify`` only adds
the legacy combined KKT figure ``Solution.kkt_residual`` (:meth:`Solution.verify_kkt`), and
defaults to False for DAQP, True for clarabel, as before. (Until this change the DAQP fast
path built its Solution itself, with the primal check only, in ``_solution``/``_finish`` and
a fused numba kernel; measured side by side, building it through ``from_backend`` on the
polytope program costs the step a few µs — see the commit message.)
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.program.builder import (
    StepData,
    StepSolver,
    empty_solution,
    linearised_row,
    program_from_data,
    scenario_settings,
    step_balls,
    step_data,
    step_objective,
)
from pcbfopt.program.cone import Program
from pcbfopt.program.dispatch import solve_data
from pcbfopt.program.polytope import unit_ball_polytope
from pcbfopt.program.solution import Solution, Status
from pcbfopt.solvers import decide_infeasible

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = ["StepQP", "NATIVE"]

#: Backends with a native fast path; the others use the normal path.
NATIVE = ("daqp", "clarabel")

_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _step_kernel() -> Any:
    """:mod:`pcbfopt._compiled.step`, or None (then the numpy form runs): see
    :func:`pcbfopt._compiled.kernels`."""
    return kernels("step")


class _Rows:
    """The constant constraint rows of one structure: ``k`` balls, with or without the
    linearised row. ``G`` (read-only, for the Program) has the linear row zero."""

    __slots__ = ("lin", "k", "m", "G", "Gw", "Aall", "bstack", "Aball", "f", "none", "minf",
                 "sense", "bl", "K", "clarabel")

    def __init__(self, n: int, facets: int, lin: bool, k: int) -> None:
        A, b = unit_ball_polytope(n, facets)
        f = A.shape[0]
        self.lin, self.k, self.f = lin, k, f
        rows = [np.zeros((1, n))] if lin else []
        rows += [A] * k
        G = np.vstack(rows)
        self.m = G.shape[0]
        self.Gw = G.copy()  # writable, for DAQP (its memoryviews need writable buffers)
        self.G = _ro(G)
        self.Aball = A
        self.bstack = b
        self.Aall = _ro(np.vstack([A] * k))
        K = np.zeros((k * f, k + k * n))
        for i in range(k):
            K[i * f:(i + 1) * f, i] = b
            K[i * f:(i + 1) * f, k + i * n:k + (i + 1) * n] = A
        self.K = _ro(K)
        self.none = _ro(np.zeros((0, n)))
        self.minf = _ro(np.full(self.m, -np.inf))
        self.sense = np.zeros(n + self.m, dtype=np.int32)
        self.bl: dict[float | None, np.ndarray] = {}
        self.clarabel: Any = None


class StepQP(StepSolver):
    """One step program's constant matrices and a backend, for solving a step per call.

    Parameters
    ----------
    sc : Scenario — gives n and Δt (every :class:`StepData` solved must have the same), and,
        as in :func:`~pcbfopt.program.solve.solve_step`, ``sc.solver.settings`` and
        ``sc.solver.facets`` under the given settings.
    backend : ``"daqp"`` (default) or ``"clarabel"`` for the native fast path; any other name
        of :func:`pcbfopt.solvers.available` runs the normal path.
    facets : facet count of the inscribed polytope (default ``sc.solver.facets``).
    verify : KKT check of the returned duals (default False for DAQP, True otherwise).
    **settings : the backend's own settings (validated as by :class:`pcbfopt.solvers.Solver`).

    Examples
    --------
    >>> qp = StepQP(sc, "daqp")                                    # doctest: +SKIP
    >>> sol = qp.solve(step_data(z, pred, sc, x, t, certs=certs))  # doctest: +SKIP
    >>> sol = qp.step(z, pred, x, t, certs=certs)                  # the same    # doctest: +SKIP
    """

    def __init__(
        self,
        sc: Scenario,
        backend: str = "daqp",
        *,
        facets: int | None = None,
        verify: bool | None = None,
        **settings: Any,
    ) -> None:
        from pcbfopt import solvers
        from pcbfopt.scenario import Scenario

        if not isinstance(sc, Scenario):
            raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt Scenario")
        if not isinstance(backend, str):
            raise ParameterError.of("backend", backend, "a backend name")
        if verify is not None and not isinstance(verify, bool):
            raise ParameterError.of("verify", verify, "True, False or None (the default)")
        merged = scenario_settings(sc, settings)
        if facets is not None:
            merged["facets"] = facets
        given_verify = merged.pop("verify", None)
        if verify is None:
            verify = given_verify
        if "x0" in merged:
            raise ParameterError.of("x0", merged["x0"],
                                    "no warm start on StepQP (use pcbfopt.solvers.Solver)")
        # validates the backend, its settings and facets; runs the normal path where needed
        self._solver = solvers.Solver(backend, **merged,
                                      verify=True if verify is None else bool(verify))
        self.sc = sc
        self.n = sc.n
        self.dt = float(sc.dt)
        self.backend = backend
        self.facets = self._solver.facets
        self.native = backend in NATIVE
        self.verify = bool(verify) if verify is not None else backend != "daqp"
        self._settings = self._solver._merged
        self._rows: dict[tuple, _Rows] = {}
        self._bounds: dict[float | None, tuple] = {}
        self._H: dict[int, tuple] = {}
        self._vforms: dict[tuple, tuple] = {}
        self._names = tuple(f"u{i}" for i in range(self.n))
        if backend == "daqp":
            import daqp

            from pcbfopt.solvers import daqp_

            self._daqp_model = daqp.Model
            self._models: dict[tuple, Any] = {}
            self._status_map = daqp_.STATUS_MAP
            self._text = daqp_._TEXT
        if backend == "clarabel":
            from pcbfopt.solvers import clarabel_

            self._polish = bool(self._settings.get("polish", True))
            self._csettings = clarabel_._settings(self._settings)
            self._csolvers: dict[tuple, tuple] = {}

    # ------------------------------------------------------------------ structure
    def _rows_for(self, lin: bool, k: int) -> _Rows:
        key = (lin, k)
        r = self._rows.get(key)
        if r is None:
            r = self._rows[key] = _Rows(self.n, self.facets, lin, k)
        return r

    def _bounds_for(self, u_max: float | None) -> tuple:
        hit = self._bounds.get(u_max)
        if hit is None:
            n = self.n
            if u_max is None:
                lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
            else:
                lb, ub = np.full(n, -u_max), np.full(n, u_max)
            if len(self._bounds) > 64:
                self._bounds.clear()
            hit = self._bounds[u_max] = (_ro(lb), _ro(ub))
        return hit

    def _check(self, d: Any) -> None:
        if not isinstance(d, StepData):
            raise ParameterError.of("data", type(d).__name__,
                                    "a pcbfopt.program.builder.StepData (from step_data)")
        if d.n != self.n or d.dt != self.dt:
            raise ParameterError.of(
                "data", f"StepData(n={d.n}, dt={d.dt})",
                f"a step of this StepQP's scenario (n={self.n}, dt={self.dt}); make one "
                "StepQP per scenario shape")

    # ------------------------------------------------------------------ solving
    def solve(self, d: StepData) -> Solution:
        """Solve the step program of ``d`` (method.md §5.7); the same Solution as the normal path.

        The normal path is :func:`~pcbfopt.program.solve.solve_data` with
        ``Solver(backend, facets=..., verify=...)``; see the module docstring for what differs
        (only the work skipped).
        """
        self._check(d)
        if d.privacy == "sampled":
            raise ParameterError.of(
                "data.privacy", "sampled", 'a step of privacy "certified", "linearised" or '
                '"tight": StepQP does not solve the sampled program (its K rows are redrawn '
                "every round); use pcbfopt.program.sampled.solve_sampled or solve_step(..., "
                "rng=)")
        sol = self._solve(d)
        if d.tight is not None:
            sol.tight = d.tight
        return sol

    def _solve(self, d: StepData) -> Solution:
        if not self.native or d.family == "interpolation" or (
                self.backend == "clarabel" and d.privacy not in ("certified", "tight")):
            return solve_data(d, solver=self._solver)
        t0 = time.perf_counter()
        why = d.empty_reason()
        if why is not None:
            return empty_solution(self.backend, why, time.perf_counter() - t0)
        if self.backend == "clarabel":
            return self._clarabel(d, t0)
        n = self.n
        P, q = step_objective(d, n)
        balls = step_balls(d)
        lin = d.privacy == "linearised"
        rows = self._rows_for(lin, len(balls))
        lb, ub = self._bounds_for(d.u_max)
        # bu = (ub, h): DAQP's upper bounds; h = [linearised; radius · b + A · centre per ball]
        # (the right-hand sides of Program.to_polytope), one matvec with [b | A] blocks
        G = rows.G
        kern = _step_kernel()
        if kern is not None and not lin and 1 <= len(balls) <= 2:  # one numba call
            (c1, r1), (c2, r2) = balls[0], balls[-1]
            bu, finite = kern.rhs(rows.Aball, rows.bstack, ub, c1, float(r1), c2, float(r2),
                                  len(balls), q)
        else:
            bu = np.empty(n + rows.m)
            bu[:n] = ub
            if lin:
                Gl, hl = linearised_row(d, n)
                bu[n] = hl[0]
                G = np.vstack((Gl, rows.Aall))
            v = np.concatenate(([r for _, r in balls], *(c for c, _ in balls)))
            np.matmul(rows.K, v, out=bu[n + lin:])
            finite = math.isfinite(float(bu[n:].sum()) + float(q.sum()))
        h = bu[n:]
        if not finite:
            return solve_data(d, solver=self._solver)  # raises the normal path's ProgramError
        t1 = time.perf_counter()
        return self._daqp(P, q, G, h, lb, ub, d.u_max, rows, t1 - t0)

    def _program(self, P, q, G, h, lb, ub, rows: _Rows) -> Program:
        """The polytope program the normal path solves (``Program.to_polytope`` of the step
        program): rows ``[linearised; ball facets]``, the box as bounds."""
        prog = Program._trusted(P, q, rows.none, _EMPTY, G, h, lb, ub, names=self._names,
                                polytope_facets=rows.m - rows.lin)
        prog._u_take = slice(0, self.n)
        prog._mu_index = None
        # The matrices of the checks (Program._vform) depend on the structure only, but for r
        # (h, then the bounds) and the scale (|q|): made once per structure and bounds, then per
        # step only r, the scale and, with the linearised row, row 0 of E / column w0 of Z.
        # Measured: a fresh _vform was about a third of the step's solve (≈ 10 of 30 µs).
        key = (rows.lin, rows.k, id(lb), id(P))
        t = self._vforms.get(key)
        if t is None or t[0] is not lb or t[1] is not P:
            if len(self._vforms) > 64:
                self._vforms.clear()
            form = prog._vform()
            pmax = max(1.0, float(np.abs(P).max()))
            self._vforms[key] = (lb, P, form, form[1][h.shape[0]:].copy(), pmax)
            return prog
        _, _, (E, r, K, k, spans, Z, w0, w1, big, me, sa), rb, pmax = t
        if rows.lin:
            E = E.copy()
            E[0] = G[0]
            Z = Z.copy()
            Z[:, w0] = G[0]
        prog._form = (E, np.concatenate((h, rb)), K, k, spans, Z, w0, w1,
                      max(pmax, float(np.abs(q).max())), me, sa)
        return prog

    def _daqp(self, P, q, G, h, lb, ub, u_max, rows: _Rows, t_build: float) -> Solution:
        n, m = self.n, rows.m
        t0 = time.perf_counter()
        bu = h.base  # (ub, h), built by solve
        bl = rows.bl.get(u_max)
        if bl is None:  # writable (DAQP's memoryviews); DAQP does not write to it
            bl = rows.bl[u_max] = np.concatenate((lb, rows.minf))
        hit = self._H.get(id(P))
        if hit is None:  # writable, as bl; P is one of step_program's shared constants
            hit = self._H[id(P)] = (np.array(P), P)
        H = hit[0]
        # one daqp.Model (workspace) per structure, bounds and P: set up once, then only
        # f, bupper (and the linearised row) are updated; the settings are set once
        key = (rows.lin, rows.k, u_max, id(P))
        model = self._models.get(key)
        try:
            if model is None:
                if len(self._models) > 64:
                    self._models.clear()
                model = self._daqp_model()
                opts = model.settings
                opts.update(self._settings)
                model.settings = opts
                model.setup(H, q, G if rows.lin else rows.Gw, bu, bl, rows.sense.copy())
                self._models[key] = model
            elif rows.lin:
                model.update(f=q, bupper=bu, A=G)
            else:
                model.update(f=q, bupper=bu)
            x, _fval, flag, inf = model.solve()
        except Exception as exc:  # noqa: BLE001 - a backend exception is a status
            self._models.pop(key, None)
            return decide_infeasible(  # as the normal path: a certificate or error
                self._program(P, q, G, h, lb, ub, rows),
                Solution.failed(self.backend, f"{type(exc).__name__}: {exc}",
                                facets=m - rows.lin))
        t1 = time.perf_counter()
        flag = int(flag)
        status = self._status_map.get(flag, Status.error)
        iterations = int(inf.get("iterations", -1))
        text = self._text.get(flag, str(flag))
        # the normal path's polytope program: its Solution is made by from_backend, as every
        # backend's (the three checks, dual recovery, the same fields)
        prog = self._program(P, q, G, h, lb, ub, rows)
        if status is Status.infeasible or status is Status.error:
            # DAQP gives no certificate: pcbfopt's Farkas check on the normal path's polytope
            # program decides infeasible (certificate found) or error (solvers.decide_infeasible)
            sol = Solution.from_backend(prog, self.backend, status, None, backend_status=text,
                                        build_time_s=t_build, solve_time_s=t1 - t0,
                                        iterations=iterations)
            sol.facets, sol.fast_path = m - rows.lin, True
            return decide_infeasible(prog, sol)
        lam = inf["lam"]  # DAQP's multipliers: the bounds (+ upper, − lower), then the rows
        bd = lam[:n]
        y = {"eq": _EMPTY, "ineq": np.maximum(lam[n:], 0.0), "lb": np.maximum(-bd, 0.0),
             "ub": np.maximum(bd, 0.0), "soc": []}
        sol = Solution.from_backend(prog, self.backend, status, x, backend_status=text, y=y,
                                    build_time_s=t_build, solve_time_s=t1 - t0,
                                    iterations=iterations)
        sol.facets, sol.fast_path = m - rows.lin, True
        return sol.verify_kkt(prog) if self.verify else sol

    def _clarabel(self, d: StepData, t0: float) -> Solution:
        """Exact cones on one kept ``clarabel.DefaultSolver`` per structure, ``update(q=, b=)``.

        The program is the normal builder's (:func:`program_from_data`); what is skipped is
        clarabel's setup and the matrix form (only ``q`` and the stacked right-hand side ``b``
        of ``clarabel_._Form`` are new at each step).
        """
        import clarabel

        from pcbfopt.solvers import clarabel_

        prog = program_from_data(d)
        key = (d.objective, len(prog.cones), d.u_max is not None)
        hit = self._csolvers.get(key)
        try:
            if hit is None or not hit[1].is_data_update_allowed():
                f = clarabel_._Form(prog)
                solver = clarabel.DefaultSolver(f.P, f.q, f.A, f.b, f.cones, self._csettings)
                self._csolvers[key] = (f, solver)
            else:
                tmpl, solver = hit
                # the rows of _Form: [A; G; I_ub; −I_lb; −(c; F) per cone] (no A, G here),
                # their right-hand sides in Python floats (tiny)
                bl = prog.ub[tmpl.ubi].tolist() + (-prog.lb[tmpl.lbi]).tolist()
                for c in prog.cones:
                    bl.append(c.d)
                    bl += c.g.tolist()
                f = clarabel_._with_data(tmpl, np.array(prog.q), np.array(bl))
                solver.update(q=f.q, b=f.b)
            t1 = time.perf_counter()
            res = solver.solve()
            t2 = time.perf_counter()
        except Exception as exc:  # noqa: BLE001 - a backend exception is a status
            self._csolvers.pop(key, None)
            return decide_infeasible(prog, Solution.failed(self.backend,
                                                           f"{type(exc).__name__}: {exc}"))
        sol = clarabel_._solution(prog, f, res, t1 - t0, t2 - t1, self._polish)
        sol.fast_path = True
        if sol.x is None:  # clarabel's certificate, checked by pcbfopt (as the normal path)
            return decide_infeasible(prog, sol)
        return sol.verify_kkt(prog) if self.verify else sol

    def step(
        self,
        z: Belief,
        pred: Prediction,
        x: np.ndarray,
        t: float,
        u_nom: np.ndarray | None = None,
        *,
        certs: Certificates | None = None,
        options: dict | None = None,
    ) -> Solution:
        """:func:`~pcbfopt.program.solve.solve_step` through this fast path.

        ``certs`` (from :func:`~pcbfopt.pcbf.step.certificates`) are reused as they are; with them
        a certified step reads nothing else from ``z``/``pred``.
        """
        return self.solve(step_data(z, pred, self.sc, x, t, u_nom, certs=certs,
                                    **(options or {})))

    def __repr__(self) -> str:
        return (f"StepQP(n={self.n}, dt={self.dt}, backend={self.backend!r}, "
                f"facets={self.facets}, verify={self.verify})")
