"""Why one step's program is (in)feasible: the feasibility analyser (method.md §4, §5; paper
§4.2, §6).

:func:`analyse` evaluates every condition of the step program of method.md §5 and of Theorem 2 / §6
as a named :class:`Check` (its two sides, the margin, passed or not), and says which fail, by
how much, and what would make the step feasible: the smallest β at this ϱ(t_{k+1}) and the
smallest ϱ(t_{k+1}) at this β.

Check identifiers are those of :data:`pcbfopt.pcbf.step.REASONS` (the ``reasons`` of
:func:`~pcbfopt.pcbf.step.certificates`), plus three for the parts of the program the
certificates do not see:

=====================  ============================================================  =========
identifier             passes when                                                   applies
=====================  ============================================================  =========
envelope               ϱ(t_{k+1}) ≥ d̄Δt (Remark 3; the envelope ball is not empty)   always
privacy_radius         ρ_priv defined and ≥ 0 (method.md §5)                         certified
balls_disjoint         ‖ȳ − x_q‖ ≤ ρ_priv + (ϱ(t_{k+1}) − d̄Δt): the balls meet        certified
Delta_r_uncertified    Lemma 2 gives a Δ_r at z♯(y0) (or no resampling triggers)     cert./lin.
barrier_below_beta     b(z) ≥ β (Theorem 2 needs z ∈ C^β)                            β given
beta_too_small         β > A1 + Δ_r (sound) / β > min(A1, B1) + Δ_r (paper, §6)      β, c./l.
mu_interval_empty      the §6 μ-interval ∩ [0, μ_max] is not empty                   β, c./l.
linearised_halfspace   the linearised b♯ constraint meets the envelope ball          linearised
tight_radius           a ρ_tight ≥ 0 qualifies: L(B(c, e)) − Δ_r ≥ level, Δ_r        tight
                       certified, level ≥ 0 (method.md §6)
tight_balls_disjoint   ‖c − x_q‖ ≤ ρ_tight + (ϱ(t_{k+1}) − d̄Δt): the balls meet      tight
segment_empty          all constraints meet on the segment u_t + μ(u_p − u_t)        interpolation
input_box              the box |u_i| ≤ u_max meets the rest of the program           u_max given
sampled_verified       the check of the sampled answer: p_lo ≥ 1 − δ_f (method.md §6.4)   sampled
=====================  ============================================================  =========

Privacy "tight" (method.md §6) replaces ρ_priv and ȳ by the :class:`~pcbfopt.pcbf.tight.TightBall`
of the step (its radius from a branch and bound, so the analyser reads it, it does not re-derive
it); the §6 conditions (beta_too_small, the μ-interval) are Lemma 1's and do not apply to it.
Privacy "sampled" has no analytic condition but the envelope: its verdict is the check of its
answer, a :class:`~pcbfopt.pcbf.sampled.Verification` (:func:`analyse` runs the solve with its
``rng``); it has no least β or ϱ (a statistical statement, not a monotone one).

``feasible`` is the conjunction of the checks that apply; ``program_feasible`` that of the checks
that are constraints of the program itself (the β checks of the free family are Theorem 2's
conditions, not constraints). The verdict is analytic (two balls, a halfspace and a ball, a
segment: exact closed forms) except for the input box in the free family: there the check's
left side is min ‖u‖_∞ over the rest of the program, solved by clarabel, whose infeasibility
certificate decides when the rest is empty. Everything is conditional on y0 (method.md §4).

The conditions are evaluated by :func:`grid_checks`, vectorised over a grid of β (with
``budget="beta"``) and ϱ(t_{k+1}) — the same code gives :func:`analyse`'s single step (a 1×1
grid) and the feasibility maps of :mod:`pcbfopt.analysis.maps`, so a map cell equals
:func:`analyse`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from pcbfopt.analysis.feasibility_report import Check, FeasibilityReport, _j
from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.step import REASONS
from pcbfopt.pcbf.theorem2 import mu_interval, mu_max, privacy_radius
from pcbfopt.program.builder import StepData, program_from_data, step_data
from pcbfopt.program.cone import SOC, Program

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = [
    "CHECKS",
    "Check",
    "CheckGrid",
    "FeasibilityReport",
    "analyse",
    "analyse_data",
    "grid_checks",
    "grid_verdict",
    "min_box_radius",
]

#: Every check identifier, in report order: the certificates' REASONS, then the program's own.
CHECKS: tuple[str, ...] = tuple(REASONS) + (
    "linearised_halfspace", "tight_radius", "tight_balls_disjoint", "segment_empty", "input_box",
    "sampled_verified")

_THEOREM = ("barrier_below_beta", "beta_too_small")
_CONDITIONS = {
    "envelope": "ϱ(t_{k+1}) ≥ d̄Δt",
    "privacy_radius": "ρ_priv ≥ 0 (defined)",
    "balls_disjoint": "‖ȳ − x_q(t_{k+1})‖ ≤ ρ_priv + ρ_env",
    "Delta_r_uncertified": "Δ_r certified by Lemma 2 at z♯(y0)",
    "barrier_below_beta": "b(z) ≥ β",
    "beta_too_small": "β > A1 + Δ_r",
    "mu_interval_empty": "μ_lo ≤ μ_hi",
    "linearised_halfspace": "max over the envelope ball of b♯(y0) + ∇b♯ᵀ(p − y0) − margin"
                            " ≥ α b(z) + Δ_r",
    "tight_radius": "ρ_tight ≥ 0 (L(B(c, e)) − Δ_r ≥ level, Δ_r certified, level ≥ 0)",
    "tight_balls_disjoint": "‖c − x_q(t_{k+1})‖ ≤ ρ_tight + ρ_env",
    "segment_empty": "μ_lo ≤ μ_hi on the segment u_t + μ(u_p − u_t)",
    "input_box": "min ‖u‖_∞ over the rest ≤ u_max",
    "sampled_verified": "p_lo ≥ 1 − δ_f (Clopper–Pearson over fresh draws)",
}


# ============================================================================ the vectorised checks
@dataclass(frozen=True, eq=False)
class CheckGrid:
    """One condition over a grid (B betas × R rhos): sides, margin (lhs/rhs as stated), verdict.

    ``evaluated`` is False where a prerequisite fails (the condition is then not a reason and
    ``passed`` is True there); ``margin`` is NaN there. ``applies``: the condition is one of the
    configured step's; ``program``: it is a constraint of the program (not of Theorem 2 only).
    """

    id: str
    lhs: np.ndarray
    rhs: np.ndarray
    margin: np.ndarray
    passed: np.ndarray
    evaluated: np.ndarray
    applies: bool
    program: bool


_T = TypeVar("_T")


def _set(v: _T | None, name: str) -> _T:
    """A field of the step's data that its privacy mode / options set (``b♯(y0)`` with
    ∇b♯(y0) in privacy "linearised", ρ_priv and β with a μ-interval, ``u_max`` with the box)."""
    if v is None:
        raise TypeError(f"the step's data have no {name} where its options set it")
    return v


def _axis(v: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, "a 1-D array of finite numbers") from None
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise ParameterError.of(name, v, "a non-empty 1-D array of finite numbers")
    return a


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _grid(shape, v) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=np.float64), shape)


def grid_checks(
    d: StepData,
    betas: Sequence[float] | np.ndarray | None = None,
    rhos: Sequence[float] | np.ndarray | None = None,
    budget_kind: str | None = None,
    *,
    alphas: Sequence[float] | np.ndarray | None = None,
) -> dict[str, CheckGrid]:
    """Every analytic condition of one step over a grid of β (or α) × ϱ(t_{k+1}), vectorised.

    Parameters
    ----------
    d : the step (:func:`pcbfopt.program.builder.step_data`).
    betas : (B,) levels β; None uses the step's own β (or no β checks when it has none).
    rhos : (R,) values of ϱ(t_{k+1}); None uses the step's own.
    budget_kind : "alpha" | "beta" (default the step's); with "beta" the privacy ball's budget
        is β (the §6 form of the maps).
    alphas : (B,) decays α in [0, 1) as the rows instead of ``betas`` (budget "alpha": row i's
        budget is (1 − α_i) b(z) and its linearised right-hand side α_i b(z) + Δ_r); the step's
        own β, if it has one, enters Theorem 2's checks in every row, as in :func:`analyse`.

    Returns
    -------
    dict id → :class:`CheckGrid` of shape (B, R). ``input_box`` of the free family needs a
    solver: it is absent here (see :func:`analyse_data` and :mod:`pcbfopt.analysis.maps`).

    Only the axes are looped over (one call of :func:`~pcbfopt.pcbf.theorem2.privacy_radius`,
    :func:`~pcbfopt.pcbf.theorem2.mu_interval` per β and :func:`~pcbfopt.pcbf.theorem2.mu_max`
    per ϱ); the cells are numpy expressions.
    """
    alphas_a: np.ndarray | None = None
    if alphas is not None:
        if betas is not None:
            raise ParameterError.of("alphas", "given with betas", "rows of α or of β, not both")
        if budget_kind == "beta":
            raise ParameterError.of("budget_kind", budget_kind, '"alpha" with rows of α')
        alphas_a = _axis(alphas, "alphas")
        if np.any(alphas_a < 0) or np.any(alphas_a >= 1):
            raise ParameterError.of("alphas", alphas_a.tolist()[:5], "decays 0 <= α < 1")
        budget_kind = "alpha"
    budget_kind = budget_kind or d.budget_kind
    if alphas_a is not None:
        betas_a = None if d.beta is None else np.full(alphas_a.size, float(d.beta))
    elif betas is None:
        betas_a = None if d.beta is None else np.array([d.beta])
    else:
        betas_a = _axis(betas, "betas")
        if np.any(betas_a <= 0):
            raise ParameterError.of("betas", betas_a.tolist()[:5], "levels β > 0")
    rhos_a = np.array([d.rho_next]) if rhos is None else _axis(rhos, "rhos")
    if np.any(rhos_a < 0):
        raise ParameterError.of("rhos", rhos_a.tolist()[:5], "values ϱ(t_{k+1}) >= 0")
    if budget_kind == "beta" and betas_a is None:
        raise ParameterError.of("betas", None, 'levels β when budget = "beta"')
    B = alphas_a.size if alphas_a is not None else (1 if betas_a is None else betas_a.size)
    R = rhos_a.size
    # α per row (a column vector): the step's own unless rows of α are given
    acol = (np.full((B, 1), d.alpha) if alphas_a is None else alphas_a[:, None])
    shape = (B, R)
    Dr = d.Delta_r
    cert = d.privacy == "certified"
    tight = d.privacy == "tight"
    lemma = d.privacy in ("certified", "linearised")  # the modes of Lemma 1 / 2 and §6
    interp = d.family == "interpolation"

    # ---- per-axis quantities (functions of pcbfopt.certificates)
    if budget_kind == "beta" and betas_a is not None:  # (budget "beta" has β: checked above)
        rp = np.array([_nan(privacy_radius(bb, Dr, d.psi, d.G, d.e, d.cB)) for bb in betas_a])
    elif alphas_a is not None:
        rp = np.array([_nan(d.rho_priv_for((1.0 - a) * d.b) if math.isfinite(d.b) else None)
                       for a in alphas_a])
    else:
        bud = (1.0 - d.alpha) * d.b
        rp = np.full(B, _nan(d.rho_priv_for(bud) if math.isfinite(bud) else None))
    rp = rp[:, None]
    mmax = np.array([mu_max(r, d.dbar, d.dt, d.Dq) for r in rhos_a])[None, :]
    env_r = (rhos_a - d.dbar * d.dt)[None, :]
    out: dict[str, CheckGrid] = {}

    def add(cid, lhs, rhs, margin, passed, evaluated=True, applies=True, program=True):
        ev = _grid(shape, evaluated).astype(bool)
        ps = _grid(shape, passed).astype(bool) | ~ev
        out[cid] = CheckGrid(
            cid, _grid(shape, lhs), _grid(shape, rhs), np.where(ev, _grid(shape, margin), np.nan),
            ps, ev, bool(applies), bool(program),
        )

    # envelope (Remark 3)
    add("envelope", rhos_a[None, :], d.dbar * d.dt, env_r, env_r >= 0)
    env_ok = env_r >= 0
    # privacy radius (method.md §5)
    defined = ~np.isnan(rp)
    add("privacy_radius", rp, 0.0, np.where(defined, rp, -np.inf), defined & (rp >= 0),
        applies=cert)
    priv_ok = defined & (rp >= 0)
    # the two balls (method.md §5)
    both = priv_ok & env_ok
    s = np.where(both, rp + env_r, np.nan)
    add("balls_disjoint", d.Dq, s, s - d.Dq, ~both | (d.Dq <= s), evaluated=both, applies=cert)
    # Lemma 2
    dr_ok = not (d.triggered and Dr is None)
    add("Delta_r_uncertified", _nan(Dr), math.nan, math.nan, dr_ok, applies=lemma)
    # the tight ball (method.md §6), per cell: radius (NaN: none), centre distance to x_q
    if tight:
        trad, tdist, tcen = _tight_grid(d, betas_a, rhos_a, budget_kind, alphas_a)
        has = ~np.isnan(trad)
        add("tight_radius", trad, 0.0, np.where(has, trad, -np.inf), has, applies=True)
        both_t = has & env_ok
        st = np.where(both_t, trad + env_r, np.nan)
        add("tight_balls_disjoint", tdist, st, st - tdist, ~both_t | (tdist <= st),
            evaluated=both_t)

    # ---- β checks (Theorem 2, §6)
    if betas_a is not None:
        bcol = betas_a[:, None]
        add("barrier_below_beta", d.b, bcol, d.b - bcol, d.b >= bcol, program=False)
        if Dr is not None:
            least = (min(d.A1, d.B1) if d.mode == "paper" else d.A1) + Dr
            add("beta_too_small", bcol, least, bcol - least, bcol > least, program=False,
                applies=lemma)
        else:
            add("beta_too_small", bcol, math.nan, math.nan, True, evaluated=False, program=False,
                applies=lemma)
        ivs = []
        for i, bb in enumerate(betas_a):
            rb = rp[i, 0] if budget_kind == "beta" else _nan(
                privacy_radius(bb, Dr, d.psi, d.G, d.e, d.cB))
            ivs.append(mu_interval(bb, 1.0, d.mode, Delta_r=Dr, A1=d.A1, B1=d.B1,
                                   rho_priv=None if math.isnan(rb) else rb, Dq=d.Dq))
        iv = np.array(ivs, dtype=np.float64)
        mu_lo = np.broadcast_to(iv[:, :1], shape)
        mu_hi = np.minimum(iv[:, 1:], mmax)
        add("mu_interval_empty", mu_lo, mu_hi, mu_hi - mu_lo, mu_lo <= mu_hi, program=interp,
            applies=lemma)
        if not lemma:  # tight, sampled: the family's μ ∈ [0, μ_max] (method.md §6)
            mu_lo = np.zeros(shape)
            mu_hi = np.broadcast_to(mmax, shape)
    else:
        mu_lo = np.zeros(shape)
        mu_hi = np.broadcast_to(mmax, shape)

    # ---- linearised halfspace ∇b♯ᵀ p ≥ c (method.md §5)
    lin = d.privacy == "linearised"
    if lin and d.grad is not None and Dr is not None:
        g = d.grad
        best0 = _set(d.bsharp0, "bsharp0") + float(g @ (d.xq - d.y0)) - d.lin_margin
        gn = float(np.linalg.norm(g))
        lhs = np.where(env_ok, best0 + gn * env_r, np.nan)
        rhs = d.lin_rhs() + (acol - d.alpha) * d.b  # α_i b(z) + Δ_r per row
        add("linearised_halfspace", lhs, rhs, lhs - rhs, ~env_ok | (lhs >= rhs),
            evaluated=env_ok)
    elif lin:
        add("linearised_halfspace", math.nan, math.nan, math.nan, True, evaluated=False)

    # ---- the interpolation family: every constraint is an interval in μ
    if interp:
        lo = np.array(mu_lo, dtype=np.float64)
        hi = np.array(mu_hi, dtype=np.float64)
        Dq = d.Dq
        if Dr is None and lemma:
            lo = np.full(shape, np.inf)
        if tight:
            tlo, thi = _tight_segment(d, tcen, trad, shape)
            lo, hi = np.maximum(lo, tlo), np.minimum(hi, thi)
        if cert:
            if Dq > 0:
                lo = np.maximum(lo, np.where(defined, 1.0 - rp / Dq, np.inf))
            else:
                lo = np.maximum(lo, np.where(priv_ok, -np.inf, np.inf))
        if Dq > 0:
            hi = np.minimum(hi, env_r / Dq)
        else:
            hi = np.minimum(hi, np.where(env_ok, np.inf, -np.inf))
        if lin and d.grad is not None and Dr is not None:
            g = d.grad
            slope = float(g @ (d.ybar - d.xq))
            a0 = (_set(d.bsharp0, "bsharp0") + float(g @ (d.xq - d.y0)) - d.lin_margin - d.lin_rhs()
                  - (acol - d.alpha) * d.b)  # (B, 1): α_i per row
            if slope > 0:
                lo = np.maximum(lo, -a0 / slope)
            elif slope < 0:
                hi = np.minimum(hi, -a0 / slope)
            else:
                lo = np.where(a0 < 0, np.inf, lo)
        add("segment_empty", lo, hi, hi - lo, lo <= hi)
        if d.u_max is not None:
            blo, bhi = _box_mu(d)
            seg = lo <= hi
            l2, h2 = np.maximum(lo, blo), np.minimum(hi, bhi)
            add("input_box", np.where(seg, l2, np.nan), np.where(seg, h2, np.nan), h2 - l2,
                ~seg | (l2 <= h2), evaluated=seg)
    return out


def _tight_cells(d: StepData, betas_a: np.ndarray | None, rhos_a: np.ndarray,
                 budget_kind: str, alphas_a: np.ndarray | None = None
                 ) -> list[list[StepData]]:
    """The step at every (β, ϱ) cell of privacy "tight", its TightBall recomputed where the
    level or the centre changes (:meth:`StepData.with_levels`; along ϱ the ball of the previous
    cell is reused where that is valid, see :func:`pcbfopt.program.builder._tight`)."""
    out = []
    order = np.argsort(rhos_a, kind="stable")
    rows = (alphas_a.size if alphas_a is not None else (1 if betas_a is None else betas_a.size))
    for i in range(rows):
        if alphas_a is not None:
            a = float(alphas_a[i])
            base = d if (a == d.alpha and d.budget_kind == "alpha") else dataclasses.replace(
                d, alpha=a).with_levels(budget_kind="alpha")
        elif betas_a is None or (float(betas_a[i]) == d.beta and budget_kind == d.budget_kind):
            base = d
        else:
            base = d.with_levels(beta=float(betas_a[i]), budget_kind=budget_kind)
        row: dict[int, StepData] = {}  # ϱ's index -> the cell (every index: order is a permutation)
        prev = base
        for j in order:
            r = float(rhos_a[j])
            prev = prev if r == prev.rho_next else prev.with_levels(rho_next=r)
            row[int(j)] = prev
        out.append([row[j] for j in range(rhos_a.size)])
    return out


def _tight_grid(d: StepData, betas_a: np.ndarray | None, rhos_a: np.ndarray,
                budget_kind: str, alphas_a: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ρ_tight (B, R), NaN where none; ‖c − x_q‖ (B, R); the centres c (B, R, n))."""
    cells = _tight_cells(d, betas_a, rhos_a, budget_kind, alphas_a)
    B, R = len(cells), rhos_a.size
    rad = np.full((B, R), np.nan)
    cen = np.empty((B, R, d.n))
    for i, row in enumerate(cells):
        for j, dd in enumerate(row):
            tb = dd.tight
            cen[i, j] = dd.tight_centre() if tb is None else tb.centre
            if tb is not None and tb.radius is not None:
                rad[i, j] = tb.radius
    dist = np.linalg.norm(cen - d.xq, axis=-1)
    return rad, dist, cen


def _tight_segment(d: StepData, cen: np.ndarray, trad: np.ndarray, shape: tuple
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The μ with ‖x_q + μ(ȳ − x_q) − c‖ ≤ ρ_tight per cell (an interval; empty: lo > hi),
    c = ``cen`` (B, R, n)."""
    v = d.ybar - d.xq
    w = d.xq - cen  # (B, R, n)
    a = float(v @ v)
    bq = 2.0 * (w @ v)
    cq = np.einsum("brn,brn->br", w, w) - np.where(np.isnan(trad), 0.0, trad) ** 2
    lo = np.full(shape, np.inf)
    hi = np.full(shape, -np.inf)
    ok = ~np.isnan(trad)
    if a > 0:
        disc = bq * bq - 4.0 * a * cq
        real = ok & (disc >= 0)
        sq = np.sqrt(np.where(real, disc, 0.0))
        lo = np.where(real, (-bq - sq) / (2.0 * a), lo)
        hi = np.where(real, (-bq + sq) / (2.0 * a), hi)
    else:  # ȳ = x_q: every μ gives p = x_q
        inside = ok & (cq <= 0)
        lo = np.where(inside, -np.inf, lo)
        hi = np.where(inside, np.inf, hi)
    return lo, hi


def _box_mu(d: StepData) -> tuple[float, float]:
    """The μ with |u_t + μ(u_p − u_t)|_i ≤ u_max for every i (an interval, maybe empty)."""
    v = d.up - d.ut
    u_max = _set(d.u_max, "u_max")
    lo, hi = -math.inf, math.inf
    for i in range(d.n):
        if v[i] > 0:
            lo = max(lo, (-u_max - d.ut[i]) / v[i])
            hi = min(hi, (u_max - d.ut[i]) / v[i])
        elif v[i] < 0:
            lo = max(lo, (u_max - d.ut[i]) / v[i])
            hi = min(hi, (-u_max - d.ut[i]) / v[i])
        elif abs(d.ut[i]) > u_max:
            return math.inf, -math.inf
    return lo, hi


def grid_verdict(checks: dict[str, CheckGrid], *, program_only: bool = False,
                 exclude: Sequence[str] = ()) -> np.ndarray:
    """The conjunction of the applying checks of :func:`grid_checks` (bool (B, R))."""
    v = None
    for c in checks.values():
        if not c.applies or c.id in exclude or (program_only and not c.program):
            continue
        v = c.passed.copy() if v is None else v & c.passed
    assert v is not None
    return v


# ======================================================================= the input box (solver)
def min_box_radius(d: StepData, backend: str = "clarabel") -> tuple[float | None, str]:
    """min ‖u‖_∞ over the step program without its box (free family), by a solver.

    The SOCP ``min s`` s.t. −s ≤ u_i ≤ s and the program's privacy and envelope constraints.
    Returns (the minimum, the solver status); None when the rest is infeasible (the solver's
    infeasibility certificate) or the solve failed.
    """
    from pcbfopt import solvers

    base = program_from_data(dataclasses.replace(d, u_max=None, objective="track"))
    n = d.n
    nv = n + 1
    Gs = [np.hstack([np.eye(n), -np.ones((n, 1))]), np.hstack([-np.eye(n), -np.ones((n, 1))])]
    hs = [np.zeros(n), np.zeros(n)]
    if base.n_in:
        Gs.append(np.hstack([base.G, np.zeros((base.n_in, 1))]))
        hs.append(np.asarray(base.h))
    cones = tuple(
        SOC(np.hstack([c.F, np.zeros((c.k, 1))]), c.g, np.append(c.c, 0.0), c.d)
        for c in base.cones
    )
    lb = np.append(base.lb, 0.0)
    ub = np.append(base.ub, np.inf)
    q = np.zeros(nv)
    q[-1] = 1.0
    prog = Program(np.zeros((nv, nv)), q, G=np.vstack(Gs), h=np.concatenate(hs), lb=lb, ub=ub,
                   cones=cones)
    sol = solvers.solve(prog, backend=backend)
    if sol.x is None or sol.status.value not in ("optimal", "inaccurate"):
        return None, sol.status.value
    return float(max(sol.x[-1], np.abs(sol.x[:n]).max())), sol.status.value


# ============================================================================ the report
def _sampled_check(ver: dict) -> Check:
    """The check of the sampled answer (method.md §6.4 step 2) from a Verification's dict."""
    cond = _CONDITIONS["sampled_verified"]
    need = 1.0 - float(ver["delta_f"])
    if not ver.get("draws"):  # the program was infeasible: nothing was checked
        return Check("sampled_verified", cond, None, need, None, False, True, False)
    p_lo = float(ver["p_lo"])
    return Check("sampled_verified", cond, p_lo, need, p_lo - need, bool(ver["verified"]),
                 True, False)


def _checks_at(d: StepData, solve_box: bool, verification: dict | None = None
               ) -> tuple[list[Check], str, str | None]:
    g = grid_checks(d)
    out = []
    for cid in CHECKS:
        if cid not in g:
            continue
        c = g[cid]
        ev = bool(c.evaluated[0, 0])
        cond = _CONDITIONS[cid]
        if cid == "beta_too_small" and d.mode == "paper":
            cond = "β > min(A1, B1) + Δ_r"
        out.append(Check(
            cid, cond,
            _j(c.lhs[0, 0]) if ev else None,
            _j(c.rhs[0, 0]) if ev else None,
            _j(c.margin[0, 0]) if ev else None,
            bool(c.passed[0, 0]) if ev else None, c.applies, c.program,
        ))
    method, status = "analytic", None
    if d.u_max is not None and d.family == "free":
        rest = all(c.passed is not False for c in out if c.applies and c.program)
        if rest and solve_box:
            s, status = min_box_radius(d)
            method = "solver"
            if s is None:
                out.append(Check("input_box", _CONDITIONS["input_box"], None, d.u_max, None,
                                 False, True, True))
            else:
                out.append(Check("input_box", _CONDITIONS["input_box"], s, d.u_max, d.u_max - s,
                                 s <= d.u_max * (1 + 1e-9), True, True))
        else:
            out.append(Check("input_box", _CONDITIONS["input_box"], None, d.u_max, None, None,
                             True, True))
    if d.privacy == "sampled":
        if verification is None:
            raise ParameterError.of(
                "verification", None, 'the Verification of the sampled answer for privacy '
                '"sampled" (analyse(..., rng=) solves and checks it; or pass '
                'verification=sol.verification of solve_step(..., rng=))')
        out.append(_sampled_check(verification))
    return out, method, status


def _verdict(checks: Sequence[Check], program_only: bool = False,
             exclude: Sequence[str] = ()) -> bool:
    return all(
        c.passed is not False
        for c in checks
        if c.applies and c.id not in exclude and (c.program or not program_only)
    )


def _at(d: StepData, beta: float | None = None, rho: float | None = None,
        budget_kind: str | None = None, solve_box: bool = True) -> bool:
    """Verdict (all applying checks but barrier_below_beta) at another β / ϱ."""
    dd = d.with_levels(beta=d.beta if beta is None else beta, rho_next=rho,
                       budget_kind=budget_kind)
    checks, _, _ = _checks_at(dd, solve_box)
    return _verdict(checks, exclude=("barrier_below_beta",))


def _bisect(f, lo: float, hi: float, iters: int = 200) -> float:
    """Least x in (lo, hi] with f(x) True, f monotone (False below, True above), f(hi) True."""
    for _ in range(iters):
        base = lo if lo > 0 else 1e-300
        if hi / base > 2.0:
            mid = math.sqrt(base) * math.sqrt(hi)  # geometric steps over a wide bracket
        else:
            mid = 0.5 * (lo + hi)
        if not (lo < mid < hi):
            break
        if f(mid):
            hi = mid
        else:
            lo = mid
    return hi


def _search(f, lo: float, cap: float) -> float | None:
    """Least x ≥ lo with f(x) True for a monotone f; None if f(cap) is False.

    ``cap`` is a level beyond which f no longer changes (the caller's geometry), so f(cap)
    False means no level works.
    """
    cap = max(cap, lo)
    if not math.isfinite(cap) or not f(cap):
        return None
    return _bisect(f, max(lo, 0.0), cap, iters=400)


def _beta_min_tight(d: StepData, solve_box: bool) -> tuple[float | None, bool]:
    """Least β of privacy "tight" (method.md §6): the tight ball at β is non-empty and meets the
    envelope ball iff ρ* = max(0, ‖c − x_q‖ − env_r) qualifies, i.e. L(B(c, ρ* + e)) − Δ_r ≥
    b(z) − β (L is non-increasing and Δ_r non-decreasing in the ball; c does not depend on β),
    so β_min = b(z) − L(B(c, ρ* + e)) + Δ_r with one converged
    :func:`~pcbfopt.pcbf.certify.certify_ball` (the bound the builder's bisection tests, to its
    tolerance) and the TightBall's Δ_r (the worst case over the same ball when it is
    unconditional, :func:`pcbfopt.pcbf.tight.delta_r_over_ball`). 0 (not attained: β > 0) when every
    β > 0 works; > b(z) when only a level < 0 would (Theorem 2 excludes it). The interpolation
    family and the input box: by bisection on the program at β (a tight ball per β)."""
    from pcbfopt.pcbf.certify import certify_ball

    Dr = d.Delta_r
    if d.env_r < 0 or Dr is None or d.source is None or not math.isfinite(d.b):
        return None, False
    c = d.tight_centre()
    rstar = max(0.0, float(np.linalg.norm(c - d.xq)) - d.env_r)
    z, pred, sc = d.source
    cert = certify_ball(z, pred, sc, c, rstar + d.e, kind=d.bound)
    if d.tight is not None and not d.tight.conditional_on_y0:
        # the unconditional Δ_r of method.md §6.2: the worst case over the same ball
        from pcbfopt.pcbf.tight import delta_r_over_ball

        Dr = delta_r_over_ball(z, pred, sc, c, rstar + d.e, kind=d.bound, mode=d.mode).value
        if Dr is None:
            return None, False
    val = d.b - (float(cert.lower_bound) - Dr)
    attained = True
    if val <= 0:
        val, attained = 0.0, False
    if not (d.family == "interpolation" or (d.u_max is not None and solve_box)):
        return val, attained

    def f(bb: float) -> bool:
        return _at(d, beta=bb, budget_kind="beta", solve_box=solve_box)

    lo = max(val, 1e-12)
    if f(lo):
        return lo, True
    cap = d.b  # beyond it the level b(z) − β is < 0 (no ball)
    if not cap > lo or not f(cap):
        return None, False
    return _bisect(f, lo, cap, iters=30), True


def _rho_min_tight(d: StepData, solve_box: bool) -> tuple[float | None, bool]:
    """Least ϱ(t_{k+1}) of privacy "tight", centre "chebyshev" (method.md §6): the ball B(ȳ,
    ρ_tight) does not depend on ϱ but through its cap ‖ȳ − x_q‖ + env_r
    (:func:`~pcbfopt.program.builder. _tight` keeps the radius found), so the balls meet iff env_r ≥
    max(0, ‖ȳ − x_q‖ − ρ_tight): ϱ_min = d̄Δt + max(0, ‖ȳ − x_q‖ − ρ_tight), exactly the boundary of
    :meth:`StepData.with_levels`. None when no tight radius qualifies (no ϱ changes that), and
    for centre "nominal" (the centre moves with ϱ; feasibility need not be monotone in ϱ)."""
    tb = d.tight
    if d.centre_kind != "chebyshev" or tb is None or tb.radius is None:
        return None, False
    dbdt = d.dbar * d.dt
    val = dbdt + max(0.0, float(np.linalg.norm(tb.centre - d.xq)) - tb.radius)
    if not (d.family == "interpolation" or (d.u_max is not None and solve_box)):
        return val, True

    def f(r: float) -> bool:
        return _at(d, rho=r, solve_box=solve_box)

    if f(val):
        return val, True
    span = 2.0 * (float(np.linalg.norm(d.x - d.xq)) + d.Dq + tb.radius) + 1.0
    if d.u_max is not None:
        span += d.u_max * d.dt * math.sqrt(d.n)
    found = _search(f, val, dbdt + span)
    return (None, False) if found is None else (found, True)


def _beta_min(d: StepData, solve_box: bool) -> tuple[float | None, bool]:
    """Least β (budget = "beta") with every applying check but barrier_below_beta passing."""
    if d.privacy == "sampled":
        return None, False
    if d.privacy == "tight":
        return _beta_min_tight(d, solve_box)
    Dr = d.Delta_r
    if Dr is None:
        return None, False
    cert = d.privacy == "certified"
    # β-independent conditions (at the §6 reading, budget = β)
    dd = d.with_levels(beta=max(d.beta or 1.0, 1.0), budget_kind="beta")
    g = grid_checks(dd)
    for cid in ("envelope", "Delta_r_uncertified", "linearised_halfspace"):
        if cid in g and g[cid].applies and not bool(g[cid].passed[0, 0]):
            return None, False
    if d.mode == "paper":
        least = min(d.A1, d.B1) + Dr
    else:
        least = d.A1 + Dr
    thr = [(least, False)]  # beta_too_small: β > least
    env_r = d.env_r
    if cert:
        thr.append((d.radius_budget(0.0), True))
        thr.append((d.radius_budget(max(0.0, d.Dq - env_r)), True))
    # μ-interval (§6)
    hi0 = min(1.0, d.mu_max)
    if hi0 < 0:
        return None, False
    if d.mode == "sound":
        thr.append((d.radius_budget(max(0.0, d.Dq * (1.0 - hi0))), True))
    else:
        slope = d.A1 - d.B1
        thr.append((Dr + d.B1 + min(0.0, slope) * hi0, True))
    val, attained = max(thr, key=lambda p: (p[0], not p[1]))
    if not math.isfinite(val):
        return None, False
    attained = all(a for v, a in thr if v == val)
    needs_search = d.family == "interpolation" or (d.u_max is not None and solve_box)
    if not needs_search:
        return val, attained

    def f(bb: float) -> bool:
        return _at(d, beta=bb, budget_kind="beta", solve_box=solve_box)

    lo = max(val, 0.0)
    if attained and f(lo):
        return lo, True
    # beyond cap the privacy ball holds the envelope ball and the §6 interval is [0, μ_max]
    cap = max(2.0 * val + 1.0, Dr + max(d.A1, d.B1) + 1.0,
              d.radius_budget(d.Dq + max(env_r, 0.0)) * (1 + 1e-9) + 1.0)
    found = _search(f, lo, cap)
    return (None, False) if found is None else (found, True)


def _rho_min(d: StepData, solve_box: bool) -> tuple[float | None, bool]:
    """Least ϱ(t_{k+1}) with every applying check but barrier_below_beta passing at this β."""
    if d.privacy == "sampled":
        return None, False
    if d.privacy == "tight":
        return _rho_min_tight(d, solve_box)
    g = grid_checks(d)
    for cid in ("privacy_radius", "Delta_r_uncertified", "beta_too_small"):
        if cid in g and g[cid].applies and not bool(g[cid].passed[0, 0]):
            return None, False
    dbdt = d.dbar * d.dt
    thr = [dbdt]
    if d.privacy == "certified":
        thr.append(dbdt + d.Dq - _set(d.rho_priv, "rho_priv"))
    if d.mu_iv is not None:
        beta = _set(d.beta, "beta")  # a μ-interval is there with β only
        iv = _set(mu_interval(beta, 1.0, d.mode, Delta_r=d.Delta_r, A1=d.A1, B1=d.B1,
                              rho_priv=privacy_radius(beta, d.Delta_r, d.psi, d.G, d.e, d.cB),
                              Dq=d.Dq), "mu_interval")
        if iv[0] > iv[1]:
            return None, False
        if d.Dq > 0:
            thr.append(dbdt + iv[0] * d.Dq)
    if d.privacy == "linearised" and d.grad is not None:
        a0 = _set(d.bsharp0, "bsharp0") + float(d.grad @ (d.xq - d.y0)) - d.lin_margin - d.lin_rhs()
        gn = float(np.linalg.norm(d.grad))
        if gn > 0:
            thr.append(dbdt - a0 / gn)
        elif a0 < 0:
            return None, False
    val = max(thr)
    needs_search = d.family == "interpolation" or (d.u_max is not None and solve_box)
    if not needs_search:
        return val, True

    def f(r: float) -> bool:
        return _at(d, rho=r, solve_box=solve_box)

    lo = max(val, 0.0)
    if f(lo):
        return lo, True
    # beyond cap the envelope ball holds everything else that can matter
    span = float(np.linalg.norm(d.x - d.xq)) + d.Dq
    if d.rho_priv is not None and math.isfinite(d.rho_priv):
        span += max(d.rho_priv, 0.0)
    if d.u_max is not None:
        span += d.u_max * d.dt * math.sqrt(d.n)
    found = _search(f, lo, dbdt + 2.0 * span + 1.0)
    return (None, False) if found is None else (found, True)


def analyse_data(d: StepData, *, solve_box: bool = True, thresholds: bool = True,
                 verification: dict | Any = None) -> FeasibilityReport:
    """:func:`analyse` from a prepared :class:`~pcbfopt.program.builder.StepData`.

    ``verification``: privacy "sampled" only, and needed there — the
    :class:`~pcbfopt.pcbf.sampled.Verification` (or its dict) of the step's sampled answer.
    """
    if verification is not None and not isinstance(verification, dict):
        if not hasattr(verification, "to_dict"):
            raise ParameterError.of("verification", type(verification).__name__,
                                    "a Verification or its dict")
        verification = verification.to_dict()
    checks, method, status = _checks_at(d, solve_box, verification)
    feasible = _verdict(checks)
    prog = _verdict(checks, program_only=True)
    reasons = tuple(c.id for c in checks if c.applies and c.passed is False)
    if thresholds:
        bmin, batt = _beta_min(d, solve_box)
        rmin, ratt = _rho_min(d, solve_box)
    else:
        bmin, batt, rmin, ratt = None, False, None, False
    return FeasibilityReport(
        feasible=feasible, program_feasible=prog, reasons=reasons, checks=tuple(checks),
        mode=d.mode, privacy=d.privacy, family=d.family, objective=d.objective,
        budget_kind=d.budget_kind, budget=d.budget, beta=d.beta, alpha=d.alpha,
        b=_j(d.b), rho_next=d.rho_next, envelope_radius=d.env_r, privacy_radius=d.rho_priv,
        mu_interval=None if d.mu_iv is None else [float(v) for v in d.mu_iv],
        beta_min=bmin, beta_min_attained=batt, beta_max=_j(d.b), rho_min=rmin,
        rho_min_attained=ratt, method=method, t=d.t, t_next=d.t + d.dt,
        y0=[float(v) for v in d.y0], solver_status=status,
        extra={"Delta_r": d.Delta_r, "psi": d.psi, "D_q": d.Dq, "e": d.e, "c_B": d.cB,
               "A1": d.A1, "B1": d.B1, "mu_max": d.mu_max,
               "resampling_triggered": d.triggered,
               "chebyshev_center": [float(v) for v in d.ybar],
               "envelope_center": [float(v) for v in d.xq],
               "tight": None if d.tight is None else d.tight.to_dict(),
               "verification": verification,
               "thresholds_note": _thresholds_note(d)},
    )


def _thresholds_note(d: StepData) -> str | None:
    """Why beta_min / rho_min are None by construction in this mode (else None)."""
    if d.privacy == "sampled":
        return ('privacy "sampled" has no least β or ϱ: its verdict is a statistical check of '
                "one answer, not a monotone condition")
    if d.privacy == "tight" and d.centre_kind == "nominal":
        return ('privacy "tight", centre "nominal": no least ϱ (the centre moves with ϱ, so '
                "feasibility need not be monotone in ϱ)")
    return None


def analyse(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    beta: float | None = None,
    envelope_radius: float | None = None,
    *,
    u_nom: np.ndarray | None = None,
    certs: Certificates | None = None,
    rng: np.random.Generator | None = None,
    **overrides: Any,
) -> FeasibilityReport:
    """Analyse the feasibility of one step (method.md §4, §5; paper §4.2 Remark 3, §6).

    Parameters
    ----------
    z, pred, sc, x, t : the step, as for :func:`pcbfopt.program.builder.build_step`.
    beta : the level β; given, the privacy budget becomes β (``budget="beta"``, §6) unless a
        ``budget`` override says otherwise. Default: the scenario's.
    envelope_radius : the radius ϱ(t_{k+1}) − d̄Δt of the envelope ball (method.md §10's
        ``envelope_radius``), replacing the scenario's envelope; or the override ``rho_next``:
        ϱ(t_{k+1}) itself (not both).
    u_nom, certs : as for :func:`pcbfopt.program.builder.build_step`.
    rng : privacy "sampled" only, and needed there: the sampled step is solved and checked
        (:func:`pcbfopt.program.sampled.solve_sampled` with the scenario's ``[solver]``
        backend) and the check is ``sampled_verified``.
    **overrides : builder options (:data:`pcbfopt.program.builder.OVERRIDES`): ``alpha`` (the
        PCBF decay: budget (1 − α) b(z), and the linearised constraint's α b(z)),
        ``rho_next``, mode, privacy, family, … The input-box check of the free family is solved
        with clarabel (:func:`analyse_data` with ``solve_box=False`` skips that solve).

    Returns
    -------
    FeasibilityReport
        Every check, ``feasible``, ``reasons`` (identifiers of the failed applying checks),
        the least β at this ϱ and the least ϱ(t_{k+1}) at this β, and ``explain()``. Mode paper
        evaluates the paper's conditions as printed (Δ_b = μA1 + (1−μ)B1 in the μ-interval),
        mode sound the corrected ones. Conditional on y0 through Δ_r.
    """
    rho_next = overrides.get("rho_next")
    if envelope_radius is not None and rho_next is not None:
        raise ParameterError.of("envelope_radius", envelope_radius,
                                "None when rho_next is given (one of the two)")
    if envelope_radius is not None:
        try:
            er = float(envelope_radius)
        except (TypeError, ValueError):
            raise ParameterError.of("envelope_radius", envelope_radius,
                                    "a finite number") from None
        if not math.isfinite(er) or er + sc.dbar * sc.dt < 0:
            raise ParameterError.of("envelope_radius", envelope_radius,
                                    f"a finite number >= −d̄Δt = {-sc.dbar * sc.dt:g}")
        overrides["rho_next"] = er + sc.dbar * sc.dt
    if beta is not None:
        overrides.setdefault("budget", "beta")
        overrides["beta"] = beta
    d = step_data(z, pred, sc, x, t, u_nom, certs=certs, **overrides)
    ver = None
    if d.privacy == "sampled":
        from pcbfopt.program.sampled import solve_sampled

        if not isinstance(rng, np.random.Generator):
            raise ParameterError.of("rng", rng, 'a numpy.random.Generator for privacy "sampled" '
                                    "(the analyser solves and checks the sampled step)")
        _, v = solve_sampled(d, rng)
        ver = v.to_dict()
    return analyse_data(d, verification=ver)
