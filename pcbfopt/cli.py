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
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError, PcbfError

if TYPE_CHECKING:
    from pcbfopt.analysis.maps import FeasibilityMap

__all__ = ["main", "jsonable"]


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


# --------------------------------------------------------------------------- commands
def cmd_step(args) -> int:
    """``pcbfopt step``: certificates, verdict and solve of one step (method.md §10). Without
    ``--belief`` (and ``--state``): the step of the scenario's seeded tracking run at ``--time``
    (default t*/2), as ``pcbfopt feasibility``; a line on stderr says what it ran on, and the
    JSON has it under ``ran_on``."""
    from pcbfopt.analysis.report import step_report

    sc, z, pred, x, t, info = _one_step_inputs(args, "step")
    opts, rng = _mode_options(args, sc)
    out = step_report(z, pred, sc, x=x, t=t, backend=sc.solver.backend, options=opts, rng=rng)
    if info is not None:
        out["ran_on"] = info
    if args.json:
        _emit_json(args, out)
    else:
        u = out["u"]
        print(f"status: {out['status']}  backend: {out['backend']}  feasible: {out['feasible']}"
              f"  privacy: {out['privacy']}")
        print(f"u = {u}  mu = {out['mu']}  solve {1e6 * (out['solve_time_s'] or 0):.0f} µs")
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
    sc = _scenario(args.scenario)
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

    sc, z, pred, x, t, info = _one_step_inputs(args, "feasibility")
    opts, rng = _mode_options(args, sc)
    rep = analyse(z, pred, sc, x=x, t=t, beta=args.beta, rng=rng, **opts)
    doc = rep.to_dict()
    if info is not None:
        doc["ran_on"] = info
    out = args.out if args.out is not None or info is None else "pcbfopt-out/feasibility"
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "feasibility.json").write_text(json.dumps(jsonable(doc), indent=1))
        (d / "feasibility.txt").write_text(rep.explain() + "\n")
        z.save(d / "belief.npz")
    if args.json:
        _emit_json(args, doc)
    else:
        print(rep.explain())
    if out is not None:
        print(f"pcbfopt feasibility: wrote {out}/feasibility.json, feasibility.txt and "
              "belief.npz", file=sys.stderr)
    return 0


def cmd_backends(args) -> int:
    from pcbfopt import solvers

    rows = [solvers.info(name).as_dict() for name in solvers.known()]
    if args.json:
        _emit_json(args, rows)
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
    ``--dim 3`` the 3-D built-in scenario, ``--N``, ``--objective``, ``--prefix``); writes
    ``DIR/closed_loop_<mode>.csv/.md/.json`` and the resumable chunks under ``DIR/<mode>/``.
    """
    if getattr(args, "check", "lemmas") in ("sampled", "tight"):
        return _cmd_mc_closed_loop(args)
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


def _cmd_mc_closed_loop(args) -> int:
    from pcbfopt.experiments.builtin import builtin_3d
    from pcbfopt.experiments.montecarlo import run_closed_loop_mc

    path = getattr(args, "scenario", None)
    dim = getattr(args, "dim", None)
    if path and dim is not None:
        raise ParameterError("--dim with --scenario: the scenario TOML sets its own dimension")
    sc = _scenario(path) if (path or dim != 3) else builtin_3d()
    if getattr(args, "objective", None):
        sc = sc.with_(privacy={"objective": args.objective})
    out = Path(getattr(args, "out", None) or "pcbfopt-out/mc")
    quiet = bool(getattr(args, "quiet", False))
    jobs = getattr(args, "jobs", None)
    obs = getattr(args, "observer", None)
    res = run_closed_loop_mc(
        sc,
        privacy=args.check,
        episodes=int(getattr(args, "draws", 2000)),
        horizon=float(getattr(args, "horizon", None) or 1.0),
        observer="robust" if obs is None else (None if obs == "scenario" else obs),
        prefix=getattr(args, "prefix", None) or "track",
        pool=int(getattr(args, "pool", None) or 0),
        N=getattr(args, "N", None),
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
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default="pcbfopt-out/simulate", help="output folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "step", help="solve one control step (default: the built-in run's step at t*/2)")
    _step_args(p, builtin=True)
    p.set_defaults(func=cmd_step)

    p = sub.add_parser(
        "feasibility",
        help="why one step's program is (in)feasible (default: the built-in run at t*/2)",
    )
    _step_args(p, builtin=True)
    p.add_argument("--beta", type=float, help="barrier level β (budget='beta', §6)")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write feasibility.json/.txt and belief.npz here (default without --belief: "
        "pcbfopt-out/feasibility; with --belief: nothing written)",
    )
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
    p.add_argument(
        "--modes",
        nargs="+",
        choices=["paper", "sound", "tight", "sampled", "none"],
        help="privacy modes mapped side by side in modes.png (method.md §6; default on the "
        "built-in run: all four; 'none': only the scenario's map)",
    )
    p.add_argument(
        "--sampled-grid", type=int, nargs=2, metavar=("ROWS", "COLS"), default=(5, 5),
        help="the sampled panel's grid (a subgrid of --betas × --rhos; each cell solves and "
        "verifies)",
    )
    p.add_argument("--sampled-every", type=int, metavar="K",
                   help="the sampled panel on every K-th step of a trajectory (default 24)")
    p.add_argument("--tight-every", type=int, metavar="K",
                   help="the tight panel on every K-th step of a trajectory (default 6)")
    p.add_argument("--tight-radii", type=int, metavar="K",
                   help="certificates per step of the tight panel (default: 6 along a "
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

    p = sub.add_parser("bench", help="benchmarks: run, report, plot, generate the problem sets")
    p.add_argument("action", choices=["run", "report", "plot", "generate"])
    p.add_argument("--suite", choices=["programs", "observer", "solvers", "maps", "all"],
                   default="all", help="programs: the solver benchmark on step programs")
    p.add_argument("--out", default="benchmarks", help="the benchmarks folder of a checkout")
    p.add_argument("--quick", action="store_true", help="fewer repeats and sizes")
    p.add_argument("--programs", help="a folder of your own .npz programs (Program.save) or "
                   "of sets of them, instead of benchmarks/problems")
    p.add_argument("--results", help="results folder (default benchmarks/results)")
    p.add_argument("--set", nargs="+", help="only these problem sets")
    p.add_argument("--backend", nargs="+", help="only these backends (cvxpy: the baseline)")
    p.add_argument("--accuracy", nargs="+", choices=["low", "mid", "high"],
                   help="accuracy levels: low 1e-3, mid 1e-6, high 1e-9 (default all)")
    p.add_argument("--start", nargs="+", choices=["cold", "warm"], help="default both")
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


# --------------------------------------------------------------------------- pcbfopt map
def run_map_command(args: Any) -> FeasibilityMap:
    """``pcbfopt map``: compute a map from parsed arguments; write ``map.npz``, ``map.png``
    (every applying check) and ``program.png`` (the program alone) to ``args.out``.

    Expects the attributes of the CLI's ``map`` parser: scenario, belief, state, time,
    trajectory, betas (lo, hi, count), rhos (lo, hi, count; the second axis), axis, mode,
    scheduler, jobs, out, quiet.

    Without ``--belief`` and ``--state`` the map is of the scenario's seeded tracking run (the
    built-in scenario unless ``--scenario``): along all its steps (:func:`simulated_states`,
    as ``--trajectory``), or with ``--time T`` of its step at T (:func:`builtin_step`). Such a
    run says what it ran on in a line on stderr and in ``map.npz``'s ``meta["ran_on"]``.
    """
    from pcbfopt.analysis.maps import feasibility_map, trajectory_map
    from pcbfopt.experiments.builtin import builtin_step, describe_builtin, simulated_states
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import predict
    from pcbfopt.scenario import Scenario

    sc = Scenario.default() if args.scenario is None else Scenario.from_toml(args.scenario)
    lo, hi, cnt = args.betas
    betas = _linspace("--betas", lo, hi, cnt)
    lo, hi, cnt = args.rhos
    vals = _linspace("--rhos", lo, hi, cnt)
    axis_kw = {{"rho": "rhos", "rho0": "rho0s", "exponent": "exponents"}[args.axis]: vals}
    ov = {k: getattr(args, k) for k in ("mode", "privacy") if getattr(args, k, None) is not None}
    jobs = getattr(args, "jobs", -1)
    common = dict(out=args.out, n_jobs=jobs, scheduler=args.scheduler,
                  progress=not args.quiet, **axis_kw, **ov)
    ran_on = None
    states: list | None = None
    one: tuple | None = None
    builtin = args.belief is None and args.state is None
    if args.trajectory or (builtin and args.time is None):
        states = simulated_states(sc, seed=sc.simulate.seed)
        fmap = trajectory_map(states, sc, betas=betas, **common)
        if builtin and not args.trajectory:
            z0 = states[0][0]
            ran_on = {"run": "tracking run (controller 'track') of the scenario",
                      "seed": int(sc.simulate.seed), "N": int(z0.N), "steps": len(states),
                      "horizon": float(sc.horizon)}
    elif builtin:  # --time alone: one step of the built-in run
        z, pred, x, t, ran_on = builtin_step(sc, t=float(args.time))
        one = (z, pred, x, t)
        fmap = feasibility_map(z, pred, sc, x, t, betas=betas, **common)
    else:
        if args.belief is None or args.state is None or args.time is None:
            raise ParameterError.of("--belief/--state/--time", None,
                                    "all three for a one-step map (or --trajectory)")
        z = Belief.load(args.belief)
        x = np.asarray(args.state, dtype=np.float64)
        if x.shape != (sc.n,):
            raise ParameterError.of("--state", list(args.state), f"{sc.n} numbers")
        pred = predict(z, sc, np.random.default_rng(sc.simulate.seed))
        one = (z, pred, x, float(args.time))
        fmap = feasibility_map(z, pred, sc, x, float(args.time), betas=betas, **common)
    if ran_on is not None:  # say what the map is of: on stderr and in map.npz's meta
        ran_on["scenario"] = args.scenario or "built-in"
        fmap.meta["ran_on"] = ran_on
        fmap.save_npz(Path(args.out) / "map.npz")
        print(f"pcbfopt map: {describe_builtin(ran_on, args.scenario)}", file=sys.stderr)
    png = Path(args.out) / "map.png"
    fmap.plot(png)
    fmap.plot(Path(args.out) / "program.png", which="program")
    if not args.quiet:
        v = fmap.verdict
        print(f"map {v.shape[0]}×{v.shape[1]}: feasible cells {float(np.mean(v > 0.5)):.1%}, "
              f"program non-empty {float(np.mean(fmap.program > 0.5)):.1%}; wrote "
              f"{Path(args.out) / 'map.npz'}, {png} (every check) and program.png (the program)")
    modes = getattr(args, "modes", None)
    if modes is None:
        modes = ["paper", "sound", "tight", "sampled"] if builtin else []
    if "none" in modes:
        if len(modes) > 1:
            raise ParameterError.of("--modes", modes, "'none' alone, or modes without 'none'")
        modes = []
    if modes:
        _map_modes(args, sc, modes, axis_kw, jobs, ran_on, states, one, betas)
    return fmap


def _map_modes(args: Any, sc: Any, modes: list[str], axis_kw: dict, jobs: int,
               ran_on: dict | None, states: list | None, one: tuple | None,
               betas: np.ndarray) -> dict:
    """``pcbfopt map --modes …``: the modes' maps (:func:`pcbfopt.analysis.mode_maps.modes_map`)
    on the same step or trajectory as the scenario's map, ``modes.png`` side by side and
    ``<mode>/map.npz`` for each (resumable blocks beside it)."""
    import time

    from pcbfopt.analysis.mode_maps import modes_map, plot_modes

    if len(set(modes)) != len(modes):
        raise ParameterError.of("--modes", modes, "distinct modes")
    traj = states is not None
    for name in ("sampled_every", "tight_every", "tight_radii"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ParameterError.of("--" + name.replace("_", "-"), v, "an integer >= 1")
    g = tuple(getattr(args, "sampled_grid", None) or (5, 5))
    if len(g) != 2 or min(g) < 1:
        raise ParameterError.of("--sampled-grid", list(g), "two integers >= 1")
    s_every = getattr(args, "sampled_every", None) or (24 if traj else 1)
    t_every = getattr(args, "tight_every", None) or (6 if traj else 1)
    radii = getattr(args, "tight_radii", None) or (6 if traj else None)
    out = Path(args.out)
    t0 = time.perf_counter()
    z, pred, x, t = (None, None, None, None) if one is None else one
    maps = modes_map(
        z, pred, sc, x, t, modes=modes, betas=betas, states=states,
        sampled_grid=(int(g[0]), int(g[1])), sampled_every=int(s_every),
        tight_every=int(t_every), tight_radii=radii, seed=int(sc.simulate.seed), out=out,
        n_jobs=jobs, scheduler=args.scheduler, progress=not args.quiet, **axis_kw)
    secs = time.perf_counter() - t0
    for f in maps.values():
        f.meta["seconds_all_modes"] = secs
        if ran_on is not None:
            f.meta["ran_on"] = ran_on
        f.save_npz(out / f.meta["privacy_mode"] / "map.npz")
    what = "" if ran_on is None else " on " + describe_run(ran_on)
    png = plot_modes(maps, out / "modes.png",
                     title=f"privacy modes side by side{what}, budget 'beta' (level = b(z) − β)")
    if not args.quiet:
        fr = ", ".join(f"{m} {float(np.mean(f.program)):.1%}" for m, f in maps.items())
        print(f"modes ({secs:.1f} s): feasible cells×steps {fr}; wrote {png} and "
              f"{out}/<mode>/map.npz")
    return maps


def describe_run(ran_on: dict) -> str:
    """A short description of the built-in run a map is of (the figure's title)."""
    if "t" in ran_on:
        return f"the built-in run's step at t_k = {ran_on['t']:g} s (N = {ran_on['N']})"
    return f"the built-in run's {ran_on['steps']} steps (N = {ran_on['N']})"


def _linspace(name: str, lo: float, hi: float, count: float) -> np.ndarray:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise ParameterError.of(name, [lo, hi, count], "LO <= HI, finite")
    c = int(count)
    if c != count or c < 1:
        raise ParameterError.of(name, [lo, hi, count], "COUNT an integer >= 1")
    return np.linspace(lo, hi, c)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
