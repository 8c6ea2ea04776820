"""Benchmark of po.certify (SPEC §I) on beliefs along a tracking run of the default scenario.

For N in 1e3, 1e4, 1e5 and n = 2, 3: run the consistent filter under the tracking controller,
keep the beliefs at a few times, and at each certify the noise ball of the tracking control
(tol 1e-3) and time po.certificates at the same step. Prints one row a (N, n, t).

    python benchmarks/bench_certify.py [--N 1000 10000] [--n 2 3] [--times 1 3 5 7 9]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import pcbfopt as po
from pcbfopt.experiments.simulate import simulate


def scenario(n: int, N: int) -> po.Scenario:
    d: dict = {"observer": {"N": N, "N0": N // 2}}
    if n == 3:
        d.update(domain={"n": 3}, agent={"x0": [-4.0, -3.0, -2.0]}, task={"goal": [6.0, 4.0, 2.0]})
    return po.Scenario.from_dict(d)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--n", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--times", type=float, nargs="+", default=[1.0, 3.0, 5.0, 7.0, 9.0])
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--max-cells", type=int, default=20000)
    a = ap.parse_args()
    print("n,N,t,particles,cells,seconds,gap,converged,lower,upper,certificates_s,ratio")
    for n in a.n:
        for N in a.N:
            sc = scenario(n, N)
            res = simulate(sc, controller="track", seed=0, snapshot_times=a.times,
                           exact_kl_every=0)
            for t, z in res.snapshots:
                k = int(round(t / sc.dt))
                x = np.array([res.log[f"x{i}"][k] for i in range(n)])
                u = (sc.reference(t + sc.dt) - x) / sc.dt
                pred = po.predict(z, sc, np.random.default_rng(0))
                po.certificates(z, pred, sc, x, t)  # warm (numba, caches)
                t0 = time.perf_counter()
                for _ in range(3):
                    po.certificates(z, pred, sc, x, t)
                tc = (time.perf_counter() - t0) / 3
                cert = po.certify(z, pred, sc, x=x, t=t, u=u, tol=a.tol, max_cells=a.max_cells)
                print(f"{n},{N},{t:g},{cert.particles},{cert.cells},{cert.seconds:.4f},"
                      f"{cert.gap:.2e},{int(cert.converged)},{cert.lower_bound:.5f},"
                      f"{cert.upper_bound:.5f},{tc:.5f},{cert.seconds / tc:.1f}", flush=True)


if __name__ == "__main__":
    main()
