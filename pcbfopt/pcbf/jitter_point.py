"""The jittered resampling bound at one observation y: the kernels, the deviation and the counts.

A rigorous lower bound on b(z') after resampling with jitter (the observer that cannot freeze).

Lemma 2 bounds the resampling's drop for exact copies only. With jitter the copies' intents are
θ'_j = R(θ_{a_j} + σ ⊙ ε_j), ε_j ~ N(0, I) independent of everything the agent does, σ = jitter ×
the prior's standard deviation per coordinate (R/√(n+2) for x, width/√12 for r and t), R the
observer's map into Θ (1-D reflection for r and t; for x the radial reflection ‖v‖ ↦ 2R − ‖v‖,
a draw beyond 2R to the origin). So, as the observation noise in Lemma 1, the jitter (and the
fresh draws θ ~ π) can be bounded with probability:

1. kernels (per particle, per term f ∈ {γ_x, γ_r, γ_t, Γ}, f ∈ [0, 1]): upper bounds
   f̃ ≥ E_ε f(R(θ + σ ⊙ ε)) and f̃₂ ≥ E_ε f²(R(θ + σ ⊙ ε)) (:func:`kernel_bounds`): the Gaussian
   closed form for a kernel e^{−(v − m*)²/(4s²)} against N(m, σ²),
       G(m) = sqrt(2s²/(2s² + σ²)) e^{−(m − m*)²/(4s² + 2σ²)}      (per coordinate),
   f² being the same kernel with s → s/√2; for x, f̃ = min(1, G + P[out]) (valid for any map
   that is the identity on Θ, f ≤ 1), P[out] = P[‖x + σε‖ > R] exact for n = 3 and bounded for
   n = 2; for r and t the exact folded (reflected) density; Γ = Π_ν γ_ν exactly factorises.
2. Bennett's inequality over the N independent terms (copies and fresh particles):
   P[N S_f(z') ≥ M_f + t] ≤ δ with M_f = Σ_i c_i f̃(θ_i) + N_f E_π[f], V_f = Σ_i c_i f̃₂(θ_i) +
   N_f E_π[f²] and t the least t with V_f h(t/V_f) ≥ ℓ, h(u) = (1 + u) log(1 + u) − u,
   ℓ = log(1/δ) (Bennett: P[Σ(X − EX) ≥ t] ≤ exp(−V h(t/V)) for X ≤ EX + 1, Σ Var X ≤ V, and
   Var X ≤ E X²). It is never above Bernstein's t = ℓ/3 + sqrt(ℓ²/9 + 2 V_f ℓ) (derived from it)
   and much below where V_f is small: Bernstein's range term alone, 2ℓ/3 ≈ 3.1 for δ = 0.01,
   caps the certified b(z') near C − log(3.1/N) however far the copies are from θ*. Where the
   mean itself is far below one count, Markov's P[N S_f ≥ M_f/δ] ≤ δ is tighter still (any
   bound valid at level δ may be taken, the choice being made before the draws):
   t = min(t_Bennett, M_f (e^ℓ − 1)); and where the copies are far from θ*, the copies'
   tails (:mod:`pcbfopt.pcbf.jitter_tail`: truncation at τ, each copy's P[f(θ') > τ] by
   Chernoff on its moments; at exact counts through ``t_alt`` of :func:`bound_from_sums`,
   over a cell's count boxes through :class:`BoxTails`).
3. the counts c_i: for every offset U of systematic resampling they lie in the integer boxes
   [⌊N_k w_i⌋, ⌈N_k w_i⌉] (:func:`pcbfopt.pcbf.resampling.systematic_count_bounds`), Σ c_i = N_k,
   and over a cell of y the boxes widen with the cell's weight intervals; M_f and V_f are each
   maximised over the boxes greedily (largest value first: the exact maximum of a linear
   function over such a box set). The paper scheme's counts are deterministic at a point, and
   bounded by caps on a cell.
4. b(z') ≥ C_f − log Ū_f − γ, Ū_f = (M_f + t_f)/N, for the term f of the bound kind (kind
   "sound": the best f, the Ū_f fixed before the jitter is drawn so the choice costs no union
   bound; "joint": Γ; "paper": the three marginals, δ/3 each).

At one y (:func:`resampling_bound_at`, the weights w♯(y) given): P_{jitter, fresh}[b(z') ≥
value] ≥ 1 − δ for every offset U; Lemma 2's Δ_r uses it (:mod:`pcbfopt.pcbf.lemma2`). The bound
over a ball of y (:mod:`pcbfopt.pcbf.jitter_ball`) takes steps 1, 2 and 4 from here with step 3's
counts over cells; :mod:`pcbfopt.pcbf.jitter` composes the one-step certificate and is where the
public names are imported from.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import ndtr

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import bounds_from_log_S, log_kernel_matrix
from pcbfopt.observer.filter import prior_std
from pcbfopt.pcbf.common import _CH, _check_unit, bound_kind
from pcbfopt.pcbf.resampling import (
    E_pi_gamma,
    _copies,
    _E_gamma_x,
    _erf_diff,
    systematic_count_bounds,
    systematic_fp_slack,
)

if TYPE_CHECKING:
    from types import ModuleType

    from pcbfopt.observer.belief import Belief
    from pcbfopt.scenario import Scenario

__all__ = [
    "JitterKernels", "ResamplingBound", "kernel_bounds", "p_out_ball", "folded_kernel_mean",
    "E_pi_square", "E_pi_power", "block_constants", "block_log_moment", "out_log_moment",
    "bernstein_t", "bennett_t", "deviation_t", "fresh_tail", "greedy_max",
    "resampling_bound_at", "belief_kernels", "kind_kernels", "bound_from_sums",
    "moments_from_sums", "term_ceilings", "BoxTails", "tail_deviation", "largest_level",
]

_TERM_ORDER = ("joint", "x", "r", "t")  # ties as in the sound bound
_SLACK = 1e-9  # relative slack on every kernel bound (rounding of the closed forms; relative,
#               not absolute: an absolute 1e-12 per copy alone capped the certifiable b(z') near 22)


# ============================================================================ 1. kernels
def p_out_ball(alpha: np.ndarray, b: float, n: int) -> np.ndarray:
    """P[‖α e₁ + ε‖ > b], ε ~ N(0, I_n), upper bounds (n = 3: exact; n = 2: a bound).

    n = 3 (noncentral χ with 3 degrees of freedom): Q(b − α) + Q(b + α) + (φ(b − α) −
    φ(b + α))/α, limit 2Q(b) + 2bφ(b) at α = 0. n = 2: min(e^{−(b−α)²/2} (b ≥ α; the Rayleigh
    tail of ‖ε‖ ≥ b − α), the n = 3 value) — a coordinate more only lengthens the vector.
    """
    a = np.asarray(alpha, dtype=np.float64)
    phi = lambda v: np.exp(-0.5 * v * v) / math.sqrt(2.0 * math.pi)  # noqa: E731
    small = a < 1e-6
    asafe = np.where(small, 1.0, a)
    p3 = ndtr(a - b) + ndtr(-b - a) + (phi(b - asafe) - phi(b + asafe)) / asafe
    p3 = np.where(small, 2.0 * ndtr(-b) + 2.0 * b * phi(b) + 1e-9 * a, p3)
    p3 = np.clip(p3, 0.0, 1.0)
    if n == 3:
        return p3
    ray = np.where(b >= a, np.exp(-0.5 * np.maximum(b - a, 0.0) ** 2), 1.0)
    return np.minimum(ray, p3)


#: The λ of :func:`out_log_moment`, as fractions of the way from its λ_min to 1.
_LAMBDAS: tuple[float, ...] = (0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9)


def block_constants(sigma: float, s: float, n: int,
                    ks: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """The per-k constants of :func:`block_log_moment` for a block of dimension n, jitter σ and
    kernel width s: (log (a/(a + σ²))^{n/2}, 1/(2a + 2σ²)) (K,) of G_k, a = 2s²/k, and
    (−k(1 − λ)/(4s²), −(n/2) log(1 − 2c)) (K, B) of H_k at the λ of :data:`_LAMBDAS`
    (:func:`out_log_moment`)."""
    K, B = len(ks), len(_LAMBDAS)
    lgc, lgq = np.empty(K), np.empty(K)
    coef, cterm = np.empty((K, B)), np.empty((K, B))
    for i, k in enumerate(ks):
        a = 2.0 * s * s / k
        lgc[i] = 0.5 * n * math.log(a / (a + sigma * sigma))
        lgq[i] = 1.0 / (2.0 * a + 2.0 * sigma * sigma)
        lam_min = k * sigma * sigma / (2.0 * s * s + k * sigma * sigma)
        for b, frac in enumerate(_LAMBDAS):
            lam = lam_min + (1.0 - lam_min) * frac
            c = k * (1.0 - lam) * sigma * sigma / (4.0 * lam * s * s)
            coef[i, b] = -k * (1.0 - lam) / (4.0 * s * s)
            cterm[i, b] = -0.5 * n * math.log1p(-2.0 * c)
    return lgc, lgq, coef, cterm


def out_log_moment(D: np.ndarray, sigma: float, s: float, n: int, k: float) -> np.ndarray:
    """log H_k ≥ log E[h(‖ε‖)^k], h(ρ) = e^{−(D − σρ)₊²/(4s²)}, ε ~ N(0, I_n): what a kernel
    of width s at distance D from the copy can be worth on the draws its jitter σε leaves Θ
    (the map into Θ moves a draw no farther from the copy than the draw itself, step 1).
    (D − σρ)₊² ≥ (1 − λ)D² − (1/λ − 1)σ²ρ² for λ ∈ (0, 1), and E e^{cρ²} =
    (1 − 2c)^{−n/2} (χ²_n, c < ½), so H_k = e^{−k(1−λ)D²/(4s²)} (1 − 2c)^{−n/2},
    c = k(1 − λ)σ²/(4λs²), at the best λ of a grid above λ_min = kσ²/(2s² + kσ²) (where c = ½)."""
    _, _, coef, cterm = block_constants(sigma, s, n, (float(k),))
    D2 = np.asarray(D, dtype=np.float64) ** 2
    return _log_H(D2.reshape(-1), coef, cterm)[0].reshape(D2.shape)


def _log_H(D2: np.ndarray, coef: np.ndarray, cterm: np.ndarray) -> np.ndarray:
    """(K, m): log H_k of :func:`out_log_moment` at squared distances D2 (m,) from the
    constants (coef, cterm) (K, B) of :func:`block_constants`: the best λ of the grid."""
    return np.min(coef[:, :, None] * D2[None, None, :] + cterm[:, :, None], axis=1)


def block_log_moment(D: np.ndarray, p_out: np.ndarray, sigma: float, s: float, n: int,
                     k: float | tuple[float, ...]) -> np.ndarray:
    """log of min(1, (G_k + min(P[out], H_k))(1 + 1e-9)) ≥ log E γ(θ')^k for one coordinate block
    of dimension n (step 1): G_k = (a/(a + σ²))^{n/2} e^{−D²/(2a + 2σ²)}, a = 2s²/k,
    the draws that stay in Θ (exact for the unreflected Gaussian); H_k
    (:func:`out_log_moment`) or P[out] (γ ≤ 1) for those that leave it. ``k`` one power
    (the result shaped as D) or a tuple of them (one row each). (The compiled
    :func:`pcbfopt._compiled.sampled.tail_table` computes the same from
    :func:`block_constants`.)"""
    ks = k if isinstance(k, tuple) else (float(k),)
    lgc, lgq, coef, cterm = block_constants(sigma, s, n, ks)
    D2 = np.asarray(D, dtype=np.float64).reshape(-1) ** 2
    lg = lgc[:, None] - D2[None, :] * lgq[:, None]
    with np.errstate(divide="ignore"):
        lo = np.minimum(np.log(np.asarray(p_out, dtype=np.float64).reshape(-1))[None, :],
                        _log_H(D2, coef, cterm))
    out = np.minimum(np.logaddexp(lg, lo) + math.log1p(_SLACK), 0.0)
    return out if isinstance(k, tuple) else out[0].reshape(np.shape(D))


def folded_kernel_mean(m: np.ndarray, lo: float, hi: float, sigma: float, s: float,
                       star: float) -> np.ndarray:
    """Upper bound of E e^{−(u − star)²/(4s²)}, u = the reflection into [lo, hi] of
    v ~ N(m, σ²) (the observer's ``_reflect``), by its exact folded density.

    u has density Σ_k N(u; m − 2kL, σ²) + N(u; 2lo + 2L(k+1) − m, σ²) on [lo, hi], L = hi − lo
    (the images of v ∈ [lo + 2kL, lo + (2k+1)L] and of [lo + (2k+1)L, lo + 2(k+1)L]); each term
    is the Gaussian product G(m_img) N(u; μ', σ'²), σ'² = 2s²σ²/(2s² + σ²), μ' = (2s² m_img +
    σ² star)/(2s² + σ²), integrated over [lo, hi] by erf. Images k ∈ [−K, K]; the mass of v
    outside the range they cover is added (the kernel is ≤ 1).
    """
    m = np.asarray(m, dtype=np.float64)
    L = hi - lo
    if sigma == 0.0:
        return np.exp(-((m - star) ** 2) / (4.0 * s * s))
    K = int(math.ceil(8.0 * sigma / (2.0 * L))) + 1
    k = np.arange(-K, K + 1, dtype=np.float64)
    imgs = np.concatenate([m[:, None] - 2.0 * k[None, :] * L,
                           2.0 * lo + 2.0 * L * (k[None, :] + 1.0) - m[:, None]], axis=1)
    tau = 2.0 * s * s
    G = math.sqrt(tau / (tau + sigma * sigma)) * np.exp(-((imgs - star) ** 2)
                                                        / (2.0 * tau + 2.0 * sigma * sigma))
    sp = math.sqrt(tau * sigma * sigma / (tau + sigma * sigma))
    mu = (tau * imgs + sigma * sigma * star) / (tau + sigma * sigma)
    mass = _normal_mass((lo - mu) / sp, (hi - mu) / sp)
    tail = ndtr((lo - 2.0 * K * L - m) / sigma) + ndtr((m - lo - 2.0 * (K + 1) * L) / sigma)
    return np.minimum(1.0, ((G * mass).sum(axis=1) + tail) * (1.0 + _SLACK))


def _normal_mass(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Φ(b) − Φ(a), b ≥ a, without cancellation in either tail (relative accuracy): as
    Φ(−a) − Φ(−b) where a ≥ 0 (both in the upper tail), else Φ(b) − Φ(a); two Φ per pair."""
    up = a >= 0.0
    return np.maximum(ndtr(np.where(up, -a, b)) - ndtr(np.where(up, -b, a)), 0.0)


@dataclass(frozen=True)
class JitterKernels:
    """Per-particle kernel bounds (rows x, r, t, joint, as ``log_kernel_matrix``).

    f1 ≥ E f(θ'), f2 ≥ E f²(θ') (θ' the jittered, mapped copy of θ_i); g1: the x-row's
    Gaussian part without the map's term (f1 − g1 is the reflection term in the x row; r and t
    are folded exactly, their g1 = f1).
    """

    f1: np.ndarray
    f2: np.ndarray
    g1: np.ndarray

    @cached_property
    def orders(self) -> np.ndarray:
        """(3, 4, N): the particles by descending f̃, f̃₂ and Gaussian part, per kernel row (what
        the greedy count maximum visits; computed once per bound)."""
        return np.stack([np.argsort(-a, axis=1, kind="stable") for a in (self.f1, self.f2,
                                                                         self.g1)])


def kernel_bounds(x: np.ndarray, r: np.ndarray, t: np.ndarray, sc: Scenario,
                  jitter: float | None = None) -> JitterKernels:
    """f̃ and f̃₂ of every particle (module docstring, step 1), (4, N) each.

    x row: G_x = (2s²/(2s²+σ²))^{n/2} e^{−‖x − x*‖²/(4s²+2σ²)} (s = σ_x), f² with s → s/√2
    (2s² → s²), both + min(P[out], H) (:func:`block_log_moment`: P[out] by :func:`p_out_ball`,
    α = ‖x‖/σ, b = R/σ; H what the kernel can be worth where the jitter leaves the ball, the
    map moving a draw no farther from the copy), capped at 1. r, t rows:
    :func:`folded_kernel_mean` (f²: s/√2). Joint: the product of the three rows (independent
    blocks, R acts per block). ``jitter``: the observer's when None; 0 gives the kernels
    themselves (f1 = f, f2 = f²).
    """
    ob, d, th = sc.observer, sc.domain, sc.task
    j = float(ob.jitter if jitter is None else jitter)
    x = np.asarray(x, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    n = x.shape[1]
    if j == 0.0:
        lk = log_kernel_matrix(x, r, t, sc)
        f = np.exp(lk)
        return JitterKernels(f, f * f, f)
    sx, sr, st = (j * v for v in prior_std(sc))
    d2 = np.sum((x - th.x) ** 2, axis=1)
    s2 = ob.sigma_x ** 2
    g1 = (2 * s2 / (2 * s2 + sx * sx)) ** (n / 2) * np.exp(-d2 / (4 * s2 + 2 * sx * sx))
    pout = p_out_ball(np.linalg.norm(x, axis=1) / sx, d.R / sx, n)
    Dx = np.sqrt(d2)
    fx1 = np.exp(block_log_moment(Dx, pout, sx, ob.sigma_x, n, 1.0))
    fx2 = np.exp(block_log_moment(Dx, pout, sx, ob.sigma_x, n, 2.0))
    rs = ob.sigma_r
    ts = ob.sigma_t
    fr1 = folded_kernel_mean(r, d.r_min, d.r_max, sr, rs, th.r)
    fr2 = folded_kernel_mean(r, d.r_min, d.r_max, sr, rs / math.sqrt(2.0), th.r)
    ft1 = folded_kernel_mean(t, d.t_min, d.t_max, st, ts, th.t)
    ft2 = folded_kernel_mean(t, d.t_min, d.t_max, st, ts / math.sqrt(2.0), th.t)
    f1 = np.stack([fx1, fr1, ft1, fx1 * fr1 * ft1])
    f2 = np.stack([fx2, fr2, ft2, fx2 * fr2 * ft2])
    g = np.stack([np.minimum(g1, 1.0), fr1, ft1, np.minimum(g1, 1.0) * fr1 * ft1])
    return JitterKernels(f1, f2, g)


#: kernel_bounds per belief (and the scenario it was computed for): a step's rows, checks and
#: cells share one (12 ms at N = 10⁴); gone with the belief.
_BELIEF_KERNELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def belief_kernels(z: Belief, sc: Scenario) -> JitterKernels:
    """:func:`kernel_bounds` of z's particles under sc's observer, computed once per belief."""
    got = _BELIEF_KERNELS.get(z)
    if got is not None and got[0] is sc:
        return got[1]
    jk = kernel_bounds(z.x, z.r, z.t, sc)
    _BELIEF_KERNELS[z] = (sc, jk)
    return jk


@lru_cache(maxsize=512)
def _E_power(nu: str, n: int, R: float, a: float, sx: float, lo: float, hi: float,
             star: float, s: float, k: float) -> float:
    if nu == "x":
        return _E_gamma_x(n, R, a, 4.0 * sx * sx / k)
    sk = s / math.sqrt(k)
    return sk * math.sqrt(math.pi) * _erf_diff((lo - star) / (2 * sk),
                                               (hi - star) / (2 * sk)) / (hi - lo)


def E_pi_power(nu: str, sc: Scenario, k: float) -> float:
    """E_π[f^k], k ≥ 1, for θ ~ π (the fresh particles' moments), deterministic: f^k is the
    kernel with s → s/√k, so the closed forms of :func:`pcbfopt.pcbf.resampling.E_pi_gamma`
    with c = 4σ_x²/k for x and σ_ν/√k in the erf form; joint = the product (π a product)."""
    if nu == "joint":
        return E_pi_power("x", sc, k) * E_pi_power("r", sc, k) * E_pi_power("t", sc, k)
    d, ob, th = sc.domain, sc.observer, sc.task
    k = float(k)
    if nu == "x":
        return _E_power("x", d.n, float(d.R), float(np.linalg.norm(th.x)), ob.sigma_x, 0, 0, 0,
                        0, k)
    if nu == "r":
        return _E_power("r", d.n, 0.0, 0.0, 0.0, d.r_min, d.r_max, th.r, ob.sigma_r, k)
    if nu == "t":
        return _E_power("t", d.n, 0.0, 0.0, 0.0, d.t_min, d.t_max, th.t, ob.sigma_t, k)
    raise ParameterError.of("nu", nu, "one of 'x', 'r', 't', 'joint'")


def E_pi_square(nu: str, sc: Scenario) -> float:
    """E_π[f²] for θ ~ π (the fresh particles' second moment): :func:`E_pi_power` at k = 2
    (the variance halved: c = 2σ_x² for x; σ_ν/√2 in the erf form)."""
    return E_pi_power(nu, sc, 2.0)


# ============================================================================ 2. Bernstein
def bernstein_t(V: np.ndarray | float, ell: float) -> np.ndarray | float:
    """t = ℓ/3 + sqrt(ℓ²/9 + 2Vℓ): P[Σ X − E Σ X ≥ t] ≤ e^{−ℓ} for independent X ∈ [0, 1] with
    Σ E X² ≤ V (Bernstein: exp(−t²/(2(V + t/3))) = e^{−ℓ} solved for t)."""
    V = np.asarray(V, dtype=np.float64)
    out = ell / 3.0 + np.sqrt(ell * ell / 9.0 + 2.0 * np.maximum(V, 0.0) * ell)
    return float(out) if out.ndim == 0 else out


def _bennett_h(u: np.ndarray) -> np.ndarray:
    """h(u) = (1 + u) log(1 + u) − u, u ≥ 0."""
    return (1.0 + u) * np.log1p(u) - u


def bennett_t(V: np.ndarray | float, ell: float) -> np.ndarray | float:
    """The least t with V h(t/V) ≥ ℓ, h(u) = (1 + u) log(1 + u) − u (Bennett's inequality:
    P[Σ(X − EX) ≥ t] ≤ exp(−V h(t/V)) for independent X with X − EX ≤ 1 and Σ Var X ≤ V).

    Never above :func:`bernstein_t` (h(u) ≥ u²/(2(1 + u/3)), which is how Bernstein's form is
    derived from Bennett's), and far below it when V is small (the copies far from θ*): there
    Bernstein's range term ℓ/3 caps b(z') at about C − log(2ℓ/(3N)). Bisection on
    [0, bernstein_t], 48 halvings (to 2⁻⁴⁸ of Bernstein's t, which is at most ~500 t for
    V ≥ 1e-300: ≤ 2e-12 of t); the upper end is returned (V h(t/V) ≥ ℓ holds there, however
    many halvings).
    """
    Va = np.maximum(np.asarray(V, dtype=np.float64), 1e-300)
    hi = np.asarray(bernstein_t(Va, ell), dtype=np.float64)
    lo = np.zeros_like(hi)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        ok = Va * _bennett_h(mid / Va) >= ell
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    out = np.minimum(hi * (1.0 + 1e-12), np.asarray(bernstein_t(Va, ell)))
    return float(out) if out.ndim == 0 else out


def deviation_t(V: np.ndarray | float, ell: float) -> np.ndarray | float:
    """The deviation term of step 2: Bennett's t (:func:`bennett_t`), ≤ Bernstein's
    t = ℓ/3 + sqrt(ℓ²/9 + 2Vℓ); both hold with probability ≥ 1 − e^{−ℓ}."""
    return bennett_t(V, ell)


def fresh_tail(F: int, nu: str, sc: Scenario, delta: float) -> float:
    """t with P[Σ_{b ≤ F} f(θ_b) ≥ F E_π f + t] ≤ δ for F fresh θ_b ~ π i.i.d., f = γ_ν ∈ [0, 1]:
    the least of Hoeffding's sqrt(F ℓ/2), Bennett's (:func:`bennett_t`, V = F E_π f²) and
    Markov's F E_π f (e^ℓ − 1), ℓ = log(1/δ) — each valid at level δ and the choice fixed
    before the draws, so their minimum is too. Where the fresh particles' mean is tiny (θ* far
    from most of Θ) Hoeffding's range term dominates what Lemma 2 subtracts; Bennett and Markov
    see the small mean and variance. 0 when F = 0."""
    if F <= 0:
        return 0.0
    return _fresh_tail(F, E_pi_gamma(nu, sc), E_pi_square(nu, sc), math.log(1.0 / delta))


@lru_cache(maxsize=256)
def _fresh_tail(F: int, E1: float, E2: float, ell: float) -> float:
    m, V = F * E1, F * E2
    return float(min(math.sqrt(F * ell / 2.0), float(bennett_t(V, ell)), m * math.expm1(ell)))


# ============================================================================ 3. counts
def greedy_max(floors: np.ndarray, extra: np.ndarray, units: np.ndarray,
               v: np.ndarray) -> np.ndarray:
    """max Σ_i c_i v_i over integer c with floors ≤ c ≤ floors + extra and Σ (c − floors) ≤
    units, v ≥ 0: the floors' part plus the ``units`` largest extra units (exchange argument).
    floors, extra (K, N); units (K,); v (N,). Returns (K,). (The compiled pass of the jittered
    bound, :func:`pcbfopt._compiled.cells.counts_bound`, fills row by row and stops when the
    units are spent.)"""
    order = np.argsort(-v, kind="stable")
    vs = v[order]
    Cx = np.minimum(np.cumsum(extra[:, order], axis=1), units[:, None])
    inc = np.diff(Cx, axis=1, prepend=0.0)
    return floors @ v + inc @ vs


# ============================================================================ 4. the bound
@dataclass(frozen=True)
class ResamplingBound:
    """The jitter bound on b(z') after resampling (module docstring).

    value : lower bound on b(z'), valid with probability ≥ 1 − delta for every y in the ball at
        which the resampling triggers and every offset U; +inf when it provably triggers
        nowhere on the ball (``can_trigger`` False); the least over the live cells.
    can_trigger / must_trigger : some / every cell may / must trigger.
    term : the term (or "x+r+t" for the paper kind) that gave ``value`` at the worst cell.
    mean_part : Σ_i c_i f̃(θ_i) (the copies' mean, worst counts) at the worst cell, in units of
        N S_f; of it, reflection_part comes from the map into Θ (f̃ − the Gaussian form);
    fresh_part : N_f E_π[f]; deviation_part : Bernstein's t. Ū_f = (mean + fresh + t)/N.
    delta, cells, seconds; resampling_bound : "jitter".
    y_low : over a ball, the centre of the cell that gave ``value`` (projected into the ball): a
        point whose own bound (at one y) caps what any finer cover can reach; None at one y.
    """

    value: float
    can_trigger: bool
    must_trigger: bool
    term: str | None
    mean_part: float | None
    reflection_part: float | None
    fresh_part: float | None
    deviation_part: float | None
    delta: float
    cells: int
    seconds: float
    resampling_bound: str = "jitter"
    y_low: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                for k in self.__dataclass_fields__ for v in (getattr(self, k),)}


def _terms(kind: str) -> tuple[tuple[str, ...], str, int]:
    if kind == "paper":
        return ("x", "r", "t"), "sum", 3
    if kind == "joint":
        return ("joint",), "max", 1
    return _TERM_ORDER, "max", 1


class _Parts:
    """Per-cell counts (floors, extra units, units), fresh count bounds."""

    def __init__(self, floors, extra, units, nf_hi):
        self.floors, self.extra, self.units, self.nf_hi = floors, extra, units, nf_hi


def _term_constants(sc: Scenario, terms: tuple[str, ...], comb: str) -> tuple[np.ndarray, float]:
    """(C_ν per term, 0 for the paper kind's summed marginals; the paper kind's constant)."""
    Cs = bounds_from_log_S({k: 0.0 for k in _CH}, sc.n, sc.observer.sigma_x)
    C = np.array([0.0 if comb == "sum" else float(Cs[nu]) for nu in terms])
    return C, float(Cs["paper"])


def _deviation_and_log_U(M: np.ndarray, V: np.ndarray, ell: float, N: float,
                         t_alt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 for a mean M and second moment V of N S_f: (t, −log Ū), t = Bennett's deviation
    capped by Markov's M (e^ℓ − 1) (the tighter where the mean is far below one count:
    P[N S ≥ M e^ℓ] ≤ e^{−ℓ}) and by ``t_alt`` (another deviation valid at the same level,
    fixed before the draws), Ū = min((M + t)/N, 1)."""
    tt = np.minimum(deviation_t(V, ell), M * math.expm1(ell))
    if t_alt is not None:
        tt = np.minimum(tt, t_alt)
    return tt, -np.log(np.minimum((M + tt) / N, 1.0))


def _combined(V: np.ndarray, comb: str, c_paper: float) -> tuple[np.ndarray, np.ndarray]:
    """(value, the term that gave it) from the terms' values V (R, …): the paper kind sums its
    marginals (plus its constant), the others take the best term."""
    if comb == "sum":
        return c_paper + V.sum(axis=0), np.zeros(V.shape[1:], dtype=np.int64)
    best = np.argmax(V, axis=0)
    return np.take_along_axis(V, best[None], axis=0)[0], best


def _term_parts_numpy(parts: _Parts, jk: JitterKernels, sc: Scenario, terms: tuple[str, ...],
                      ell: float, N: int, C: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per term ν and cell: (C_ν − log Ū, the worst counts' mean, their Gaussian part, the fresh
    part, the deviation, the second moment V), each (T, K) — the numpy reference of
    :func:`pcbfopt._compiled.cells.counts_bound`."""
    out: list[list[np.ndarray]] = [[], [], [], [], [], []]
    for i, nu in enumerate(terms):
        row = _CH[nu]
        mean_c = greedy_max(parts.floors, parts.extra, parts.units, jk.f1[row])
        var_c = greedy_max(parts.floors, parts.extra, parts.units, jk.f2[row])
        gauss_c = greedy_max(parts.floors, parts.extra, parts.units, jk.g1[row])
        fresh = parts.nf_hi * E_pi_gamma(nu, sc)
        V = var_c + parts.nf_hi * E_pi_square(nu, sc)
        tt, neg_log_U = _deviation_and_log_U(mean_c + fresh, V, ell, N)
        for lst, v in zip(out, (C[i] + neg_log_U, mean_c, gauss_c, fresh, tt, V), strict=True):
            lst.append(np.asarray(v, dtype=np.float64))
    return tuple(np.stack(lst) for lst in out)


@dataclass(frozen=True)
class BoxTails:
    """The copies' tails for the box bound (method.md §7.4): ``level`` the value a cell must
    reach (the bound's level plus γ, before γ is taken off) — the tails are computed only for
    the terms and cells whose mean alone reaches it and whose step-2 value does not — and
    ``table(rows)`` → (tab (R, G, Np), pf (R, G)): the particles' tail table
    (:func:`pcbfopt.pcbf.jitter_tail.tail_table`, the columns those of the kernels) and the
    fresh particles' (:func:`pcbfopt.pcbf.jitter_tail.fresh_table`) for the kind's R terms,
    at least the rows ``rows`` filled; or None (no time to build them: no tails then)."""

    level: float
    table: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray] | None]


def tail_deviation(g: np.ndarray, V: np.ndarray, eta2: float) -> np.ndarray:
    """t = τ_g · bennett_t(V/τ_g², log(1/η₂)), τ_g = e^{−g}: Bennett's deviation of the terms
    truncated at τ_g (min(X, τ_g), whose range is τ_g; method.md §7.4), g and V arrays of one
    shape."""
    tau = np.exp(-np.asarray(g, dtype=np.float64))
    V = np.asarray(V, dtype=np.float64)
    return tau * np.asarray(bennett_t(V / (tau * tau), math.log(1.0 / eta2)))


def _box_tail_levels_numpy(floors: np.ndarray, extra: np.ndarray, nf_hi: np.ndarray,
                           tab: np.ndarray, pf: np.ndarray, use: np.ndarray,
                           eta1: float) -> np.ndarray:
    """(T, K): per term c and cell k the largest g with Σ_j (floors + extra)[k, j] tab[c, g, j]
    + nf_hi[k] pf[c, g] ≤ η₁ (every copy the count box allows: c_j ≤ floor_j + extra_j, p ≥
    0; the greedy maximum under the box's units would be tighter and, per level, a sort), 0
    where ``use`` is False — the numpy reference of
    :func:`pcbfopt._compiled.cells.box_tail_levels`."""
    Tsum = np.einsum("kj,cgj->ckg", floors + extra, tab) + nf_hi[None, :, None] * pf[:, None, :]
    return np.where(use, largest_level(Tsum, eta1), 0).astype(np.int64)


def largest_level(Tsum: np.ndarray, eta1: float) -> np.ndarray:
    """The largest g with Tsum[..., g'] ≤ η₁ for every g' ≤ g (the tail sums over the levels
    g of the last axis, which grow with g; g = 0 always qualifies): what the compiled
    bisections over g find."""
    ok = Tsum <= eta1
    return (np.where(ok.all(axis=-1), ok.shape[-1], np.argmin(ok, axis=-1)) - 1).astype(np.int64)


def _with_tails(parts: _Parts, N: int, C: np.ndarray, delta_term: float, tails: BoxTails,
                val: np.ndarray, mean: np.ndarray, fresh: np.ndarray, tt: np.ndarray,
                V: np.ndarray, nbk: ModuleType | None) -> None:
    """Lower the deviation tt (and raise the value val) in place where the copies' tails give
    less (method.md §7.4): for the terms and cells whose mean alone reaches ``tails.level``
    and whose value does not."""
    ceiling = C[:, None] - np.log(np.minimum((mean + fresh) / N, 1.0))
    use = (ceiling >= tails.level) & (val < tails.level)
    rows = np.flatnonzero(use.any(axis=1))
    if rows.size == 0:
        return
    got = tails.table(rows)
    if got is None:
        return
    tab, pf = got
    eta = delta_term / 2.0
    u = np.ascontiguousarray(use[rows])
    f = np.ascontiguousarray
    if nbk is None:
        g = _box_tail_levels_numpy(parts.floors, parts.extra, parts.nf_hi, tab[rows], pf[rows],
                                   u, eta)
        t2 = np.where(u, tail_deviation(g, V[rows], eta), np.inf)
    else:
        g = np.empty(u.shape, dtype=np.int64)
        t2 = np.empty(u.shape)
        nbk.box_tail_levels(f(parts.floors, dtype=np.float64), f(parts.extra, dtype=np.float64),
                            f(parts.nf_hi, dtype=np.float64), tab, rows.astype(np.int64), pf,
                            u, f(V[rows]), eta, math.log(1.0 / eta), g, t2)
    t_new = np.minimum(tt[rows], t2)
    tt[rows] = t_new
    val[rows] = C[rows][:, None] - np.log(np.minimum((mean[rows] + fresh[rows] + t_new) / N,
                                                     1.0))


def _bound_from_counts(parts: _Parts, jk: JitterKernels, N: int, sc: Scenario, kind: str,
                       delta: float, nbk: ModuleType | None = None,
                       tails: BoxTails | None = None):
    """(value (K,), details of the argmin cell's active term) from count boxes; the terms'
    parts by the compiled pass ``nbk`` (``kernels("cells")``) or :func:`_term_parts_numpy`;
    with ``tails`` (not for the paper kind, whose terms are summed) the copies' tails where
    they decide (:func:`_with_tails`)."""
    terms, comb, nterms = _terms(kind)
    ell = math.log(nterms / delta)
    C, c_paper = _term_constants(sc, terms, comb)
    if nbk is None:
        V, mean, gauss, fresh, tt, var = _term_parts_numpy(parts, jk, sc, terms, ell, N, C)
    else:
        rows = [_CH[nu] for nu in terms]
        f = np.ascontiguousarray
        V, mean, gauss, fresh, tt, var = nbk.counts_bound(
            f(parts.floors, dtype=np.float64), f(parts.extra, dtype=np.float64),
            f(parts.units, dtype=np.float64), f(parts.nf_hi, dtype=np.float64),
            f(jk.f1[rows]), f(jk.f2[rows]), f(jk.g1[rows]), jk.orders[:, rows].transpose(1, 0, 2)
            .reshape(3 * len(rows), -1).copy(),
            np.array([E_pi_gamma(nu, sc) for nu in terms]),
            np.array([E_pi_square(nu, sc) for nu in terms]), C, ell, float(N),
            math.expm1(ell))  # fmt: skip
    if tails is not None and comb == "max":
        _with_tails(parts, N, C, delta / nterms, tails, V, mean, fresh, tt, var, nbk)
    info = [(nu, mean[i], np.maximum(mean[i] - gauss[i], 0.0), fresh[i], tt[i])
            for i, nu in enumerate(terms)]
    val, best = _combined(V, comb, c_paper)
    return val - sc.privacy.gamma, best, info


def kind_kernels(jk: JitterKernels, kind: str) -> np.ndarray:
    """(N, 2R): f̃ then f̃₂ of every particle for the R terms of ``kind`` (step 4's order) — what
    the copies' sums of :func:`bound_from_sums` are taken against."""
    rows = [_CH[nu] for nu in _terms(kind)[0]]
    return np.ascontiguousarray(np.concatenate([jk.f1[rows], jk.f2[rows]]).T)


def moments_from_sums(sums: np.ndarray, F: np.ndarray, sc: Scenario,
                      kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(M_f, V_f) (T, R) of step 2 at exact counts: ``sums`` (T, 2R) Σ_i c_i f̃(θ_i) then
    Σ_i c_i f̃₂(θ_i) for the R terms of ``kind`` (the counts against :func:`kind_kernels`), F (T,)
    the fresh particles: M_f = Σ c f̃ + F E_π[f], V_f = Σ c f̃₂ + F E_π[f²]."""
    terms = _terms(kind)[0]
    R = len(terms)
    sums = np.asarray(sums, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64)[:, None]
    M = sums[:, :R] + F * np.array([E_pi_gamma(nu, sc) for nu in terms])
    V = sums[:, R:] + F * np.array([E_pi_square(nu, sc) for nu in terms])
    return M, V


def term_ceilings(M: np.ndarray, N: int, sc: Scenario, kind: str,
                  level: float) -> np.ndarray:
    """(T, R) bool: whether term f of ``kind`` could bring the bound of step 4 to ``level``
    with no deviation at all (t_f = 0, Ū_f = M_f/N): the terms a smaller deviation can help
    (for the paper kind, all three where their sum could, else none)."""
    terms, comb, _ = _terms(kind)
    C, c_paper = _term_constants(sc, terms, comb)
    val = C - np.log(np.minimum(np.asarray(M, dtype=np.float64) / N, 1.0)) - sc.privacy.gamma
    if comb == "sum":
        return np.repeat((c_paper + val.sum(axis=1) >= level)[:, None], len(terms), axis=1)
    return val >= level


def bound_from_sums(sums: np.ndarray, F: np.ndarray, N: int, sc: Scenario, kind: str,
                    delta: float, t_alt: np.ndarray | None = None) -> np.ndarray:
    """The bound of step 4 at exact counts, one row per resampling, valid with probability
    ≥ 1 − δ over the jitter and the fresh draws of that resampling (no box: the counts are
    known). ``sums`` (T, 2R) and F (T,) as :func:`moments_from_sums`, N the particles after the
    resampling. t_f = min(Bennett's t, Markov's M_f (e^ℓ − 1), ``t_alt``), ``t_alt`` (T, R) a
    deviation valid at each term's level δ/R (R = 3 for "paper", else δ: the copies' tails,
    :func:`pcbfopt.pcbf.jitter_tail.tail_deviation`); Ū_f = (M_f + t_f)/N; value =
    max_f C_f − log Ū_f − γ ("sound": the four terms; "joint": Γ; "paper": the three marginals
    summed, δ/3 each). (T,)."""
    terms, comb, nterms = _terms(kind)
    ell = math.log(nterms / delta)
    M, V = moments_from_sums(sums, F, sc, kind)
    _, neg_log_U = _deviation_and_log_U(M, V, ell, N, t_alt)
    C, c_paper = _term_constants(sc, terms, comb)
    val, _ = _combined((C + neg_log_U).T, comb, c_paper)
    return val - sc.privacy.gamma


def _check_delta(delta: object) -> float:
    return _check_unit("delta", delta)


def _fresh_count(sc: Scenario, N: int) -> int:
    return int(round(sc.observer.fresh * N))


def resampling_bound_at(z: Belief, w: np.ndarray, sc: Scenario, delta: float,
                        kind: str | None = None) -> ResamplingBound:
    """The bound at one y, given the weights w = w♯(y) of z♯(y) (θ those of z): counts from the
    systematic boxes (every U) or the paper scheme's deterministic copies. Assumes the
    resampling triggers at y (the caller checks N_eff ≤ N0)."""
    t0 = time.perf_counter()
    kind = bound_kind(sc, None, kind)
    N = z.N
    F = _fresh_count(sc, N)
    Mk = N - F
    w = np.asarray(w, dtype=np.float64)
    d = delta
    if sc.observer.resampling == "systematic":
        d = delta - systematic_fp_slack(N, Mk)
        if not d > 0:
            raise ParameterError.of("delta", delta, "above the floating-point slack")
        lo, hi = systematic_count_bounds(w, Mk)
        parts = _Parts(lo[None, :].astype(float), (hi - lo)[None, :].astype(float),
                       np.array([float(Mk - lo.sum())]), np.array([float(F)]))
    else:
        idx, counts = _copies(w, sc)
        c = np.zeros(N)
        np.add.at(c, idx, counts)
        parts = _Parts(c[None, :], np.zeros((1, N)), np.zeros(1), np.array([float(N - c.sum())]))
    jk = belief_kernels(z, sc)  # its greedy orders then serve the step's cells too
    val, best, info = _bound_from_counts(parts, jk, N, sc, kind, d, kernels("cells"))
    return _result(val, best, info, 0, True, True, delta, 1, t0, kind)


def _result(val, best, info, i, can, must, delta, cells, t0, kind) -> ResamplingBound:
    """The ResamplingBound of cell i, with the parts of its term (summed for the paper kind)."""
    if kind == "paper":
        nu = "x+r+t"
        parts = [float(sum(np.asarray(p[k])[i] for p in info)) for k in (1, 2, 3, 4)]
    else:
        nu, *arrs = info[int(best[i])]
        parts = [float(np.asarray(a)[i]) for a in arrs]
    return ResamplingBound(
        value=float(val[i]), can_trigger=bool(can), must_trigger=bool(must), term=nu,
        mean_part=parts[0], reflection_part=parts[1], fresh_part=parts[2],
        deviation_part=parts[3], delta=float(delta), cells=int(cells),
        seconds=time.perf_counter() - t0)
