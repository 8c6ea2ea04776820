"""tight's drop over the ball, worst cases apart against paired per cell, beside the per-y oracle.

The tight agent (objective "privacy", privacy "tight", fallback to tracking; each step with a
deadline ``--budget``) runs ``--horizon`` seconds at α against the systematic observer without
jitter and with 5 % fresh particles. At every ``--every``-th
state of its run, with the same α, on the ball tight must certify, B(ȳ, ρ_need + e) (ρ_need =
max(0, ‖ȳ − x_q‖ − env_r), env_r ≥ 0):

- ``oracle_y``: the per-y pairing — min over dense points y of the ball (uniform inside, on the
  sphere, the centre: POINTS of them) of b♯(y) − Δ_r(y) (barrier_sharp and Lemma 2 at each
  point) ≥ α b(z): what a perfect certificate of Lemma 2's statement allows (an upper value of
  the true minimum, so an optimistic oracle);
- ``oracle_apart``: min b♯ − max Δ_r over the same points ≥ α b(z) (the best the worst cases
  taken apart can do);
- ``tight_ball`` / ``tight_cells``: tight_ball with ``delta_r="ball"`` (what tight did: L − the
  worst Δ_r over the ball) and ``"cells"`` (the default: paired per cell) reaches ρ_need.

Counted: snapshots each allows; tight ∧ ¬oracle_y must be 0 (a certificate the sampling
refutes). Rows appended to ``paired_results.csv`` as computed (a rerun skips the states it
finds); ``paired_report.md`` rewritten at the end (``--report``: from the CSV alone).

Run: ``python benchmarks/bench_paired.py [--seeds 0 1] [--every 2] [--alpha 0.5]
[--horizon 4] [--budget 0.3]``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_claims import POINTS, _ball_points, envelope_ball  # noqa: E402  (the oracle's points)

from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.scenario import Scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
CSV = HERE / "results" / "paired_results.csv"
REPORT = HERE / "results" / "paired_report.md"
COLUMNS = ["alpha", "seed", "k", "t", "b", "level", "rho_need", "env_ok", "dense_min_sharp",
           "dense_max_drop", "dense_min_paired", "oracle_y", "oracle_apart", "tight_ball",
           "tight_cells", "radius_ball", "radius_cells", "paired_used", "seconds_ball",
           "seconds_cells"]


def scenario(alpha: float, budget: float) -> Scenario:
    """The tight agent's scenario; its steps keep a deadline of ``budget`` seconds (the run
    only makes the states; each state is then evaluated without one)."""
    return Scenario.default().with_(
        observer={"resampling": "systematic", "jitter": 0.0, "fresh": 0.05},
        privacy={"objective": "privacy", "privacy": "tight", "alpha": alpha},
        solver={"time_budget": budget})


def state_row(z, pred, sc, x, t, alpha: float, rng) -> dict:
    from pcbfopt.pcbf.lemma2 import Delta_r
    from pcbfopt.pcbf.sharp import barrier_sharp
    from pcbfopt.pcbf.tight import TightSearch, tight_ball
    from pcbfopt.program.builder import step_data

    d = step_data(z, pred, sc, x, t, mode="sound", privacy="certified", budget="alpha",
                  alpha=alpha)
    dist, need, env_ok = envelope_ball(d)
    level = alpha * d.b
    P = _ball_points(rng, np.asarray(d.ybar, float), need + d.e, sc.n, POINTS)
    bs = barrier_sharp(z, pred, P, sc, kind=d.bound)
    dr = np.array([Delta_r(z, pred, sc, p, mode=d.mode, bound=d.bound).value for p in P])
    row = {"b": d.b, "level": level, "rho_need": need, "env_ok": int(env_ok),
           "dense_min_sharp": float(bs.min()), "dense_max_drop": float(dr.max()),
           "dense_min_paired": float((bs - dr).min())}
    row["oracle_y"] = int(env_ok and row["dense_min_paired"] >= level)
    row["oracle_apart"] = int(env_ok and row["dense_min_sharp"] - row["dense_max_drop"] >= level)
    for how in ("ball", "cells"):
        t0 = time.perf_counter()
        tb = tight_ball(z, pred, sc, centre=d.ybar, level=level, rho_max=dist + max(d.env_r, 0.0),
                        certs=d.certs, search=TightSearch(delta_r=how))
        row[f"seconds_{how}"] = time.perf_counter() - t0
        row[f"tight_{how}"] = int(env_ok and tb.radius is not None
                                  and tb.radius >= need - 1e-12)
        row[f"radius_{how}"] = tb.radius
        if how == "cells":
            row["paired_used"] = int(tb.paired is not None)
    return row


def run(seeds, every: int, alpha: float, horizon: float, budget: float) -> None:
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.observer.filter import predict

    done = set()
    if CSV.exists():
        with CSV.open() as f:
            done = {(float(r["alpha"]), int(r["seed"]), int(r["k"])) for r in csv.DictReader(f)}
    new = not CSV.exists()
    sca = scenario(alpha, budget)
    K = int(round(horizon / sca.dt))
    with CSV.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        for seed in seeds:
            if all((alpha, seed, k) in done for k in range(0, K, every)):
                continue
            res = simulate(sca, SimulationSettings(controller="program", seed=seed,
                                                   exact_kl_every=0, horizon=horizon),
                           snapshot_times=[k * sca.dt for k in range(0, K, every)])
            X = res.vector("x")
            rng = np.random.default_rng(seed)
            for tk, z in res.snapshots:
                k = int(round(tk / sca.dt))
                pred = predict(z, res.scenario, rng)
                if (alpha, seed, k) in done:
                    continue
                row = state_row(z, pred, res.scenario, X[k].copy(), float(tk), alpha,
                                np.random.default_rng([seed, k, 11]))
                row.update(alpha=alpha, seed=seed, k=k, t=float(tk))
                w.writerow(row)
                f.flush()
                print(f"seed {seed} k {k}: oracle_y {row['oracle_y']} apart "
                      f"{row['oracle_apart']} ball {row['tight_ball']} cells "
                      f"{row['tight_cells']} ({row['seconds_cells']:.1f} s)", flush=True)


def report() -> str:
    with CSV.open() as f:
        rows = list(csv.DictReader(f))
    lines = ["# tight's resampling drop: worst cases apart, paired per cell, and the per-y oracle",
             "", f"Generated by `python benchmarks/bench_paired.py` (raw rows "
             f"`{CSV.name}`). {describe_machine()}", "",
             "The tight agent at α against the systematic observer without jitter, 5 % fresh "
             "particles (default scenario otherwise: n = 2, N = 1000, N0 = 500, δ1 = δ2 = "
             "0.01); every snapshot of its runs on the ball B(ȳ, ρ_need + e). oracle (per y): "
             f"min over {POINTS + 1} dense points of b♯(y) − Δ_r(y) ≥ α b(z); oracle (apart): "
             "min b♯ − max Δ_r over the same points. tight (ball): L − the worst Δ_r over the "
             "ball; tight (cells): the default, the drop paired with b♯ per cell.", "",
             "| α | snapshots | oracle (per y) | oracle (apart) | tight (ball) | tight (cells) "
             "| cells / oracle | tight ∧ ¬oracle | median s (ball) | median s (cells) "
             "| max s (cells) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for a in sorted({r["alpha"] for r in rows}):
        rs = [r for r in rows if r["alpha"] == a]

        def cnt(col, rs=rs):
            return sum(int(r[col]) for r in rs)

        oy = cnt("oracle_y")
        bad = sum(int(r["tight_cells"]) and not int(r["oracle_y"]) for r in rs)
        bad += sum(int(r["tight_ball"]) and not int(r["oracle_y"]) for r in rs)
        ratio = f"{100.0 * cnt('tight_cells') / oy:.0f} %" if oy else "–"
        med = {h: float(np.median([float(r[f"seconds_{h}"]) for r in rs])) for h in
               ("ball", "cells")}
        lines.append(f"| {a} | {len(rs)} | {oy} | {cnt('oracle_apart')} | {cnt('tight_ball')} "
                     f"| {cnt('tight_cells')} | {ratio} | {bad} | {med['ball']:.2f} "
                     f"| {med['cells']:.2f} "
                     f"| {max(float(r['seconds_cells']) for r in rs):.1f} |")
    no = [r for r in rows if not int(r["oracle_y"]) and int(r["env_ok"])]
    if no:
        gap = np.median([float(r["level"]) - float(r["dense_min_paired"]) for r in no])
        drop = np.median([float(r["dense_max_drop"]) for r in no])
        lines += ["", f"Where the oracle allows nothing ({len(no)} snapshots), the per-y minimum "
                  f"of b♯ − Δ_r is a median {gap:.2f} nats below the level (the largest Δ_r "
                  f"at the sampled points: median {drop:.1f} nats): Lemma 2's drop itself, "
                  "not the certificate, is what holds those steps back."]
    text = "\n".join(lines) + "\n"
    REPORT.write_text(text)
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--alpha", type=float, default=0.5)
    ap.add_argument("--horizon", type=float, default=4.0, help="seconds of each run (the "
                    "first steps, where the drop matters)")
    ap.add_argument("--budget", type=float, default=0.3, help="the agent's deadline a step")
    ap.add_argument("--report", action="store_true", help="rewrite the report from the CSV")
    a = ap.parse_args()
    if not a.report:
        run(a.seeds, a.every, a.alpha, a.horizon, a.budget)
    print(report())


if __name__ == "__main__":
    main()
