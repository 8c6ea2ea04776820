"""A script's first run (empty numba cache) against a warm one, from an installed wheel.

What a new user does: ``pip install`` the package (non-editable) into a fresh virtual
environment, then run the README's scripts from an empty folder, nothing cached. This builds
the wheel of this checkout, installs it into a new venv in a temporary folder (its dependencies
are those of the running interpreter, made visible through a ``.pth`` file, unless
``--full-install`` installs them too with ``pip install "<wheel>[all]"``), and runs a script
made of the README's examples — the quick start (observer steps, bounds, exact KL,
certificates, ``solve_step``), then ``certify`` and the tight and sampled steps of the second
example — in a fresh process from an empty folder, timing each call:

1. first run: ``NUMBA_CACHE_DIR`` a new empty folder;
2. warm run: the same cache, once the first run's background compile has filled it;
3. numpy run: ``PCBFOPT_NO_NUMBA=1`` (the reference paths), for comparison.

The report (``benchmarks/results/first_run_report.md``, or ``--out``) gives per call the
first and the warm time and their ratio, the first run's stderr, and the machine.
``pcbfopt map`` at its defaults is timed the same way (first: in a second empty cache, after
the script's background compile has ended, so that it waits only for its own; warm: that
cache filled); ``--no-map`` skips it. ``--demo`` also times ``pcbfopt demo --quiet --seeds 3``
first and warm.

    python benchmarks/bench_first_run.py [--full-install] [--demo] [--no-map] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from pcbfopt.bench.machine import describe_machine  # noqa: E402

#: The README's examples, each call timed (the keys of the report's rows, in order).
SCRIPT = r'''
import json, sys, time
T = {}
t0 = time.perf_counter()
import numpy as np
import pcbfopt as po
T["import pcbfopt"] = time.perf_counter() - t0

def timed(name, f):
    t = time.perf_counter()
    r = f()
    T[name] = time.perf_counter() - t
    return r

sc = po.Scenario.default()
rng = np.random.default_rng(0)
z = po.Belief.initial(sc, sc.agent.x0, rng)
x = sc.agent.x0
def walk():
    global z, x
    for k in range(1, 11):
        x = sc.reference(k * sc.dt)
        y = x + rng.multivariate_normal(np.zeros(2), sc.Delta)
        z = po.step(z, y, sc, rng)
timed("10 observer steps", walk)
timed("bounds", lambda: (po.lower_bound(z, sc, kind="paper"), po.lower_bound(z, sc),
                         po.upper_bound(z, sc)))
timed("exact_kl", lambda: po.exact_kl(z, sc, samples=20000, rng=rng))
t = 1.0
pred = po.predict(z, sc, rng)
timed("certificates", lambda: po.certificates(z, pred, sc, x=x, t=t))
sol = timed("solve_step", lambda: po.solve_step(z, pred, sc, x=x, t=t))
timed("solve_step (2nd call)", lambda: po.solve_step(z, pred, sc, x=x, t=t))
timed("certify", lambda: po.certify(z, pred, sc, x=x, t=t, u=sol.u))
from pcbfopt.experiments.builtin import builtin_step
sc2 = po.Scenario.default().with_(observer={"resampling": "systematic"})
z2, pred2, x2, t2, _ = timed("builtin_step (tracking run)", lambda: builtin_step(sc2, t=2.0))
timed("solve_step tight", lambda: po.solve_step(z2, pred2, sc2, x=x2, t=t2,
                                                 options={"privacy": "tight"}))
rng2 = np.random.default_rng(0)
timed("solve_step sampled", lambda: po.solve_step(z2, pred2, sc2, x=x2, t=t2,
                                                   options={"privacy": "sampled"}, rng=rng2))
T["whole script"] = time.perf_counter() - t0
print(json.dumps(T))
'''

#: The entry points the first-run target (first ≤ 3× warm) is about.
TARGETS = ("certificates", "solve_step", "certify", "solve_step tight", "solve_step sampled")


def _sh(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, check=True, **kw)


def install(tmp: Path, full: bool) -> Path:
    """Build this checkout's wheel and install it into a new venv under ``tmp``; its python."""
    wheels = tmp / "wheel"
    _sh([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(ROOT), "-w", str(wheels)],
        cwd=tmp)
    wheel = next(wheels.glob("pcbfopt-*.whl"))
    venv = tmp / "venv"
    _sh([sys.executable, "-m", "venv", str(venv)])
    py = venv / "bin" / "python"
    if full:
        _sh([str(py), "-m", "pip", "install", "-q", f"{wheel}[all]"])
    else:
        _sh([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)])
        site = _sh([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
        # the running interpreter's packages (numpy, numba, the backends); its editable
        # pcbfopt, if any, is not seen: .pth files of an added folder are not processed
        (Path(site.stdout.strip()) / "_bench_deps.pth").write_text(
            sysconfig.get_paths()["purelib"] + "\n")
    return py


def run_script(py: Path, folder: Path, env: dict) -> tuple[dict, str, float]:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "script.py").write_text(SCRIPT)
    t0 = time.perf_counter()
    r = subprocess.run([str(py), "script.py"], cwd=folder, env=env, capture_output=True,
                       text=True, check=False)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"the script failed (exit {r.returncode}):\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr, wall


def wait_for_cache(cache: Path, timeout: float) -> float:
    """Seconds until every group's marker is in ``cache`` (the background compile's end)."""
    t0 = time.perf_counter()
    groups = ("step", "sampled", "certify")
    while time.perf_counter() - t0 < timeout:
        if all(list(cache.glob(f"pcbfopt-kernels-*-{g}.ready")) for g in groups):
            break
        time.sleep(2.0)
    return time.perf_counter() - t0


def _env(**kw: str) -> dict:
    drop = ("PCBFOPT_NO_NUMBA", "PCBFOPT_KERNELS", "PCBFOPT_KERNELS_NOTICE_GIVEN", "PYTHONPATH")
    return {**{k: v for k, v in os.environ.items() if k not in drop}, **kw}


def _map(py: Path, folder: Path, env: dict) -> tuple[float, str]:
    """``pcbfopt map`` at its defaults (no options but the output folder): seconds, stderr."""
    t0 = time.perf_counter()
    r = subprocess.run([str(py), "-m", "pcbfopt.cli", "map", "--quiet", "--out", str(folder)],
                       env=env, capture_output=True, text=True, check=True, cwd=folder.parent)
    return time.perf_counter() - t0, r.stderr


def _demo(py: Path, folder: Path, env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([str(py), "-m", "pcbfopt.cli", "demo", "--quiet", "--seeds", "3", "--out",
                    str(folder)], env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full-install", action="store_true",
                    help='install the dependencies too (pip install "<wheel>[all]")')
    ap.add_argument("--demo", action="store_true", help="also time pcbfopt demo")
    ap.add_argument("--no-map", action="store_true", help="do not time pcbfopt map")
    ap.add_argument("--timeout", type=float, default=1800.0,
                    help="seconds to wait for the background compile (default 1800)")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="pcbfopt-first-run-") as tmp_s:
        tmp = Path(tmp_s)
        py = install(tmp, args.full_install)
        cache = tmp / "numba-cache"
        cache.mkdir()
        env = _env(NUMBA_CACHE_DIR=str(cache))
        cold, cold_err, cold_wall = run_script(py, tmp / "first", env)
        print(f"first run: {cold_wall:.1f} s; waiting for the background compile", flush=True)
        demo_cold = _demo(py, tmp / "demo-first", env) if args.demo else None
        rest = wait_for_cache(cache, args.timeout)
        map_cold = map_warm = None
        map_err = ""
        if not args.no_map:
            cache_map = tmp / "numba-cache-map"
            cache_map.mkdir()
            env_map = _env(NUMBA_CACHE_DIR=str(cache_map))
            map_cold, map_err = _map(py, tmp / "map-first", env_map)
            print(f"map, first: {map_cold:.1f} s; waiting for its background compile",
                  flush=True)
            wait_for_cache(cache_map, args.timeout)
            map_warm, _ = _map(py, tmp / "map-warm", env_map)
        warm, warm_err, _ = run_script(py, tmp / "warm", env)
        demo_warm = _demo(py, tmp / "demo-warm", env) if args.demo else None
        numpy_t, _, _ = run_script(py, tmp / "numpy", _env(NUMBA_CACHE_DIR=str(cache),
                                                           PCBFOPT_NO_NUMBA="1"))
    rows = []
    for k in cold:
        ratio = cold[k] / warm[k] if warm[k] > 0 else float("inf")
        mark = (" ✓" if ratio <= 3.0 else " ✗") if k in TARGETS else ""
        rows.append(f"| {k} | {cold[k]:.3f} | {warm[k]:.3f} | {ratio:.2f}×{mark} "
                    f"| {numpy_t[k]:.3f} |")
    notice = [ln for ln in cold_err.splitlines() if ln.strip()]
    lines = [
        "# First run against a warm run: the README's scripts, from an installed wheel",
        "",
        describe_machine("numba", "clarabel"),
        "",
        "The wheel of this checkout installed (non-editable) into a new virtual environment "
        + ("with its dependencies" if args.full_install else "(its dependencies those of the "
           "interpreter running the benchmark)")
        + "; the README's examples run as one script from an empty folder, each call timed "
        "(s), in a fresh process: **first** with an empty `NUMBA_CACHE_DIR`, **warm** with the "
        f"cache the first run's background compile left ({rest:.0f} s after the first run "
        "ended), **numpy** with `PCBFOPT_NO_NUMBA=1`. Target: each marked call's first time ≤ 3× "
        "its warm time.",
        "",
        "| call | first [s] | warm [s] | first / warm | numpy [s] |",
        "|---|---:|---:|---:|---:|",
        *rows,
        "",
        "The first run's stderr (one line, once per process):",
        "",
        "```",
        *(notice or ["(nothing)"]),
        "```",
        "",
        f"The warm run's stderr: {'nothing' if not warm_err.strip() else repr(warm_err[:200])}.",
    ]
    if map_cold is not None and map_warm is not None:
        map_notice = [ln for ln in map_err.splitlines() if ln.startswith("pcbfopt:")]
        lines += ["", f"`pcbfopt map` at its defaults, from an empty folder: first (an empty "
                  f"cache of its own) {map_cold:.1f} s, warm "
                  f"{map_warm:.1f} s: **{map_cold / map_warm:.2f}×**. What it said on stderr "
                  "first (before any work; the progress bars are off with `--quiet`):", "",
                  "```", *(map_notice or ["(nothing)"]), "```"]
    if args.demo:
        lines += ["", f"`pcbfopt demo --quiet --seeds 3`: first {demo_cold:.1f} s, warm "
                  f"{demo_warm:.1f} s ({demo_cold / demo_warm:.2f}×)."]
    lines += ["", "Regenerate: `python benchmarks/bench_first_run.py`.", ""]
    out = Path(args.out) / "first_run_report.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
