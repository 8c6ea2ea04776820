"""The solver benchmark's report: Markdown tables and plots from the CSV.

Figures, per backend (and per accuracy level, set, program kind):

- success rate: the share of rows with ``success`` (see :mod:`pcbfopt.bench.runner`);
- wrong-optimal count: rows whose backend said optimal on a wrong answer;
- shifted geometric mean of the runtime, ``exp(mean(log(t + s))) − s`` with t in µs and the
  shift s = 10 µs, normalised so that the best backend is 1.0. Unsuccessful rows count at the
  time limit (as in Mittelmann's and qpbenchmark's tables: failing fast is not fast). Why µs
  and 10: a step solve takes 10 µs (DAQP) to a few ms (IPOPT, SCS); a 10 µs shift keeps the
  ratios between the fastest backends visible while damping the few-µs noise of the tiniest
  solves (a shift of 10 ms would make every backend ≈ 1.0, one of 10 ns would reward timer noise);
- shifted geometric means of the primal residual, dual residual and duality gap (scaled as in
  pcbfopt's verdict) over the rows with a point, shift 1e-12 (below it a residual is
  rounding), normalised to the best = 1.0;
- qpbenchmark's own figures (:func:`qpbenchmark_stats`, computed as its ``results.py`` does):
  success = found with absolute primal residual, dual residual and duality gap all < tol;
  shifted geometric means with shift 10 of the runtime in seconds (a row without a solution
  at the time limit) and of the three absolute figures (a row without a solution, or without
  multipliers, at tol), each normalised so that the best backend is 1.0; the cost error
  ``|f − f*| / (1 + |f*|)`` against the reference; build and solve times apart.

:func:`recommend` picks a default backend per program kind from the mid-accuracy, cold-start
rows: no wrong-optimal answer, a success rate within 1 point of the kind's best, then the
smallest shifted geometric mean of the runtime.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt.bench.runner import LEVEL_NAMES, read_rows

__all__ = ["TIME_SHIFT_US", "RESIDUAL_SHIFT", "QPB_SHIFT", "QpbStats", "qpbenchmark_stats",
           "shifted_geomean", "rejudge", "summarise", "recommend",
           "render_markdown", "write_report", "plot_results"]

#: Shift of the runtime's geometric mean, in µs.
TIME_SHIFT_US = 10.0
#: Shift of the residuals' geometric means (scaled residuals, dimensionless).
RESIDUAL_SHIFT = 1e-12
#: qpbenchmark's shift, for the runtime in seconds and for the absolute residuals alike.
QPB_SHIFT = 10.0
KINDS = ("cone", "cone-large", "qp", "qp-large")


def shifted_geomean(values: Iterable[float], shift: float) -> float:
    """``exp(mean(log(v + shift))) − shift`` over the finite values (nan when there are none),
    computed as ``shift · expm1(mean(log1p(v / shift)))``: the same number without the
    cancellation that turns residuals far below the shift into rounding noise."""
    v = np.asarray([float(x) for x in values], dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan
    return float(shift * np.expm1(np.mean(np.log1p(v / shift))))


def _true(v: Any) -> bool:
    return v is True or v == "True"


def _f(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _runtime_us(r: dict) -> float:
    """The row's runtime in µs; an unsuccessful row counts at its time limit."""
    if not _true(r.get("success")):
        lim = _f(r.get("time_limit"))
        if math.isfinite(lim):
            return lim * 1e6
    return _f(r.get("runtime_s")) * 1e6


def rejudge(r: dict) -> dict:
    """A row with its infeasibility verdicts recomputed from its raw columns by the runner's
    current rule (:func:`pcbfopt.bench.runner.evaluate`): a program without a reference but
    proved empty by the analyser (``expected`` infeasible) is infeasible, and a backend's own
    infeasible claim counts as right there. Rows of older runs read the same as new ones."""
    ref = r.get("reference", "")
    if ref in ("", "unknown") and r.get("expected") == "infeasible":
        ref = "infeasible"
    if ref != "infeasible":
        return r
    r = dict(r, reference="infeasible")
    failed = r.get("status") in ("timeout", "exception", "crash")
    right = not failed and (r.get("status") == "infeasible"
                            or _true(r.get("claimed_infeasible")))
    r["success"] = str(right)
    r["infeasible_right"] = str(right)
    r["wrong_optimal"] = str(_true(r.get("claimed_optimal")))
    return r


def _group_stats(rows: Sequence[dict]) -> dict:
    n = len(rows)
    ok = sum(_true(r.get("success")) for r in rows)
    judged = [r for r in rows if r.get("reference") in ("optimal", "infeasible")]
    inf_rows = [r for r in rows if r.get("reference") == "infeasible"]
    pts = [r for r in rows if _true(r.get("found"))]
    return {
        "rows": n,
        "judged": len(judged),
        "success": ok,
        "success_rate": ok / len(judged) if judged else math.nan,
        "wrong_optimal": sum(_true(r.get("wrong_optimal")) for r in rows),
        "failed": len(judged) - sum(_true(r.get("success")) for r in judged),
        "exceptions": sum(r.get("status") in ("exception", "crash") for r in rows),
        "timeouts": sum(r.get("status") == "timeout" for r in rows),
        "infeasible_rows": len(inf_rows),
        "infeasible_right": sum(_true(r.get("infeasible_right")) for r in inf_rows),
        "false_infeasible": sum(r.get("infeasible_right") == "False"
                                and r.get("reference") == "optimal" for r in rows),
        "sgm_runtime_us": shifted_geomean((_runtime_us(r) for r in judged), TIME_SHIFT_US),
        "median_runtime_us": _median([_f(r.get("runtime_s")) * 1e6 for r in rows]),
        "sgm_primal": shifted_geomean((_f(r.get("primal_rel")) for r in pts), RESIDUAL_SHIFT),
        "sgm_dual": shifted_geomean((_f(r.get("dual_rel")) for r in pts), RESIDUAL_SHIFT),
        "sgm_gap": shifted_geomean((_f(r.get("gap_rel")) for r in pts), RESIDUAL_SHIFT),
        "max_u_err": max((_f(r.get("u_err")) for r in pts
                          if math.isfinite(_f(r.get("u_err")))), default=math.nan),
        "max_u_err_exact": max((_f(r.get("u_err_exact")) for r in pts
                                if math.isfinite(_f(r.get("u_err_exact")))), default=math.nan),
    }


@dataclass(frozen=True)
class QpbStats:
    """qpbenchmark's figures of one backend at one accuracy level (cold start)."""

    rows: int  # attempted (skipped rows excluded)
    skipped: int
    feasible_rows: int  # rows of problems whose reference is not infeasible
    success: int  # found, absolute primal, dual residual and gap < tol (feasible rows)
    wrong_optimal: int
    sgm_runtime_s: float  # shift 10; a row without a solution at its time limit
    sgm_primal: float  # shift 10; a row without a solution (or the figure) at tol
    sgm_dual: float
    sgm_gap: float
    cost_errors: int  # rows with a solution and |f - f*| / (1 + |f*|) > tol
    max_cost_error: float
    median_build_us: float
    median_solve_us: float
    sgm_runtime_norm: float = math.nan
    sgm_primal_norm: float = math.nan
    sgm_dual_norm: float = math.nan
    sgm_gap_norm: float = math.nan

    @property
    def success_rate(self) -> float:
        return self.success / self.feasible_rows if self.feasible_rows else math.nan


def _median(v: Sequence[float]) -> float:
    """The median of the finite values (nan, silently, when there are none: skipped rows)."""
    w = [x for x in v if math.isfinite(x)]
    return float(np.median(w)) if w else math.nan


def _at(v: float, fallback: float) -> float:
    return v if math.isfinite(v) else fallback


def _qpb_one(rows: Sequence[dict]) -> QpbStats:
    attempted = [r for r in rows if r.get("status") != "skipped"]
    feas = [r for r in attempted if r.get("reference") != "infeasible"]
    ok = 0
    rt, pr, du, ga = [], [], [], []
    for r in attempted:
        tol, lim = _f(r.get("tol")), _f(r.get("time_limit"))
        found = _true(r.get("found"))
        p, d, g = (_f(r.get(k)) for k in ("primal_residual", "dual_residual", "duality_gap"))
        rt.append(_at(_f(r.get("runtime_s")), lim) if found else lim)
        pr.append(_at(p, tol) if found else tol)
        du.append(_at(d, tol) if found else tol)
        ga.append(_at(g, tol) if found else tol)
        if r.get("reference") != "infeasible" and found and p < tol and d < tol and g < tol:
            ok += 1
    with_pt = [r for r in attempted if _true(r.get("found"))]
    errs = [(abs(_f(r.get("objective_err"))), _f(r.get("tol"))) for r in with_pt
            if math.isfinite(_f(r.get("objective_err")))]
    builds = [_f(r.get("build_time_s")) * 1e6 for r in with_pt]
    solves = [_f(r.get("solve_time_s")) * 1e6 for r in with_pt]

    def sgm(v: list[float]) -> float:
        return shifted_geomean(v, QPB_SHIFT) if v else math.nan

    return QpbStats(len(attempted), len(rows) - len(attempted), len(feas), ok,
                    sum(_true(r.get("wrong_optimal")) for r in attempted), sgm(rt), sgm(pr),
                    sgm(du), sgm(ga), sum(e > t for e, t in errs),
                    max((e for e, _ in errs), default=math.nan), _median(builds),
                    _median(solves))


def qpbenchmark_stats(rows: Sequence[dict]) -> dict[str, dict[str, QpbStats]]:
    """``{level: {backend: QpbStats}}`` of the cold-start rows, normalised per level so that
    the best backend's shifted geometric mean is 1.0 (see the module)."""
    from dataclasses import replace

    by: dict[tuple, list] = defaultdict(list)
    for r in rows:
        if r.get("start") == "cold":
            by[(r["accuracy"], r["backend"])].append(r)
    out: dict[str, dict[str, QpbStats]] = defaultdict(dict)
    for (lv, b), rs in by.items():
        out[lv][b] = _qpb_one(rs)
    for table in out.values():
        for key in ("sgm_runtime", "sgm_primal", "sgm_dual", "sgm_gap"):
            attr = key + "_s" if key == "sgm_runtime" else key
            vals = [getattr(t, attr) for t in table.values() if math.isfinite(getattr(t, attr))]
            best = min(vals) if vals else math.nan
            for b, t in table.items():
                v = getattr(t, attr)
                norm: dict[str, Any] = {key + "_norm": v / best if best > 0 else math.nan}
                table[b] = replace(t, **norm)
    return dict(out)


def _qpb_table(table: dict[str, QpbStats]) -> list[str]:
    lines = ["| backend | success | wrong optimal | skipped | sgm runtime (ms) | sgm primal | "
             "sgm dual | sgm gap | cost error > tol (max) | build µs | solve µs |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for b in sorted(table, key=lambda k: _nan_last(table[k].sgm_runtime_norm)):
        t = table[b]
        lines.append(
            f"| {b} | {_pct(t.success_rate)} ({t.success}/{t.feasible_rows}) | "
            f"{t.wrong_optimal} | {t.skipped} | {_fmt(t.sgm_runtime_norm, '.2f')} "
            f"({_fmt(1e3 * t.sgm_runtime_s, '.3g')}) | "
            f"{_fmt(t.sgm_primal_norm, '.3g')} | {_fmt(t.sgm_dual_norm, '.3g')} | "
            f"{_fmt(t.sgm_gap_norm, '.3g')} | {t.cost_errors} ({_fmt(t.max_cost_error, '.2g')}) "
            f"| {_fmt(t.median_build_us, '.0f')} | {_fmt(t.median_solve_us, '.0f')} |")
    return lines


def _normalise(table: dict[str, dict], key: str) -> None:
    vals = [s[key] for s in table.values() if math.isfinite(s[key])]
    best = min(vals) if vals else math.nan
    for s in table.values():
        s[key + "_norm"] = s[key] / best if best and math.isfinite(s[key]) else math.nan


def summarise(rows: Sequence[dict]) -> dict:
    """Per (level, backend), per (set, level, backend) and per (kind, level, backend) figures,
    cold start; and warm/cold runtime ratios. Normalised columns end in ``_norm``."""
    rows = [rejudge(r) for r in rows]
    cold = [r for r in rows if r.get("start") == "cold"]
    by: dict[tuple, list] = defaultdict(list)
    for r in cold:
        by[("all", r["accuracy"], r["backend"])].append(r)
        by[("set:" + r["set"], r["accuracy"], r["backend"])].append(r)
        by[("kind:" + r["kind"], r["accuracy"], r["backend"])].append(r)
    out: dict[str, dict] = defaultdict(dict)
    for (scope, level, backend), rs in by.items():
        out[f"{scope}|{level}"][backend] = _group_stats(rs)
    for table in out.values():
        for key in ("sgm_runtime_us", "sgm_primal", "sgm_dual", "sgm_gap"):
            _normalise(table, key)
    warm: dict[tuple, dict] = defaultdict(dict)
    pairs: dict[tuple, dict] = defaultdict(dict)
    for r in rows:
        pairs[(r["set"], r["problem"], r["backend"], r["accuracy"])][r["start"]] = r
    acc: dict[tuple, list] = defaultdict(list)
    for (_s, _p, b, lv), d in pairs.items():
        if "warm" in d and "cold" in d:
            acc[(b, lv)].append((d["cold"], d["warm"]))
    for (b, lv), ps in acc.items():
        tc = shifted_geomean((_runtime_us(c) for c, _ in ps), TIME_SHIFT_US)
        tw = shifted_geomean((_runtime_us(w) for _, w in ps), TIME_SHIFT_US)
        warm[lv][b] = {"pairs": len(ps), "cold_us": tc, "warm_us": tw, "ratio": tw / tc,
                       "cold_success": sum(_true(c.get("success")) for c, _ in ps),
                       "warm_success": sum(_true(w.get("success")) for _, w in ps)}
    return {"tables": dict(out), "warm": dict(warm)}


def recommend(summary: dict, level: str = "mid") -> dict[str, dict]:
    """The default backend per program kind (see the module): ``{kind: {"backend", "why",
    "candidates"}}``. For a cone kind two entries: ``<kind> (exact)`` among the backends that
    solve the cones, and ``<kind> (polytope allowed)`` among all (a QP-only backend answers the
    32-facet inscribed polytope: feasible for the exact program, its u off by the polytope's
    approximation, ``max_u_err_exact``). cvxpy is a baseline, never a default."""
    from pcbfopt.bench.runner import _cones_capable

    rec = {}
    for kind, label, exact in [(k, f"{k} (exact)" if k.startswith("cone") else k,
                                k.startswith("cone")) for k in KINDS] + [
            (k, f"{k} (polytope allowed)", False) for k in KINDS if k.startswith("cone")]:
        table = summary["tables"].get(f"kind:{kind}|{level}")
        if not table:
            continue
        cands = {b: s for b, s in table.items() if b != "cvxpy" and s["judged"]
                 and (not exact or _cones_capable(b))}
        if not cands:
            continue
        best_rate = max(s["success_rate"] for s in cands.values())
        fit = {b: s for b, s in cands.items() if s["wrong_optimal"] == 0
               and s["success_rate"] >= best_rate - 0.01}
        if not fit:
            continue
        b = min(fit, key=lambda k: fit[k]["sgm_runtime_us"])
        s = fit[b]
        rec[label] = {"backend": b, "success_rate": s["success_rate"],
                      "max_u_err_exact": s.get("max_u_err_exact", math.nan),
                      "sgm_runtime_us": s["sgm_runtime_us"], "candidates": sorted(
                          fit, key=lambda k: fit[k]["sgm_runtime_us"]),
                      "why": (f"{s['success']}/{s['judged']} successful, no wrong optimal, "
                              f"shifted geomean {s['sgm_runtime_us']:.0f} µs (fastest of "
                              f"{len(fit)} backends within 1 point of the best success rate "
                              f"{best_rate:.1%}); largest |u − u_exact|∞ "
                              f"{_fmt(s.get('max_u_err_exact', math.nan), '.2g')}")}
    return rec


def _fmt(v: float, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec)


def _pct(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{100 * v:.1f} %"


def _res(v: float) -> str:
    """A residual's shifted geomean; below the shift it is rounding: ``< 1e-12``."""
    if isinstance(v, float) and math.isfinite(v) and v < RESIDUAL_SHIFT:
        return f"< {RESIDUAL_SHIFT:g}"
    return _fmt(v, ".2g")


def _level_table(table: dict[str, dict]) -> list[str]:
    lines = ["| backend | rows | success | wrong optimal | unsuccessful (time-outs) | sgm runtime "
             "(norm.) | sgm runtime µs | median µs | sgm primal | sgm dual | sgm gap | "
             "max abs u error |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for b in sorted(table, key=lambda k: (table[k]["sgm_runtime_us_norm"]
                                          if math.isfinite(table[k]["sgm_runtime_us_norm"])
                                          else math.inf)):
        s = table[b]
        lines.append(
            f"| {b} | {s['rows']} | {_pct(s['success_rate'])} | {s['wrong_optimal']} | "
            f"{s['failed']} ({s['timeouts']}) | {_fmt(s['sgm_runtime_us_norm'], '.2f')} | "
            f"{_fmt(s['sgm_runtime_us'], '.0f')} | {_fmt(s['median_runtime_us'], '.0f')} | "
            f"{_res(s['sgm_primal'])} | {_res(s['sgm_dual'])} | "
            f"{_res(s['sgm_gap'])} | {_fmt(s['max_u_err'], '.2g')} |")
    return lines


def render_markdown(rows: Sequence[dict], meta: dict | None = None,
                    refs: Sequence[dict] = ()) -> str:
    """The report (Markdown) of the rows of a results CSV (and its run.json, references)."""
    meta = meta or {}
    rows = [rejudge(r) for r in rows]
    summ = summarise(rows)
    tables = summ["tables"]
    levels = [lv for lv in LEVEL_NAMES if f"all|{lv}" in tables]
    sets = sorted({r["set"] for r in rows})
    backends = sorted({r["backend"] for r in rows})
    info = meta.get("set_info", {})
    user = [st for st in sets if st in info]
    title = ("the problems of " + ", ".join(f"`{st}`" for st in user) if user
             else "the step programs of pcbfopt")
    L = [f"# Solver benchmark: {title}", ""]
    if meta:
        commit = meta.get("commit", "?")
        where = f"(commit {commit}), " if commit not in ("", "?") else "(an installed copy), "
        L += [f"Generated by `{meta.get('command', 'pcbfopt bench run --suite programs')}` "
              f"{where}{meta.get('started', '?')} – "
              f"{meta.get('finished', '?')} UTC; time limit {meta.get('time_limit', '?')} s per "
              f"solve, runtime = median of {meta.get('repeats', '?')} timed solves after one "
              f"untimed one.", ""]
        for rr in meta.get("reruns", ()):
            L += [f"Rerun: the {rr.get('rows', '?')} rows of `{rr.get('backend', '?')}` at "
                  f"commit {rr.get('commit', '?')}, {rr.get('started', '?')} UTC: "
                  f"{rr.get('why', '')}", ""]
        mach = meta.get("machine", {})
        if mach:
            L += ["## Machine and versions", "",
                  f"- {mach.get('cpu', '?')}, {mach.get('cores', '?')} logical cores, "
                  f"{mach.get('platform', '?')}",
                  "- " + ", ".join(f"{k} {v}" for k, v in meta.get("versions", {}).items()), ""]
    L += ["## What is measured", "",
          f"{len(rows)} rows: {len({(r['set'], r['problem']) for r in rows})} programs in "
          f"{len(sets)} sets × {len(backends)} backends × accuracy {', '.join(levels)} "
          f"(tolerance {' / '.join(_fmt(rows_tol(rows, lv), 'g') for lv in levels)}, each "
          "backend's own parameters: "
          "`pcbfopt.solvers.accuracy`) × cold start, and warm start (from the previous step's "
          "reference solution) for the backends that take one on consecutive steps.",
          "",
          "- **success**: a point with scaled primal residual ≤ tol and relative objective error "
          "|f − f\\*| / (1 + |f\\*|) ≤ tol against the reference, or, on a program the "
          "reference finds infeasible, the verdict infeasible (pcbfopt's, with a Farkas "
          "certificate it checked, or the backend's own claim where pcbfopt found none to "
          "check); the reference: clarabel at pcbfopt's defaults (tighter than 1e-9) accepted "
          "on pcbfopt's verdict, else the second backend, else the feasibility analyser's proof "
          "of emptiness;",
          "- **wrong optimal**: the backend's own status said optimal, but the program is "
          "infeasible or the point is off by more than 10 × tol (residual or objective);",
          f"- **sgm runtime**: shifted geometric mean, shift {TIME_SHIFT_US:g} µs, of the wall "
          "time of `Solver(backend, **settings).solve(program)` (pcbfopt's conversion and "
          "checks included), unsuccessful rows counted at the time limit, normalised to the "
          "best = 1.0 (see `pcbfopt.bench.report` for why µs and 10);",
          f"- **sgm primal / dual / gap**: shifted geometric means (shift {RESIDUAL_SHIFT:g}) of "
          "pcbfopt's scaled figures (the primal residual over 1 + the largest right-hand side, "
          "the dual residual over its row scale, the gap over 1 + |objective|) over the rows "
          "with a point, as values (normalised to the best = 1.0 in `summary.json`: the best is "
          "often at the shift, so the ratios say little); cvxpy's duals are not read (–); "
          "**max abs u error**: the largest ‖u − u_ref‖∞;",
          "- QP-only backends solve the 32-facet inscribed polytope of a cone program and are "
          "judged against the polytope's reference; cvxpy (the modelling-layer baseline) builds "
          "a cvxpy problem from the same arrays for every program and solves it with CLARABEL "
          "(build + solve timed).", ""]
    ref_status = {(r["set"], r["problem"]): r["status"] for r in refs
                  if r.get("form") == "exact"}

    def n_infeasible(st: str) -> int:
        probs = {r["problem"] for r in rows if r["set"] == st}
        return sum(ref_status.get((st, p)) == "infeasible" for p in probs)

    if user:
        L += ["## Your problems", "",
              "| set | folder | problems | formats | variables | constraint rows | nonzeros "
              "(P, G, A) | density | stored sparse | with bounds | infeasible (reference) | "
              "files not read |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for st in user:
            d = info[st]
            fm = ", ".join(f"{v} {k}" for k, v in d.get("formats", {}).items())

            def rng(v: Sequence, spec: str = "d") -> str:
                a, b = (format(x, spec) for x in v)
                return a if a == b else f"{a} – {b}"

            L.append(f"| {st} | `{d['folder']}` | {d['problems']} | {fm} | "
                     f"{rng(d['variables'])} | {rng(d['rows'])} | {rng(d['nnz'])} | "
                     f"{rng(d['density'], '.2g')} | {d['sparse']} | {d['bounds']} | "
                     f"{n_infeasible(st)} | {d['rejected']} |")
        L += ["", "Rows: equalities and inequalities (two-sided rows of a `.mat` count once "
              "per finite side, as qpbenchmark converts them). Stored sparse: solved sparse by "
              "the backends that take sparse matrices (clarabel natively; osqp, piqp, "
              "proxsuite and qpsolvers' sparse solvers through qpsolvers); a dense-only "
              "backend gets the dense matrices, or a skipped row when they would be too "
              "large. Warm start: the files of a folder without a `manifest.json` are "
              "independent problems, so they run cold only (a manifest whose entries name their "
              "`prev` problem makes a chain, warm-started from the previous reference "
              "solution where a backend takes a start).", ""]
    builtin = [st for st in sets if st not in info]
    if builtin:
        L += ["## Problem sets", "",
              "Built-in sets: step programs along closed-loop tracking runs of the default "
              "scenario (n = 2) and its n = 3 variant, written by `pcbfopt bench generate` "
              "(one `.npz` a program, `manifest.json` per set). `seq`: consecutive steps of "
              "one run (warm start from the previous step's solution); `ind`: steps drawn "
              "from four other runs.", "",
              "| set | programs | kind | infeasible (reference) | what |", "|---|---|---|---|---|"]
        for st in builtin:
            probs = sorted({r["problem"] for r in rows if r["set"] == st})
            kinds = sorted({r["kind"] for r in rows if r["set"] == st})
            L.append(f"| {st} | {len(probs)} | {', '.join(kinds)} | {n_infeasible(st)} | "
                     f"{meta.get('sets', {}).get(st, '')} |")
        L.append("")
    qpb = qpbenchmark_stats(rows)
    if qpb:
        L += ["## qpbenchmark's metrics (cold start)", "",
              "Computed as qpbenchmark does: **success** = a solution with absolute primal "
              "residual, dual residual and duality gap all < tol (over the problems the "
              "reference does not find infeasible); **sgm** = shifted geometric mean, shift "
              f"{QPB_SHIFT:g} (runtime in seconds; a row without a solution counts at the time "
              "limit, and at tol for the residuals; a missing figure at tol), normalised so "
              "that the best backend is 1.0; **cost error** |f − f\\*| / (1 + |f\\*|) against "
              "the reference; **build** (matrix conversion, setup) and **solve** times apart, "
              "medians over the rows with a solution (through qpsolvers, the sub-solver's own "
              "setup counts as build where it reports one: osqp, scs, clarabel; otherwise it "
              "stays in solve); **skipped**: rows not run (a dense-only backend on a problem too "
              "large to densify), not counted: a backend with skipped rows is compared on fewer "
              "(and smaller) problems. cvxpy's duals are not read, so it never passes "
              "the dual test here.", ""]
        for lv in levels:
            if lv in qpb:
                L += [f"### Accuracy {lv} (tol {_fmt(_f(rows_tol(rows, lv)), 'g')})", ""]
                L += _qpb_table(qpb[lv])
                L.append("")
        skips = sorted({r.get("error", "") for r in rows if r.get("status") == "skipped"})
        if skips:
            L += ["Skipped rows: " + "; ".join(skips[:5]) + ("; …" if len(skips) > 5 else ""),
                  ""]
    rec = recommend(summ)
    if rec and not user:
        L += ["## Recommended default backend per program kind", "",
              "| kind | backend | why |", "|---|---|---|"]
        for kind, r in rec.items():
            L.append(f"| {kind} | **{r['backend']}** | {r['why']} |")
        L += ["", "Kinds: `cone` programs with second-order cones, `qp` with linear "
              "constraints only; `-large` more than 64 linear rows (128-facet polytopes, the "
              "K = 100 / 1000 sampled rows). Chosen from the mid-accuracy cold-start rows: no "
              "wrong optimal answer, success within 1 point of the best, then the smallest "
              "shifted geometric mean of the runtime.", ""]
    for lv in levels:
        L += [f"## All programs, accuracy {lv}, cold start", ""]
        L += _level_table(tables[f"all|{lv}"])
        L.append("")
    for kind in KINDS:
        t = tables.get(f"kind:{kind}|mid")
        if t:
            L += [f"## Kind `{kind}`, accuracy mid, cold start", ""]
            L += _level_table(t)
            L.append("")
    if summ["warm"]:
        L += ["## Warm start (consecutive steps)", "",
              "| accuracy | backend | pairs | sgm cold µs | sgm warm µs | warm / cold | "
              "success cold | success warm |", "|---|---|---|---|---|---|---|---|"]
        for lv in levels:
            for b, s in sorted(summ["warm"].get(lv, {}).items()):
                L.append(f"| {lv} | {b} | {s['pairs']} | {_fmt(s['cold_us'], '.0f')} | "
                         f"{_fmt(s['warm_us'], '.0f')} | {_fmt(s['ratio'], '.2f')} | "
                         f"{s['cold_success']} | {s['warm_success']} |")
        L.append("")
    L += ["## Infeasibility verdicts (all levels, cold)", "",
          "| backend | infeasible rows | right | missed | false 'infeasible' on feasible |",
          "|---|---|---|---|---|"]
    for b in backends:
        rs = [r for r in rows if r["backend"] == b and r.get("start") == "cold"]
        s = _group_stats(rs)
        L.append(f"| {b} | {s['infeasible_rows']} | {s['infeasible_right']} | "
                 f"{s['infeasible_rows'] - s['infeasible_right']} | {s['false_infeasible']} |")
    L.append("")
    L += ["## Why rows were unsuccessful (all levels, cold start)", "",
          "The commonest causes per backend (pcbfopt's status: the backend's own text).", "",
          "| backend | unsuccessful | causes |", "|---|---|---|"]
    for b in backends:
        bad = [r for r in rows if r["backend"] == b and r.get("start") == "cold"
               and r.get("reference") in ("optimal", "infeasible")
               and not _true(r.get("success"))]
        if not bad:
            continue
        causes: dict[str, int] = defaultdict(int)
        for r in bad:
            text = (r.get("error") or r.get("backend_status") or "").split(";")[0][:70]
            causes[f"{r.get('status')}: {text}"] += 1
        top = sorted(causes.items(), key=lambda kv: -kv[1])[:3]
        L.append(f"| {b} | {len(bad)} | " + "; ".join(
            f"{n} × {c.replace('|', '/')}" for c, n in top) + " |")
    L.append("")
    L += ["## Per set (cold start): success rate low / mid / high, sgm runtime µs at mid", ""]
    for st in sets:
        L += [f"### {st}", ""]
        L += ["| backend | success low | success mid | success high | wrong optimal | "
              "sgm µs (mid) | norm. |", "|---|---|---|---|---|---|---|"]
        mid = tables.get(f"set:{st}|mid", {})
        for b in sorted(mid, key=lambda k: _nan_last(mid[k]["sgm_runtime_us"])):
            cells = [_pct(tables.get(f"set:{st}|{lv}", {}).get(b, {}).get(
                "success_rate", math.nan)) for lv in ("low", "mid", "high")]
            wrong = sum(tables.get(f"set:{st}|{lv}", {}).get(b, {}).get("wrong_optimal", 0)
                        for lv in levels)
            L.append(f"| {b} | {' | '.join(cells)} | {wrong} | "
                     f"{_fmt(mid[b]['sgm_runtime_us'], '.0f')} | "
                     f"{_fmt(mid[b]['sgm_runtime_us_norm'], '.2f')} |")
        L.append("")
    if refs:
        n = len(refs)
        st = defaultdict(int)
        for r in refs:
            k = r["status"]
            if k == "unknown" and r.get("expected") == "infeasible":
                k = "infeasible by the analyser (no certificate passed pcbfopt's check)"
            st[k] += 1
        dis = [r for r in refs if r.get("agrees_with_expected") == "False"]
        sec = [_f(r.get("second_u_err")) for r in refs if r.get("second_u_err")]
        L += ["## References", "",
              f"{n} references (program × form): " + ", ".join(f"{k} {v}" for k, v in
                                                             sorted(st.items())) + ". "
              f"Against the feasibility analyser: {len(dis)} disagreements. Second backend "
              f"(DAQP on QPs, IPOPT on cones): largest |Δu|∞ {_fmt(max(sec, default=math.nan))} "
              f"over {len(sec)} optimal references.", ""]
    return "\n".join(L)


def rows_tol(rows: Sequence[dict], level: str) -> float:
    """The tolerance of ``level`` as the rows record it."""
    return next((_f(r.get("tol")) for r in rows if r.get("accuracy") == level), math.nan)


def _nan_last(v: float) -> float:
    return v if math.isfinite(v) else math.inf


def _kinds_from(programs: str | os.PathLike) -> dict[tuple, str]:
    """(set, program) -> :func:`pcbfopt.bench.problems.program_kind` of the problem files."""
    from pcbfopt.bench.problems import info_kind, load_sets, program_kind
    from pcbfopt.program.cone import Program

    return {(s.name, e.name): info_kind(e.info) if e.info is not None
            else program_kind(Program.load(e.path))
            for s in load_sets(programs) for e in s.programs}


def write_report(results_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                 programs: str | os.PathLike | None = None) -> Path:
    """Write ``report.md`` (and ``summary.json``: the recommendation and the all-programs and
    per-kind tables) of ``results_dir/results.csv``; with
    ``programs`` (the sets' folder) each row's kind is read from its program file (rows of a
    run made before a kind was split keep the current classification)."""
    d = Path(results_dir)
    rows = read_rows(d / "results.csv")
    if not rows:
        from pcbfopt.errors import ParameterError

        raise ParameterError(f"{d / 'results.csv'} holds no rows: run `pcbfopt bench run` first")
    if programs is not None and Path(programs).is_dir():
        kinds = _kinds_from(programs)
        rows = [dict(r, kind=kinds.get((r["set"], r["problem"]), r["kind"])) for r in rows]
    meta = json.loads((d / "run.json").read_text()) if (d / "run.json").is_file() else {}
    refs = read_rows(d / "references.csv")
    text = render_markdown(rows, meta, refs)
    path = Path(out) if out is not None else d / "report.md"
    path.write_text(text + "\n")
    summ = summarise(rows)
    tables = {k: v for k, v in summ["tables"].items() if not k.startswith("set:")}
    (d / "summary.json").write_text(json.dumps(
        {"recommended": recommend(summ), "tables": tables, "warm": summ["warm"]},
        indent=1, default=lambda v: None))
    return path


def plot_results(results_dir: str | os.PathLike) -> list[Path]:
    """``runtime_by_backend.png`` (runtime distributions per backend, mid, cold) and
    ``success_by_accuracy.png`` (success rate against accuracy, per backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = Path(results_dir)
    rows = read_rows(d / "results.csv")
    if not rows:
        from pcbfopt.errors import ParameterError

        raise ParameterError(f"{d / 'results.csv'} holds no rows: run `pcbfopt bench run` first")
    summ = summarise(rows)
    out = []
    mid = [r for r in rows if r["accuracy"] == "mid" and r["start"] == "cold"]
    backends = sorted({r["backend"] for r in mid}, key=lambda b: summ["tables"].get(
        "all|mid", {}).get(b, {}).get("sgm_runtime_us", math.inf))
    data = [[_f(r["runtime_s"]) * 1e6 for r in mid if r["backend"] == b
             and math.isfinite(_f(r["runtime_s"]))] for b in backends]
    if backends:
        fig, ax = plt.subplots(figsize=(10, 5), dpi=120)
        ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(backends) + 1), backends, rotation=35, ha="right")
        ax.set_yscale("log")
        ax.set_ylabel("wall time of one solve (µs)")
        ax.set_title("runtime per backend, accuracy mid, cold start (box 25-75 %, whiskers 5-95 %)")
        fig.tight_layout()
        p = d / "runtime_by_backend.png"
        fig.savefig(p)
        plt.close(fig)
        out.append(p)
    levels = [lv for lv in LEVEL_NAMES if f"all|{lv}" in summ["tables"]]
    if levels:
        fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
        allb = sorted({b for lv in levels for b in summ["tables"][f"all|{lv}"]})
        colours = plt.cm.tab20(np.linspace(0, 1, max(len(allb), 2)))
        markers = "osD^vP*Xh<>p"
        for i, b in enumerate(allb):
            ys = [100 * summ["tables"][f"all|{lv}"].get(b, {}).get("success_rate", math.nan)
                  for lv in levels]
            ax.plot(levels, ys, marker=markers[i % len(markers)], color=colours[i],
                    ls="--" if b.startswith("qpsolvers:") else "-", label=b)
        ax.set_xlabel("accuracy (low 1e-3, mid 1e-6, high 1e-9)")
        ax.set_ylabel("success rate (%)")
        ax.set_title("success against accuracy, cold start, all programs")
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        p = d / "success_by_accuracy.png"
        fig.savefig(p)
        plt.close(fig)
        out.append(p)
    return out
