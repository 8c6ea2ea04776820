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
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.scenario import Scenario

__all__ = [
    "AGENTS",
    "OBSERVERS",
    "run_demo",
    "run_study",
    "run_simulate_command",
    "agent_scenario",
    "aggregate",
    "table_markdown",
]

AGENTS = ("compliant", "track", "privacy", "verified")
"""Agents of the demo: label → controller (``privacy`` is the step program, objective privacy;
``verified`` the same with privacy "sampled", method.md §6)."""
OBSERVERS = ("paper", "robust")

_CONTROLLER = {"compliant": "compliant", "track": "track", "privacy": "program",
               "verified": "program"}


def agent_scenario(sc: Scenario, agent: str) -> tuple[Scenario, str]:
    """The scenario and controller of one demo agent (``privacy``: objective "privacy";
    ``verified``: objective "privacy" and privacy "sampled")."""
    if agent not in _CONTROLLER:
        raise ParameterError.of("agent", agent, "one of " + ", ".join(map(repr, AGENTS)))
    if agent == "privacy":
        return sc.with_(privacy={"objective": "privacy"}), "program"
    if agent == "verified":
        return sc.with_(privacy={"objective": "privacy", "privacy": "sampled"}), "program"
    return sc, _CONTROLLER[agent]


def _one(sc: Scenario, agent: str, observer: str, seed: int, opts: dict) -> Any:
    from pcbfopt.experiments.simulate import simulate

    if agent == "verified" and os.environ.get(_FIRST_RUN_ENV) == "1":
        # a first run's worker: the verified runs come last; wait (bounded) for
        # --compile-sampled, then draw with its cached kernels (~20× the numpy engine's speed)
        _wait_for_sampled_compile(timeout=180.0)
        if _sampled_done_path().exists():
            _allow_sampled_kernels()
    sca, ctl = agent_scenario(sc, agent)
    return simulate(sca, controller=ctl, seed=seed, observer=observer, **opts)


# ------------------------------------------------------------------ first run: numpy, compile aside
WARMUP_GROUPS = ("filter", "solver", "sampled")
"""The demo's numba kernels in three groups (:func:`_warm`): ``"filter"`` — the observer's
fused predict and update, the certificates' passes (pcbfopt._compiled.cloud) and the Chebyshev
centre;
``"solver"`` — the step program's checks (pcbfopt._compiled.kkt) and the backend's compiled parts
(clarabel's polish); ``"sampled"`` — the verified agent's draws of the observer's whole step
(pcbfopt._compiled.sampled; ~30 s of one core unloaded, 86 s at load 4.6).

First run (numba's cache empty, :func:`pcbfopt._optional.numba_cache_cold`): compiling them
took ~8 min of one core on the 2-core machine here under load (~2 min unloaded), against a
~1 min demo, and every loky worker compiled them again. So a first ``run_demo`` runs its
workers on the numpy paths (``PCBFOPT_NO_NUMBA=1`` in their environment; the numpy twins are
tested equal to the kernels; measured the numpy demo at 1.2x the warm one, 70 s vs 59 s) and
starts one background process at the lowest CPU priority (:func:`compile_in_background`) that
compiles the groups into the cache for later runs. The verified agent's draws are ~20× slower
on numpy than their kernels (0.23 s a step against ~10 ms at N = 1000), so a second background
process (``--compile-sampled``, normal priority, :func:`_compile_sampled_main`) compiles those
kernels alone; the first run schedules its verified runs last, and their workers wait for it
(bounded, :func:`_wait_for_sampled_compile`) and then draw with the cached kernels, every other
path staying on numpy."""


def _warm(sc: Scenario, group: str, observers: Sequence[str]) -> tuple[str, float]:
    """Run a 3-step slice of the demo's work in this process so that the kernels of ``group``
    are compiled (first run) or loaded from numba's cache; results are discarded.

    ``"filter"``: a tracking run against each observer (observer kernels, certificates for the
    log, the exact KL); ``"solver"``: a privacy-agent run with the observer's and the
    certificates' numpy paths switched on for its duration, so that only the solve path's
    kernels are compiled. The switches are restored afterwards. ``"sampled"``: a verified-agent
    run against the robust observer (the sampled draws' kernels, with and without resampling).
    """
    import time as _time

    from pcbfopt._compiled import observer as _kernels
    from pcbfopt.pcbf import chebyshev, fused

    if group not in WARMUP_GROUPS:
        raise ParameterError.of("group", group, "one of " + ", ".join(map(repr, WARMUP_GROUPS)))
    t0 = _time.perf_counter()
    opts = {"horizon": 3 * sc.dt, "exact_kl_every": 1, "exact_kl_samples": 64}
    if group == "filter":
        for o in observers:
            _one(sc, "track", o, 0, opts)
            _one(sc, "privacy", o, 0, opts)
    elif group == "sampled":
        _one(sc, "verified", observers[-1], 0, opts)
    else:
        saved = (_kernels.enabled, fused._use_numba, chebyshev._use_numba)
        _kernels.enabled = lambda: False  # type: ignore[assignment]
        fused._use_numba = chebyshev._use_numba = False
        try:
            _one(sc, "privacy", observers[0], 0, opts)
        finally:
            _kernels.enabled, fused._use_numba, chebyshev._use_numba = saved
    return group, _time.perf_counter() - t0


def _lock_path() -> Path:
    import hashlib
    import os
    import tempfile

    key = os.environ.get("NUMBA_CACHE_DIR", "") + "|" + str(Path(__file__).resolve().parent)
    h = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"pcbfopt-numba-compile-{h}.lock"


_SAMPLED = "pcbfopt._compiled.sampled"


def _sampled_done_path() -> Path:
    """The marker :func:`_compile_sampled_main` leaves once the sampled kernels are cached."""
    p = _lock_path()
    return p.with_name(p.stem + ".sampled.done")


#: Set (with ``PCBFOPT_NO_NUMBA=1``) for the workers of a first run only: a user's own
#: ``PCBFOPT_NO_NUMBA=1`` keeps every path on numpy, the sampled draws' too.
_FIRST_RUN_ENV = "PCBFOPT_DEMO_FIRST_RUN"


def _sampled_lock_path() -> Path:
    p = _lock_path()
    return p.with_name(p.stem + ".sampled.lock")


def _wait_for_sampled_compile(timeout: float) -> None:
    """Wait until :func:`_compile_sampled_main` has left its marker, while it still holds its
    lock, at most ``timeout`` seconds (it compiles at normal priority: ~30–90 s on 2 cores)."""
    import fcntl
    import time as _time

    t_end = _time.monotonic() + timeout
    while not _sampled_done_path().exists() and _time.monotonic() < t_end:
        p = _sampled_lock_path()
        if not p.exists():
            return
        with open(p, "a") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pass  # still compiling
            else:
                fcntl.flock(fh, fcntl.LOCK_UN)
                return  # finished (or died) without the marker: numpy paths
        _time.sleep(0.5)


def _allow_sampled_kernels() -> bool:
    """Load the sampled draws' kernels in a process that runs the numpy paths otherwise
    (``PCBFOPT_NO_NUMBA=1``: a first run's worker): the verified agent's draws are ~20× slower
    on numpy, and their kernels are cached by then. The other modules keep their numpy paths.
    True when the kernels are loaded."""
    import os

    from pcbfopt import _optional

    if _optional._LOADED.get(_SAMPLED) is not None:
        return True
    saved = os.environ.pop("PCBFOPT_NO_NUMBA", None)
    try:
        _optional._LOADED.pop(_SAMPLED, None)
        mod = _optional.numba_module(_SAMPLED)
    finally:
        if saved is not None:
            os.environ["PCBFOPT_NO_NUMBA"] = saved
    return mod is not None


def compiling_in_background() -> bool:
    """True while a :func:`compile_in_background` process for this cache holds its lock."""
    import fcntl

    p = _lock_path()
    if not p.exists():
        return False
    with open(p, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
    return False


def compile_in_background() -> int | None:
    """Start ``python -m pcbfopt.experiments.demo --compile`` at the lowest CPU priority (nice 19),
    in its
    own session so that it outlives the command: it compiles :data:`WARMUP_GROUPS` into
    numba's cache (same ``NUMBA_CACHE_DIR``) for later runs, holding a lock file so that a
    second run does not start another. Returns its pid (None when one is already running)."""
    import os
    import subprocess
    import sys

    if compiling_in_background():
        return None
    _sampled_done_path().unlink(missing_ok=True)  # a marker left by an older cache
    env = {k: v for k, v in os.environ.items() if k != "PCBFOPT_NO_NUMBA"}
    quiet = {"stdin": subprocess.DEVNULL, "stdout": subprocess.DEVNULL,
             "stderr": subprocess.DEVNULL, "start_new_session": True}
    # the sampled kernels first, at normal priority: the run's verified agent waits for them
    subprocess.Popen(  # noqa: S603 - our own module, no shell
        [sys.executable, "-m", "pcbfopt.experiments.demo", "--compile-sampled"],
        env={**env, "PCBFOPT_NO_NUMBA": "1"}, **quiet)
    p = subprocess.Popen(  # noqa: S603 - our own module, no shell
        [sys.executable, "-m", "pcbfopt.experiments.demo", "--compile"], env=env, **quiet)
    return p.pid


def _compile_main() -> int:
    """``python -m pcbfopt.experiments.demo --compile``: the background compile (lock held
    throughout)."""
    import fcntl
    import os

    os.nice(19)
    with open(_lock_path(), "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return 0  # another one is compiling
        sc = Scenario.default()
        for g in WARMUP_GROUPS:  # "sampled" last: --compile-sampled has it cached by then
            _warm(sc, g, list(OBSERVERS))
    return 0


def _compile_sampled_main() -> int:
    """``python -m pcbfopt.experiments.demo --compile-sampled`` (``PCBFOPT_NO_NUMBA=1``): compile
    only the sampled draws' kernels (a 3-step verified-agent run with every other path on
    numpy), then leave :func:`_sampled_done_path` so that the first run's workers load them for
    their verified runs (scheduled last)."""
    import fcntl

    from pcbfopt.experiments.simulate import simulate

    with open(_sampled_lock_path(), "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return 0  # another one is compiling
        _allow_sampled_kernels()
        sc = Scenario.default()
        sca, ctl = agent_scenario(sc, "verified")
        simulate(sca, controller=ctl, seed=0, observer="robust", horizon=3 * sc.dt,
                 exact_kl_every=1, exact_kl_samples=64)
        _sampled_done_path().touch()
    return 0


def _median(v: list[float]) -> float:
    a = np.array([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    return float(np.median(a)) if a.size else float("nan")


def aggregate(results: Sequence[Any]) -> list[dict[str, Any]]:
    """One row per (observer, agent): medians over seeds and counts (see :func:`run_demo`)."""
    groups: dict[tuple[str, str], list[Any]] = {}
    for r in results:
        groups.setdefault((r.observer, r.summary["agent"]), []).append(r)
    rows = []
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
            row = []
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
    agents: Sequence[str] = AGENTS,
    observers: Sequence[str] = OBSERVERS,
    n_jobs: int | None = None,
    horizon: float | None = None,
    N: int | None = None,
    exact_kl_samples: int = 4000,
    exact_kl_every: int = 5,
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
    sc : scenario (default: the built-in one); ``N`` overrides its particle count (N0 = N/2).
    agents, observers : subsets of :data:`AGENTS`, :data:`OBSERVERS`.
    n_jobs : joblib workers (default: all cores).
    horizon : seconds (default t* + 2).
    exact_kl_samples, exact_kl_every : Monte-Carlo size and cadence of the exact KL.

    Returns
    -------
    dict with ``rows`` (:func:`aggregate`), ``table`` (markdown), ``runs`` (per-run summaries),
    ``figures`` (paths), ``wall_s``, ``out_dir``, ``first_run`` (True when numba's cache was
    empty: the workers ran the numpy paths and :func:`compile_in_background` was started; see
    :data:`WARMUP_GROUPS`; never with ``n_jobs=1``, which compiles in-process).
    """
    t0 = time.perf_counter()
    sc = Scenario.default() if sc is None else sc
    if N is not None:
        sc = sc.with_(observer={"N": int(N), "N0": max(1, int(N) // 2)})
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
    H = sc.horizon if horizon is None else float(horizon)
    snaps = (0.0, round(H / 4, 1), round(H / 2, 1), H)
    jobs = [(a, o, s) for o in observers for a in agents for s in seed_list]

    def opts(a: str, o: str, s: int) -> dict:
        d = {
            "horizon": H,
            "exact_kl_every": exact_kl_every,
            "exact_kl_samples": exact_kl_samples,
            "snapshot_times": snaps if s == seed_list[0] else (),
        }
        if logs:
            d["log_path"] = out / "logs" / f"{o}_{a}_{s}.csv"
        return d

    import os

    from joblib import Parallel, delayed

    from pcbfopt._optional import numba_allowed, numba_cache_cold

    par = Parallel(n_jobs=n_jobs or -1, return_as="generator")
    results = []
    bar = None
    # first run (WARMUP_GROUPS): workers on the numpy paths, the kernels compiled aside
    first = (n_jobs != 1 and numba_allowed() and _has_numba()
             and (numba_cache_cold() or compiling_in_background()))
    pid = compile_in_background() if first else None
    if first:  # the verified runs last: by then their kernels are compiled (--compile-sampled)
        jobs.sort(key=lambda j: j[0] == "verified")
    if progress:
        from tqdm.auto import tqdm

        desc = "demo runs"
        if first:
            desc += (" (first run: numpy paths; numba kernels compiling in the background "
                     "for later runs)")
        bar = tqdm(total=len(jobs), desc=desc)
    env_before = os.environ.get("PCBFOPT_NO_NUMBA")
    first_before = os.environ.get(_FIRST_RUN_ENV)
    if first:
        os.environ["PCBFOPT_NO_NUMBA"] = "1"  # read by the workers as they start
        os.environ[_FIRST_RUN_ENV] = "1"
    try:
        with warnings.catch_warnings():
            # loky restarts a worker whose memory grew by > 300 MB (its leak heuristic), and says
            # so with this warning; a worker compiling numba's kernels on a first run grows that
            # much. The restarted worker loads the compiled kernels from numba's cache.
            warnings.filterwarnings(
                "ignore", "A worker stopped while some jobs were given", UserWarning
            )
            gen = par(delayed(_one)(sc, a, o, s, opts(a, o, s)) for a, o, s in jobs)
            for (a, _o, _s), r in zip(jobs, gen, strict=True):
                r.summary["agent"] = a
                results.append(r)
                if bar is not None:
                    bar.update(1)
    finally:
        if first:
            for k, v in (("PCBFOPT_NO_NUMBA", env_before), (_FIRST_RUN_ENV, first_before)):
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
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
            print("first run: the demo ran on numpy; numba's kernels are being compiled in the "
                  f"background{'' if pid is None else f' (pid {pid})'} for later runs")
    return summary


def _has_numba() -> bool:
    from pcbfopt._compiled import observer as _kernels

    return _kernels.HAVE_NUMBA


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
    """The committed study: :func:`run_demo` with ≥ 20 seeds and 20000-sample exact KL."""
    kw.setdefault("exact_kl_samples", 20000)
    return run_demo(out_dir, seeds=seeds, progress=progress, **kw)


# --------------------------------------------------------------------------- CLI adapter
def run_simulate_command(args: Any) -> dict[str, Any]:
    """``pcbfopt simulate [SCENARIO.toml] [--controller C] [--observer paper|robust]
    [--seed S] [--out DIR] [--quiet]``: one closed-loop run; writes ``DIR/log.csv`` (per step),
    ``DIR/summary.json`` and ``DIR/trajectory.png``, and prints the summary.

    Optional attributes read when present: ``observer_model``, ``horizon``, ``backend``,
    ``fallback``, ``disturbance``, ``privacy`` (the program's privacy constraint, method.md §5/§6),
    ``objective`` (the program's objective).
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
    r = simulate(
        sc,
        controller=getattr(args, "controller", None),
        seed=getattr(args, "seed", None),
        observer=None if obs in (None, "scenario") else obs,
        observer_model=getattr(args, "observer_model", None),
        backend=getattr(args, "backend", None),
        fallback=getattr(args, "fallback", None),
        disturbance=getattr(args, "disturbance", None),
        privacy=getattr(args, "privacy", None),
        horizon=H,
        log_path=out / "log.csv",
        progress=not quiet,
        snapshot_times=(0.0, round(H / 4, 1), round(H / 2, 1), H),
    )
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


if __name__ == "__main__":  # pragma: no cover - the background compile (compile_in_background)
    import sys

    if sys.argv[1:] == ["--compile"]:
        sys.exit(_compile_main())
    if sys.argv[1:] == ["--compile-sampled"]:
        sys.exit(_compile_sampled_main())
    sys.exit("usage: python -m pcbfopt.experiments.demo --compile | --compile-sampled")
