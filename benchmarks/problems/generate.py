"""Write the solver benchmark's problem sets into this folder.

Each set is a sub-folder of ``.npz`` step programs (the ``Program.save`` format) with a
``manifest.json``; what each set holds is in ``pcbfopt.bench.problems.SET_SPECS`` and in the
manifests. Same as ``pcbfopt bench generate`` from the repository root.

    python benchmarks/problems/generate.py [--set NAME ...] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pcbfopt.bench.problems import SET_SPECS, generate_sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", nargs="+", choices=sorted(SET_SPECS), help="only these sets")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random choices and rows")
    a = ap.parse_args()
    generate_sets(Path(__file__).resolve().parent, a.set, seed=a.seed)


if __name__ == "__main__":
    main()
