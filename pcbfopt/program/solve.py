"""Solve one step program in one call: :func:`solve_step` (method.md §1, §5, §6).

``solve_step`` = :func:`~pcbfopt.program.builder.step_data` (certificates → StepData) →
:func:`~pcbfopt.program.builder.program_from_data` (the cone-form Program) → a backend of
:mod:`pcbfopt.solvers` (or the per-step fast path :class:`~pcbfopt.program.fast_path.StepQP`) →
:class:`~pcbfopt.program.solution.Solution`; :func:`~pcbfopt.program.dispatch.solve_data` does
the last two (importable from here too). Privacy ``"sampled"`` goes to
:func:`pcbfopt.program.sampled.solve_sampled` (draws, solve, check, bounded re-solves).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.program.builder import StepData, _check_overrides, scenario_settings, step_data
from pcbfopt.program.deadline import Deadline, StepDeadline, finish
from pcbfopt.program.dispatch import solve_data
from pcbfopt.program.sampled import solve_sampled
from pcbfopt.program.solution import Solution, Status

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = ["solve_data", "solve_step", "solve_with_data", "step_privacy"]


def step_privacy(sc: Scenario, options: dict | None) -> str:
    """The privacy mode of a step: ``options["privacy"]`` if given, else the scenario's."""
    opts = options or {}
    if not isinstance(opts, dict):
        raise ParameterError.of("options", opts, "a dict of builder options (or None)")
    _check_overrides(opts)
    return opts.get("privacy") or sc.privacy.privacy


def solve_step(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    options: dict | None = None,
    solver: Any = None,
    rng: np.random.Generator | None = None,
    deadline: StepDeadline | None = None,
) -> Solution:
    """Build and solve one step program (method.md §5, §6) in one call.

    Parameters
    ----------
    u_nom, certs : as in :func:`build_step`.
    options : builder overrides (:data:`OVERRIDES`), e.g. ``{"privacy": "tight"}``.
    solver : what solves the program: None (the scenario's ``[solver] backend``, with its
        ``settings`` and ``facets``), a backend name of :func:`pcbfopt.solvers.available` (with
        the scenario's settings), a :class:`pcbfopt.solvers.Solver` made once with its own
        settings and reused at every step (``sc.solver`` is not read), or a
        :class:`pcbfopt.program.fast_path.StepQP` (the fast path on precomputed matrices).
        Privacy "sampled" takes a name or None only (its rounds re-solve with that backend and
        the scenario's settings).
    rng : privacy "sampled" only, and needed there: the generator of every draw (rows and
        checks; the scenario's ``[privacy]`` samples, verify_draws, confidence, rounds and
        disturbance apply). Same seed, same answer. The other modes draw nothing and do not
        use it.
    deadline : the step's time budget and fallback
        (:class:`~pcbfopt.program.deadline.StepDeadline`; None: the scenario's ``[solver]
        time_budget`` and ``budget_fallback``, no previous step). With a budget the step
        returns the best answer certified when it runs out — privacy "tight": the last radius
        proven (``outcome`` partial); "sampled": an input whose check passed — or, with
        nothing certified, the fallback (``status`` max_iter, ``outcome`` previous / track /
        none; see :mod:`pcbfopt.program.deadline`). What still runs after the deadline: the
        branch and bound's batch of cells in flight, one QP, the certificates' own pass (not
        cut: a budget below it always gives the fallback).

    Returns
    -------
    Solution
        ``u`` the control (None when infeasible), ``mu`` in the interpolation family. When a
        constraint is empty on its own (ρ_priv undefined or < 0, no tight ball, ϱ(t_{k+1}) <
        d̄Δt, Δ_r uncertified, empty μ-interval) the status is ``infeasible`` without a backend
        call and ``backend_status`` says why. Privacy "tight": ``tight`` is the
        :class:`~pcbfopt.pcbf.tight.TightBall` (the program's ball ‖p(u) − c‖ ≤
        ρ_tight). Privacy "sampled": ``verification`` the
        :class:`~pcbfopt.pcbf.sampled.Verification` (``verified``, ``p_hat``,
        ``p_lo``, ``draws``, ``failures``, ``rounds``, ``margin``, …) and ``sampled``
        the last round's rows (:class:`~pcbfopt.program.solution.SampledRows`). Always:
        ``time_used_s`` (the whole call), ``time_budget_s``, ``budget_cut`` and ``outcome``.
    """
    return solve_with_data(z, pred, sc, x, t, u_nom, certs=certs, options=options,
                           solver=solver, rng=rng, deadline=deadline)[0]


def solve_with_data(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    options: dict | None = None,
    solver: Any = None,
    rng: np.random.Generator | None = None,
    deadline: StepDeadline | None = None,
) -> tuple[Solution, StepData]:
    """:func:`solve_step` and the step's :class:`~pcbfopt.program.builder.StepData` (what
    ``pcbfopt step`` reports beside the Solution)."""
    if deadline is None:
        deadline = StepDeadline()
    elif not isinstance(deadline, StepDeadline):
        raise ParameterError.of("deadline", type(deadline).__name__,
                                "None or a StepDeadline (pcbfopt.program.StepDeadline(…))")
    clock = Deadline.start(sc.solver.time_budget if deadline.seconds is None
                           else deadline.seconds)
    policy = sc.solver.budget_fallback if deadline.fallback is None else deadline.fallback
    previous = deadline.previous
    backend: str | None = None
    if isinstance(solver, str):
        if not solver:
            raise ParameterError.of("solver", solver, "a backend name, a Solver or a StepQP")
        backend, solver = solver, None
    privacy = step_privacy(sc, options)
    if privacy == "sampled":
        if rng is None or not isinstance(rng, np.random.Generator):
            raise ParameterError.of(
                "rng", rng, 'a numpy.random.Generator for privacy "sampled" (its draws; e.g. '
                "rng=numpy.random.default_rng(seed))")
        if solver is not None:
            raise ParameterError.of(
                "solver", repr(solver), 'None or a backend name for privacy "sampled" (its '
                "rounds re-solve with that backend and the scenario's settings)")
        opts = dict(options or {})
        opts["privacy"] = "sampled"
        d = step_data(z, pred, sc, x, t, u_nom, certs=certs, **opts)
        sol, ver = solve_sampled(d, rng, backend=backend, deadline=clock.at)
        sol.verification = ver
        return finish(sol, d, clock, cut=sol.budget_cut, certified=ver.verified,
                      policy=policy, previous=previous), d
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "None or a numpy.random.Generator")
    d = step_data(z, pred, sc, x, t, u_nom, certs=certs, deadline=clock.at, **(options or {}))
    tb = d.tight
    tight_cut = tb is not None and tb.cut
    # nothing proven in time: the certificates outlasted the budget, or the tight search did
    # not prove radius 0 (a radius it did prove is solved for: one QP)
    if (tb is not None and tight_cut and tb.radius is None) or (tb is None and clock.passed()):
        empty = Solution.failed(backend or sc.solver.backend, "not solved",
                                status=Status.max_iter)
        if d.tight is not None:
            empty.tight = d.tight
        return finish(empty, d, clock, cut=True, certified=False, policy=policy,
                      previous=previous), d
    if solver is not None:
        sol = solve_data(d, solver=solver)
    else:
        sol = solve_data(d, backend or sc.solver.backend, **scenario_settings(sc, {}))
    if d.tight is not None:
        sol.tight = d.tight
    certified = sol.ok and (d.tight is None or d.tight.radius is not None)
    return finish(sol, d, clock, cut=tight_cut, certified=certified, policy=policy,
                  previous=previous), d
