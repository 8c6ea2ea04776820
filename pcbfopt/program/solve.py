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
from pcbfopt.program.builder import _check_overrides, scenario_settings, step_data
from pcbfopt.program.dispatch import solve_data
from pcbfopt.program.sampled import solve_sampled
from pcbfopt.program.solution import Solution

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = ["solve_data", "solve_step", "step_privacy"]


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
    backend: str | None = None,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    options: dict | None = None,
    solver: Any = None,
    rng: np.random.Generator | None = None,
    **settings: Any,
) -> Solution:
    """Build and solve one step program (method.md §5, §6) in one call.

    Parameters
    ----------
    backend : a name of :func:`pcbfopt.solvers.available` (default ``sc.solver.backend``).
    u_nom, certs : as in :func:`build_step`.
    options : builder overrides (:data:`OVERRIDES`), e.g. ``{"privacy": "tight"}``.
    **settings : the backend's own settings (plus ``facets``), over ``sc.solver.settings``.
    solver : a :class:`pcbfopt.solvers.Solver` made once and reused at every step, instead of
        ``backend`` and ``settings`` (its own settings apply; ``sc.solver`` is not read), or a
        :class:`pcbfopt.program.fast_path.StepQP` (the fast path on precomputed matrices).
        Not with privacy "sampled" (its rounds re-solve with ``backend`` and ``settings``).
    rng : privacy "sampled" only, and needed there: the generator of every draw (rows and
        checks; the scenario's ``[privacy]`` samples, verify_draws, confidence, rounds and
        disturbance apply). Same seed, same answer. The other modes draw nothing and do not
        use it.

    Returns
    -------
    Solution
        ``u`` the control (None when infeasible), ``mu`` in the interpolation family. When a
        constraint is empty on its own (ρ_priv undefined or < 0, no tight ball, ϱ(t_{k+1}) <
        d̄Δt, Δ_r uncertified, empty μ-interval) the status is ``infeasible`` without a backend
        call and ``backend_status`` says why. Privacy "tight": ``info["tight"]`` is the
        :class:`~pcbfopt.pcbf.tight.TightBall` as a dict (the program's ball ‖p(u) − c‖ ≤
        ρ_tight). Privacy "sampled": ``info["verification"]`` the
        :class:`~pcbfopt.pcbf.sampled.Verification` as a dict (``verified``, ``p_hat``,
        ``p_lo``, ``draws``, ``failures``, ``rounds``, ``margin``, …) and ``info["sampled"]``
        the last round's rows.
    """
    privacy = step_privacy(sc, options)
    if privacy == "sampled":
        if rng is None or not isinstance(rng, np.random.Generator):
            raise ParameterError.of(
                "rng", rng, 'a numpy.random.Generator for privacy "sampled" (its draws; e.g. '
                "rng=numpy.random.default_rng(seed))")
        if solver is not None:
            raise ParameterError.of(
                "solver", repr(solver), 'None for privacy "sampled" (its rounds re-solve with '
                "backend= and settings; pass those instead)")
        sol, ver = solve_sampled(z, pred, sc, x, t, rng, u_nom=u_nom, backend=backend,
                                 certs=certs, options=options, **settings)
        sol.info["verification"] = ver.to_dict()
        return sol
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "None or a numpy.random.Generator")
    d = step_data(z, pred, sc, x, t, u_nom, certs=certs, **(options or {}))
    if solver is not None:
        if backend is not None or settings:
            raise ParameterError.of(
                "solver", repr(solver),
                "either solver=Solver(...) or backend + settings, not both")
        sol = solve_data(d, solver=solver)
    else:
        sol = solve_data(d, backend or sc.solver.backend, **scenario_settings(sc, settings))
    if d.tight is not None:
        sol.info["tight"] = d.tight.to_dict()
    return sol
