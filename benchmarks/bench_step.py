"""The whole control step against N = 1e3 … 1e6, with b♯ apart and in the certificates' pass.

What a user waits for at each step of the default scenario (n = 2, privacy "linearised"):
``solve_step(z, pred, sc, x, t, solver=StepQP(sc, "daqp"))`` (the per-step fast path) and
``solve_step(z, pred, sc, x, t, backend="daqp")``, from (z, pred), beside ``certificates()``
alone and the phases of the step (predict, update, certificates, b♯ and its gradient, build,
solve), with this machine's memory-bandwidth floor measured in the same run: one read (``sum``)
and one copy of the arrays the step reads (log w, θ = (x, r, t), a, M, c), bytes / time.

*b♯ apart*: ``certificates(..., sharp=False)`` (the pass without the gradient) and the
builder's own ``barrier_sharp`` and ``barrier_sharp_gradient`` at y0 (the builder takes them
whenever the certificates carry no b♯ at its y0). *b♯ in the pass*: ``certificates()`` with the
scenario's default ``sharp`` (the same pass also gives b♯(y0) and ∇b♯(y0)), which the builder
reads.

Every column of an N is timed in turn within each repeat (a slow spell of the machine hits all
of them), medians over repeats, ratios paired per repeat. Writes ``step_report.md``,
``step_results.csv`` and ``step_results.png`` into ``benchmarks/results/``.

Run: ``python benchmarks/bench_step.py [--quick]``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_observer import belief_after_some_steps, steady_allocator  # noqa: E402

import pcbfopt as po  # noqa: E402
from pcbfopt.bench.machine import describe_machine  # noqa: E402
from pcbfopt.observer.filter import predict, update  # noqa: E402
from pcbfopt.pcbf import fused  # noqa: E402
from pcbfopt.pcbf.sharp import barrier_sharp, barrier_sharp_gradient  # noqa: E402
from pcbfopt.pcbf.step import certificates  # noqa: E402
from pcbfopt.program.builder import program_from_data, step_data  # noqa: E402
from pcbfopt.program.fast_path import StepQP  # noqa: E402
from pcbfopt.program.solve import solve_data, solve_step  # noqa: E402

HERE = Path(__file__).resolve().parent
SIZES = (10**3, 10**4, 10**5, 10**6)
TARGET = 2.0  # the target: solve_step from (z, pred) ≤ 2× certificates() alone
OBJECTIVES = ("track", "privacy")  # the default, and the objective that maximises b♯


#: the ratio columns of the step in the pass over certificates(sharp=True)
_QP_SHARP = "solve_step StepQP (in pass) / certificates, sharp"
_DAQP_SHARP = "solve_step daqp (in pass) / certificates, sharp"

def _arrays(z, pred) -> list[np.ndarray]:
    """The arrays the step reads from (z, pred): log w, θ = (x, r, t), a, M, c."""
    return [z.logw, z.x, z.r, z.t, pred.a, pred.M, pred.c]


def interleaved(fns: dict, repeats: int) -> dict:
    """Seconds of each function per repeat, all timed in turn within each repeat (one warm-up
    round first)."""
    for f in fns.values():
        f()
    ts: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return {k: np.asarray(v) for k, v in ts.items()}


def cell(N: int, repeats: int, objective: str) -> dict:
    sc = po.Scenario.from_dict({"observer": {"N": N}, "privacy": {"objective": objective}})
    assert sc.privacy.privacy == "linearised"
    rng = np.random.default_rng(0)
    z = belief_after_some_steps(sc, rng)
    t = 3 * sc.dt
    x = sc.reference(t)
    y = sc.reference(t + sc.dt) + 0.05 * rng.standard_normal(sc.n)
    pred = predict(z, sc)
    qp = StepQP(sc, "daqp")
    c_old = certificates(z, pred, sc, x, t, sharp=False)
    c_new = certificates(z, pred, sc, x, t)
    assert c_new.grad_b_sharp is not None and c_old.grad_b_sharp is None
    y0 = np.asarray(c_old.y0)
    kind = c_old.bound
    d = step_data(z, pred, sc, x, t, certs=c_new)
    arrs = _arrays(z, pred)
    nbytes = sum(a.nbytes for a in arrs)
    dst = [np.empty_like(a) for a in arrs]

    # the u of both paths agree (tested in tests/test_fused_step.py; checked here too)
    u_old = solve_step(z, pred, sc, x, t, certs=c_old, solver=qp).u
    u_new = solve_step(z, pred, sc, x, t, solver=qp).u
    du = None if u_old is None or u_new is None else float(np.abs(u_old - u_new).max())

    fns = {
        "read (sum)": lambda: [float(a.sum()) for a in arrs],
        "copy": lambda: [np.copyto(b, a) for a, b in zip(arrs, dst, strict=True)],
        "predict": lambda: predict(z, sc),
        "update": lambda: update(z, pred, y, sc),
        "certificates": lambda: certificates(z, pred, sc, x, t, sharp=False),
        "certificates, sharp": lambda: certificates(z, pred, sc, x, t, sharp=True),
        "b♯ + ∇b♯ (apart)": lambda: (barrier_sharp(z, pred, y0, sc, kind=kind),
                                      barrier_sharp_gradient(z, pred, y0, sc, kind=kind)),
        "build": lambda: step_data(z, pred, sc, x, t, certs=c_new),
        "solve (StepQP)": lambda: qp.solve(d),
        "solve (daqp)": lambda: solve_data(d, "daqp"),
        "program_from_data": lambda: program_from_data(d),
        "solve_step StepQP (apart)": lambda: solve_step(
            z, pred, sc, x, t, certs=certificates(z, pred, sc, x, t, sharp=False), solver=qp),
        "solve_step StepQP (in pass)": lambda: solve_step(z, pred, sc, x, t, solver=qp),
        "solve_step daqp (apart)": lambda: solve_step(
            z, pred, sc, x, t, solver="daqp",
            certs=certificates(z, pred, sc, x, t, sharp=False)),
        "solve_step daqp (in pass)": lambda: solve_step(z, pred, sc, x, t, solver="daqp"),
    }
    ts = interleaved(fns, repeats)
    base = ts["certificates"]
    out = {"objective": objective, "N": N, "repeats": repeats, "bytes": nbytes, "du": du,
           "resampling": bool(c_old.resampling_triggered)}
    for k, v in ts.items():
        out[k] = float(np.median(v))
        out[f"{k} / certificates"] = float(np.median(v / base))
        out[f"{k} / certificates, sharp"] = float(np.median(v / ts["certificates, sharp"]))
    out["read GB/s"] = nbytes / out["read (sum)"] / 1e9
    out["copy GB/s"] = 2 * nbytes / out["copy"] / 1e9
    return out


def run(quick: bool) -> list[dict]:
    rows = []
    sizes = SIZES[:3] if quick else SIZES
    for objective, N in ((o, N) for o in OBJECTIVES for N in sizes):
        reps = {10**3: 151, 10**4: 81, 10**5: 31, 10**6: 9}[N]
        if quick:
            reps = max(5, reps // 4)
        r = cell(N, reps, objective)
        rows.append(r)
        print(f"{objective:>7} N={N:>8}  certificates {1e3 * r['certificates']:8.3f} ms  "
              f"StepQP apart {r['solve_step StepQP (apart) / certificates']:5.2f}x  "
              f"in pass {r['solve_step StepQP (in pass) / certificates']:5.2f}x  "
              f"daqp apart {r['solve_step daqp (apart) / certificates']:5.2f}x  "
              f"in pass {r['solve_step daqp (in pass) / certificates']:5.2f}x  "
              f"floor (read) {1e3 * r['read (sum)']:.3f} ms", flush=True)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = rows
    rows = [r for r in every if r["objective"] == "track"]
    Ns = np.array([r["N"] for r in rows], dtype=float)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 6.2))
    styles = {
        "predict": ("C0", "-"), "update": ("C1", "-"), "certificates": ("C2", "-"),
        "b♯ + ∇b♯ (apart)": ("C3", ":"), "build": ("C4", "-"), "solve (StepQP)": ("C5", "-"),
        "solve_step StepQP (apart)": ("k", ":"), "solve_step StepQP (in pass)": ("k", "-"),
    }
    for k, (col, ls) in styles.items():
        ax.loglog(Ns, [1e3 * r[k] for r in rows], ls, color=col, marker="o", ms=3, label=k)
    extra = [(r["certificates, sharp / certificates"] - 1.0) * r["certificates"] for r in rows]
    ax.loglog(Ns, [1e3 * e if e > 0 else np.nan for e in extra],
              "-", color="C3", marker="o", ms=3, label="b♯ + ∇b♯ (in the pass)")
    ax.fill_between(Ns, 1e-3, [1e3 * r["read (sum)"] for r in rows], color="0.85",
                    label="memory floor: one read of the step's arrays")
    ax.loglog(Ns, [1e3 * r["copy"] for r in rows], "--", color="0.5",
              label="one copy of the step's arrays")
    ax.set_xlabel("particles N")
    ax.set_ylabel("ms (median)")
    ax.set_ylim(bottom=1e-3)
    ax.set_title("the step's phases (default scenario, n = 2)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.13), ncol=2)
    for obj, mk in zip(OBJECTIVES, ("o", "s"), strict=True):
        rs = [r for r in every if r["objective"] == obj]
        Nb = [r["N"] for r in rs]
        for k, col in (("solve_step StepQP", "k"), ("solve_step daqp", "C0")):
            bx.semilogx(Nb, [r[f"{k} (apart) / certificates"] for r in rs], ":", color=col,
                        marker=mk, label=f"{k}, b♯ apart, {obj}")
            bx.semilogx(Nb, [r[f"{k} (in pass) / certificates"] for r in rs], "-", color=col,
                        marker=mk, label=f"{k}, b♯ in the pass, {obj}")
    bx.axhline(TARGET, color="r", lw=0.8, label="target 2×")
    bx.axhline(1.0, color="0.6", lw=0.5)
    bx.set_xlabel("particles N")
    bx.set_ylabel("× certificates() alone (paired median)")
    bx.set_title("solve_step from (z, pred) over certificates()")
    bx.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.13), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(every: list[dict], quick: bool, alloc: str) -> str:
    by = {o: [r for r in every if r["objective"] == o] for o in OBJECTIVES}
    rows = by["track"]
    Ns = [r["N"] for r in rows]
    head = "| | " + " | ".join(f"N = {N:.0e}" for N in Ns) + " |"
    sep = "|---|" + "---|" * len(Ns)

    def line(name, fmt, rs=None):
        return f"| {name} | " + " | ".join(fmt(r) for r in (rows if rs is None else rs)) + " |"

    def ms(k):
        return lambda r: f"{1e3 * r[k]:.3g} ms"

    lines = [
        "# The control step: solve_step against certificates()",
        "",
        describe_machine("daqp"),
        f"Fused numba kernels: {'on' if fused.cloud_kernels() is not None else 'off'}. "
        f"{'Quick run. ' if quick else ''}{alloc} Default scenario (n = 2, privacy "
        "\"linearised\", bound \"sound\"; objective \"track\", the default, and "
        "\"privacy\"), a belief after three observer steps; every column of an N timed in turn "
        "within each repeat (repeats: "
        + ", ".join(f"{r['repeats']} at {r['N']:.0e}" for r in rows)
        + "), medians; ratios are medians of the per-repeat ratios.",
        "",
        "## solve_step from (z, pred) over certificates() alone",
        "",
        "*certificates()* is `certificates(z, pred, sc, x, t, sharp=False)`: the pass without "
        "b♯. *b♯ apart*: the builder's own `barrier_sharp` and `barrier_sharp_gradient` (the "
        "path taken when the certificates carry no b♯ at the step's y0). *b♯ in the pass*: the "
        "default `certificates()`, whose pass also gives b♯(y0) and ∇b♯(y0).",
    ]
    worst: dict = {}
    for obj, rs in by.items():
        lines += [
            "", f"### objective \"{obj}\"", "", head, sep,
            line("certificates()", ms("certificates"), rs),
            line("certificates(sharp=True)", lambda r: f"{1e3 * r['certificates, sharp']:.3g} "
                 f"ms ({r['certificates, sharp / certificates']:.2f}×)", rs),
        ]
        for k in ("solve_step StepQP", "solve_step daqp"):
            for when in ("apart", "in pass"):
                key = f"{k} ({when})"
                lines.append(line(f"{k}, {when}", lambda r, key=key: f"{1e3 * r[key]:.3g} ms "
                                  f"(**{r[key + ' / certificates']:.2f}×**)", rs))
        lines.append(line("the same, in pass, over certificates(sharp=True)",
                          lambda r: f"{r[_QP_SHARP]:.2f}× / {r[_DAQP_SHARP]:.2f}×", rs))
        lines.append(line("max |u (in pass) − u (apart)|",
                          lambda r: "—" if r["du"] is None else f"{r['du']:.1e}", rs))
        lines.append(line("resampling triggered at z♯(y0)",
                          lambda r: "yes" if r["resampling"] else "no", rs))
        for k in ("solve_step StepQP", "solve_step daqp"):
            worst[(obj, k)] = max(r[f"{k} (in pass) / certificates"] for r in rs)
    verdict = "met" if max(worst.values()) <= TARGET else "**missed**"
    lines += [
        "",
        f"Target: at most {TARGET:g}× certificates() at every N from 1e3 to 1e6: "
        f"{verdict} (worst: " + ", ".join(f"{k.split()[-1]} {o} {v:.2f}×"
                                           for (o, k), v in worst.items()) + ").",
        "",
        "## The phases of the step (objective \"track\")",
        "",
        "b♯ + ∇b♯ *in the pass* is what certificates(sharp=True) takes over certificates(), the "
        "median of the per-repeat ratios (within this machine's noise it can read below 0); "
        "build is `step_data` from the certificates; solve (StepQP) is `StepQP.solve` on that "
        "StepData (right-hand sides, DAQP, the verdict), solve (daqp) the normal path "
        "(`program_from_data` and the registry's daqp). The memory floor is one read (`sum`) "
        "of the arrays the step reads from (z, pred) — log w, θ = (x, r, t), a, M, c: "
        "12 doubles a particle for n = 2 — measured in the same run; the copy reads and "
        "writes them.",
        "",
        head, sep,
        line("bytes read (log w, θ, a, M, c)", lambda r: f"{r['bytes'] / 1e6:.3g} MB"),
        line("memory floor: one read", lambda r: f"{1e3 * r['read (sum)']:.3g} ms "
             f"({r['read GB/s']:.1f} GB/s)"),
        line("one copy", lambda r: f"{1e3 * r['copy']:.3g} ms ({r['copy GB/s']:.1f} GB/s)"),
        line("predict", ms("predict")),
        line("update", ms("update")),
        line("certificates()", ms("certificates")),
        line("b♯ + ∇b♯, apart (barrier_sharp*)", ms("b♯ + ∇b♯ (apart)")),
        line("b♯ + ∇b♯, in the pass (paired, % of certificates())",
             lambda r: f"{100 * (r['certificates, sharp / certificates'] - 1):+.0f} %"),
        line("build (step_data from certs)", ms("build")),
        line("program_from_data", ms("program_from_data")),
        line("solve (StepQP)", ms("solve (StepQP)")),
        line("solve (daqp, normal path)", ms("solve (daqp)")),
        line("solve_step StepQP in pass / floor",
             lambda r: f"{r['solve_step StepQP (in pass)'] / r['read (sum)']:.1f}×"),
        line("certificates() / floor",
             lambda r: f"{r['certificates'] / r['read (sum)']:.1f}×"),
        "",
        "![step latency](step_results.png)",
        "",
        "Regenerate: `python benchmarks/bench_step.py`.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    alloc = steady_allocator()
    rows = run(args.quick)
    out = Path(args.out)
    with open(out / "step_results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / "step_results.png")
    (out / "step_report.md").write_text(report(rows, args.quick, alloc))
    print(f"wrote {out / 'step_report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
