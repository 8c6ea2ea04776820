"""Observer and certificate timings at N = 1e4, 1e5, 1e6 for n = 2, 3.

Every figure is a median over repeats, reported as a ratio to one numpy copy of the belief's
arrays (x, r, t, x̂, P, log w) timed in the same run — the memory-bandwidth floor of this
machine. All operations of a cell are timed in turn within each repeat (interleaved), so that
the noise of this shared machine falls on the copy and the operations alike. Writes
``benchmarks/results/observer_report.md`` and ``benchmarks/results/observer_results.csv``.

Run: ``python benchmarks/bench_observer.py [--quick]``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pcbfopt as po  # noqa: E402
from pcbfopt._compiled import observer as _kernels  # noqa: E402
from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.observer.filter import predict, resample, update  # noqa: E402
from pcbfopt.pcbf.chebyshev import chebyshev_center  # noqa: E402
from pcbfopt.pcbf.step import certificates  # noqa: E402

HERE = Path(__file__).resolve().parent
ALLOC_NOTE = "allocator left at its defaults."


def steady_allocator() -> str:
    """Make glibc keep freed memory for reuse (mallopt: mmap threshold 32 MB, no trimming).

    With glibc's defaults, whether a fresh N-sized array comes from recycled heap memory or from
    new pages the kernel must zero depended on the sizes freed earlier in the run: the same
    fresh-array copy measured 1.0 ms in one cell and 3.0 ms in another at N = 1e5. Fixed
    thresholds make every column (the baseline included) reuse memory the same way; arrays above
    32 MB (P at N = 1e6, n = 3) are mapped afresh everywhere. Returns a note for the report.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(-3, 32 * 2**20) and libc.mallopt(-1, 2**30)  # M_MMAP_/M_TRIM_
    except (OSError, AttributeError):
        ok = 0
    if ok:
        return ("glibc allocator held steady for the run (mallopt: mmap threshold 32 MB, no "
                "trimming), so that every column reuses freed memory alike.")
    return "allocator left at its defaults (mallopt unavailable)."


def interleaved_medians(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Median seconds of each function, all timed in turn within every repeat (one warm-up
    round first), and the median over repeats of each one's ratio to the ``"copy"`` of the
    same repeat: a slow spell of this shared machine then hits a column and its baseline
    alike (the paired ratio is what the targets are judged on)."""
    for f in fns.values():
        f()
    ts: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    base = np.asarray(ts["copy"])
    med = {k: float(np.median(v)) for k, v in ts.items()}
    ratio = {k: float(np.median(np.asarray(v) / base)) for k, v in ts.items()}
    return med, ratio


def belief_after_some_steps(sc: po.Scenario, rng: np.random.Generator) -> po.Belief:
    """A realistic belief: a few observer steps along the reference line."""
    z = po.Belief.initial(sc, sc.agent.x0, rng)
    for k in range(3):
        y = sc.reference((k + 1) * sc.dt) + 0.05 * rng.standard_normal(sc.n)
        z = po.step(z, y, sc, rng)
    return z


def run(quick: bool) -> list[dict]:
    rows = []
    sizes = (10**4, 10**5) if quick else (10**4, 10**5, 10**6)
    for n in (2, 3):
        for N in sizes:
            repeats = 15 if N >= 10**6 else (9 if quick else 61)
            sc = po.Scenario.from_dict({"domain": {"n": n}, "observer": {"N": N, "N0": N // 2}})
            rng = np.random.default_rng(0)
            z = belief_after_some_steps(sc, rng)
            x = sc.reference(3 * sc.dt)
            t = 3 * sc.dt
            y = sc.reference(4 * sc.dt)
            pred = predict(z, sc)
            zs = update(z, pred, y, sc)
            sc_force = sc.with_(observer={"N0": N})  # resampling always triggered
            arrays = (z.x, z.r, z.t, z.xhat, z.P, z.logw)

            dst = [np.empty_like(a) for a in arrays]

            def copy(arrays=arrays):
                # the baseline of the targets: fresh arrays, as every operation here returns
                return [a.copy() for a in arrays]

            def copy_into(arrays=arrays, dst=dst):
                # for comparison: into buffers allocated once, the memory traffic alone
                # (fresh arrays also pay the kernel's zeroing of new pages when the allocator
                # gave memory back, about 2 ms per 32 MB here)
                for a, b in zip(arrays, dst, strict=True):
                    np.copyto(b, a)

            def step_pcu(z=z, sc=sc, x=x, t=t, y=y):
                p = predict(z, sc)
                certificates(z, p, sc, x=x, t=t)
                update(z, p, y, sc)

            timings, ratios = interleaved_medians(
                {
                    "copy": copy,
                    "copy into buffers": copy_into,
                    "predict": lambda z=z, sc=sc: predict(z, sc),
                    "update": lambda z=z, pred=pred, y=y, sc=sc: update(z, pred, y, sc),
                    "certificates": lambda z=z, pred=pred, sc=sc, x=x, t=t: certificates(
                        z, pred, sc, x=x, t=t
                    ),
                    "chebyshev_center": lambda a=pred.a: chebyshev_center(a),
                    "predict + update + certificates": step_pcu,
                },
                repeats,
            )
            # resampling (large fresh arrays, sorting) is timed on its own: inside the
            # interleaved round it evicts the others' data from the cache
            tr, rr = interleaved_medians(
                {
                    "copy": copy,
                    "resample (forced)": lambda zs=zs, sc=sc_force, y=y: resample(
                        zs, sc, np.random.default_rng(1), y=y
                    ),
                },
                repeats,
            )
            timings["resample (forced)"] = tr["resample (forced)"]
            ratios["resample (forced)"] = rr["resample (forced)"]
            for name, sec in timings.items():
                rows.append(
                    {
                        "n": n,
                        "N": N,
                        "operation": name,
                        "median_ms": 1e3 * sec,
                        "ratio_to_copy": ratios[name],
                    }
                )
                print(
                    f"n={n} N={N:>8} {name:<34} {1e3 * sec:9.3f} ms "
                    f"{ratios[name]:7.1f}x copy",
                    flush=True,
                )
    return rows


def report(rows: list[dict], quick: bool) -> str:
    ops = list(dict.fromkeys(r["operation"] for r in rows))
    cells = sorted({(r["n"], r["N"]) for r in rows})
    head = "| operation | " + " | ".join(f"n={n}, N={N:.0e}" for n, N in cells) + " |"
    lines = [
        "# Observer and certificate timings",
        "",
        describe_machine(),
        f"Fused numba kernels: {'on' if _kernels.enabled() else 'off'}. "
        f"{'Quick run. ' if quick else ''}{ALLOC_NOTE} Medians, every operation of a cell "
        "timed in turn "
        "within each repeat; each cell is `ms (median over repeats of the ratio to the numpy "
        "copy of the belief arrays timed in the same repeat)`.",
        "",
        head,
        "|" + "---|" * (len(cells) + 1),
    ]
    for op in ops:
        vals = []
        for n, N in cells:
            r = next(r for r in rows if r["operation"] == op and (r["n"], r["N"]) == (n, N))
            vals.append(f"{r['median_ms']:.3g} ms ({r['ratio_to_copy']:.1f}×)")
        lines.append(f"| {op} | " + " | ".join(vals) + " |")
    def cell(op, n, N):
        return next(
            (r for r in rows if r["operation"] == op and (r["n"], r["N"]) == (n, N)), None
        )

    verdicts = []
    for n, N in cells:
        r = cell("predict + update + certificates", n, N)
        if N >= 10**5 and r is not None:
            ok = "met" if r["ratio_to_copy"] <= 8 else "**missed**"
            ci = cell("copy into buffers", n, N)
            extra = f", {r['median_ms'] / ci['median_ms']:.1f}× the copy into buffers" if ci else ""
            verdicts.append(f"n = {n}, N = {N:.0e}: {r['ratio_to_copy']:.1f}× ({ok}{extra})")
        c = cell("chebyshev_center", n, N)
        if N == 10**5 and c is not None:
            ok = "met" if c["median_ms"] <= 3 else "**missed**"
            verdicts.append(f"Chebyshev centre n = {n}, N = 1e5: {c['median_ms']:.2f} ms ({ok})")
    lines += [
        "",
        "Targets: predict + update + certificates within 8× of the copy at N = 1e5 "
        "and 1e6; Chebyshev centre ≤ 3 ms at N = 1e5. This run: " + "; ".join(verdicts) + ".",
        "",
        "The copy is the memory floor: one pass over 11 (n = 2) or 19 (n = 3) doubles per "
        "particle; at N = 1e5 the belief (9–15 MB) is served from the cache, at 1e6 from memory. "
        "predict and update are each one fused numba pass (`pcbfopt._compiled.observer`; "
        "predict does not write P⁻ = sP + eI, only its scale s: update forms P⁻_j in "
        "registers; with the "
        "default diagonal Δ, update computes P♯ = KΔ); the certificates one fused pass over memory "
        "(`pcbfopt._compiled.cloud`: chunks of 4096 particles; "
        "chunk 0 swept for its maxima and then its sums, every other chunk summed in one sweep "
        "at chunk 0's maxima, with a light loop for ℓ(ȳ)'s max/min that also stores "
        "log w + ℓ(y0), from which z♯'s weights are one exponential each, and one for the "
        "curvature norms; for n = 3 each chunk's a, M, x copied into structure-of-arrays "
        "buffers first), the Chebyshev geometry (core-set MEB in one numba call: one pass for "
        "the extreme points, which also checks the cloud is finite; Welzl on the core; one pass "
        "over all points for the farthest point of each of the 2n half-spaces, which keeps "
        "their distances; the later rounds and the diameter's double-normal pass over the few "
        "per cent of points that a nested-ball lemma and the triangle inequality leave) and, "
        "when the nominal update triggers resampling, Lemma 2's copies (one partition, one "
        "kernel for the counts and A_ν over the copies only). The loops are vectorised by LLVM: "
        "exp/log in plain arithmetic "
        "(`pcbfopt._compiled.vmath`, ≈ 1 ns each against libm's 6.6 ns), maxima on integer "
        "order keys of the doubles (`_vmath.fkey`: LLVM vectorises an integer max "
        "reduction, not a float "
        "one), 2×2/3×3 algebra in registers (`pcbfopt._compiled.tiny`), flat arrays so that "
        "strides are compile-time constants, every chunk loop over views from index 0. "
        "What is left: per "
        "particle the pass evaluates 6 exponentials (the kernel families as products) and "
        "three quadratic forms, Lemma 2 (when resampling triggers) one exponential a particle "
        "and four a copy; predict and update run near the memory traffic of their arrays "
        "(their loops store strided matrices, which keeps them scalar). In this interleaved "
        "loop every cell's other columns evict the belief from the cache between repeats. "
        "Threads (prange over chunks, from `pcbfopt._compiled.observer.PARALLEL_MIN_N` "
        "particles) gain little on this 2-vCPU VM (a trivially parallel loop runs 1.25× "
        "faster on 2 threads).",
        "",
        "Regenerate: `python benchmarks/bench_observer.py` (or `pcbfopt bench run --suite "
        "observer`).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    global ALLOC_NOTE
    ALLOC_NOTE = steady_allocator()
    rows = run(args.quick)
    out = Path(args.out)
    with open(out / "observer_results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "observer_report.md").write_text(report(rows, args.quick))
    print(f"wrote {out / 'observer_report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
