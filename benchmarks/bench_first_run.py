"""The first ``pcbfopt demo`` (empty numba cache) against a warm one, side by side.

Each repeat runs ``pcbfopt demo --quiet`` twice in fresh processes with the same new, empty
``NUMBA_CACHE_DIR``: the first run (what a fresh ``pip install ".[all]"`` sees) runs on the
numpy paths while a background process compiles the kernels; once that has finished, the
second run loads them from that cache. Wall time is the
subprocess's, interpreter start and imports included. Writes ``first_run_report.md`` into
``benchmarks/results/`` (or ``--out``) with the machine description.

    python benchmarks/bench_first_run.py [--repeats 1] [--seeds 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pcbfopt.bench.machine import describe_machine  # noqa: E402


def _demo(cache: str, out: str, seeds: int) -> float:
    exe = shutil.which("pcbfopt")
    cmd = [exe] if exe else [sys.executable, "-m", "pcbfopt.cli"]
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    t0 = time.perf_counter()
    r = subprocess.run([*cmd, "demo", "--quiet", "--seeds", str(seeds), "--out", out], env=env,
                       capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"pcbfopt demo failed (exit {r.returncode}):\n{r.stderr}")
    return wall


def _wait_for_background_compile(cache: str) -> float:
    """Seconds until the first run's background compile
    (pcbfopt.experiments.demo.compile_in_background)
    for this cache has released its lock (it takes the lock a moment after the demo starts)."""
    from pcbfopt.experiments import demo

    before = os.environ.get("NUMBA_CACHE_DIR")
    os.environ["NUMBA_CACHE_DIR"] = cache  # the lock's name depends on the cache directory
    try:
        t0 = time.perf_counter()
        while not demo._lock_path().exists() and time.perf_counter() - t0 < 60:
            time.sleep(0.5)
        while demo.compiling_in_background():
            time.sleep(1.0)
        return time.perf_counter() - t0
    finally:
        if before is None:
            os.environ.pop("NUMBA_CACHE_DIR", None)
        else:
            os.environ["NUMBA_CACHE_DIR"] = before


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=3, help="the demo's --seeds (default 3)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    rows = []
    for i in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="pcbfopt-first-run-") as tmp:
            cache = os.path.join(tmp, "numba-cache")
            os.mkdir(cache)
            load_cold = os.getloadavg()[0]
            cold = _demo(cache, os.path.join(tmp, "cold"), args.seeds)
            rest = _wait_for_background_compile(cache)
            load_warm = os.getloadavg()[0]
            warm = _demo(cache, os.path.join(tmp, "warm"), args.seeds)
        rows.append((i + 1, cold, rest, warm, load_cold, load_warm))
        print(f"repeat {i + 1}: first run {cold:.1f} s (+{rest:.0f} s background compile "
              f"after it), warm {warm:.1f} s ({cold / warm:.2f}x; load {load_cold:.1f} / "
              f"{load_warm:.1f})", flush=True)
    lines = [
        "# First run against a warm run: `pcbfopt demo`",
        "",
        describe_machine("joblib", "clarabel"),
        "",
        f"`pcbfopt demo --quiet --seeds {args.seeds}` in a fresh process, first with an empty "
        "`NUMBA_CACHE_DIR` (every numba kernel compiled: the first run after an installation), "
        "then again with the cache it left (the first run runs the numpy paths and compiles the "
        "kernels in a nice-19 background process; the warm run starts once that has finished, "
        "the column between gives how long it went on after the first run). Wall time of the "
        "subprocess.",
        "",
        "| repeat | first run [s] | background compile after it [s] | warm run [s] "
        "| first / warm |",
        "|---:|---:|---:|---:|---:|",
        *[f"| {i} | {c:.1f} | {b:.0f} | {w:.1f} | {c / w:.2f}× |"
          for i, c, b, w, _lc, _lw in rows],
        "",
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} with "
        "`python benchmarks/bench_first_run.py`.",
        "",
    ]
    out = Path(args.out) / "first_run_report.md"
    out.write_text("\n".join(lines))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
