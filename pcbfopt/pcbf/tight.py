"""privacy "tight": the certified ball of method.md §5 with the computed drop (method.md §6.3).

ρ_tight = the largest ρ ≥ 0 with L(B(c, ρ + e)) − Δ_r ≥ level, e = d̄Δt + κ_n(δ1) (Lemma 1),
L the guaranteed lower bound of :func:`pcbfopt.pcbf.certify.certify_ball`, level = α b(z)
(budget "alpha") or b(z) − β (budget "beta"). Why it is a certificate: for ‖p(u) − c‖ ≤ ρ_tight,
y ∈ B(p(u), e) ⊆ B(c, ρ_tight + e) with probability ≥ 1 − δ1, so b(z♯) ≥ L ≥ level + Δ_r, and
b(z') ≥ b(z♯) − Δ_r with probability ≥ 1 − δ2 (Lemma 2): b(z') ≥ level with probability
≥ 1 − δ_f. Rigorous wherever Δ_r is certified (paper resampling; systematic without jitter).
With jitter (:mod:`pcbfopt.pcbf.jitter`): b(z') ≥ min(L, J), J the jittered bound over the cells
of the ball where the resampling can trigger, so the radius qualifies when both reach the level.
By default (``delta_r="cells"``, unconditional) the drop is paired with b♯ per cell: the radius
qualifies when L − D ≥ level with D the worst Δ_r over the ball (:func:`delta_r_over_ball`, a
small cell budget first), else when P ≥ level, P ≤ min_y [b♯(y) − Δ_r(y)] over the ball
(:func:`pcbfopt.pcbf.drop_ball.paired_bound`: each cell's bound of b♯ less the same cell's
drop; Δ_r is then reported as L − P). ``delta_r="ball"`` keeps the worst cases apart (L − D
only, method.md §6.3); ``"y0"`` takes the Certificates' Δ_r at z♯(y0) (method.md §4.8), a
statement conditional on y0.

Search "cover" (the default with ``delta_r="cells"``, :mod:`pcbfopt.pcbf.cover_radius`): one
branch and bound over the cells of B(c, rho_max + e), each valued by b♯'s cell bound less the
drop's (paired, as :func:`pcbfopt.pcbf.drop_ball.paired_bound`) or, with jitter, by the least of
b♯'s cell bound and the jittered one (b(z') = b♯(y) where no y of the cell triggers); the radius
is the distance from c to the nearest cell below the level, less e, so that every ball it
returns lies in cells at or above the level. Only the cells below the level are split. The
certificate reported is that of the same cells over the ball returned (L their least bound of
b♯, the upper value the least b♯ at the lowest ones' centres). Where the cells stop short of e with
nothing refuted or undecided in B(c, e), radius 0 is asked as the bisection asks it.

Search "bisection": the quantity q(ρ) = min over B(c, ρ + e) of b♯(y) − Δ_r(y) ("cells"; for "ball"
min b♯ − max Δ_r; for "y0" min b♯ − the constant) is non-increasing in ρ (a minimum over a
growing ball), so the set of ρ with q(ρ) ≥ level is an interval [0, ρ*]. Each evaluation at ρ
ends in one of three ways. "ok": a certificate (L ≥ level + Δ_r, or P ≥ level) certifies every
ρ' ≤ ρ (its cells cover every smaller ball). "refuted": a point y of B(c, ρ + e) with
b♯(y) < level + d, d ≤ every Δ_r a ball holding y can be given (the constant Δ_r of "y0", 0
where nothing resamples, or Lemma 2 at y itself for "cells" and "ball"), or, for "ball" only,
a pair (y_b, y_d) with b♯(y_b) − Δ_r(y_d) < level, refutes every ρ' with B(c, ρ' + e) holding
the point(s): ρ* < ρ'. "unknown": neither, after a second, finer try
(a spent cell budget, a gap straddling the target, a loose Δ_r bound) — such a radius is NOT
counted as failing; the bisection continues below it and counts it in ``inconclusive``. The
bracket [ρ_lo, ρ_hi] therefore means: ρ_lo qualified (the radius returned; never one that did
not), ρ_hi was refuted by ``witness`` or is rho_max, so ρ_lo ≤ ρ* ≤ ρ_hi; it is at most the
bisection's tolerance wide unless an evaluation was inconclusive. Below an inconclusive radius
(``unresolved``) the search stops once ρ_lo is within 1/32 of e + rho_max of it: those radii are
not known to fail, and each halving there costs a search that ends undecided. Since a higher
level only shrinks the set that qualifies, the radius is monotone in the level up to that
tolerance (tests/test_tight.py).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import effective_sample_size, update
from pcbfopt.params import check_point
from pcbfopt.pcbf.certify import (
    _ROUND,
    Certificate,
    certify_ball,
)
from pcbfopt.pcbf.common import _check_mode, _check_real, _check_zp, bound_kind
from pcbfopt.pcbf.cover_radius import _inside, cover_radius
from pcbfopt.pcbf.drop_ball import (
    DeltaRBall,
    PairedBound,
    PairedCover,
    _PairedCells,
    delta_r_over_ball,
    paired_bound,
)
from pcbfopt.pcbf.jitter_ball import _JitterCells, resampling_bound
from pcbfopt.pcbf.jitter_point import (
    ResamplingBound,
    _result,
    resampling_bound_at,
)
from pcbfopt.pcbf.lemma1 import e_radius, kappa_n
from pcbfopt.pcbf.lemma2 import Delta_r
from pcbfopt.pcbf.resampling import delta_less_fp_slack, resampling_bound_kind
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.sharp_cells import _SharpCells
from pcbfopt.pcbf.step import Certificates

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["DeltaRBall", "TightBall", "TightSearch", "delta_r_over_ball", "tight_ball"]

#: Default bisection tolerance, relative to e + rho_max.
_REL_TOL = 1e-3
#: Default tolerance of the cover search, relative to e + rho_max: the radius it returns is
#: within about this of the largest its cells could certify. At 1e-3 the hard steps of the
#: robust observer at N = 10⁴ split 1,200–2,100 cells to place the radius; at 1e-2, 270–940
#: (p90 of a 40-step loop 3.6 → 2.2 Δt, radii smaller by ≤ 3 %; docs/performance.md).
_COVER_REL_TOL = 1e-2
#: Against an undecided upper end (a radius neither certified nor refuted), the bisection stops
#: once the gap is at most this, relative to e + rho_max (or at ``tol`` if that is larger): the
#: radii in the gap are not known to fail, so narrowing it further chases the bounds' slack, at
#: a failed search (two bounds) per halving, not the largest qualifying radius.
_UNDECIDED_REL_TOL = 1.0 / 32.0
#: Cell budget of each worst-case Δ_r inside the bisection (a smaller budget: a looser, valid D).
_DR_CELLS = 600
#: Cell budget of the paired bound inside the bisection (its count boxes keep a gap of about a
#: copy per particle however small the cells: more cells seldom decide what these did not).
_PAIR_CELLS = 2_000
#: Fractions of the segment from c to a refuting point where b♯ is evaluated.
_SEG = np.linspace(0.0, 1.0, 33)[1:]


@dataclass(frozen=True)
class TightSearch:
    """How :func:`tight_ball` searches (each field checked here, before any work).

    ``tol``: stop the bisection when ρ_hi − ρ_lo ≤ tol, the cover search when its radius is
    within tol of what its cells could reach (None: 1e-3 (e + rho_max) for the bisection,
    1e-2 (e + rho_max) for the cover search, a real-time default, and 1e-3 (e + rho_max) while
    its nearest cell below the level meets B(c, e)), > 0.
    ``cert_tol``, ``max_cells``: each certify_ball's gap tolerance (nats, > 0) and cell budget
    (≥ 1). ``delta_r``: "cells" (default, unconditional): L − D with D the worst Δ_r over
    B(c, ρ + e), and where that falls short the drop paired with b♯ cell by cell
    (:func:`pcbfopt.pcbf.drop_ball.paired_bound`; the TightBall's ``paired`` holds it, Δ_r =
    L − its value); "ball" (method.md §6.2): the worst cases apart only
    (:func:`delta_r_over_ball`; it is non-decreasing in ρ, so L − Δ_r stays non-increasing and
    the bisection's argument holds); ``conditional_on_y0`` False for both; "y0": the
    Certificates' Δ_r at z♯(y0) (method.md §4.8, conditional on y0: the real y may trigger a
    resampling y0 did not — tests/test_tight.py shows the boundary event failing then).
    ``method``: "cover" (the default with delta_r "cells"): one branch and bound over the
    cells of B(c, rho_max + e), the radius read off where the cells below the level begin
    (:mod:`pcbfopt.pcbf.cover_radius`); "bisection" (the default otherwise): a certificate per
    radius tried (the module docstring).
    """

    tol: float | None = None
    cert_tol: float = 1e-3
    max_cells: int = 20_000
    delta_r: str = "cells"
    method: str | None = None

    def __post_init__(self) -> None:
        if self.method not in (None, "cover", "bisection"):
            raise ParameterError.of("method", self.method, "None, 'cover' or 'bisection'")
        if self.method == "cover" and self.delta_r != "cells":
            raise ParameterError.of("method", self.method, "'bisection' (or None) with delta_r "
                                    f"{self.delta_r!r}: the cover search pairs the drop per "
                                    "cell (delta_r 'cells')")
        if self.tol is not None:
            tol = _check_real("tol", self.tol, "None or a finite number > 0")
            if not tol > 0:
                raise ParameterError.of("tol", self.tol, "None or a finite number > 0")
        cert_tol = _check_real("cert_tol", self.cert_tol, "a finite number > 0")
        if not cert_tol > 0:
            raise ParameterError.of("cert_tol", self.cert_tol, "a finite number > 0")
        m = self.max_cells
        if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 1:
            raise ParameterError.of("max_cells", m, "an integer >= 1")
        if self.delta_r not in ("cells", "ball", "y0"):
            raise ParameterError.of("delta_r", self.delta_r, "'cells', 'ball' or 'y0'")


@dataclass(frozen=True)
class TightBall:
    """The tight privacy ball ‖p(u) − centre‖ ≤ radius (method.md §6.3 privacy "tight").

    Attributes
    ----------
    centre : (n,) c.
    radius : ρ_tight ≥ 0, a radius whose certificate qualified: L(B(c, radius + e)) − Δ_r ≥
        level (None: no ρ ≥ 0 qualifies, or Δ_r is uncertified; see ``reason``).
    bracket : (ρ_lo, ρ_hi): ρ_lo qualifies (= radius); ρ_hi is refuted by ``witness`` (no
        valid certificate of B(c, ρ_hi + e) can qualify, module docstring) or is rho_max (then
        ρ_lo = ρ_hi when the whole range qualifies). The largest ρ whose exact min b♯ − max Δ_r
        reaches the level lies in [ρ_lo, ρ_hi]; ρ_hi − ρ_lo ≤ tol unless ``inconclusive`` > 0.
    level : the level b(z') must keep (α b(z) or b(z) − β).
    e : d̄Δt + κ_n(δ1).
    Delta_r : the Δ_r used (None: uncertified).
    conditional_on_y0 : False when Δ_r is the worst case over the ball (method.md §6.3).
    lower_bound : L(B(c, radius + e)), the certificate's lower bound at the radius returned.
    certificate : that certificate (None when no radius qualifies).
    evaluations : certify_ball calls (bisection); for search "cover" 1, its one branch and
        bound (whose cells give the certificate too), 2 when radius 0 was then asked alone.
    seconds : wall time.
    reason : why radius is None (one line), else None.
    tol : the bisection tolerance (stop when ρ_hi − ρ_lo ≤ tol).
    inconclusive : radii that neither qualified nor were refuted, after a second try (a gap
        1000× finer, 4× the cells; for "ball" also Δ_r with the full cell budget): the
        bisection then stops below ``unresolved`` and ρ_hi − ρ_lo may exceed tol (the radius
        stays certified; such a radius is never counted as failing).
    witness : (y_b, y_d) of the refutation at ρ_hi, both in B(c, ρ_hi + e) (None: ρ_hi = rho_max
        or no refutation): b♯(y_b) − d < level with d = Δ_r(y_d) (Lemma 2 at y_d; y_d = y_b for
        a single point), or, y_d None, d = the constant Δ_r ("y0") or 0 (Δ_r ≥ 0 where no
        resampling can happen).
    unresolved : the least radius in (ρ_lo, ρ_hi) that was left undecided (None: none).
    cut : True when the search stopped at its ``deadline``: ``radius`` is still one whose
        certificate qualified (None when radius 0 was not proven in time), the bracket as far
        as it got.
    """

    centre: np.ndarray
    radius: float | None
    bracket: tuple[float, float]
    level: float
    e: float
    Delta_r: float | None
    conditional_on_y0: bool
    lower_bound: float | None
    certificate: Certificate | None
    evaluations: int
    seconds: float
    reason: str | None
    tol: float = 0.0
    inconclusive: int = 0
    witness: tuple[np.ndarray, np.ndarray | None] | None = None
    unresolved: float | None = None
    cut: bool = False
    #: which bound covered the resampling at the radius returned: "none" (none can trigger on
    #: the ball), "lemma2", "systematic", "jitter" (pcbf.jitter: b(z') ≥ min(L, J))
    resampling_bound: str = "none"
    #: the jittered bound J at the radius returned (resampling_bound "jitter"), else None
    resampling: ResamplingBound | None = None
    #: the bound of b♯ − Δ_r paired per cell at the radius returned, when the worst cases apart
    #: did not qualify (``delta_r="cells"``; ``lower_bound`` is then the larger of the
    #: certificate's L and the paired cells' own bound of b♯, ``Delta_r`` that less its value),
    #: else None
    paired: PairedBound | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (vectors as lists, the certificate as its own dict)."""
        return {
            "centre": [float(v) for v in self.centre],
            "radius": self.radius,
            "bracket": [float(self.bracket[0]), float(self.bracket[1])],
            "level": self.level,
            "e": self.e,
            "Delta_r": self.Delta_r,
            "conditional_on_y0": self.conditional_on_y0,
            "lower_bound": self.lower_bound,
            "certificate": None if self.certificate is None else self.certificate.to_dict(),
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "reason": self.reason,
            "tol": self.tol,
            "inconclusive": self.inconclusive,
            "witness": None if self.witness is None else [
                None if p is None else [float(v) for v in p] for p in self.witness],
            "unresolved": self.unresolved,
            "cut": self.cut,
            "resampling_bound": self.resampling_bound,
            "resampling": None if self.resampling is None else self.resampling.to_dict(),
            "paired": None if self.paired is None else self.paired.to_dict(),
        }


def _delta_r_from_certs(certs: Certificates) -> tuple[float | None, str | None]:
    """Δ_r of the Certificates (conditional on their y0) or why there is none."""
    if certs.Delta_r is not None:
        return float(certs.Delta_r), None
    if certs.resampling_triggered:
        return None, "Delta_r_uncertified: resampling triggers at z♯(y0) and Lemma 2 gives no Δ_r"
    return None, "Delta_r_uncertified: the Certificates carry no finite Δ_r"


def _by_cover(z, pred, sc, c, e, level, rho_max, kind, mode, rb_kind, tol, gap, search,
              deadline):
    """The tight radius by one cover search (:func:`pcbfopt.pcbf.cover_radius.cover_radius`):
    (RadiusCover, witness, certificate at the radius, lower bound of b♯ there, Δ_r,
    PairedBound, ResamplingBound), or None where the cover search does not apply (no bound
    for the drop, or δ2 below the systematic scheme's floating-point slack: the bisection
    says why).

    Cell values: b♯'s bound less the drop's (Lemma 2 paired per cell, systematic or paper
    scheme), or min(b♯'s bound, the jittered bound) (jitter: b(z') = b♯(y) where the cell
    cannot trigger, ≥ the jittered bound where it does). Point tests: b♯(p) − Δ_r(p) (or
    b♯(p)) below the level refutes; the jittered bound of a cell of width 0 at p below it
    leaves p undecided.
    """
    if rb_kind not in ("systematic", "lemma2", "jitter"):
        return None
    with_dr: dict[bytes, bool] = {}  # refuting points of the paired test: Δ_r(p) in the value?
    t0 = time.perf_counter()
    R = rho_max + e
    d2 = sc.privacy.delta2
    cert_tol = float(search.cert_tol)
    if rb_kind == "jitter":
        d = delta_less_fp_slack(sc, z.N, d2)
        if not d > 0:
            return None
        sharp = _SharpCells(z, pred, sc, c, R, kind, cert_tol / 100.0)
        jc = _JitterCells(z, pred, sc, c, R, kind, d, level=level, deadline=deadline)

        def values(lo, hi):
            lb = sharp(lo, hi)
            J, can, must, _, _ = jc.values(lo, hi)
            return {"value": np.minimum(lb, J), "lb": lb, "J": J, "can": can, "must": must}

        def point(p):
            if float(barrier_sharp(z, pred, p, sc, kind=kind)) < level:
                return "below"
            q = (p - c)[None, :]
            J = float(jc.values(q, q)[0][0])  # the cell of width 0 at p (+inf: no trigger)
            return "undecided" if J < level else "above"
    else:
        pc = _PairedCells(z, pred, sc, c, R, kind, mode, cert_tol)
        if not pc.d2 > 0:
            return None

        def values(lo, hi):
            v, can, lb = pc.values(lo, hi)
            return {"value": v, "lb": lb, "can": can}

        def point(p):
            u, has = pc.pointwise(p[None, :])
            if u[0] < level:  # Δ_r ≥ 0: b♯ alone below the level refutes too
                with_dr[p.tobytes()] = bool(has[0])
                return "below"
            return "above" if has[0] else "undecided"

    def sharp_at(P):
        return barrier_sharp(z, pred, P, sc, kind=kind)

    # near B(c, e) (whether anything qualifies) the bisection's finer default, unless asked
    tol0 = _REL_TOL * (e + rho_max) if search.tol is None else tol
    rc = cover_radius(values, point, sharp_at, centre=c, rho_max=rho_max, e=e, level=level, tol=tol,
                      gap_undecided=gap, max_cells=int(search.max_cells), deadline=deadline,
                      tol_zero=min(tol, tol0))
    wit = None
    if rc.witness is not None:
        p = rc.witness
        wit = (p.copy(), p.copy() if with_dr.get(p.tobytes(), False) else None)
    if rc.radius is None:
        return rc, wit, None, None, None, None, None
    r = rc.radius + e
    A = rc.arrays
    m = rc.meeting(r)
    cert = (sharp if rb_kind == "jitter" else pc.sharp).certificate(
        z, pred, sc, c, r, A["lo"][m], A["hi"][m], A["lb"][m], cert_tol, rc.cells, t0)
    lower = float(cert.lower_bound)
    if rb_kind != "jitter":
        # the paired bound of B(c, r): its cells' least lb − D (each at or above the level),
        # the upper value b♯ − Δ_r at the lowest cell's centre (projected into the ball)
        vm = A["value"][m]
        P = float(vm.min())
        P -= _ROUND * (1.0 + abs(P))
        k = int(np.flatnonzero(m)[np.argmin(vm)])
        y = c + _inside(0.5 * (A["lo"][k] + A["hi"][k]), r)
        U, has = pc.pointwise(y[None, :])
        U0 = float(U[0]) if has[0] else math.inf
        cov = PairedCover(c, r, *(A[key][m] for key in ("lo", "hi", "value", "lb", "can")))
        pb = PairedBound(value=P, upper=U0, y_upper=y, sharp_lower=lower,
            can_trigger=bool(cov.can.any()), cells=rc.cells,
            seconds=time.perf_counter() - t0, converged=U0 - P <= cert_tol, decided=True,
            centre=c, radius=r, tol=cert_tol, reason=None, cover=cov)
        return rc, wit, cert, lower, max(0.0, lower - P), pb, None
    idx = np.flatnonzero(m & A["can"])
    if not idx.size:
        jb = ResamplingBound(math.inf, False, False, None, None, None, None, None, d2, rc.cells,
                             time.perf_counter() - t0)
        return rc, wit, cert, lower, 0.0, None, jb
    j = int(idx[np.argmin(A["J"][idx])])
    v1, _, _, best1, info1 = jc.values(A["lo"][j:j + 1], A["hi"][j:j + 1])
    jb = _result(v1, best1, info1, 0, True, bool(A["must"][idx].all()), d2, rc.cells, t0, kind)
    jb = dataclasses.replace(jb, y_low=c + _inside(0.5 * (A["lo"][j] + A["hi"][j]), r))
    return rc, wit, cert, lower, max(0.0, lower - jb.value), None, jb


def tight_ball(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    *,
    centre: np.ndarray,
    level: float,
    rho_max: float,
    certs: Certificates | None = None,
    kind: str | None = None,
    search: TightSearch | None = None,
    deadline: float | None = None,
) -> TightBall:
    """ρ_tight = the largest ρ ∈ [0, rho_max] with L(B(centre, ρ + e)) − Δ_r ≥ level, by
    bisection (method.md §6.3 privacy "tight"; the module docstring proves the bracket).

    Parameters
    ----------
    z, pred : the belief and ``predict(z, sc, rng)``.
    sc : the scenario (e from d̄, Δt, δ1, Δ).
    centre : (n,) c (ȳ for centre "chebyshev", the envelope point nearest p(u_nom) for
        "nominal"; the builder computes it).
    level : α b(z) (budget "alpha") or b(z) − β (budget "beta"), finite.
    rho_max : the largest radius of interest ≥ 0 (‖c − x_q‖ + env_r: beyond it the ball holds
        the whole envelope ball).
    certs : the step's Certificates (their mode; needed with ``search.delta_r = "y0"``, whose
        Δ_r they carry).
    kind : the barrier's bound kind (default: the Certificates' ``bound``, else the scenario's).
    search : the bisection's tolerance, each certificate's gap and cell budget, and how the
        drop Δ_r is bounded (:class:`TightSearch`; None: its defaults).
    deadline : a ``time.perf_counter()`` value (or None): no new question is asked once it is
        passed, and each branch and bound stops there too; ``radius`` is then the last radius
        proven (``cut`` True; None when radius 0 was not).

    Returns
    -------
    TightBall
        ``radius`` None with a one-line ``reason`` when nothing qualifies.
    """
    t0 = time.perf_counter()
    _check_zp(z, pred, sc)
    n = sc.n
    c = check_point("centre", centre, n)
    level = _check_real("level", level, "a finite number")
    rho_max = _check_real("rho_max", rho_max, "a finite number >= 0", lo=0.0)
    if certs is not None and not isinstance(certs, Certificates):
        raise ParameterError.of("certs", type(certs).__name__, "None or a pcbfopt Certificates")
    if search is None:
        search = TightSearch()
    elif not isinstance(search, TightSearch):
        raise ParameterError.of("search", type(search).__name__, "None or a TightSearch")
    delta_r, cert_tol, max_cells = search.delta_r, float(search.cert_tol), int(search.max_cells)
    if delta_r == "y0" and certs is None:
        raise ParameterError.of("certs", None, 'the step\'s Certificates with delta_r "y0" '
                                "(their Δ_r is the one used: po.certificates(z, pred, sc, x, t))")
    if kind is None:
        kind = certs.bound if certs is not None else bound_kind(sc)
    else:
        kind = bound_kind(sc, None, kind)
    if certs is not None and certs.bound != kind:
        raise ParameterError.of("kind", kind, f"the Certificates' bound {certs.bound!r} "
                                "(their Δ_r is for that kind)")
    e = e_radius(sc.dbar, sc.dt, kappa_n(sc.privacy.delta1, sc.Delta, n))
    method = search.method or ("cover" if delta_r == "cells" else "bisection")
    rel = _COVER_REL_TOL if method == "cover" else _REL_TOL
    tol = rel * (e + rho_max) if search.tol is None else float(search.tol)
    if deadline is not None:
        deadline = _check_real("deadline", deadline, "None or a time.perf_counter() value")

    def late() -> bool:
        return deadline is not None and time.perf_counter() >= deadline
    mode = certs.mode if certs is not None else _check_mode(sc, None)
    rb_kind = resampling_bound_kind(sc)
    evals = 0
    inconclusive = 0
    Dcur: float | None = None  # Δ_r at the radius returned
    jbs: dict[float, ResamplingBound] = {}  # the jittered bound at each radius that used it
    pbs: dict[float, PairedBound] = {}  # the paired bound at each radius that used it
    covers: list[PairedCover] = []  # the paired searches' final cells, one per search
    Ls: dict[float, float] = {}  # at a radius the paired bound decided: max(L, its own b♯ bound)

    def result(radius, bracket, cert, reason, Dr, witness=None, unresolved=None, cut=False):
        jb = None if radius is None else jbs.get(radius)
        if delta_r == "y0":
            label = certs.resampling_bound if certs is not None else "none"
        elif jb is not None:
            label = "jitter" if jb.can_trigger else "none"
        else:
            label = rb_kind if (radius is not None and Dr) else "none"
        return TightBall(
            resampling_bound=label, resampling=jb,
            paired=None if radius is None else pbs.get(radius),
            centre=c, radius=radius, bracket=(float(bracket[0]), float(bracket[1])), level=level,
            e=e, Delta_r=Dr, conditional_on_y0=delta_r == "y0",
            lower_bound=(None if cert is None else
                         Ls.get(radius, float(cert.lower_bound))),
            certificate=cert,
            evaluations=evals, seconds=time.perf_counter() - t0, reason=reason, tol=tol,
            inconclusive=inconclusive, witness=witness,
            unresolved=None if unresolved is None else float(unresolved), cut=cut,
        )

    # ---------------------------------------------------------------- one radius
    Dr0 = 0.0  # delta_r "y0": the certificates' Δ_r (not used otherwise)
    if delta_r == "y0":
        assert certs is not None  # checked above
        dr_y0, why = _delta_r_from_certs(certs)
        if dr_y0 is None:
            return result(None, (0.0, 0.0), None, why, None)
        Dr0 = dr_y0
    no_trigger_upto = -1.0  # every ρ ≤ this has no resampling on B(c, ρ + e) (Δ_r = 0)
    known: list[tuple[float, float]] = []  # (ρ, a worst Δ_r over B(c, ρ + e)) computed

    def certify_at(rho: float, target: float, strong: bool = False) -> Certificate:
        nonlocal evals
        evals += 1
        if strong:  # the second try of an undecided question: finer gap, 4× the cells
            return certify_ball(z, pred, sc, c, rho + e, kind=kind, tol=1e-3 * cert_tol,
                                max_cells=4 * max_cells, target=target, deadline=deadline)
        return certify_ball(z, pred, sc, c, rho + e, kind=kind, tol=cert_tol,
                            max_cells=max_cells, target=target, deadline=deadline)

    def refute(cert: Certificate, D: float | None, rho: float):
        """(ρ', witness) when a point of the segment from c to y_min refutes, else None. A
        point y with b♯(y) < level + d refutes every ρ' ≥ ‖y − c‖ − e when every Δ_r a ball
        holding y can be given is ≥ d: d = the constant Δ_r (``delta_r="y0"``, or 0 where no
        resampling can happen: Δ_r ≥ 0), or d = Δ_r(y) itself (``"ball"``, D None: the worst
        case over a ball that holds y is ≥ it; Δ_r(y) None — jittered copies — means no ball
        holding y has a Δ_r at all). The point nearest c is taken (b♯ evaluated there)."""
        P = c[None, :] + _SEG[:, None] * (cert.y_min - c)[None, :]
        vals = barrier_sharp(z, pred, P, sc, kind=kind)
        i = None
        if D is not None:
            below = np.flatnonzero(vals < level + D)
            if below.size:
                i = int(below[0])
        else:
            for j in np.flatnonzero(vals < level)[:3]:  # Δ_r(y) ≥ 0
                d = Delta_r(z, pred, sc, P[j], mode=mode, bound=kind).value
                if d is None or vals[j] < level + d:
                    i = int(j)
                    break
        if i is None:
            return None
        wit = (P[i].copy(), None if D is not None else P[i].copy())
        return min(rho, max(0.0, float(np.linalg.norm(P[i] - c)) - e)), wit

    def decide_const(rho: float, D: float):
        """(status, certificate, ρ', witness) against the constant target level + D: "ok"
        (L ≥ target), "refuted" (a point below it) or, after a second, finer try, "unknown"."""
        target = level + D
        cert = None
        for strong in (False, True):
            cert = certify_at(rho, target, strong)
            if cert.lower_bound >= target:
                return "ok", cert, rho, None
            if late():  # a refutation would only say more about a radius not returned
                return "cut", cert, rho, None
            r = refute(cert, D, rho)
            if r is not None:
                return "refuted", cert, r[0], r[1]
        return "unknown", cert, rho, None

    def run(rho: float):
        """(status, certificate, Δ_r, reason, ρ', witness) at ρ: status "ok" (ρ qualifies),
        "refuted" (every ρ'' ≥ ρ' fails, shown by ``witness``) or "unknown" (neither)."""
        nonlocal no_trigger_upto
        if delta_r == "y0" or rho <= no_trigger_upto:
            D = Dr0 if delta_r == "y0" else 0.0
            st, cert, h, w = decide_const(rho, D)
            return st, cert, D, None, h, w
        # Δ_r ≥ 0 everywhere: first the certificate against the level alone
        st, cert, h, w = decide_const(rho, 0.0)
        if st != "ok":
            return st, cert, None, None, h, w
        if rb_kind in ("jitter", "none"):
            return run_jitter(rho, cert)
        d = None
        for budget in (_DR_CELLS, max_cells):  # a small Δ_r search first, the full one if needed
            if late():
                return "cut", cert, None, None, rho, None
            room = cert.lower_bound - level
            # a worst case over a larger ball holds on this one (its cells cover it)
            reuse = [v for r_, v in known if r_ >= rho and v <= room]
            if reuse:
                return "ok", cert, min(reuse), None, rho, None
            # the first search stops once D ≤ room or a point exceeds it; the second, only
            # when that did not decide, converges (no target): the tightest D the budget gives
            d = delta_r_over_ball(z, pred, sc, c, rho + e, kind=kind, mode=mode,
                                  target=room if budget == _DR_CELLS else None,
                                  max_cells=budget, deadline=deadline)
            if d.value is None:
                return "unknown", None, None, d.reason, rho, None
            known.append((rho, d.value))
            if not d.can_trigger:
                no_trigger_upto = max(no_trigger_upto, rho)
            if d.value <= room:
                return "ok", cert, d.value, None, rho, None
            if late():
                return "cut", cert, None, None, rho, None
            if delta_r == "cells":
                return run_paired(rho, cert)
            cert2 = certify_at(rho, level + d.value)
            if cert2.lower_bound >= level + d.value:
                return "ok", cert2, d.value, None, rho, None
            r = refute(cert2, None, rho)
            if r is not None:
                return "refuted", cert2, d.value, None, r[0], r[1]
            if d.y_worst is not None and d.lower > 0:
                # b♯(y_b) − Δ_r(y_worst) < level: no valid (L, D) of a ball holding both
                # points qualifies (L ≤ b♯(y_b), D ≥ Δ_r(y_worst))
                tgt = level + d.lower
                cert3 = cert2 if cert2.upper_bound < tgt else certify_at(rho, tgt)
                if cert3.upper_bound < tgt:
                    far = max(float(np.linalg.norm(d.y_worst - c)),
                              float(np.linalg.norm(cert3.y_min - c)))
                    return ("refuted", cert3, d.value, None, min(rho, max(0.0, far - e)),
                            (cert3.y_min.copy(), d.y_worst.copy()))
            if cert2.lower_bound > cert.lower_bound:
                cert = cert2
        return "unknown", cert, None if d is None else d.value, None, rho, None

    def run_paired(rho: float, cert: Certificate):
        """b(z') ≥ P (pcbf.drop_ball.paired_bound: b♯ and Lemma 2's drop paired per cell of
        B(c, ρ + e)): "ok" when P ≥ level (Δ_r reported as L − P, L the larger of the
        certificate's and the paired cells' bound of b♯), "refuted" when a
        point y of the ball has b♯(y) − Δ_r(y) < level, else, after a finer try (the full cell
        budget, from the first try's cells; at 0 < ρ < rho_max spent only where the level lies
        nearer P than the upper value), "unknown". Each search starts from the cells of the smallest
        larger ball searched before (valid: a cell's bound holds on every smaller ball's part
        of it)."""
        nonlocal evals
        pb = None
        # the search goes on from the cells of the smallest larger ball already searched
        # (the latest of equal radii: the most refined)
        larger = [(cv.radius, -i) for i, cv in enumerate(covers) if cv.radius >= rho + e]
        cover = covers[-min(larger)[1]] if larger else None
        for strong in (False, True):
            evals += 1
            pb = paired_bound(z, pred, sc, c, rho + e, kind=kind, mode=mode,
                              tol=cert_tol * (1e-3 if strong else 1.0),
                              max_cells=max_cells if strong else min(max_cells, _PAIR_CELLS),
                              target=level, deadline=deadline, cover=cover)
            if pb.value is None:
                return "unknown", None, None, pb.reason, rho, None
            assert pb.cover is not None
            cover = pb.cover
            covers.append(cover)
            if pb.value >= level:
                pbs[rho] = pb
                Ls[rho] = max(float(cert.lower_bound), pb.sharp_lower)
                return "ok", cert, max(0.0, Ls[rho] - pb.value), None, rho, None
            if pb.upper < level:
                far = float(np.linalg.norm(pb.y_upper - c))
                return ("refuted", cert, None, None, min(rho, max(0.0, far - e)),
                        (pb.y_upper.copy(), pb.y_upper.copy()))
            if late():
                return "cut", cert, None, None, rho, None
            if 0 < rho < rho_max and level - pb.value > pb.upper - level:
                break  # the level nearer the upper value: more cells seldom decide; unknown
                # (radius 0, whether anything qualifies, and rho_max, whether everything does
                # — the answer of most steps — always get the second try)
        assert pb is not None
        return "unknown", cert, None, None, rho, None

    def _point_below(y: np.ndarray, lvl: float) -> bool:
        """The jittered bound at the one point y (its own count boxes) is below ``lvl`` where
        the resampling triggers at y: every cover's value over a ball holding y is at most it
        (tests/test_jitter.py), so a larger cell budget cannot reach ``lvl``."""
        zs = update(z, pred, y, sc)
        if effective_sample_size(zs) > sc.observer.N0:
            return False
        return resampling_bound_at(z, zs.w, sc, sc.privacy.delta2, kind=kind).value < lvl

    def run_jitter(rho: float, cert: Certificate):
        """b(z') ≥ min(L, J) (L ≥ level already): J the jittered bound over the triggering
        cells of B(c, ρ + e) (pcbf.jitter), with probability ≥ 1 − δ2; "ok" when J ≥ level
        (Δ_r reported as max(0, L − J)), else, after a larger cell budget, "unknown"."""
        nonlocal no_trigger_upto
        jb = None
        for budget in (_DR_CELLS, 4 * _DR_CELLS):
            if late():
                return "cut", cert, None, None, rho, None
            jb = resampling_bound(z, pred, sc, (c, rho + e), sc.privacy.delta2, kind=kind,
                                  max_cells=budget, target=level, deadline=deadline)
            if not jb.can_trigger:
                no_trigger_upto = max(no_trigger_upto, rho)
                jbs[rho] = jb
                return "ok", cert, 0.0, None, rho, None
            if rb_kind == "none":
                break
            if jb.value >= level:
                jbs[rho] = jb
                return "ok", cert, max(0.0, float(cert.lower_bound) - jb.value), None, rho, None
            if late():  # the bound as it stood at the deadline did not reach the level
                return "cut", cert, None, None, rho, None
            if jb.y_low is not None and _point_below(jb.y_low, level):
                break  # no finer cover can reach the level: skip the larger budget
        assert jb is not None
        why = ("Delta_r_uncertified: resampling can trigger on the ball and resampling_bound = "
               "'none'" if rb_kind == "none" else
               f"the jittered resampling bound {jb.value:.6g} is below the level {level:.6g}")
        return "unknown", None, None, why, rho, None

    if late():
        return result(None, (0.0, 0.0), None, "time budget spent before radius 0 was asked",
                      None, cut=True)
    if method == "cover":
        found = _by_cover(z, pred, sc, c, e, level, rho_max, kind, mode, rb_kind, tol,
                          max(tol, _UNDECIDED_REL_TOL * (e + rho_max)), search, deadline)
        if found is not None:
            rc, wit, cert, lower, Dr, pb, jb = found
            evals = 1  # the one branch and bound (its cells give the certificate too)
            inconclusive = int(rc.unresolved is not None)
            if rc.radius is None and not (rc.refuted_at_zero or rc.capped_at_zero or rc.cut):
                # the cells stopped short of e: radius 0 on its own ball (cells cut to B(c, e))
                st0, c0, D0, _, _, _ = run(0.0)
                if st0 == "ok":
                    return result(0.0, (0.0, rc.upper), c0, None, D0, wit, 0.0)
            if rc.radius is None:
                why = ("time budget spent before radius 0 was certified" if rc.cut else
                       "no radius qualifies: a point of B(c, e) (the witness) refutes the "
                       f"level {level:.6g}" if rc.refuted_at_zero else
                       "no radius certified (inconclusive: the cells of B(c, e) neither "
                       f"certified nor refuted the level {level:.6g})")
                return result(None, (0.0, 0.0), None, why, None, wit, rc.unresolved, rc.cut)
            rho = rc.radius
            if pb is not None:
                pbs[rho] = pb
            if jb is not None:
                jbs[rho] = jb
            Ls[rho] = lower
            return result(rho, (rho, rc.upper), cert, None, Dr, wit, rc.unresolved, rc.cut)
    st0, c0, D0, why0, _, _ = run(0.0)
    if st0 == "cut":
        return result(None, (0.0, 0.0), None, "time budget spent before radius 0 was certified",
                      D0, cut=True)
    if st0 != "ok":
        if c0 is None:
            return result(None, (0.0, 0.0), None, why0, None)
        need = "level + Δ_r" if D0 is not None else "level"
        tgt = level + (D0 if D0 is not None else 0.0)
        inconclusive += st0 == "unknown"
        what = ("no radius qualifies" if st0 == "refuted" else
                "no radius certified (inconclusive: neither certified nor refuted)")
        return result(None, (0.0, 0.0), None,
                      f"{what}: L(B(c, e)) = {c0.lower_bound:.6g} < {need} = {tgt:.6g}", D0)
    lo, best, Dcur = 0.0, c0, D0
    hi, wit, unres = rho_max, None, math.inf
    cut = False
    if rho_max > 0 and late():
        return result(lo, (lo, hi), best, None, Dcur, cut=True)
    if rho_max > 0:
        st, cm, Dm, _, hm, wm = run(rho_max)
        if st == "cut":
            return result(lo, (lo, hi), best, None, Dcur, cut=True)
        if st == "ok":
            return result(rho_max, (rho_max, rho_max), cm, None, Dm)
        if st == "refuted":
            hi, wit = max(lo, hm), wm
        else:
            inconclusive += 1
            unres = rho_max
    gap_undecided = max(tol, _UNDECIDED_REL_TOL * (e + rho_max))
    while min(hi, unres) - lo > (gap_undecided if unres <= hi else tol):
        if late():
            cut = True
            break
        mid = 0.5 * (lo + min(hi, unres))
        st, cmid, Dmid, _, hmid, wmid = run(mid)
        if st == "cut":
            cut = True
            break
        if st == "ok":
            lo, best, Dcur = mid, cmid, Dmid
        elif st == "refuted":
            hi, wit = max(lo, hmid), wmid
        else:
            inconclusive += 1
            unres = mid
    return result(lo, (lo, hi), best, None, Dcur, wit, unres if unres < hi else None, cut)
