"""Benchmark of one sampled step (method.md §6.4 "sampled"): rows, solve, check and their total.

On the built-in step (the scenario's seeded tracking run at t*/2, :func:`builtin_step`) with N
particles (N0 = N/2, or the scenario's N0 = 500 with ``--N0 default``), against the robust
observer (systematic resampling, jitter 0.1) and the paper observer (the paper's scheme, no
jitter), one round of :func:`solve_sampled`'s work:

rows   ``sampled_rows``: K draws of the observer's whole step at u_nom, b(z'_i) and ∇b♯(y_i);
solve  the step program with the K rows (``solve_data``, the scenario's backend);
check  ``draw_steps`` at the solution with M fresh draws and ``verdict``.

Each engine of :func:`pcbfopt.pcbf.sampled.draw_steps` on the same draws in the same run,
interleaved (the machine is shared and noisy; the minimum over the repetitions is kept):
"numba" (the default), "numpy" (its reference) and "observer" (the observer's own update and
resample per triggered draw: the path before the kernels). Prints a CSV; ``--report`` writes
the Markdown table with the machine.

    python benchmarks/bench_sampled.py [--N 1000 10000 100000] [--KM 200,500 50,230 400,1000]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

import pcbfopt as po
from pcbfopt.experiments.builtin import builtin_step
from pcbfopt.experiments.simulate import paper_observer, robust_observer
from pcbfopt.pcbf.sampled import draw_steps, sampled_rows, verdict
from pcbfopt.program.builder import scenario_settings, step_data
from pcbfopt.program.dispatch import solve_data

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pcbfopt.bench.machine import describe_machine  # noqa: E402

OBSERVERS = {"robust": robust_observer, "paper": paper_observer}
COLUMNS = ["observer", "N", "N0", "K", "M", "engine", "rows_s", "solve_s", "check_s", "total_s",
           "resampled_rows", "resampled_check", "normals_s", "reps"]


def normal_seconds(count: int) -> float:
    """Seconds numpy's Generator takes for ``count`` standard normals here and now (the jitter's
    normals of the triggered draws: what the observer's own resampling draws, a floor)."""
    g, buf = np.random.default_rng(0), np.empty(40000)
    best = min(_timed(lambda: g.standard_normal(out=buf)) for _ in range(7))
    return best / buf.size * count


def _timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def one_step(z, pred, sc, x, t, K, M, engine, seed):
    """(rows, solve, check seconds, fraction resampled in the rows, in the check)."""
    rng = np.random.default_rng(seed)
    d0 = step_data(z, pred, sc, x, t, None, privacy="sampled")
    level = d0.alpha * d0.b
    t0 = time.perf_counter()
    G, h, dr = sampled_rows(z, pred, sc, x, t, d0.u_nom, rng, K, level=level, engine=engine)
    t1 = time.perf_counter()
    sol = solve_data(dataclasses.replace(d0, rows=(G, h)), sc.solver.backend,
                     **scenario_settings(sc, {}))
    t2 = time.perf_counter()
    u = d0.u_nom if sol.u is None else sol.u
    vd = draw_steps(z, pred, sc, x, t, u, M, rng, engine=engine)
    verdict(vd, level, 0.99, sc)
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2, float(dr.resampled.mean()), float(vd.resampled.mean())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--KM", nargs="+", default=["200,500"],
                    help="K,M pairs; the first at every N, the others at N = 1e4")
    ap.add_argument("--observers", nargs="+", default=["robust", "paper"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--N0", choices=["half", "default"], default="half",
                    help="N0 = N/2 (resampling on most draws) or the scenario's 500")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--report", default=None)
    a = ap.parse_args()
    km = [tuple(int(v) for v in p.split(",")) for p in a.KM]
    rows = []
    print(",".join(COLUMNS), flush=True)
    for obs in a.observers:
        for N in a.N:
            ob = {"N": N, "N0": N // 2} if a.N0 == "half" else {"N": N}
            sc = OBSERVERS[obs](po.Scenario.from_dict({"observer": ob}))
            z, pred, x, t, _ = builtin_step(sc)
            pairs = km if N == 10000 else km[:1]
            for K, M in pairs:
                engines = ["numba", "observer"] + (["numpy"] if N <= 10000 else [])
                if (K, M) != km[0]:
                    engines = ["numba"]
                reps = a.reps if N <= 10000 else 1
                one_step(z, pred, sc, x, t, 8, 8, "numba", 0)  # compile, warm the caches
                best: dict[str, list] = {}
                for r in range(reps):  # interleaved: the engines see the same load
                    for e in engines:
                        res = one_step(z, pred, sc, x, t, K, M, e, seed=100 + r)
                        old = best.get(e)
                        if old is None or sum(res[:3]) < sum(old[:3]):
                            best[e] = list(res)
                for e in engines:
                    rs, ss, cs, fr, fc = best[e]
                    jit = N * (sc.n + 2) if sc.observer.jitter > 0 else 0
                    floor = normal_seconds(int(round((fr * K + fc * M) * jit)))
                    row = [obs, N, sc.observer.N0, K, M, e, rs, ss, cs, rs + ss + cs, fr, fc,
                           floor, reps]
                    rows.append(row)
                    print(",".join(f"{v:.4f}" if isinstance(v, float) else str(v) for v in row),
                          flush=True)
    if a.csv:
        with open(a.csv, "w") as f:
            f.write(",".join(COLUMNS) + "\n")
            for row in rows:
                f.write(",".join(f"{v:.5g}" if isinstance(v, float) else str(v) for v in row)
                        + "\n")
    if a.report:
        write_report(a.report, rows, " ".join(sys.argv[1:]))


def write_report(path: str, rows: list, args: str) -> None:
    """The Markdown report of the run: per (observer, N, N0, K, M) each engine's times, the
    jitter normals' floor, the speed-up of numba over the observer path, and the target."""
    old = {tuple(r[:5]): r[9] for r in rows if r[5] == "observer"}
    lines = [
        '# One sampled step: rows, solve, check (method.md §6.4 "sampled")',
        "",
        f"Produced by `python benchmarks/bench_sampled.py {args}`. The built-in step (the "
        "scenario's seeded tracking run at t*/2, n = 2) with N particles; one round of the "
        "sampled step: **rows** = `sampled_rows` (K draws of the observer's whole step at "
        "u_nom, b(z'_i) and ∇b♯(y_i)), **solve** = the step program with the K rows, **check** "
        "= `draw_steps` at the solution with M fresh draws and the verdict. The engines of "
        "`draw_steps` on the same draws in the same run, interleaved, the least time over the "
        "repetitions: **numba** (the default), **numpy** (its reference, the same algorithm) "
        "and **observer** (the observer's own `update` and `resample` per triggered draw). "
        "*normals ms*: numpy's generator alone, timed in the same run, for the jitter normals "
        "of the triggered draws (N(n + 2) a draw): no engine that draws them goes below it.",
        "",
        describe_machine("clarabel"),
        "",
        "| observer | N | N0 | K | M | engine | rows ms | solve ms | check ms | total ms | "
        "resampled (rows / check) | normals ms | × observer path |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = old.get(tuple(r[:5]))
        sp = f"{ref / r[9]:.1f}" if ref and r[5] != "observer" else ""
        lines.append(f"| {r[0]} | {r[1]:g} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | "
                     f"{1e3 * r[6]:.1f} | {1e3 * r[7]:.1f} | {1e3 * r[8]:.1f} | "
                     f"{1e3 * r[9]:.1f} | {r[10]:.2f} / {r[11]:.2f} | {1e3 * r[12]:.1f} | "
                     f"{sp} |")
    at = [r for r in rows if r[0] == "robust" and r[1] == 10000 and r[5] == "numba"
          and (r[3], r[4]) == (200, 500)]
    if at:
        r = at[0]
        ok = "met" if r[9] <= 0.1 else "not met"
        lines += ["", f"Target: one sampled step at N = 10⁴ ≤ 100 ms also where most draws "
                  f"resample (robust observer, N0 = {r[2]}, {r[10]:.0%} / {r[11]:.0%} of the "
                  f"draws resample): **{ok}**, {1e3 * r[9]:.0f} ms; the jitter normals alone "
                  f"take {1e3 * r[12]:.0f} ms of numpy's generator, the rest is the draws' "
                  "arithmetic (the update, the resampling and b(z') over N particles a draw)."]
    Path(path).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
