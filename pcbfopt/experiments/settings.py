"""The settings of one closed-loop run (method.md §9.1): :class:`SimulationSettings`.

One object for what :func:`pcbfopt.experiments.simulate.simulate` runs — the controller, the
observer and the agent's model of it, the step program's privacy mode, backend and time budget,
the disturbance, the horizon, the seeds, the exact KL's cadence and the time-to-inference
tolerances — so that :func:`~pcbfopt.experiments.montecarlo.run_mc`,
:func:`~pcbfopt.experiments.montecarlo.run_closed_loop_mc` and
:func:`~pcbfopt.experiments.demo.run_demo` pass it on instead of listing its keywords again.
A field left None takes the scenario's value (its ``[simulate]``, ``[privacy]``, ``[solver]``
and ``[agent]`` tables), so that a default is declared once, in the Scenario. Every field is
checked when the object is made (:class:`~pcbfopt.errors.ParameterError` naming it); what
needs the scenario (a horizon shorter than one step) is checked by ``simulate``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.params import (
    CONTROLLERS,
    DISTURBANCES,
    check_choice,
    check_positive,
    check_time_budget,
)

__all__ = ["FALLBACKS", "OBSERVERS", "OBSERVER_MODELS", "PRIVACY_MODES", "SimulationSettings"]

#: Observer presets of a run: the scenario's [observer], the paper's, the robust one.
OBSERVERS = ("scenario", "paper", "robust")
#: The agent's model of the observer.
OBSERVER_MODELS = ("exact", "proxy")
#: What an infeasible step program does.
FALLBACKS = ("track", "max_mu")
#: The step program's privacy constraints (method.md §5, §6).
PRIVACY_MODES = ("certified", "linearised", "tight", "sampled")


def _count(name: str, v: object, lo: int, accepted: str) -> None:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
        raise ParameterError.of(name, v, accepted)


@dataclass(frozen=True)
class SimulationSettings:
    """What one closed-loop run runs (method.md §9.1); None: the scenario's.

    Fields
    ------
    controller : ``"program"`` (the step program of method.md §5, solved every step),
        ``"track"`` (u = u_t, the straight-line or compliant reference), ``"compliant"``
        (u = f_θ*(x_k) = −λ(θ*)(x_k − x*), the agent of the paper's premise) or
        ``"obfuscate"`` (u_b(μ_max), paper Lemma 1 / Remark 3; with ``mu``,
        u_b(min(mu, μ_max))). Default ``sc.simulate.controller``.
    observer : None/"scenario" (the scenario's [observer]), ``"paper"`` (the paper's
        resampling, no remedies) or ``"robust"`` (systematic resampling + jitter 0.1).
    observer_model : the agent's model of the observer, ``"exact"`` or ``"proxy"``
        (default ``sc.simulate.observer_model``).
    privacy : the step program's privacy constraint, ``"certified"``, ``"linearised"``,
        ``"tight"`` or ``"sampled"`` (method.md §5, §6; default ``sc.privacy.privacy``).
    backend : solver backend of the step program (default ``sc.solver.backend``).
    time_budget : seconds each step program may take, a finite number > 0 (default
        ``sc.solver.time_budget``; see :func:`pcbfopt.program.solve.solve_step`).
    disturbance : ``"uniform"``, ``"none"`` or ``"worst"`` (default ``sc.agent.disturbance``).
    fallback : what an infeasible step program does: ``"track"`` or ``"max_mu"`` (default
        ``sc.simulate.fallback``).
    mu : the obfuscating controller's μ cap, in [0, 1] (None: μ_max).
    horizon : seconds, > 0 (default ``sc.horizon`` = t* + 2); K = round(horizon/Δt) steps.
    seed : root seed, an integer ≥ 0 (default ``sc.simulate.seed``).
    proxy_seed : seed of the proxy RBPF (an integer ≥ 0 or a SeedSequence; default the run's
        ``"proxy"`` stream).
    exact_kl_every : measure the exact KL every this many steps and at the last row; 0 =
        never (default ``sc.simulate.exact_kl_every``); ``exact_kl_samples`` its Monte-Carlo
        draws (≥ 2).
    tol_x, tol_r, tol_t : time-to-inference tolerances, > 0 (see
        :func:`pcbfopt.experiments.summary.summarise`; tol_x default r*).
    """

    controller: str | None = None
    observer: str | None = None
    observer_model: str | None = None
    privacy: str | None = None
    backend: str | None = None
    time_budget: float | None = None
    disturbance: str | None = None
    fallback: str | None = None
    mu: float | None = None
    horizon: float | None = None
    seed: int | None = None
    proxy_seed: int | np.random.SeedSequence | None = None
    exact_kl_every: int | None = None
    exact_kl_samples: int = 4000
    tol_x: float | None = None
    tol_r: float | None = None
    tol_t: float | None = None

    def __post_init__(self) -> None:
        for name, choices in (
            ("controller", CONTROLLERS),
            ("observer", OBSERVERS),
            ("observer_model", OBSERVER_MODELS),
            ("privacy", PRIVACY_MODES),
            ("disturbance", DISTURBANCES),
            ("fallback", FALLBACKS),
        ):
            v = getattr(self, name)
            if v is not None:
                check_choice(name, v, choices)
        if self.backend is not None and (not isinstance(self.backend, str) or not self.backend):
            raise ParameterError.of("backend", self.backend, "None or a backend name")
        if self.time_budget is not None:
            object.__setattr__(
                self, "time_budget", check_time_budget("time_budget", self.time_budget)
            )
        if self.mu is not None:
            try:
                mu = float(self.mu)
            except (TypeError, ValueError):
                raise ParameterError.of("mu", self.mu, "a number in [0, 1]") from None
            if not 0.0 <= mu <= 1.0:
                raise ParameterError.of("mu", self.mu, "a number in [0, 1]")
            object.__setattr__(self, "mu", mu)
        if self.horizon is not None:
            object.__setattr__(self, "horizon", check_positive("horizon", self.horizon))
        if self.seed is not None:
            _count("seed", self.seed, 0, "an integer >= 0")
            object.__setattr__(self, "seed", int(self.seed))
        p = self.proxy_seed
        if p is not None and not isinstance(p, np.random.SeedSequence):
            _count("proxy_seed", p, 0, "None, an integer >= 0 or a numpy SeedSequence")
        if self.exact_kl_every is not None:
            _count("exact_kl_every", self.exact_kl_every, 0, "an integer >= 0 (0 = never)")
        _count("exact_kl_samples", self.exact_kl_samples, 2, "an integer >= 2")
        for name in ("tol_x", "tol_r", "tol_t"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, check_positive(name, v))

    def replace(self, **changes: Any) -> SimulationSettings:
        """A copy with some fields changed (checked again)."""
        return dataclasses.replace(self, **changes)

    def require_unset(self, owner: str, *names: str) -> None:
        """Refuse the fields ``owner`` sets itself (a value there would be silently replaced)."""
        for name in names:
            v = getattr(self, name)
            if v is not None:
                raise ParameterError.of(f"settings.{name}", v, f"None: {owner} sets it")
