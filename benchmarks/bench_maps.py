"""Feasibility-map speed: a 500 × 500 analytic map of one step at N = 10⁴ (target ≤ 2 s).

The default scenario with N = 10⁴ particles (N0 = 5000): the observer watches the reference
line (y = x + noise, seeded) for 20 steps; the map is then taken at that step over
β ∈ geomspace(0.1, 10⁴, 500) (``budget="beta"``) × ϱ(t_{k+1}) ∈ linspace(0, 3, 500).

Timed (medians over ``--repeats`` runs, after one warm-up call that compiles/loads numba's
cached kernels; the cold first call in a fresh process is reported on its own):

- ``certificates``: :func:`pcbfopt.pcbf.step.certificates` (one pass over the particles);
- ``map (from z, pred)``: :func:`pcbfopt.analysis.maps.feasibility_map` end to end, certificates
  included — the number the target is about;
- ``map (given certs)``: the same with the certificates passed in (the grid alone);
- the same map for the other analytic configurations (mode paper, interpolation family,
  linearised privacy), and with ``out=`` (per-block ``.npz`` files written as they finish).

Run: ``python benchmarks/bench_maps.py [--repeats 7] [--out benchmarks/results/maps_report.md]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pcbfopt.analysis.maps import MapGrid, MapRun, feasibility_map  # noqa: E402
from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.observer.belief import Belief  # noqa: E402
from pcbfopt.observer.filter import predict, step  # noqa: E402
from pcbfopt.pcbf.step import certificates  # noqa: E402
from pcbfopt.scenario import Scenario  # noqa: E402

SIZE = 500
N = 10_000
TARGET_S = 2.0


def make_step(N: int = N, steps: int = 20, seed: int = 0):
    """(sc, z, pred, x, t) after ``steps`` observer steps along the reference line."""
    sc = Scenario.default().with_(observer={"N": N, "N0": N // 2})
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(sc.Delta)
    x = sc.agent.x0.copy()
    z = Belief.initial(sc, x + L @ rng.standard_normal(sc.n), rng)
    t = 0.0
    for k in range(1, steps + 1):
        t = k * sc.dt
        x = sc.reference(t)
        z = step(z, x + L @ rng.standard_normal(sc.n), sc, rng)
    return sc, z, predict(z, sc, rng), x, t


def timed(fn, repeats: int) -> tuple[float, float]:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


COLD = """
import time, sys
sys.path.insert(0, {here!r})
from bench_maps import make_step, SIZE
import numpy as np
sc, z, pred, x, t = make_step()
from pcbfopt.analysis.maps import MapGrid, feasibility_map
t0 = time.perf_counter()
m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=np.geomspace(0.1, 1e4, SIZE),
                    rhos=np.linspace(0, 3, SIZE)), privacy="certified")
print(time.perf_counter() - t0)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out",
                    default=str(Path(__file__).resolve().parent / "results" / "maps_report.md"))
    args = ap.parse_args()

    sc, z, pred, x, t = make_step()
    betas = np.geomspace(0.1, 1e4, SIZE)
    rhos = np.linspace(0.0, 3.0, SIZE)
    grid = MapGrid(betas=betas, rhos=rhos)
    cold = float(subprocess.run(
        [sys.executable, "-c", COLD.format(here=str(Path(__file__).resolve().parent))],
        capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])

    c = certificates(z, pred, sc, x=x, t=t)
    feasibility_map(z, pred, sc, x, t, grid=grid, privacy="certified")  # warm-up
    rows = []

    def row(label, fn, target=False):
        med, best = timed(fn, args.repeats)
        rows.append((label, med, best, target))
        print(f"{label:<58} median {med * 1e3:8.1f} ms   min {best * 1e3:8.1f} ms")

    row("certificates (N = 10⁴)", lambda: certificates(z, pred, sc, x=x, t=t))
    row("map 500×500 from (z, pred): sound, certified, free",
        lambda: feasibility_map(z, pred, sc, x, t, grid=grid,
                                privacy="certified"), target=True)
    row("map 500×500 given certs: sound, certified, free",
        lambda: feasibility_map(z, pred, sc, x, t, grid=grid, certs=c,
                                privacy="certified"))
    cp = certificates(z, pred, sc, x=x, t=t, mode="paper")
    row("map 500×500 given certs: paper, certified, free",
        lambda: feasibility_map(z, pred, sc, x, t, grid=grid, certs=cp,
                                mode="paper", privacy="certified"))
    row("map 500×500 given certs: sound, certified, interpolation",
        lambda: feasibility_map(z, pred, sc, x, t, grid=grid, certs=c,
                                privacy="certified", family="interpolation"))
    row("map 500×500 from (z, pred): sound, linearised, free",
        lambda: feasibility_map(z, pred, sc, x, t, grid=grid,
                                privacy="linearised"))
    with tempfile.TemporaryDirectory() as tmp:
        k = [0]

        def with_out():
            k[0] += 1
            feasibility_map(z, pred, sc, x, t, grid=grid, certs=c,
                            privacy="certified", run=MapRun(out=Path(tmp) / f"run{k[0]}"))

        row("map 500×500 given certs, out= folder (8 block files + map.npz)", with_out)

    m = feasibility_map(z, pred, sc, x, t, grid=grid,
                        privacy="certified")
    target_med = next(r[1] for r in rows if r[3])
    lines = [
        "# Feasibility-map benchmark",
        "",
        "Generated by `python benchmarks/bench_maps.py`. One step of the default scenario with "
        f"N = {N} particles (N0 = {N // 2}), after 20 observer steps along the reference line; "
        f"grid {SIZE} × {SIZE}: β ∈ geomspace(0.1, 10⁴) (`budget=\"beta\"`) × ϱ(t_{{k+1}}) ∈ "
        f"linspace(0, 3). Medians (and minima) over {args.repeats} runs after one warm-up call.",
        "",
        "## Machine",
        "",
        describe_machine("matplotlib", "joblib", "clarabel"),
        "",
        "## Results",
        "",
        "| what | median ms | min ms |",
        "|---|---|---|",
        *[f"| {label} | {med * 1e3:.1f} | {best * 1e3:.1f} |" for label, med, best, _ in rows],
        f"| cold first call in a new process (imports, numba cache load, certificates, map) | "
        f"{cold * 1e3:.1f} | — |",
        "",
        f"Target: a {SIZE}×{SIZE} analytic map for one step at N = 10⁴ in ≤ "
        f"{TARGET_S:g} s — **{'met' if target_med <= TARGET_S else 'missed'}** "
        f"({target_med:.3f} s warm, {cold:.3f} s cold).",
        "",
        "Why it is fast: the certificates are one pass over the particles; the grid needs one "
        "call of `privacy_radius` and `mu_interval` per β and of `mu_max` per ϱ (1 000 scalar "
        "calls), and every cell is a numpy expression over the (500, 500) arrays.",
        "",
        f"At this step b(z) = {c['b']:.3f}, ψ = {c['psi']:.1f}, Δ_r = {c['Delta_r']:.3f}; "
        f"{100 * float(m.program.mean()):.1f} % of the cells have a non-empty program and "
        f"{100 * float(m.verdict.mean()):.1f} % pass every check (Theorem 2 also needs "
        "β ≤ b(z)).",
        "",
    ]
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
