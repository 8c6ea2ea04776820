"""One :class:`~pcbfopt.program.builder.StepData` to one Solution: :func:`solve_data`
(method.md §5).

The builder's program (:func:`~pcbfopt.program.builder.program_from_data`) handed to a backend of
:mod:`pcbfopt.solvers`, or the StepData itself to a
:class:`~pcbfopt.program.builder.StepSolver` (the per-step fast path
:class:`~pcbfopt.program.fast_path.StepQP`). Its own module, below
:mod:`pcbfopt.program.solve`, :mod:`pcbfopt.program.fast_path` and
:mod:`pcbfopt.program.sampled`, which all call it: ``solve_step`` dispatches privacy "sampled"
to ``solve_sampled``, which solves each round here, so neither imports the other's module in a
cycle. ``pcbfopt.program.solve.solve_data`` is the same function.
"""

from __future__ import annotations

import time
from typing import Any

from pcbfopt.errors import ParameterError
from pcbfopt.program.builder import StepData, StepSolver, empty_solution, program_from_data
from pcbfopt.program.solution import Solution

__all__ = ["solve_data"]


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
    sol.program_build_s = t_build  # the Solution is ours until returned
    return sol
