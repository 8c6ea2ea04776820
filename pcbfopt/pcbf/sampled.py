"""The sampled certificate of one step (SPEC §I "sampled"): draws of the observer's whole step
and the a-posteriori check :func:`verify_step`.

The event of one step is E = {b(z_{k+1}) ≥ level}, z_{k+1} the observer's *whole* step — the
Bayesian update z♯(y) and then its resampling with its real scheme (paper or systematic, with
jitter and fresh particles) — after the observation y = x_k + Δt(u + d) + ξ, ξ ~ N(0, Δ), d from a
stated law. One draw ω = (ξ, d, the resampling's random numbers). The statement of
:func:`verify_step`: with confidence ``confidence`` over its M draws, P[E | z_k, u] ≥ p_lo, and
the step is verified iff p_lo ≥ 1 − δ_f. It holds for any u (not only the step program's), under
the stated law of d, and for the observer as configured in the scenario.

level = α b(z) (budget ``"alpha"``) or b(z) − β (budget ``"beta"``), b the scenario's bound kind.
The scenario constraints of SPEC §I step 1 (:func:`sampled_rows`) linearise b♯ at K draws made at
u_nom; the solve with bounded re-solves is :func:`pcbfopt.program.sampled.solve_sampled` (a
program needs the builder, which is above this layer).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import beta as _beta

from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import barrier, log_kernel_matrix
from pcbfopt.observer.filter import resample, update
from pcbfopt.params import check_point
from pcbfopt.pcbf.common import _check_real, _check_unit, _check_zp, bound_kind
from pcbfopt.pcbf.sharp import _barrier_of_rows, _sharp_rows, barrier_sharp_gradient
from pcbfopt.pcbf.theorem2 import delta_f as _delta_f

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = [
    "DISTURBANCES",
    "StepDraws",
    "Verification",
    "clopper_pearson_lower",
    "draw_steps",
    "sampled_level",
    "sampled_rows",
    "verdict",
    "verify_step",
]

#: Laws of the disturbance d of one draw (SPEC §I): uniform in the ball d̄𝔹, the first-order
#: worst case −d̄ ∇b♯/‖∇b♯‖, or none (d = 0).
DISTURBANCES = ("uniform", "worst", "none")
_SEED_HI = 2**63 - 1


# ============================================================================ statistics
def clopper_pearson_lower(k: int, n: int, confidence: float) -> float:
    """One-sided Clopper–Pearson lower bound p_lo on a binomial proportion (SPEC §I step 2).

    p_lo = Beta⁻¹(1 − confidence; k, n − k + 1), 0 when k = 0: the p at which
    P[Bin(n, p) ≥ k] = 1 − confidence, so P[p_lo ≤ p] ≥ confidence for every p (exact, not
    asymptotic). One-sided: all of 1 − confidence in the lower tail.
    """
    for name, v in (("k", k), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ParameterError.of(name, v, "an integer")
    k, n = int(k), int(n)
    if n < 1:
        raise ParameterError.of("n", n, "an integer >= 1")
    if not 0 <= k <= n:
        raise ParameterError.of("k", k, f"an integer 0 <= k <= n = {n}")
    conf = _check_unit("confidence", confidence)
    return 0.0 if k == 0 else float(_beta.ppf(1.0 - conf, k, n - k + 1))


# ============================================================================ results
@dataclass(frozen=True, eq=False)
class StepDraws:
    """K draws of the observer's whole step at one u (:func:`draw_steps`).

    y (K, n) the observations x + Δt(u + d) + ξ; d (K, n), xi (K, n) their parts; seeds (K,)
    the seed of each draw's resampling generator (``np.random.default_rng(seed)``);
    b_sharp (K,) b♯(y_i) = b(z♯(y_i)); b_next (K,) b(z'_i), the barrier after the resampling
    (b_sharp itself where it did not trigger); resampled (K,) whether it triggered;
    grad (K, n) ∇b♯(y_i) (None unless asked for); u the control, kind the bound kind.
    """

    u: np.ndarray
    y: np.ndarray
    d: np.ndarray
    xi: np.ndarray
    seeds: np.ndarray
    b_sharp: np.ndarray
    b_next: np.ndarray
    resampled: np.ndarray
    grad: np.ndarray | None
    disturbance: str
    kind: str

    @property
    def K(self) -> int:
        return int(self.y.shape[0])

    @property
    def loss(self) -> np.ndarray:
        """r_i = b♯(y_i) − b(z'_i), the resampling loss of each draw (0 where not triggered)."""
        return self.b_sharp - self.b_next


@dataclass(frozen=True)
class Verification:
    """The a-posteriori check of one step's u (SPEC §I step 2, ``Verification``).

    verified : p_lo ≥ 1 − δ_f.
    p_hat, p_lo : c/M and the one-sided Clopper–Pearson lower bound at ``confidence``.
    draws, failures : M and M − c (c = #{b(z'_i) ≥ level}).
    rounds : the solves it took (1 for a plain :func:`verify_step`); margin the final margin of
        the scenario constraints (0 for a plain check), margins the margin of every round.
    seconds : wall time. level, confidence, delta_f : the event's level, the confidence of
        p_lo, δ_f = 1 − (1 − δ1)(1 − δ2). disturbance : the law of d the claim holds under.
    The statement: with confidence ``confidence`` over the draws, P[b(z') ≥ level | z, u] ≥ p_lo.
    """

    verified: bool
    p_hat: float
    p_lo: float
    draws: int
    failures: int
    rounds: int
    margin: float
    seconds: float
    level: float
    confidence: float
    delta_f: float
    disturbance: str
    margins: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict (non-finite numbers as None)."""
        out = asdict(self)
        out["margins"] = list(self.margins)
        for k, v in out.items():
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = None
        return out


# ============================================================================ validation
def _privacy_option(sc: Scenario, name: str, default):
    """``sc.privacy.<name>`` where the scenario has that option, else the SPEC §I default."""
    v = getattr(sc.privacy, name, None)
    return default if v is None else v


def _check_count(name: str, v: object, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or int(v) < lo:
        raise ParameterError.of(name, v, f"an integer >= {lo}")
    return int(v)


def _check_disturbance(sc: Scenario, v: object) -> str:
    if v is None:
        v = _privacy_option(sc, "disturbance", "uniform")
    if v not in DISTURBANCES:
        raise ParameterError.of("disturbance", v, "one of " + ", ".join(map(repr, DISTURBANCES)))
    return str(v)


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "a numpy.random.Generator (seeded by the caller)")
    return rng


def _check_step(z, pred, sc, x, t, u) -> tuple[np.ndarray, float, np.ndarray]:
    _check_zp(z, pred, sc)
    x = check_point("x", x, sc.n)
    t = _check_real("t", t, "a finite time >= 0", lo=0.0)
    u = check_point("u", u, sc.n)
    return x, t, u


def sampled_level(z: Belief, sc: Scenario, kind: str | None = None) -> float:
    """level = α b(z) (``budget="alpha"``) or b(z) − β (``budget="beta"``) (SPEC §I), from the
    scenario's ``[privacy]`` options; b the barrier of ``kind`` (default the scenario's)."""
    pv = sc.privacy
    b = barrier(z, sc, bound_kind(sc, None, kind))
    if pv.budget == "beta":
        return b - float(pv.beta)
    return pv.alpha * b


# ============================================================================ the draws
def _sharp_and_neff(z: Belief, pred: Prediction, Y: np.ndarray, sc: Scenario, kind: str):
    """b♯(y_i) (as :func:`~pcbfopt.pcbf.sharp.barrier_sharp`) and q_i = (1 + 1e-9)/Σ_j w♯_j²
    (N_eff(z♯(y_i)) = ⌊q_i⌋, SPEC §B) from one evaluation of the likelihoods per chunk."""
    L4 = log_kernel_matrix(z.x, z.r, z.t, sc)
    bs = np.empty(Y.shape[0])
    q = np.empty(Y.shape[0])
    for sl, lw in _sharp_rows(z, pred, Y):
        bs[sl] = _barrier_of_rows(lw, L4, sc, kind)
        m = lw.max(axis=1, keepdims=True)
        e = np.exp(lw - m)
        s1 = e.sum(axis=1)
        q[sl] = (1.0 + 1e-9) * s1 * s1 / np.einsum("kj,kj->k", e, e)
    return bs, q


def draw_steps(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u: np.ndarray,
    K: int,
    rng: np.random.Generator,
    disturbance: str | None = "uniform",
    *,
    gradient: bool = False,
    kind: str | None = None,
) -> StepDraws:
    """K independent draws of the observer's whole step after y = x + Δt(u + d) + ξ (SPEC §I).

    ξ_i ~ N(0, Δ); d_i from ``disturbance``: ``"uniform"`` in the ball d̄𝔹, ``"worst"``
    d_i = −d̄ ∇b♯(y⁰_i)/‖∇b♯(y⁰_i)‖ at the drawn y⁰_i = x + Δt u + ξ_i (0 where the gradient is
    0), ``"none"`` d = 0. Then the observer's update z♯(y_i) and its resampling (its real scheme:
    :func:`pcbfopt.observer.filter.update` and :func:`~pcbfopt.observer.filter.resample`, with
    the draw's own generator ``default_rng(seeds[i])``), and b(z'_i) with the bound ``kind``
    (default the scenario's). ``t`` is t_k: the step's law does not depend on it (kept so that
    every per-step call takes (x, t, u)).

    Vectorised over draws: b♯(y_i) and N_eff(z♯(y_i)) for all K at once (one likelihood
    evaluation per chunk of draws). Only the draws whose N_eff can reach N0 call update and
    resample, one call each (the resampling is per draw); for the others z' = z♯ and
    b(z'_i) = b♯(y_i). ``gradient`` also returns ∇b♯(y_i) (for :func:`sampled_rows`).
    Random numbers, all from ``rng`` in this order: ξ (K, n), d's direction (K, n) and radius
    (K,) (uniform only), the K resampling seeds.
    """
    x, t, u = _check_step(z, pred, sc, x, t, u)
    K = _check_count("K", K)
    rng = _check_rng(rng)
    disturbance = _check_disturbance(sc, disturbance)
    kind = bound_kind(sc, None, kind)
    n, dt, dbar = sc.n, sc.dt, sc.dbar
    ob = sc.observer
    chol = np.linalg.cholesky(ob.Delta)
    xi = rng.standard_normal((K, n)) @ chol.T
    y0 = x + dt * u + xi
    if disturbance == "uniform":
        g = rng.standard_normal((K, n))
        nrm = np.linalg.norm(g, axis=1, keepdims=True)
        rad = dbar * rng.random(K) ** (1.0 / n)
        d = g / np.where(nrm > 0, nrm, 1.0) * rad[:, None]
    elif disturbance == "worst":
        gw = np.asarray(barrier_sharp_gradient(z, pred, y0, sc, kind=kind)).reshape(K, n)
        nrm = np.linalg.norm(gw, axis=1, keepdims=True)
        d = np.where(nrm > 0, -dbar * gw / np.where(nrm > 0, nrm, 1.0), 0.0)
    else:
        d = np.zeros((K, n))
    seeds = rng.integers(0, _SEED_HI, size=K, dtype=np.int64)
    y = y0 + dt * d
    b_sharp, q = _sharp_and_neff(z, pred, y, sc, kind)
    b_next = b_sharp.copy()
    resampled = np.zeros(K, dtype=bool)
    # triggered iff ⌊q⌋ ≤ N0 iff q < N0 + 1; the band 1e-10 covers the rounding of q here
    # against the update's own weights (resample decides on those).
    maybe = np.flatnonzero(q < (ob.N0 + 1.0) * (1.0 + 1e-10))
    for i in maybe:
        zs = update(z, pred, y[i], sc)
        z1 = resample(zs, sc, np.random.default_rng(int(seeds[i])), y=y[i])
        if z1 is not zs:
            resampled[i] = True
            b_next[i] = barrier(z1, sc, kind)
    grad = None
    if gradient:
        grad = np.asarray(barrier_sharp_gradient(z, pred, y, sc, kind=kind)).reshape(K, n)
    return StepDraws(
        u=u, y=y, d=d, xi=xi, seeds=seeds, b_sharp=b_sharp, b_next=b_next, resampled=resampled,
        grad=grad, disturbance=disturbance, kind=kind,
    )


# ============================================================================ the rows (step 1)
def sampled_rows(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray,
    rng: np.random.Generator,
    K: int = 200,
    *,
    level: float | None = None,
    margin: float = 0.0,
    disturbance: str | None = None,
    kind: str | None = None,
) -> tuple[np.ndarray, np.ndarray, StepDraws]:
    """The scenario constraints of SPEC §I step 1 as rows ``G u ≤ h`` (G (K, n), h (K,)).

    K draws ω_i at u_nom (common random numbers: the same ω_i for every u), r_i the resampling
    loss b♯(y_i) − b(z'_i) of draw i, and the constraint linear in u

        b♯(y_i) + Δt ∇b♯(y_i)ᵀ(u − u_nom) − r_i − margin ≥ level,

    i.e. G_i = −Δt ∇b♯(y_i), h_i = b(z'_i) − Δt ∇b♯(y_i)ᵀ u_nom − margin − level. ``level``
    None takes :func:`sampled_level`. Returns (G, h, the draws).
    """
    x, t, u_nom = _check_step(z, pred, sc, x, t, u_nom)
    margin = _check_real("margin", margin, "a finite number >= 0", lo=0.0)
    kind = bound_kind(sc, None, kind)
    if level is None:
        level = sampled_level(z, sc, kind)
    level = _check_real("level", level, "a finite number (the event's level) or None")
    dr = draw_steps(z, pred, sc, x, t, u_nom, K, rng, disturbance, gradient=True, kind=kind)
    assert dr.grad is not None
    G = -sc.dt * dr.grad
    h = dr.b_next - sc.dt * (dr.grad @ u_nom) - margin - level
    return G, h, dr


# ============================================================================ the check (step 2)
def verify_step(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    *,
    x: np.ndarray,
    t: float,
    u: np.ndarray,
    rng: np.random.Generator,
    M: int = 500,
    confidence: float = 0.99,
    level: float | None = None,
    disturbance: str | None = None,
    kind: str | None = None,
) -> Verification:
    """The a-posteriori check of any control u for one step (SPEC §A ``po.verify_step``, §I 2).

    M fresh draws of the observer's whole step at u (:func:`draw_steps`), c = #{b(z'_i) ≥ level},
    p̂ = c/M, p_lo = the one-sided Clopper–Pearson lower bound at ``confidence``
    (:func:`clopper_pearson_lower`); verified iff p_lo ≥ 1 − δ_f, δ_f = 1 − (1 − δ1)(1 − δ2)
    from the scenario. ``level`` None: α b(z) or b(z) − β (:func:`sampled_level`).
    ``disturbance`` None: the scenario's (``"uniform"`` when it has none). The statement, under
    that law of d and against the observer as configured: with confidence ``confidence`` over
    the draws, P[b(z') ≥ level | z, u] ≥ p_lo. With M draws p_lo ≤ (1 − confidence)^{1/M}, so
    a check can only succeed when that is ≥ 1 − δ_f (M ≥ 230 at the defaults).
    """
    t0 = time.perf_counter()
    x, t, u = _check_step(z, pred, sc, x, t, u)
    M = _check_count("M", M)
    conf = _check_unit("confidence", confidence)
    disturbance = _check_disturbance(sc, disturbance)
    kind = bound_kind(sc, None, kind)
    if level is None:
        level = sampled_level(z, sc, kind)
    level = _check_real("level", level, "a finite number (the event's level) or None")
    rng = _check_rng(rng)
    dr = draw_steps(z, pred, sc, x, t, u, M, rng, disturbance, kind=kind)
    return verdict(dr, level, conf, sc, t0=t0)


def verdict(
    draws: StepDraws,
    level: float,
    confidence: float,
    sc: Scenario,
    *,
    rounds: int = 1,
    margins: tuple[float, ...] = (0.0,),
    t0: float | None = None,
) -> Verification:
    """The :class:`Verification` of fresh ``draws`` at ``level`` (SPEC §I step 2): c =
    #{b(z'_i) ≥ level}, p_lo = :func:`clopper_pearson_lower` (c, M, ``confidence``), verified iff
    p_lo ≥ 1 − δ_f. ``margins`` the margin of every round so far (the last is ``margin``);
    ``t0`` the ``time.perf_counter()`` the seconds count from (default: now)."""
    if not isinstance(draws, StepDraws):
        raise ParameterError.of("draws", type(draws).__name__, "the StepDraws of draw_steps")
    conf = _check_unit("confidence", confidence)
    level = _check_real("level", level, "a finite number (the event's level)")
    t0 = time.perf_counter() if t0 is None else t0
    disturbance, margin = draws.disturbance, (margins[-1] if margins else 0.0)
    b_next = draws.b_next
    M = int(b_next.shape[0])
    c = int(np.count_nonzero(b_next >= level))
    p_lo = clopper_pearson_lower(c, M, conf)
    df = _delta_f(sc.privacy.delta1, sc.privacy.delta2)
    return Verification(
        verified=bool(p_lo >= 1.0 - df), p_hat=c / M, p_lo=p_lo, draws=M, failures=M - c,
        rounds=rounds, margin=float(margin), seconds=time.perf_counter() - t0, level=float(level),
        confidence=conf, delta_f=df, disturbance=disturbance, margins=tuple(margins),
    )
