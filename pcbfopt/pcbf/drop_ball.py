"""Lemma 2's drop over a ball of observations: its worst case, and paired with b♯ per cell.

:func:`delta_r_over_ball` bounds max_{y ∈ Y} Δ_r(y) (method.md §6.3: the unconditional Δ_r that
:func:`pcbfopt.pcbf.tight.tight_ball` subtracts from the least b♯ over the ball);
:func:`paired_bound` bounds min_{y ∈ Y} [b♯(y) − Δ_r(y)] instead, pairing each cell's lower bound
of b♯ with the same cell's drop — the two worst cases seldom sit at the same y. Both share the
cells of :mod:`pcbfopt.pcbf.certify` (the same boxes, the same weight brackets).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.certify import (
    _FLUSH,
    _ROUND,
    _cell_geometry,
    _cell_prep,
    _check_ball_search,
    _children,
    _lse,
    _ratio_cap,
    _systematic_counts,
    _WeightCloud,
)
from pcbfopt.pcbf.common import _CH, RoundSizer, _check_mode, _check_zp, bound_kind
from pcbfopt.pcbf.jitter_point import fresh_tail
from pcbfopt.pcbf.lemma2 import Delta_r
from pcbfopt.pcbf.resampling import E_pi_gamma, delta_less_fp_slack
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.sharp_cells import _SharpCells

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["DeltaRBall", "PairedBound", "PairedCover", "delta_r_over_ball", "paired_bound"]


@dataclass(frozen=True)
class DeltaRBall:
    """The worst Δ_r(y) over a ball Y (method.md §6.2: the unconditional Δ_r).

    Attributes
    ----------
    value : D ≥ Δ_r(y) for every y ∈ Y (Lemma 2 at z♯(y), 0 where N_eff(z♯(y)) > N0), so
        b(z') ≥ b♯(y) − D with probability ≥ 1 − δ2 whatever y ∈ Y is observed. None: the
        resampling can trigger on Y and the scheme has no Lemma 2 (jitter), see ``reason``.
    can_trigger : some cell of Y could not exclude N_eff(z♯(y)) ≤ N0 (False: provably no
        resampling on Y, and value = 0).
    lower : the largest Δ_r(y) found at points of Y (Lemma 2 evaluated there; the bound's
        slack is value − lower).
    y_worst : the point of ``lower`` (None when no point was evaluated).
    cells, seconds, converged (value − lower ≤ tol), centre, radius, tol.
    reason : why value is None, else None.
    conditional_on_y0 : always False (the worst case over Y).
    """

    value: float | None
    can_trigger: bool
    lower: float
    y_worst: np.ndarray | None
    cells: int
    seconds: float
    converged: bool
    centre: np.ndarray
    radius: float
    tol: float
    reason: str | None = None
    conditional_on_y0: bool = False

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return {
            "value": self.value, "can_trigger": self.can_trigger, "lower": self.lower,
            "y_worst": None if self.y_worst is None else [float(v) for v in self.y_worst],
            "cells": self.cells, "seconds": self.seconds, "converged": self.converged,
            "centre": [float(v) for v in self.centre], "radius": self.radius, "tol": self.tol,
            "reason": self.reason, "conditional_on_y0": self.conditional_on_y0,
        }


#: Relative slack on the weight brackets for the observer's floating point (its weights agree
#: with the exact ones to ~1e-12 relative; the counts' own tolerance is below).
_WREL = 1e-9


def _terms_of(mode: str, resampling: str, kind: str) -> tuple[tuple[str, ...], str, int]:
    """Which Lemma 2 (lemma2._Delta_r_at's branches): the terms, how they combine ("max" of
    per-term bounds — the active term of the sound bound is one of them —, "sum", or the single
    term), the δ2 split (terms) and whether ε is the paper's constant one."""
    if mode == "paper" and resampling == "paper":
        return ("x", "r", "t"), "paper", 3
    if kind == "paper":
        return ("x", "r", "t"), "sum", 3
    if kind == "joint":
        return ("joint",), "max", 1
    return ("joint", "x", "r", "t"), "max", 1


def _lse_kernels(A: np.ndarray, LK: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(LSE_j A_kj, LSE_j (A_kj + LK_νj) for the four kernel rows ν) for A (K, N), LK (4, N):
    one exponential of A and one matrix product; the exact :func:`_lse` for the sums that fall
    below 1e-250 (whatever the product drops is then below 1e-70 of what it keeps)."""
    m = A.max(axis=1)
    E = np.exp(A - m[:, None])
    mk = LK.max(axis=1)
    S = E @ np.exp(LK - mk[:, None]).T  # (K, 4)
    with np.errstate(divide="ignore"):
        out = m[:, None] + mk[None, :] + np.log(S)
    bad = ~(S > 1e-250)
    for ch in np.flatnonzero(bad.any(axis=0)):
        rows = bad[:, ch]
        out[rows, ch] = _lse(A[rows] + LK[ch][None, :])
    return m + np.log(E.sum(axis=1)), out


class _DropPass:
    """The cells' drop bound of one search, its pass chosen once (method.md §6.3): the compiled
    kernel :func:`pcbfopt._compiled.cells.cell_delta_r` when ``nbk`` (``kernels("cells")``) is
    given, else the numpy reference :func:`_cell_delta_r_numpy` (both schemes, both tested
    equal). What the kernel needs per term (the particles in the kernel's order, f/f_max, the
    fresh particles' part, E_π γ_ν) is computed here once."""

    def __init__(self, wc: _WeightCloud, sc: Scenario, spec: tuple, d2: float, nbk) -> None:
        ob = sc.observer
        self.wc, self.sc, self.spec, self.d2 = wc, sc, spec, d2
        self.nbk = nbk
        if self.nbk is None:
            return
        terms, comb, nterms = spec
        Nfull = wc.N_belief
        F = int(round(ob.fresh * Nfull))
        chans = np.array([_CH[nu] for nu in terms], dtype=np.int64)
        lks = wc.LK[chans]  # (T, N)
        order = np.argsort(-lks, axis=1, kind="stable")
        fmax = np.take_along_axis(lks, order[:, :1], axis=1)[:, 0]
        ekf = np.exp(lks - fmax[:, None])
        rest = np.array([F * E_pi_gamma(nu, sc) + fresh_tail(F, nu, sc, d2 / nterms)
                         for nu in terms])
        with np.errstate(divide="ignore"):
            lrest = np.where(rest > 0, np.log(np.maximum(rest, 1e-300)), -np.inf)
        mk = wc.LK.max(axis=1)
        self.args = (
            wc.A, wc.M, wc.lwc, wc.dneg, wc.dpos, wc.LK,
            np.exp(wc.LK - mk[:, None]), mk, _FLUSH, chans,
            np.array([float(wc.C[nu]) for nu in terms]), order,
            np.ascontiguousarray(np.take_along_axis(ekf, order, axis=1)), ekf, fmax, lrest,
            comb == "max", float(Nfull), float(ob.N0), float(Nfull - F),
            1e-9 * max(Nfull - F, 1), math.log1p(_WREL),
            ob.resampling == "paper", comb == "paper",
            np.array([float(E_pi_gamma(nu, sc)) for nu in terms]),
            float(ob.N0 * math.sqrt(math.log(3.0 / d2) / (2.0 * ob.N0))),
            float(math.log(nterms / d2) / 2.0),
        )  # fmt: skip

    def __call__(self, lo: np.ndarray, hi: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
        """(upper bounds of Δ_r over the cells [lo, hi] ∩ B(0, R), whether each can trigger)."""
        if self.nbk is None:
            return _cell_delta_r_numpy(self.wc, lo, hi, R, self.sc, self.spec, self.d2)
        g = _cell_geometry(lo, hi, R)
        return self.nbk.cell_delta_r(g["y0"], g["vl"], g["vh"], g["r2"], *self.args)


def _cell_delta_r_numpy(wc: _WeightCloud, lo: np.ndarray, hi: np.ndarray, R: float,
                        sc: Scenario, spec: tuple, d2: float) -> tuple[np.ndarray, np.ndarray]:
    """Upper bounds of Δ_r(y) over the cells [lo, hi] ∩ B(0, R) (module docstring of
    :func:`delta_r_over_ball`), and whether each cell can trigger. Vectorised over cells and
    particles: the numpy reference of :func:`pcbfopt._compiled.cells.cell_delta_r`."""
    ob = sc.observer
    Nfull, N0 = wc.N_belief, ob.N0  # the belief's N (the observer's resample uses it)
    cp = _cell_prep(wc, lo, hi, R)
    L0, dp, dm = cp["L0"], cp["dp"], cp["dm"]
    K = L0.shape[0]
    up, dn = L0 + dp, L0 - dm
    lse_dn, lk_dn = _lse_kernels(dn, wc.LK)
    lse_up, lk_up = _lse_kernels(up, wc.LK)
    lw_hi = up - lse_dn[:, None] + math.log1p(_WREL)  # log w♯_j(y) ≤, on the cell
    lw_hi = np.minimum(lw_hi, 0.0)  # w♯ ≤ 1: also keeps exp(2 lw_hi) from overflowing
    lw_lo = dn - lse_up[:, None] - math.log1p(_WREL)  # ≥
    sw2_hi = np.exp(2.0 * lw_hi).sum(axis=1)
    sw2_lo = np.exp(2.0 * lw_lo).sum(axis=1)
    # N_eff = ⌊(1 + 1e-9)/Σw²⌋ (the observer's), bracketed by the brackets of Σw²
    neff_lo = np.floor((1.0 + 1e-9) / sw2_hi)
    neff_hi = np.floor((1.0 + 1e-9) / np.maximum(sw2_lo, 1e-300))
    can = neff_lo <= N0
    must = neff_hi <= N0
    val = np.zeros(K)
    if not np.any(can):
        return val, can
    k = np.flatnonzero(can)
    lw_hi, lw_lo, up, dn = lw_hi[k], lw_lo[k], up[k], dn[k]
    lse_up, lse_dn, lk_up, lk_dn = lse_up[k], lse_dn[k], lk_up[k], lk_dn[k]
    terms, comb, nterms = spec
    F = int(round(ob.fresh * Nfull))
    Mk = Nfull - F
    if ob.resampling == "paper":
        # w_eff(y) = Σ of the N_eff(y) ≥ k_lo largest w♯(y) ≥ Σ of the k_lo largest w_lo
        k_lo = np.maximum(neff_lo[k], 1.0).astype(np.int64)
        srt = -np.sort(-np.exp(lw_lo), axis=1)
        cs = np.cumsum(srt, axis=1)
        weff_lo = cs[np.arange(k.size), np.minimum(k_lo, wc.N) - 1]
        caps = np.minimum(_ratio_cap(Nfull * np.exp(lw_hi), weff_lo), float(Nfull))
        # only the N_eff(y) ≤ k_max = min(neff_hi, N0) largest get copies: a particle whose
        # w_hi is below the k_max-th largest w_lo is never among them
        k_max = np.clip(np.minimum(neff_hi[k], N0), 1, wc.N).astype(np.int64)
        th = srt[np.arange(k.size), k_max - 1]
        caps = np.where(np.exp(lw_hi) >= th[:, None], caps, 0.0)
        Cmax = float(min(Nfull, Mk))
        # Σ_a N_a ≥ Σ_top (N w_a/w_eff − 1) = N − N_eff(y) ≥ N − neff_hi (then truncated)
        Clo = np.minimum(np.maximum(Nfull - neff_hi[k], 0.0), Cmax)
        floors = np.zeros_like(caps)
        if Mk == Nfull:  # no truncation: a particle sure to be among the copies keeps its floor
            rows = np.arange(k.size)
            whi, wlo = np.exp(lw_hi), np.exp(lw_lo)
            srt_hi = -np.sort(-whi, axis=1)
            weff_hi = np.minimum(np.cumsum(srt_hi, axis=1)[rows, k_max - 1], 1.0 + 1e-9)
            nxt = np.where(k_lo < wc.N, srt_hi[rows, np.minimum(k_lo, wc.N - 1)], -np.inf)
            sure = wlo > nxt[:, None]  # at most k_lo − 1 others can reach it: in the top k_lo
            floors = np.where(sure, np.floor((1.0 - 1e-9) * Nfull * wlo / weff_hi[:, None]),
                              0.0)
            # the set itself known (k_lo = k_max = #sure): w_a/w_eff bracketed by the set's
            # own brackets (docstring)
            exact = (k_lo == k_max) & (sure.sum(axis=1) == k_max)
            if np.any(exact):
                Sh = np.where(sure, whi, 0.0).sum(axis=1)[:, None]
                Sl = np.where(sure, wlo, 0.0).sum(axis=1)[:, None]
                with np.errstate(invalid="ignore", divide="ignore"):
                    r_lo = wlo / (wlo + np.maximum(Sh - whi, 0.0))
                    r_hi = whi / (whi + np.maximum(Sl - wlo, 0.0))
                fl2 = np.floor((1.0 + 1e-12) * (1.0 - 1e-14) * Nfull * r_lo)
                cp2 = np.floor((1.0 + 1e-12) * (1.0 + 1e-14) * Nfull * r_hi)
                ex = exact[:, None] & sure
                floors = np.where(ex, fl2, np.where(exact[:, None], 0.0, floors))
                caps = np.where(ex, np.minimum(caps, cp2), np.where(exact[:, None], 0.0, caps))
            floors = np.minimum(floors, caps)
        F0 = floors.sum(axis=1)[:, None]
        Clo = np.maximum(Clo, np.minimum(F0[:, 0], Cmax))
        caps = caps - floors
    else:
        # every y keeps c_j within systematic_count_bounds' box: [floors_j, floors_j + caps_j]
        floors, caps, R_units = _systematic_counts(np.exp(lw_hi), np.exp(lw_lo), Mk,
                                                   1e-9 * max(Mk, 1))
        R_units = R_units[:, None]
        Cmax = float(Mk)
    lS_lo = {nu: lk_dn[:, _CH[nu]] - lse_up for nu in terms}  # log S_ν ≥
    active = {nu: np.ones(k.size, dtype=bool) for nu in terms}
    if comb == "max" and len(terms) > 1:
        # the active term at y maximises C_ν − log S_ν(z♯(y)): a term whose largest value on
        # the cell is below another's least cannot be it
        lS_hi = {nu: lk_up[:, _CH[nu]] - lse_dn for nu in terms}
        hmax = {nu: wc.C[nu] - lS_lo[nu] for nu in terms}
        best_lo = np.max(np.stack([wc.C[nu] - lS_hi[nu] for nu in terms]), axis=0)
        active = {nu: hmax[nu] >= best_lo - 1e-9 for nu in terms}
    vals = []
    for nu in terms:
        lk = wc.LK[_CH[nu]]
        E = E_pi_gamma(nu, sc)
        order = np.argsort(-lk, kind="stable")
        fmax = float(lk[order[0]])
        ft = np.exp(lk[order] - fmax)  # f / f_max, descending
        base = floors @ np.exp(lk - fmax)  # the floors' part of A / f_max
        if ob.resampling == "paper":
            Cx = np.minimum(np.cumsum(caps[:, order], axis=1), np.maximum(Cmax - F0, 0.0))
        else:
            Cx = np.minimum(np.cumsum(caps[:, order], axis=1), R_units)
        inc = np.diff(Cx, axis=1, prepend=0.0)
        Acum = base[:, None] + np.cumsum(inc * ft[None, :], axis=1)  # A / f_max, pieces' ends
        if ob.resampling == "paper":
            # the objective A(C) + (N − C)E + N0 ε(N − C) over C ∈ [Clo, Cmax], piece by piece:
            # on a piece A is linear (slope f of its particle) and the rest concave, so the
            # piece's maximum is at C* = clip(N − N'*, start, end), N'* where the slopes meet
            Cc = F0 + Cx  # C at the pieces' ends
            lo_c = np.minimum(Clo, Cc[:, -1])[:, None]
            S0 = Cc - inc
            Cs = np.maximum(S0, lo_c)
            As = Acum - inc * ft[None, :] + ft[None, :] * (Cs - S0)
            fa = ft * math.exp(fmax)  # f of each piece's particle
            if comb == "paper":
                h = N0 * math.sqrt(math.log(3.0 / d2) / (2.0 * N0))
                Cst = np.where((fa > E)[None, :], Cc, Cs)  # linear: one end
            else:
                kap = math.log(nterms / d2) / 2.0
                with np.errstate(divide="ignore"):
                    Np_star = np.where(fa > E, kap / (4.0 * (fa - E) ** 2), np.inf)
                Cst = np.clip(Nfull - Np_star[None, :], Cs, Cc)
            Np = Nfull - Cst
            rest = Np * E + (h if comb == "paper" else np.sqrt(Np * kap))
            with np.errstate(divide="ignore"):
                cand = np.logaddexp(np.log(As + ft[None, :] * (Cst - Cs)) + fmax, np.log(rest))
            cand = np.where(Cc >= lo_c, cand, -np.inf)  # pieces that end below Clo: none
            lT = np.max(cand, axis=1)
        else:
            with np.errstate(divide="ignore"):
                lAe = np.log(Acum[:, -1]) + fmax
            rest = F * E + fresh_tail(F, nu, sc, d2 / nterms)  # as Lemma 2 at a point
            lT = lAe if rest <= 0 else np.logaddexp(lAe, math.log(rest))
        vals.append(np.where(active[nu], lT - math.log(Nfull) - lS_lo[nu], -np.inf))
    V = np.max(np.stack(vals), axis=0) if comb == "max" else np.sum(np.stack(vals), axis=0)
    V = np.where(must[k], V, np.maximum(V, 0.0))  # a point that does not trigger has Δ_r = 0
    val[k] = V
    return val, can


def delta_r_over_ball(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    centre: np.ndarray,
    radius: float,
    *,
    kind: str | None = None,
    mode: str | None = None,
    tol: float = 1e-2,
    max_cells: int = 2_000,
    target: float | None = None,
    deadline: float | None = None,
) -> DeltaRBall:
    """D ≥ max_{y ∈ B(centre, radius)} Δ_r(y): the unconditional Δ_r of method.md §6.3.

    Δ_r(y) is Lemma 2 at z♯(y) as :func:`pcbfopt.pcbf.lemma2.Delta_r` computes it (0 when
    N_eff(z♯(y)) > N0; the paper scheme's copies, or the systematic scheme's count bounds).

    Proof of validity. The ball is covered by boxes (cells). On a cell with centre y₀, every
    log-weight of z♯(y) is log w_j + ℓ_j(y) − LSE_i(log w_i + ℓ_i(y)), and ℓ_j(y) − ℓ_j(y₀) equals
    a term common to all j plus a bracket in [−δ⁻_j, δ⁺_j] (the bounds of
    :mod:`pcbfopt.pcbf.certify`, tested there), so for every y of the cell
    w_j^lo = e^{ℓ̃_j − δ⁻_j} / Σ_i e^{ℓ̃_i + δ⁺_i} ≤ w♯_j(y) ≤ e^{ℓ̃_j + δ⁺_j} / Σ_i e^{ℓ̃_i − δ⁻_i}
    = w_j^hi (ℓ̃ = log w + ℓ(y₀); widened by 1e-9 relative for the observer's rounding). Then:
    (i) Σ (w^lo)² ≤ Σ w♯(y)² ≤ Σ (w^hi)², so N_eff(y) = ⌊(1 + 1e-9)/Σ w♯²⌋ lies between
    ⌊(1 + 1e-9)/Σ(w^hi)²⌋ and ⌊(1 + 1e-9)/Σ(w^lo)²⌋: if the first exceeds N0 no y of the cell
    triggers (Δ_r = 0 there). (ii) S_f(z♯(y)) = Σ_j w♯_j(y) f_j ≥ Σ_j w_j^lo f_j = S_f^lo.
    (iii) The copies: systematic — c_j(y) ≤ ⌈M w♯_j(y)⌉ (with the count tolerance τ of
    :func:`pcbfopt.pcbf.resampling.systematic_count_bounds`) ≤ cap_j = ⌊M w_j^hi + τ⌋ + 1 and
    c_j(y) ≥ ⌈M w♯_j(y) − τ⌉ − 1 ≥ floor_j = ⌈M w_j^lo − τ⌉ − 1 (≥ 0) and Σ_j c_j = M, so
    A_f(y) ≤ the greedy maximum of Σ c_j f_j over floor ≤ c ≤ cap, Σ c = M (Σ floor_j f_j plus
    the M − Σ floor extra units with the largest f), and y's own A_max (the value Lemma 2 uses)
    is ≤ it, its set of count vectors lying inside ours (exchange argument as there); the fresh
    part F E_π f + N0 ε is the same for all y.
    Paper scheme — N_a(y) = ⌊(1 + 1e-12) N w_a/w_eff(y)⌋ with w_eff(y) the sum of the N_eff(y)
    largest weights ≥ the sum of the k_lo = max(1, ⌊(1 + 1e-9)/Σ(w^hi)²⌋) largest w^lo, so N_a(y)
    ≤ cap_a, and cap_a = 0 when w_a^hi is below the k_max-th largest w^lo, k_max =
    min(N0, ⌊(1 + 1e-9)/Σ(w^lo)²⌋) ≥ N_eff(y) (a is then below k_max others at every y); without
    truncation (fresh = 0), a particle with w_a^lo above the (k_lo + 1)-th largest w^hi is in
    the top N_eff(y) at every y (at most k_lo − 1 others can reach it), and w_eff(y) ≤ the sum
    of the k_max largest w^hi (and ≤ 1), so N_a(y) ≥ floor_a = ⌊N w_a^lo / that sum⌋; A_f is
    then bounded by Σ floor_a f_a plus the greedy extra units, as for the systematic scheme;
    when k_lo = k_max and exactly k_max particles are sure, the set is known and w_a/w_eff(y)
    lies between w_a^lo/(w_a^lo + Σ_{set∖a} w^hi) and w_a^hi/(w_a^hi + Σ_{set∖a} w^lo), which
    gives the floors and caps there (the observer's (1 + 1e-12) kept, 1e-14 for its rounding);
    with C = Σ N_a ∈ [C_lo, min(N, N − round(fresh N))], C_lo = the truncation of
    N − ⌊(1 + 1e-9)/Σ(w^lo)²⌋ (Σ_top (N w_a/w_eff − 1) = N − N_eff(y)), and N' = N − C,
    Lemma 2's numerator
    A_f + N' E_π f + N0 ε(N') is at most max_C [greedy_f(C) + (N − C) E_π f + N0 ε(N − C)]
    over real C in that range; greedy_f is piecewise linear (slope f of the piece's particle) and
    N0 ε(N') = sqrt(N' log(terms/δ2)/2) concave, so on each piece the maximum is at
    C* = clip(N − N'*, piece), N'* = log(terms/δ2)/(8 (f − E_π f)²) where the slopes meet (the
    piece's start when f ≤ E_π f; for mode paper's constant ε, an end of the piece).
    (iv) Δ_r = log(numerator) − log N − log S_f is increasing in the numerator and decreasing in
    S_f, so the cell's value bounds Δ_r(y) for every term f; the sound bound's active term at y
    is one of the four, so their maximum bounds it — over the terms that can be active on the
    cell: C_f − log S_f ≤ C_f − log S_f^lo, and a term whose upper value is below another's lower
    value C_ν − log S_ν^hi (S^hi with w^hi) is never the argmax there (the joint kind: the joint
    term; the paper kind and mode paper: the sum over x, r, t). A cell that may hold
    non-triggering points takes max(value, 0). D = the largest cell value, valid whenever the
    search stops; cells are split (2ⁿ children) where the value exceeds the largest Δ_r(y)
    found at the cells' points by more than tol, until that holds or ``max_cells`` is spent.

    ``target`` (optional, finite): also stop once D ≤ target or a point's Δ_r(y) > target
    (the question "D ≤ target?" is decided; D stays valid). ``deadline`` (a
    ``time.perf_counter()`` value, optional): also stop once it is passed (D stays valid).

    Jitter > 0: no Lemma 2 (see :func:`pcbfopt.pcbf.lemma2.Delta_r`), so value None when a cell
    can trigger — and 0 when none can (then no resampling happens on the ball at all).
    Systematic: δ2 less :func:`pcbfopt.pcbf.resampling.systematic_fp_slack`, as pointwise.
    """
    t0 = time.perf_counter()
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    kind = bound_kind(sc, mode, kind)
    n = sc.n
    c, R, tol, max_cells, target, deadline = _check_ball_search(
        z, pred, sc, centre, radius, tol, max_cells, target, deadline)
    ob = sc.observer
    d2 = delta_less_fp_slack(sc, z.N, sc.privacy.delta2)
    spec = _terms_of(mode, ob.resampling, kind)
    wc = _WeightCloud(z, pred, sc, c)
    drop = _DropPass(wc, sc, spec, max(d2, 1e-300), kernels("cells"))
    per = max(1, 2_000_000 // max(1, wc.N * (n + 2)))

    def bounds(lo_, hi_):
        out_v, out_c = [], []
        for k0 in range(0, lo_.shape[0], per):
            v, cn = drop(lo_[k0:k0 + per], hi_[k0:k0 + per], R)
            out_v.append(v)
            out_c.append(cn)
        return np.concatenate(out_v), np.concatenate(out_c)

    def point_of(lo_, hi_):
        """Cell centres, projected into the ball."""
        y = 0.5 * (lo_ + hi_)
        nr = np.linalg.norm(y, axis=1)
        return np.where((nr > R)[:, None], y * (R / np.maximum(nr, 1e-300))[:, None], y)

    def result(value, can, lower, yw, cells, reason=None):
        conv = value is not None and value - lower <= tol
        return DeltaRBall(value=value, can_trigger=bool(can), lower=float(lower),
                          y_worst=None if yw is None else yw + c, cells=cells,
                          seconds=time.perf_counter() - t0, converged=bool(conv), centre=c,
                          radius=R, tol=tol, reason=reason)

    lo = np.full((1, n), -R)
    hi = np.full((1, n), R)
    v, can = bounds(lo, hi)
    cells = 1
    best, yw = -math.inf, None  # the largest Δ_r(y) at evaluated points y
    retired, retired_can = -math.inf, False  # cells set aside: their values stay in D
    jitter = ob.jitter > 0
    sizer = RoundSizer(deadline)
    while True:
        tr = time.perf_counter()
        if not (can.any() or retired_can):
            break  # no cell of the cover can trigger: Δ_r = 0 on the whole ball
        if jitter:
            break  # it can trigger, and no Lemma 2 exists
        D = max(float(v.max()) if v.size else -math.inf, retired)
        if deadline is not None and time.perf_counter() >= deadline:
            break  # D is valid as it stands
        if can.any():  # the largest Δ_r found at points: the cells with the largest values
            idx = np.argsort(-np.where(can, v, -np.inf))[:4]
            for p in point_of(lo[idx], hi[idx]):
                dr = Delta_r(z, pred, sc, p + c, mode=mode, bound=kind)
                if dr.value is not None and dr.value > best:
                    best, yw = float(dr.value), p.copy()
        if D - best <= tol or (target is not None and (D <= target or best > target)):
            break
        room = (max_cells - cells) // (2**n)
        if room < 1:
            break
        live = can & (v > best + tol)
        if np.any(~live):
            retired = max(retired, float(v[~live].max()))
            retired_can = retired_can or bool(can[~live].any())
        lo, hi, v, can = lo[live], hi[live], v[live], can[live]
        if not v.size:
            break
        B = int(min(v.size, room, sizer.parents()))  # the clock is looked at between rounds
        sel = np.argsort(-v)[:B]
        keep = np.ones(v.size, dtype=bool)
        keep[sel] = False
        clo, chi = _children(lo[sel], hi[sel], R)
        cv, ccan = bounds(clo, chi)
        cells += clo.shape[0]
        sizer.record(B, time.perf_counter() - tr)
        lo, hi = np.concatenate([lo[keep], clo]), np.concatenate([hi[keep], chi])
        v, can = np.concatenate([v[keep], cv]), np.concatenate([can[keep], ccan])
    ever_can = bool(can.any()) or retired_can
    if jitter and ever_can:
        return result(None, True, 0.0, None, cells,
                      "Delta_r_uncertified: resampling can trigger on the ball and Lemma 2 has "
                      "no bound for jittered copies")
    if ob.resampling == "systematic" and ever_can and not d2 > 0:
        return result(None, True, 0.0, None, cells,
                      f"Delta_r_uncertified: delta2 = {sc.privacy.delta2} is below the "
                      "floating-point slack")
    D = max(float(v.max()) if v.size else -math.inf, retired)
    if not ever_can:
        D, best = 0.0, 0.0
    return result(float(D), ever_can, min(best, D), yw, cells)


# ============================================================================ paired per cell
@dataclass(frozen=True)
class PairedCover:
    """The cells a :func:`paired_bound` search ended with (coordinates centred on ``centre``):
    boxes [lo, hi] covering B(centre, radius), each with its valid value lb − D, its lb (b♯ ≥
    lb on it) and whether it can trigger. A search over a ball of the same centre and a radius
    ≤ this one may start from it (a cell's bound over cell ∩ a ball holds on cell ∩ every
    smaller ball)."""

    centre: np.ndarray
    radius: float
    lo: np.ndarray
    hi: np.ndarray
    value: np.ndarray
    sharp: np.ndarray
    can: np.ndarray


@dataclass(frozen=True)
class PairedBound:
    """min_{y ∈ Y} [b♯(y) − Δ_r(y)] over a ball Y, bounded below (Lemma 2 paired per cell).

    Attributes
    ----------
    value : P ≤ b♯(y) − Δ_r(y) for every y ∈ Y (Δ_r(y) Lemma 2 at z♯(y), 0 where N_eff(z♯(y))
        > N0), so b(z') ≥ P with probability ≥ 1 − δ2 whatever y ∈ Y is observed. None: the
        resampling can trigger on Y and no Lemma 2 exists (jitter; see ``reason``).
    upper : the least b♯(y) − Δ_r(y) at the points y of Y evaluated (value ≤ the true minimum
        ≤ upper): ``upper`` < a level refutes every ball holding ``y_upper``.
    y_upper : that point.
    sharp_lower : the least lb over the same cells: a lower bound of b♯ over Y (value ≤ it; the
        drop the pairing accounts for is sharp_lower − value at most).
    can_trigger : some cell could not exclude N_eff(z♯(y)) ≤ N0.
    cells, seconds, converged (upper − value ≤ tol), decided (``target`` reached or refuted),
    centre, radius, tol, reason (why value is None, else None).
    cover : the cells the search ended with (:class:`PairedCover`; None when value is None).
    """

    value: float | None
    upper: float
    y_upper: np.ndarray
    sharp_lower: float
    can_trigger: bool
    cells: int
    seconds: float
    converged: bool
    decided: bool
    centre: np.ndarray
    radius: float
    tol: float
    reason: str | None = None
    cover: PairedCover | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (without the cover)."""
        return {
            "value": self.value, "upper": self.upper,
            "y_upper": [float(v) for v in self.y_upper], "sharp_lower": self.sharp_lower,
            "can_trigger": self.can_trigger,
            "cells": self.cells, "seconds": self.seconds, "converged": self.converged,
            "decided": self.decided, "centre": [float(v) for v in self.centre],
            "radius": self.radius, "tol": self.tol, "reason": self.reason,
        }


class _PairedCells:
    """b♯'s bound less the drop's, cell by cell, on cells [lo, hi] ∩ B(0, R) (centred on c):
    what :func:`paired_bound` and the tight radius's cover search
    (:mod:`pcbfopt.pcbf.cover_radius`) evaluate, and the exact pointwise b♯(p) − Δ_r(p).

    ``d2``: Lemma 2's δ2 less the systematic scheme's floating-point slack (the drop is
    uncertified where anything triggers and it is not > 0)."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray, R: float,
                 kind: str, mode: str, tol: float) -> None:
        ob = sc.observer
        self.d2 = d2 = delta_less_fp_slack(sc, z.N, sc.privacy.delta2)
        self.z, self.pred, self.sc, self.kind, self.mode, self.R = z, pred, sc, kind, mode, R
        self.sharp = _SharpCells(z, pred, sc, c, R, kind, tol / 100.0)
        wc = _WeightCloud(z, pred, sc, c)
        self.drop = _DropPass(wc, sc, _terms_of(mode, ob.resampling, kind), max(d2, 1e-300),
                              kernels("cells"))
        self.per = max(1, 2_000_000 // max(1, wc.N * (sc.n + 2)))

    def values(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
        """(lb − D, can trigger, lb), each (K,)."""
        vs, cans, lbs = [], [], []
        per = self.per
        for k0 in range(0, lo.shape[0], per):
            a, b = lo[k0:k0 + per], hi[k0:k0 + per]
            lb = self.sharp(a, b)
            D, can_ = self.drop(a, b, self.R)
            vs.append(lb - D)
            cans.append(can_)
            lbs.append(lb)
        return np.concatenate(vs), np.concatenate(cans), np.concatenate(lbs)

    def pointwise(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(b♯(p) − Δ_r(p), whether Lemma 2 gives Δ_r(p)) at absolute points P (k, n): exact
        pointwise values (b♯ alone where Δ_r(p) is None)."""
        z, pred, sc = self.z, self.pred, self.sc
        P = np.atleast_2d(P)
        bs = np.atleast_1d(barrier_sharp(z, pred, P, sc, kind=self.kind)).astype(float)
        has = np.zeros(P.shape[0], dtype=bool)
        for i, q in enumerate(P):
            dr = Delta_r(z, pred, sc, q, mode=self.mode, bound=self.kind).value
            if dr is not None:
                bs[i] -= float(dr)
                has[i] = True
        return bs, has


def paired_bound(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    centre: np.ndarray,
    radius: float,
    *,
    kind: str | None = None,
    mode: str | None = None,
    tol: float = 1e-3,
    max_cells: int = 20_000,
    target: float | None = None,
    deadline: float | None = None,
    cover: PairedCover | None = None,
) -> PairedBound:
    """P ≤ min_{y ∈ B(centre, radius)} [b♯(y) − Δ_r(y)]: the least b♯ and the largest drop
    taken at the same y, cell by cell, instead of apart (min b♯ − max Δ_r ≤ this minimum).

    Proof of validity. The ball is covered by boxes (cells). On a cell, b♯(y) ≥ lb (the cell
    bound of :func:`pcbfopt.pcbf.certify.certify_ball`, the same boxes) and Δ_r(y) ≤ D (the cell
    bound of :func:`delta_r_over_ball`: 0 on a cell where no y triggers, ≥ 0 where some may not),
    so b♯(y) − Δ_r(y) ≥ lb − D for every y of the cell; P is the least lb − D over the cover
    (and over cells set aside), less a rounding margin, valid whenever the search stops. Since
    Lemma 2 gives, at each y, b(z') ≥ b♯(y) − Δ_r(y) with probability ≥ 1 − δ2 over the
    resampling (whose draws do not depend on y), b(z') ≥ P with that probability for every
    y ∈ Y. Upper values: b♯(p) − Δ_r(p) at points p of Y (the lowest cells' centres, projected
    into the ball), exact pointwise evaluations.

    The cell with the least value is split (in batches, 2ⁿ children each; under a ``deadline``
    as many parents as half the time left allows, :class:`pcbfopt.pcbf.common.RoundSizer`)
    until upper − value ≤ ``tol``, ``max_cells`` is spent, the ``deadline`` (a
    ``time.perf_counter()`` value) has passed, or — with ``target`` — value ≥ target or
    upper < target (the question is decided). Jitter > 0: value None (Lemma 2 has no
    bound for jittered copies; :mod:`pcbfopt.pcbf.jitter_ball` covers that observer).

    ``cover``: the :class:`PairedCover` of an earlier search on the same belief, prediction,
    scenario, kind and mode, with the same centre and a radius ≥ ``radius``: its cells that meet
    the ball (and their values) start this search, ``max_cells`` counting the new cells only.
    """
    t0 = time.perf_counter()
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    kind = bound_kind(sc, mode, kind)
    n = sc.n
    c, R, tol, max_cells, target, deadline = _check_ball_search(
        z, pred, sc, centre, radius, tol, max_cells, target, deadline)
    if cover is not None and not (isinstance(cover, PairedCover) and cover.radius >= R
                                  and np.array_equal(cover.centre, c)):
        raise ParameterError.of("cover", type(cover).__name__, "None or the PairedCover of a "
                                "search with the same centre and a radius >= this one")
    ob = sc.observer
    pc = _PairedCells(z, pred, sc, c, R, kind, mode, tol)
    d2 = pc.d2
    evaluate = pc.values

    def upper_at(lo_, hi_):
        """(least b♯(p) − Δ_r(p), p) over the cells' centres projected into the ball."""
        p = 0.5 * (lo_ + hi_)
        nr = np.linalg.norm(p, axis=1)
        p = np.where((nr > R)[:, None], p * (R / np.maximum(nr, 1e-300))[:, None], p) + c
        u, has = pc.pointwise(p)
        if not has.any():
            return math.inf, p[0]
        j = int(np.argmin(np.where(has, u, math.inf)))
        return float(u[j]), p[j].copy()

    aside: list[tuple[np.ndarray, ...]] = []  # cells set aside: (lo, hi, value, lb, can)

    def result(value, U, yU, can_any, cells, decided, reason=None):
        conv = value is not None and U - value <= tol
        parts = [(lo, hi, v, lb, can), *aside]
        cov = PairedCover(c, R, *(np.concatenate([p_[i] for p_ in parts]) for i in range(5)))
        sl = float(cov.sharp.min()) - _ROUND * (1.0 + abs(float(cov.sharp.min())))
        if value is None:
            cov = None
        return PairedBound(value=value, upper=float(U), y_upper=yU, sharp_lower=sl,
                           can_trigger=bool(can_any),
                           cells=cells, seconds=time.perf_counter() - t0, converged=bool(conv),
                           decided=bool(decided), centre=c, radius=R, tol=tol, reason=reason,
                           cover=cov)

    if cover is None:
        lo = np.full((1, n), -R)
        hi = np.full((1, n), R)
        v, can, lb = evaluate(lo, hi)
        cells = 1
    else:
        near = np.clip(0.0, cover.lo, cover.hi)
        meet = np.einsum("ki,ki->k", near, near) <= R * R
        lo, hi, v, can = cover.lo[meet], cover.hi[meet], cover.value[meet], cover.can[meet]
        lb = cover.sharp[meet]
        cells = 0
    ever_can = bool(can.any())
    first = np.argsort(v)[:4]
    U, yU = upper_at(lo[first], hi[first])
    if ob.jitter > 0 and ever_can:
        return result(None, U, yU, True, cells, False,
                      "Delta_r_uncertified: resampling can trigger on the ball and Lemma 2 has "
                      "no bound for jittered copies")
    floor = math.inf  # least value of the cells set aside
    decided = False
    sizer = RoundSizer(deadline)
    while True:
        tr = time.perf_counter()
        P = min(float(v.min()) if v.size else math.inf, floor)
        if U - P <= tol or not v.size:
            break
        if target is not None and (P - _ROUND * (1.0 + abs(P)) >= target or U < target):
            decided = True
            break
        if deadline is not None and time.perf_counter() >= deadline:
            break
        room = (max_cells - cells) // (2**n)
        if room < 1:
            break
        B = int(min(v.size, room, sizer.parents()))
        sel = np.argpartition(v, B - 1)[:B] if B < v.size else np.arange(v.size)
        rest = np.ones(v.size, dtype=bool)
        rest[sel] = False
        clo, chi = _children(lo[sel], hi[sel], R)
        lo, hi, v, can, lb = lo[rest], hi[rest], v[rest], can[rest], lb[rest]
        if clo.shape[0]:
            cv, ccan, clb = evaluate(clo, chi)
            cells += clo.shape[0]
            ever_can = ever_can or bool(ccan.any())
            low = np.argsort(cv)[:4]
            u, yu = upper_at(clo[low], chi[low])
            if u < U:
                U, yU = u, yu
            lo, hi = np.concatenate([lo, clo]), np.concatenate([hi, chi])
            v, can = np.concatenate([v, cv]), np.concatenate([can, ccan])
            lb = np.concatenate([lb, clb])
        sizer.record(B, time.perf_counter() - tr)
        dead = v >= U - 0.5 * tol  # never the least value again
        if np.any(dead):
            floor = min(floor, float(v[dead].min()))
            aside.append((lo[dead], hi[dead], v[dead], lb[dead], can[dead]))
            lo, hi, v, can, lb = lo[~dead], hi[~dead], v[~dead], can[~dead], lb[~dead]
    if ob.resampling == "systematic" and ever_can and not d2 > 0:
        return result(None, U, yU, True, cells, False,
                      f"Delta_r_uncertified: delta2 = {sc.privacy.delta2} is below the "
                      "floating-point slack")
    P = min(float(v.min()) if v.size else math.inf, floor, U)
    P -= _ROUND * (1.0 + abs(P))
    return result(float(P), U, yU, ever_can, cells, decided)
