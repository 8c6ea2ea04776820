"""tight against the robust observer (systematic + jitter 0.1), with the resampling's drop left
unbounded and with the jittered resampling bound (pcbf.jitter): the fraction of the privacy
agent's steps certified.

The privacy agent (the demo's: objective "privacy", the scenario's linearised constraint,
fallback to tracking) runs at α against the robust observer; at every ``--every``-th state of
its run, with the same α, tight_ball (centre ȳ, as bench_claims.py) is certified when its radius
reaches the envelope ball (radius ≥ ‖ȳ − x_q‖ − env_r, env_r ≥ 0). "drop unbounded":
``resampling_bound = "none"`` (the drop uncertified wherever resampling can trigger); "jittered
bound": the default ("auto" = "jitter"). Also the linearised program's Δ_r (finite: its level
has a resampling bound) and whether the step program is feasible; and, on the same states, what
the sampled mode verifies (``solve_step(..., privacy "sampled")`` at the same level, seeded) and
what a dense-sampling oracle of the update allows (the least b♯ over 1501 points of tight's
envelope ball ≥ the level, as bench_claims.py: it ignores the resampling, so it bounds what any
certificate of the whole step can certify).

Run: ``python benchmarks/bench_jitter.py [--seeds 0] [--every 4] [--alphas 0.2 0.5 0.8]``;
``jitter_results.csv`` written afresh (each α's rows as they are done) and the report
``jitter_report.md``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_claims import dense_min, envelope_ball  # noqa: E402

from pcbfopt.scenario import Scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
COLUMNS = ["alpha", "seed", "k", "t", "b", "can_trigger_y0", "tight_unbounded", "tight_jitter",
           "radius_jitter", "J_jitter", "Delta_r_linearised", "linearised_feasible",
           "seconds_jitter", "oracle_min", "oracle", "sampled_verified"]


def state_row(z, pred, sc, x, t, alpha: float) -> dict:
    from pcbfopt.pcbf.tight import tight_ball
    from pcbfopt.program.builder import step_data
    from pcbfopt.program.solve import solve_data

    d = step_data(z, pred, sc, x, t, mode="sound", privacy="certified", budget="alpha",
                  alpha=alpha)
    dist, need, env_ok = envelope_ball(d)
    level = alpha * d.b
    out = {"b": d.b, "can_trigger_y0": int(bool(d.certs.resampling_triggered))}
    for label, setting in (("unbounded", "none"), ("jitter", "auto")):
        s2 = sc.with_(privacy={"resampling_bound": setting})
        t0 = time.perf_counter()
        tb = tight_ball(z, pred, s2, centre=d.ybar, level=level, rho_max=dist + max(d.env_r, 0.0))
        out[f"tight_{label}"] = int(env_ok and tb.radius is not None and tb.radius >= need - 1e-12)
        if label == "jitter":
            out["seconds_jitter"] = time.perf_counter() - t0
            out["radius_jitter"] = tb.radius
            out["J_jitter"] = None if tb.resampling is None else tb.resampling.value
    dl = step_data(z, pred, sc, x, t, privacy="linearised", alpha=alpha)
    out["Delta_r_linearised"] = dl.Delta_r
    out["linearised_feasible"] = int(solve_data(dl, sc.solver.backend).status == "optimal")
    # the oracle over tight's envelope ball (the ball a certified radius must reach)
    omin = dense_min(z, pred, sc, d.ybar, need + d.e, np.random.default_rng(1))
    out["oracle_min"] = omin
    out["oracle"] = int(env_ok and omin >= level)
    from pcbfopt.program.solve import solve_step

    smp = solve_step(z, pred, sc.with_(privacy={"alpha": alpha, "budget": "alpha"}), x, t,
                     options={"privacy": "sampled"}, rng=np.random.default_rng(2))
    out["sampled_verified"] = int(smp.verification is not None and smp.verification.verified)
    return out


def run(alpha: float, seed: int, every: int) -> list[dict]:
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.demo import agent_scenario
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.observer.filter import predict

    base = Scenario.default().with_(privacy={"alpha": alpha})
    sca, ctl = agent_scenario(base, "privacy")
    K = int(round(sca.horizon / sca.dt))
    res = simulate(sca, SimulationSettings(controller=ctl, seed=seed, observer="robust",
                                           exact_kl_every=0),
                   snapshot_times=[k * sca.dt for k in range(0, K, every)])
    X = res.vector("x")
    rng = np.random.default_rng(seed)
    rows = []
    for tk, z in res.snapshots:
        k = int(round(tk / sca.dt))
        pred = predict(z, res.scenario, rng)
        r = {"alpha": alpha, "seed": seed, "k": k, "t": float(tk)}
        r.update(state_row(z, pred, res.scenario, X[k].copy(), float(tk), alpha))
        rows.append(r)
        print(r, flush=True)
    return rows


def summary(rows: list[dict]) -> str:
    lines = ["| α | steps | tight, drop unbounded | tight, jittered bound | oracle (update) | "
             "tight ∧ ¬oracle | "
             "sampled verified | linearised Δ_r finite | linearised feasible |",
             "|---|---|---|---|---|---|---|---|---|"]
    for a in sorted({float(r["alpha"]) for r in rows}):
        rs = [r for r in rows if float(r["alpha"]) == a]
        n = len(rs)

        def pct(key, rs=rs, n=n):
            return f"{100.0 * sum(int(r[key]) for r in rs) / n:.0f} %"

        fin = sum(r["Delta_r_linearised"] not in (None, "", "None") for r in rs)
        has = all(r.get("oracle") not in (None, "") for r in rs)
        bad = sum(int(r["tight_jitter"]) and not int(r["oracle"]) for r in rs) if has else None
        lines.append(f"| {a:g} | {n} | {pct('tight_unbounded')} | {pct('tight_jitter')} | "
                     f"{pct('oracle') if has else '–'} | {'–' if bad is None else bad} | "
                     f"{pct('sampled_verified') if has else '–'} | "
                     f"{100.0 * fin / n:.0f} % | {pct('linearised_feasible')} |")
    return "\n".join(lines)


def report(table: str, args: str, a, rows: list[dict]) -> str:
    """The Markdown report of one run: how it was made, the table, what the oracle says."""
    from pcbfopt.bench.machine import describe_machine

    bad = sum(int(r["tight_jitter"]) and not int(r["oracle"]) for r in rows)
    head = (
        "# tight against the robust observer: the resampling's drop unbounded and bounded\n\n"
        f"Produced by `python benchmarks/bench_jitter.py {args}` (rows `jitter_results.csv`). "
        "Default scenario (n = 2, N = 1000, N0 = 500, δ1 = δ2 = 0.01), the privacy agent "
        "(objective \"privacy\", linearised constraint, fallback to tracking) at α against the "
        "robust observer (systematic resampling + jitter 0.1), every "
        f"{a.every}th state of its run (seeds {', '.join(map(str, a.seeds))}); at each state, "
        "with the same α, `tight_ball` (centre ȳ) counts as certified when its radius reaches "
        "the envelope ball. *drop unbounded*: `resampling_bound = \"none\"` (the drop "
        "uncertified wherever resampling can trigger); *jittered bound*: the default (\"auto\" "
        "= \"jitter\", method.md §7). On the same states: **oracle (update)**, the least b♯ "
        "over 1501 points of that envelope ball ≥ the level (it ignores the resampling, so it "
        "bounds what any certificate of the whole step can certify; *tight ∧ ¬oracle* counts "
        "certified steps it refutes), and **sampled verified**, `solve_step(..., privacy "
        "\"sampled\")` at the same level (seeded).\n\n"
        + describe_machine("clarabel") + "\n\n")
    tail = (f"\n\nCertified steps the oracle refutes: {bad}. The closed-loop check of the "
            "certified steps: `python benchmarks/run_all.py mc_tight` "
            "([2-D](mc_tight_2d/closed_loop_tight.md), [3-D](mc_tight_3d/closed_loop_tight.md)).\n")
    return head + table + tail


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--every", type=int, default=6)
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.2, 0.5, 0.8])
    ap.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args(argv)
    path = Path(a.out) / "jitter_results.csv"
    with path.open("w", newline="") as fh:  # afresh; each α's rows appended as they are done
        csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore").writeheader()
    rows = []
    for alpha in a.alphas:
        for seed in a.seeds:
            new = run(alpha, seed, a.every)
            rows += new
            with path.open("a", newline="") as fh:
                csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore").writerows(new)
    text = summary(rows)
    print(text)
    args = " ".join(sys.argv[1:] if argv is None else argv)
    (Path(a.out) / "jitter_report.md").write_text(report(text, args, a, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
