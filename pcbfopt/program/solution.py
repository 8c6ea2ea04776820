"""The one result type of every backend (method.md §5.6): ``Status`` and ``Solution``.

pcbfopt does not trust a solver's own verdict of optimality. :meth:`Solution.from_backend`
applies the rules once, for every backend, on three figures pcbfopt computes itself
(:meth:`Program._figures`, one numba call):

- the primal residual (the largest violation of ``Ax = b``, ``Gx ≤ h``, the bounds and the
  cones) ≤ ``OPTIMAL_TOL · rhs_scale``;
- the dual residual (stationarity ``‖Px + q + Aᵀy + Gᵀz − y_lb + y_ub − Σ(c λ0 + Fᵀλ1)‖∞``,
  with negative inequality multipliers and multipliers outside the dual cone counted)
  ≤ ``DUAL_TOL · dual scale`` (1 + the largest sum of |terms| of one stationarity row);
- the duality gap ``|primal − dual objective|`` ≤ ``GAP_TOL · (1 + max(|primal|, |dual|))``.

``optimal`` iff all three pass; otherwise ``inaccurate``, with the failing check in
``backend_status`` and :attr:`Solution.verdict`. Where the backend's duals are missing, malformed
or fail, pcbfopt recovers them from x (:func:`pcbfopt.program.duals.recover`, least squares on the
active set) and judges those (:attr:`Solution.duals_recovered`). Why these checks: a primal check
alone passes a feasible point from a wrong active set; the gap bounds the objective error of
a feasible x by weak duality (``f(x) − p* ≤ gap`` for dual-feasible duals), so a 1e-5
relative objective error cannot pass the 1e-6 gap tolerance.

- on ``infeasible`` (and ``error``) ``x``, ``u`` and ``mu`` are None — never the finite garbage
  some solvers return (OSQP fills 2.1e9);
- a backend exception becomes ``error`` with the exception's message (:meth:`Solution.failed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pcbfopt.pcbf.sampled import Verification
    from pcbfopt.pcbf.tight import TightBall
    from pcbfopt.program.cone import Program
    from pcbfopt.program.farkas import FarkasCertificate

__all__ = ["Status", "Outcome", "Solution", "SampledRows", "OPTIMAL_TOL", "DUAL_TOL",
           "GAP_TOL", "KKT_TOL", "kkt_residual"]

_F64 = np.dtype(np.float64)

OPTIMAL_TOL = 1e-6
"""Primal tolerance of ``optimal``: residual ≤ OPTIMAL_TOL · rhs_scale (1 + the largest |right-hand
side|)."""

DUAL_TOL = 1e-6
"""Dual-residual tolerance of ``optimal``: dual residual ≤ DUAL_TOL · dual scale, the scale
``1 + max_i (|q_i| + Σ_j |Z_ij v_j|)`` (the size of the terms stationarity row i sums: a relative
error on the terms, not on their near-zero sum)."""

GAP_TOL = 1e-6
"""Duality-gap tolerance of ``optimal``: ``|primal − dual objective| ≤ GAP_TOL · (1 +
max(|primal|, |dual|))``. A feasible x whose objective is 1e-5 too high (relative) has a gap
≥ 1e-5 · |p*| with any dual-feasible duals (weak duality): 5–10× the tolerance. Not tighter:
a point the primal check accepts (a violation up to OPTIMAL_TOL · rhs_scale of a constraint
with a unit multiplier) moves the objective, and so the gap, by about as much."""

KKT_TOL = 1e-5
"""The tolerance of the legacy combined figure :func:`kkt_residual` (a diagnostic in
:attr:`Solution.kkt_residual`; the verdict uses the three figures above)."""


def kkt_residual(program: Program, x: np.ndarray, y: dict) -> float:
    """Largest scaled violation of stationarity, dual sign and complementarity of (x, y).

    Uses the sign convention of :attr:`Solution.y`. Scaled by ``(1 + max|q|, |P|, |y|) ·
    rhs_scale`` so that it is comparable to ``KKT_TOL`` (a diagnostic: the verdict of
    :meth:`Solution.from_backend` uses the three figures of :meth:`Program._figures`).
    Infinite bounds carry no multiplier (a nonzero one counts as a violation).
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (program.nv,):
        return float("nan")
    return program._check(x, y)[1]


class Status(StrEnum):
    """pcbfopt's shared status of a solve (a ``str`` enum: ``Status.optimal == "optimal"``)."""

    optimal = "optimal"
    infeasible = "infeasible"
    inaccurate = "inaccurate"
    max_iter = "max_iter"
    error = "error"


class Outcome(StrEnum):
    """What a step under a time budget returned (``solve_step(..., deadline=StepDeadline(s))``).

    ``complete``: the work ran to its end, the answer is the mode's own. ``partial``: the budget
    cut the work and the answer is what was proven by then (privacy "tight": the last radius
    whose certificate qualified, a smaller ball than the full search might give). The
    fallbacks, returned when nothing was proven in time and saying so (their ``status`` is
    ``max_iter``: no certificate of this step backs them): ``previous`` (the previous step's
    certified input, still feasible for this step's envelope and box), ``track`` (the tracking
    input u_t, projected onto the input box), ``none`` (no input).
    """

    complete = "complete"
    partial = "partial"
    previous = "previous"
    track = "track"
    none = "none"


def _passes(program: Program, residual: float, dres: float, dsc: float, gap: float,
            gsc: float) -> str:
    """"" when the three figures pass their tolerances, else the first failure, worded."""
    if not residual <= OPTIMAL_TOL:  # rhs_scale ≥ 1: only a larger residual needs the scale
        rs = program.rhs_scale()
        if not residual <= OPTIMAL_TOL * rs:
            return f"primal residual {residual:.2g} > {OPTIMAL_TOL:g}·{rs:.3g}"
    if not dres <= DUAL_TOL * dsc:
        if dres != dres:
            return "no usable duals"
        return f"dual residual {dres:.2g} > {DUAL_TOL:g}·{dsc:.3g}"
    if not gap <= GAP_TOL * gsc:
        return f"duality gap {gap:.2g} > {GAP_TOL:g}·{gsc:.3g}"
    return ""


def _verdict(program: Program, x: np.ndarray, y: dict | None, residual: float, dres: float,
             dsc: float, gap: float, gsc: float) -> tuple:
    """``(status, y, dual residual, gap, reason, recovered)`` of a backend-optimal finite x:
    optimal when the three figures pass on the backend's duals, or on duals recovered from x
    (:func:`pcbfopt.program.duals.recover`) when the backend's are missing or fail while the primal
    check passes; else inaccurate with the reason. ``recovered``: the duals came from x."""
    why = _passes(program, residual, dres, dsc, gap, gsc)
    recovered = False
    if why and not why.startswith("primal"):
        from pcbfopt.program.duals import recover

        yr = recover(program, x)
        if yr is not None:
            fr = program._figures(x, yr)
            why_r = _passes(program, *fr[:1], *fr[2:])
            if not why_r:
                y, dres, dsc, gap, gsc = yr, *fr[2:]
                why, recovered = "", True
            else:
                why = f"{why}; recovered duals: {why_r}"
        else:
            why = f"{why}; no duals recovered"
    if why:
        return Status.inaccurate, y, dres, gap, why, recovered
    return Status.optimal, y, dres, gap, "", recovered


@dataclass(frozen=True, eq=False)
class SampledRows:
    """The last round of the sampled program (:func:`pcbfopt.program.sampled.solve_sampled`).

    G, h : its rows ``G u ≤ h`` (margin included). level : the event's level. margins : the
    margin of every round. points : where the rows linearise (u_nom, then the failed u* of the
    privacy objective). objective : what the last round solved (``"track"`` when the cuts left
    no u).
    """

    G: np.ndarray
    h: np.ndarray
    level: float
    margins: list[float]
    points: list[np.ndarray]
    objective: str

    def to_dict(self) -> dict:
        """JSON-ready dict (arrays as lists)."""
        return {"G": np.asarray(self.G).tolist(), "h": np.asarray(self.h).tolist(),
                "level": float(self.level), "margins": [float(m) for m in self.margins],
                "points": [np.asarray(p).tolist() for p in self.points],
                "objective": self.objective}


def _json(v: Any) -> Any:
    """``v`` with arrays as lists and non-finite floats as None (for :meth:`Solution.to_dict`)."""
    if v is None or isinstance(v, bool | str | int):
        return v
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.ndarray):
        return [_json(a) for a in v.tolist()]
    if isinstance(v, dict):
        return {k: _json(a) for k, a in v.items()}
    if isinstance(v, list | tuple):
        return [_json(a) for a in v]
    return v


@dataclass(eq=False)
class Solution:
    """Result of solving a :class:`~pcbfopt.program.cone.Program` with one backend.

    Not frozen: a Solution is completed by the layers that own it before it is returned (the
    backend records its iterations, the registry the polytope's facets, the Farkas certificate
    and the KKT figure, :func:`~pcbfopt.program.solve.solve_step` the tight ball or the
    verification). Rebuilding a frozen result at each layer would cost microseconds on a step
    whose whole overhead is budgeted in tens of them. Treat a returned Solution as read-only.

    Attributes
    ----------
    status : Status
    x : ndarray (nv,) or None — all variables; None when infeasible or error.
    u : ndarray or None — the variables named ``u…`` (all when the program is unnamed).
    mu : float or None — the variable named ``"mu"``.
    y : dict or None — duals where the backend gives them, in pcbfopt's sign convention:
        ``{"eq": (m_eq,), "ineq": (m_in,) ≥ 0, "lb": (nv,) ≥ 0, "ub": (nv,) ≥ 0,
        "soc": [ (k+1,) in the cone ]}``, so that the stationarity condition reads
        ``P x + q + Aᵀy_eq + Gᵀy_ineq − y_lb + y_ub − Σ_i (c_i λ_i0 + F_iᵀ λ_i1:) = 0`` with
        complementarity ``λ_iᵀ (c_iᵀx + d_i, F_i x + g_i) = 0``.
    objective : float or None — ``½xᵀPx + qᵀx`` evaluated by pcbfopt at ``x``.
    backend : str — registry name, e.g. ``"clarabel"`` or ``"qpsolvers:quadprog"``.
    backend_status : str — the solver's own status text or message.
    build_time_s, solve_time_s : float — matrix conversion / setup, and the solver call.
    primal_residual : float — pcbfopt's largest constraint violation at ``x`` (``nan`` when
        there is no ``x``).
    dual_residual : float — pcbfopt's dual residual at ``(x, y)``, unscaled (stationarity, dual
        sign, dual cone; see the module); ``nan`` without usable duals.
    duality_gap : float — ``|primal − dual objective|`` at ``(x, y)``, unscaled; ``nan``
        without usable duals.

    pcbfopt's checks:

    duals_recovered : bool or None — True when y was recovered from x (see
        :mod:`pcbfopt.program.duals`); None when no verdict on optimality was made.
    verdict : str or None — the failed check of an ``inaccurate`` answer, with the figure and
        its scaled tolerance.
    kkt_residual : float or None — the legacy combined figure :func:`kkt_residual`.
    farkas : FarkasCertificate or None — the certificate checked on an answer without a point
        (:func:`pcbfopt.solvers.decide_infeasible`).

    The solver's own output:

    iterations : int or None — the backend's iteration count.
    polished : bool or None — clarabel: whether its polish step ran and gave the answer.
    solver_output : str or None — what the native solver printed (only when non-empty).
    facets : int or None — the halfspaces of the polytope that replaced the balls (a QP-only
        backend on a program with cones).

    The step's:

    program_build_s : float or None — the step program's build time.
    fast_path : bool — made by :class:`pcbfopt.program.fast_path.StepQP`'s native path.
    empty : str or None — the empty constraint of a step program infeasible before solving.
    tight : TightBall or None — privacy "tight": the program's ball ‖p(u) − c‖ ≤ ρ_tight.
    verification : Verification or None — privacy "sampled": the check of u.
    sampled : SampledRows or None — privacy "sampled": the last round's rows.

    The time budget's:

    outcome : Outcome — what a step returned under its time budget (``complete`` without one).
    time_budget_s : float or None — the step's time budget (None: none).
    time_used_s : float — wall time of the whole step (certificates, search, solve), set by
        :func:`pcbfopt.program.solve.solve_step`; ``nan`` for a bare backend solve.
    budget_cut : bool — True when the budget stopped the work before its end.
    """

    status: Status
    x: np.ndarray | None
    u: np.ndarray | None
    mu: float | None
    y: dict | None
    objective: float | None
    backend: str
    backend_status: str
    build_time_s: float
    solve_time_s: float
    primal_residual: float
    dual_residual: float = math.nan
    duality_gap: float = math.nan
    duals_recovered: bool | None = None
    verdict: str | None = None
    kkt_residual: float | None = None
    farkas: FarkasCertificate | None = None
    iterations: int | None = None
    polished: bool | None = None
    solver_output: str | None = None
    facets: int | None = None
    program_build_s: float | None = None
    fast_path: bool = False
    empty: str | None = None
    tight: TightBall | None = None
    verification: Verification | None = None
    sampled: SampledRows | None = None
    outcome: Outcome = Outcome.complete
    time_budget_s: float | None = None
    time_used_s: float = math.nan
    budget_cut: bool = False

    @property
    def ok(self) -> bool:
        """True when ``status`` is optimal."""
        return self.status is Status.optimal

    @classmethod
    def from_backend(
        cls,
        program: Program,
        backend: str,
        raw_status: Status,
        x: Any,
        *,
        backend_status: str = "",
        y: dict | None = None,
        build_time_s: float = 0.0,
        solve_time_s: float = 0.0,
        iterations: int | None = None,
    ) -> Solution:
        """Apply pcbfopt's rules to a backend's raw answer.

        ``raw_status`` is the backend's verdict mapped through its ``STATUS_MAP``. The three
        figures (primal residual, dual residual, duality gap) are computed here at ``(x, y)``
        for every status that keeps x; a backend ``optimal`` stays ``optimal`` only when all
        three pass their tolerances, on ``y`` or on duals recovered from x (see the module),
        else it becomes ``inaccurate``. ``x`` is dropped on ``infeasible``/``error`` or when it
        is not a finite vector. The fast path (:class:`pcbfopt.program.fast_path.StepQP`) builds its
        Solutions here too. ``iterations``: the backend's count, where it gives one.
        """
        status = raw_status if raw_status.__class__ is Status else Status(raw_status)
        xv: np.ndarray | None = None
        if x is not None and status is not Status.infeasible and status is not Status.error:
            if x.__class__ is np.ndarray and x.dtype is _F64 and x.ndim == 1 and x.flags.owndata:
                xv = x  # the common case: a fresh float vector, taken as it is
            else:
                xv = np.asarray(x, dtype=float)
                if xv is x and not xv.flags.owndata:
                    xv = xv.copy()
                if xv.ndim != 1:
                    xv = xv.reshape(-1)
            if xv.shape[0] != program.P.shape[0]:
                xv = None
        recovered = None
        why = None
        dres = gap = math.nan
        if xv is None:
            residual = math.nan
            if status is Status.optimal or status is Status.inaccurate:
                status = Status.error
                backend_status = f"{backend_status} (no finite solution vector returned)".strip()
            y = None
        else:
            xv.setflags(write=False)
            residual, objective, dres, dsc, gap, gsc = program._figures(xv, y)
            if residual == math.inf:
                xv = None
                y = None
                residual = dres = gap = math.nan
                if status is Status.optimal or status is Status.inaccurate:
                    status = Status.error
                    backend_status = f"{backend_status} (non-finite solution vector)".strip()
            elif status is Status.optimal:
                status, y, dres, gap, why, recovered = _verdict(program, xv, y, residual, dres,
                                                                dsc, gap, gsc)
                if why:
                    backend_status = f"{backend_status} ({why})".strip()
                else:
                    why = None

        if xv is None:
            u = mu = objective = None
        else:
            ui = program._u_take
            if ui is None:
                ui = program.u_take
            u = xv if ui.__class__ is slice and ui == slice(0, xv.shape[0]) else xv[ui]
            mi = program._mu_index
            if mi == -1:
                mi = program.mu_index
            mu = None if mi is None else float(xv[mi])
        return cls(
            status=status, x=xv, u=u, mu=mu, y=y, objective=objective, backend=backend,
            backend_status=backend_status if backend_status.__class__ is str
            else str(backend_status),
            build_time_s=float(build_time_s), solve_time_s=float(solve_time_s),
            primal_residual=residual, dual_residual=dres, duality_gap=gap,
            duals_recovered=recovered, verdict=why, iterations=iterations,
        )

    @classmethod
    def failed(
        cls, backend: str, message: str, *, status: Status = Status.error,
        build_time_s: float = 0.0, solve_time_s: float = 0.0, facets: int | None = None,
        empty: str | None = None,
    ) -> Solution:
        """A solution without a point: ``error`` (a backend exception) or ``infeasible``.

        ``facets``: those of the polytope the backend was given; ``empty``: the empty
        constraint of a step program infeasible before solving."""
        return cls(
            status=Status(status), x=None, u=None, mu=None, y=None, objective=None,
            backend=backend, backend_status=message, build_time_s=build_time_s,
            solve_time_s=solve_time_s, primal_residual=float("nan"), facets=facets, empty=empty,
        )

    def verify_kkt(self, program: Program) -> Solution:
        """Record the legacy combined KKT figure :func:`kkt_residual` in
        :attr:`kkt_residual` (a diagnostic, compared with ``KKT_TOL`` nowhere).

        The verdict does not live here: :meth:`from_backend` decides ``optimal`` on the
        three figures for every backend, with or without this call (the registry's ``verify``
        setting only controls this record). Returns ``self`` (updated in place: call it only
        on a Solution you have just made).
        """
        if self.y is None or self.x is None:
            return self
        last = program._last_kkt  # from a backend's kernel: this (x, y)
        program._last_kkt = None
        if last is not None and last[0] is self.x and last[1] is self.y:
            kkt = last[3]
        else:
            kkt = program._check(self.x, self.y)[1]
        self.kkt_residual = kkt
        return self

    def to_dict(self) -> dict:
        """Every field, JSON-ready: arrays as lists, non-finite floats as None, the status as
        its string, the tight ball, the verification, the Farkas certificate and the sampled
        rows as their own dicts."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Status):
                v = v.value
            elif f.name == "farkas" and v is not None:
                v = v.as_dict()
            elif hasattr(v, "to_dict"):
                v = v.to_dict()
            elif f.name == "y" and v is not None:
                v = {k: ([np.asarray(a, dtype=float).tolist() for a in v[k]] if k == "soc"
                         else np.asarray(v[k], dtype=float).tolist()) for k in v}
            out[f.name] = _json(v)
        return out

    def __repr__(self) -> str:
        u = None if self.u is None else np.array2string(self.u, precision=6)
        return (
            f"Solution(status={self.status.value}, u={u}, mu={self.mu}, backend={self.backend!r},"
            f" residual={self.primal_residual:.2g}, dual_residual={self.dual_residual:.2g},"
            f" gap={self.duality_gap:.2g}, solve_time_s={self.solve_time_s:.2g})"
        )
