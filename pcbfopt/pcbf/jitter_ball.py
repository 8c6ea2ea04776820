"""The jittered resampling bound over a ball of observations (branch and bound over cells).

Statement (:func:`resampling_bound`): for every y in the ball at which the resampling triggers
and every offset U, P_{jitter, fresh}[b(z') ≥ value] ≥ 1 − δ. Where it does not trigger
b(z') = b♯(y) (the certificate of :func:`pcbfopt.pcbf.certify.certify_ball` covers that).

The kernels, the deviation and the assembly are those at one y (:mod:`pcbfopt.pcbf.jitter_point`,
whose docstring derives them); only the counts change: on a cell of y the weight brackets of
:class:`pcbfopt.pcbf.certify._WeightCloud` decide the trigger and widen the count boxes
(:func:`_cell_parts`). :mod:`pcbfopt.pcbf.tight` finds its radius with this bound (its cells, or
this search per radius bisected).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.params import check_point
from pcbfopt.pcbf.certify import (
    _FLUSH,
    _cell_geometry,
    _cell_prep,
    _children,
    _lse,
    _ratio_cap,
    _systematic_counts,
    _WeightCloud,
)
from pcbfopt.pcbf.common import RoundSizer, _check_real, _check_zp, bound_kind
from pcbfopt.pcbf.jitter_point import (
    BoxTails,
    JitterKernels,
    ResamplingBound,
    _bound_from_counts,
    _check_delta,
    _fresh_count,
    _Parts,
    _result,
    _terms,
    belief_kernels,
)
from pcbfopt.pcbf.jitter_tail import belief_table, fresh_table
from pcbfopt.pcbf.resampling import delta_less_fp_slack

if TYPE_CHECKING:
    from types import ModuleType

    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["resampling_bound"]

_WREL = 1e-9  # relative widening of the cells' weight brackets (as tight's)
#: What a term's tail table costs per particle (the compiled pass, measured 1.1 µs on 2 busy
#: cores at N = 1e4; doubled): how a search under a deadline decides whether it has the time.
_TABLE_S_PER_PARTICLE = 2.2e-6


def _cell_weights_numpy(wc, lo: np.ndarray, hi: np.ndarray, R: float):
    """The cells' weight brackets w^hi ≥ w♯(y) ≥ w^lo (K, N) on [lo, hi] ∩ B(0, R) and N_eff's
    bracket (K,), (K,) (:func:`_cell_parts`' docstring): the numpy reference of
    :func:`pcbfopt._compiled.cells.cell_weights`."""
    cp = _cell_prep(wc, lo, hi, R)
    L0, dp, dm = cp["L0"], cp["dp"], cp["dm"]
    up, dn = L0 + dp, L0 - dm
    lw_hi = up - _lse(dn)[:, None] + math.log1p(_WREL)
    lw_hi = np.minimum(lw_hi, 0.0)  # w♯ ≤ 1: also keeps exp(2 lw_hi) from overflowing
    lw_lo = dn - _lse(up)[:, None] - math.log1p(_WREL)
    whi, wlo = np.exp(lw_hi), np.exp(lw_lo)
    sw2_hi = (whi * whi).sum(axis=1)
    sw2_lo = (wlo * wlo).sum(axis=1)
    neff_lo = np.floor((1.0 + 1e-9) / sw2_hi)
    neff_hi = np.floor((1.0 + 1e-9) / np.maximum(sw2_lo, 1e-300))
    return whi, wlo, neff_lo, neff_hi


def _cell_weights(wc, lo: np.ndarray, hi: np.ndarray, R: float, nbk: ModuleType | None):
    """:func:`_cell_weights_numpy` by the compiled pass when ``nbk`` is given."""
    if nbk is None:
        return _cell_weights_numpy(wc, lo, hi, R)
    g = _cell_geometry(lo, hi, R)
    return nbk.cell_weights(g["y0"], g["vl"], g["vh"], g["r2"], wc.A, wc.M, wc.lwc, wc.dneg,
                            wc.dpos, _FLUSH, math.log1p(_WREL))


def _cell_parts(wc, lo: np.ndarray, hi: np.ndarray, R: float, sc: Scenario,
                nbk: ModuleType | None = None):
    """Trigger decision and count boxes on cells (the weight brackets of certify's _WeightCloud,
    by the compiled pass ``nbk`` or the numpy reference).

    Σ(w^lo)² ≤ Σ w♯(y)² ≤ Σ(w^hi)² on the cell, so N_eff(y) ∈ [⌊(1+1e-9)/Σ(w^hi)²⌋,
    ⌊(1+1e-9)/Σ(w^lo)²⌋] (rigorous, with the brackets widened by 1e-9 relative for rounding).
    Systematic: c_j ∈ [⌈M w^lo_j − τ⌉ − 1, ⌊M w^hi_j + τ⌋ + 1] ∩ [0, M], Σ c = M. Paper scheme:
    c_j ≤ ⌊(1+1e-12)(1+1e-9) N w^hi_j / w_eff^lo⌋ (w_eff^lo = the sum of the k_lo largest w^lo)
    and 0 for a particle never among the top k_max; floors 0; N_f ≤ N − C_lo,
    C_lo = N − ⌊(1+1e-9)/Σ(w^lo)²⌋ (truncated at N − round(fresh N)).
    """
    ob = sc.observer
    N, N0 = wc.N_belief, ob.N0
    F = _fresh_count(sc, N)
    Mk = N - F
    K = lo.shape[0]
    if ob.resampling == "systematic":
        tau = 1e-9 * max(Mk, 1)
        if nbk is None:
            whi, wlo, neff_lo, neff_hi = _cell_weights_numpy(wc, lo, hi, R)
            floors, extra, units = _systematic_counts(whi, wlo, Mk, tau)
        else:  # the count boxes in the weights' own pass
            g = _cell_geometry(lo, hi, R)
            floors, extra, units, neff_lo, neff_hi = nbk.cell_counts(
                g["y0"], g["vl"], g["vh"], g["r2"], wc.A, wc.M, wc.lwc, wc.dneg, wc.dpos,
                _FLUSH, math.log1p(_WREL), float(Mk), tau)
        parts = _Parts(floors, extra, units, np.full(K, float(F)))
        return parts, neff_lo <= N0, neff_hi <= N0
    whi, wlo, neff_lo, neff_hi = _cell_weights(wc, lo, hi, R, nbk)
    can = neff_lo <= N0  # some y of the cell may trigger
    must = neff_hi <= N0  # every y of it does
    # the paper scheme
    k_lo = np.clip(neff_lo, 1, wc.N).astype(np.int64)
    srt = -np.sort(-wlo, axis=1)
    cs = np.cumsum(srt, axis=1)
    rows = np.arange(K)
    weff_lo = cs[rows, k_lo - 1]
    caps = np.minimum(_ratio_cap(N * whi, weff_lo), float(N))
    k_max = np.clip(np.minimum(neff_hi, N0), 1, wc.N).astype(np.int64)
    th = srt[rows, k_max - 1]
    caps = np.where(whi >= th[:, None], caps, 0.0)
    Cmax = float(min(N, Mk))
    Clo = np.minimum(np.maximum(N - neff_hi, 0.0), Cmax)
    parts = _Parts(np.zeros_like(caps), caps, np.full(K, Cmax), N - Clo)
    return parts, can, must


class _CellTables:
    """The copies' tail tables for a search's cells (:class:`BoxTails`' ``table``): the
    belief's (:func:`pcbfopt.pcbf.jitter_tail.belief_table`) at the support's columns, a term's
    row built when first asked for — and, under a ``deadline``, only when it fits before it at
    :data:`_TABLE_S_PER_PARTICLE` (else None: that call goes without the tails)."""

    def __init__(self, z: Belief, sc: Scenario, kind: str, support: np.ndarray,
                 deadline: float | None) -> None:
        self.z, self.sc, self.kind, self.deadline = z, sc, kind, deadline
        self.every = bool(support.all())
        self.cols = np.flatnonzero(support)
        self.pf = np.ascontiguousarray(fresh_table(sc, kind))
        self.tab: np.ndarray | None = None
        self.filled: set[int] = set()

    def __call__(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        new = [int(r) for r in rows if int(r) not in self.filled]
        if new:
            cost = _TABLE_S_PER_PARTICLE * self.cols.size * len(new)
            if self.deadline is not None and time.perf_counter() + cost > self.deadline:
                return None
            full = belief_table(self.z, self.sc, self.kind, np.array(new), self.cols,
                                kernels("sampled"))
            if self.every:
                self.tab = full
            else:  # the kernels' columns: the support's
                if self.tab is None:
                    self.tab = np.empty((full.shape[0], full.shape[1], self.cols.size))
                for r in new:
                    self.tab[r] = full[r][:, self.cols]
            self.filled.update(new)
        assert self.tab is not None
        return self.tab, self.pf


class _JitterCells:
    """The jittered bound on cells [lo, hi] ∩ B(0, R) (centred on c): what
    :func:`resampling_bound` and the tight radius's cover search (:mod:`pcbfopt.pcbf.tight`)
    evaluate. ``d``: δ less the systematic slack (checked > 0 by the caller). With a
    ``level`` (the value the search decides against) the copies' tails lower the deviation
    where they decide (method.md §7.4; not for the paper kind); under a ``deadline`` (a
    ``time.perf_counter()`` value) their tables are built only when they fit before it
    (:class:`_CellTables`)."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray, R: float,
                 kind: str, d: float, level: float | None = None,
                 deadline: float | None = None) -> None:
        self.wc = _WeightCloud(z, pred, sc, c)
        jk = belief_kernels(z, sc)
        s = z.support
        # all weights > 0 (the rule): the belief's own kernels, their greedy orders computed once
        self.jk = jk if s.all() else JitterKernels(jk.f1[:, s], jk.f2[:, s], jk.g1[:, s])
        self.sc, self.R, self.kind, self.d, self.N = sc, R, kind, d, z.N
        self.nbk = kernels("cells")  # the compiled passes of this search, chosen once
        self.tails: BoxTails | None = None
        if level is not None and _terms(kind)[1] == "max":
            self.tails = BoxTails(float(level) + sc.privacy.gamma,
                                  _CellTables(z, sc, kind, s, deadline))

    def values(self, lo: np.ndarray, hi: np.ndarray) -> tuple:
        """(value (K,), +inf where no y of the cell triggers; can, must trigger (K,); the
        term that gave the value and its parts, as :func:`_bound_from_counts`)."""
        parts, can, must = _cell_parts(self.wc, lo, hi, self.R, self.sc, self.nbk)
        v, best, info = _bound_from_counts(parts, self.jk, self.N, self.sc, self.kind, self.d,
                                           self.nbk, self.tails)
        return np.where(can, v, math.inf), can, must, best, info


def resampling_bound(z: Belief, pred: Prediction, sc: Scenario,
                     ball: tuple[np.ndarray, float], delta: float, *, kind: str | None = None,
                     max_cells: int = 400, target: float | None = None,
                     tol: float = 1e-2, deadline: float | None = None) -> ResamplingBound:
    """Lower bound on b(z') after a jittered resampling, valid for every y ∈ ball =
    (centre, radius) at which N_eff(z♯(y)) ≤ N0 and every offset U, with probability
    ≥ 1 − δ over the jitter and the fresh draws (the module docstrings; systematic: δ less
    :func:`pcbfopt.pcbf.resampling.systematic_fp_slack`).

    Branch and bound over boxes covering the ball: per cell, the weight brackets decide the
    trigger (never the cell's centre) and give the count boxes; the value is the least cell
    value over the cells that can trigger (+inf if none). Cells are split (lowest value first)
    until the value reaches ``target``, the lowest cell is within ``tol`` of the pointwise bound
    at its centre, ``max_cells`` is spent, or ``deadline`` (a ``time.perf_counter()`` value) has
    passed; the value is valid whenever it stops (every cell of the cover keeps its bound). Under
    a deadline a round splits as many cells as half the time left allows
    (:class:`pcbfopt.pcbf.common.RoundSizer`), so that the clock is read in time.
    """
    t0 = time.perf_counter()
    _check_zp(z, pred, sc)
    kind = bound_kind(sc, None, kind)
    delta = _check_delta(delta)
    try:
        centre, radius = ball
    except (TypeError, ValueError):
        raise ParameterError.of("ball", ball, "a pair (centre (n,), radius >= 0)") from None
    c = check_point("ball centre", centre, sc.n)
    R = _check_real("ball radius", radius, "a finite number >= 0", lo=0.0)
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        raise ParameterError.of("max_cells", max_cells, "an integer >= 1")
    if target is not None:
        target = _check_real("target", target, "None or a finite number")
    if deadline is not None:
        deadline = _check_real("deadline", deadline, "None or a time.perf_counter() value")
    N = z.N
    d = delta_less_fp_slack(sc, N, delta)
    if not d > 0:
        raise ParameterError.of("delta", delta, "above the floating-point slack")
    jc = _JitterCells(z, pred, sc, c, R, kind, d, level=target, deadline=deadline)
    evaluate = jc.values
    n = sc.n
    lo = np.full((1, n), -R)
    hi = np.full((1, n), R)
    v, can, must, best, info = evaluate(lo, hi)
    cells = 1
    sizer = RoundSizer(deadline)
    while True:
        tr = time.perf_counter()
        if not can.any():
            break
        i = int(np.argmin(v))
        if target is not None and v[i] >= target:
            break
        room = (max_cells - cells) // (2 ** n)
        if room < 1 or float(np.max(hi[i] - lo[i])) <= 1e-12 * (1.0 + R):
            break
        if deadline is not None and time.perf_counter() >= deadline:
            break
        B = int(min(int(can.sum()), room, sizer.parents()))
        sel = np.argsort(v)[:B]
        keep = np.ones(v.size, dtype=bool)
        keep[sel] = False
        keep &= can  # cells that cannot trigger are retired: they never resample
        clo, chi = _children(lo[sel], hi[sel], R)
        cv, ccan, cmust, cbest, cinfo = evaluate(clo, chi)
        cells += clo.shape[0]
        sizer.record(B, time.perf_counter() - tr)
        prev = float(v[i])
        lo, hi = np.concatenate([lo[keep], clo]), np.concatenate([hi[keep], chi])
        v = np.concatenate([v[keep], cv])
        can = np.concatenate([can[keep], ccan])
        must = np.concatenate([must[keep], cmust])
        best = np.concatenate([best[keep], cbest])
        info = [(a[0], *(np.concatenate([a[k][keep], b[k]]) if np.ndim(a[k]) else a[k]
                         for k in (1, 2, 3, 4))) for a, b in zip(info, cinfo, strict=True)]
        if v.size and float(np.min(v)) - prev <= tol * 1e-3 and target is None and cells > 64:
            break  # no progress at the bottom: splitting further does not pay
    if not can.any():
        return ResamplingBound(math.inf, False, False, None, None, None, None, None, delta,
                               cells, time.perf_counter() - t0)
    i = int(np.argmin(v))
    y = 0.5 * (lo[i] + hi[i])
    ny = float(np.linalg.norm(y))
    y_low = c + (y * (R / ny) if ny > R else y)
    out = _result(v, best, info, i, True, bool(must[can].all()), delta, cells, t0, kind)
    return dataclasses.replace(out, y_low=y_low)
