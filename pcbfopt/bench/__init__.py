"""``pcbfopt bench generate|run|report|plot``: the solver benchmark, and the script suites.

Suites:

- ``programs`` (the default) — the solver benchmark: every installed backend × accuracy ×
  start on a folder of problems, from any installed copy. The problems are the built-in step
  programs (``generate`` writes them to ``OUT/problems``, :mod:`pcbfopt.bench.problems`) or the
  user's own folder (``--programs FOLDER``: pcbfopt programs, ``qpsolvers.Problem.save`` files,
  plain ``.npz`` arrays, Maros–Meszaros ``.mat``; :mod:`pcbfopt.bench.formats`). Results
  (long-form CSV, references, run.json, report.md, summary.json, PNGs) go to ``OUT/results``
  (built-in sets) or ``OUT/results-<folder name>`` (a user's folder), never into the input
  folder; a rerun runs only the rows that are missing (:mod:`pcbfopt.bench.runner`,
  :mod:`pcbfopt.bench.report`);
- ``observer``, ``solvers``, ``maps`` — the scripts ``benchmarks/bench_*.py`` of a source
  checkout (``--out`` is then that checkout's ``benchmarks/`` folder;
  :mod:`pcbfopt.bench.suites`). ``all``: every suite (a checkout only).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

from pcbfopt.bench.suites import SUITES, benchmark_folder, plot_results, print_reports, run_suites
from pcbfopt.errors import ParameterError

__all__ = ["SUITES", "ALL_SUITES", "SolveLimits", "benchmark_folder", "run_suites",
           "plot_results", "run_bench_command", "bench_dirs"]

#: Every suite name ``--suite`` accepts (besides ``all``).
ALL_SUITES = ("programs", *SUITES)


def __getattr__(name: str) -> Any:
    """:class:`~pcbfopt.bench.runner.SolveLimits` (how each row of the benchmark is solved),
    loaded on first use."""
    if name == "SolveLimits":
        from pcbfopt.bench.runner import SolveLimits

        return SolveLimits
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _inside(path: Path, folder: Path) -> bool:
    p, f = path.resolve(), folder.resolve()
    return p == f or f in p.parents


def bench_dirs(out: str | Path, programs: str | Path | None = None,
               results: str | Path | None = None) -> tuple[Path, Path]:
    """(problems folder, results folder) of the ``programs`` suite, checked before any work:
    the results never lie inside a user's input folder."""
    out = Path(out)
    if programs is None:
        progs = out / "problems"
        return progs, Path(results) if results else out / "results"
    progs = Path(programs)
    if not progs.is_dir():
        raise ParameterError.of("programs", str(progs), "an existing folder of problem files")
    res = Path(results) if results else out / f"results-{progs.resolve().name}"
    if _inside(res, progs):
        flag = "--results" if results else "--out"
        raise ParameterError(
            f"{flag} {str(results or out)!r} lies inside --programs {str(progs)!r}: results "
            "never go into the input folder; pass --out (or --results) outside it")
    return progs, res


def _dirs(args) -> tuple[Path, Path]:
    return bench_dirs(args.out, getattr(args, "programs", None), getattr(args, "results", None))


def _warn(line: str) -> None:
    print(line, file=sys.stderr)


def _run_programs(args) -> None:
    from pcbfopt.bench.problems import load_sets
    from pcbfopt.bench.report import plot_results as plot_programs
    from pcbfopt.bench.report import write_report
    from pcbfopt.bench.runner import (
        LEVEL_NAMES,
        STARTS,
        SolveLimits,
        bench_backends,
        run_benchmark,
    )

    progs, res = _dirs(args)
    have = bench_backends()
    backends = args.backend or have
    missing = [b for b in backends if b not in have]
    if missing:
        raise ParameterError.of("backend", missing, "installed backends: " + ", ".join(have))
    if not (args.time_limit > 0 and args.time_limit < float("inf")):
        raise ParameterError.of("time-limit", args.time_limit, "a number of seconds > 0")
    if args.repeats < 1:
        raise ParameterError.of("repeats", args.repeats, "an integer >= 1")
    if not getattr(args, "programs", None) and not progs.is_dir():
        raise ParameterError(
            f"{progs} holds no problem sets: run `pcbfopt bench generate --out {args.out}` "
            "first, or pass --programs FOLDER (your own problem files)")
    sets = load_sets(progs, args.set or None, warn=_warn)
    levels = args.accuracy or list(LEVEL_NAMES)
    starts = args.start or list(STARTS)
    if args.quick:  # a smoke run: the first 3 programs of each set, one timed solve
        from dataclasses import replace

        sets = [replace(s, programs=s.programs[:3]) for s in sets]
    n = sum(len(s.programs) for s in sets)
    print(f"benchmark: {n} problems in {len(sets)} set(s) from {progs}; backends "
          f"{', '.join(backends)}; results in {res}", flush=True)
    limits = SolveLimits(time_limit=args.time_limit, repeats=1 if args.quick else args.repeats)
    run_benchmark(sets, res, backends=backends, levels=levels, starts=starts, limits=limits,
                  progress=not args.no_progress,
                  command="pcbfopt " + " ".join(shlex.quote(_relative(a)) for a in sys.argv[1:]))
    print(f"wrote {write_report(res, programs=progs)}")
    for png in plot_programs(res):
        print(f"wrote {png}")


def run_bench_command(args) -> None:
    """Adapter for the CLI: ``args.action`` in run | report | plot | generate, ``args.suite``,
    ``args.out`` (the output folder; a checkout's ``benchmarks/`` for the script suites), and
    the ``programs`` suite's filters. Every argument is checked before any work."""
    suites = list(ALL_SUITES) if args.suite == "all" else [args.suite]
    scripts = [s for s in suites if s in SUITES]
    if args.action == "generate":
        if scripts and args.suite != "all":
            raise ParameterError.of("suite", args.suite, "generate writes the problem sets of "
                                    "the programs suite only")
        from pcbfopt.bench.problems import generate_sets

        folder = Path(args.out) / "problems"
        names = generate_sets(folder, args.set or None, limit=3 if args.quick else None)
        print(f"wrote {len(names)} sets to {folder}")
        return
    if scripts:
        benchmark_folder(args.out)  # a source checkout's benchmarks/ (checked before any work)
    if "programs" in suites:
        _dirs(args)  # checked before any work
    if args.action == "run":
        if scripts:
            run_suites(benchmark_folder(args.out), scripts, bool(args.quick))
        if "programs" in suites:
            _run_programs(args)
    elif args.action == "report":
        if scripts:
            print_reports(benchmark_folder(args.out), scripts)
        if "programs" in suites:
            from pcbfopt.bench.report import write_report

            progs, res = _dirs(args)
            path = write_report(res, programs=progs if progs.is_dir() else None)
            print(path.read_text())
            print(f"(written to {path})")
    else:
        if scripts:
            for png in plot_results(benchmark_folder(args.out)):
                print(f"wrote {png}")
        if "programs" in suites:
            from pcbfopt.bench.report import plot_results as plot_programs

            for png in plot_programs(_dirs(args)[1]):
                print(f"wrote {png}")


def _relative(arg: str) -> str:
    """A command-line argument as a report records it: a path under the working directory
    relative to it (a report names the command that regenerates it, not the machine's paths)."""
    import os

    if os.path.isabs(arg):
        rel = os.path.relpath(arg)
        if not rel.startswith(".."):
            return rel
    return arg
