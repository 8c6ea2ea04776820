"""The step program (method.md §5): one convex program type, its polytope form, its Solution.

Modules: :mod:`~pcbfopt.program.cone` (``Program``, ``SOC``: cone form, checks, ``.npz``),
:mod:`~pcbfopt.program.polytope` (inscribed polytopes of balls), :mod:`~pcbfopt.program.solution`
(``Status``, ``Solution``: pcbfopt's verdict on a backend's answer), :mod:`~pcbfopt.program.builder`
(``step_data``, ``build_step``: from certificates to a Program), :mod:`~pcbfopt.program.fast_path`
(``StepQP``: the per-step fast path), :mod:`~pcbfopt.program.solve` (``solve_step``),
:mod:`~pcbfopt.program.deadline` (``StepDeadline``: a step's time budget and fallback). A
program knows no particular solver; the backends in :mod:`pcbfopt.solvers` know only programs.

Exported here (loaded on first use): :class:`StepDeadline`.
"""

from __future__ import annotations

from typing import Any

from pcbfopt._lazy import load

__all__ = ["StepDeadline"]

_LAZY = {"StepDeadline": "deadline"}


def __getattr__(name: str) -> Any:
    return load(__name__, _LAZY, name)


def __dir__() -> list[str]:
    return sorted(__all__)
