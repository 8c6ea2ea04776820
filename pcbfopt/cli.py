"""The command line: ``pcbfopt <command>`` (SPEC §G).

Exit status 0 on success (an infeasible program is a success: ``"feasible": false``), 2 on bad
input with a one-line message naming the problem. Commands import what they need lazily so that
``pcbfopt --help`` and ``pcbfopt backends`` start fast.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt.errors import PcbfError

__all__ = ["main", "jsonable"]


def jsonable(v: Any) -> Any:
    """Convert to JSON: arrays → lists, non-finite numbers → None (SPEC §G "null")."""
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, np.bool_ | bool):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if hasattr(v, "value") and isinstance(v.value, str):  # enums
        return v.value
    return v


# --------------------------------------------------------------------------- shared loading
def _scenario(path: str | None):
    from pcbfopt.scenario import Scenario

    return Scenario.default() if path is None else Scenario.from_toml(path)


def _state(sc, values: list[float], name: str = "--state") -> np.ndarray:
    from pcbfopt.errors import ParameterError

    x = np.asarray(values, dtype=np.float64)
    if x.shape != (sc.n,) or not np.all(np.isfinite(x)):
        raise ParameterError(f"{name} {' '.join(map(str, values))}: {sc.n} finite numbers (n)")
    return x


def _time(t: float) -> float:
    from pcbfopt.errors import ParameterError

    if not math.isfinite(t) or t < 0:
        raise ParameterError(f"--time {t}: a finite time >= 0")
    return float(t)


def _step_inputs(args):
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import predict

    sc = _scenario(args.scenario)
    if args.backend is not None:
        from dataclasses import replace

        sc = sc.replace(solver=replace(sc.solver, backend=args.backend))
    z = Belief.load(args.belief)
    if z.n != sc.n:
        from pcbfopt.errors import ParameterError

        raise ParameterError(
            f"belief file {args.belief!r} has n = {z.n}: the scenario's n = {sc.n}"
        )
    x = _state(sc, args.state)
    t = _time(args.time)
    pred = predict(z, sc, np.random.default_rng(sc.simulate.seed))
    return sc, z, pred, x, t


# --------------------------------------------------------------------------- commands
def cmd_step(args) -> int:
    from pcbfopt.analysis.report import step_report

    sc, z, pred, x, t = _step_inputs(args)
    out = step_report(z, pred, sc, x=x, t=t, backend=sc.solver.backend)
    if args.json:
        print(json.dumps(jsonable(out)))
    else:
        u = out["u"]
        print(f"status: {out['status']}  backend: {out['backend']}  feasible: {out['feasible']}")
        print(f"u = {u}  mu = {out['mu']}  solve {1e6 * (out['solve_time_s'] or 0):.0f} µs")
        print(f"b(z) = {out['b']}  Delta_b = {out['Delta_b']}  Delta_r = {out['Delta_r']}")
        if out["reasons"]:
            print("failed checks: " + ", ".join(out["reasons"]))
    return 0


def cmd_feasibility(args) -> int:
    from pcbfopt.analysis.feasibility import analyse

    sc, z, pred, x, t = _step_inputs(args)
    rep = analyse(z, pred, sc, x=x, t=t, beta=args.beta)
    if args.json:
        print(json.dumps(jsonable(rep.to_dict())))
    else:
        print(rep.explain())
    return 0


def cmd_backends(args) -> int:
    from pcbfopt import solvers

    rows = [solvers.info(name).as_dict() for name in solvers.known()]
    if args.json:
        print(json.dumps(jsonable(rows)))
        return 0
    print(f"{'backend':<22}{'installed':<16}{'cones':<7}{'warm start':<12}{'install with'}")
    for r in rows:
        ver = r["version"] if r["installed"] else "not installed"
        cones = "yes" if r.get("cones") else "no"
        ws = "yes" if r.get("warm_start") else "no"
        extra = f'pip install "pcbfopt[{r["extra"]}]"' if r["extra"] != "clarabel" else "(core)"
        print(f"{r['name']:<22}{ver:<16}{cones:<7}{ws:<12}{extra}")
    return 0


def cmd_demo(args) -> int:
    from pcbfopt.experiments.demo import run_demo

    run_demo(Path(args.out), seeds=args.seeds, progress=not args.quiet)
    return 0


def cmd_simulate(args) -> int:
    from pcbfopt.experiments.demo import run_simulate_command

    run_simulate_command(args)
    return 0


def cmd_map(args) -> int:
    from pcbfopt.analysis.maps import run_map_command

    run_map_command(args)
    return 0


def cmd_mc(args) -> int:
    """``pcbfopt mc [--scenario S.toml] [--draws M] [--seed S] [--jobs J] [--scheduler ADDR]
    [--out DIR] [--quiet]``: :func:`~pcbfopt.experiments.montecarlo.run_mc` with M episodes
    per controller; writes ``DIR/mc.csv``, ``DIR/mc.md``, ``DIR/mc.png`` and the resumable
    chunks, prints the table.

    Optional attributes read when present: ``horizon`` (s, default 1), ``controllers``
    (list, default track and obfuscate), ``observer`` (default paper), ``mu``, ``chunk``.
    """
    from pcbfopt.experiments.montecarlo import run_mc
    from pcbfopt.experiments.plots import plot_mc
    from pcbfopt.scenario import Scenario

    path = getattr(args, "scenario", None)
    sc = Scenario.from_toml(path) if path else None
    out = Path(getattr(args, "out", None) or "pcbfopt-out/mc")
    quiet = bool(getattr(args, "quiet", False))
    jobs = getattr(args, "jobs", None)
    res = run_mc(
        sc,
        episodes=int(getattr(args, "draws", 2000)),
        horizon=float(getattr(args, "horizon", None) or 1.0),
        controllers=tuple(getattr(args, "controllers", None) or ("track", "obfuscate")),
        observer=getattr(args, "observer", None) or "paper",
        mu=getattr(args, "mu", None),
        seed=int(getattr(args, "seed", 0) or 0),
        chunk=int(getattr(args, "chunk", None) or 50),
        n_jobs=None if jobs in (None, -1) else int(jobs),
        out_dir=out,
        scheduler=getattr(args, "scheduler", None),
        progress=not quiet,
    )
    plot_mc(res, out / "mc.png", title=f"{res.config['episodes']} episodes of "
            f"{res.config['steps']} steps, observer {res.config['observer']}")
    if not quiet:
        print(res.to_markdown())
        print(f"results in {out}/")
    return 0


def cmd_audit(args) -> int:
    from pcbfopt.experiments.audit import run_audit_command

    run_audit_command(args)
    return 0


def cmd_bench(args) -> int:
    from pcbfopt.bench import run_bench_command

    run_bench_command(args)
    return 0


# --------------------------------------------------------------------------- parser
def _step_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="S.toml", help="scenario TOML (default: built-in)")
    p.add_argument("--belief", metavar="B.npz", required=True, help="belief file (SPEC §G)")
    p.add_argument(
        "--state",
        metavar="X",
        type=float,
        nargs="+",
        required=True,
        help="agent position x_k (n numbers)",
    )
    p.add_argument("--time", metavar="T", type=float, required=True, help="time t_k")
    p.add_argument("--backend", metavar="NAME", help="solver backend (see `pcbfopt backends`)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="pcbfopt",
        description="Intent-privacy control against an RBPF observer (PCBF step programs).",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="the built-in scenario: baselines vs privacy control, plots")
    p.add_argument("--out", default="pcbfopt-out/demo", help="output folder")
    p.add_argument("--seeds", type=int, default=3, help="seeds per configuration")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("simulate", help="closed loop on a scenario TOML")
    p.add_argument("scenario", metavar="SCENARIO.toml", nargs="?", help="default: built-in")
    p.add_argument(
        "--controller",
        choices=["program", "track", "compliant", "obfuscate"],
        help="default: the scenario's [simulate] controller",
    )
    p.add_argument(
        "--observer",
        choices=["scenario", "paper", "robust"],
        default="scenario",
        help="the scenario's observer, the paper's, or the robust preset "
        "(systematic resampling + jitter 0.1)",
    )
    p.add_argument("--observer-model", dest="observer_model", choices=["exact", "proxy"])
    p.add_argument("--horizon", type=float, help="seconds (default t* + 2)")
    p.add_argument("--backend", help="solver backend for controller 'program'")
    p.add_argument("--fallback", choices=["track", "max_mu"])
    p.add_argument("--disturbance", choices=["uniform", "none", "worst"])
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default="pcbfopt-out/simulate", help="output folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("step", help="solve one control step from a saved belief")
    _step_args(p)
    p.set_defaults(func=cmd_step)

    p = sub.add_parser("feasibility", help="why one step's program is (in)feasible")
    _step_args(p)
    p.add_argument("--beta", type=float, help="barrier level β (budget='beta', §6)")
    p.set_defaults(func=cmd_feasibility)

    p = sub.add_parser("map", help="feasibility map over (β, ϱ)")
    p.add_argument("--scenario", metavar="S.toml")
    p.add_argument("--belief", metavar="B.npz", help="one step from a saved belief")
    p.add_argument("--state", type=float, nargs="+")
    p.add_argument("--time", type=float)
    p.add_argument(
        "--trajectory",
        action="store_true",
        help="fraction of steps feasible along a simulated trajectory",
    )
    p.add_argument(
        "--betas", type=float, nargs=3, metavar=("LO", "HI", "COUNT"), default=(0.1, 20.0, 200)
    )
    p.add_argument(
        "--rhos", type=float, nargs=3, metavar=("LO", "HI", "COUNT"), default=(0.05, 10.0, 200)
    )
    p.add_argument(
        "--axis",
        choices=["rho", "rho0", "exponent"],
        default="rho",
        help="envelope parameter on the second axis",
    )
    p.add_argument("--mode", choices=["sound", "paper"])
    p.add_argument(
        "--privacy",
        choices=["certified", "linearised"],
        help="privacy constraint (default: the scenario's)",
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (optional)")
    p.add_argument("--jobs", type=int, default=-1, help="joblib workers")
    p.add_argument("--out", default="pcbfopt-out/map")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("mc", help="Monte-Carlo checks of the probability claims (closed loop)")
    p.add_argument("--scenario", metavar="S.toml")
    p.add_argument("--draws", type=int, default=2000, help="episodes per controller")
    p.add_argument("--horizon", type=float, default=1.0, help="episode length (s)")
    p.add_argument(
        "--controllers",
        nargs="+",
        default=["track", "obfuscate"],
        choices=["program", "track", "compliant", "obfuscate"],
    )
    p.add_argument("--observer", choices=["scenario", "paper", "robust"], default="paper")
    p.add_argument("--mu", type=float, help="fixed μ for obfuscate (default μ_max)")
    p.add_argument("--chunk", type=int, default=50, help="episodes per resumable chunk")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (optional)")
    p.add_argument("--jobs", type=int, default=-1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="pcbfopt-out/mc")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_mc)

    p = sub.add_parser("audit", help="which of the paper's claims hold, with numbers")
    p.add_argument("--out", default=None, help="also write the table as Markdown here")
    p.add_argument("--draws", type=int, default=2000, help="Monte-Carlo draws per claim")
    p.add_argument("--beliefs", type=int, default=300, help="random beliefs for Theorem 1")
    p.add_argument("--seeds", type=int, default=6, help="closed-loop runs for freezing")
    p.add_argument("--jobs", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_audit)

    p = sub.add_parser("bench", help="benchmarks: run, report, plot")
    p.add_argument("action", choices=["run", "report", "plot"])
    p.add_argument("--suite", choices=["observer", "solvers", "maps", "all"], default="all")
    p.add_argument("--out", default="benchmarks")
    p.add_argument("--quick", action="store_true", help="fewer repeats and sizes")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("backends", help="solver backends: installed version, cones, warm start")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_backends)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PcbfError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"pcbfopt {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"pcbfopt {args.command}: interrupted (results written so far are kept)",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
