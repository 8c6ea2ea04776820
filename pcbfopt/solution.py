"""The one result type of every backend (SPEC §F): ``Status`` and ``Solution``.

pcbfopt does not trust a solver's own verdict of optimality. :meth:`Solution.from_backend`
applies the rules once, for every backend:

- ``optimal`` only when pcbfopt's primal residual (:meth:`Program.residual`, the largest
  constraint violation) is ≤ ``1e-6 · program.rhs_scale()``; a solver-optimal point that fails
  this check becomes ``inaccurate``;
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

__all__ = ["Status", "Solution", "OPTIMAL_TOL"]

OPTIMAL_TOL = 1e-6
"""Relative primal-residual tolerance of ``optimal``: residual ≤ OPTIMAL_TOL · rhs_scale."""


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
        if x is not None and status not in (Status.infeasible, Status.error):
            xv = np.array(x, dtype=float).reshape(-1)
            if xv.shape != (program.nv,) or not np.isfinite(xv).all():
                xv = None
        if xv is None:
            residual = float("nan")
            if status in (Status.optimal, Status.inaccurate):
                status = Status.error
                backend_status = f"{backend_status} (no finite solution vector returned)".strip()
            y = None
        else:
            residual = program.residual(xv)
            if status is Status.optimal and not residual <= OPTIMAL_TOL * program.rhs_scale():
                status = Status.inaccurate
        if xv is None:
            u = mu = objective = None
        else:
            xv.setflags(write=False)
            u = xv[program.u_index]
            mi = program.mu_index
            mu = None if mi is None else float(xv[mi])
            objective = program.objective(xv)
        return cls(
            status=status, x=xv, u=u, mu=mu, y=y, objective=objective, backend=backend,
            backend_status=str(backend_status), build_time_s=float(build_time_s),
            solve_time_s=float(solve_time_s), primal_residual=residual, info=dict(info or {}),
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

    def __repr__(self) -> str:
        u = None if self.u is None else np.array2string(self.u, precision=6)
        return (
            f"Solution(status={self.status.value}, u={u}, mu={self.mu}, backend={self.backend!r},"
            f" residual={self.primal_residual:.2g}, solve_time_s={self.solve_time_s:.2g})"
        )
