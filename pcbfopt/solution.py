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

from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .program import Program

__all__ = ["Status", "Solution", "OPTIMAL_TOL", "DUAL_TOL", "kkt_residual"]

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
    try:
        ye, yi, yl, yu, soc = y["eq"], y["ineq"], y["lb"], y["ub"], y["soc"]
        M, h, lbi, ubi, big0 = program._kkt_form()
        w = np.concatenate((yi, yu[ubi], yl[lbi]))
        r = program.P @ x + program.q - yl + yu
        if ye.size:
            r += program.A.T @ ye
        if yi.size:
            r += program.G.T @ yi
        worst = 0.0
        big = big0
        if w.size:
            big = max(big, float(np.abs(w).max()))
            worst = max(-float(w.min()), float(np.abs(w * (h - M @ x)).max()))
        if ye.size:
            big = max(big, float(np.abs(ye).max()))
        for cone, lam in zip(program.cones, soc, strict=True):
            r -= cone.c * lam[0] + cone.F.T @ lam[1:]
            t = float(cone.c @ x) + cone.d
            v = cone.F @ x + cone.g
            big = max(big, float(np.abs(lam).max()))
            worst = max(worst, float(np.sqrt(lam[1:] @ lam[1:])) - lam[0],
                        abs(float(lam[0] * t + lam[1:] @ v)))
        # multipliers of infinite bounds must vanish; both enter r as well
        stray = float(np.abs(yl).sum() + np.abs(yu).sum() - np.abs(yl[lbi]).sum()
                      - np.abs(yu[ubi]).sum())
        worst = max(worst, float(np.abs(r).max()), stray)
        return worst / (big * program.rhs_scale())
    except (KeyError, ValueError, TypeError, IndexError):
        return float("nan")


class Status(StrEnum):
    """pcbfopt's shared status of a solve (a ``str`` enum: ``Status.optimal == "optimal"``)."""

    optimal = "optimal"
    infeasible = "infeasible"
    inaccurate = "inaccurate"
    max_iter = "max_iter"
    error = "error"


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of solving a :class:`~pcbfopt.program.Program` with one backend.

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
        status = Status(raw_status)
        xv: np.ndarray | None = None
        if x is not None and status is not Status.infeasible and status is not Status.error:
            xv = np.asarray(x, dtype=float)
            if xv is x and not xv.flags.owndata:
                xv = xv.copy()
            xv = xv.reshape(-1)
            if xv.shape != (program.nv,):
                xv = None
        if xv is None:
            residual = float("nan")
            if status in (Status.optimal, Status.inaccurate):
                status = Status.error
                backend_status = f"{backend_status} (no finite solution vector returned)".strip()
            y = None
        else:
            residual = program.residual(xv)  # inf when x is not finite
            if residual == float("inf"):
                xv = None
                y = None
                residual = float("nan")
                if status in (Status.optimal, Status.inaccurate):
                    status = Status.error
                    backend_status = f"{backend_status} (non-finite solution vector)".strip()
            elif status is Status.optimal and not residual <= OPTIMAL_TOL * program.rhs_scale():
                status = Status.inaccurate

        if xv is None:
            u = mu = objective = None
        else:
            xv.setflags(write=False)
            u = xv[program.u_index]
            mi = program._cache.get("mu_index", -1)
            if mi == -1:
                mi = program._cache["mu_index"] = program.mu_index
            mu = None if mi is None else float(xv[mi])
            objective = float(0.5 * (xv @ (program.P @ xv)) + program.q @ xv)
        return cls(
            status=status, x=xv, u=u, mu=mu, y=y, objective=objective, backend=backend,
            backend_status=str(backend_status), build_time_s=float(build_time_s),
            solve_time_s=float(solve_time_s), primal_residual=residual,
            info=info if info is not None else {},
        )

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
        kkt = kkt_residual(program, self.x, self.y)
        self.info["kkt_residual"] = kkt
        if kkt > DUAL_TOL:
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
