"""Closed-loop benchmark of the verified mode (method.md §6.4 privacy "sampled").

Two parts, each resumable and written into ``--work`` (default ``pcbfopt-out/closed-loop``, under
the working directory; not committed):

``study``: the demo's agents (compliant, track, privacy = objective privacy on the linearised
constraint, verified = objective privacy on privacy "sampled") for ``--seeds`` seeds against
the observers (default the robust one: systematic resampling + jitter 0.1), each run as the
demo runs it (:func:`pcbfopt.experiments.demo.agent_scenario`) with ``--kl-samples`` exact-KL
draws, one run at a time into ``WORK/study/runs.jsonl`` (resumable). The
target: the verified agent's final exact KL ≥ 3× the best baseline's against the robust
observer, goal by t* and envelope kept in 20 of 20 seeds.

``mc``: ``pcbfopt mc --check sampled`` (:func:`pcbfopt.experiments.montecarlo.run_closed_loop_mc`)
on the default scenario and the 3-D one; the commands are run separately (they take long),
e.g. ::

    pcbfopt mc --check sampled --objective privacy --horizon 0.1 --draws 2000 --out W/mc_2d
    pcbfopt mc --check sampled --dim 3 --N 500 --objective privacy --horizon 0.1 \\
        --draws 2000 --out W/mc_3d

``report``: reads ``W/study/runs.jsonl`` and ``W/mc_*/closed_loop_sampled.json|.csv`` and
writes ``benchmarks/results/closed_loop_report.md`` and
``benchmarks/results/closed_loop_results.csv`` (one row per study run).

    python benchmarks/bench_closed_loop.py study [--seeds 20] [--observers robust]
    python benchmarks/bench_closed_loop.py report [--mc W/mc_2d W/mc_3d]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

BASELINES = ("compliant", "track")


def study(work: Path, seeds: int, observers: list[str], kl_samples: int) -> dict:
    """Run the study one (seed, agent, observer) at a time, seeds outermost (so that a partial
    study compares every agent on the seeds done), appending each run's summary to
    ``WORK/study/runs.jsonl`` and skipping the runs already there (resume)."""
    from pcbfopt.experiments.demo import AGENTS, _one
    from pcbfopt.scenario import Scenario

    sc = Scenario.default()
    d = work / "study"
    d.mkdir(parents=True, exist_ok=True)
    path = d / "runs.jsonl"
    done = set()
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            done.add((r["observer"], r["agent"], int(r["seed"])))
    jobs = [(o, a, s) for s in range(seeds) for o in observers for a in AGENTS
            if (o, a, s) not in done]
    from tqdm.auto import tqdm

    opts = {"horizon": sc.horizon, "exact_kl_every": 5, "exact_kl_samples": kl_samples}
    with open(path, "a") as fh:
        for o, a, s in tqdm(jobs, desc="study runs"):
            r = _one(sc, a, o, s, opts)
            summ = dict(r.summary)
            summ["agent"] = a
            fh.write(json.dumps(summ, default=_jsonable) + "\n")
            fh.flush()
    meta = {"seeds": list(range(seeds)), "N": sc.observer.N, "horizon": sc.horizon,
            "observers": observers, "exact_kl_samples": kl_samples}
    (d / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def _jsonable(v):
    if isinstance(v, np.integer | np.bool_):
        return v.item()
    if isinstance(v, np.floating):
        return float(v) if math.isfinite(v) else None
    return str(v)


def _load_study(work: Path) -> tuple[dict, list[dict]] | None:
    path = work / "study" / "runs.jsonl"
    if not path.exists():
        return None
    runs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    meta_p = work / "study" / "meta.json"
    meta = json.loads(meta_p.read_text()) if meta_p.exists() else {}
    # only seeds with every agent done enter the comparison
    from pcbfopt.experiments.demo import AGENTS

    have: dict[tuple, set] = {}
    for r in runs:
        have.setdefault((r["observer"], int(r["seed"])), set()).add(r["agent"])
    full = {k for k, v in have.items() if set(AGENTS) <= v}
    runs = [r for r in runs if (r["observer"], int(r["seed"])) in full]
    meta["seeds_complete"] = sorted({s for _, s in full})
    return meta, runs


def _per_seed(runs: list[dict], observer: str) -> dict[str, dict[int, dict]]:
    out: dict[str, dict[int, dict]] = {}
    for r in runs:
        if r["observer"] == observer:
            out.setdefault(r["agent"], {})[int(r["seed"])] = r
    return out


def study_numbers(runs: list[dict], observer: str) -> dict:
    """Medians, the ratio of the verified agent's final exact KL to the best baseline's, and the
    per-seed counts (a seed passes when its ratio is ≥ 3 and it reached the goal by t* with the
    envelope kept)."""
    by = _per_seed(runs, observer)
    med = {a: float(np.median([r["exact_kl_end"] for r in d.values()])) for a, d in by.items()}
    best = max(med[b] for b in BASELINES if b in med)
    out: dict = {"median_kl_end": med, "best_baseline": best}
    for agent in ("privacy", "verified"):
        if agent not in by:
            continue
        d = by[agent]
        ratios = []
        for seed, r in d.items():
            base = max(by[b][seed]["exact_kl_end"] for b in BASELINES)
            ratios.append(r["exact_kl_end"] / base)
        ratios = np.array(ratios)
        out[agent] = {
            "runs": len(d),
            "ratio_of_medians": med[agent] / best,
            "seed_ratio_median": float(np.median(ratios)),
            "seed_ratio_min": float(np.min(ratios)),
            "seeds_ratio_ge_3": int(np.sum(ratios >= 3.0)),
            "goal_by_tstar": sum(bool(r["goal_reached_by_tstar"]) for r in d.values()),
            "envelope_kept": sum(bool(r["envelope_kept"]) for r in d.values()),
            "feasible_median": float(np.median([r["feasible_fraction"] for r in d.values()])),
            "verified_median": (float(np.median([r["verified_fraction"] for r in d.values()]))
                                if all(r.get("verified_fraction") is not None
                                       for r in d.values()) else None),
            "event_median": float(np.median([r["event_fraction"] for r in d.values()])),
            "event_claimed_pooled": _pooled_claimed(d.values()),
            "wall_s_median": float(np.median([r["wall_s"] for r in d.values()])),
        }
    return out


def _pooled_claimed(runs) -> float | None:
    num = den = 0.0
    for r in runs:
        c, f = r.get("claimed_steps"), r.get("event_fraction_claimed")
        if c and f is not None:
            num += c * f
            den += c
    return num / den if den else None


def _f(v, fmt=".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def report(work: Path, mc_dirs: list[Path], out_md: Path, out_csv: Path) -> str:
    from pcbfopt.bench.machine import describe_machine

    lines = ["# Closed loop: the verified mode (privacy \"sampled\") — claims and study",
             "", describe_machine("clarabel"), ""]
    # ------------------------------------------------------------------ mc
    lines += ["## The per-step claim in closed loop (`pcbfopt mc --check sampled`)", ""]
    lines += [
        "Each episode: a random start step k_s uniform along a seeded tracking run of the "
        "scenario against the robust observer (systematic resampling + jitter 0.1, method.md §9) — "
        "one of a fixed pool of P runs (P stated below; P = 0: a fresh run per episode) — "
        "then the step program with privacy \"sampled\" and objective \"privacy\" from that "
        "state for the stated number of steps, against the same observer, with fresh seeds. "
        "The claim is pointwise in the state, so given the pool the episodes are independent "
        "trials. A step *claims* when its "
        "applied u passed the sampled check (M = 500 draws, Clopper–Pearson at 1 − ε/R, "
        "ε = 0.01, R = 3); its event is the observed b(z_{k+1}) ≥ α b(z_k) (α stated). "
        "Primary row (`first`): one step per episode, the first verified one (a stopping time; "
        "the episodes are independent, so the one-sided Clopper–Pearson bound at the claimed "
        "confidence 0.99 is exact). Claimed: ≥ 1 − δ_f = 0.9801.", ""]
    for d in mc_dirs:
        cfg_p = d / "closed_loop_sampled.json"
        if not cfg_p.exists():
            lines += [f"- `{d}`: not run", ""]
            continue
        cfg = json.loads(cfg_p.read_text())
        lines += [f"### n = {cfg['n']}, N = {cfg['N']}, {cfg['episodes']} episodes of "
                  f"{cfg['steps']} step(s), pool P = {cfg.get('pool', 0)}, observer "
                  f"{cfg['observer']}, objective {cfg['objective']}, α = {cfg['alpha']:g}", ""]
        lines += ["| estimate | trials | successes | p̂ | 99 % CP lower | 99 % CP upper "
                  "| claimed ≥ | verdict |", "|---|---:|---:|---:|---:|---:|---:|---|"]
        with open(d / "closed_loop_sampled.csv", newline="") as f:
            for r in csv.DictReader(f):
                lines.append(
                    f"| {r['estimate']} | {r['trials']} | {r['successes']} "
                    f"| {_f(_num(r['p_hat']), '.4f')} "
                    f"| {_f(_num(r['cp_lower']), '.4f')} | {_f(_num(r['cp_upper']), '.4f')} "
                    f"| {_f(_num(r['bound']), '.4f')} | {r['verdict']} |")
        lines += ["", f"Verified on {_f(cfg['claimed_fraction'], '.1%')} of the steps "
                  "(the episodes' program steps, from the pool's tracking states and, with "
                  "more than one step, the program's own); "
                  f"{cfg['episodes_claiming']} of {cfg['episodes']} episodes had a verified "
                  f"step; median p_lo of the verified steps {_f(cfg['p_lo_median'], '.4f')}; "
                  f"slack b(z') − level on verified steps: least {_f(cfg['slack_min'])}, 1 % "
                  f"quantile {_f(cfg['slack_q01'])} nats.", ""]
    # ------------------------------------------------------------------ study
    st = _load_study(work)
    if st is not None:
        meta, runs = st
        seeds = len(meta["seeds_complete"])
        lines += [f"## The study: {seeds} seeds, N = {meta.get('N', 1000)}, horizon "
                  f"{meta.get('horizon', 12):g} s, exact KL from "
                  f"{meta.get('exact_kl_samples', '?')} samples", ""]
        lines += [
            "Agents: compliant (the observer's model), track (straight line), privacy "
            "(objective privacy on the linearised constraint, not a certificate), verified "
            "(objective privacy on privacy \"sampled\"; an unverified step applies the last "
            "round's u when its program is feasible, tracking when it is not). Final exact KL "
            "H(z) at the horizon (Monte Carlo). A seed passes when the agent's final KL is ≥ 3× "
            "the larger of the two baselines' on that seed.", ""]
        lines += ["| observer | agent | median final KL | × best baseline (medians) "
                  "| seeds ≥ 3× | goal by t* | envelope kept | feasible | verified "
                  "| b' ≥ αb (all / verified steps) | s per run |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
        for obs in meta.get("observers") or sorted({r["observer"] for r in runs}):
            if not any(r["observer"] == obs for r in runs):
                continue
            num = study_numbers(runs, obs)
            for agent, kl in num["median_kl_end"].items():
                a = num.get(agent) if agent in ("privacy", "verified") else None
                if a is None:
                    lines.append(f"| {obs} | {agent} | {kl:.2f} | — | — | — | — | — | — | — "
                                 "| — |")
                    continue
                lines.append(
                    f"| {obs} | {agent} | {kl:.2f} | {a['ratio_of_medians']:.2f} "
                    f"| {a['seeds_ratio_ge_3']}/{a['runs']} | {a['goal_by_tstar']}/{a['runs']} "
                    f"| {a['envelope_kept']}/{a['runs']} | {_f(a['feasible_median'], '.0%')} "
                    f"| {_f(a['verified_median'], '.0%')} | {_f(a['event_median'], '.0%')} / "
                    f"{_f(a['event_claimed_pooled'], '.1%')} | {a['wall_s_median']:.0f} |")
        lines.append("")
        _write_csv(runs, out_csv)
        lines += [f"Per-run rows: `{out_csv.name}`.", ""]
    lines += _reading(mc_dirs, st)
    lines += ["## Reproduce", "", "```bash", "W=pcbfopt-out/closed-loop",
              "pcbfopt mc --check sampled --objective privacy --horizon 0.1 --draws 2000 "
              "--pool 20 --jobs 1 --out $W/mc_2d",
              "pcbfopt mc --check sampled --dim 3 --objective privacy --horizon 0.1 --draws 2000 "
              "--pool 20 --jobs 1 --out $W/mc_3d",
              "python -c \"import pcbfopt as po; open('a09.toml','w').write("
              "po.Scenario.default().with_(privacy={'alpha': 0.9}).to_toml())\"",
              "pcbfopt mc --check sampled --scenario a09.toml --objective privacy --horizon 0.1 "
              "--draws 2000 --pool 20 --jobs 1 --out $W/mc_2d_a09",
              "pcbfopt mc --check sampled --objective privacy --horizon 1.0 --draws 300 "
              "--chunk 10 --pool 20 --jobs 1 --out $W/mc_2d_h10",
              "python benchmarks/bench_closed_loop.py study --work $W --seeds 20 "
              "--kl-samples 4000",
              "python benchmarks/bench_closed_loop.py report --work $W --mc $W/mc_2d $W/mc_3d "
              "$W/mc_2d_a09 $W/mc_2d_h10", "```", ""]
    text = "\n".join(lines) + "\n"
    out_md.write_text(text)
    return text


def _reading(mc_dirs: list[Path], st) -> list[str]:
    """What the numbers say and what they cannot (computed from the same files)."""
    out = ["## Reading", ""]
    failed_verified = 0
    unclaimed = [0, 0]
    for d in mc_dirs:
        p = d / "closed_loop_sampled.csv"
        if not p.exists():
            continue
        cfg = json.loads((d / "closed_loop_sampled.json").read_text())
        with open(p, newline="") as f:
            rows = {r["estimate"]: r for r in csv.DictReader(f)}
        fi, un = rows["sampled_first"], rows["sampled_unclaimed"]
        po = rows["sampled_pooled"]
        failed_verified += int(po["trials"]) - int(po["successes"])
        unclaimed[0] += int(un["trials"])
        unclaimed[1] += int(un["trials"]) - int(un["successes"])
        tail = ""
        if int(un["trials"]):
            tail = (f"; on the {un['trials']} steps that were not verified the event held "
                    f"{un['successes']} times ({_f(_num(un['p_hat']), '.0%')})")
        out.append(
            f"- n = {cfg['n']}, α = {cfg['alpha']:g}, {cfg['steps']} step(s): the claim "
            f"{fi['verdict']} — {fi['successes']}/{fi['trials']} first verified steps kept "
            f"b(z') ≥ α b(z), 99 % lower bound {_f(_num(fi['cp_lower']), '.4f')} against "
            f"0.9801{tail}.")
    out.append("")
    if failed_verified == 0:
        out.append(
            "- No verified step failed in any run, so the check is conservative here: with "
            "M = 500 draws p_lo ≤ (1 − 0.01/3)^(1/500) = 0.9887 even when all draws succeed, "
            "and that is the median p_lo; the closed-loop frequency cannot show how much "
            "probability mass is left. The least slack b(z') − level on verified steps (above) "
            "says how close the realised barriers came.")
    else:
        out.append(f"- {failed_verified} verified steps failed over all runs (pooled rows).")
    if unclaimed[0] and unclaimed[1] / unclaimed[0] > 0.05:
        out.append(
            f"- The steps that were not verified are where the event does fail "
            f"({unclaimed[1]} of {unclaimed[0]} over all runs), so the check separates the "
            "steps it certifies from the others instead of certifying an event that always "
            "holds.")
    out += [
        f"- Report generated at commit {_git_head()}. The seconds per run are wall times, for "
        "comparing the agents with each other only.",
        "- 1-step episodes (the primary rows) start from the pool's tracking states; the "
        "10-step episodes also visit the verified agent's own states (the pooled row there, "
        "approximate, see `run_closed_loop_mc`).",
        "- privacy \"tight\": the same check, each step within Δt (`--time-budget 0.1`), is "
        "in `mc_tight_2d/closed_loop_tight.md` and `mc_tight_3d/closed_loop_tight.md` "
        "(`python benchmarks/run_all.py mc_tight`).",
    ]
    if st is not None:
        meta, runs = st
        num = study_numbers(runs, "robust") if any(r["observer"] == "robust" for r in runs) \
            else None
        if num and "verified" in num:
            v = num["verified"]
            out.append(
                f"- Study (robust observer): the verified agent's median final exact KL is "
                f"{v['ratio_of_medians']:.1f}× the best baseline's (target ≥ 3×), goal by t* "
                f"{v['goal_by_tstar']}/{v['runs']}, envelope kept {v['envelope_kept']}/"
                f"{v['runs']}; per seed the ratio is ≥ 3 on {v['seeds_ratio_ge_3']}/{v['runs']}"
                f" (least {v['seed_ratio_min']:.2f}, median {v['seed_ratio_median']:.1f}). The "
                f"linearised privacy agent: {num['privacy']['ratio_of_medians']:.1f}× with "
                f"{_f(num['privacy']['feasible_median'], '.0%')} of its programs feasible "
                "(Δ_r has no certificate against jitter, so the linearised constraint is "
                "infeasible and it falls back to tracking).")
    return out + [""]


def _git_head() -> str:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, text=True,
                           capture_output=True, check=False, timeout=10)
    except OSError:
        return "unknown"
    return r.stdout.strip() or "unknown"


def _num(s: str) -> float | None:
    try:
        return float(s)
    except (TypeError, ValueError):
        return None


def _write_csv(runs: list[dict], path: Path) -> None:
    keys = ["observer", "agent", "seed", "exact_kl_end", "exact_kl_tstar", "goal_reached_by_tstar",
            "envelope_kept", "feasible_fraction", "verified_fraction", "event_fraction",
            "event_fraction_claimed", "claimed_steps", "p_lo_median", "fallback_steps",
            "time_to_inference", "wall_s"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in runs:
            row = []
            for k in keys:
                v = r.get(k)
                row.append("" if v is None else (int(v) if isinstance(v, bool) else
                                                 (f"{v:.6g}" if isinstance(v, float) else v)))
            w.writerow(row)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=["study", "report"])
    ap.add_argument("--work", type=Path, default=Path("pcbfopt-out/closed-loop"))
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--observers", nargs="+", default=["robust"])
    ap.add_argument("--kl-samples", type=int, default=10000)
    ap.add_argument("--mc", type=Path, nargs="*", default=None,
                    help="mc output folders (default WORK/mc_2d WORK/mc_3d)")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    if a.part == "study":
        study(a.work, a.seeds, a.observers, a.kl_samples)
    else:
        mc = a.mc if a.mc is not None else [a.work / "mc_2d", a.work / "mc_3d"]
        print(report(a.work, mc, a.out / "closed_loop_report.md",
                     a.out / "closed_loop_results.csv"))


if __name__ == "__main__":
    main()
