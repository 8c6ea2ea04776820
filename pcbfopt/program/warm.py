"""Load what a control loop's steps need before the loop starts: :func:`warm`.

The compiled kernels (:mod:`pcbfopt._compiled`) are compiled on a process's first call, or
loaded from numba's on-disk cache, which still takes seconds per process (one kernel after
another, as each is first called). A step whose first call pays that blows any time budget.
``warm(sc)`` pays it up front: it runs the observer's step and one step program of each privacy
mode asked for on a small belief of the scenario's shape (the kernels are specialised by type
and dimension, not by N), then once more at the scenario's own N, each step under a time budget
of :data:`_FULL_BUDGET` (large batches take the kernels' parallel paths, whose threads start on
first use), so that the loop's first step runs at its steady speed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.params import check_choice

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["warm"]

_PRIVACY = ("linearised", "certified", "tight", "sampled")
#: Particles of the warming belief: enough for every branch of the kernels (resampling, a
#: branch and bound with a few cells), few enough to cost nothing beside the loading.
_N = 64
#: Seconds each mode's step may take in the pass at the scenario's N (the kernels load at the
#: first call: the rest of the search is not needed).
_FULL_BUDGET = 1.0


def warm(sc: Scenario, privacy: Sequence[str] | None = None, *,
         seed: int = 0) -> dict[str, float]:
    """Compile or load the kernels the steps of ``sc`` use (module docstring).

    Parameters
    ----------
    sc : the scenario of the loop (its n, observer scheme, bound kind and backend).
    privacy : the privacy modes to warm (default: the scenario's ``privacy.privacy``); any of
        "linearised", "certified", "tight", "sampled".
    seed : the seed of the warming belief's draws (nothing of it is kept).

    Returns
    -------
    dict
        Seconds spent per part: ``"observer"`` (predict, update, resample), each mode, and
        ``"full_N"`` (the pass at the scenario's N).
    """
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import predict, resample, update
    from pcbfopt.program.deadline import StepDeadline
    from pcbfopt.program.solve import solve_step
    from pcbfopt.scenario import Scenario

    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario")
    if privacy is None:
        privacy = (sc.privacy.privacy,)
    if isinstance(privacy, str) or not all(isinstance(m, str) for m in privacy):
        raise ParameterError.of("privacy", privacy, "a list of privacy modes, e.g. ['tight']")
    for m in privacy:
        check_choice("privacy", m, _PRIVACY)
    rng = np.random.default_rng(seed)

    def belief(s: Scenario):
        x = np.asarray(s.agent.x0, dtype=np.float64)
        z = Belief.initial(s, x, rng)
        for _ in range(3):  # a few steps: the weights spread, the resampling triggers
            pred = predict(z, s, rng)
            y = x + s.dt * (s.reference(s.dt) - x) + 0.05 * rng.standard_normal(s.n)
            z = resample(update(z, pred, y, s), s, rng, y=y)
        return z, predict(z, s, rng), x

    small = sc.with_(observer={"N": _N, "N0": _N // 2})
    small = small.replace(solver=dataclasses.replace(small.solver, time_budget=None))
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    z, pred, x = belief(small)
    out["observer"] = time.perf_counter() - t0
    for m in dict.fromkeys(privacy):
        t1 = time.perf_counter()
        solve_step(z, pred, small, x, small.dt, options={"privacy": m},
                   rng=np.random.default_rng(seed) if m == "sampled" else None)
        out[m] = time.perf_counter() - t1
    t1 = time.perf_counter()
    if sc.observer.N > _N:
        z, pred, x = belief(sc)
        for m in dict.fromkeys(privacy):
            solve_step(z, pred, sc, x, sc.dt, options={"privacy": m},
                       deadline=StepDeadline(seconds=_FULL_BUDGET),
                       rng=np.random.default_rng(seed) if m == "sampled" else None)
    out["full_N"] = time.perf_counter() - t1
    return out
