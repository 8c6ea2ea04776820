"""Solve one step program in one call: :func:`solve_step` (SPEC §A, §F).

``solve_step`` = :func:`~pcbfopt.program.builder.step_data` (certificates → StepData) →
:func:`~pcbfopt.program.builder.program_from_data` (the cone-form Program) → a backend of
:mod:`pcbfopt.solvers` (or the per-step fast path :class:`~pcbfopt.program.fast_path.StepQP`) →
:class:`~pcbfopt.program.solution.Solution`.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.program.solution import Solution

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

from pcbfopt.program.builder import (
    StepData,
    StepSolver,
    empty_solution,
    program_from_data,
    scenario_settings,
    step_data,
)

__all__ = ["solve_data", "solve_step"]

def solve_data(
    d: StepData, backend: str | None = None, *, solver: Any = None, **settings: Any
) -> Solution:
    """Build the program of ``d`` and solve it with ``backend`` (settings passed through).

    ``solver`` (a :class:`pcbfopt.solvers.Solver`, instead of ``backend`` and ``settings``)
    reuses a backend resolved once; a :class:`pcbfopt.program.fast_path.StepQP` solves ``d`` on its
    precomputed matrices (the per-step fast path, same Solution). A program with an empty
    constraint (:meth:`StepData.empty_reason`) is reported infeasible without calling the
    backend (the backend name and settings are still validated).
    """
    from pcbfopt import solvers

    if solver is not None:
        if not isinstance(solver, solvers.Solver):
            # the per-step fast path (pcbfopt.program.fast_path.StepQP is a StepSolver)
            if not isinstance(solver, StepSolver):
                raise ParameterError.of(
                    "solver", type(solver).__name__,
                    "a pcbfopt.solvers.Solver or a StepQP (or pass backend=<name>)")
            if backend is not None or settings:
                raise ParameterError.of(
                    "solver", repr(solver),
                    "either solver=StepQP(...) or backend + settings, not both")
            return solver.solve(d)
        if backend is not None or settings:
            raise ParameterError.of(
                "solver", repr(solver),
                "either solver=Solver(...) or backend + settings, not both")
        name = solver.backend
    elif backend is None:
        raise ParameterError.of("backend", None, "a backend name or solver=Solver(...)")
    else:
        name = backend
    t0 = time.perf_counter()
    why = d.empty_reason()
    if why is not None:
        if solver is None:
            solvers.validate(backend, settings)
        return empty_solution(name, why, time.perf_counter() - t0)
    prog = program_from_data(d)
    t_build = time.perf_counter() - t0
    if solver is None:
        solver = solvers.Solver(backend, **settings)
    sol = solver.solve(prog)
    sol.info["program_build_s"] = t_build  # the Solution is ours until returned
    return sol


def solve_step(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    backend: str | None = None,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    options: dict | None = None,
    solver: Any = None,
    **settings: Any,
) -> Solution:
    """Build and solve one step program (SPEC §F) in one call.

    Parameters
    ----------
    backend : a name of :func:`pcbfopt.solvers.available` (default ``sc.solver.backend``).
    u_nom, certs : as in :func:`build_step`.
    options : builder overrides (:data:`OVERRIDES`), e.g. ``{"privacy": "certified"}``.
    **settings : the backend's own settings (plus ``facets``), over ``sc.solver.settings``.
    solver : a :class:`pcbfopt.solvers.Solver` made once and reused at every step, instead of
        ``backend`` and ``settings`` (its own settings apply; ``sc.solver`` is not read), or a
        :class:`pcbfopt.program.fast_path.StepQP` (the fast path on precomputed matrices).

    Returns
    -------
    Solution
        ``u`` the control (None when infeasible), ``mu`` in the interpolation family. When a
        constraint is empty on its own (ρ_priv undefined or < 0, ϱ(t_{k+1}) < d̄Δt, Δ_r
        uncertified, empty μ-interval) the status is ``infeasible`` without a backend call and
        ``backend_status`` says why.
    """
    if solver is not None:
        if backend is not None or settings:
            raise ParameterError.of(
                "solver", repr(solver),
                "either solver=Solver(...) or backend + settings, not both")
        d = step_data(z, pred, sc, x, t, u_nom, certs=certs, **(options or {}))
        return solve_data(d, solver=solver)
    d = step_data(z, pred, sc, x, t, u_nom, certs=certs, **(options or {}))
    return solve_data(d, backend or sc.solver.backend, **scenario_settings(sc, settings))

