"""Regenerate the benchmark reports in ``benchmarks/results/``: one entry a report.

    python benchmarks/run_all.py                 # every report, in the order below
    python benchmarks/run_all.py step modes      # only these
    python benchmarks/run_all.py --list          # the commands, without running them

Run from the repository's root (the commands are relative to it). Each report names the
machine; the long ones (closed_loop, demo_20seeds, programs, mc_closed_loop) take tens of
minutes to hours on two cores. Intermediate files of the closed-loop runs go to
``pcbfopt-out/`` (not committed). The Monte-Carlo runs resume from the chunk files of their
output folder (``<out>/<mode>/chunk_*.npz``) whose scenario and options match: remove that folder
to rerun them after a change of the code.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
W = "pcbfopt-out/closed-loop"
A09 = f"{W}/a09.toml"
MC = ["pcbfopt", "mc", "--check", "sampled", "--objective", "privacy", "--pool", "20",
      "--jobs", "1"]

#: report -> the commands that regenerate it (argument lists, run from the repository's root)
REPORTS: dict[str, list[list[str]]] = {
    "observer": [[PY, "benchmarks/bench_observer.py"]],
    "step": [[PY, "benchmarks/bench_step.py"]],
    "solvers": [[PY, "benchmarks/bench_solvers.py"]],
    "maps": [[PY, "benchmarks/bench_maps.py"]],
    "certify": [[PY, "benchmarks/bench_certify.py", "--times", "1", "5", "9",
                 "--out", "benchmarks/results/certify_results.csv",
                 "--report", "benchmarks/results/certify_report.md"]],
    "sampled": [[PY, "benchmarks/bench_sampled.py",
                 "--csv", "benchmarks/results/sampled_results.csv",
                 "--report", "benchmarks/results/sampled_report.md"]],
    "claims": [[PY, "benchmarks/bench_claims.py"]],
    "first_run": [[PY, "benchmarks/bench_first_run.py"]],
    "realtime": [[PY, "benchmarks/bench_realtime.py"]],
    "jitter": [[PY, "benchmarks/bench_jitter.py", "--seeds", "0", "--every", "6"]],
    "paired": [[PY, "benchmarks/bench_paired.py"]],
    "audit": [["pcbfopt", "audit", "--out", "benchmarks/results/audit.md"]],
    "map": [["pcbfopt", "map", "--scenario", "benchmarks/results/map/certified.toml",
             "--trajectory", "--betas", "0.5", "40", "120", "--rhos", "0", "2", "100",
             "--out", "benchmarks/results/map"]],
    "programs": [["pcbfopt", "bench", "run", "--suite", "programs", "--out", "benchmarks"]],
    "demo_20seeds": [[PY, "-c", "from pcbfopt.experiments.demo import run_study, AGENTS; "
                      "run_study('benchmarks/results/demo_20seeds', seeds=20, agents=AGENTS)"]],
    "mc_closed_loop": [[PY, "-c", (
        "from pcbfopt.experiments.montecarlo import run_mc\n"
        "from pcbfopt.experiments.plots import plot_mc\n"
        "from pcbfopt.experiments.settings import SimulationSettings\n"
        "from pcbfopt.scenario import Scenario\n"
        "sc = Scenario.default().with_(observer={'N': 200, 'N0': 100},"
        " privacy={'objective': 'privacy'})\n"
        "r = run_mc(sc, SimulationSettings(horizon=1.0, observer='paper'), episodes=2000,"
        " controllers=('track', 'obfuscate', 'program'), seed=0,"
        " out_dir='benchmarks/results/mc_closed_loop')\n"
        "plot_mc(r, 'benchmarks/results/mc_closed_loop/mc.png')")]],
    "mc_tight": [
        ["pcbfopt", "mc", "--check", "tight", "--objective", "privacy", "--pool", "20",
         "--horizon", "0.1", "--draws", "2000", "--time-budget", "0.1", "--jobs", "2",
         "--out", "benchmarks/results/mc_tight_2d", "--quiet"],
        ["pcbfopt", "mc", "--check", "tight", "--dim", "3", "--objective", "privacy", "--pool",
         "20", "--horizon", "0.1", "--draws", "6000", "--time-budget", "0.1", "--jobs", "2",
         "--out", "benchmarks/results/mc_tight_3d", "--quiet"],
    ],
    "closed_loop": [
        [*MC, "--horizon", "0.1", "--draws", "2000", "--out", f"{W}/mc_2d"],
        [*MC, "--dim", "3", "--horizon", "0.1", "--draws", "2000", "--out", f"{W}/mc_3d"],
        [PY, "-c", "import pcbfopt as po; open('" + A09 + "', 'w').write("
         "po.Scenario.default().with_(privacy={'alpha': 0.9}).to_toml())"],
        [*MC, "--scenario", A09, "--horizon", "0.1", "--draws", "2000", "--out", f"{W}/mc_2d_a09"],
        [*MC, "--horizon", "1.0", "--draws", "300", "--chunk", "10", "--out", f"{W}/mc_2d_h10"],
        [PY, "benchmarks/bench_closed_loop.py", "study", "--work", W, "--seeds", "20",
         "--kl-samples", "4000"],
        [PY, "benchmarks/bench_closed_loop.py", "report", "--work", W, "--mc", f"{W}/mc_2d",
         f"{W}/mc_3d", f"{W}/mc_2d_a09", f"{W}/mc_2d_h10"],
    ],
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Regenerate the reports in benchmarks/results/.")
    ap.add_argument("reports", nargs="*", choices=[[], *REPORTS], metavar="REPORT",
                    help="which reports (default: all): " + ", ".join(REPORTS))
    ap.add_argument("--list", action="store_true", help="print the commands, run nothing")
    a = ap.parse_args(argv)
    names = a.reports or list(REPORTS)
    if not a.list:
        (ROOT / W).mkdir(parents=True, exist_ok=True)
    for name in names:
        for cmd in REPORTS[name]:
            shown = ["python" if c == PY else c for c in cmd]
            print(f"[{name}] $ " + subprocess.list2cmdline(shown), flush=True)
            if a.list:
                continue
            rc = subprocess.run(cmd, cwd=ROOT, check=False).returncode
            if rc != 0:
                print(f"[{name}] failed with exit status {rc}", file=sys.stderr)
                return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
