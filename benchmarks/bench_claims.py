"""The four claims (paper, sound, tight, sampled) along closed-loop runs: feasible fractions,
the oracle, time against N (method.md §6).

Per claim (paper, sound, tight, sampled) the fraction of steps
with a feasible certified program along closed-loop runs of the default scenario, and the time
per step against N. Three parts, every row appended to ``claims_results.csv`` as it is computed
(a rerun skips the rows it finds: resumable):

1. ``systematic`` — the privacy agent (the demo's: the step program with objective "privacy",
   the scenario's linearised constraint, fallback to tracking) at α ∈ {0.2, 0.5, 0.8}, against
   the systematic observer without jitter, several seeds. At every step of its own run, with
   the same α: paper and sound (the certified program of method.md §5 solved), tight
   (:func:`pcbfopt.pcbf.tight.tight_ball`, then whether the ball meets the envelope ball; both
   centres, ȳ and the nominal point) and the **oracle** — a perfect certificate: the minimum of
   b♯ over the same noise ball B(c, ρ_need + e) by dense sampling (uniform points in the ball,
   points on its sphere, and the branch and bound's best point: a value of b♯ at points of the
   ball, so an upper bound of the true minimum that dense sampling makes tight) meeting
   α b(z) + Δ_r. Where the cloud has collapsed onto one particle (every supported particle the
   same θ, a, M, c) b♯ ≡ b(z) exactly and the oracle's minimum is b(z) itself. Counted: steps
   the oracle allows, steps tight certifies, and tight-yes-oracle-no (must be 0).
2. ``robust`` — the demo's verified agent (the same program on privacy "sampled") at α = 0.5
   against the robust observer (systematic + jitter 0.1), every ``--every``-th step of its
   runs: the sampled mode (:func:`pcbfopt.program.sampled.solve_sampled`, K = 200, M = 500,
   3 rounds) at each α of :data:`SAMPLED_ALPHAS`, and the perfect worst-case certificate of
   the update (the oracle above with Δ_r = 0: min b♯ over B(ȳ, ρ_need + e) and over B(x_q, e)
   ≥ α b(z)), beside paper, sound and tight (Δ_r has no certificate with jitter: uncertified).
3. ``time`` — one step of the built-in tracking run at t = 1 s with N ∈ {10³, 10⁴, 10⁵}
   (N0 = N/2): seconds per step of each claim (median of ``--repeats``).

``--report`` rewrites ``claims_report.md`` and ``claims_alpha.png`` from the CSV (also done at the
end of a run); ``claims_map.png`` is ``pcbfopt map --claims`` on the built-in run's step at t = 1 s
(:func:`pcbfopt.analysis.claim_maps.claims_map`).

Run: ``python benchmarks/bench_claims.py [--seeds 3] [--jobs 2] [--quick]``.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.scenario import Scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
COLUMNS = [
    "part", "observer", "agent_alpha", "alpha", "seed", "k", "t", "distinct", "collapsed", "b",
    "Delta_r", "paper", "sound", "tight", "tight_radius", "rho_need", "tight_nom", "oracle_min",
    "oracle", "oracle_nom_min", "oracle_nom", "oracle_free_min", "sampled", "sampled_p_hat",
    "sampled_p_lo", "sampled_rounds", "sampled_u", "q_sharp", "q_next", "resampled_frac",
    "Delta_r_ball", "Delta_r_ball_nom", "Delta_r_tight",
    "seconds_tight", "seconds_sampled", "N",
    "mode", "seconds",
]
ALPHAS = (0.2, 0.5, 0.8)
SAMPLED_ALPHAS = (0.2, 0.35, 0.5, 0.65, 0.8)
POINTS = 1500


# ============================================================================ one state
def _collapsed(z, pred) -> bool:
    """Every particle with w > 0 is the same (θ, a, M, c): then z♯(y) = z for every y."""
    s = z.support
    m = int(np.count_nonzero(s))
    keys = np.concatenate([z.x[s], z.r[s, None], z.t[s, None], pred.a[s],
                           pred.M[s].reshape(m, -1), np.asarray(pred.c)[s].reshape(m, -1)],
                          axis=1)
    return bool(np.all(keys == keys[:1]))


def _ball_points(rng, c, R, n, count):
    g = rng.standard_normal((count, n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    inner = c + g[: count // 2] * (R * rng.random(count // 2) ** (1.0 / n))[:, None]
    return np.vstack([inner, c + R * g[count // 2:], c[None, :]])


def dense_min(z, pred, sc, c, R, rng, extra=(), collapsed=False, b=None) -> float:
    """min of b♯ over points of B(c, R) (uniform inside, on the sphere, the centre, ``extra``):
    an upper bound of the true minimum (b(z) exactly when the cloud has collapsed)."""
    from pcbfopt.pcbf.sharp import barrier_sharp

    if collapsed:
        return float(b)
    P = _ball_points(rng, np.asarray(c, float), float(R), sc.n, POINTS)
    ex = [np.asarray(p, float) for p in extra if p is not None
          and np.linalg.norm(np.asarray(p) - c) <= R * (1 + 1e-12)]
    if ex:
        P = np.vstack([P, *ex])
    return float(np.min(barrier_sharp(z, pred, P, sc)))


def certified_ok(z, pred, sc, x, t, mode, alpha) -> bool:
    """The certified program of method.md §5 (mode paper or sound, budget α) solved: optimal."""
    from pcbfopt.program.builder import step_data
    from pcbfopt.program.solve import solve_data

    d = step_data(z, pred, sc, x, t, mode=mode, privacy="certified", alpha=alpha,
                  budget="alpha")
    return solve_data(d, sc.solver.backend).status == "optimal"


def envelope_ball(d) -> tuple[float, float, bool]:
    """Of a step's StepData ``d``: (‖ȳ − x_q‖, ρ_need = max(0, ‖ȳ − x_q‖ − env_r), whether the
    envelope ball exists, env_r ≥ 0). A tight ball centred at ȳ certifies the step when its
    radius reaches ρ_need (the oracles sample the ball of radius ρ_need + e)."""
    dist = float(np.linalg.norm(d.ybar - d.xq))
    return dist, max(0.0, dist - d.env_r), d.env_r >= 0


def state_rows(z, pred, sc, x, t, alphas, *, sampled: bool, seed: int, key: dict) -> list[dict]:
    """Rows of one state: every claim and the oracle at each α (the α-free parts once)."""
    from pcbfopt.observer.filter import distinct_count
    from pcbfopt.pcbf.tight import tight_ball
    from pcbfopt.program.builder import step_data

    d = step_data(z, pred, sc, x, t, mode="sound", privacy="certified", budget="alpha")
    col = _collapsed(z, pred)
    rng = np.random.default_rng([seed, int(key["k"]), 7])
    dist, need, env_ok = envelope_ball(d)
    Dr = d.Delta_r
    rows = []
    cache: dict = {}
    for a in alphas:
        r = dict(key, alpha=a, distinct=distinct_count(z), collapsed=int(col), b=d.b,
                 Delta_r=Dr, rho_need=need)
        r["paper"] = int(certified_ok(z, pred, sc, x, t, "paper", a))
        r["sound"] = int(certified_ok(z, pred, sc, x, t, "sound", a))
        level = a * d.b
        t0 = time.perf_counter()
        tb = tight_ball(z, pred, sc, centre=d.ybar, level=level, rho_max=dist + max(d.env_r, 0.0),
                        certs=d.certs)
        tn = tight_ball(z, pred, sc, centre=d.xq, level=level, rho_max=max(d.env_r, 0.0),
                        certs=d.certs)
        r["seconds_tight"] = time.perf_counter() - t0
        r["tight"] = int(env_ok and tb.radius is not None and tb.radius >= need - 1e-12)
        r["tight_nom"] = int(env_ok and tn.radius is not None)
        r["tight_radius"] = tb.radius
        ys = [c.certificate.y_min for c in (tb, tn) if c.certificate is not None]
        if "cheb" not in cache:
            cache["cheb"] = dense_min(z, pred, sc, d.ybar, need + d.e, rng, ys, col, d.b)
            cache["nom"] = dense_min(z, pred, sc, d.xq, d.e, rng, ys, col, d.b)
            cache["free"] = dense_min(z, pred, sc, d.ybar, d.e, rng, ys, col, d.b)
        r["oracle_min"], r["oracle_nom_min"] = cache["cheb"], cache["nom"]
        r["oracle_free_min"] = cache["free"]
        r["Delta_r_tight"] = tb.Delta_r
        if "dr" not in cache:
            # the oracle's Δ_r: the largest Lemma 2 value found at points of the same ball
            # (a perfect certificate must subtract at least that; None: no Lemma 2, jitter)
            from pcbfopt.pcbf.tight import delta_r_over_ball

            for name, (cc, rr) in (("dr", (d.ybar, need + d.e)), ("dr_nom", (d.xq, d.e))):
                db = delta_r_over_ball(z, pred, sc, cc, rr, kind=d.bound, mode=d.mode)
                cache[name] = None if db.value is None else float(db.lower)
        r["Delta_r_ball"], r["Delta_r_ball_nom"] = cache["dr"], cache["dr_nom"]
        # the oracle: a perfect certificate of the update and of the resampling (Lemma 2's
        # worst Δ_r over the ball, where certified; with jitter: none, the update alone)
        dr = 0.0 if cache["dr"] is None else cache["dr"]
        drn = 0.0 if cache["dr_nom"] is None else cache["dr_nom"]
        r["oracle"] = int(env_ok and cache["cheb"] >= level + dr)
        r["oracle_nom"] = int(env_ok and cache["nom"] >= level + drn)
        if sampled:
            from pcbfopt.program.sampled import solve_sampled

            t0 = time.perf_counter()
            g = np.random.default_rng([seed, int(key["k"]), int(round(100 * a))])
            sol, ver = solve_sampled(step_data(z, pred, sc, x, t, privacy="sampled"), g,
                                     level=level)
            r["seconds_sampled"] = time.perf_counter() - t0
            r["sampled"] = int(bool(ver.verified))
            r["sampled_p_hat"], r["sampled_p_lo"] = ver.p_hat, ver.p_lo
            r["sampled_rounds"] = ver.rounds
            r["sampled_u"] = None if sol.u is None else " ".join(f"{v:.6g}" for v in sol.u)
            # what limits it: the δ_f-quantile of b♯(y) (the update alone) and of b(z') (after
            # the resampling, jitter included) over fresh draws at u* (u_t where infeasible)
            from pcbfopt.pcbf.sampled import draw_steps
            from pcbfopt.pcbf.theorem2 import delta_f

            u = d.ut if sol.u is None else np.asarray(sol.u, float)[: sc.n]
            dr_ = draw_steps(z, pred, sc, x, t, u, 500, g, kind=d.bound)
            q = delta_f(sc.privacy.delta1, sc.privacy.delta2)
            r["q_sharp"] = float(np.quantile(dr_.b_sharp, q)) / d.b
            r["q_next"] = float(np.quantile(dr_.b_next, q)) / d.b
            r["resampled_frac"] = float(np.mean(dr_.resampled))
        rows.append(r)
    return rows


# ============================================================================ runs
def run_states(sc: Scenario, alpha: float, seed: int, observer: str | None,
               agent: str = "privacy"):
    """States (k, z_k, pred_k, x_k, t_k) of a demo agent's run (α, seed, observer)."""
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.demo import agent_scenario
    from pcbfopt.experiments.simulate import simulate
    from pcbfopt.observer.filter import predict

    sca, ctl = agent_scenario(sc.with_(privacy={"alpha": alpha}), agent)
    K = int(round(sca.horizon / sca.dt))
    res = simulate(sca, SimulationSettings(controller=ctl, seed=seed, observer=observer,
                                           exact_kl_every=0),
                   snapshot_times=[k * sca.dt for k in range(K)])
    X = res.vector("x")
    rng = np.random.default_rng(seed)
    out = []
    for tk, z in res.snapshots:
        k = int(round(tk / sca.dt))
        out.append((k, z, predict(z, res.scenario, rng), X[k].copy(), float(tk)))
    return res.scenario, out, res.summary


def job(part: str, alpha: float, seed: int, every: int, alphas: tuple, done: set) -> list[dict]:
    """All rows of one run (skipping the (part, agent α, seed, k) already in ``done``)."""
    base = Scenario.default()
    if part == "systematic":
        base = base.with_(observer={"resampling": "systematic", "jitter": 0.0})
        obs = None
    else:
        obs = "robust"
    agent = "privacy" if part == "systematic" else "verified"
    sc, states, _ = run_states(base, alpha, seed, obs, agent)
    rows = []
    for k, z, pred, x, t in states:
        if k % every or (part, alpha, seed, k) in done:
            continue
        key = {"part": part, "observer": "systematic" if part == "systematic" else "robust",
               "agent_alpha": alpha, "seed": seed, "k": k, "t": t}
        rows += state_rows(z, pred, sc, x, t, alphas, sampled=part == "robust", seed=seed,
                           key=key)
    return rows


def _timed_calls(z, pred, sc, x, t) -> dict:
    """The per-step call of each claim at one state (for the timing part)."""
    from pcbfopt.pcbf.tight import tight_ball
    from pcbfopt.program.builder import step_data
    from pcbfopt.program.sampled import solve_sampled
    from pcbfopt.program.solve import solve_data

    def cert(mode):
        d = step_data(z, pred, sc, x, t, mode=mode, privacy="certified")
        return solve_data(d, sc.solver.backend)

    def tight():
        d = step_data(z, pred, sc, x, t, privacy="certified")
        dist = float(np.linalg.norm(d.ybar - d.xq))
        return tight_ball(z, pred, sc, centre=d.ybar, level=d.alpha * d.b,
                          rho_max=dist + max(d.env_r, 0.0), certs=d.certs)

    return {"paper": lambda: cert("paper"), "sound": lambda: cert("sound"), "tight": tight,
            "sampled": lambda: solve_sampled(step_data(z, pred, sc, x, t, privacy="sampled"),
                                             np.random.default_rng(1))}


def time_rows(Ns, repeats: int, done: set) -> list[dict]:
    """Seconds per step of each claim at one state of the tracking run (t = 1 s), per N."""
    from pcbfopt.experiments.builtin import builtin_step

    rows = []
    for N in Ns:
        if ("time", N) in done:
            continue
        sc = Scenario.default().with_(observer={"N": int(N), "N0": int(N) // 2})
        z, pred, x, t, _ = builtin_step(sc, t=1.0)

        fns = _timed_calls(z, pred, sc, x, t)
        for claim, fn in fns.items():
            fn()  # warm-up (numba cache, imports)
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
            rows.append({"part": "time", "N": int(N), "mode": claim,
                         "seconds": statistics.median(ts), "t": t, "k": int(round(t / sc.dt))})
    return rows


def map_rows(out: Path, done: set) -> list[dict]:
    """``pcbfopt map`` without arguments (the built-in run, all four claims) timed in a fresh
    process; its claims.png becomes ``claims_map.png``."""
    import shutil
    import subprocess
    import tempfile

    if ("map", 0) in done:
        return []
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in (("map (default, trajectory)", []),
                             ("map --time 1 (one step)", ["--time", "1"])):
            d = Path(tmp) / ("one" if extra else "trajectory")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pcbfopt.cli", "map", *extra, "--out", str(d),
                            "--quiet"], check=True)
            rows.append({"part": "map", "N": 0, "mode": label,
                         "seconds": time.perf_counter() - t0})
            name = "claims_map_trajectory.png" if not extra else "claims_map.png"
            shutil.copy(d / "claims.png", out / name)
    return rows


# ============================================================================ CSV
def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def append_rows(path: Path, rows: list[dict]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        for r in rows:
            w.writerow({c: _fmt(r.get(c)) for c in COLUMNS})
        fh.flush()


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def _f(v, default=math.nan) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def _done(rows: list[dict]) -> set:
    out = set()
    for r in rows:
        if r["part"] in ("time", "map"):
            out.add((r["part"], int(r["N"])))
        else:
            out.add((r["part"], _f(r["agent_alpha"]), int(r["seed"]), int(r["k"])))
    return out


# ============================================================================ report
def _frac(rows, col) -> float:
    v = [int(r[col]) for r in rows if r.get(col, "") != ""]
    return sum(v) / len(v) if v else math.nan


def _pct(x) -> str:
    return "—" if not math.isfinite(x) else f"{100 * x:.0f} %"


def report(csv_path: Path, md: Path, png: Path, meta: dict) -> str:
    rows = read_rows(csv_path)
    sysr = [r for r in rows if r["part"] == "systematic"]
    rob = [r for r in rows if r["part"] == "robust"]
    tim = [r for r in rows if r["part"] == "time"]
    mp = [r for r in rows if r["part"] == "map"]
    L = ["# The four claims along closed-loop runs (method.md §6, §8.4)", "",
         f"Generated by `python benchmarks/bench_claims.py` ({meta.get('how', '')}). Default "
         "scenario (n = 2, N = 1000, N0 = 500, Δ = 0.05² I, δ1 = δ2 = 0.01). The agent is the "
         "demo's privacy agent (the step program with objective \"privacy\" on the scenario's "
         "linearised constraint, falling back to tracking); every claim is evaluated at every "
         "state of the agent's own runs. Raw rows: `claims_results.csv`.", "",
         "## Machine", "", describe_machine(), ""]
    L += _verdict(sysr, rob, tim)
    if sysr:
        L += ["## Against the systematic observer without jitter (Δ_r certified)", "",
              "Fraction of steps whose program is feasible, per claim, at the agent's own α "
              f"(seeds {sorted({int(r['seed']) for r in sysr})}, every step of each run). "
              "tight: centre ȳ (the ball must meet the envelope); tight (nominal):"
              " centre x_q. oracle: the perfect certificate over the same ball.", "",
              "| α | steps | paper | sound | tight (ȳ) | oracle (ȳ) | tight / oracle "
              "| tight ∧ ¬oracle | tight (nominal) | oracle (nominal) | nominal ratio "
              "| oracle B(ȳ, e), no envelope, Δ_r at y0 |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for a in sorted({_f(r["alpha"]) for r in sysr}):
            rs = [r for r in sysr if _f(r["alpha"]) == a]
            to = sum(int(r["tight"]) for r in rs)
            oo = sum(int(r["oracle"]) for r in rs)
            tn = sum(int(r["tight_nom"]) for r in rs)
            on = sum(int(r["oracle_nom"]) for r in rs)
            bad = sum(int(r["tight"]) and not int(r["oracle"]) for r in rs) + sum(
                int(r["tight_nom"]) and not int(r["oracle_nom"]) for r in rs)
            free = np.mean([_f(r["oracle_free_min"]) >= a * _f(r["b"])
                            + (_f(r["Delta_r"], 0.0) if r["Delta_r"] else 0.0) for r in rs])
            L.append(f"| {a:g} | {len(rs)} | {_pct(_frac(rs, 'paper'))} | "
                     f"{_pct(_frac(rs, 'sound'))} | {_pct(to / len(rs))} | {_pct(oo / len(rs))} "
                     f"| {_pct(to / oo if oo else math.nan)} | {bad} | {_pct(tn / len(rs))} | "
                     f"{_pct(on / len(rs))} | {_pct(tn / on if on else math.nan)} | "
                     f"{_pct(free)} |")
        L += [""]
        live = [r for r in sysr if r["collapsed"] == "0"]
        if live:
            L += ["The same on the steps before the cloud collapses (systematic resampling "
                  "without jitter leaves one distinct particle within ~1 s, after which "
                  "b♯ ≡ b(z) and every α < 1 is met trivially):", "",
                  "| α | steps | sound | tight (ȳ) | oracle (ȳ) | tight / oracle | tight "
                  "(nominal) | oracle (nominal) | nominal ratio |",
                  "|---|---|---|---|---|---|---|---|---|"]
            for a in sorted({_f(r["alpha"]) for r in live}):
                rs = [r for r in live if _f(r["alpha"]) == a]
                to = sum(int(r["tight"]) for r in rs)
                oo = sum(int(r["oracle"]) for r in rs)
                tn = sum(int(r["tight_nom"]) for r in rs)
                on = sum(int(r["oracle_nom"]) for r in rs)
                L.append(f"| {a:g} | {len(rs)} | {_pct(_frac(rs, 'sound'))} | "
                         f"{_pct(to / len(rs))} | {_pct(oo / len(rs))} | "
                         f"{_pct(to / oo if oo else math.nan)} | {_pct(tn / len(rs))} | "
                         f"{_pct(on / len(rs))} | {_pct(tn / on if on else math.nan)} |")
            L += [""]
            miss = [r for r in live if int(r["oracle"]) and not int(r["tight"])]
            if miss:
                gaps = [(_f(r["oracle_min"]) - _f(r["alpha"]) * _f(r["b"])
                         - _f(r.get("Delta_r_ball", ""), 0.0)) for r in miss]
                dt_ = [_f(r.get("Delta_r_tight", "")) - _f(r.get("Delta_r_ball", ""), 0.0)
                       for r in miss]
                L += [f"Where the oracle allows and tight does not ({len(miss)} steps), the "
                      "oracle's slack min b♯ − (α b + Δ_r) is "
                      f"{np.median(gaps):.3g} nats (median; max {np.max(gaps):.3g}), and "
                      "tight's worst-case Δ_r exceeds the largest Lemma 2 value found in the "
                      f"ball by {np.nanmedian(dt_) if np.isfinite(dt_).any() else math.nan:.3g}"
                      " nats (median; NaN: tight had no Δ_r): the certificate's gap (tol 1e-3),"
                      " the bisection's bracket and the looseness of the worst-case Δ_r bound.",
                      ""]
    if rob:
        L += ["## Against the robust observer (systematic + jitter 0.1)", "",
              "The demo's verified agent (objective \"privacy\" on privacy \"sampled\") at "
              "α = 0.5; every evaluated step of its runs scored at each α. sampled: "
              "`solve_sampled` (K = 200, M = 500, confidence 0.99 over ≤ 3 rounds) verified; "
              "oracle: a perfect worst-case certificate of the update, min b♯ over "
              "B(ȳ, ρ_need + e) (or B(x_q, e), nominal) ≥ α b(z) — with jitter Lemma 2 has no "
              "Δ_r, so no worst-case certificate of the whole step exists and this oracle "
              "ignores the resampling (optimistic).", "",
              "| α | steps | paper | sound | tight | sampled | oracle (ȳ) | oracle (nominal) "
              "| oracle (either) | sampled − oracle (either), steps | median seconds sampled |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        curve = []
        for a in sorted({_f(r["alpha"]) for r in rob}):
            rs = [r for r in rob if _f(r["alpha"]) == a]
            either = [int(r["oracle"]) or int(r["oracle_nom"]) for r in rs]
            s = _frac(rs, "sampled")
            qn = [_f(r.get("q_next", "")) for r in rs]
            whole = float(np.mean([q >= a for q in qn])) if all(map(math.isfinite, qn)) \
                else math.nan
            curve.append((a, s, _frac(rs, "oracle"), float(np.mean(either)), whole))
            sec = np.median([_f(r["seconds_sampled"]) for r in rs])
            L.append(f"| {a:g} | {len(rs)} | {_pct(_frac(rs, 'paper'))} | "
                     f"{_pct(_frac(rs, 'sound'))} | {_pct(_frac(rs, 'tight'))} | {_pct(s)} | "
                     f"{_pct(_frac(rs, 'oracle'))} | {_pct(_frac(rs, 'oracle_nom'))} | "
                     f"{_pct(float(np.mean(either)))} | "
                     f"{sum(int(r['sampled']) for r in rs) - sum(either)} | {sec:.2f} |")
        L += ["", f"![verified fraction against α]({png.name})", ""]
        qs = [r for r in rob if r.get("q_next", "") != ""]
        if qs:
            L += ["What the resampling costs: at the sampled u* (u_t where the program is empty), "
                  "the δ_f-quantile of b♯(y)/b(z) (the update alone) and of b(z')/b(z) (after "
                  "the robust observer's resampling with jitter), over 500 fresh draws — the "
                  "largest α a step can be verified at is about the latter:", "",
                  "| α | steps | median q(b♯)/b | median q(b')/b | steps with q(b♯) ≥ α b | "
                  "steps with q(b') ≥ α b | draws that resample |", "|---|---|---|---|---|---|---|"]
            for a in sorted({_f(r["alpha"]) for r in qs}):
                rs = [r for r in qs if _f(r["alpha"]) == a]
                qsh = np.array([_f(r["q_sharp"]) for r in rs])
                qn = np.array([_f(r["q_next"]) for r in rs])
                rf = np.array([_f(r["resampled_frac"]) for r in rs])
                L.append(f"| {a:g} | {len(rs)} | {np.median(qsh):.3f} | {np.median(qn):.3f} | "
                         f"{_pct(np.mean(qsh >= a))} | {_pct(np.mean(qn >= a))} | "
                         f"{_pct(np.mean(rf))} |")
            L += [""]
        _plot_curve(curve, png)
    if tim:
        L += ["## Time per step against N", "",
              "One step of the tracking run at t = 1 s (N0 = N/2), median of the repeats; "
              "paper / sound: step data + the certified program solved (clarabel); tight: "
              "`tight_ball` (bisection of certify_ball) with centre ȳ; sampled: `solve_sampled` "
              "(K = 200, M = 500, up to 3 rounds).", "",
              "| N | paper s | sound s | tight s | sampled s |", "|---|---|---|---|---|"]
        for N in sorted({int(r["N"]) for r in tim}):
            by = {r["mode"]: _f(r["seconds"]) for r in tim if int(r["N"]) == N}
            cells = " | ".join(f"{by.get(m, math.nan):.4f}"
                               for m in ("paper", "sound", "tight", "sampled"))
            L.append(f"| 10^{round(math.log10(N))} | {cells} |")
        L += [""]
    L += ["## The side-by-side map", "", "![four claims](claims_map.png)", "",
          "`pcbfopt map --time 1` (the built-in run's step at t = 1 s): paper, sound, tight and "
          "sampled over β × ϱ(t_{k+1}) (200 × 200; sampled on a 5 × 5 subgrid), each cell with "
          "its claim's own condition. Along the whole run (`pcbfopt map`, the default: tight on "
          "every 6th step with 6 certificates a step, sampled on 5 × 5 cells of every 24th "
          "step): `claims_map_trajectory.png`.", ""]
    if mp:
        L += ["| command (fresh process, all four claims) | seconds |", "|---|---|"]
        L += [f"| `pcbfopt {r['mode']}` | {_f(r['seconds']):.1f} |" for r in mp]
        L += [""]
    text = "\n".join(L) + "\n"
    md.write_text(text)
    return text


def _verdict(sysr: list, rob: list, tim: list) -> list[str]:
    """The issue's targets, measured (computed from the rows)."""
    out = ["## The targets, measured", ""]
    if sysr:
        parts = []
        worst, bad = math.inf, 0
        for a in sorted({_f(r["alpha"]) for r in sysr}):
            rs = [r for r in sysr if _f(r["alpha"]) == a]
            to, oo = sum(int(r["tight"]) for r in rs), sum(int(r["oracle"]) for r in rs)
            bad += sum(int(r["tight"]) and not int(r["oracle"]) for r in rs)
            bad += sum(int(r["tight_nom"]) and not int(r["oracle_nom"]) for r in rs)
            worst = min(worst, to / oo if oo else math.inf)
            parts.append(f"α = {a:g}: {to} of the {oo} steps the oracle allows")
        out += [f"- **tight** (systematic observer, no jitter): certified on {'; '.join(parts)} "
                f"— at least {_pct(worst)} of what a perfect certificate allows (target ≥ 90 %: "
                f"{'met' if worst >= 0.9 else 'missed'}); certified where the oracle refutes: "
                f"{bad} (target 0: {'met' if bad == 0 else 'missed'}). Tight misses a step "
                "the oracle allows only where the target falls inside certify's gap (1e-3 "
                "nats), the bisection's bracket, or the slack of the worst-case Δ_r bound over "
                "the ball (the paragraph under the second table). Sound certifies "
                f"{_pct(_frac(sysr, 'sound'))} of the same steps, mostly after the cloud "
                "collapsed (one distinct particle: ψ = 0, D = 0, so Δ_b = 0)."]
    if rob:
        r5 = [r for r in rob if _f(r["alpha"]) == 0.5]
        if r5:
            s5 = _frac(r5, "sampled")
            either = float(np.mean([int(r["oracle"]) or int(r["oracle_nom"]) for r in r5]))
            ok = s5 >= 0.65 and s5 >= either - 1e-12
            out += [f"- **sampled** (robust observer, α = 0.5): verified on {_pct(s5)} of the "
                    f"steps; a perfect worst-case certificate of the update allows "
                    f"{_pct(either)} (target ≥ 65 % and at least as many: "
                    f"{'met' if ok else 'missed'}). Above α ≈ 0.6 sampled falls below that "
                    "oracle (α = 0.8: "
                    f"{_pct(_frac([r for r in rob if _f(r['alpha']) == 0.8], 'sampled'))}): the "
                    "oracle ignores the resampling, and with jitter the resampling itself "
                    "lowers the barrier — the table of quantiles below shows the δ_f-quantile "
                    "of b(z')/b(z) at ~0.8–0.88 where that of b♯/b is ~1.0–1.1. What would "
                    "move it: less jitter (or none: then Δ_r is certified and tight applies), "
                    "a smaller N0 (fewer resamplings), or an agent that raises b♯ by more "
                    "than the resampling takes (the rows already carry each draw's "
                    "resampling loss r_i; the jitter's loss barely depends on u)."]
    if tim:
        by = {(int(r["N"]), r["mode"]): _f(r["seconds"]) for r in tim}
        if (10_000, "sampled") in by:
            out += [f"- time per step at N = 10⁴: paper {by[(10_000, 'paper')]:.3f} s, sound "
                    f"{by[(10_000, 'sound')]:.3f} s, tight {by[(10_000, 'tight')]:.3f} s, "
                    f"sampled {by[(10_000, 'sampled')]:.3f} s (one sampled step's own timing is "
                    "benchmarks/bench_sampled.py's)."]
    out += ["- the oracle fractions here are far above method.md §6's 92 / 72 / 46 % (measured "
            "along a tracking run): the privacy agent keeps b♯ high, and the systematic "
            "observer without jitter collapses to one distinct particle within ~1 s on most "
            "runs, after which b♯ ≡ b(z) and any α < 1 is met (the second table shows the "
            "steps before the collapse).", ""]
    return out


def _plot_curve(curve, png: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.4, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    a = [c[0] for c in curve]
    ax.plot(a, [c[1] for c in curve], "o-", label="sampled: verified")
    ax.plot(a, [c[3] for c in curve], "s--", label="perfect worst-case certificate (either centre)")
    ax.plot(a, [c[2] for c in curve], "^:", label="perfect worst-case certificate (centre ȳ)")
    ax.plot(a, [c[4] for c in curve], "d-.", label="δ_f-quantile of b(z') at u* ≥ α b(z)\n"
            "(the whole step, resampling with jitter included)")
    ax.set_xlabel(r"$\alpha$ (level $\alpha\, b(z)$)")
    ax.set_ylabel("fraction of steps")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("robust observer (systematic + jitter 0.1)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


# ============================================================================ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--every", type=int, default=2, help="robust part: every k-th step")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--Ns", type=int, nargs="+", default=[1000, 10_000, 100_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--parts", nargs="+", default=["systematic", "robust", "time", "map"],
                    choices=["systematic", "robust", "time", "map"])
    ap.add_argument("--quick", action="store_true", help="1 seed, every 20th robust step")
    ap.add_argument("--report", action="store_true", help="only rewrite the report")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--note", help="a line for the report's header (e.g. how long it took)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "claims_results.csv"
    seeds = 1 if a.quick else a.seeds
    every = 20 if a.quick else a.every
    how = f"{seeds} seeds; robust part: one step in {every} of each run" + (
        f"; {a.note}" if a.note else "")
    t0 = time.perf_counter()
    if not a.report:
        done = _done(read_rows(csv_path))
        tasks = []
        if "systematic" in a.parts:
            tasks += [("systematic", al, s, 1, (al,)) for al in ALPHAS for s in range(seeds)]
        if "robust" in a.parts:
            tasks += [("robust", 0.5, s, every, SAMPLED_ALPHAS) for s in range(seeds)]
        from joblib import Parallel, delayed

        for rows in Parallel(n_jobs=a.jobs, return_as="generator_unordered")(
                delayed(job)(p, al, s, ev, als, done) for p, al, s, ev, als in tasks):
            append_rows(csv_path, rows)
            print(f"[{time.perf_counter() - t0:6.0f} s] {len(rows)} rows", flush=True)
        if "time" in a.parts:
            append_rows(csv_path, time_rows(a.Ns, a.repeats, done))
            print(f"[{time.perf_counter() - t0:6.0f} s] time rows", flush=True)
        if "map" in a.parts:
            append_rows(csv_path, map_rows(out, done))
            print(f"[{time.perf_counter() - t0:6.0f} s] map rows", flush=True)
    text = report(csv_path, out / "claims_report.md", out / "claims_alpha.png", {"how": how})
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
