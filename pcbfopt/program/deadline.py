"""A step under a time budget: what :func:`pcbfopt.program.solve.solve_step` returns when the
budget cuts its work.

The rule: the answer never claims more than was proven when the budget ran out. Privacy
"tight" keeps the last radius whose certificate qualified (the search stops at the deadline,
:func:`pcbfopt.pcbf.tight.tight_ball`); privacy "sampled" keeps an input only once its check has
passed (:func:`pcbfopt.program.sampled.solve_sampled`). When nothing is proven in time the step
returns the stated fallback (:data:`pcbfopt.params.BUDGET_FALLBACKS`), with ``status``
``max_iter`` and :class:`~pcbfopt.program.solution.Outcome` saying which one:

- ``previous``: the previous step's certified input, if it is still feasible for this step's
  envelope ‖x + Δt u − x_q(t_{k+1})‖ ≤ ϱ(t_{k+1}) − d̄Δt and input box (family "free" only;
  otherwise, or without a certified previous step, as ``track``);
- ``track``: the tracking input u_t (p(u_t) = x_q(t_{k+1}), the envelope's centre), projected
  onto the input box;
- ``none``: no input (u None).

Neither fallback is certified for this step; the status and the outcome say so.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.params import BUDGET_FALLBACKS, check_choice, check_time_budget
from pcbfopt.program.builder import StepData
from pcbfopt.program.solution import Outcome, Solution, Status

__all__ = ["Deadline", "StepDeadline", "finish"]

#: Relative slack of the envelope test of a previous input (the QP's own feasibility tolerance).
_ENV_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class Deadline:
    """The clock of one step: ``t0`` its start, ``budget`` its seconds (None: no deadline),
    ``at`` = t0 + budget (a ``time.perf_counter()`` value, None without a budget)."""

    t0: float
    budget: float | None

    @classmethod
    def start(cls, budget: object) -> Deadline:
        """Start the clock now; ``budget`` None or a finite number of seconds > 0."""
        t0 = time.perf_counter()
        b = None if budget is None else check_time_budget("time_budget", budget)
        return cls(t0, b)

    @property
    def at(self) -> float | None:
        return None if self.budget is None else self.t0 + self.budget

    def passed(self) -> bool:
        """True once the budget is spent (never without a budget)."""
        return self.budget is not None and time.perf_counter() >= self.t0 + self.budget


@dataclasses.dataclass(frozen=True)
class StepDeadline:
    """A step's time budget, and what the step returns when it runs out with nothing certified
    (the rule of this module; :func:`pcbfopt.program.solve.solve_step`'s ``deadline``).

    ``seconds``: the budget, a finite number > 0 (None: the scenario's ``[solver]
    time_budget``; None there too: no deadline). ``fallback``: "previous", "track" or "none"
    (None: the scenario's ``[solver] budget_fallback``). ``previous``: the previous step's
    Solution, for the fallback "previous" (its input, when it was certified there and is still
    feasible here). Checked when made (:class:`~pcbfopt.errors.ParameterError` naming the
    field).
    """

    seconds: float | None = None
    fallback: str | None = None
    previous: Solution | None = None

    def __post_init__(self) -> None:
        if self.seconds is not None:
            object.__setattr__(self, "seconds", check_time_budget("seconds", self.seconds))
        if self.fallback is not None:
            check_choice("fallback", self.fallback, BUDGET_FALLBACKS)
        if self.previous is not None and not isinstance(self.previous, Solution):
            raise ParameterError.of("previous", type(self.previous).__name__,
                                    "None or the Solution of the previous step")


def _previous_input(d: StepData, previous: Solution | None) -> np.ndarray | None:
    """The previous step's input when it was certified there and is feasible here, else None."""
    if previous is None:
        return None
    if not isinstance(previous, Solution):
        raise ParameterError.of("previous", type(previous).__name__,
                                "None or the Solution of the previous step")
    if (previous.u is None or previous.status is not Status.optimal
            or previous.outcome not in (Outcome.complete, Outcome.partial)
            or d.family != "free"):
        return None
    u = np.asarray(previous.u, dtype=np.float64).reshape(-1)
    if u.shape != (d.n,) or not np.all(np.isfinite(u)):
        return None
    dist = float(np.linalg.norm(d.x + d.dt * u - d.xq))
    if not dist <= d.env_r + _ENV_TOL * (1.0 + abs(d.env_r)):
        return None
    if d.u_max is not None and not float(np.max(np.abs(u))) <= d.u_max * (1.0 + _ENV_TOL):
        return None
    return u.copy()


def fallback(d: StepData, policy: str, previous: Solution | None, backend: str,
             why: str) -> Solution:
    """The fallback Solution of ``policy`` (module docstring); ``why`` what ran out."""
    check_choice("budget_fallback", policy, BUDGET_FALLBACKS)
    u = _previous_input(d, previous) if policy == "previous" else None
    if u is not None:
        outcome, what = Outcome.previous, "the previous step's certified input"
    elif policy == "none":
        return dataclasses.replace(
            Solution.failed(backend, f"{why}; fallback: no input (nothing certified)",
                            status=Status.max_iter), outcome=Outcome.none)
    else:
        u = np.array(d.ut, dtype=np.float64)
        if d.u_max is not None:
            u = np.clip(u, -d.u_max, d.u_max)
        outcome, what = Outcome.track, "the tracking input"
    u.setflags(write=False)
    return Solution(
        status=Status.max_iter, x=u, u=u, mu=0.0 if d.family == "interpolation" else None,
        y=None, objective=None, backend=backend,
        backend_status=f"{why}; fallback: {what} (not certified for this step)",
        build_time_s=0.0, solve_time_s=0.0, primal_residual=math.nan, outcome=outcome)


def finish(sol: Solution, d: StepData, clock: Deadline, *, cut: bool, certified: bool,
           policy: str, previous: Solution | None) -> Solution:
    """The step's Solution with its time fields: ``sol`` itself when the work was not cut
    (``complete``) or was cut with a certified answer (``partial``), else the fallback."""
    if cut and not certified:
        # what was done in time (the tight ball, the unverified check) stays
        work: dict[str, Any] = {"tight": sol.tight, "verification": sol.verification,
                                "sampled": sol.sampled}
        sol = fallback(d, policy, previous, sol.backend,
                       f"time budget {clock.budget:.3g} s spent before a certified answer")
        sol = dataclasses.replace(sol, **work)
        outcome = sol.outcome
    else:
        outcome = Outcome.partial if cut else Outcome.complete
    return dataclasses.replace(sol, outcome=outcome, time_budget_s=clock.budget,
                               time_used_s=time.perf_counter() - clock.t0, budget_cut=cut)
