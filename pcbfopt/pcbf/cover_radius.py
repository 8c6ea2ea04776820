"""The largest certified radius in one branch and bound (privacy "tight", search "cover").

Cells (boxes in coordinates centred on the ball's centre c) cover B(0, R), R = rho_max + e.
Each cell carries a value v: a valid lower bound of b(z') for every y of cell ∩ B(0, R) (with
probability ≥ 1 − δ2 where the resampling may trigger; the evaluator says which bound). Every
y of a smaller ball B(0, r) lies in a cell that meets it, and cell ∩ B(0, r) ⊆ cell ∩ B(0, R),
so a ball whose every meeting cell has v ≥ level is certified. With

    r_c = min { dist(0, cell) : v(cell) < level }      (R when no cell is below the level),

every ρ with ρ + e < r_c qualifies: the radius returned is r_c − e less a rounding margin
(rho_max when no cell is below the level). Only the cells below the level are split, the
nearest to c first, so the search spends its cells where the radius is decided, not on the
minimum of the largest ball (which the bisection of :mod:`pcbfopt.pcbf.tight` asks for at
every radius it tries, in a fresh branch and bound each time).

Each round splits the cells below the level nearest to c (the front: those within one
diameter of the nearest) and the few lowest cells meeting the ball whose question comes next
(B(c, e) while radius 0 is not certified, else the ball one diameter past r_c). Once per
halving of the nearest cell's width the search looks for points that settle the radii past it:
b♯ along the segment from c to the lowest such cell's centre (b♯(y) below the level refutes
every ρ ≥ ‖y − c‖ − e whatever the drop: a witness), then the evaluator's ``point`` test at
the nearest cell's centre and the lowest one's (projected into their balls):
- "below": p's exact pointwise value is below the level, so no ball holding p qualifies: every
  ρ ≥ ‖p‖ − e is refuted (the bracket's upper end, p the witness);
- "undecided": the bound at p itself (not exact: the jittered bound of a cell of width 0 at p)
  is below the level; cells shrinking to p tend to it, so splitting cannot certify a ball
  holding p: radii ρ ≥ ‖p‖ − e are left undecided (never counted as failing);
- "above": nothing learnt beyond the cell.

The search stops when no cell is below the level (the whole range qualifies); when the
certified r_c is within ``tol`` of the least refuted ‖p‖, or within ``gap_undecided`` of an
undecided one that lies lower; when the nearest cell below the level is no wider than ``tol``
(splitting it cannot move the radius by more: undecided there); when no radius can qualify
(a refuted or undecided point within e of c); at ``max_cells`` or at the ``deadline``.
Whenever it stops the radius returned is certified by the cells it holds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pcbfopt.pcbf.certify import _ROUND, _children
from pcbfopt.pcbf.common import RoundSizer

__all__ = ["RadiusCover", "cover_radius"]

#: Fractions of the segment from c to the lowest cell's centre where b♯ is tested.
_SEG = np.linspace(0.0, 1.0, 17)[1:]
#: Parents a round splits at least at the front (more when more cells lie there, at most the
#: round sizer's), and among the lowest cells of the next ball.
_FRONT_MIN = 8
_LOW = 4


@dataclass(frozen=True)
class RadiusCover:
    """What :func:`cover_radius` found (radii ρ are ball radii less e).

    radius : the largest ρ ∈ [0, rho_max] the cells certify (None: not even ρ = 0).
    upper : ρ_hi, refuted by ``witness`` (every ρ ≥ upper fails), else rho_max.
    witness : the point (absolute coordinates) whose pointwise value is below the level.
    unresolved : the least ρ left undecided below ``upper`` (a point whose own bound is below
        the level, or a cell below the level that was not split further), else None.
    cells, rounds : cells evaluated, rounds of splits.
    cut : the ``deadline`` stopped the search (``radius`` is still certified).
    arrays : the final cover (centred coordinates): "lo", "hi", "dist" (distance from c) and
        every per-cell array of the evaluator ("value" among them).
    refuted_at_zero : a refuting point lies in B(c, e) (nothing can qualify).
    capped_at_zero : a point of B(c, e) whose own bound is below the level ("undecided"): no
        cover of this bound certifies radius 0. When radius is None and neither holds (a cell
        budget, or cells too small to split, stopped the search short of e), radius 0 may still
        qualify on cells cut to B(c, e) itself (:mod:`pcbfopt.pcbf.tight` asks).
    """

    radius: float | None
    upper: float
    witness: np.ndarray | None
    unresolved: float | None
    cells: int
    rounds: int
    cut: bool
    arrays: dict[str, np.ndarray]
    refuted_at_zero: bool = False
    capped_at_zero: bool = False

    def meeting(self, r: float) -> np.ndarray:
        """Mask of the cover's cells that meet the ball B(c, r) (r a ball radius, ρ + e)."""
        return self.arrays["dist"] <= r


def _inside(y: np.ndarray, r: float) -> np.ndarray:
    """y, or its projection just inside B(0, r) (closed: rounding must not leave it)."""
    ny = float(np.linalg.norm(y))
    return y * (r * (1.0 - 1e-12) / ny) if ny > r else y


def _dist(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    near = np.clip(0.0, lo, hi)
    return np.sqrt(np.einsum("ki,ki->k", near, near))


def cover_radius(
    values: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]],
    point: Callable[[np.ndarray], str],
    sharp: Callable[[np.ndarray], np.ndarray],
    *,
    centre: np.ndarray,
    rho_max: float,
    e: float,
    level: float,
    tol: float,
    gap_undecided: float,
    max_cells: int,
    deadline: float | None = None,
    tol_zero: float | None = None,
) -> RadiusCover:
    """The largest ρ ≤ rho_max whose ball B(centre, ρ + e) the cells certify (module docstring).

    ``tol_zero`` (default ``tol``): the tolerance while the nearest cell below the level meets
    B(centre, e), where the question is whether any radius qualifies, not where the radius
    lies: a coarse ``tol`` there stops the search undecided short of a refutation, and radius 0
    is then asked again on its own (:mod:`pcbfopt.pcbf.tight`).

    ``values(lo, hi)``: per-cell arrays for boxes [lo, hi] (K, n), centred coordinates, on
    their part of B(0, rho_max + e); key "value" is the valid lower bound v (K,). ``point(p)``:
    "below", "undecided" or "above" for one absolute point p (module docstring). ``sharp(P)``:
    b♯ at absolute points P (k, n) (b♯(y) below the level refutes every ball holding y: no
    valid bound of b(z') there exceeds b♯(y)).
    """
    c = np.asarray(centre, dtype=float)
    n = c.shape[0]
    R = rho_max + e
    lo = np.full((1, n), -R)
    hi = np.full((1, n), R)
    arr = {k: np.asarray(v) for k, v in values(lo, hi).items()}
    arr["lo"], arr["hi"], arr["dist"] = lo, hi, _dist(lo, hi)
    cells, rounds = 1, 0
    r_hi, witness = math.inf, None  # least refuted ball radius, its point
    r_und = math.inf  # least undecided ball radius
    r_pt = math.inf  # least ball radius holding a point whose own bound is below the level
    w_tested = math.inf  # width of the nearest cell below the level at the last point tests
    cut = False
    sizer = RoundSizer(deadline)

    def ok_mask(v: np.ndarray) -> np.ndarray:
        return v - _ROUND * (1.0 + np.abs(v)) >= level

    while True:
        tr = time.perf_counter()
        v, d = arr["value"], arr["dist"]
        bad = ~ok_mask(v)
        if not bad.any():
            break
        r_c = float(d[bad].min())
        r_top = min(r_hi, r_und, R)
        if r_top <= e:  # a point of B(c, e) refuted or undecided: nothing can qualify
            break
        t_here = tol if r_c >= e or tol_zero is None else tol_zero
        if r_top - r_c <= (t_here if r_hi <= r_und else max(t_here, gap_undecided)):
            break
        if deadline is not None and time.perf_counter() >= deadline:
            cut = True
            break
        cand = np.flatnonzero(bad & (d < r_top))
        order = cand[np.argsort(d[cand], kind="stable")]
        i0 = int(order[0])  # the nearest cell below the level
        width = float(np.max(arr["hi"][i0] - arr["lo"][i0]))
        diam = width * math.sqrt(n)
        # the ball whose question comes next (B(c, e) while radius 0 is not certified) and
        # the lowest cells meeting it
        reach = min(R, max(e, r_c + diam))
        nearby = order[d[order] < reach]
        low = nearby[np.argsort(v[nearby], kind="stable")[:_LOW]]
        if width <= 0.5 * w_tested:  # the point tests, once per halving of the front's cells
            w_tested = width
            learnt = False
            q = _inside(0.5 * (arr["lo"][low[0]] + arr["hi"][low[0]]), reach)
            # b♯ alone along the segment from c to the lowest cell's centre: b♯ below the
            # level refutes whatever the drop
            S = _SEG[:, None] * q[None, :]
            below = np.flatnonzero(np.asarray(sharp(c + S)) < level)
            if below.size:
                y = S[below[0]]
                ny = float(np.linalg.norm(y))
                if ny < r_hi:
                    r_hi, witness, learnt = ny, c + y, True
            for y in (_inside(0.5 * (arr["lo"][i0] + arr["hi"][i0]), R), q):
                ny = float(np.linalg.norm(y))
                if learnt or ny >= min(r_hi, r_und):
                    continue
                verdict = point(c + y)
                if verdict == "below":
                    r_hi, witness, learnt = ny, c + y, True
                elif verdict == "undecided":
                    r_und, r_pt, learnt = ny, min(r_pt, ny), True
            if learnt:
                continue
        if diam <= t_here:  # splitting it cannot move the radius by more than that: undecided
            r_und = min(r_und, r_c)
            continue
        room = (max_cells - cells) // (2**n)
        if room < 1:
            r_und = min(r_und, r_c)
            break
        # the front (the cells that may be the nearest below the level after this round:
        # within one diameter of the nearest), and the lowest cells of the next ball (where
        # the point tests look for a refutation)
        front = int(np.count_nonzero(d[order] <= r_c + diam))
        B = int(min(order.size, room, sizer.parents(), max(_FRONT_MIN, front)))
        sel = np.union1d(order[:B], low[:max(0, room - B)])
        keep = np.ones(v.size, dtype=bool)
        keep[sel] = False
        clo, chi = _children(arr["lo"][sel], arr["hi"][sel], R)
        new = {k: np.asarray(x) for k, x in values(clo, chi).items()}
        new["lo"], new["hi"], new["dist"] = clo, chi, _dist(clo, chi)
        arr = {k: np.concatenate([arr[k][keep], new[k]]) for k in arr}
        cells += clo.shape[0]
        rounds += 1
        sizer.record(sel.size, time.perf_counter() - tr)
    v, d = arr["value"], arr["dist"]
    bad = ~ok_mask(v)
    r_c = float(d[bad].min()) if bad.any() else math.inf
    upper = rho_max if r_hi == math.inf else min(rho_max, max(0.0, r_hi - e))
    if r_c == math.inf:
        radius: float | None = rho_max
    else:
        rho = r_c - e - 1e-12 * (1.0 + R)
        radius = min(rho_max, rho) if rho >= 0 and min(r_hi, r_und) > e else None
        if radius is not None and r_hi < math.inf:
            radius = min(radius, upper)
    unres = None
    if r_und < math.inf:
        u = max(0.0, r_und - e)
        if u < upper and (radius is None or u >= radius):
            unres = u
    if radius is not None and radius >= rho_max:
        radius, upper, unres = rho_max, rho_max, None
    return RadiusCover(radius=radius, upper=upper if radius is None else max(upper, radius),
                       witness=witness, unresolved=unres, cells=cells, rounds=rounds, cut=cut,
                       arrays=arr, refuted_at_zero=r_hi <= e, capped_at_zero=r_pt <= e)
