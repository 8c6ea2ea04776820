"""The demo and the study: baselines vs the privacy controller, against two observers.

:func:`run_demo` (the engine of ``pcbfopt demo``) runs, on the built-in scenario, three agents —

- ``compliant``: u = −λ(θ*)(x − x*), the Lyapunov controller the observer's model assumes (the
  agent of the paper's premise);
- ``track``: straight-line tracking of the reference, u = u_t;
- ``privacy``: the step program of method.md §5 solved every step with ``objective = "privacy"``
  (maximise the linearised b♯ inside the PCBF and envelope constraints), falling back to
  tracking when a step program is infeasible; its privacy constraint is the scenario's
  (default "linearised": not a certificate);
- ``verified``: the same objective with privacy ``"sampled"`` (method.md §6): the scenario
  constraints of K draws of the observer's whole step, each answer checked with M fresh draws
  (Clopper–Pearson), re-solved at most R times; the log says per step whether the applied u
  was verified, P[b(z') ≥ α b(z)] ≥ 1 − δ_f with confidence 1 − ε against the observer as it
  runs (the configured one or the robust one) —

each against the paper's observer (its resampling can freeze, method.md §2) and the robust one
(systematic resampling + jitter 0.1), for a few seeds, in parallel (joblib). It prints a summary
table (leakage, time to inference, goal reached, envelope kept, freezes, the fraction of
feasible and of verified steps) and writes it with the
per-run rows and the figures into ``out_dir``. :func:`run_study` is the same with ≥ 20 seeds,
whose numbers are committed under ``benchmarks/results/demo_20seeds/``.
"""

from __future__ import annotations

import csv
import json
import math
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt import _compiled
from pcbfopt.errors import ParameterError
from pcbfopt.experiments.settings import SimulationSettings
from pcbfopt.scenario import Scenario

__all__ = [
    "AGENTS",
    "DEFAULT_AGENTS",
    "OBSERVERS",
    "run_demo",
    "run_study",
    "run_simulate_command",
    "agent_scenario",
    "aggregate",
    "table_markdown",
]

AGENTS = ("compliant", "track", "privacy", "verified", "tight")
"""Agents of the demo: label → controller (``privacy`` is the step program, objective privacy;
``verified`` the same with privacy "sampled", method.md §6; ``tight`` with privacy "tight" and
each step within its period Δt — ``[solver] time_budget`` = Δt, the best certified answer by
then — a real-time worst-case agent)."""
DEFAULT_AGENTS = ("compliant", "track", "privacy", "verified")
"""The agents ``pcbfopt demo`` runs unless told (``--agents``)."""
OBSERVERS = ("paper", "robust")

_CONTROLLER = {"compliant": "compliant", "track": "track", "privacy": "program",
               "verified": "program", "tight": "program"}


def agent_scenario(sc: Scenario, agent: str) -> tuple[Scenario, str]:
    """The scenario and controller of one demo agent (``privacy``: objective "privacy";
    ``verified``: objective "privacy" and privacy "sampled"; ``tight``: privacy "tight" with a
    deadline of Δt a step)."""
    if agent not in _CONTROLLER:
        raise ParameterError.of("agent", agent, "one of " + ", ".join(map(repr, AGENTS)))
    if agent == "privacy":
        return sc.with_(privacy={"objective": "privacy"}), "program"
    if agent == "verified":
        return sc.with_(privacy={"objective": "privacy", "privacy": "sampled"}), "program"
    if agent == "tight":
        return sc.with_(privacy={"objective": "privacy", "privacy": "tight"},
                        solver={"time_budget": sc.dt}), "program"
    return sc, _CONTROLLER[agent]


def _one(sc: Scenario, agent: str, observer: str, seed: int, settings: SimulationSettings,
         opts: dict) -> Any:
    from pcbfopt.experiments.simulate import simulate

    sca, ctl = agent_scenario(sc, agent)
    return simulate(sca, settings.replace(controller=ctl, seed=seed, observer=observer), **opts)


# ------------------------------------------------------------------ first run
# A first run (numba's cache without the kernels) needs nothing of its own: every pass runs its
# numpy reference until pcbfopt._compiled's background process has compiled the pass's group
# (the observer's and the certificates' passes and the program's checks first, then the
# sampled draws), and then the compiled one; the verified runs are scheduled last, so that they
# may find the sampled group compiled, but do not wait for it: a worker that waited for it (at
# most 180 s) made a first demo 301 s against 64 s on numpy alone and 30 s warm (the numpy
# draws are no longer ~20× the compiled ones). Compiling in each loky worker took ~8 min of
# one core under load against a ~1 min demo.


def _median(v: list[float]) -> float:
    a = np.array([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    return float(np.median(a)) if a.size else float("nan")


def aggregate(results: Sequence[Any]) -> list[dict[str, Any]]:
    """One row per (observer, agent): medians over seeds and counts (see :func:`run_demo`)."""
    groups: dict[tuple[str, str], list[Any]] = {}
    for r in results:
        groups.setdefault((r.observer, r.summary["agent"]), []).append(r)
    rows: list[dict[str, Any]] = []
    for (obs, agent), rs in groups.items():
        S = [r.summary for r in rs]
        n = len(S)
        tti = [s["time_to_inference"] for s in S]
        inferred = [x for x in tti if x is not None]
        rows.append(
            {
                "observer": obs,
                "agent": agent,
                "runs": n,
                "kl_0": _median([s["exact_kl_0"] for s in S]),
                "kl_tstar": _median([s["exact_kl_tstar"] for s in S]),
                "kl_end": _median([s["exact_kl_end"] for s in S]),
                "kl_mean": _median([s["exact_kl_mean"] for s in S]),
                "H_lower_end": _median([s["H_lower_end"] for s in S]),
                "goal_err_end": _median([s["goal_err_end"] for s in S]),
                "inferred": len(inferred),
                # median over all runs, a run that never inferred counting as +inf
                "tti_median": (
                    float(np.median([math.inf if x is None else x for x in tti]))
                ),
                "goal_reached": sum(bool(s["goal_reached_by_tstar"]) for s in S),
                "envelope_kept": sum(bool(s["envelope_kept"]) for s in S),
                "froze": sum(bool(s["froze"]) for s in S),
                "feasible_fraction": _median(
                    [s["feasible_fraction"] for s in S if s["feasible_fraction"] is not None]
                ),
                "fallback_steps": _median([s["fallback_steps"] for s in S]),
                "verified_fraction": _median(
                    [s.get("verified_fraction") for s in S
                     if s.get("verified_fraction") is not None]),
                "event_fraction": _median(
                    [s.get("event_fraction") for s in S if s.get("event_fraction") is not None]),
                "wall_s": _median([s["wall_s"] for s in S]),
            }
        )
    order = {a: i for i, a in enumerate(AGENTS)}
    rows.sort(key=lambda r: (OBSERVERS.index(r["observer"]) if r["observer"] in OBSERVERS
                             else 9, order.get(r["agent"], 9)))
    return rows


def _fmt_tti(r: dict, horizon: float) -> str:
    if r["inferred"] == 0:
        return f"never (0/{r['runs']})"
    med = r["tti_median"]
    m = f"> {horizon:g}" if math.isinf(med) else f"{med:.1f}"
    return f"{m} ({r['inferred']}/{r['runs']})"


def table_markdown(rows: list[dict[str, Any]], horizon: float, tstar: float) -> str:
    """The demo's summary table in markdown."""
    head = (
        "| observer | agent | H at t* | H at end | H_lower end | goal error end "
        "| time to inference [s] | goal by t* | envelope kept | froze | feasible | verified "
        "| b' ≥ αb |\n"
        "|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|\n"
    )
    lines = []
    for r in rows:
        n = r["runs"]
        ff = r["feasible_fraction"]
        vf = r.get("verified_fraction", math.nan)
        ef = r.get("event_fraction", math.nan)
        lines.append(
            f"| {r['observer']} | {r['agent']} | {r['kl_tstar']:.2f} | {r['kl_end']:.2f} "
            f"| {r['H_lower_end']:.2f} | {r['goal_err_end']:.2f} | {_fmt_tti(r, horizon)} "
            f"| {r['goal_reached']}/{n} | {r['envelope_kept']}/{n} | {r['froze']}/{n} "
            f"| {'—' if not math.isfinite(ff) else f'{ff:.0%}'} "
            f"| {'—' if not math.isfinite(vf) else f'{vf:.0%}'} "
            f"| {'—' if not math.isfinite(ef) else f'{ef:.0%}'} |"
        )
    note = (
        f"\nMedians over seeds; H = exact KL H(z) = KL(q_θ* ‖ Σ w_j q_θj) in nats (Monte Carlo), "
        f"t* = {tstar:g} s, horizon {horizon:g} s. Time to inference: first time the observer's "
        "goal estimate (weighted mean of the particle goals) stays within r* of x*, median over "
        "runs (a run that never inferred counts as never), inferred runs in brackets. Feasible: "
        "steps whose program was solved; verified: steps whose applied u passed the sampled "
        "check (privacy \"sampled\", method.md §6); b' ≥ αb: steps with b(z_{k+1}) ≥ α b(z_k) "
        "observed (every agent).\n"
    )
    return head + "\n".join(lines) + "\n" + note


def _write_runs_csv(results: Sequence[Any], path: Path) -> None:
    keys = [
        "observer", "agent", "seed", "time_to_inference", "exact_kl_0", "exact_kl_tstar",
        "exact_kl_end", "exact_kl_mean", "H_lower_0", "H_lower_end", "goal_err_0",
        "goal_err_end", "goal_reached_by_tstar", "final_dist", "envelope_kept",
        "envelope_max_excess", "feasible_fraction", "fallback_steps", "froze", "froze_at",
        "distinct_end", "neff_distinct_end", "resamplings", "verified_fraction",
        "event_fraction", "event_fraction_claimed", "p_lo_median", "wall_s",
    ]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in results:
            s = r.summary
            row: list[object] = []
            for k in keys:
                v = s.get(k)
                if v is None:
                    row.append("")
                elif isinstance(v, bool):
                    row.append(int(v))
                elif isinstance(v, float):
                    row.append(f"{v:.6g}")
                else:
                    row.append(v)
            w.writerow(row)


def run_demo(
    out_dir: str | Path = "pcbfopt-demo",
    seeds: int | Sequence[int] = 3,
    progress: bool = True,
    *,
    sc: Scenario | None = None,
    settings: SimulationSettings | None = None,
    agents: Sequence[str] = DEFAULT_AGENTS,
    observers: Sequence[str] = OBSERVERS,
    n_jobs: int | None = None,
    logs: bool = False,
    plots: bool = True,
    print_table: bool = True,
) -> dict[str, Any]:
    """Run the demo: every agent against every observer for each seed; table and figures.

    Parameters
    ----------
    out_dir : folder for ``summary.md`` (the table), ``runs.csv`` (one row per run),
        ``summary.json`` and the PNGs ``trajectories_<observer>.png``, ``leakage.png``,
        ``goal_error.png``, ``neff.png``; with ``logs`` also ``logs/<observer>_<agent>_<seed>.csv``.
    seeds : number of seeds (0 … seeds−1) or the list of seeds.
    progress : show a progress bar over the runs.
    print_table : print the summary table when done (default True).
    sc : scenario (default: the built-in one; its particle count, e.g.
        ``sc.with_(observer={"N": 100, "N0": 50})``).
    settings : every run's settings (:class:`~pcbfopt.experiments.settings.SimulationSettings`:
        horizon, default t* + 2; the exact KL's cadence and Monte-Carlo size; backend, …; None:
        the scenario's); the controller, the privacy mode, the observer and the seed are the
        demo's (each agent's, each observer, each seed: None there).
    agents, observers : subsets of :data:`AGENTS` (default :data:`DEFAULT_AGENTS`),
        :data:`OBSERVERS`.
    n_jobs : joblib workers (default: all cores).

    Returns
    -------
    dict with ``rows`` (:func:`aggregate`), ``table`` (markdown), ``runs`` (per-run summaries),
    ``figures`` (paths), ``wall_s``, ``out_dir``, ``first_run`` (True when numba's cache did not
    hold the kernels yet: the runs started on the numpy paths while
    :func:`pcbfopt._compiled.prepare` compiled them in the background).
    """
    t0 = time.perf_counter()
    sc = Scenario.default() if sc is None else sc
    if settings is None:
        settings = SimulationSettings()
    elif not isinstance(settings, SimulationSettings):
        raise ParameterError.of("settings", type(settings).__name__,
                                "None or a SimulationSettings")
    settings.require_unset("run_demo", "controller", "privacy", "observer", "seed")
    seed_list = list(range(seeds)) if isinstance(seeds, int | np.integer) else list(seeds)
    if not seed_list:
        raise ParameterError.of("seeds", seeds, "at least one seed")
    for a in agents:
        agent_scenario(sc, a)
    for o in observers:
        if o not in OBSERVERS:
            raise ParameterError.of("observers", o, "names among 'paper', 'robust'")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    H = sc.horizon if settings.horizon is None else float(settings.horizon)
    settings = settings.replace(horizon=H)
    snaps = (0.0, round(H / 4, 1), round(H / 2, 1), H)
    jobs = [(a, o, s) for o in observers for a in agents for s in seed_list]

    def opts(a: str, o: str, s: int) -> dict:
        d: dict[str, Any] = {"snapshot_times": snaps if s == seed_list[0] else ()}
        if logs:
            d["log_path"] = out / "logs" / f"{o}_{a}_{s}.csv"
        return d


    from joblib import Parallel, delayed

    par = Parallel(n_jobs=n_jobs or -1, return_as="generator")
    results = []
    bar = None
    first = _compiled.ENABLED and not _compiled.prepare(notice=True)
    if first:  # the verified runs last: by then their kernels may be compiled
        jobs.sort(key=lambda j: j[0] == "verified")
    if progress:
        from tqdm.auto import tqdm

        desc = "demo runs"
        if first:
            desc += " (first run: numpy paths until the numba kernels are compiled)"
        bar = tqdm(total=len(jobs), desc=desc)
    try:
        with warnings.catch_warnings():
            # loky restarts a worker whose memory grew by > 300 MB (its leak heuristic), and says
            # so with this warning; a worker loading numba's kernels can grow that much.
            warnings.filterwarnings(
                "ignore", "A worker stopped while some jobs were given", UserWarning
            )
            gen = par(delayed(_one)(sc, a, o, s, settings, opts(a, o, s)) for a, o, s in jobs)
            for (a, _o, _s), r in zip(jobs, gen, strict=True):
                r.summary["agent"] = a
                results.append(r)
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    rows = aggregate(results)
    table = table_markdown(rows, H, sc.task.t)
    (out / "summary.md").write_text(table)
    _write_runs_csv(results, out / "runs.csv")
    figures: list[str] = []
    if plots:
        figures = _figures(results, out, observers, agents, seed_list[0])
    wall = time.perf_counter() - t0
    summary = {
        "rows": rows,
        "table": table,
        "runs": [dict(r.summary) for r in results],
        "figures": figures,
        "wall_s": wall,
        "out_dir": str(out),
        "seeds": seed_list,
        "N": sc.observer.N,
        "horizon": H,
        "first_run": bool(first),
    }
    # the file names the figures next to it, not the folder it was written in
    saved = {k: v for k, v in summary.items() if k not in ("table", "out_dir")}
    saved["figures"] = [Path(f).name for f in figures]
    (out / "summary.json").write_text(json.dumps(saved, indent=1, default=_json))
    if print_table:
        print(table)
        print(f"figures and tables in {out}/ ({wall:.0f} s)")
        if first:
            print("first run: the demo started on the numpy paths while numba's kernels were "
                  "compiled in the background, for later runs")
    return summary


def _json(v: Any) -> Any:
    if isinstance(v, np.integer | np.bool_):
        return v.item()
    if isinstance(v, np.floating):
        return None if not math.isfinite(v) else float(v)
    return str(v)


def _figures(results, out: Path, observers, agents, seed0: int) -> list[str]:
    from pcbfopt.experiments import plots

    groups: dict[str, dict[str, list]] = {o: {a: [] for a in agents} for o in observers}
    for r in results:
        groups[r.observer][r.summary["agent"]].append(r)
    paths = []
    for o in observers:
        first = {a: next(r for r in groups[o][a] if r.seed == seed0) for a in agents}
        paths.append(
            plots.plot_trajectories(
                first, out / f"trajectories_{o}.png", title=f"observer: {o} (seed {seed0})"
            )
        )
    paths.append(plots.plot_leakage(groups, out / "leakage.png"))
    paths.append(plots.plot_goal_error(groups, out / "goal_error.png"))
    paths.append(plots.plot_neff(groups, out / "neff.png"))
    return [str(p) for p in paths]


def run_study(
    out_dir: str | Path = "benchmarks/results/demo_20seeds",
    seeds: int = 20,
    progress: bool = True,
    **kw: Any,
) -> dict[str, Any]:
    """The committed study: :func:`run_demo` with ≥ 20 seeds and 20000-sample exact KL (unless
    ``settings`` says otherwise)."""
    kw.setdefault("settings", SimulationSettings(exact_kl_samples=20000))
    return run_demo(out_dir, seeds=seeds, progress=progress, **kw)


# --------------------------------------------------------------------------- CLI adapter
def run_simulate_command(args: Any) -> dict[str, Any]:
    """``pcbfopt simulate [SCENARIO.toml] [--controller C] [--observer paper|robust]
    [--seed S] [--out DIR] [--quiet]``: one closed-loop run; writes ``DIR/log.csv`` (per step),
    ``DIR/summary.json`` and ``DIR/trajectory.png``, and prints the summary.

    Optional attributes read when present: ``observer_model``, ``horizon``, ``backend``,
    ``fallback``, ``disturbance``, ``privacy`` (the program's privacy constraint, method.md §5/§6),
    ``objective`` (the program's objective), ``time_budget`` (seconds per step program).
    """
    from pcbfopt.experiments import plots
    from pcbfopt.experiments.simulate import simulate

    path = getattr(args, "scenario", None)
    sc = Scenario.from_toml(path) if path else Scenario.default()
    out = Path(getattr(args, "out", None) or "pcbfopt-out/simulate")
    out.mkdir(parents=True, exist_ok=True)
    quiet = bool(getattr(args, "quiet", False))
    obs = getattr(args, "observer", None)
    if getattr(args, "objective", None):
        sc = sc.with_(privacy={"objective": args.objective})
    H = getattr(args, "horizon", None) or sc.horizon
    settings = SimulationSettings(
        controller=getattr(args, "controller", None),
        seed=getattr(args, "seed", None),
        observer=None if obs in (None, "scenario") else obs,
        observer_model=getattr(args, "observer_model", None),
        backend=getattr(args, "backend", None),
        fallback=getattr(args, "fallback", None),
        disturbance=getattr(args, "disturbance", None),
        privacy=getattr(args, "privacy", None),
        time_budget=getattr(args, "time_budget", None),
        horizon=H,
    )
    r = simulate(sc, settings, log_path=out / "log.csv", progress=not quiet,
                 snapshot_times=(0.0, round(H / 4, 1), round(H / 2, 1), H))
    s = dict(r.summary)
    (out / "summary.json").write_text(json.dumps(s, indent=1, default=_json))
    plots.plot_trajectories({f"{r.controller} (seed {r.seed})": r}, out / "trajectory.png",
                            title=f"observer: {r.observer}")
    if not quiet:
        for k in (
            "controller", "observer", "observer_model", "seed", "steps", "time_to_inference",
            "exact_kl_0", "exact_kl_end", "H_lower_end", "goal_err_end",
            "goal_reached_by_tstar", "envelope_kept", "feasible_fraction", "fallback_steps",
            "froze", "froze_at", "certified_fraction", "verified_fraction",
            "event_fraction_claimed",
        ):
            v = s.get(k)
            if k in ("certified_fraction", "verified_fraction", "event_fraction_claimed") and (
                    v is None):
                continue
            print(f"{k:<22} {v:.4g}" if isinstance(v, float) else f"{k:<22} {v}")
        print(f"log, summary and trajectory in {out}/")
    return s
