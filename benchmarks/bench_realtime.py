"""Certified privacy in real time: the privacy agent's closed loop, step by step, in units of Δt.

Per privacy mode and observer — linearised and tight against the systematic observer (no
jitter: Δ_r has a certificate), sampled against the robust one (systematic + jitter 0.1) — at
N ∈ {10³, 10⁴} and n ∈ {2, 3}: a closed loop of ``--steps`` steps of the privacy agent (the step
program with objective "privacy", fallback to tracking) with a time budget per step (default
one Δt), through the public API (``po.warm`` first, then
``simulate(sc, SimulationSettings(..., time_budget=))``, i.e. ``solve_step`` each step). Per
run: median / p90 / p99 / max of the whole step (``Solution.time_used_s``: certificates, search,
solve) in units of Δt, beside
``po.certificates()`` timed on the same belief of the same step (after the run, from the run's
snapshots: the ratio step / certificates is what to compare across machines, both measured in
this process), how often the deadline cut the work and what was returned then (partial: a
smaller proven ball; track / previous: the fallback). Also, at n = 2 and N ∈ {10³, 10⁴}, every
mode's loop without a budget (the "no cut" target, and the steps' own speed at N = 10⁴).

Rows go to ``benchmarks/results/realtime_results.csv`` (one per step); ``--report`` rewrites
``benchmarks/results/realtime_report.md`` from it (also done at the end of a run).

    python benchmarks/bench_realtime.py [--steps 40] [--budget 1.0] [--quick]
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import math
import pstats
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pcbfopt as po  # noqa: E402
from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.experiments.simulate import simulate  # noqa: E402

HERE = Path(__file__).resolve().parent
CSV = HERE / "results" / "realtime_results.csv"
MD = HERE / "results" / "realtime_report.md"
COLUMNS = ["mode", "observer", "N", "n", "budget_dt", "k", "t", "step_s", "certificates_s",
           "budget_cut", "outcome", "status", "tight_radius", "verified", "draws", "bounded"]
#: (privacy mode, observer): each mode against the observer its certificate is meant for
CONFIGS = (("linearised", "systematic"), ("tight", "systematic"), ("tight", "robust"),
           ("sampled", "robust"))


def scenario(n: int, N: int, observer: str) -> po.Scenario:
    d: dict = {"domain": {"n": n}, "observer": {"N": N, "N0": N // 2},
               "privacy": {"objective": "privacy"}}
    if observer == "systematic":
        d["observer"]["resampling"] = "systematic"
    else:  # the robust observer: cannot freeze
        d["observer"].update(resampling="systematic", jitter=0.1)
    return po.Scenario.from_dict(d)


#: (mode, observer, N, n) -> (scenario, snapshots, log) of the budgeted runs, for :func:`breakdown`
KEPT: dict[tuple, tuple] = {}


def run(mode: str, observer: str, N: int, n: int, steps: int, budget_dt: float | None,
        seed: int = 0) -> list[dict]:
    sc = scenario(n, N, observer)
    dt = sc.dt
    budget = None if budget_dt is None else budget_dt * dt
    t_snap = tuple(round(k * dt, 10) for k in range(steps))
    res = simulate(sc, po.experiments.SimulationSettings(
        controller="program", privacy=mode, seed=seed, horizon=steps * dt, exact_kl_every=0,
        time_budget=budget), snapshot_times=t_snap)
    log = res.log
    snaps = dict(res.snapshots)
    if budget_dt is not None:
        KEPT[(mode, observer, N, n)] = (sc, snaps, log)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(steps):
        t = float(log["t"][k])
        x = np.array([log[f"x{i}"][k] for i in range(n)])
        z = snaps.get(t)
        cert_s = math.nan
        if z is not None:
            pred = po.predict(z, sc, rng)
            t0 = time.perf_counter()
            po.certificates(z, pred, sc, x, t)
            cert_s = time.perf_counter() - t0
        rows.append({
            "mode": mode, "observer": observer, "N": N, "n": n,
            "budget_dt": "" if budget_dt is None else budget_dt, "k": k, "t": t,
            "step_s": float(log["time_used_s"][k]), "certificates_s": cert_s,
            "budget_cut": int(log["budget_cut"][k] == 1), "outcome": log["outcome"][k],
            "status": log["status"][k], "tight_radius": log["tight_radius"][k],
            "verified": log["verified"][k], "draws": log["draws"][k],
            "bounded": log["bounded"][k],
        })
    return rows


def _profiled(call, *functions) -> list[tuple[int, float]]:
    """Run ``call()`` under cProfile; (calls, seconds inclusive) of each of ``functions``."""
    prof = cProfile.Profile()
    prof.runcall(call)
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    out = []
    for f in functions:
        code = f.__code__
        key = (code.co_filename, code.co_firstlineno, code.co_name)
        _, ncalls, _, cum, _ = stats.get(key, (0, 0, 0.0, 0.0, {}))
        out.append((ncalls, cum))
    return out


def _sampled_step(z, pred, sc, x, t, certs):
    """The sampled step with the same draws each time it is called (seed 0)."""
    return po.solve_step(z, pred, sc, x, t, options={"privacy": "sampled"},
                         rng=np.random.default_rng(0), certs=certs)


def breakdown(worst: int = 3) -> list[str]:
    """Where the time of the slowest steps goes, re-run without a budget from the snapshots
    (the step timed alone, then once more under cProfile for the parts' inclusive seconds, which
    the profiler's own overhead inflates somewhat):
    tight (the n = 2 runs, N = 10³ and 10⁴) — certificates, the cover search (``cover_radius``, its
    cells and point tests) and within it the b♯ cell bounds (``_SharpCells``), the drop's
    (``_PairedCells``, systematic) and the jittered bound's (``_JitterCells``, robust); the
    bisection's branch and bounds where it still runs (radius 0 alone, ``certify_ball`` and
    ``paired_bound`` / ``resampling_bound``); sampled — the
    rows (K draws with gradients), the checks (M draws of the whole step) and the solves."""
    import pcbfopt.pcbf.tight as tight_mod
    import pcbfopt.program.sampled as sampled_mod
    from pcbfopt.pcbf.drop_ball import _PairedCells
    from pcbfopt.pcbf.jitter_ball import _JitterCells
    from pcbfopt.pcbf.sharp_cells import _SharpCells
    from pcbfopt.program.builder import step_data

    out = ["", "## Where the time goes (the slowest steps, re-run without a budget)", "",
           "| mode | observer | N | n | k | step | certificates | cover search (cells) | b♯ "
           "cells (calls) | drop / jittered cells (calls) | bisection's B&Bs (calls) | rows "
           "| checks | solves |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (mode, obs, N, n), (sc, snaps, log) in sorted(KEPT.items()):
        if mode == "linearised" or n != 2:
            continue
        ks = np.argsort(-np.nan_to_num(log["time_used_s"][:-1], nan=-1.0))[:worst]
        for k in ks:
            t = float(log["t"][k])
            z = snaps[t]
            x = np.array([log[f"x{i}"][k] for i in range(n)])
            pred = po.predict(z, sc, np.random.default_rng(0))
            t0 = time.perf_counter()
            certs = po.certificates(z, pred, sc, x, t)
            tc = time.perf_counter() - t0
            if mode == "tight":
                again = partial(step_data, z, pred, sc, x, t, privacy="tight", certs=certs)
            else:
                again = partial(_sampled_step, z, pred, sc, x, t, certs)
            t0 = time.perf_counter()
            d = again()  # timed without the profiler, which slows the Python parts
            ts = time.perf_counter() - t0 + tc
            if mode == "tight":
                tb = d.tight
                cells = "" if tb is None or tb.certificate is None else tb.certificate.cells
                (cv, sh, pc, jc, cb, pb, jb) = _profiled(
                    again, tight_mod.cover_radius, _SharpCells.__call__, _PairedCells.values,
                    _JitterCells.values, tight_mod.certify_ball, tight_mod.paired_bound,
                    tight_mod.resampling_bound)
                other = pc if obs == "systematic" else jc
                bis = (cb[0] + pb[0] + jb[0], cb[1] + pb[1] + jb[1])
                out.append(f"| tight | {obs} | {N} | {n} | {k} | {ts / sc.dt:.2f} Δt "
                           f"| {1e3 * tc:.0f} ms | {1e3 * cv[1]:.0f} ms ({cells}) "
                           f"| {1e3 * sh[1]:.0f} ms ({sh[0]}) "
                           f"| {1e3 * other[1]:.0f} ms ({other[0]}) "
                           f"| {1e3 * bis[1]:.0f} ms ({bis[0]}) | | | |")
            else:
                (ro, ch, so) = _profiled(
                    again, sampled_mod.sampled_rows, sampled_mod._check_draws,
                    sampled_mod.solve_data)
                v = d.verification
                bd = "" if v is None else f"; {v.bounded} of {v.draws} draws bounded"
                out.append(f"| sampled | {obs} | {N} | {n} | {k} | {ts / sc.dt:.2f} Δt "
                           f"| {1e3 * tc:.0f} ms | | | | | {1e3 * ro[1]:.0f} ms ({ro[0]}) "
                           f"| {1e3 * ch[1]:.0f} ms ({ch[0]}{bd}) "
                           f"| {1e3 * so[1]:.0f} ms ({so[0]}) |")
    return out


def _q(v: np.ndarray, p: float) -> float:
    return float(np.quantile(v, p)) if v.size else math.nan


def report(rows: list[dict], meta: str) -> str:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["mode"], r["observer"], int(r["N"]), int(r["n"]), str(r["budget_dt"]))
        groups.setdefault(key, []).append(r)
    lines = [
        "# Certified privacy in real time: the privacy agent's closed loop",
        "",
        meta,
        "",
        "Produced by `python benchmarks/bench_realtime.py`. One closed loop per row (seed 0, "
        "the privacy agent: objective \"privacy\"), `po.warm(sc)` before it; *step* is "
        "`Solution.time_used_s` (certificates + search + solve) in units of Δt = 0.1 s; "
        "*cert.* is `po.certificates()` timed afterwards on the same belief of the same step, "
        "and *ratio* the median of step / certificates (machine-independent: both measured in "
        "this process). *budget* is the time budget in Δt (blank: none). *cut* counts the "
        "steps the deadline cut, and what they returned: partial (a smaller, proven ball), "
        "track / previous (the fallback, not certified); *past the budget* is the largest "
        "step minus the budget (what ran after the deadline). Absolute times depend on the "
        "machine and its load; the ratios less so. A budgeted loop is its own closed loop: "
        "where the deadline cuts, the fallback or a smaller ball moves the agent elsewhere, "
        "often into states whose radius lies inside the range (the cover search then splits "
        "cells down to it; where the whole range qualifies a few rounds suffice), so its "
        "median is not the unbudgeted loop's with cuts added "
        "(docs/performance.md). *bounded* (sampled): of the check draws of the loop, how "
        "many their jittered bound decided without drawing the jitter (method.md §6.4).",
        "",
        "| mode | observer | N | n | budget | steps | median | p90 | p99 | max | past the budget"
        " (max) | cert. median | ratio | cut | partial | track | previous | certified/verified "
        "| bounded |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], k[3], k[4])):
        g = groups[key]
        dt = 0.1
        s = np.array([float(r["step_s"]) for r in g]) / dt
        c = np.array([float(r["certificates_s"]) for r in g])
        ratio = np.array([float(r["step_s"]) for r in g]) / c
        ratio = ratio[np.isfinite(ratio)]
        out = [r["outcome"] for r in g]
        cut = sum(int(r["budget_cut"]) for r in g)
        if key[0] == "tight":
            good = sum(1 for r in g if r["status"] == "optimal"
                       and str(r["tight_radius"]) not in ("", "nan"))
        elif key[0] == "sampled":
            good = sum(1 for r in g if str(r["verified"]) in ("1", "1.0", "True"))
        else:
            good = sum(1 for r in g if r["status"] == "optimal")
        over = "" if key[4] == "" else f"{max(0.0, s.max() - float(key[4])):.3f}"
        bounded = ""
        if key[0] == "sampled":
            num = lambda v: float(v) if str(v) not in ("", "nan") else 0.0  # noqa: E731
            drawn = sum(num(r.get("draws", "")) for r in g)
            bounded = f"{sum(num(r.get('bounded', '')) for r in g):.0f} of {drawn:.0f}"
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {key[4]} | {len(g)} "
            f"| {np.median(s):.3f} | {_q(s, 0.9):.3f} | {_q(s, 0.99):.3f} | {s.max():.3f} "
            f"| {over} "
            f"| {1e3 * np.nanmedian(c):.1f} ms | {np.median(ratio) if ratio.size else math.nan:.1f}"
            f" | {cut} | {out.count('partial')} | {out.count('track')} "
            f"| {out.count('previous')} | {good} | {bounded} |")
    return "\n".join(lines + targets(groups)) + "\n"


def targets(groups: dict[tuple, list[dict]]) -> list[str]:
    """The real-time targets, each read off the rows above: met or not, with its numbers."""
    def steps(mode: str, obs: str, N: int, n: int, budgeted: bool) -> np.ndarray | None:
        for key, g in groups.items():
            if key[:4] == (mode, obs, N, n) and (key[4] != "") == budgeted:
                return np.array([float(r["step_s"]) for r in g]) / 0.1
        return None

    def cuts(mode: str, obs: str, N: int, n: int) -> int:
        return sum(int(r["budget_cut"]) for key, g in groups.items()
                   if key[:4] == (mode, obs, N, n) and key[4] != "" for r in g)

    out = ["", "## The targets, measured", ""]
    for mode, obs in CONFIGS:
        free = steps(mode, obs, 1000, 2, False)
        cut = cuts(mode, obs, 1000, 2)
        if free is not None:
            ok = free.max() <= 1.0 and np.median(free) <= 0.1
            what = (f"without a budget every step ≤ {free.max():.2f} Δt "
                    f"({int((free > 1.0).sum())} of {free.size} over 1 Δt), median "
                    f"{np.median(free):.3f} Δt, p90 {_q(free, 0.9):.2f} Δt")
        else:
            b = steps(mode, obs, 1000, 2, True)
            if b is None:
                continue
            ok = cut == 0 and np.median(b) <= 0.1
            what = f"with the budget {cut} of {b.size} steps cut, median {np.median(b):.3f} Δt"
        out.append(f"- N = 10³, n = 2, {mode} against the {obs} observer (every step ≤ 1 Δt "
                   f"without a cut, median ≤ 0.1 Δt): {'met' if ok else 'not met'}; {what}.")
    for N, n in ((10_000, 2), (1000, 3)):
        for mode, obs in CONFIGS:
            b = steps(mode, obs, N, n, True)
            if b is None:
                continue
            p90 = _q(b, 0.9)
            free = steps(mode, obs, N, n, False)
            if free is None:
                out.append(f"- N = {N:,}, n = {n}, {mode} against the {obs} observer (p90 ≤ 1 "
                           f"Δt): {'met' if p90 <= 1.0 else 'not met'}; p90 {p90:.2f} Δt, "
                           f"{cuts(mode, obs, N, n)} of {b.size} steps cut by the budget.")
                continue
            f90 = _q(free, 0.9)
            verdict = ("met" if p90 <= 1.0 else "met without a budget" if f90 <= 1.0 else
                       "not met")
            out.append(f"- N = {N:,}, n = {n}, {mode} against the {obs} observer (p90 ≤ 1 Δt): "
                       f"{verdict}; without a budget p90 {f90:.2f} Δt ({int((free > 1).sum())} "
                       f"of {free.size} steps over 1 Δt); with it p90 {p90:.2f} Δt, "
                       f"{cuts(mode, obs, N, n)} of {b.size} steps cut (its own closed loop).")
    out += sampled_floor()
    out += ["- `certify` at N = 10⁴: `certify_report.md`; `pcbfopt mc --check tight` over "
            "2000 episodes, each step within the budget: `mc_tight_2d/`, `mc_tight_3d/` "
            "(`python benchmarks/run_all.py mc_tight`)."]
    return out


def sampled_floor() -> list[str]:
    """What the sampled step cannot go below on this machine: where every draw resamples, each
    of the K row draws and the first look's M₁ check draws takes the observer's jitter normals
    (N (n + 2)) and its fresh particles' numbers (F n normals, 3 F uniforms) from its own
    generator; at the rate numpy fills normals here, split over the two cores the draws use."""
    sc = scenario(2, 1000, "robust")
    from pcbfopt.pcbf.theorem2 import delta_f
    from pcbfopt.program.sampled import first_look

    pv = sc.privacy
    m1, _ = first_look(pv.verify_draws, 1.0 - (1.0 - pv.confidence) / pv.rounds,
                       delta_f(pv.delta1, pv.delta2))
    g = np.random.default_rng(0)
    t0 = time.perf_counter()
    g.standard_normal(2_000_000)
    ns = (time.perf_counter() - t0) / 2e6 * 1e9
    lines = []
    for N, n in ((1000, 2), (10_000, 2), (1000, 3)):
        F = round(sc.observer.fresh * N)
        per = (N - F) * (n + 2) + F * (n + 3)
        floor = (pv.samples + m1) * per * ns * 1e-9 / 2.0
        lines.append(f"- The sampled step's floor at N = {N:,}, n = {n}: (K + M₁) = "
                     f"{pv.samples} + {m1} draws × {per:,} random numbers each = "
                     f"{(pv.samples + m1) * per / 1e6:.1f} M numbers at {ns:.1f} ns each "
                     f"(numpy, measured here) on two cores: {floor / sc.dt:.2f} Δt before any "
                     "arithmetic, where every draw resamples and no check draw is bounded "
                     "(a bounded draw takes one uniform).")
    return lines


def read_rows() -> list[dict]:
    if not CSV.exists():
        return []
    with open(CSV, newline="") as f:
        return list(csv.DictReader(f))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--budget", type=float, default=1.0, help="time budget per step, in Δt")
    ap.add_argument("--N", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--n", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--modes", nargs="+", default=[m for m, _ in CONFIGS])
    ap.add_argument("--quick", action="store_true", help="10 steps, N = 1000, n = 2")
    ap.add_argument("--report", action="store_true", help="only rewrite the report")
    ap.add_argument("--breakdown", action="store_true",
                    help="only re-run tight and sampled at N = 1e3, n = 2 and rewrite the report "
                    "from the CSV with where their slowest steps' time goes")
    a = ap.parse_args(argv)
    meta = describe_machine("clarabel")
    if a.report:
        MD.write_text(report(read_rows(), meta))
        return 0
    if a.breakdown:
        for mode, obs in CONFIGS[1:]:
            po.warm(scenario(2, 1000, obs), [mode])
            run(mode, obs, 1000, 2, a.steps, a.budget)
        MD.write_text(report(read_rows(), meta) + "\n".join(breakdown(2)) + "\n")
        print(MD.read_text())
        return 0
    if a.quick:
        a.steps, a.N, a.n = 10, [1000], [2]
    CSV.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t_all = time.perf_counter()
    for n in a.n:
        for mode, obs in CONFIGS:
            if mode not in a.modes:
                continue
            po.warm(scenario(n, 1000, obs), [mode])
            plan = [(N, a.budget) for N in a.N]
            if n == 2:  # the no-cut target, and N = 10⁴'s speed: without a budget
                plan += [(N, None) for N in a.N if N in (1000, 10_000)]
            for N, b in plan:
                t0 = time.perf_counter()
                rows += run(mode, obs, N, n, a.steps, b)
                print(f"{mode:10s} {obs:10s} N={N:6d} n={n} budget={b}: "
                      f"{time.perf_counter() - t0:.1f} s", flush=True)
    with open(CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    extra = breakdown(2)
    MD.write_text(report(rows, meta + f" Whole benchmark: {time.perf_counter() - t_all:.0f} s.")
                  + "\n".join(extra) + "\n")
    print(MD.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
