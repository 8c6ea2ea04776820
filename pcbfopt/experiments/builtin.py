"""The built-in run: the states of the scenario's seeded tracking run, and its step at t*/2.

What ``pcbfopt feasibility`` and ``pcbfopt map`` run on when no belief file is given
(method.md §10.1 defaults): :func:`simulated_states` (every state of the run,
for a map along it) and
:func:`builtin_step` (one step of it, at :func:`builtin_time`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["BUILTIN_TIME_FRACTION", "builtin_3d", "builtin_step", "builtin_time",
           "describe_builtin", "simulated_states"]


def builtin_3d(**tables: dict) -> Scenario:
    """The built-in scenario in 3-D: n = 3, x0 = (−4, −3, −2), goal (6, 4, 2), every other key
    the default (Δ = obs_std² I in 3-D); ``tables`` overrides as in ``Scenario.from_dict``
    (e.g. ``observer={"N": 500}``). The 3-D case of ``pcbfopt mc --dim 3`` and the benchmarks.
    """
    from pcbfopt.scenario import Scenario

    data: dict = {"domain": {"n": 3}, "agent": {"x0": [-4.0, -3.0, -2.0]},
                  "task": {"goal": [6.0, 4.0, 2.0]}}
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise ParameterError.of(name, table, "a table (dict) of scenario keys")
        data[name] = {**data.get(name, {}), **table}
    return Scenario.from_dict(data)

def simulated_states(
    sc: Scenario, *, seed: int = 0, controller: str = "track", every: int = 1,
    horizon: float | None = None, observer: str | None = None,
) -> list[tuple]:
    """States (z_k, pred_k, x_k, t_k) along one closed-loop run
    (:func:`pcbfopt.experiments.simulate.simulate`).

    Every ``every``-th step of a run with ``controller`` (default ``"track"``: u = u_t, the agent
    of the paper's §6 discussion); pred_k = predict(z_k) with a seeded generator.
    """
    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.observer.filter import predict

    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ParameterError.of("every", every, "an integer >= 1")
    H = sc.horizon if horizon is None else horizon
    times = [k * sc.dt for k in range(0, int(round(H / sc.dt)), every)]
    res = simulate(sc, SimulationSettings(controller=controller, seed=seed, observer=observer,
                                          horizon=H), snapshot_times=times)
    X = res.vector("x")
    rng = np.random.default_rng(seed)
    out = []
    for tk, z in res.snapshots:
        k = int(round(tk / sc.dt))
        out.append((z, predict(z, res.scenario, rng), X[k].copy(), float(tk)))
    return out


#: The built-in step's time, as a fraction of the deadline t*: ``pcbfopt feasibility`` and
#: ``pcbfopt map --time`` without a belief file analyse the tracking run's belief at
#: t_k = round(0.5 t* / Δt) Δt (5 s in the default scenario: the observer has seen half the
#: approach, its belief is neither the prior nor collapsed onto the goal, and the step's
#: program is decided by the certificates rather than by the deadline).
BUILTIN_TIME_FRACTION = 0.5


def builtin_time(sc: Scenario) -> float:
    """The built-in step's time t_k = round(:data:`BUILTIN_TIME_FRACTION` t* / Δt) Δt."""
    return round(BUILTIN_TIME_FRACTION * sc.task.t / sc.dt) * sc.dt


def builtin_step(
    sc: Scenario, *, t: float | None = None, seed: int | None = None
) -> tuple[Belief, Prediction, np.ndarray, float, dict]:
    """One step of the seeded tracking run: (z_k, pred_k, x_k, t_k, description).

    The run is :func:`pcbfopt.experiments.simulate.simulate` with ``controller="track"`` (u = u_t,
    the
    agent of the paper's §6 discussion), seed ``seed`` (default ``sc.simulate.seed``) and the
    scenario's horizon — the run :func:`simulated_states` walks, whose states ``pcbfopt map``
    maps. z_k is the observer's belief at step k = round(t / Δt) (t default
    :func:`builtin_time`), x_k the agent's position there, and pred_k = predict(z_k) with
    ``numpy.random.default_rng(seed)`` — what ``pcbfopt feasibility --belief`` does with a saved
    belief, so saving z_k and passing it back gives the same report. The description (a dict:
    run, seed, N, t, x, horizon) is what the commands print and store as ``ran_on``.
    """
    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.observer.filter import predict

    seed = sc.simulate.seed if seed is None else seed
    t = builtin_time(sc) if t is None else t
    H = sc.horizon
    K = int(round(H / sc.dt))
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise ParameterError.of("--time", t, f"a time in [0, {H:g}) s on the built-in run")
    k = int(round(t / sc.dt))
    if not 0 <= k < K:
        raise ParameterError.of("--time", t, f"a time in [0, {H:g}) s on the built-in run")
    tk = k * sc.dt
    res = simulate(sc, SimulationSettings(controller="track", seed=seed, horizon=H),
                   snapshot_times=(tk,))
    (_, z), = res.snapshots
    x = res.vector("x")[k].copy()
    pred = predict(z, res.scenario, np.random.default_rng(seed))
    info = {"run": "tracking run (controller 'track') of the scenario", "seed": int(seed),
            "N": int(z.N), "t": float(tk), "x": [float(v) for v in x], "horizon": float(H)}
    return z, pred, x, float(tk), info


def describe_builtin(info: dict, scenario: str | None) -> str:
    """One line saying what a command without a belief file ran on (printed on stderr)."""
    where = "the built-in scenario" if scenario is None else f"scenario {scenario!r}"
    if "t" in info:
        x = ", ".join(f"{v:.3g}" for v in info["x"])
        return (f"no --belief: ran on {where}, its seeded tracking run (seed {info['seed']}, "
                f"N = {info['N']}), the observer's belief at t_k = {info['t']:g} s, "
                f"x_k = ({x})")
    return (f"no --belief: ran on {where}, the {info['steps']} steps of its seeded tracking "
            f"run (seed {info['seed']}, N = {info['N']}, horizon {info['horizon']:g} s)")

