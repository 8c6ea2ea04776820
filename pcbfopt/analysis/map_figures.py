"""Figures of feasibility maps that explain themselves: colours, axes and a caption from the data.

Every figure of :class:`~pcbfopt.analysis.maps.FeasibilityMap` (``map.png``, ``program.png``)
and of the claims side by side (``claims.png``) is drawn here:

* the axes in plain words (the budget's parameter α or β, the envelope parameter), ending at
  the grid (``xlim``/``ylim`` are the first and last grid values);
* the value the scenario itself uses (its α, or its β) marked as a dashed line — the budget
  ``pcbfopt feasibility`` reports at its defaults;
* a caption computed from the map (:func:`caption`): what the colours mean, how much is
  feasible, and why the picture looks as it does — the check that fails most where the map is
  red, in words, with the numbers behind it when the map stores them ("infeasible everywhere
  because the budget (1 − α)·b(z) ≤ b(z) = 2.1 is below the least leakage change the
  certificate allows at this belief, 370").

matplotlib is imported only inside the drawing functions (Agg canvas, no display).
"""

from __future__ import annotations

import math
import textwrap
from typing import Any, Protocol

import numpy as np


class FeasibilityMap(Protocol):
    """What a figure reads of a :class:`pcbfopt.analysis.maps.FeasibilityMap` (a protocol, so
    that this module, which ``maps`` imports to draw, does not import ``maps``)."""

    @property
    def rows(self) -> np.ndarray: ...
    @property
    def row_axis(self) -> str: ...
    @property
    def axis(self) -> str: ...
    @property
    def values(self) -> np.ndarray: ...
    @property
    def verdict(self) -> np.ndarray: ...
    @property
    def program(self) -> np.ndarray: ...
    @property
    def failed(self) -> dict[str, np.ndarray]: ...
    @property
    def n_states(self) -> int: ...
    @property
    def meta(self) -> dict: ...

__all__ = ["REASON_WORDS", "caption", "colour_words", "draw_map", "edges", "map_figure",
           "row_label", "col_label"]

#: Each check that can fail, in plain words (the caption's "because …").
REASON_WORDS: dict[str, str] = {
    "envelope": "the tracking envelope is no wider than one step's disturbance",
    "privacy_radius": "the budget is below the least leakage change the certificate allows at "
                      "the step's belief (the privacy ball is empty)",
    "balls_disjoint": "the privacy ball and the tracking-envelope ball do not meet",
    "Delta_r_uncertified": "resampling would happen and its effect on leakage has no bound",
    "barrier_below_beta": "the barrier b(z) is below β (the step starts outside the safe set "
                          "for this β)",
    "beta_too_small": "β is not above the least barrier drop the bounds allow",
    "mu_interval_empty": "no interpolation weight μ meets both the privacy and the tracking "
                         "bound",
    "linearised_halfspace": "the linearised privacy constraint excludes the whole tracking "
                            "envelope",
    "tight_radius": "no certified privacy ball exists at this level",
    "tight_balls_disjoint": "the certified privacy ball and the tracking-envelope ball do "
                            "not meet",
    "segment_empty": "no point of the interpolation segment meets every constraint",
    "input_box": "the input bound u_max leaves no admissible input",
    "sampled_verified": "the sampled answer did not pass its statistical check",
    "not_verified": "the sampled answer did not pass its statistical check",
    "sampled_infeasible": "the sampled program has no solution",
}

#: Checks that are conditions of the guarantee, not constraints of the program.
_GUARANTEE_ONLY = ("barrier_below_beta", "beta_too_small")

_COL_LABELS = {
    "rho": "tracking-envelope radius ϱ at the next step",
    "rho0": "envelope radius at the start, ϱ₀",
    "exponent": "envelope growth exponent p",
}


def row_label(row_axis: str) -> str:
    """The rows' axis label: the budget's parameter in words."""
    if row_axis == "alpha":
        return "α  (each step may lose (1 − α)·b(z) of the barrier)"
    return "β  (each step may lose β of the barrier)"


def col_label(axis: str) -> str:
    """The columns' axis label."""
    return _COL_LABELS[axis]


def colour_words(fmap: FeasibilityMap) -> str:
    """What the colours mean."""
    if fmap.n_states > 1:
        return (f"Colour: share of the run's {fmap.n_states} steps that are feasible "
                "(green all, red none).")
    return "Green: feasible; red: infeasible."


def _sym(row_axis: str) -> str:
    return "α" if row_axis == "alpha" else "β"


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def _because(fmap: FeasibilityMap, reason: str) -> str:
    """The reason in words, with the numbers behind it when the map's meta has them."""
    m = fmap.meta
    one = fmap.n_states == 1
    if reason == "privacy_radius" and not one:
        k, bm, lm = m.get("steps_b_below_least"), _num(m.get("b_median")), _num(
            m.get("least_budget_median"))
        if isinstance(k, int) and bm is not None and lm is not None:
            return (f"{REASON_WORDS[reason]}; at {k} of the {fmap.n_states} steps even the "
                    "whole barrier b(z) is below that least change (medians over the steps: "
                    f"b(z) = {bm:.3g}, least change {lm:.3g})")
    if reason == "privacy_radius" and one:
        least = _num(m.get("least_budget_min"))
        bmax = _num(m.get("b_max"))
        if least is not None:
            where = "at this belief"
            if fmap.row_axis == "alpha" and bmax is not None:
                return (f"the budget (1 − α)·b(z) ≤ b(z) = {bmax:.3g}"
                        + ("" if one else " (the largest over the steps)")
                        + f" is below {least:.3g}, the least leakage change the certificate "
                        f"allows {where}: the privacy ball is empty")
            if m.get("budget") == "beta":
                return (f"every budget β on the grid (≤ {float(fmap.rows.max()):.3g}) is below "
                        f"{least:.3g}, the least leakage change the certificate allows {where}: "
                        "the privacy ball is empty")
    if reason == "envelope":
        dd = _num(m.get("dbar_dt"))
        if dd is not None:
            return f"{REASON_WORDS['envelope']}, ϱ ≤ d̄Δt = {dd:.3g}"
    if reason == "barrier_below_beta":
        bmax = _num(m.get("b_max"))
        if bmax is not None:
            return f"{REASON_WORDS[reason]}; b(z) ≤ {bmax:.3g}"
    return REASON_WORDS.get(reason, reason)


def _trend(V: np.ndarray, fmap: FeasibilityMap) -> str:
    """Which way feasibility grows on the grid, in words ("" when it does not)."""
    out = []
    B, R = V.shape
    if B > 1:
        k = max(1, B // 3)
        lo, hi = float(V[:k].mean()), float(V[-k:].mean())
        s = _sym(fmap.row_axis)
        if abs(hi - lo) > 0.05:
            bigger = hi > lo
            what = (("a larger α (a smaller budget)" if bigger else
                     "a smaller α (a larger budget)") if fmap.row_axis == "alpha" else
                    ("a larger β" if bigger else "a smaller β"))
            out.append(f"more is feasible with {what}" if s else "")
    if R > 1:
        k = max(1, R // 3)
        lo, hi = float(V[:, :k].mean()), float(V[:, -k:].mean())
        if abs(hi - lo) > 0.05:
            name = {"rho": "a wider envelope", "rho0": "a wider starting envelope",
                    "exponent": "a faster-growing envelope"}[fmap.axis]
            if hi < lo:
                name = {"rho": "a narrower envelope", "rho0": "a narrower starting envelope",
                        "exponent": "a slower-growing envelope"}[fmap.axis]
            out.append(f"more is feasible with {name}")
    return "; ".join(o for o in out if o)


def caption(fmap: FeasibilityMap, which: str = "verdict") -> str:
    """The caption of a map's figure, computed from its data: what the colours mean, how much is
    feasible, why (the check failing most where it is infeasible), which way it improves, and
    the result at the scenario's own α or β (the budget of ``pcbfopt feasibility``)."""
    V = np.asarray(fmap.verdict if which == "verdict" else fmap.program, dtype=np.float64)
    frac = float(V.mean())
    parts = [colour_words(fmap)]
    failed = {k: np.asarray(v, dtype=np.float64) for k, v in fmap.failed.items()
              if not (which == "program" and k in _GUARANTEE_ONLY)}
    # each check's share of the infeasible (cell, step) pairs (checks can fail together)
    denom = float((1.0 - V).sum())
    ranked = sorted(((min(1.0, float(f.sum()) / denom) if denom > 0 else 0.0, k)
                     for k, f in failed.items()), reverse=True)
    ranked = [(s, k) for s, k in ranked if s > 0]
    cells = "cells" if fmap.n_states == 1 else "cells × steps"
    if frac == 0.0:
        if ranked:
            top, k = ranked[0]
            why = _because(fmap, k)
            lead = ("Infeasible everywhere because " if top >= 0.999 else
                    f"Infeasible everywhere; mostly ({_pct(top)} of {cells}) because ")
            parts.append(lead + why + ".")
            also = [REASON_WORDS.get(k2, k2) for s2, k2 in ranked[1:3] if s2 >= 0.5]
            if also:
                parts.append("Also: " + "; ".join(also) + ".")
        else:
            parts.append("Infeasible everywhere.")
    elif frac == 1.0:
        parts.append("Feasible everywhere on this grid: no check fails.")
    else:
        parts.append(f"Feasible in {_pct(frac)} of the {cells}.")
        if ranked:
            what = "red cells" if fmap.n_states == 1 else "infeasible steps over the cells"
            reasons = [f"{_because(fmap, k)} ({_pct(s)} of the {what})" for s, k in ranked[:2]
                       if s >= 0.1 or k == ranked[0][1]]
            parts.append("Infeasible where " + "; and where ".join(reasons) + ".")
        tr = _trend(V, fmap)
        if tr:
            parts.append(tr[0].upper() + tr[1:] + ".")
    own = _num(fmap.meta.get("scenario_row"))
    if own is not None and fmap.rows.min() <= own <= fmap.rows.max():
        i = int(np.argmin(np.abs(fmap.rows - own)))
        f_own = float(V[i].mean())
        parts.append(f"Dashed: the scenario's {_sym(fmap.row_axis)} = {own:g}, the budget "
                     f"`pcbfopt feasibility` uses; feasible in {_pct(f_own)} of that column.")
    return " ".join(parts)


def _pct(f: float) -> str:
    """A share in percent that never rounds a partial share to 0 % or 100 %."""
    if 0.0 < f < 0.005:
        return "under 1%"
    if 0.995 <= f < 1.0:
        return "over 99%"
    return f"{f:.0%}"


def edges(v: np.ndarray, log: bool = False) -> np.ndarray:
    """Cell edges of a grid of centres (midpoints; geometric midpoints on a log axis), the
    outer edges at the grid's ends (a single value gets a ±5 % cell)."""
    v = np.asarray(v, dtype=np.float64)
    if v.size == 1:
        w = 0.05 * abs(float(v[0])) or 0.05
        return np.array([v[0] - w, v[0] + w])
    mid = np.sqrt(v[1:] * v[:-1]) if log else 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0]], mid, [v[-1]]])


def _log_rows(fmap: FeasibilityMap) -> bool:
    r = fmap.rows
    return bool(fmap.row_axis == "beta" and r.min() > 0 and r.max() / r.min() > 100)


def draw_map(ax: Any, fmap: FeasibilityMap, which: str = "verdict", *,
             xlim: tuple[float, float] | None = None,
             ylim: tuple[float, float] | None = None) -> Any:
    """Draw one map on ``ax``: cells, the boundary where it is mixed, the scenario's own α or β,
    axes labelled in words and ending at the grid. Returns the mesh (for a colour bar)."""
    V = np.asarray(fmap.verdict if which == "verdict" else fmap.program, dtype=np.float64).T
    log = _log_rows(fmap)
    mesh = ax.pcolormesh(edges(fmap.rows, log), edges(fmap.values), V, cmap="RdYlGn",
                         vmin=0.0, vmax=1.0, shading="flat")
    if min(V.shape) >= 3 and V.min() < 0.5 < V.max():
        ax.contour(fmap.rows, fmap.values, V, levels=[0.5], colors="k", linewidths=1.2)
    if log:
        ax.set_xscale("log")
    own = _num(fmap.meta.get("scenario_row"))
    if own is not None and fmap.rows.min() <= own <= fmap.rows.max():
        ax.axvline(own, color="0.1", linestyle="--", linewidth=1.0)
    ax.set_xlim(*(xlim or _extent(fmap.rows)))
    ax.set_ylim(*(ylim or _extent(fmap.values)))
    ax.set_xlabel(row_label(fmap.row_axis), fontsize=8)
    ax.set_ylabel(col_label(fmap.axis), fontsize=8)
    ax.tick_params(labelsize=7)
    return mesh


def _extent(v: np.ndarray) -> tuple[float, float]:
    e = edges(v)
    return (float(v.min()), float(v.max())) if v.size > 1 else (float(e[0]), float(e[-1]))


def wrap(text: str, width: int) -> str:
    """``text`` wrapped to ``width`` characters a line."""
    return "\n".join(textwrap.wrap(text, width=width))


def map_figure(fmap: FeasibilityMap, which: str = "verdict", *, title: str | None = None) -> Any:
    """The Figure of :meth:`FeasibilityMap.plot`: the map, a colour bar, a title in words and
    the caption (:func:`caption`) below, laid out by matplotlib's constrained layout."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[4.0, 0.7])
    ax = fig.add_subplot(gs[0])
    mesh = draw_map(ax, fmap, which)
    cb = fig.colorbar(mesh, ax=ax)
    cb.set_label("share of steps feasible" if fmap.n_states > 1 else "feasible (1) / not (0)",
                 fontsize=8)
    cb.ax.tick_params(labelsize=7)
    if title is None:
        title = default_title(fmap, which)
    ax.set_title(wrap(title, 80), fontsize=9)
    cap = fig.add_subplot(gs[1])
    cap.axis("off")
    cap.text(0.0, 1.0, wrap(caption(fmap, which), 105), va="top", ha="left", fontsize=7.5,
             transform=cap.transAxes)
    return fig


def default_title(fmap: FeasibilityMap, which: str) -> str:
    """A plain title: what is mapped and on what."""
    m = fmap.meta
    what = ("Where the step program and its guarantee's conditions hold" if which == "verdict"
            else "Where the step program has a solution (its constraints only)")
    on = (f"{fmap.n_states} steps of a run" if fmap.n_states > 1
          else f"one step at t = {float(m.get('t', 0.0)):.3g} s")
    return (f"{what}: privacy {m.get('privacy', '')}, {m.get('mode', '')} bounds, {on}")
