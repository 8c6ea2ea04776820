"""Per-step solve time: pcbfopt vs the raw native call vs cvxpy with parameters.

The step program (method.md §5, objective "track"): ``min ½‖u − u_nom‖²`` subject to the privacy
ball ``‖x_k + Δt u − ȳ‖ ≤ ρ_priv``, the envelope ball ``‖x_k + Δt u − x_q‖ ≤ ϱ`` and an
optional input box ``|u_i| ≤ u_max``; n = 2 and 3. Cone backends solve the cones, QP-only
backends the inscribed polytope (32 facets / 32 Fibonacci points).

For every backend, in one run and interleaved round by round (so that machine noise hits all
columns alike), medians over many repeats of:

- ``raw``: the backend's own native call on the same, already converted matrices (what the
  backend module does inside, without pcbfopt around it);
- ``solve``: ``pcbfopt.solvers.Solver(backend).solve(program)`` on an already built program
  (its matrices cached on the program), and the one-call ``solvers.solve(program, backend)``;
- ``build+solve``: building the step program from the given certificate values with pcbfopt's
  builder ``program_from_data(StepData)`` and solving it with the same ``Solver`` (conversion
  and polytope included); ``generic build+solve`` builds it with ``Program(...)`` instead;
- ``cvxpy``: the same program written once in cvxpy with parameters (u_nom, centres, radii),
  parameters updated and re-solved on the same backend (where cvxpy has it);
- ``fast build+solve``: ``pcbfopt.program.fast_path.StepQP(sc, backend).solve(StepData)`` — the
  per-step fast path (constant matrices built once, right-hand sides filled, native call;
  daqp and clarabel), from the same certificate values.

Also: the cost of the output capture (``pcbfopt.solvers._quiet``) per solve, for the backends
that use it, with and without it side by side (``capture_cost``; ``--capture-only`` runs just
that and prints the table).

Run: ``python benchmarks/bench_solvers.py [--repeats N] [--out FILE]`` (default
``benchmarks/results/solvers_report.md``).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

import pcbfopt.solvers as solvers
from pcbfopt.bench.machine import describe_machine
from pcbfopt.pcbf.lemma1 import Increment
from pcbfopt.program.builder import StepData, program_from_data
from pcbfopt.program.cone import Program
from pcbfopt.program.fast_path import NATIVE, StepQP
from pcbfopt.program.polytope import unit_ball_polytope
from pcbfopt.scenario import Scenario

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


def step_values(d: dict) -> StepData:
    """The same step as pcbfopt's StepData (the given certificate values; no belief needed).

    Only the fields the builder reads for ``privacy="certified"``, ``objective="track"``,
    ``family="free"`` matter; the rest are placeholders of the right type.
    """
    n, x = d["n"], d["x_k"]
    return StepData(
        n=n, dt=DT, dbar=0.0, x=x, t=0.0, mode="sound", bound="sound", privacy="certified",
        objective="track", family="free", margin_kind="nominal", u_max=d["u_max"],
        budget_kind="alpha", alpha=0.0, beta=None, certs={}, ybar=d["ybar"], xq=d["x_q"],
        Dq=0.0, up=(d["ybar"] - x) / DT, ut=(d["x_q"] - x) / DT, u_nom=d["u_nom"],
        y0=x + DT * d["u_nom"], b=1.0, psi=0.0, G=Increment(1.0, 0.0), e=0.0, cB=1,
        Delta_r=0.0, triggered=False, A1=0.0, B1=0.0, rho_next=d["rho_env"],
        env_r=d["rho_env"], budget=None, rho_priv=d["rho_priv"], mu_max=1.0, mu_iv=None,
    )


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
        from proxsuite import proxqp

        from pcbfopt.solvers._common import qp_form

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
            # CasADi's fastest native call, the one the backend makes: a FunctionBuffer with
            # the inputs and outputs bound to numpy arrays (fn(**DM args) costs ~20 µs more,
            # SWIG's dicts of DMs)
            from pcbfopt.solvers._common import qp_form

            f = qp_form(p)
            given = {"h": f.P, "g": f.q, "a": f.G, "lba": np.full(p.n_in, -np.inf),
                     "uba": f.h, "lbx": f.lb, "ubx": f.ub}
            buf, ev = fn.buffer()
            keep: list = [buf]  # ev does not keep the buffer alive; the buffer not the arrays
            for j, name in enumerate(fn.name_in()):
                if fn.nnz_in(j):
                    a = (np.array(given[name].ravel(order="F"), dtype=float) if name in given
                         else np.zeros(fn.nnz_in(j)))
                    keep.append(a)
                    buf.set_arg(j, memoryview(a))
            for j in range(fn.n_out()):
                o = np.zeros(fn.nnz_out(j))
                keep.append(o)
                if o.size:
                    buf.set_res(j, memoryview(o))
            return lambda: (ev(), keep)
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
    if backend.startswith("qpsolvers:"):
        # the backend's native API is qpsolvers' own: solve_problem on the built Problem (what
        # a user of qpsolvers calls); qpsolvers' own layer over quadprog.solve_qp is ~15 µs
        import qpsolvers

        from pcbfopt.solvers import qpsolvers_

        sub = backend.split(":", 1)[1]
        problem = qpsolvers_.problem_of(p, qpsolvers_.wants_sparse(sub))[0]
        opts = {**qpsolvers_.SUB_DEFAULTS.get(sub, {}), **settings}
        return lambda: qpsolvers.solve_problem(problem, solver=sub, **opts)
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
    t_func: list[float] = []
    t_build: list[float] = []
    t_generic: list[float] = []
    t_cvx: list[float] = []
    agree = 0.0
    same = 0.0
    statuses = set()
    clk = time.perf_counter
    solver = solvers.Solver(backend)  # the per-step API: backend resolved once
    svals = [step_values(d) for d in datas]
    fastqp = None
    if backend in NATIVE:
        fastqp = StepQP(Scenario.from_dict({"domain": {"n": n}, "agent": {"dt": DT},
                                            "solver": {"facets": FACETS}}), backend)
        for sv in svals:
            fastqp.solve(sv)
    t_fast: list[float] = []
    same_fast = 0.0
    for _ in range(repeats):
        for i in range(rounds):
            raws[i]()  # untimed: absorbs the cache misses left by the previous cvxpy solve
            solver.solve(progs[i])
            t0 = clk()
            raws[i]()
            t1 = clk()
            sol = solver.solve(progs[i])
            t2 = clk()
            sol2 = solver.solve(program_from_data(svals[i]))
            t3 = clk()
            solvers.solve(progs[i], backend)
            t4 = clk()
            sol3 = solver.solve(build(datas[i]))
            t5 = clk()
            t_raw.append(t1 - t0)
            t_solve.append(t2 - t1)
            t_build.append(t3 - t2)
            t_func.append(t4 - t3)
            t_generic.append(t5 - t4)
            statuses.update((sol.status.value, sol2.status.value, sol3.status.value))
            if fastqp is not None:
                t8 = clk()
                sol4 = fastqp.solve(svals[i])
                t_fast.append(clk() - t8)
                statuses.add(sol4.status.value)
                if sol2.x is not None and sol4.x is not None:
                    same_fast = max(same_fast, float(np.abs(sol2.x - sol4.x).max()))
                elif (sol2.x is None) != (sol4.x is None):
                    same_fast = np.inf
            if sol.x is not None and sol2.x is not None:
                same = max(same, float(np.abs(sol.x - sol2.x).max()))
            if cv is not None:
                t6 = clk()
                setp(datas[i])
                prob.solve(**ckw)
                t7 = clk()
                t_cvx.append(t7 - t6)
                if sol.x is not None and prob.variables()[0].value is not None:
                    agree = max(agree, float(np.abs(sol.x - prob.variables()[0].value).max()))
    out = dict(backend=backend, n=n, box=box, raw=median_us(t_raw), solve=median_us(t_solve),
               solve_func=median_us(t_func), build_solve=median_us(t_build),
               build_generic=median_us(t_generic),
               cvxpy=median_us(t_cvx) if t_cvx else None, same=same,
               statuses=sorted(statuses), cvxpy_agree=agree if cv is not None else None,
               fast=median_us(t_fast) if t_fast else None, same_fast=same_fast)
    fast = {"verify": False}
    if backend == "clarabel":
        fast["polish"] = False
    fast_solver = solvers.Solver(backend, **fast)
    tp: list[float] = []
    for _ in range(repeats):
        for i in range(rounds):
            t0 = clk()
            raws[i]()
            t1 = clk()
            fast_solver.solve(progs[i])
            tp.append(clk() - t1)
    out["solve_fast"] = median_us(tp)
    out["fast_settings"] = ", ".join(f"{k}={v}" for k, v in fast.items())
    # back to back (warm caches, as in a tight loop of solves): raw and solve alternate in
    # bursts of 10 calls of each, nothing else in between
    tr: list[float] = []
    ts: list[float] = []
    for _ in range(repeats):
        i = _ % rounds
        for fn, acc in ((raws[i], tr), (lambda i=i: solver.solve(progs[i]), ts)):
            fn()
            for _k in range(10):
                t0 = clk()
                fn()
                acc.append(clk() - t0)
    out["raw_warm"], out["solve_warm"] = median_us(tr), median_us(ts)
    if fastqp is not None and cv is not None:  # the fast path against cvxpy, also warm
        tf: list[float] = []
        tc: list[float] = []
        for _ in range(max(1, repeats // 4)):
            i = _ % rounds
            for fn, acc in ((lambda i=i: fastqp.solve(svals[i]), tf),
                            (lambda i=i: (setp(datas[i]), prob.solve(**ckw)), tc)):
                fn()
                for _k in range(10):
                    t0 = clk()
                    fn()
                    acc.append(clk() - t0)
        out["fast_warm"], out["cvxpy_warm"] = median_us(tf), median_us(tc)
    return out


# --------------------------------------------------------------------------- output capture
CAPTURE_BACKENDS = ["osqp", "casadi", "qpsolvers:osqp", "qpsolvers:clarabel",
                    "qpsolvers:quadprog"]


def _capture_module(backend: str) -> Any:
    """The backend module whose ``CAPTURE_OUTPUT`` flag switches its capture."""
    from pcbfopt.solvers import casadi_, osqp_, qpsolvers_

    if backend.startswith("qpsolvers:"):
        return qpsolvers_
    return {"osqp": osqp_, "casadi": casadi_}[backend]


def capture_cost(backend: str, n: int, repeats: int, rounds: int) -> dict:
    """What ``_quiet.capture`` costs per solve: the same step programs solved with the
    backend's capture on (its default) and off (``CAPTURE_OUTPUT = None``), alternating call by
    call so that machine noise hits both alike; medians. For ``casadi`` the capture sits
    around the per-program setup only, so each call solves a fresh copy of the program (what
    a closed loop does: a new program every step); the others re-solve a built program.
    Without the capture OSQP prints: fd 1 and ``sys.stdout`` point at /dev/null during the
    measurement (both columns), so the uncaptured text costs its write, not a terminal's."""
    import contextlib
    import os
    import sys

    mod = _capture_module(backend)
    flag = mod.CAPTURE_OUTPUT
    progs = [build(step_data(n, s, False)) for s in range(rounds)]
    fresh = backend == "casadi"
    solver = solvers.Solver(backend)
    clk = time.perf_counter
    t_on: list[float] = []
    t_off: list[float] = []
    said = 0
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
        os.dup2(devnull.fileno(), 1)
        try:
            for p in progs:  # warm: conversions, CasADi functions
                solver.solve(p)
            for r in range(repeats):
                for i, p in enumerate(progs):
                    order = ((flag, t_on), (None, t_off)) if (r + i) % 2 else (
                        (None, t_off), (flag, t_on))
                    for f, acc in order:
                        mod.CAPTURE_OUTPUT = f
                        q = Program(p.P, p.q, lb=p.lb, ub=p.ub, cones=p.cones) if fresh else p
                        t0 = clk()
                        sol = solver.solve(q)
                        acc.append(clk() - t0)
                        if f is not None and sol.solver_output is not None:
                            said += 1
        finally:
            mod.CAPTURE_OUTPUT = flag
            devnull.flush()
            os.dup2(saved, 1)
            os.close(saved)
    on, off = median_us(t_on), median_us(t_off)
    fds = backend.startswith("qpsolvers:") and backend.split(":", 1)[1] not in mod.SILENT_AT_FDS
    return dict(backend=backend, n=n, on=on, off=off, diff=on - off, ratio=on / off,
                said=said / len(t_on),
                capture=", ".join([k for k, v in flag.items() if v] + (["fds"] if fds else [])))


def capture_report(rows: list[dict], repeats: int, rounds: int) -> str:
    lines = ["### Cost of capturing what a backend prints", "",
             "`Solver(backend).solve(program)` with the backend's output capture "
             "(`pcbfopt.solvers._quiet.capture`, on by default) and without it "
             "(`CAPTURE_OUTPUT = None`), alternating call by call; medians over "
             f"{repeats} × {rounds} solves. casadi: a fresh program per call (its capture "
             "wraps the per-program setup only). `said`: share of the solves whose "
             "`Solution.solver_output` is non-empty.", "",
             "| backend | n | captured | with µs | without µs | difference µs | ratio | said |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['backend']} | {r['n']} | {r['capture']} | {r['on']:.1f} | "
                     f"{r['off']:.1f} | {r['diff']:+.1f} | {r['ratio']:.2f} | "
                     f"{r['said']:.0%} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- report
#: Packages whose versions the report names (beyond numpy, scipy, numba, pcbfopt).
_VERSIONS = ("clarabel", "proxsuite", "piqp", "daqp", "osqp", "casadi", "qpsolvers", "quadprog",
             "cvxpy")


def report(rows: list[dict], repeats: int, rounds: int) -> str:
    lines = ["# Solver benchmark: pcbfopt vs native vs cvxpy", "",
             "Generated by `python benchmarks/bench_solvers.py`. Medians (µs) over "
             f"{repeats} × {rounds} solves per cell, all columns interleaved in one run (each "
             "round starts with an untimed raw call and solve, so that the cache misses left by "
             "the previous round's cvxpy solve fall on no column). Absolute times vary between "
             "runs; ratios are measured side by side in the same run.", "",
             "## Machine", "", describe_machine(*_VERSIONS), "",
             "## Program", "",
             "Step program of method.md §5: `min ½‖u − u_nom‖²` s.t. privacy ball and envelope "
             "ball on `x_k + Δt u` (+ box `|u_i| ≤ 6` where marked); cone backends solve the "
             f"cones, the others the inscribed polytope ({FACETS} facets / {FACETS} Fibonacci "
             "points). Each backend runs with pcbfopt's default (tight) settings in every "
             "column; cvxpy receives the same program with parameters and its own defaults "
             "for the solver.", "",
             "## Results", "",
             "`solve` is `Solver(backend).solve(program)` on an already built program (the "
             "backend resolved once, KKT verification and clarabel's polish on: the defaults); "
             "`solvers.solve()` the one-call function. `build+solve` builds the step program "
             "from given certificate values with `program_from_data(StepData)` (pcbfopt's "
             "builder) and solves it with the same `Solver`; `generic build` builds it with "
             "`Program(...)` + `Program.ball_constraint` (every check) instead.", "",
             "| backend | n | box | raw µs | solve µs | solve/raw | overhead µs "
             "| target max(1.5×, +20 µs) | solvers.solve() µs | build+solve µs "
             "| generic build+solve µs | cvxpy µs | cvxpy/(build+solve) | target ≥ 30× "
             "| cap cvxpy/raw | statuses |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["solve"] / r["raw"]
        over = r["solve"] - r["raw"]
        ok1 = "met" if r["solve"] <= max(1.5 * r["raw"], r["raw"] + 20) else "**missed**"
        cv = r["cvxpy"]
        cvr = f"{cv / r['build_solve']:.1f}×" if cv else "n/a"
        ok2 = ("met" if cv / r["build_solve"] >= 30 else "**missed**") if cv else "n/a"
        cap = f"{cv / r['raw']:.0f}×" if cv else "n/a"
        cvs = f"{cv:.0f}" if cv else "n/a"
        lines.append(
            f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | {r['raw']:.1f} | "
            f"{r['solve']:.1f} | {ratio:.2f} | {over:+.1f} | {ok1} | {r['solve_func']:.1f} | "
            f"{r['build_solve']:.1f} | {r['build_generic']:.1f} | {cvs} | {cvr} | {ok2} | "
            f"{cap} | {', '.join(r['statuses'])} |")
    fr = [r for r in rows if r["fast"] is not None]
    if fr:
        lines += ["", "### The per-step fast path (`StepQP`)", "",
                  "`fast build+solve` is "
                  "`pcbfopt.program.fast_path.StepQP(sc, backend).solve(StepData)` "
                  "from the same certificate values, timed in the same interleaved loop as every "
                  "column above: the constraint matrix (the polytope's unit normals, or "
                  "clarabel's stacked cone rows) is built once per shape, each step fills the "
                  "right-hand sides and calls the backend natively; the primal-residual rule "
                  "of method.md §5.6 is applied as always. DAQP runs with `verify=False` (its "
                  "default on this path: exact active set, checked against the verified path in "
                  "tests/test_fast_step.py); clarabel keeps its polish and KKT check and "
                  "re-solves one kept solver after `update(q=, b=)`.", "",
                  "| backend | n | box | raw µs | build+solve µs | fast build+solve µs | cvxpy µs "
                  "| cvxpy/(build+solve) | cvxpy/fast | target ≥ 30× | ‖x_fast − x_build+solve‖∞ |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in fr:
            cv = r["cvxpy"]
            ok = ("met" if cv / r["fast"] >= 30 else "**missed**") if cv else "n/a"
            lines.append(
                f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | {r['raw']:.1f} | "
                f"{r['build_solve']:.1f} | {r['fast']:.1f} | {cv:.0f} | "
                f"{cv / r['build_solve']:.1f}× | {cv / r['fast']:.1f}× | {ok} | "
                f"{r['same_fast']:.1e} |")
    lines += ["", "### Back to back (warm caches)", "",
              "The columns above are timed inside one interleaved loop, where every call "
              "follows ~1.5 ms of other work (cvxpy, the other columns) that evicts the "
              "interpreter's and pcbfopt's code and data from the caches — the situation of a "
              "control loop that does other work between solves, and it slows Python-level "
              "code more than a native solver. Here raw and `Solver(backend).solve` (defaults) "
              "alternate in bursts of 10 calls each, nothing in between:", "",
              "| backend | n | box | raw µs | solve µs | solve/raw | overhead µs "
              "| target max(1.5×, +20 µs) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = ("met" if r["solve_warm"] <= max(1.5 * r["raw_warm"], r["raw_warm"] + 20)
              else "**missed**")
        lines.append(f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | "
                     f"{r['raw_warm']:.1f} | {r['solve_warm']:.1f} | "
                     f"{r['solve_warm'] / r['raw_warm']:.2f} | "
                     f"{r['solve_warm'] - r['raw_warm']:+.1f} | {ok} |")
    fw = [r for r in rows if r.get("fast_warm")]
    if fw:
        lines += ["", "The fast path against cvxpy, back to back in the same way:", "",
                  "| backend | n | box | fast build+solve µs | cvxpy µs | cvxpy/fast "
                  "| target ≥ 30× |", "|---|---|---|---|---|---|---|"]
        for r in fw:
            q = r["cvxpy_warm"] / r["fast_warm"]
            lines.append(f"| {r['backend']} | {r['n']} | {'yes' if r['box'] else 'no'} | "
                         f"{r['fast_warm']:.1f} | {r['cvxpy_warm']:.0f} | {q:.1f}× | "
                         f"{'met' if q >= 30 else '**missed**'} |")
    lines += ["", "### Without pcbfopt's verification extras", "",
              "The default `solve` above includes pcbfopt's KKT verification of the returned "
              "duals (`verify=True`) and, for clarabel, the active-set polish (`polish=True`). "
              "Switching them off leaves the primal-residual check (method.md §5.6, always on), "
              "the dual mapping and the Solution:", "",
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
        met = [r for r in cvx if r["cvxpy"] / r["build_solve"] >= 30]
        lines += ["", "## Findings", "",
                  f"- build+solve against cvxpy: best {best:.1f}×, ≥ 30× in {len(met)} of "
                  f"{len(cvx)} cells. The ratio cannot exceed cvxpy/raw (column 'cap', at most "
                  f"{bound:.0f}× here): with clarabel (raw ≈ 50–110 µs against cvxpy's ≈ 1.1–1.8 "
                  "ms) the target is out of reach even at zero pcbfopt cost; it needs a ~10 µs "
                  "native solve (DAQP, quadprog) and ≤ ~25 µs of build + conversion + checks.",
                  "- What remains per fresh program: the backend's own matrix form (clarabel's "
                  "CSC arrays and cone list, each QP backend's stacked bounds), the polytope's "
                  "right-hand sides, pcbfopt's residual and KKT check (one numba call, with "
                  "the duals' mapping for clarabel, daqp and casadi; its matrices shared between "
                  "programs of one structure), and the Solution; `Program(...)` with every check "
                  "costs the difference between the two build columns.",
                  "- casadi (qpOASES): the backend evaluates a `casadi.FunctionBuffer` bound "
                  "once per program to numpy input and output arrays (~10 µs), not "
                  "`fn(**DM args)` (~28 µs: SWIG's dicts of DMs in and out); \"raw\" is the "
                  "same buffer evaluation, without the return code's check (CasADi's "
                  "`ret()`; `stats()`, ~4 µs, only for a code other than success), the copy "
                  "of x and pcbfopt's duals and checks.",
                  "- `qpsolvers:<name>`: \"raw\" is `qpsolvers.solve_problem` on the already "
                  "built `qpsolvers.Problem` — the backend's native API is qpsolvers' own; "
                  "qpsolvers' layer over the solver's direct call (e.g. `quadprog.solve_qp`, "
                  "≈ 8 µs) is part of raw."]
    if fr:
        fc = [r for r in fr if r["cvxpy"]]
        best = max(r["cvxpy"] / r["fast"] for r in fc)
        worst = min(r["cvxpy"] / r["fast"] for r in fc)
        metf = [r for r in fc if r["cvxpy"] / r["fast"] >= 30]
        lines += [f"- fast path (`StepQP`) against cvxpy: {worst:.1f}–{best:.1f}×, ≥ 30× in "
                  f"{len(metf)} of {len(fc)} cells (build+solve through `program_from_data` + "
                  "`Solver`: see the column beside it). Every column runs inside the same "
                  "interleaved loop, where each call follows ~1.5 ms of other work (cvxpy and "
                  "the other columns), so every Python-level path is slower here than in a "
                  "tight loop of itself (the raw DAQP call as well: compare raw with DAQP's "
                  "~4 µs back to back).",
                  "- clarabel's fast path, measured piece by piece back to back (n = 2): "
                  "`update(q=, b=)` + `solve()` of the kept solver ≈ 30 µs (the update saves "
                  "clarabel's ~15 µs setup, not iterations: an interior point method does not "
                  "warm start), building the step program ≈ 12 µs, its residual/KKT matrices "
                  "≈ 9 µs, the polish, the duals with both checks and the Solution ≈ 25 µs. "
                  "30× against cvxpy's ≈ 1.1 ms needs ≤ ~37 µs per step, about clarabel's own "
                  "solve: not reachable with an interior point solver."]
    agree = [r for r in rows if r["cvxpy_agree"] is not None]
    if agree:
        worst = max(agree, key=lambda r: r["cvxpy_agree"])
        lines += ["", f"Largest ‖u_pcbfopt − u_cvxpy‖∞ over all cells: "
                  f"{worst['cvxpy_agree']:.2e} ({worst['backend']}, n = {worst['n']}; cvxpy "
                  "runs the solver at its own default tolerances). Largest ‖x_solve − "
                  f"x_build+solve‖∞: {max(r['same'] for r in rows):.1e}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=8, help="distinct programs per cell")
    ap.add_argument("--backends", nargs="*", default=None)
    ap.add_argument("--out", default="benchmarks/results/solvers_report.md")
    ap.add_argument("--capture-only", action="store_true",
                    help="only the output-capture cost (printed; no report written)")
    args = ap.parse_args()
    cap_names = [b for b in CAPTURE_BACKENDS if b in solvers.available()]
    if args.capture_only:
        rows = [capture_cost(b, n, args.repeats, args.rounds) for b in cap_names for n in (2, 3)]
        print(capture_report(rows, args.repeats, args.rounds))
        return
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
    cap = [capture_cost(b, n, args.repeats, args.rounds) for b in cap_names for n in (2, 3)]
    text += "\n" + capture_report(cap, args.repeats, args.rounds)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
