"""Benchmark of po.certify and pcbf.tight.tight_ball
(method.md §6.1) on beliefs along a tracking run.

For N in 1e3, 1e4, 1e5 and n = 2, 3: run the consistent filter under the tracking controller,
keep the beliefs at a few times, and at each
- certify the noise ball of the tracking control (tol 1e-3; warm, best of 3, numba's default
  threads unless --threads) and time po.certificates at the
  same step (the ratio certify / certificates is what to compare across machines: both run in
  the same process, side by side, so the machine's load cancels);
- run tight_ball (centre ȳ, level α b(z), rho_max = ‖ȳ − x_q‖ + env_r, Δ_r the worst case over
  the ball) and report its time, certify_ball calls and the radius.
Prints CSV rows (and writes them with --out; the Markdown report with --report).

``--against REV``: instead, time certify_ball of git revision REV's pcbf/certify.py and its
kernel _compiled/certify.py (loaded as modules next to the current ones) and the current one
side by side on the same beliefs (numba's default threads, or ``--threads``), alternating, best
of ``--repeat``; prints the two times, their ratio, and the cells and lower bounds of both
(they must agree).

    python benchmarks/bench_certify.py [--N 1000 10000] [--n 2 3] [--times 1 3 5 7 9]
        [--alpha 0.5] [--out benchmarks/results/certify_results.csv]
        [--report benchmarks/results/certify_report.md] [--against HEAD~1 --repeat 5]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import sys
import time
from pathlib import Path

import numpy as np

import pcbfopt as po
from pcbfopt.bench.machine import describe_machine
from pcbfopt.experiments import SimulationSettings
from pcbfopt.experiments.simulate import simulate
from pcbfopt.pcbf.tight import TightSearch, tight_ball

COLUMNS = ("n,N,t,particles,cells,seconds,gap,converged,lower,upper,certificates_s,ratio,"
           "tight_s,tight_evals,tight_radius,tight_Delta_r,tight_reason")


def scenario(n: int, N: int) -> po.Scenario:
    d: dict = {"observer": {"N": N, "N0": N // 2}}
    if n == 3:
        d.update(domain={"n": 3}, agent={"x0": [-4.0, -3.0, -2.0]}, task={"goal": [6.0, 4.0, 2.0]})
    return po.Scenario.from_dict(d)


def snapshots(n: int, N: int, times):
    """(sc, t, z_k, x_k, u_t, pred) at the given times of the seeded tracking run."""
    sc = scenario(n, N)
    res = simulate(sc, SimulationSettings(controller="track", seed=0, exact_kl_every=0),
                   snapshot_times=times)
    for t, z in res.snapshots:
        k = int(round(t / sc.dt))
        x = np.array([res.log[f"x{i}"][k] for i in range(n)])
        u = (sc.reference(t + sc.dt) - x) / sc.dt
        yield sc, t, z, x, u, po.predict(z, sc, np.random.default_rng(0))


def rows(n: int, N: int, times, tol: float, max_cells: int, alpha: float,
         tight_max_N: int):
    for sc, t, z, x, u, pred in snapshots(n, N, times):
        certs = po.certificates(z, pred, sc, x, t)  # warm (numba, caches)
        t0 = time.perf_counter()
        for _ in range(3):
            po.certificates(z, pred, sc, x, t)
        tc = (time.perf_counter() - t0) / 3
        po.certify(z, pred, sc, x=x, t=t, u=u, tol=tol, max_cells=max_cells)  # warm (numba)
        best = np.inf
        for _ in range(3):  # best of 3: the first call of a process loads the kernels
            cert = po.certify(z, pred, sc, x=x, t=t, u=u, tol=tol, max_cells=max_cells)
            best = min(best, cert.seconds)
        cert = dataclasses.replace(cert, seconds=best)
        c = np.array(certs.chebyshev_center)
        rho_max = float(np.linalg.norm(c - np.array(certs.envelope_center))
                        + certs.envelope_radius)
        head = (f"{n},{N},{t:g},{cert.particles},{cert.cells},{cert.seconds:.4f},"
                f"{cert.gap:.2e},{int(cert.converged)},{cert.lower_bound:.5f},"
                f"{cert.upper_bound:.5f},{tc:.5f},{cert.seconds / tc:.1f}")
        if N > tight_max_N:
            yield head + ",,,,,not run"
            continue
        tb = tight_ball(z, pred, sc, centre=c, level=alpha * certs.b, rho_max=rho_max, certs=certs,
                        search=TightSearch(max_cells=max_cells))
        reason = "" if tb.reason is None else tb.reason.split(":")[0]
        yield (f"{head},{tb.seconds:.4f},"
               f"{tb.evaluations},{'' if tb.radius is None else f'{tb.radius:.4f}'},"
               f"{'' if tb.Delta_r is None else f'{tb.Delta_r:.3f}'},{reason}")


def load_revision(rev: str):
    """pcbfopt/pcbf/certify.py at git revision ``rev`` as a module (its imports: the current
    pcbfopt)."""
    import importlib.util
    import pathlib
    import subprocess
    import sys
    import tempfile

    root = pathlib.Path(__file__).resolve().parent.parent
    tmp = pathlib.Path(tempfile.mkdtemp())

    def load(path_in_repo: str, name: str, edit=lambda t: t):
        src = subprocess.run(["git", "show", f"{rev}:{path_in_repo}"], cwd=root, check=True,
                             capture_output=True, text=True).stdout
        path = tmp / f"{name}.py"
        path.write_text(edit(src))
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses look their module up there
        spec.loader.exec_module(mod)
        return mod

    load("pcbfopt/_compiled/certify.py", "certify_prev_kernel")  # REV's kernel, too
    return load("pcbfopt/pcbf/certify.py", "certify_prev", lambda t: t.replace(
        "from pcbfopt._compiled import certify as _k", "import certify_prev_kernel as _k"))


AB_COLUMNS = "n,N,t,previous_ms,now_ms,speedup,cells_prev,cells_now,lower_prev,lower_now"


def ab_rows(n: int, N: int, times, tol: float, max_cells: int, prev, repeat: int):
    from pcbfopt.pcbf import certify as now

    for sc, t, z, x, u, pred in snapshots(n, N, times):
        c = x + sc.dt * u
        e = po.certify(z, pred, sc, x=x, t=t, u=u).radius
        best = {"prev": np.inf, "now": np.inf}
        out = {}
        for i in range(repeat + 1):  # the first round warms both
            for name, mod in (("prev", prev), ("now", now)):
                t0 = time.perf_counter()
                out[name] = mod.certify_ball(z, pred, sc, c, e, tol=tol, max_cells=max_cells)
                if i:
                    best[name] = min(best[name], time.perf_counter() - t0)
        yield (f"{n},{N},{t:g},{1e3 * best['prev']:.1f},{1e3 * best['now']:.1f},"
               f"{best['prev'] / best['now']:.2f},{out['prev'].cells},{out['now'].cells},"
               f"{out['prev'].lower_bound:.6f},{out['now'].lower_bound:.6f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--n", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--times", type=float, nargs="+", default=[1.0, 3.0, 5.0, 7.0, 9.0])
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--max-cells", type=int, default=20000)
    ap.add_argument("--alpha", type=float, default=0.5)
    ap.add_argument("--out", default=None)
    ap.add_argument("--report", default=None)
    ap.add_argument("--tight-max-N", type=int, default=10_000,
                    help="run tight_ball only where N is at most this (a tight search is "
                    "seconds to minutes a step above 1e4: left out to keep the run short)")
    ap.add_argument("--against", default=None)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        import numba

        numba.set_num_threads(a.threads)
    if a.against:
        prev = load_revision(a.against)
        print(AB_COLUMNS, flush=True)
        for n in a.n:
            for N in a.N:
                for row in ab_rows(n, N, a.times, a.tol, a.max_cells, prev, a.repeat):
                    print(row, flush=True)
        return
    out = [COLUMNS]
    print(COLUMNS, flush=True)
    for n in a.n:
        for N in a.N:
            for row in rows(n, N, a.times, a.tol, a.max_cells, a.alpha, a.tight_max_N):
                print(row, flush=True)
                out.append(row)
    if a.out:
        with open(a.out, "w") as f:
            f.write("\n".join(out) + "\n")
    if a.report:
        Path(a.report).write_text(report("\n".join(out), " ".join(sys.argv[1:]), a))


#: below this many (cell, particle) pairs the report leaves "ns a pair" blank
_PAIRS_SHOWN = 100_000


def report(text: str, args: str, a) -> str:
    """The Markdown report of one run's rows (``text``: the CSV)."""
    rows = list(csv.DictReader(io.StringIO(text)))
    head = [
        "# certify and privacy \"tight\" on beliefs along a tracking run (method.md §6.1, §6.3)",
        "",
        f"Produced by `python benchmarks/bench_certify.py {args}` (rows: `certify_results.csv`)."
        " Beliefs of the default scenario's seeded tracking run (N0 = N/2, paper resampling) "
        "at the times t. *certify*: `po.certify` of the noise ball of the tracking control "
        f"(gap tolerance {a.tol:g} nats, at most {a.max_cells:,} cells; warm, best of 3); "
        "*cert.* `po.certificates()` of the same step, measured beside it, and *ratio* "
        "certify / certificates (the machine's speed cancels). *ns a pair*: certify's time "
        "over cells × particles, what each cell costs per particle it bounds (blank below "
        f"{_PAIRS_SHOWN:,} pairs, where the call's fixed costs dominate). *tight*: "
        f"`tight_ball` with centre ȳ, level {a.alpha:g} b(z), rho_max = ‖ȳ − x_q‖ + env_r and "
        "the drop paired with b♯ per cell (the default); its time, its questions (certify_ball "
        "calls and drop searches) and the radius, at N ≤ "
        f"{a.tight_max_N:,} (above, seconds to minutes a step: left out to keep the run "
        "short).",
        "",
        describe_machine("clarabel"),
        "",
        "| n | N | t | particles | cells | certify ms | ns a pair | gap | cert. ms | ratio | "
        "tight ms | tight questions | ρ_tight | Δ_r |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        sec, cells, parts = float(r["seconds"]), int(r["cells"]), int(r["particles"])
        tight_ms = f"{1e3 * float(r['tight_s']):.0f}" if r["tight_s"] else "not run"
        radius = r["tight_radius"] or ("" if not r["tight_s"] else f"— {r['tight_reason']}")
        pair = (f"{1e9 * sec / (cells * parts):.0f}" if cells * parts >= _PAIRS_SHOWN
                else "")
        head.append(
            f"| {r['n']} | {int(r['N']):,} | {r['t']} | {parts:,} | {cells:,} | "
            f"{1e3 * sec:.1f} | {pair} | {float(r['gap']):.1e} | "
            f"{1e3 * float(r['certificates_s']):.2f} | {r['ratio']} | "
            f"{tight_ms} | "
            f"{r['tight_evals']} | "
            f"{radius} | "
            f"{r['tight_Delta_r'] or '—'} |")
    at = [float(r["seconds"]) for r in rows if r["n"] == "2" and r["N"] == "10000"]
    if at:
        worst = max(at)
        ok = "met" if worst <= 0.020 else "not met"
        head += ["", f"Target `certify` ≤ 20 ms at N = 10⁴, n = 2: **{ok}** — {1e3 * min(at):.1f}"
                 f"–{1e3 * worst:.1f} ms over the {len(at)} times (each cell costs the pass "
                 "over its particles: fewer cells, from bounds that hold up on coarse cells, or "
                 "cheaper pairs would move it)."]
    return "\n".join(head) + "\n"


if __name__ == "__main__":
    main()
