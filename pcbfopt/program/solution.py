"""The one result type of every backend (SPEC §F): ``Status`` and ``Solution``.

pcbfopt does not trust a solver's own verdict of optimality. :meth:`Solution.from_backend`
applies the rules once, for every backend:

- ``optimal`` only when pcbfopt's primal residual (:meth:`Program.residual`, the largest
  constraint violation) is ≤ ``1e-6 · program.rhs_scale()``; a solver-optimal point that fails
  this check becomes ``inaccurate``; where the backend returns duals, ``optimal`` also needs
  pcbfopt's scaled KKT residual (stationarity, dual sign, complementarity) ≤ ``DUAL_TOL`` —
  this catches a feasible point from a wrong active set, which no primal check can;
- on ``infeasible`` (and ``error``) ``x``, ``u`` and ``mu`` are None — never the finite garbage
  some solvers return (OSQP fills 2.1e9);
- a backend exception becomes ``error`` with the exception's message (:meth:`Solution.failed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pcbfopt.program.cone import Program

__all__ = ["Status", "Solution", "OPTIMAL_TOL", "DUAL_TOL", "kkt_residual"]

_ND = np.ndarray
_F64 = np.dtype(np.float64)

OPTIMAL_TOL = 1e-6
"""Relative primal-residual tolerance of ``optimal``: residual ≤ OPTIMAL_TOL · rhs_scale."""

DUAL_TOL = 1e-5
"""Relative KKT tolerance applied when a backend returns duals (see :func:`kkt_residual`)."""


def kkt_residual(program: Program, x: np.ndarray, y: dict) -> float:
    """Largest scaled violation of stationarity, dual sign and complementarity of (x, y).

    Uses the sign convention of :attr:`Solution.y`. Scaled by ``(1 + max|q|, |P|, |y|) ·
    rhs_scale`` so that it is comparable to ``DUAL_TOL``. Infinite bounds carry no multiplier
    (a nonzero one counts as a violation).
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


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of solving a :class:`~pcbfopt.program.cone.Program` with one backend.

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
    info : dict — extra backend data (iterations, the polytope facet count, …).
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
    info: dict = field(default_factory=dict)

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
        info: dict | None = None,
    ) -> Solution:
        """Apply pcbfopt's rules to a backend's raw answer.

        ``raw_status`` is the backend's verdict mapped through its ``STATUS_MAP``. The residual
        is computed here; ``optimal`` is downgraded to ``inaccurate`` when it fails the check,
        and ``x`` is dropped on ``infeasible``/``error`` or when it is not a finite vector.
        """
        status = raw_status if raw_status.__class__ is Status else Status(raw_status)
        xv: np.ndarray | None = None
        if x is not None and status is not Status.infeasible and status is not Status.error:
            if x.__class__ is _ND and x.dtype is _F64 and x.ndim == 1 and x.flags.owndata:
                xv = x  # the common case: a fresh float vector, taken as it is
            else:
                xv = np.asarray(x, dtype=float)
                if xv is x and not xv.flags.owndata:
                    xv = xv.copy()
                if xv.ndim != 1:
                    xv = xv.reshape(-1)
            if xv.shape[0] != program.P.shape[0]:
                xv = None
        if xv is None:
            residual = math.nan
            if status is Status.optimal or status is Status.inaccurate:
                status = Status.error
                backend_status = f"{backend_status} (no finite solution vector returned)".strip()
            y = None
        else:
            xv.setflags(write=False)
            if y is not None and status is Status.optimal:
                # the duals' KKT residual in the same pass (one numba call): verify_kkt, which
                # follows on a fresh Solution, takes it from the program's cache
                residual, kkt = program._check(xv, y)  # inf when x is not finite
                program._cache["last_kkt"] = (xv, y, residual, kkt)
            else:
                residual = program._check(xv, None)[0]  # inf when x is not finite
            if residual == math.inf:
                xv = None
                y = None
                residual = math.nan
                if status is Status.optimal or status is Status.inaccurate:
                    status = Status.error
                    backend_status = f"{backend_status} (non-finite solution vector)".strip()
            elif status is Status.optimal and not residual <= OPTIMAL_TOL:
                # rhs_scale ≥ 1: only a residual above OPTIMAL_TOL (or nan) needs the scale
                if not residual <= OPTIMAL_TOL * program.rhs_scale():
                    status = Status.inaccurate

        if xv is None:
            u = mu = objective = None
        else:
            cache = program._cache
            ui = cache.get("u_slice")
            if ui is None:
                idx = program.u_index
                ui = cache["u_slice"] = (slice(0, idx.size) if np.array_equal(
                    idx, np.arange(idx.size)) else idx)
            u = xv[ui]
            mi = cache.get("mu_index", -1)
            if mi == -1:
                mi = cache["mu_index"] = program.mu_index
            mu = None if mi is None else float(xv[mi])
            last = cache.get("last_objective")  # from the residual check of this very x
            objective = last[1] if last is not None and last[0] is xv else program._objective(xv)
        sol = object.__new__(cls)
        sol.__dict__.update({
            "status": status, "x": xv, "u": u, "mu": mu, "y": y, "objective": objective,
            "backend": backend, "backend_status": backend_status
            if backend_status.__class__ is str else str(backend_status),
            "build_time_s": float(build_time_s), "solve_time_s": float(solve_time_s),
            "primal_residual": residual, "info": info if info is not None else {},
        })
        return sol

    @classmethod
    def failed(
        cls, backend: str, message: str, *, status: Status = Status.error,
        build_time_s: float = 0.0, solve_time_s: float = 0.0, info: dict | None = None,
    ) -> Solution:
        """A solution without a point: ``error`` (a backend exception) or ``infeasible``."""
        return cls(
            status=Status(status), x=None, u=None, mu=None, y=None, objective=None,
            backend=backend, backend_status=message, build_time_s=build_time_s,
            solve_time_s=solve_time_s, primal_residual=float("nan"), info=dict(info or {}),
        )

    def verify_kkt(self, program: Program) -> Solution:
        """Downgrade ``optimal`` to ``inaccurate`` when the returned duals fail the KKT check.

        Applied by the registry (setting ``verify``, default True) to every backend that returns
        duals: a feasible point from a wrong active set passes the primal check but not this one.
        Records ``info["kkt_residual"]``. Returns ``self`` (modified in place: call it only on a
        Solution you have just made).
        """
        if self.status is not Status.optimal or self.y is None or self.x is None:
            return self
        last = program._cache.pop("last_kkt", None)  # from from_backend: this very (x, y)
        if last is not None and last[0] is self.x and last[1] is self.y:
            kkt = last[3]
        else:
            kkt = program._check(self.x, self.y)[1]
        self.info["kkt_residual"] = kkt
        if not kkt <= DUAL_TOL:  # nan (malformed duals) fails too
            object.__setattr__(self, "status", Status.inaccurate)
            object.__setattr__(self, "backend_status",
                               f"{self.backend_status} (KKT residual {kkt:.2g} > {DUAL_TOL:g})")
        return self

    def __repr__(self) -> str:
        u = None if self.u is None else np.array2string(self.u, precision=6)
        return (
            f"Solution(status={self.status.value}, u={u}, mu={self.mu}, backend={self.backend!r},"
            f" residual={self.primal_residual:.2g}, solve_time_s={self.solve_time_s:.2g})"
        )
