"""The command line: ``pcbfopt <command>`` (method.md §10).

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

from pcbfopt.errors import ParameterError, PcbfError
from pcbfopt.experiments.demo import AGENTS, DEFAULT_AGENTS, OBSERVERS
from pcbfopt.experiments.map_command import (
    MAP_ALPHAS,
    MAP_BETAS,
    MAP_RHOS,
    TIGHT_EVERY,
    TIGHT_RADII,
    map_rows,
    run_map_command,
)

__all__ = ["MAP_ALPHAS", "MAP_BETAS", "MAP_RHOS", "jsonable", "main", "map_rows",
           "run_map_command", "validate"]


def jsonable(v: Any) -> Any:
    """Convert to JSON: arrays → lists, non-finite numbers → None (method.md §10.4 "null")."""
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
def _scenario(path: str | None, resampling_bound: str | None = None):
    from pcbfopt.scenario import Scenario

    sc = Scenario.default() if path is None else Scenario.from_toml(path)
    return _with_resampling_bound(sc, resampling_bound)


def _with_resampling_bound(sc, value: str | None):
    """The scenario with ``--resampling-bound`` applied (None: the scenario's setting)."""
    if value is None:
        return sc
    from dataclasses import replace

    return sc.replace(privacy=replace(sc.privacy, resampling_bound=value))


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

    sc = _scenario(args.scenario, getattr(args, "resampling_bound", None))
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


# --------------------------------------------------------------------------- JSON output
def _emit_json(args, obj: Any) -> None:
    """Print ``obj`` as one JSON document; under :func:`main`'s ``--json`` mode it is held in
    ``args.json_sink`` and printed when the command is done (see :func:`_main_json`)."""
    text = json.dumps(jsonable(obj))
    sink = getattr(args, "json_sink", None)
    if sink is None:
        print(text)
    else:
        sink.append(text)


def _main_json(parser: argparse.ArgumentParser, argv: list[str]) -> int:
    """``main`` for a command line with ``--json``: stdout is exactly one JSON document.

    While the command runs, stdout (``sys.stdout`` and fd 1) points at stderr
    (:func:`pcbfopt.solvers._quiet.stdout_to_stderr`), so that nothing a library prints — a
    backend's log asked for in the scenario's ``[solver] settings`` included — reaches the
    document; the command's document is printed afterwards. Bad input (argparse's usage error
    or a :class:`~pcbfopt.errors.PcbfError`): ``{"error": message, "command": …}`` on stdout,
    the message on stderr as without ``--json``, exit 2. An interrupt: ``{"error":
    "interrupted"}``, exit 130. An unexpected exception: ``{"error": "Type: message"}``, then
    the traceback on stderr as usual.
    """
    import contextlib
    import io

    command = next((a for a in argv if not a.startswith("-")), None)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit as e:
        sys.stderr.write(err.getvalue())
        if e.code in (0, None):  # --help: argparse printed the help, as without --json
            raise
        lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
        msg = lines[-1] if lines else "bad command line"
        prefix = f"{parser.prog} {command}: error: " if command else f"{parser.prog}: error: "
        for p in (prefix, f"{parser.prog}: error: "):
            if msg.startswith(p):
                msg = msg[len(p):]
                break
        print(json.dumps({"error": msg, "command": command}))
        return 2
    sys.stderr.write(err.getvalue())
    from pcbfopt.solvers._quiet import stdout_to_stderr

    sink: list[str] = []
    args.json_sink = sink
    try:
        with stdout_to_stderr():
            validate(args)
            rc = args.func(args)
    except PcbfError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"pcbfopt {args.command}: error: {msg}", file=sys.stderr)
        print(json.dumps({"error": msg, "command": args.command}))
        return 2
    except KeyboardInterrupt:
        print(f"pcbfopt {args.command}: interrupted", file=sys.stderr)
        print(json.dumps({"error": "interrupted", "command": args.command}))
        return 130
    except Exception as e:
        print(json.dumps({"error": f"{type(e).__name__}: {e}", "command": args.command}))
        raise
    if len(sink) != 1:  # a command with --json prints exactly one document
        print(json.dumps({"error": f"internal: {len(sink)} JSON documents",
                          "command": args.command}))
        print(f"pcbfopt {args.command}: error: internal: {len(sink)} JSON documents",
              file=sys.stderr)
        return 1
    print(sink[0], flush=True)
    return rc


# --------------------------------------------------------------------------- validation
#: Integer arguments and their least value (where a command has them).
_AT_LEAST = {"seed": 0, "seeds": 1, "draws": 1, "beliefs": 1, "repeats": 1, "N": 1, "pool": 1,
             "chunk": 1, "sampled_every": 1, "tight_every": 1, "tight_radii": 1}
#: Real arguments that must be finite and > 0.
_POSITIVE = {"beta": "--beta", "horizon": "--horizon", "time_limit": "--time-limit"}


def validate(args: argparse.Namespace) -> None:
    """The arguments' values, checked before any work: a bad one is a one-line
    :class:`~pcbfopt.errors.ParameterError` naming the argument, its value and what is accepted
    (an unknown or uninstalled backend: :class:`~pcbfopt.errors.SolverNotFound` with the names
    or the install line)."""
    for name, flag in _POSITIVE.items():
        v = getattr(args, name, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ParameterError.of(flag, v, "a finite number > 0")
    for name, least in _AT_LEAST.items():
        v = getattr(args, name, None)
        if v is not None and v < least:
            raise ParameterError.of("--" + name.replace("_", "-"), v, f"an integer >= {least}")
    backend = getattr(args, "backend", None)
    if isinstance(backend, str):  # (bench takes a list, with its own baseline names)
        from pcbfopt import solvers
        from pcbfopt.errors import SolverNotFound

        known = solvers.known()
        if backend not in known:
            raise ParameterError.of("--backend", backend, "one of " + ", ".join(known))
        hint = solvers.info(backend)
        if not hint.installed:
            raise SolverNotFound(f"--backend {backend!r} is not installed; install it with "
                                 f"{hint.install}")


# --------------------------------------------------------------------------- the budget
BUDGET_NOTE = (
    "Budget: how much of the barrier b(z) one step may lose. Without --alpha/--beta "
    "(feasibility) or --alphas/--betas (map) both commands use the scenario's own budget, "
    "the one the controller runs with ([privacy] budget; built-in: (1 − α)·b(z) with "
    "α = 0.5), so the map's dashed line is the budget `pcbfopt feasibility` reports. "
    "--beta/--betas switch to the budget β.")


# --------------------------------------------------------------------------- commands
def cmd_step(args) -> int:
    """``pcbfopt step``: certificates, verdict and solve of one step (method.md §10). Without
    ``--belief`` (and ``--state``): the step of the scenario's seeded tracking run at ``--time``
    (default t*/2), as ``pcbfopt feasibility``; a line on stderr says what it ran on, and the
    JSON has it under ``ran_on``."""
    from pcbfopt.analysis.report import step_report
    from pcbfopt.params import check_time_budget

    if args.time_budget is not None:  # before the work
        check_time_budget("--time-budget", args.time_budget)
    sc, z, pred, x, t, info = _one_step_inputs(args, "step")
    opts, rng = _mode_options(args, sc)
    out = step_report(z, pred, sc, x=x, t=t, backend=sc.solver.backend, options=opts, rng=rng,
                      time_budget=args.time_budget)
    if info is not None:
        out["ran_on"] = info
    if args.json:
        _emit_json(args, out)
    else:
        u = out["u"]
        print(f"status: {out['status']}  backend: {out['backend']}  feasible: {out['feasible']}"
              f"  privacy: {out['privacy']}")
        print(f"u = {u}  mu = {out['mu']}  solve {1e6 * (out['solve_time_s'] or 0):.0f} µs")
        budget = out["time_budget_s"]
        print(f"step {1e3 * out['time_used_s']:.1f} ms"
              + ("" if budget is None else f" of a {1e3 * budget:.1f} ms budget")
              + f"  budget cut: {out['budget_cut']}  outcome: {out['outcome']}")
        print(f"b(z) = {out['b']}  Delta_b = {out['Delta_b']}  Delta_r = {out['Delta_r']}")
        if out["privacy"] == "tight":
            print(f"tight ball: centre {out['tight_center']}  radius {out['tight_radius']}  "
                  f"bracket {out['tight_bracket']}  level {out['tight_level']}"
                  + (f"  ({out['tight_reason']})" if out["tight_reason"] else ""))
        if out["privacy"] == "sampled":
            print(f"sampled check: verified {out['verified']}  p_hat {out['p_hat']}  p_lo "
                  f"{out['p_lo']}  draws {out['draws']}  failures {out['failures']}  rounds "
                  f"{out['rounds']}  margin {out['margin']}")
        if out["reasons"]:
            print("failed checks: " + ", ".join(out["reasons"]))
    return 0


def _mode_options(args, sc) -> tuple[dict, Any]:
    """The builder options of ``--privacy`` / ``--centre`` and the generator of ``--seed``
    (privacy "sampled" only; default seed: the scenario's ``[simulate] seed``)."""
    opts = {k: getattr(args, k) for k in ("privacy", "centre")
            if getattr(args, k, None) is not None}
    privacy = opts.get("privacy") or sc.privacy.privacy
    seed = getattr(args, "seed", None)
    if seed is not None and (seed < 0):
        raise ParameterError.of("--seed", seed, "an integer >= 0")
    if privacy != "sampled":
        return opts, None
    return opts, np.random.default_rng(sc.simulate.seed if seed is None else seed)


def _builtin_inputs(args):
    """No ``--belief``: the step of the scenario's seeded tracking run at ``--time`` (default
    :func:`pcbfopt.experiments.builtin.builtin_time`), see
    :func:`pcbfopt.experiments.builtin.builtin_step`."""
    from pcbfopt.errors import ParameterError
    from pcbfopt.experiments.builtin import builtin_step

    if args.state is not None:
        raise ParameterError.of("--state", args.state,
                                "only with --belief (without both: the built-in run's step)")
    sc = _scenario(args.scenario, getattr(args, "resampling_bound", None))
    if args.backend is not None:
        from dataclasses import replace

        sc = sc.replace(solver=replace(sc.solver, backend=args.backend))
    t = None if args.time is None else _time(args.time)
    z, pred, x, t, info = builtin_step(sc, t=t)
    info["scenario"] = args.scenario or "built-in"
    return sc, z, pred, x, t, info


def _one_step_inputs(args, command: str):
    """(sc, z, pred, x, t, info) of a one-step command: from ``--belief --state --time`` (info
    None), or without them the built-in run's step (:func:`_builtin_inputs`; a line on stderr
    says what it ran on, info describes it)."""
    if args.belief is None:
        from pcbfopt.experiments.builtin import describe_builtin

        sc, z, pred, x, t, info = _builtin_inputs(args)
        print(f"pcbfopt {command}: {describe_builtin(info, args.scenario)}", file=sys.stderr)
        return sc, z, pred, x, t, info
    if args.state is None or args.time is None:
        raise ParameterError.of("--belief", args.belief,
                                "with --state X and --time T (or neither: the built-in run)")
    return (*_step_inputs(args), None)


def cmd_feasibility(args) -> int:
    """``pcbfopt feasibility``: :func:`pcbfopt.analysis.feasibility.analyse` of one step. Without
    ``--belief`` (and ``--state``), of the scenario's seeded tracking run at ``--time`` (default
    t*/2): a line on stderr says what it ran on, the JSON has it under ``ran_on``, and
    ``feasibility.json``, ``feasibility.txt`` and the belief ``belief.npz`` are written to
    ``--out`` (default ``pcbfopt-out/feasibility``, beside the demo's ``pcbfopt-out/demo``).
    With ``--belief`` it writes files only when ``--out`` is given."""
    from pcbfopt.analysis.feasibility import analyse

    if args.alpha is not None and not (math.isfinite(args.alpha) and 0 <= args.alpha < 1):
        raise ParameterError.of("--alpha", args.alpha, "a decay 0 <= α < 1")
    if args.beta is not None and not (math.isfinite(args.beta) and args.beta > 0):
        raise ParameterError.of("--beta", args.beta, "a level β > 0")
    sc, z, pred, x, t, info = _one_step_inputs(args, "feasibility")
    opts, rng = _mode_options(args, sc)
    if args.alpha is not None:
        opts["budget"] = "alpha"
    rep = analyse(z, pred, sc, x=x, t=t, beta=args.beta, alpha=args.alpha, rng=rng, **opts)
    doc = rep.to_dict()
    if info is not None:
        doc["ran_on"] = info
    text = feasibility_budget_line(rep, args) + "\n" + rep.explain()
    out = args.out if args.out is not None or info is None else "pcbfopt-out/feasibility"
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "feasibility.json").write_text(json.dumps(jsonable(doc), indent=1))
        (d / "feasibility.txt").write_text(text + "\n")
        z.save(d / "belief.npz")
    if args.json:
        _emit_json(args, doc)
    else:
        print(text)
    if out is not None:
        print(f"pcbfopt feasibility: wrote {out}/feasibility.json, feasibility.txt and "
              "belief.npz", file=sys.stderr)
    return 0


def feasibility_budget_line(rep: Any, args: Any) -> str:
    """The budget of a ``pcbfopt feasibility`` report in one line, and where it came from."""
    src = ("from --alpha" if args.alpha is not None else "from --beta" if args.beta is not None
           else "the scenario's default, as `pcbfopt map` uses")
    if rep.budget_kind == "beta":
        what = f"β = {rep.beta:.6g} per step"
    else:
        b = "undefined" if rep.budget is None else f"{rep.budget:.6g}"
        what = f"(1 − α)·b(z) = {b} per step with α = {rep.alpha:g}"
    return f"budget: {what} ({src})"


def cmd_backends(args) -> int:
    from pcbfopt import solvers

    rows = [solvers.info(name).as_dict() for name in solvers.known()]
    if args.json:
        _emit_json(args, rows)
        return 0
    print(f"{'backend':<22}{'installed':<16}{'cones':<7}{'warm start':<56}{'install with'}")
    for r in rows:
        ver = r["version"] if r["installed"] else "not installed"
        cones = "yes" if r.get("cones") else "no"
        print(f"{r['name']:<22}{ver:<16}{cones:<7}{r['warm_start_how']:<56}{r['install']}")
    return 0


def cmd_demo(args) -> int:
    from pcbfopt.experiments.demo import run_demo

    run_demo(Path(args.out), seeds=args.seeds, progress=not args.quiet, agents=args.agents,
             observers=args.observers)
    return 0


def cmd_simulate(args) -> int:
    from pcbfopt.experiments.demo import run_simulate_command

    run_simulate_command(args)
    return 0


def cmd_map(args) -> int:
    run_map_command(args)
    return 0


def cmd_mc(args) -> int:
    """``pcbfopt mc [--scenario S.toml] [--draws M] [--seed S] [--jobs J] [--scheduler ADDR]
    [--out DIR] [--quiet]``: :func:`~pcbfopt.experiments.montecarlo.run_mc` with M episodes
    per controller; writes ``DIR/mc.csv``, ``DIR/mc.md``, ``DIR/mc.png`` and the resumable
    chunks, prints the table.

    Optional attributes read when present: ``horizon`` (s, default 1), ``controllers``
    (list, default track and obfuscate), ``observer`` (default paper), ``mu``, ``chunk``.

    ``--check sampled`` / ``--check tight``: the per-step claim of that privacy mode in closed
    loop (:func:`~pcbfopt.experiments.montecarlo.run_closed_loop_mc`; observer default robust,
    ``--dim 3`` the 3-D built-in scenario, ``--N``, ``--objective``, ``--prefix``,
    ``--time-budget``); writes
    ``DIR/closed_loop_<mode>.csv/.md/.json`` and the resumable chunks under ``DIR/<mode>/``.
    """
    if getattr(args, "check", "lemmas") in ("sampled", "tight"):
        return _cmd_mc_closed_loop(args)
    from pcbfopt.experiments.montecarlo import run_mc
    from pcbfopt.experiments.plots import plot_mc
    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.scenario import Scenario

    path = getattr(args, "scenario", None)
    sc = Scenario.from_toml(path) if path else None
    out = Path(getattr(args, "out", None) or "pcbfopt-out/mc")
    quiet = bool(getattr(args, "quiet", False))
    jobs = getattr(args, "jobs", None)
    settings = SimulationSettings(horizon=float(getattr(args, "horizon", None) or 1.0),
                                  observer=getattr(args, "observer", None) or "paper",
                                  mu=getattr(args, "mu", None))
    res = run_mc(
        sc,
        settings,
        episodes=int(getattr(args, "draws", 2000)),
        controllers=tuple(getattr(args, "controllers", None) or ("track", "obfuscate")),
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


def _cmd_mc_closed_loop(args) -> int:
    from pcbfopt.experiments.builtin import builtin_3d
    from pcbfopt.experiments.montecarlo import run_closed_loop_mc
    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.params import check_time_budget

    path = getattr(args, "scenario", None)
    dim = getattr(args, "dim", None)
    if path and dim is not None:
        raise ParameterError("--dim with --scenario: the scenario TOML sets its own dimension")
    budget = getattr(args, "time_budget", None)
    if budget is not None:  # before the work
        check_time_budget("--time-budget", budget)
    sc = _scenario(path) if (path or dim != 3) else builtin_3d()
    sc = _with_resampling_bound(sc, getattr(args, "resampling_bound", None))
    if budget is not None:
        sc = sc.with_(solver={"time_budget": budget})
    if getattr(args, "objective", None):
        sc = sc.with_(privacy={"objective": args.objective})
    N = getattr(args, "N", None)
    if N is not None:
        if isinstance(N, bool) or not isinstance(N, int) or N < 2:
            raise ParameterError.of("--N", N, "an integer >= 2")
        sc = sc.with_(observer={"N": N, "N0": max(1, N // 2)})
    out = Path(getattr(args, "out", None) or "pcbfopt-out/mc")
    quiet = bool(getattr(args, "quiet", False))
    jobs = getattr(args, "jobs", None)
    obs = getattr(args, "observer", None)
    settings = SimulationSettings(
        privacy=args.check, horizon=float(getattr(args, "horizon", None) or 1.0),
        observer="robust" if obs is None else (None if obs == "scenario" else obs))
    res = run_closed_loop_mc(
        sc,
        settings,
        episodes=int(getattr(args, "draws", 2000)),
        prefix=getattr(args, "prefix", None) or "track",
        pool=int(getattr(args, "pool", None) or 0),
        seed=int(getattr(args, "seed", 0) or 0),
        chunk=int(getattr(args, "chunk", None) or 20),
        n_jobs=None if jobs in (None, -1) else int(jobs),
        out_dir=out,
        scheduler=getattr(args, "scheduler", None),
        progress=not quiet,
    )
    if not quiet:
        print(res.to_markdown())
        c = res.config
        print(f"claimed on {c['claimed_fraction']:.1%} of the steps; median p_lo "
              f"{c['p_lo_median']}; results in {out}/")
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
def _step_args(p: argparse.ArgumentParser, builtin: bool = False) -> None:
    """The one-step arguments; ``builtin``: --belief, --state, --time optional (without a
    belief: the scenario's seeded tracking run, its step at --time, default t*/2)."""
    p.add_argument("--scenario", metavar="S.toml", help="scenario TOML (default: built-in)")
    p.add_argument(
        "--belief",
        metavar="B.npz",
        required=not builtin,
        help="belief file (method.md §10)" + ("; default: the built-in tracking run's" if builtin
                                        else ""),
    )
    p.add_argument(
        "--state",
        metavar="X",
        type=float,
        nargs="+",
        required=not builtin,
        help="agent position x_k (n numbers)" + ("; with --belief" if builtin else ""),
    )
    p.add_argument(
        "--time",
        metavar="T",
        type=float,
        required=not builtin,
        help="time t_k" + ("; without --belief: the time on the built-in run (default t*/2)"
                           if builtin else ""),
    )
    p.add_argument("--backend", metavar="NAME", help="solver backend (see `pcbfopt backends`)")
    p.add_argument("--privacy", choices=["certified", "linearised", "tight", "sampled"],
                   help="the privacy constraint (method.md §5, §6; default: the scenario's)")
    p.add_argument("--centre", choices=["chebyshev", "nominal"],
                   help='centre of the "tight" ball (default: the scenario\'s)')
    p.add_argument("--resampling-bound", dest="resampling_bound",
                   choices=["auto", "none", "lemma2", "systematic", "jitter"],
                   help="the bound on the resampling's drop (default: the scenario's, auto)")
    p.add_argument("--seed", type=int, metavar="S",
                   help='seed of the "sampled" draws (default: the scenario\'s [simulate] seed)')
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
    p.add_argument("--agents", nargs="+", metavar="AGENT", choices=AGENTS,
                   default=list(DEFAULT_AGENTS),
                   help="agents to run: " + ", ".join(AGENTS) + " (default: "
                   + " ".join(DEFAULT_AGENTS) + "; tight: privacy 'tight', each step within Δt)")
    p.add_argument("--observers", nargs="+", metavar="OBSERVER", choices=OBSERVERS,
                   default=list(OBSERVERS), help="observers: " + ", ".join(OBSERVERS))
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
    p.add_argument(
        "--privacy",
        choices=["certified", "linearised", "tight", "sampled"],
        help="privacy constraint of controller 'program' (default: the scenario's); the log's "
        "claim columns say per step what tight certified / sampled verified",
    )
    p.add_argument("--objective", choices=["track", "privacy"],
                   help="objective of controller 'program' (default: the scenario's)")
    p.add_argument("--time-budget", dest="time_budget", type=float, metavar="S",
                   help="seconds each step program may take (default: the scenario's [solver] "
                   "time_budget; the log's time_used_s, budget_cut and outcome say per step)")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default="pcbfopt-out/simulate", help="output folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "step", help="solve one control step (default: the built-in run's step at t*/2)")
    _step_args(p, builtin=True)
    p.add_argument("--time-budget", dest="time_budget", type=float, metavar="S",
                   help="seconds the step may take (default: the scenario's [solver] "
                   "time_budget): the best certified answer by then, or the fallback")
    p.set_defaults(func=cmd_step)

    p = sub.add_parser(
        "feasibility",
        help="why one step's program is (in)feasible (default: the built-in run at t*/2)",
    )
    _step_args(p, builtin=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--alpha", type=float, metavar="A",
                   help="budget (1 − α)·b(z) with this decay α in [0, 1)")
    g.add_argument("--beta", type=float, metavar="B", help="budget β: each step may lose β")
    p.epilog = BUDGET_NOTE
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write feasibility.json/.txt and belief.npz here (default without --belief: "
        "pcbfopt-out/feasibility; with --belief: nothing written)",
    )
    p.set_defaults(func=cmd_feasibility)

    p = sub.add_parser("map", help="feasibility map over (budget, envelope)",
                       epilog=BUDGET_NOTE)
    p.add_argument("--scenario", metavar="S.toml")
    p.add_argument("--belief", metavar="B.npz", help="one step from a saved belief")
    p.add_argument("--state", type=float, nargs="+")
    p.add_argument("--time", type=float)
    p.add_argument(
        "--trajectory",
        action="store_true",
        help="fraction of steps feasible along a simulated trajectory",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--alphas", type=float, nargs=3, metavar=("LO", "HI", "COUNT"),
        help="rows of α, budget (1 − α)·b(z) (default when the scenario's budget is α: "
        f"{MAP_ALPHAS[0]:g} {MAP_ALPHAS[1]:g} {MAP_ALPHAS[2]})")
    g.add_argument(
        "--betas", type=float, nargs=3, metavar=("LO", "HI", "COUNT"),
        help="rows of β, budget β (default when the scenario's budget is β: "
        f"{MAP_BETAS[0]:g} {MAP_BETAS[1]:g} {MAP_BETAS[2]})")
    p.add_argument(
        "--rhos", type=float, nargs=3, metavar=("LO", "HI", "COUNT"), default=MAP_RHOS,
        help="the second axis (default %(default)s)"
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
    p.add_argument(
        "--claims",
        nargs="+",
        choices=["paper", "sound", "tight", "sampled", "none"],
        help="claims mapped side by side in claims.png (default on the built-in "
        "run: all four; 'none': only the scenario's map)",
    )
    p.add_argument(
        "--sampled-grid", type=int, nargs=2, metavar=("ROWS", "COLS"), default=(5, 5),
        help="the sampled panel's grid (a subgrid of the rows × --rhos; each cell solves and "
        "verifies)",
    )
    p.add_argument("--sampled-every", type=int, metavar="K",
                   help="the sampled panel on every K-th step of a trajectory (default 24)")
    p.add_argument("--tight-every", type=int, metavar="K",
                   help="the tight panel on every K-th step of a trajectory (default "
                   f"{TIGHT_EVERY}; its worst-case resampling bound is the slow part)")
    p.add_argument("--tight-radii", type=int, metavar="K",
                   help=f"certificates per step of the tight panel (default: {TIGHT_RADII} along a "
                   "trajectory, one per needed radius for one step)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (optional)")
    p.add_argument("--jobs", type=int, default=-1, help="joblib workers")
    p.add_argument("--out", default="pcbfopt-out/map")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("mc", help="Monte-Carlo checks of the probability claims (closed loop)")
    p.add_argument("--scenario", metavar="S.toml")
    p.add_argument(
        "--check",
        choices=["lemmas", "sampled", "tight"],
        default="lemmas",
        help="lemmas: the paper's lemmas and theorems (default); sampled / tight: that privacy "
        "mode's per-step claim on the steps it verified / certified (method.md §6)",
    )
    p.add_argument("--dim", type=int, choices=[2, 3],
                   help="--check sampled/tight: the built-in scenario in 2-D or 3-D")
    p.add_argument("--N", type=int, help="--check sampled/tight: particles (N0 = N/2)")
    p.add_argument("--time-budget", dest="time_budget", type=float, metavar="S",
                   help="--check sampled/tight: seconds each step may take (default: the "
                   "scenario's [solver] time_budget); the claim is checked on the steps "
                   "certified within it")
    p.add_argument("--objective", choices=["track", "privacy"],
                   help="--check sampled/tight: the program's objective (default: the scenario's)")
    p.add_argument("--prefix", choices=["track", "compliant"],
                   help="--check sampled/tight: the run the episodes start on (default track)")
    p.add_argument("--pool", type=int,
                   help="--check sampled/tight: draw the starts from a pool of this many seeded "
                   "prefix runs instead of one fresh run per episode (default 0: fresh)")
    p.add_argument("--draws", type=int, default=2000, help="episodes per controller")
    p.add_argument("--horizon", type=float, default=1.0, help="episode length (s)")
    p.add_argument(
        "--controllers",
        nargs="+",
        default=["track", "obfuscate"],
        choices=["program", "track", "compliant", "obfuscate"],
    )
    p.add_argument("--observer", choices=["scenario", "paper", "robust"],
                   help="default: paper (--check lemmas), robust (--check sampled/tight)")
    p.add_argument("--resampling-bound", dest="resampling_bound",
                   choices=["auto", "none", "lemma2", "systematic", "jitter"],
                   help="--check tight: the bound on the resampling's drop (default auto)")
    p.add_argument("--mu", type=float, help="fixed μ for obfuscate (default μ_max)")
    p.add_argument("--chunk", type=int,
                   help="episodes per resumable chunk (default 50; 20 for --check sampled/tight)")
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

    p = sub.add_parser(
        "bench", help="solver benchmark: every installed backend on your problem files or "
        "the built-in step programs; results and report under --out",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "The solver benchmark (qpbenchmark's metrics: success rate, shifted geometric mean\n"
            "of the runtime, primal/dual residuals, duality gap, cost error against a reference,\n"
            "wrong-optimal count; build and solve time apart; warm start where a backend has it).\n"
            "\n"
            "  generate  write the built-in problem sets (step programs) to OUT/problems\n"
            "  run       solve every problem with every backend x accuracy x start; one CSV row\n"
            "            each, appended to OUT/results (built-in sets) or OUT/results-<folder>\n"
            "            (--programs FOLDER); a rerun runs only the missing rows. Then writes\n"
            "            report.md, summary.json and PNGs there. The input folder is only read.\n"
            "  report    rewrite and print report.md of those results\n"
            "  plot      redraw the PNGs of those results\n"
            "\n"
            "--programs FOLDER accepts pcbfopt program files (Program.save),\n"
            "qpsolvers.Problem.save files, .npz files with keys P, q, G, h, A, b, lb, ub\n"
            "(any sensible subset) and Maros-Meszaros .mat files (as qpbenchmark reads them);\n"
            "each other file gets one line saying so. Sparse files stay sparse for backends\n"
            "that take sparse matrices; a dense-only backend on a problem too large to densify\n"
            "is a skipped row, with its reason.\n"
            "\n"
            "examples:\n"
            "  pcbfopt bench run --programs ~/my_qps --out bench-out\n"
            "  pcbfopt bench generate --out bench-out\n"
            "  pcbfopt bench run --out bench-out --quick"),
    )
    p.add_argument("action", choices=["run", "report", "plot", "generate"],
                   help="see above")
    p.add_argument("--suite", choices=["programs", "observer", "solvers", "maps", "all"],
                   default="programs",
                   help="programs (default): the solver benchmark; observer, solvers, maps: the "
                   "scripts of a source checkout (then --out is its benchmarks/ folder); all: "
                   "every suite")
    p.add_argument("--out", default="pcbfopt-out/bench", metavar="OUT",
                   help="output folder: OUT/problems (generated sets), OUT/results or "
                   "OUT/results-<folder> (default pcbfopt-out/bench)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run: 3 problems per set, one timed solve (generate: 3 per set)")
    p.add_argument("--programs", metavar="FOLDER",
                   help="your own problem files (formats above), or a folder of such folders; "
                   "only read")
    p.add_argument("--results", metavar="DIR", help="results folder instead of the default")
    p.add_argument("--set", nargs="+", help="only these problem sets (folder names)")
    p.add_argument("--backend", nargs="+", help="only these backends (cvxpy: the baseline)")
    p.add_argument("--accuracy", nargs="+", choices=["low", "mid", "high"],
                   help="accuracy levels: low 1e-3, mid 1e-6, high 1e-9 (default all)")
    p.add_argument("--start", nargs="+", choices=["cold", "warm"],
                   help="default both (warm: consecutive steps of a set with a manifest)")
    p.add_argument("--time-limit", type=float, default=2.0, help="seconds per solve")
    p.add_argument("--repeats", type=int, default=3, help="timed solves per row (median)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("backends", help="solver backends: installed version, cones, warm start")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_backends)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--json" in argv:  # stdout: exactly one JSON document, whatever happens
        return _main_json(build_parser(), argv)
    args = build_parser().parse_args(argv)
    try:
        validate(args)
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
