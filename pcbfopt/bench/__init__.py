"""``pcbfopt bench run|report|plot|generate``: the benchmarks of ``benchmarks/``.

Two kinds of suite:

- ``programs`` — the solver benchmark on step programs: the problem sets of
  ``benchmarks/problems/`` (:mod:`pcbfopt.bench.problems`; ``generate`` writes them) or a
  folder of the user's own ``.npz`` programs (``--programs``), run by every installed backend ×
  accuracy × start (:mod:`pcbfopt.bench.runner`, long-form CSV in ``benchmarks/results/``,
  resumable), reported and plotted by :mod:`pcbfopt.bench.report`;
- ``observer``, ``solvers``, ``maps`` — the scripts ``benchmarks/bench_*.py``
  (:mod:`pcbfopt.bench.suites`).

``--suite all`` (the default) means every suite.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from pcbfopt.bench.suites import SUITES, benchmark_folder, plot_results, print_reports, run_suites
from pcbfopt.errors import ParameterError

__all__ = ["SUITES", "ALL_SUITES", "benchmark_folder", "run_suites", "plot_results",
           "run_bench_command"]

#: Every suite name ``--suite`` accepts (besides ``all``).
ALL_SUITES = ("programs", *SUITES)


def _dirs(args) -> tuple[Path, Path]:
    """(problem sets, results folder) of the ``programs`` suite."""
    if getattr(args, "programs", None):
        progs = Path(args.programs)
        res = Path(args.results) if args.results else progs / "bench-results"
        return progs, res
    folder = benchmark_folder(args.out)
    res = Path(args.results) if args.results else folder / "results"
    return folder / "problems", res


def _run_programs(args) -> None:
    from pcbfopt.bench.problems import load_sets
    from pcbfopt.bench.report import plot_results as plot_programs
    from pcbfopt.bench.report import write_report
    from pcbfopt.bench.runner import LEVEL_NAMES, STARTS, bench_backends, run_benchmark

    progs, res = _dirs(args)
    sets = load_sets(progs, args.set or None)
    have = bench_backends()
    backends = args.backend or have
    missing = [b for b in backends if b not in have]
    if missing:
        raise ParameterError.of("backend", missing, "installed backends: " + ", ".join(have))
    levels = args.accuracy or list(LEVEL_NAMES)
    starts = args.start or list(STARTS)
    if args.quick:  # a smoke run: the first 3 programs of each set, one timed solve
        from dataclasses import replace

        sets = [replace(s, programs=s.programs[:3]) for s in sets]
    run_benchmark(sets, res, backends=backends, levels=levels, starts=starts,
                  time_limit=args.time_limit, repeats=1 if args.quick else args.repeats,
                  progress=not args.no_progress,
                  command="pcbfopt " + " ".join(shlex.quote(_relative(a)) for a in sys.argv[1:]))
    print(f"wrote {write_report(res, programs=progs)}")
    for png in plot_programs(res):
        print(f"wrote {png}")


def run_bench_command(args) -> None:
    """Adapter for the CLI: ``args.action`` in run | report | plot | generate, ``args.suite``,
    ``args.out`` (the benchmarks folder), and the ``programs`` suite's filters."""
    suites = list(ALL_SUITES) if args.suite == "all" else [args.suite]
    scripts = [s for s in suites if s in SUITES]
    if args.action == "generate":
        from pcbfopt.bench.problems import generate_sets

        folder = benchmark_folder(args.out)
        generate_sets(folder / "problems", args.set or None)
        return
    if "programs" in suites and not getattr(args, "programs", None) or scripts:
        benchmark_folder(args.out)  # a source checkout's benchmarks/ (checked before any work)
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
            path = write_report(res, programs=progs)
            print(path.read_text())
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
