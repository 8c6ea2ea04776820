"""``pcbfopt map``: the command's work, from parsed arguments to ``map.npz`` and its figures.

The map's rows follow the one budget ``pcbfopt map`` and ``pcbfopt feasibility`` share (see
docs/maps.md): without ``--alphas``/``--betas`` the scenario's own ([privacy] budget; built in
(1 − α) b(z), α = 0.5). Along the built-in run the claims follow (``claims.png``); the
tight and sampled panels are the slow part and run on every k-th step, said before they start.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError

if TYPE_CHECKING:
    from pcbfopt.analysis.maps import FeasibilityMap, MapGrid, MapRun

__all__ = ["MAP_ALPHAS", "MAP_BETAS", "MAP_RHOS", "TIGHT_EVERY", "TIGHT_RADII", "budget_line",
           "claims_plan", "describe_run", "map_rows", "run_map_command"]

#: Default grids of ``pcbfopt map``: rows of α or of β (LO, HI, COUNT), the envelope axis.
MAP_ALPHAS = (0.0, 0.95, 39)
MAP_BETAS = (0.1, 20.0, 100)
MAP_RHOS = (0.0, 2.0, 101)
#: The tight panel along a run: every TIGHT_EVERY-th step, TIGHT_RADII certificates a step
#: (each costs a worst case of the resampling bound over a ball, about 2 s of one core).
TIGHT_EVERY = 20
TIGHT_RADII = 3


def map_rows(sc: Any, alphas: Any, betas: Any) -> tuple[str, tuple[float, float, float]]:
    """The rows of ``pcbfopt map``: ("alpha" | "beta", (lo, hi, count)). Given --alphas or
    --betas, those; else the scenario's budget kind with its default grid (the budget
    ``pcbfopt feasibility`` uses at its defaults)."""
    if alphas is not None:
        return "alpha", tuple(alphas)
    if betas is not None:
        return "beta", tuple(betas)
    if sc.privacy.budget == "alpha":
        return "alpha", MAP_ALPHAS
    return "beta", MAP_BETAS


def run_map_command(args: Any) -> FeasibilityMap:
    """``pcbfopt map``: compute a map from parsed arguments; write ``map.npz``, ``map.png``
    (every applying check) and ``program.png`` (the program alone) to ``args.out``.

    Expects the attributes of the CLI's ``map`` parser: scenario, belief, state, time,
    trajectory, betas (lo, hi, count), rhos (lo, hi, count; the second axis), axis, mode,
    scheduler, jobs, out, quiet.

    Without ``--belief`` and ``--state`` the map is of the scenario's seeded tracking run (the
    built-in scenario unless ``--scenario``): along all its steps (:func:`simulated_states`,
    as ``--trajectory``), or with ``--time T`` of its step at T (:func:`builtin_step`). Such a
    run says what it ran on in a line on stderr and in ``map.npz``'s ``meta["ran_on"]``.
    """
    from pcbfopt.analysis.maps import MapGrid, MapRun, feasibility_map, trajectory_map
    from pcbfopt.experiments.builtin import builtin_step, describe_builtin, simulated_states
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import predict
    from pcbfopt.scenario import Scenario

    sc = Scenario.default() if args.scenario is None else Scenario.from_toml(args.scenario)
    row_axis, (lo, hi, cnt) = map_rows(sc, getattr(args, "alphas", None),
                                       getattr(args, "betas", None))
    flag = "--alphas" if row_axis == "alpha" else "--betas"
    rows = _linspace(flag, lo, hi, cnt)
    if row_axis == "alpha" and (rows[0] < 0 or rows[-1] >= 1):
        raise ParameterError.of(flag, [lo, hi, cnt], "decays 0 <= LO <= HI < 1")
    if row_axis == "beta" and rows[0] <= 0:
        raise ParameterError.of(flag, [lo, hi, cnt], "levels 0 < LO <= HI")
    lo, hi, cnt = args.rhos
    vals = _linspace("--rhos", lo, hi, cnt)
    axis_name = {"rho": "rhos", "rho0": "rho0s", "exponent": "exponents"}[args.axis]
    axes: dict[str, Any] = {"alphas" if row_axis == "alpha" else "betas": rows, axis_name: vals}
    grid = MapGrid(**axes)
    ov = {k: getattr(args, k) for k in ("mode", "privacy") if getattr(args, k, None) is not None}
    run = MapRun(out=args.out, n_jobs=getattr(args, "jobs", -1), scheduler=args.scheduler,
                 progress=not args.quiet)
    ran_on = None
    states: list | None = None
    one: tuple | None = None
    builtin = args.belief is None and args.state is None
    if args.trajectory or (builtin and args.time is None):
        states = simulated_states(sc, seed=sc.simulate.seed)
        fmap = trajectory_map(states, sc, grid=grid, run=run, **ov)
        if builtin and not args.trajectory:
            z0 = states[0][0]
            ran_on = {"run": "tracking run (controller 'track') of the scenario",
                      "seed": int(sc.simulate.seed), "N": int(z0.N), "steps": len(states),
                      "horizon": float(sc.horizon)}
    elif builtin:  # --time alone: one step of the built-in run
        z, pred, x, t, ran_on = builtin_step(sc, t=float(args.time))
        one = (z, pred, x, t)
        fmap = feasibility_map(z, pred, sc, x, t, grid=grid, run=run, **ov)
    else:
        if args.belief is None or args.state is None or args.time is None:
            raise ParameterError.of("--belief/--state/--time", None,
                                    "all three for a one-step map (or --trajectory)")
        z = Belief.load(args.belief)
        x = np.asarray(args.state, dtype=np.float64)
        if x.shape != (sc.n,):
            raise ParameterError.of("--state", list(args.state), f"{sc.n} numbers")
        pred = predict(z, sc, np.random.default_rng(sc.simulate.seed))
        one = (z, pred, x, float(args.time))
        fmap = feasibility_map(z, pred, sc, x, float(args.time), grid=grid, run=run, **ov)
    if ran_on is not None:  # say what the map is of: on stderr and in map.npz's meta
        ran_on["scenario"] = args.scenario or "built-in"
        fmap.meta["ran_on"] = ran_on
        fmap.save_npz(Path(args.out) / "map.npz")
        print(f"pcbfopt map: {describe_builtin(ran_on, args.scenario)}", file=sys.stderr)
    png = Path(args.out) / "map.png"
    fmap.plot(png)
    fmap.plot(Path(args.out) / "program.png", which="program")
    if not args.quiet:
        from pcbfopt.analysis.map_figures import caption

        v = fmap.verdict
        print(budget_line(fmap, sc))
        print(f"map {v.shape[0]}×{v.shape[1]}: feasible cells {float(np.mean(v > 0.5)):.1%}, "
              f"program non-empty {float(np.mean(fmap.program > 0.5)):.1%}; wrote "
              f"{Path(args.out) / 'map.npz'}, {png} (every check) and program.png (the program)")
        print(caption(fmap))
    claims = getattr(args, "claims", None)
    if claims is None:
        claims = ["paper", "sound", "tight", "sampled"] if builtin else []
    if "none" in claims:
        if len(claims) > 1:
            raise ParameterError.of("--claims", claims, "'none' alone, or claims without 'none'")
        claims = []
    if claims:
        _map_claims(args, sc, claims, grid, run, ran_on, states, one)
    return fmap


def _map_claims(args: Any, sc: Any, claims: list[str], grid: MapGrid, run: MapRun,
                ran_on: dict | None, states: list | None, one: tuple | None) -> dict:
    """``pcbfopt map --claims …``: the claims' maps
    (:func:`pcbfopt.analysis.claim_maps.claims_map`) on the same step or trajectory as the
    scenario's map, ``claims.png`` side by side and ``<claim>/map.npz`` for each (resumable
    blocks beside it)."""
    import time

    from pcbfopt.analysis.claim_maps import ClaimOptions, claims_map, plot_claims

    if len(set(claims)) != len(claims):
        raise ParameterError.of("--claims", claims, "distinct claims")
    traj = states is not None
    for name in ("sampled_every", "tight_every", "tight_radii"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ParameterError.of("--" + name.replace("_", "-"), v, "an integer >= 1")
    g = tuple(getattr(args, "sampled_grid", None) or (5, 5))
    if len(g) != 2 or min(g) < 1:
        raise ParameterError.of("--sampled-grid", list(g), "two integers >= 1")
    s_every = getattr(args, "sampled_every", None) or (24 if traj else 1)
    t_every = getattr(args, "tight_every", None) or (TIGHT_EVERY if traj else 1)
    radii = getattr(args, "tight_radii", None) or (TIGHT_RADII if traj else None)
    out = Path(args.out)
    if not args.quiet:
        print("pcbfopt map: " + claims_plan(claims, states, t_every, radii, s_every, g)
              + "; each part shows a bar with its estimate (--claims none: the map alone)",
              file=sys.stderr)
    t0 = time.perf_counter()
    z, pred, x, t = (None, None, None, None) if one is None else one
    options = ClaimOptions(tight_radii=radii, seed=int(sc.simulate.seed),
                           sampled_grid=(int(g[0]), int(g[1])), sampled_every=int(s_every),
                           tight_every=int(t_every))
    maps = claims_map(z, pred, sc, x, t, grid=grid, claims=claims, states=states,
                      options=options, run=run)
    secs = time.perf_counter() - t0
    for f in maps.values():
        f.meta["seconds_all_claims"] = secs
        if ran_on is not None:
            f.meta["ran_on"] = ran_on
        f.save_npz(out / f.meta["claim"] / "map.npz")
    what = "" if ran_on is None else " on " + describe_run(ran_on)
    first = next(iter(maps.values()))
    level = ("level α·b(z): each step may lose (1 − α)·b(z)" if first.row_axis == "alpha"
             else "level b(z) − β: each step may lose β")
    png = plot_claims(maps, out / "claims.png",
                      title=f"The claims side by side{what}; {level}")
    if not args.quiet:
        fr = ", ".join(f"{c} {float(np.mean(f.program)):.1%}" for c, f in maps.items())
        print(f"claims ({secs:.1f} s): feasible cells×steps {fr}; wrote {png} and "
              f"{out}/<claim>/map.npz")
    return maps


def claims_plan(claims: list[str], states: list | None, t_every: int, radii: int | None,
                s_every: int, grid: tuple) -> str:
    """What ``--claims`` will compute, in one line (said before the slow parts start)."""
    n = 1 if states is None else len(states)
    parts = []
    for c in claims:
        if c in ("paper", "sound"):
            parts.append(f"{c} ({n} step{'s' if n > 1 else ''}, analytic: seconds)")
        elif c == "tight":
            k = len(range(0, n, t_every))
            r = "one certificate per needed radius" if radii is None else f"{radii} radii"
            parts.append(f"tight ({k} step{'s' if k > 1 else ''} × {r}, about 2 s of one core "
                         "per radius)")
        elif c == "sampled":
            k = len(range(0, n, s_every))
            parts.append(f"sampled ({k} step{'s' if k > 1 else ''} × {grid[0]}×{grid[1]} cells, "
                         "each solved and checked)")
    return "claims " + ", ".join(parts)


def budget_line(fmap: FeasibilityMap, sc: Any) -> str:
    """The map's budget in one line, and the result at the scenario's own α or β (the budget
    ``pcbfopt feasibility`` reports at its defaults)."""
    r = fmap.rows
    if fmap.row_axis == "alpha":
        head = f"budget (1 − α)·b(z) per step, rows α from {r[0]:g} to {r[-1]:g}"
    elif fmap.meta.get("budget") == "beta":
        head = f"budget β per step, rows β from {r[0]:g} to {r[-1]:g}"
    else:
        head = (f"budget (1 − α)·b(z) with α = {fmap.meta.get('alpha')}, rows β from {r[0]:g} "
                f"to {r[-1]:g} (β only in the guarantee's conditions)")
    own = fmap.meta.get("scenario_row")
    if own is None:
        return head + f"; the scenario's budget is {sc.privacy.budget!r}, not these rows"
    i = int(np.argmin(np.abs(r - own)))
    sym = "α" if fmap.row_axis == "alpha" else "β"
    line = (head + f"; at the scenario's {sym} = {own:g} (`pcbfopt feasibility`'s budget), "
            f"{sym} = {r[i]:g} on the grid: feasible {float(np.mean(fmap.verdict[i])):.1%}")
    rho = fmap.meta.get("rho_next")
    if fmap.n_states == 1 and fmap.axis == "rho" and isinstance(rho, float):
        j = int(np.argmin(np.abs(fmap.values - rho)))
        ok = "feasible" if fmap.verdict[i, j] > 0.5 else "infeasible"
        line += (f"; at the step's own envelope ϱ = {rho:.4g} (nearest grid value "
                 f"{fmap.values[j]:.4g}): {ok}")
    return line


def describe_run(ran_on: dict) -> str:
    """A short description of the built-in run a map is of (the figure's title)."""
    if "t" in ran_on:
        return f"the built-in run's step at t_k = {ran_on['t']:g} s (N = {ran_on['N']})"
    return f"the built-in run's {ran_on['steps']} steps (N = {ran_on['N']})"


def _linspace(name: str, lo: float, hi: float, count: float) -> np.ndarray:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise ParameterError.of(name, [lo, hi, count], "LO <= HI, finite")
    c = int(count)
    if c != count or c < 1:
        raise ParameterError.of(name, [lo, hi, count], "COUNT an integer >= 1")
    return np.linspace(lo, hi, c)


