"""The background compile of a first run: ``python -m pcbfopt.experiments.prepare``.

Started by :func:`pcbfopt._compiled.prepare` (its own session, ``PCBFOPT_KERNELS=compile``,
nice 10) when numba's cache does not hold the kernels yet. Holding
:func:`pcbfopt._compiled.lock_path`, it runs, for each group of :data:`pcbfopt._compiled.GROUPS`
in turn, a small workload that calls every kernel of the group with the argument types a script,
the demo and the CLI use (the built-in scenario in 2-D and in 3-D, both observers), so that numba
compiles them into its cache; then it leaves the group's marker
(:func:`pcbfopt._compiled.mark_ready`), from which moment the processes that are running on the
numpy paths load that group from the cache.
Results are discarded.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import numpy as np

from pcbfopt import _compiled
from pcbfopt.experiments.builtin import builtin_3d
from pcbfopt.experiments.settings import SimulationSettings
from pcbfopt.scenario import Scenario

__all__ = ["WORKLOADS", "main"]

_OBSERVERS = ("paper", "robust")


def _short(sc: Scenario, controller: str, observer: str) -> SimulationSettings:
    """A 3-step run that measures the exact KL at every step (64 draws)."""
    return SimulationSettings(controller=controller, seed=0, observer=observer,
                              horizon=3 * sc.dt, exact_kl_every=1, exact_kl_samples=64)


def _script_step(sc: Scenario) -> tuple:
    """The quick start's calls on a 3-step belief: (z, pred, x, t, u)."""
    from pcbfopt.leakage.bounds import exact_kl, lower_bound, upper_bound
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import predict, step
    from pcbfopt.pcbf.step import certificates
    from pcbfopt.program.solve import solve_step

    rng = np.random.default_rng(0)
    z = Belief.initial(sc, sc.agent.x0, rng)
    x = sc.agent.x0
    for k in range(1, 4):
        x = sc.reference(k * sc.dt)
        z = step(z, x + rng.multivariate_normal(np.zeros(sc.n), sc.Delta), sc, rng)
    for kind in ("paper", "joint", "sound"):
        lower_bound(z, sc, kind=kind)
    upper_bound(z, sc)
    exact_kl(z, sc, samples=20000, rng=rng)
    t = 3 * sc.dt
    pred = predict(z, sc, rng)
    certificates(z, pred, sc, x=x, t=t)
    sol = solve_step(z, pred, sc, x=x, t=t)
    u = sol.u if sol.u is not None else np.zeros(sc.n)
    return z, pred, x, t, u


def _qp_duals() -> None:
    """A QP backend's signed multipliers made into pcbfopt's duals (``kkt.signed_qp``, which no
    step program reaches): a small inequality QP on DAQP, when it is installed. Without it a
    user's first ``pcbfopt bench run`` on QP files compiled it in the foreground (~5 s)."""
    import importlib.util

    if importlib.util.find_spec("daqp") is None:
        return
    from pcbfopt.program.cone import Program
    from pcbfopt.solvers import solve

    G = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]])
    solve(Program(np.array([[4.0, 1.0], [1.0, 2.0]]), np.ones(2), G=G,
                  h=np.array([0.0, 0.0, 1.0])), "daqp")


def _step_group(sc: Scenario) -> None:
    """The observer, the certificates, the step program's checks, clarabel's polish: the quick
    start's calls and 3-step runs of the tracking and privacy agents against both observers;
    a QP backend's duals (:func:`_qp_duals`)."""
    from pcbfopt.experiments.simulate import simulate

    _qp_duals()
    _script_step(sc)
    _script_step(sc.with_(observer={"resampling": "systematic"}))
    for o in _OBSERVERS:
        simulate(sc, _short(sc, "track", o))
        simulate(sc.with_(privacy={"objective": "privacy"}), _short(sc, "program", o))


def _sampled_group(sc: Scenario) -> None:
    """The sampled mode's draws: a sampled step, and 3-step runs of the verified agent."""
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.program.solve import solve_step

    for scs in (sc, sc.with_(observer={"resampling": "systematic"})):
        z, pred, x, t, _ = _script_step(scs)
        solve_step(z, pred, scs, x=x, t=t, options={"privacy": "sampled"},
                   rng=np.random.default_rng(0))
    ver = sc.with_(privacy={"objective": "privacy", "privacy": "sampled"})
    for o in _OBSERVERS:
        simulate(ver, _short(sc, "program", o))
    _tail_passes(sc)


def _tail_passes(sc: Scenario) -> None:
    """The copies' tails of a check's bounded draws (reached only where a draw's mean and
    variance do not clear the level): the table and the levels, for every kind."""
    from pcbfopt._compiled import sampled as nbk
    from pcbfopt.experiments.simulate import robust_observer
    from pcbfopt.pcbf.jitter_tail import copies_tail_deviation

    scr = robust_observer(sc)
    z = _script_step(scr)[0]
    src = np.arange(z.N, dtype=np.int64)[None, :]
    for kind, R in (("sound", 4), ("joint", 1), ("paper", 3)):
        copies_tail_deviation(z, scr, kind, 1e-6, np.ones((1, R)), np.zeros(1),
                              np.ones((1, R), dtype=bool), nbk=nbk,
                              ancestors=(src, np.ones_like(src), np.array([z.N])))


def _certify_group(sc: Scenario) -> None:
    """The branch and bound: ``certify``, a tight step, and the cells' passes a tight step
    reaches only past radius 0 (the drop bound over a ball; the jittered bound over one)."""
    from pcbfopt.pcbf.certify import certify
    from pcbfopt.pcbf.drop_ball import delta_r_over_ball
    from pcbfopt.pcbf.jitter_ball import resampling_bound
    from pcbfopt.program.solve import solve_step

    scs = sc.with_(observer={"resampling": "systematic"})
    z, pred, x, t, u = _script_step(scs)
    certify(z, pred, scs, x=x, t=t, u=u)
    solve_step(z, pred, scs, x=x, t=t, options={"privacy": "tight"})
    y = x + scs.dt * u
    delta_r_over_ball(z, pred, scs, y, 0.1, max_cells=64)
    robust = scs.with_(observer={"jitter": 0.1})
    resampling_bound(z, pred, robust, (y, 0.1), robust.privacy.delta2, max_cells=64)
    # the copies' tails of a cell (reached where a term's mean alone clears the level and its
    # Bennett value does not): the box levels, as jitter_point._with_tails calls them
    from pcbfopt._compiled import cells as nbk

    K, Np, T, G = 2, 3, 1, 4
    nbk.box_tail_levels(np.ones((K, Np)), np.ones((K, Np)), np.zeros(K),
                        np.zeros((T, G, Np)), np.zeros(T, dtype=np.int64), np.zeros((T, G)),
                        np.ones((T, K), dtype=bool), np.ones((T, K)), 1e-6, 13.8,
                        np.empty((T, K), dtype=np.int64), np.empty((T, K)))


#: The workload of each group of :data:`pcbfopt._compiled.GROUPS`.
WORKLOADS: dict[str, Callable[[Scenario], None]] = {
    "step": _step_group, "sampled": _sampled_group, "certify": _certify_group,
}


def main() -> int:
    """Compile every group into numba's cache (nothing when another process is at it)."""
    import fcntl
    import os

    if not _compiled.ENABLED:
        return 0
    try:
        os.nice(10)
    except OSError:  # pragma: no cover - not allowed
        pass
    with open(_compiled.lock_path(), "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return 0  # another process is compiling for this cache
        scenarios = (Scenario.default(), builtin_3d())
        for g in _compiled.GROUPS:
            for sc in scenarios:  # both dimensions before the marker: a 3-D script that
                WORKLOADS[g](sc)  # found the group ready compiled its kernels itself (72 s)
            _compiled.mark_ready(g)
    return 0


if __name__ == "__main__":  # pragma: no cover - run by pcbfopt._compiled.prepare
    sys.exit(main())
