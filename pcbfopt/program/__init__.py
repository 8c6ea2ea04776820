"""The step program (method.md §5): one convex program type, its polytope form, its Solution.

Modules: :mod:`~pcbfopt.program.cone` (``Program``, ``SOC``: cone form, checks, ``.npz``),
:mod:`~pcbfopt.program.polytope` (inscribed polytopes of balls), :mod:`~pcbfopt.program.solution`
(``Status``, ``Solution``: pcbfopt's verdict on a backend's answer), :mod:`~pcbfopt.program.builder`
(``step_data``, ``build_step``: from certificates to a Program), :mod:`~pcbfopt.program.fast_path`
(``StepQP``: the per-step fast path), :mod:`~pcbfopt.program.solve` (``solve_step``). A program
knows no particular solver; the backends in :mod:`pcbfopt.solvers` know only programs.
"""
