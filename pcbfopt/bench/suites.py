"""The script suites of ``pcbfopt bench`` (``--suite observer|solvers|maps``).

These suites are scripts in a source checkout (``benchmarks/bench_*.py``); each writes a Markdown
report naming the machine (``*_report.md``) and, where it has a table of ratios, a CSV
(``*_results.csv``), into ``benchmarks/results/`` (:func:`results_folder`). ``run`` executes them
in this interpreter, one after another (side by side ratios are measured inside each script, in
one run); ``report`` prints the reports; ``plot`` draws the ratio tables as PNG bar charts.
``benchmarks/run_all.py`` regenerates every report of ``benchmarks/results/``.
"""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from pcbfopt.errors import ParameterError, PcbfError

__all__ = ["SUITES", "benchmark_folder", "results_folder", "run_suites", "plot_results",
           "print_reports"]

SUITES: dict[str, tuple[str, list[str], list[str]]] = {
    # suite: (script, arguments, arguments with --quick)
    "observer": ("bench_observer.py", [], ["--quick"]),
    "solvers": ("bench_solvers.py", [], ["--repeats", "10", "--rounds", "3"]),
    "maps": ("bench_maps.py", [], ["--repeats", "3"]),
}


def benchmark_folder(folder: str | Path) -> Path:
    """The folder holding the suites, checked before any work."""
    p = Path(folder)
    if not (p / SUITES["observer"][0]).is_file():
        raise ParameterError(
            f"--out {str(p)!r} holds no benchmark scripts (bench_observer.py, ...): the "
            "observer, solvers and maps suites are scripts of a source checkout, so pass its "
            "benchmarks/ folder as --out (--suite programs, the default, runs anywhere)"
        )
    return p


def results_folder(folder: Path) -> Path:
    """Where the suites' reports live: ``results/`` of the benchmarks folder (one place for every
    benchmark's report)."""
    return Path(folder) / "results"


def run_suites(folder: Path, suites: list[str], quick: bool) -> None:
    """Run each suite's script with this Python; a failing script is an error."""
    for name in suites:
        script, args, quick_args = SUITES[name]
        res = results_folder(folder)
        out = ["--out", str(res if name == "observer" else res / f"{name}_report.md")]
        cmd = [sys.executable, str(folder / script), *(quick_args if quick else args), *out]
        print("$ " + " ".join(cmd), flush=True)
        rc = subprocess.run(cmd, check=False).returncode
        if rc != 0:
            raise PcbfError(f"benchmark suite {name!r} failed with exit status {rc}")


def plot_results(folder: Path) -> list[Path]:
    """One bar chart per ``*_results.csv`` with a ``ratio_to_copy`` column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for path in sorted(results_folder(folder).glob("*_results.csv")):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or "ratio_to_copy" not in rows[0]:
            continue
        ops = list(dict.fromkeys(r["operation"] for r in rows if r["operation"] != "copy"))
        cells = list(dict.fromkeys((r["n"], r["N"]) for r in rows))
        fig, ax = plt.subplots(figsize=(10, 4.8), dpi=120)
        width = 0.8 / len(cells)
        for i, (n, N) in enumerate(cells):
            vals = [
                next(
                    float(r["ratio_to_copy"])
                    for r in rows
                    if r["operation"] == op and (r["n"], r["N"]) == (n, N)
                )
                for op in ops
            ]
            ax.bar(
                [k + i * width for k in range(len(ops))],
                vals,
                width,
                label=f"n = {n}, N = {float(N):.0e}",
            )
        ax.axhline(8.0, color="k", ls="--", lw=1, label="8× target")
        ax.set_xticks([k + 0.4 - width / 2 for k in range(len(ops))], ops, rotation=20, ha="right")
        ax.set_yscale("log")
        ax.set_ylabel("median time / one numpy copy of the belief")
        ax.set_title(path.stem.replace("_", " "))
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        png = path.with_suffix(".png")
        fig.savefig(png)
        plt.close(fig)
        written.append(png)
    return written


def print_reports(folder: Path, suites: list[str]) -> None:
    """Print each suite's Markdown report (an error when one is missing)."""
    for name in suites:
        rep = results_folder(folder) / f"{name}_report.md"
        if not rep.is_file():
            raise ParameterError(f"{rep} does not exist: run `pcbfopt bench run` first")
        print(rep.read_text())
