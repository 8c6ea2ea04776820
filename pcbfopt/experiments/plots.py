"""Figures of closed-loop runs and Monte-Carlo checks (PNG, matplotlib Agg, imported lazily).

Presentation only: every number drawn comes from a
:class:`~pcbfopt.experiments.simulate.SimulationResult`
log or a :class:`~pcbfopt.experiments.montecarlo.MCResult`.

- :func:`plot_trajectories` — the agent's path x_k, the reference x_{q,θ*}(t) with the envelope
  tube ‖x − x_q(t)‖ ≤ ϱ(t), the goal ball x* + r*𝔹, and the observer's particle goals x(θ_j) at
  a few times (marker area ∝ weight);
- :func:`plot_leakage` — H(z_k) (exact, Monte Carlo) and the bound H_lower(z_k) over time, per
  controller, one panel per observer (median over seeds, interquartile band);
- :func:`plot_goal_error` — the observer's goal-estimate error ‖x̂ − x*‖ over time;
- :func:`plot_neff` — N_eff and N_eff over distinct θ over time (the freeze diagnostic);
- :func:`plot_mc` — Monte-Carlo probabilities with Clopper–Pearson bounds vs the claimed ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pcbfopt.experiments.montecarlo import MCResult
    from pcbfopt.experiments.simulate import SimulationResult

__all__ = [
    "plot_trajectories",
    "plot_leakage",
    "plot_goal_error",
    "plot_neff",
    "plot_mc",
    "figure_is_image",
    "COLORS",
]

DPI = 120
COLORS = {
    "compliant": "#1f77b4",
    "track": "#2ca02c",
    "program": "#d62728",
    "privacy": "#d62728",
    "obfuscate": "#9467bd",
    "verified": "#ff7f0e",
}
_FALLBACK = ["#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]


def _figure(w: float, h: float, ncols: int = 1, nrows: int = 1, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _save(fig, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=DPI)
    return p


def _color(label: str, i: int) -> str:
    for key, c in COLORS.items():
        if label.startswith(key):
            return c
    return _FALLBACK[i % len(_FALLBACK)]


def _band(ax, t: np.ndarray, Y: np.ndarray, color: str, label: str, style: str = "-", **kw):
    """Median line and interquartile band of rows Y (seeds × time), ignoring NaN."""
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(Y, axis=0)
            lo = np.nanpercentile(Y, 25, axis=0)
            hi = np.nanpercentile(Y, 75, axis=0)
    m = np.isfinite(med)
    ax.plot(t[m], med[m], style, color=color, label=label, **kw)
    if Y.shape[0] > 1:
        ax.fill_between(t[m], lo[m], hi[m], color=color, alpha=0.15, linewidth=0)


def _stack(results: Sequence[SimulationResult], col: str) -> tuple[np.ndarray, np.ndarray]:
    L = min(len(r.log["t"]) for r in results)
    t = results[0].log["t"][:L]
    return t, np.vstack([r.log[col][:L] for r in results])


# --------------------------------------------------------------------------- trajectories
def plot_trajectories(
    results: Mapping[str, SimulationResult],
    path: str | Path,
    *,
    title: str | None = None,
    max_particles: int = 400,
) -> Path:
    """One panel per run: path, reference and envelope tube, goal ball, particle clouds.

    ``results`` maps a label (e.g. the controller) to one run (2-D scenarios; a 3-D run is drawn
    in its first two coordinates). Particle clouds are the run's ``snapshots``.
    """
    from matplotlib.patches import Circle

    labels = list(results)
    fig, axes = _figure(4.2 * len(labels), 4.4, ncols=len(labels))
    cmap_times = ["#fdae61", "#f46d43", "#a50026", "#4d004b"]
    for i, lab in enumerate(labels):
        r = results[lab]
        ax = axes[0, i]
        sc = r.scenario
        t = r.log["t"]
        x = r.vector("x")
        xref = r.vector("xref")
        rho = r.log["rho"]
        # envelope tube: discs of radius ϱ(t_k) around x_q(t_k)
        for k in range(0, len(t), 2):
            ax.add_patch(
                Circle(tuple(xref[k, :2]), rho[k], facecolor="#9ecae1", edgecolor="none",
                       alpha=0.12)
            )
        ax.plot(xref[:, 0], xref[:, 1], "--", color="#3182bd", lw=1, label=r"$x_{q,\theta^*}(t)$")
        ax.add_patch(
            Circle(tuple(sc.task.x[:2]), sc.task.r, facecolor="none", edgecolor="k", lw=1.5,
                   label=r"goal ball $x^*+r^*\mathbb{B}$")
        )
        for j, (ts, z) in enumerate(r.snapshots):
            # identical goals (clones after resampling) merged, their weights summed
            pts, first, inv = np.unique(
                z.x[:, :2], axis=0, return_index=True, return_inverse=True
            )
            W = np.bincount(inv.ravel(), weights=z.w)
            # heaviest first; equal weights in particle order (not in unique's sorted order)
            idx = np.lexsort((first, -W))[:max_particles]
            size = 3.0 + 150.0 * np.sqrt(W[idx])  # area grows with √(summed weight)
            ax.scatter(pts[idx, 0], pts[idx, 1], s=size, color=cmap_times[j % 4], alpha=0.45,
                       linewidths=0, label=rf"$x(\theta_j)$ at $t={ts:g}$")
        ax.plot(x[:, 0], x[:, 1], "-", color=_color(lab, i), lw=2, label=r"agent $x_k$")
        ax.plot(*x[0, :2], "o", color="k", ms=4)
        ge = r.vector("goal_est")
        ax.plot(ge[:, 0], ge[:, 1], ":", color="#636363", lw=1.2,
                label=r"observer's estimate $\hat{x}$")
        s = r.summary
        tti = s["time_to_inference"]
        ax.set_title(
            f"{lab}\nfinal KL {s['exact_kl_end']:.1f}, "
            f"inferred at {'—' if tti is None else f'{tti:.1f} s'}"
            + (", froze" if s["froze"] else ""),
            fontsize=9,
        )
        R = sc.domain.R
        ax.add_patch(Circle((0, 0), R, facecolor="none", edgecolor="#bdbdbd", lw=0.8, ls=":"))
        ax.set_xlim(-R * 1.02, R * 1.02)
        ax.set_ylim(-R * 1.02, R * 1.02)
        ax.set_aspect("equal")
        ax.set_xlabel(r"$x_1$")
        ax.set_ylabel(r"$x_2$")
    handles, labs = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labs, loc="outside lower center", ncol=min(5, len(labs)), fontsize=7,
               markerscale=1.0, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


# --------------------------------------------------------------------------- time series
def _panels(
    groups: Mapping[str, Mapping[str, Sequence[SimulationResult]]],
    path: str | Path,
    draw,
    ylabel: str,
    *,
    logy: bool = False,
    title: str | None = None,
) -> Path:
    obs = list(groups)
    fig, axes = _figure(5.0 * len(obs), 3.6, ncols=len(obs), sharey=True)
    for i, o in enumerate(obs):
        ax = axes[0, i]
        for j, (lab, runs) in enumerate(groups[o].items()):
            draw(ax, lab, runs, _color(lab, j))
        ax.set_title(f"observer: {o}", fontsize=10)
        ax.set_xlabel(r"$t$ [s]")
        if logy:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        tstar = next(iter(groups[o].values()))[0].scenario.task.t
        ax.axvline(tstar, color="k", lw=0.8, ls=":")
    axes[0, 0].set_ylabel(ylabel)
    axes[0, -1].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def plot_leakage(
    groups: Mapping[str, Mapping[str, Sequence[SimulationResult]]],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """Leakage over time: exact H(z_k) (markers, Monte Carlo) and H_lower(z_k) (thin line).

    ``groups[observer][label]`` is a list of runs (seeds); median and interquartile band.
    """

    def draw(ax, lab, runs, c):
        t, H = _stack(runs, "exact_kl")
        m = np.any(np.isfinite(H), axis=0)
        _band(ax, t[m], H[:, m], c, f"{lab}: $H(z_k)$ (exact)", "-o", ms=2.5)
        t, L = _stack(runs, "H_lower")
        _band(ax, t, L, c, rf"{lab}: $H_{{lower}}(z_k)$", "--", lw=0.9)

    return _panels(groups, path, draw, r"leakage [nats]", logy=False, title=title)


def plot_goal_error(
    groups: Mapping[str, Mapping[str, Sequence[SimulationResult]]],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """The observer's goal-estimate error ‖x̂_k − x*‖ over time (median, IQR over seeds)."""

    def draw(ax, lab, runs, c):
        t, E = _stack(runs, "goal_err")
        _band(ax, t, E, c, lab)
        ax.axhline(runs[0].summary["tol_x"], color="#636363", lw=0.8, ls="--")

    return _panels(groups, path, draw, r"$\|\hat{x}_k - x^*\|$", logy=True, title=title)


def plot_neff(
    groups: Mapping[str, Mapping[str, Sequence[SimulationResult]]],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """N_eff(z♯_k) (thin) and N_eff over distinct θ (thick) over time, log scale."""

    def draw(ax, lab, runs, c):
        t, Ne = _stack(runs, "neff")
        _band(ax, t, Ne, c, rf"{lab}: $N_{{\mathrm{{eff}}}}$", ":", lw=0.8)
        t, Nd = _stack(runs, "neff_distinct")
        _band(ax, t, Nd, c, rf"{lab}: $N_{{\mathrm{{eff}}}}$ over distinct $\theta$", "-", lw=1.6)

    return _panels(groups, path, draw, "effective sample size", logy=True, title=title)


# --------------------------------------------------------------------------- Monte Carlo
def plot_mc(mc: MCResult, path: str | Path, *, title: str | None = None) -> Path:
    """Estimated probabilities (dot) with their one-sided 95 % Clopper–Pearson bound (bar) and
    the claimed probability (black tick), one row per (controller, mode, claim)."""
    est = [e for e in mc.estimates if e.trials]
    fig, axes = _figure(7.5, 0.32 * len(est) + 1.2)
    ax = axes[0, 0]
    ys = np.arange(len(est))[::-1]
    colors = {"holds": "#2ca02c", "fails": "#d62728", "inconclusive": "#ff7f0e"}
    for y, e in zip(ys, est, strict=True):
        c = colors.get(e.verdict, "#7f7f7f")
        lo, hi = e.lower, e.upper
        ax.plot([lo, hi], [y, y], "-", color=c, lw=3, alpha=0.5, solid_capstyle="butt")
        ax.plot(e.p_hat, y, "o", color=c, ms=4)
        ax.plot([e.bound, e.bound], [y - 0.35, y + 0.35], "-", color="k", lw=1.5)
    ax.set_yticks(ys)
    ax.set_yticklabels([f"{e.controller} · {e.mode} · {e.name} (n={e.trials})" for e in est],
                       fontsize=7)
    ax.set_xlabel(r"probability (dot: $\hat p$; bar: 95 % Clopper–Pearson; tick: claimed)")
    lo = min(min(e.lower for e in est), min(e.bound for e in est))
    ax.set_xlim(max(0.0, lo - 0.05), 1.005)
    ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9, wrap=True)
    return _save(fig, path)


def figure_is_image(path: str | Path) -> dict[str, Any]:
    """Read back a PNG: its shape and whether it has more than one colour (for tests)."""
    from matplotlib.image import imread

    a = imread(str(path))
    flat = a.reshape(-1, a.shape[-1]) if a.ndim == 3 else a.reshape(-1, 1)
    return {"shape": a.shape, "distinct": int(np.unique(flat, axis=0).shape[0])}
