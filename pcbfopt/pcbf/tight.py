"""privacy "tight": the certified ball of method.md §5 with the computed drop (method.md §6.3).

ρ_tight = the largest ρ ≥ 0 with L(B(c, ρ + e)) − Δ_r ≥ level, e = d̄Δt + κ_n(δ1) (Lemma 1),
L the guaranteed lower bound of :func:`pcbfopt.pcbf.certify.certify_ball`, level = α b(z)
(budget "alpha") or b(z) − β (budget "beta"). Why it is a certificate: for ‖p(u) − c‖ ≤ ρ_tight,
y ∈ B(p(u), e) ⊆ B(c, ρ_tight + e) with probability ≥ 1 − δ1, so b(z♯) ≥ L ≥ level + Δ_r, and
b(z') ≥ b(z♯) − Δ_r with probability ≥ 1 − δ2 (Lemma 2): b(z') ≥ level with probability
≥ 1 − δ_f. Rigorous wherever Δ_r is certified (paper resampling; systematic without jitter).
With jitter (:mod:`pcbfopt.pcbf.jitter`): b(z') ≥ min(L, J), J the jittered bound over the cells
of the ball where the resampling can trigger, so the radius qualifies when both reach the level.
Δ_r is, by default, the worst case over the ball (:func:`delta_r_over_ball`, method.md §6.3: the
statement is then unconditional); ``delta_r="y0"`` takes the Certificates' Δ_r at z♯(y0)
(method.md §4.8), a statement conditional on y0.

Bisection: m(B(c, ρ + e)) = min of b♯ over the ball is non-increasing in ρ and the worst Δ_r
over it non-decreasing, so the set of ρ with m − max Δ_r ≥ level is an interval [0, ρ*]. Each
evaluation at ρ ends in one of three ways. "ok": a certificate with L ≥ level + Δ_r certifies
every ρ' ≤ ρ (a smaller ball's minimum is at least the larger one's, its worst Δ_r at most the
larger one's). "refuted": a point y of B(c, ρ + e) with b♯(y) < level + d, d ≤ every Δ_r a
ball holding y can be given (the constant Δ_r of "y0", 0 where nothing resamples, or Lemma 2 at
y itself for "ball"), or a pair (y_b, y_d) with b♯(y_b) − Δ_r(y_d) < level, refutes every ρ'
with B(c, ρ' + e) holding the point(s): ρ* < ρ'. "unknown": neither, after a second, finer try
(a spent cell budget, a gap straddling the target, a loose Δ_r bound) — such a radius is NOT
counted as failing; the bisection continues below it and counts it in ``inconclusive``. The
bracket [ρ_lo, ρ_hi] therefore means: ρ_lo qualified (the radius returned; never one that did
not), ρ_hi was refuted by ``witness`` or is rho_max, so ρ_lo ≤ ρ* ≤ ρ_hi; it is at most the
bisection's tolerance wide unless an evaluation was inconclusive. Since a higher level only
shrinks the set that qualifies, the radius is monotone in the level up to that tolerance
(tests/test_tight.py).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import effective_sample_size, update
from pcbfopt.params import check_point
from pcbfopt.pcbf.certify import (
    Certificate,
    _cell_prep,
    _check_cells,
    _check_tol,
    _children,
    _lse,
    _WeightCloud,
    certify_ball,
)
from pcbfopt.pcbf.common import _CH, _check_mode, _check_real, _check_zp, bound_kind
from pcbfopt.pcbf.jitter_ball import resampling_bound
from pcbfopt.pcbf.jitter_point import ResamplingBound, resampling_bound_at
from pcbfopt.pcbf.lemma1 import e_radius, kappa_n
from pcbfopt.pcbf.lemma2 import Delta_r
from pcbfopt.pcbf.resampling import E_pi_gamma, resampling_bound_kind, systematic_fp_slack
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.step import Certificates, certificates

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["DeltaRBall", "TightBall", "delta_r_over_ball", "tight_ball"]

#: Default bisection tolerance, relative to e + rho_max.
_REL_TOL = 1e-3
#: Cell budget of each worst-case Δ_r inside the bisection (a smaller budget: a looser, valid D).
_DR_CELLS = 600
#: Fractions of the segment from c to a refuting point where b♯ is evaluated.
_SEG = np.linspace(0.0, 1.0, 33)[1:]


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
    evaluations : certify_ball calls.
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
        }


def _delta_r_from_certs(certs: Certificates) -> tuple[float | None, str | None]:
    """Δ_r of the Certificates (conditional on their y0) or why there is none."""
    if certs.Delta_r is not None:
        return float(certs.Delta_r), None
    if certs.resampling_triggered:
        return None, "Delta_r_uncertified: resampling triggers at z♯(y0) and Lemma 2 gives no Δ_r"
    return None, "Delta_r_uncertified: the Certificates carry no finite Δ_r"


def tight_ball(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    *,
    centre: np.ndarray,
    level: float,
    rho_max: float,
    certs: Certificates | None = None,
    kind: str | None = None,
    tol: float | None = None,
    cert_tol: float = 1e-3,
    max_cells: int = 20_000,
    delta_r: str = "ball",
    deadline: float | None = None,
) -> TightBall:
    """ρ_tight = the largest ρ ∈ [0, rho_max] with L(B(centre, ρ + e)) − Δ_r ≥ level, by
    bisection (method.md §6.3 privacy "tight"; the module docstring proves the bracket).

    Parameters
    ----------
    z, pred : the belief and ``predict(z, sc, rng)``.
    sc : the scenario (e from d̄, Δt, δ1, Δ).
    x, t : x_k and t_k ≥ 0 (for the Certificates when ``certs`` is None).
    centre : (n,) c (ȳ for centre "chebyshev", the envelope point nearest p(u_nom) for
        "nominal"; the builder computes it).
    level : α b(z) (budget "alpha") or b(z) − β (budget "beta"), finite.
    rho_max : the largest radius of interest ≥ 0 (‖c − x_q‖ + env_r: beyond it the ball holds
        the whole envelope ball).
    certs : the step's Certificates (their mode; with ``delta_r="y0"`` their Δ_r, computed
        here when None).
    kind : the barrier's bound kind (default: the Certificates' ``bound``, else the scenario's).
    tol : stop when ρ_hi − ρ_lo ≤ tol (default 1e-3 (e + rho_max)), > 0.
    cert_tol, max_cells : each certify_ball's gap tolerance (nats) and cell budget.
    delta_r : "ball" (default, method.md §6.2 unconditional): at each ρ, Δ_r = the worst case over
        B(c, ρ + e) (:func:`delta_r_over_ball`; it is non-decreasing in ρ, so L − Δ_r stays
        non-increasing and the bisection's argument holds), ``conditional_on_y0`` False; "y0":
        the Certificates' Δ_r at z♯(y0) (method.md §4.8, conditional on y0: the real y may trigger a
        resampling y0 did not — tests/test_tight.py shows the boundary event failing then).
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
    x = check_point("x", x, n)
    t = _check_real("t", t, "a finite time >= 0", lo=0.0)
    c = check_point("centre", centre, n)
    level = _check_real("level", level, "a finite number")
    rho_max = _check_real("rho_max", rho_max, "a finite number >= 0", lo=0.0)
    if certs is not None and not isinstance(certs, Certificates):
        raise ParameterError.of("certs", type(certs).__name__, "None or a pcbfopt Certificates")
    if kind is None:
        kind = certs.bound if certs is not None else bound_kind(sc)
    else:
        kind = bound_kind(sc, None, kind)
    if certs is not None and certs.bound != kind:
        raise ParameterError.of("kind", kind, f"the Certificates' bound {certs.bound!r} "
                                "(their Δ_r is for that kind)")
    e = e_radius(sc.dbar, sc.dt, kappa_n(sc.privacy.delta1, sc.Delta, n))
    if tol is None:
        tol = _REL_TOL * (e + rho_max)
    else:
        tol = _check_real("tol", tol, "a finite number > 0")
        if not tol > 0:
            raise ParameterError.of("tol", tol, "a finite number > 0")
    cert_tol = _check_real("cert_tol", cert_tol, "a finite number > 0")
    if not cert_tol > 0:
        raise ParameterError.of("cert_tol", cert_tol, "a finite number > 0")

    if delta_r not in ("ball", "y0"):
        raise ParameterError.of("delta_r", delta_r, "'ball' or 'y0'")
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
            centre=c, radius=radius, bracket=(float(bracket[0]), float(bracket[1])), level=level,
            e=e, Delta_r=Dr, conditional_on_y0=delta_r == "y0",
            lower_bound=None if cert is None else float(cert.lower_bound), certificate=cert,
            evaluations=evals, seconds=time.perf_counter() - t0, reason=reason, tol=tol,
            inconclusive=inconclusive, witness=witness,
            unresolved=None if unresolved is None else float(unresolved), cut=cut,
        )

    # ---------------------------------------------------------------- one radius
    Dr0 = None
    if delta_r == "y0":
        if certs is None:
            certs = certificates(z, pred, sc, x, t, bound=kind)
        Dr0, why = _delta_r_from_certs(certs)
        if Dr0 is None:
            return result(None, (0.0, 0.0), None, why, None)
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
    while min(hi, unres) - lo > tol:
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


# ============================================================================ Δ_r over a ball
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


def _cell_delta_r(wc: _WeightCloud, lo: np.ndarray, hi: np.ndarray, R: float, sc: Scenario,
                  spec: tuple, d2: float) -> tuple[np.ndarray, np.ndarray]:
    """Upper bounds of Δ_r(y) over the cells [lo, hi] ∩ B(0, R) (module docstring of
    :func:`delta_r_over_ball`), and whether each cell can trigger. Vectorised over cells and
    particles."""
    ob = sc.observer
    Nfull, N0 = wc.N_belief, ob.N0  # the belief's N (the observer's resample uses it)
    cp = _cell_prep(wc, lo, hi, R)
    L0, dp, dm = cp["L0"], cp["dp"], cp["dm"]
    K = L0.shape[0]
    up, dn = L0 + dp, L0 - dm
    lw_hi = up - _lse(dn)[:, None] + math.log1p(_WREL)  # log w♯_j(y) ≤, on the cell
    lw_hi = np.minimum(lw_hi, 0.0)  # w♯ ≤ 1: also keeps exp(2 lw_hi) from overflowing
    lw_lo = dn - _lse(up)[:, None] - math.log1p(_WREL)  # ≥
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
    terms, comb, nterms = spec
    F = int(round(ob.fresh * Nfull))
    Mk = Nfull - F
    if ob.resampling == "paper":
        # w_eff(y) = Σ of the N_eff(y) ≥ k_lo largest w♯(y) ≥ Σ of the k_lo largest w_lo
        k_lo = np.maximum(neff_lo[k], 1.0).astype(np.int64)
        srt = -np.sort(-np.exp(lw_lo), axis=1)
        cs = np.cumsum(srt, axis=1)
        weff_lo = cs[np.arange(k.size), np.minimum(k_lo, wc.N) - 1]
        caps = np.floor((1.0 + 1e-12) * (1.0 + _WREL) * Nfull * np.exp(lw_hi)
                        / weff_lo[:, None])
        caps = np.minimum(caps, float(Nfull))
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
        tau = 1e-9 * max(Mk, 1)
        caps = np.minimum(np.floor(Mk * np.exp(lw_hi) + tau) + 1.0, float(Mk))
        # every y keeps c_j ≥ ⌈M w♯_j(y) − τ⌉ − 1 ≥ floors (systematic_count_bounds' lo)
        floors = np.minimum(np.maximum(np.ceil(Mk * np.exp(lw_lo) - tau) - 1.0, 0.0), caps)
        R_units = np.maximum(Mk - floors.sum(axis=1), 0.0)[:, None]
        caps = caps - floors  # the extra units a particle may take
        Cmax = float(Mk)
    lse_up, lse_dn = _lse(up), _lse(dn)
    lS_lo = {nu: _lse(dn + wc.LK[_CH[nu]][None, :]) - lse_up for nu in terms}  # log S_ν ≥
    active = {nu: np.ones(k.size, dtype=bool) for nu in terms}
    if comb == "max" and len(terms) > 1:
        # the active term at y maximises C_ν − log S_ν(z♯(y)): a term whose largest value on
        # the cell is below another's least cannot be it
        lS_hi = {nu: _lse(up + wc.LK[_CH[nu]][None, :]) - lse_dn for nu in terms}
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
            rest = F * E + (math.sqrt(F * math.log(nterms / d2) / 2.0) if F > 0 else 0.0)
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
    c = check_point("centre", centre, n)
    R = _check_real("radius", radius, "a finite number >= 0", lo=0.0)
    tol = _check_tol(tol)
    max_cells = _check_cells(max_cells)
    if target is not None:
        target = _check_real("target", target, "None or a finite number")
    for name, arr in (("pred.a", pred.a), ("pred.M", pred.M), ("pred.c", pred.c)):
        if not np.all(np.isfinite(arr[z.support])):
            raise ParameterError(f"{name} has non-finite values at particles with w > 0: "
                                 "finite only", name)
    ob, pv = sc.observer, sc.privacy
    d2 = pv.delta2
    if ob.resampling == "systematic":
        d2 = d2 - systematic_fp_slack(z.N, z.N - int(round(ob.fresh * z.N)))
    spec = _terms_of(mode, ob.resampling, kind)
    wc = _WeightCloud(z, pred, sc, c)
    per = max(1, 2_000_000 // max(1, wc.N * (n + 2)))

    def bounds(lo_, hi_):
        out_v, out_c = [], []
        for k0 in range(0, lo_.shape[0], per):
            v, cn = _cell_delta_r(wc, lo_[k0:k0 + per], hi_[k0:k0 + per], R, sc, spec,
                                  max(d2, 1e-300))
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
    while True:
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
        # under a deadline at most 16 parents (and one chunk) at a time: the clock is looked
        # at between
        B = int(min(v.size, room, 64 if deadline is None else max(1, min(16, per // 2**n))))
        sel = np.argsort(-v)[:B]
        keep = np.ones(v.size, dtype=bool)
        keep[sel] = False
        clo, chi = _children(lo[sel], hi[sel], R)
        cv, ccan = bounds(clo, chi)
        cells += clo.shape[0]
        lo, hi = np.concatenate([lo[keep], clo]), np.concatenate([hi[keep], chi])
        v, can = np.concatenate([v[keep], cv]), np.concatenate([can[keep], ccan])
    ever_can = bool(can.any()) or retired_can
    if jitter and ever_can:
        return result(None, True, 0.0, None, cells,
                      "Delta_r_uncertified: resampling can trigger on the ball and Lemma 2 has "
                      "no bound for jittered copies")
    if ob.resampling == "systematic" and ever_can and not d2 > 0:
        return result(None, True, 0.0, None, cells,
                      f"Delta_r_uncertified: delta2 = {pv.delta2} is below the floating-point "
                      "slack")
    D = max(float(v.max()) if v.size else -math.inf, retired)
    if not ever_can:
        D, best = 0.0, 0.0
    return result(float(D), ever_can, min(best, D), yw, cells)
