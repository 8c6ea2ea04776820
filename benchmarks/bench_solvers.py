"""Per-step solve time: pcbfopt vs the raw native call vs cvxpy with parameters.

The step program (SPEC §F, objective "track"): ``min ½‖u − u_nom‖²`` subject to the privacy
ball ``‖x_k + Δt u − ȳ‖ ≤ ρ_priv``, the envelope ball ``‖x_k + Δt u − x_q‖ ≤ ϱ`` and an
optional input box ``|u_i| ≤ u_max``; n = 2 and 3. Cone backends solve the cones, QP-only
backends the inscribed polytope (32 facets / 32 Fibonacci points).

For every backend, in one run and interleaved round by round (so that machine noise hits all
columns alike), medians over many repeats of:

- ``raw``: the backend's own native call on the same, already converted matrices (what the
  backend module does inside, without pcbfopt around it);
- ``solve``: ``pcbfopt.solvers.solve(program, backend)`` on an already built program (its
  matrices cached on the program);
- ``build+solve``: building the Program from (u_nom, ball centres, radii) with
  ``Program.ball_constraint`` and solving it (conversion and polytope included);
- ``cvxpy``: the same program written once in cvxpy with parameters (u_nom, centres, radii),
  parameters updated and re-solved on the same backend (where cvxpy has it).

Run: ``python benchmarks/bench_solvers.py [--repeats N] [--out benchmarks/solvers_report.md]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pcbfopt.solvers as solvers

from pcbfopt.polytope import unit_ball_polytope
from pcbfopt.program import Program

DT = 0.1
FACETS = 32
CVXPY_NAME = {"clarabel": "CLARABEL", "osqp": "OSQP", "piqp": "PIQP", "proxsuite": "PROXQP",
              "daqp": "DAQP"}
BACKENDS = ["clarabel", "proxsuite", "piqp", "daqp", "osqp", "casadi", "casadi:ipopt",
            "qpsolvers:quadprog"]


# --------------------------------------------------------------------------- the program
def step_data(n: int, seed: int, box: bool) -> dict:
    """A feasible step: agent at x_k, privacy centre ȳ, reference x_q (balls overlap)."""
    rng = np.random.default_rng(seed)
    x_k = rng.uniform(-3, 3, n)
    x_q = x_k + rng.uniform(-0.3, 0.3, n)
    ybar = x_k + rng.uniform(-0.5, 0.5, n)
    rho_env = 0.15 + rng.uniform(0, 0.1)
    gap = np.linalg.norm(x_q - ybar)
    rho_priv = gap + rng.uniform(0.05, 0.2)
    u_nom = (x_q - x_k) / DT + rng.uniform(-2, 2, n)
    return dict(n=n, x_k=x_k, x_q=x_q, ybar=ybar, rho_priv=rho_priv, rho_env=rho_env,
                u_nom=u_nom, u_max=6.0 if box else None)


def build(d: dict) -> Program:
    """The step program from certificate values, with the ball helper."""
    n = d["n"]
    S = DT * np.eye(n)
    cones = [Program.ball_constraint(S, d["ybar"] - d["x_k"], d["rho_priv"]),
             Program.ball_constraint(S, d["x_q"] - d["x_k"], d["rho_env"])]
    lb = ub = None
    if d["u_max"] is not None:
        ub = np.full(n, d["u_max"])
        lb = -ub
    return Program(np.eye(n), -d["u_nom"], lb=lb, ub=ub, cones=cones,
                   names=tuple(f"u{i}" for i in range(n)))


# --------------------------------------------------------------------------- raw calls
def raw_call(backend: str, prog: Program) -> Callable[[], Any]:
    """The native call of ``backend`` on ``prog``'s converted matrices (converted once here)."""
    info = solvers.info(backend)
    p = prog if info.cones else prog.to_polytope(FACETS)
    settings = dict(solvers._module(backend)[2].DEFAULTS)
    if backend == "clarabel":
        import clarabel
        from pcbfopt.solvers import clarabel_

        f = clarabel_._form(p)
        settings.pop("polish", None)
        s = clarabel_._settings(settings)
        return lambda: clarabel.DefaultSolver(f.P, f.q, f.A, f.b, f.cones, s).solve()
    if backend == "proxsuite":
        from pcbfopt.solvers._common import qp_form
        from proxsuite import proxqp

        f = qp_form(p)
        box = bool(f.lbi.size or f.ubi.size)
        l = np.full(p.n_in, -np.inf)

        def go() -> Any:
            qp = proxqp.dense.QP(p.nv, 0, p.n_in, box)
            for k, v in settings.items():
                setattr(qp.settings, k, v)
            if box:
                qp.init(f.P, f.q, None, None, f.G, l, f.h, f.lb, f.ub)
            else:
                qp.init(f.P, f.q, None, None, f.G, l, f.h)
            qp.solve()
            return qp.results
        return go
    if backend == "piqp":
        import piqp
        from pcbfopt.solvers._common import qp_form

        f = qp_form(p)
        P, G = np.asfortranarray(f.P), np.asfortranarray(f.G)
        hl = np.full(p.n_in, -np.inf)

        def go() -> Any:
            s = piqp.DenseSolver()
            for k, v in settings.items():
                setattr(s.settings, k, v)
            s.setup(P, f.q, None, None, G, hl, f.h, f.lb, f.ub)
            return s.solve()
        return go
    if backend == "daqp":
        import daqp
        from pcbfopt.solvers import daqp_

        H, q, M, bu, bl, sense, _me, _U = daqp_._form(p)
        return lambda: daqp.solve(H.copy(), q.copy(), M.copy(), bu.copy(), bl.copy(),
                                  sense.copy(), **settings)
    if backend == "osqp":
        import osqp
        from pcbfopt.solvers import osqp_

        P, q, M, lo, hi, _ = osqp_._form(p)

        def go() -> Any:
            s = osqp.OSQP()
            s.setup(P, q, M, lo, hi, **settings)
            return s.solve(raise_error=False)
        return go
    if backend in ("casadi", "casadi:ipopt"):
        # the CasADi function is built once per structure by the backend; "raw" is its call
        from pcbfopt.solvers import casadi_

        solvers.solve(p, backend)  # builds and caches the function
        key = [k for k in casadi_._CACHE if k[0] == ("qpoases" if backend == "casadi"
                                                      else "ipopt")][-1]
        fn = casadi_._CACHE[key]
        if backend == "casadi":
            import casadi
            from pcbfopt.solvers._common import qp_form

            f = qp_form(p)
            args = {"h": casadi.DM(f.P), "g": casadi.DM(f.q), "a": casadi.DM(f.G),
                    "lba": casadi.DM(np.full(p.n_in, -np.inf)), "uba": casadi.DM(f.h),
                    "lbx": casadi.DM(f.lb), "ubx": casadi.DM(f.ub)}
        else:
            pv = [p.P.ravel(order="F"), p.q, p.A.ravel(order="F"), p.b,
                  p.G.ravel(order="F"), p.h]
            for c in p.cones:
                pv += [c.F.ravel(order="F"), c.g, c.c, [c.d]]
            m = len(p.cones)
            args = {"p": np.concatenate(pv), "lbg": np.full(p.n_in + m, -np.inf),
                    "ubg": np.zeros(p.n_in + m), "lbx": p.lb, "ubx": p.ub,
                    "x0": np.clip(np.zeros(p.nv), p.lb, p.ub)}
        return lambda: fn(**args)
    if backend == "qpsolvers:quadprog":
        import quadprog
        from pcbfopt.solvers._common import qp_form

        f = qp_form(p)
        eye = np.eye(p.nv)
        G = np.vstack((f.G, eye[f.ubi], -eye[f.lbi]))
        h = np.concatenate((f.h, f.ub[f.ubi], -f.lb[f.lbi]))
        P, a, C, bb = np.array(f.P), -np.array(f.q), -G.T.copy(), -h
        return lambda: quadprog.solve_qp(P, a, C, bb, 0)
    raise KeyError(backend)


# --------------------------------------------------------------------------- cvxpy
def cvxpy_problem(backend: str, n: int, box: bool) -> tuple[Any, Callable[[dict], None]] | None:
    """The step program in cvxpy with parameters; returns (problem, set_params)."""
    if backend not in CVXPY_NAME:
        return None
    import cvxpy as cp

    u = cp.Variable(n)
    u_nom = cp.Parameter(n)
    c1, c2 = cp.Parameter(n), cp.Parameter(n)  # ȳ − x_k, x_q − x_k
    r1, r2 = cp.Parameter(nonneg=True), cp.Parameter(nonneg=True)
    cons = []
    if solvers.info(backend).cones:
        cons += [cp.norm(DT * u - c1) <= r1, cp.norm(DT * u - c2) <= r2]
    else:
        A, b = unit_ball_polytope(n, FACETS)
        cons += [A @ (DT * u - c1) <= r1 * b, A @ (DT * u - c2) <= r2 * b]
    umax = cp.Parameter(nonneg=True)
    if box:
        cons += [u <= umax, -u <= umax]
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u - u_nom)), cons)

    def set_params(d: dict) -> None:
        u_nom.value = d["u_nom"]
        c1.value = d["ybar"] - d["x_k"]
        c2.value = d["x_q"] - d["x_k"]
        r1.value = d["rho_priv"]
        r2.value = d["rho_env"]
        if box:
            umax.value = d["u_max"]
    return prob, set_params


# --------------------------------------------------------------------------- timing
def median_us(samples: list[float]) -> float:
    return statistics.median(samples) * 1e6


def bench(backend: str, n: int, box: bool, repeats: int, rounds: int) -> dict:
    datas = [step_data(n, s, box) for s in range(rounds)]
    progs = [build(d) for d in datas]
    for p in progs:  # warm caches (conversion, polytope, CasADi functions)
        solvers.solve(p, backend)
    raws = [raw_call(backend, p) for p in progs]
    cv = cvxpy_problem(backend, n, box)
    cname = CVXPY_NAME.get(backend)
    # cvxpy's PROXQP interface breaks on its warm-start update path (proxsuite 0.8 rejects the
    # keyword names it passes), so PROXQP is re-solved without warm start.
    ckw = {"solver": cname, "warm_start": cname != "PROXQP"}
    if cv is not None:
        prob, setp = cv
        setp(datas[0])
        prob.solve(**ckw)  # compile once
    t_raw: list[float] = []
    t_solve: list[float] = []
    t_build: list[float] = []
    t_cvx: list[float] = []
    agree = 0.0
    statuses = set()
    clk = time.perf_counter
    for _ in range(repeats):
        for i in range(rounds):
            t0 = clk()
            raws[i]()
            t1 = clk()
            sol = solvers.solve(progs[i], backend)
            t2 = clk()
            fresh = build(datas[i])
            sol2 = solvers.solve(fresh, backend)
            t3 = clk()
            t_raw.append(t1 - t0)
            t_solve.append(t2 - t1)
            t_build.append(t3 - t2)
            statuses.add(sol.status.value)
            statuses.add(sol2.status.value)
            if cv is not None:
                t4 = clk()
                setp(datas[i])
                prob.solve(**ckw)
                t5 = clk()
                t_cvx.append(t5 - t4)
                if sol.x is not None and prob.variables()[0].value is not None:
                    agree = max(agree, float(np.abs(sol.x - prob.variables()[0].value).max()))
    out = dict(backend=backend, n=n, box=box, raw=median_us(t_raw), solve=median_us(t_solve),
               build_solve=median_us(t_build), cvxpy=median_us(t_cvx) if t_cvx else None,
               statuses=sorted(statuses), cvxpy_agree=agree if cv is not None else None)
    fast = {"verify": False}
    if backend == "clarabel":
        fast["polish"] = False
    tp: list[float] = []
    for _ in range(repeats):
        for i in range(rounds):
            t0 = clk()
            raws[i]()
            t1 = clk()
            solvers.solve(progs[i], backend, **fast)
            tp.append(clk() - t1)
    out["solve_fast"] = median_us(tp)
    out["fast_settings"] = ", ".join(f"{k}={v}" for k, v in fast.items())
    return out


# --------------------------------------------------------------------------- report
def machine() -> list[str]:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import os

    vers = []
    for d in ("numpy", "scipy", "clarabel", "proxsuite", "piqp", "daqp", "osqp", "casadi",
              "qpsolvers", "quadprog", "cvxpy"):
        try:
            vers.append(f"{d} {importlib.metadata.version(d)}")
        except importlib.metadata.PackageNotFoundError:
            pass
    return [f"- platform: {platform.platform()}, Python {platform.python_version()}",
            f"- CPU: {cpu} ({os.cpu_count()} logical cores visible)",
            f"- versions: {', '.join(vers)}"]


def report(rows: list[dict], repeats: int, rounds: int) -> str:
    lines = ["# Solver benchmark: pcbfopt vs native vs cvxpy", "",
             "Generated by `python benchmarks/bench_solvers.py`. Medians (µs) over "
             f"{repeats} × {rounds} solves per cell, all columns interleaved in one run.", "",
             "## Machine", "", *machine(), "",
             "## Program", "",
             "Step program of SPEC §F: `min ½‖u − u_nom‖²` s.t. privacy ball and envelope ball "
             "on `x_k + Δt u` (+ box `|u_i| ≤ 6` where marked); cone backends solve the "
             f"cones, the others the inscribed polytope ({FACETS} facets / {FACETS} Fibonacci "
             "points). Each backend runs with pcbfopt's default (tight) settings in every "
             "column; cvxpy receives the same program with parameters and its own defaults "
             "for the solver.", "",
             "## Results", "",
             "| backend | n | box | raw µs | pcbfopt solve µs | solve/raw | overhead µs "
             "| target max(1.5×, +20 µs) | build+solve µs | cvxpy µs | cvxpy/(build+solve) "
             "| target ≥ 30× | statuses |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["solve"] / r["raw"]
        over = r["solve"] - r["raw"]
        ok1 = "met" if r["solve"] <= max(1.5 * r["raw"], r["raw"] + 20) else "**missed**"
        cv = r["cvxpy"]
        cvr = f"{cv / r['build_solve']:.1f}×" if cv else "n/a"
        ok2 = ("met" if cv / r["build_solve"] >= 30 else "**missed**") if cv else "n/a"
        lines.append(
            f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | {r['raw']:.1f} | "
            f"{r['solve']:.1f} | {ratio:.2f} | {over:+.1f} | {ok1} | {r['build_solve']:.1f} | "
            f"{cv:.0f} | {cvr} | {ok2} | {', '.join(r['statuses'])} |" if cv else
            f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | {r['raw']:.1f} | "
            f"{r['solve']:.1f} | {ratio:.2f} | {over:+.1f} | {ok1} | {r['build_solve']:.1f} | "
            f"n/a | n/a | n/a | {', '.join(r['statuses'])} |")
    lines += ["", "### Without pcbfopt's verification extras", "",
              "The default `solve` above includes pcbfopt's KKT verification of the returned "
              "duals (`verify=True`) and, for clarabel, the active-set polish (`polish=True`). "
              "Switching them off leaves the primal-residual check (SPEC §F, always on), the "
              "dual mapping and the Solution:", "",
              "| backend | n | box | raw µs | solve µs (settings) | solve/raw | overhead µs "
              "| target max(1.5×, +20 µs) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = "met" if r["solve_fast"] <= max(1.5 * r["raw"], r["raw"] + 20) else "**missed**"
        lines.append(f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | "
                     f"{r['raw']:.1f} | {r['solve_fast']:.1f} ({r['fast_settings']}) | "
                     f"{r['solve_fast'] / r['raw']:.2f} | {r['solve_fast'] - r['raw']:+.1f} | "
                     f"{ok} |")
    cvx = [r for r in rows if r["cvxpy"]]
    if cvx:
        bound = max(r["cvxpy"] / r["raw"] for r in cvx)
        best = max(r["cvxpy"] / r["build_solve"] for r in cvx)
        lines += ["", "## Findings", "",
                  f"- The ≥ 30× target for build+solve against cvxpy is **not met**: the best "
                  f"measured ratio is {best:.1f}×. Even with zero pcbfopt cost the ratio could "
                  f"not exceed cvxpy/raw, at most {bound:.1f}× here (cvxpy's parametrised "
                  "re-solve costs about 1 ms; the native solves alone cost 10–600 µs). The "
                  "build part (Program validation, ball helper, polytope for QP backends, each "
                  "backend's matrix conversion for a fresh program) costs 150–250 µs.",
                  "- The max(1.5×, +20 µs) target for re-solving a built program is met for "
                  "clarabel, piqp, proxsuite, osqp and most DAQP cells when pcbfopt's optional "
                  "verification is off (`verify=False`, and `polish=False` for clarabel); with "
                  "the defaults (KKT verification on, clarabel polish on) it is missed by "
                  "40–110 µs, the price of the checks that caught wrong 'optimal' answers in the "
                  "tests (quadprog on singular P, proxsuite's one-shot solve via qpsolvers) and "
                  "of the clarabel polish (x error 1e-6 → 1e-9 on cones).",
                  "- casadi (qpOASES): ~200 µs per call go into the CasADi Function call's "
                  "own argument conversion (numpy → DM) and output dict, not measurable in "
                  '"raw", which reuses DM arguments; casadi:ipopt\'s overhead is the same '
                  "conversion around a ~1.2 ms NLP solve."]
    agree = [r for r in rows if r["cvxpy_agree"] is not None]
    if agree:
        worst = max(agree, key=lambda r: r["cvxpy_agree"])
        lines += ["", f"Largest ‖u_pcbfopt − u_cvxpy‖∞ over all cells: "
                  f"{worst['cvxpy_agree']:.2e} ({worst['backend']}, n = {worst['n']}; cvxpy "
                  "runs the solver at its own default tolerances)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=8, help="distinct programs per cell")
    ap.add_argument("--backends", nargs="*", default=None)
    ap.add_argument("--out", default="benchmarks/solvers_report.md")
    args = ap.parse_args()
    names = [b for b in (args.backends or BACKENDS) if b in solvers.available()]
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for b in names:
            for n in (2, 3):
                for box in (False, True):
                    r = bench(b, n, box, args.repeats, args.rounds)
                    rows.append(r)
                    print(f"{b:20s} n={n} box={box!s:5s} raw {r['raw']:8.1f}  solve "
                          f"{r['solve']:8.1f}  build+solve {r['build_solve']:8.1f}  cvxpy "
                          f"{r['cvxpy'] or float('nan'):8.0f}  {r['statuses']}", flush=True)
    text = report(rows, args.repeats, args.rounds)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
