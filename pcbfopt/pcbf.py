"""Certificates of one control step: Lemma 1, Lemma 2, Theorem 2, Remark 3 and §6 (SPEC §D).

Every quantity is evaluated **pointwise** at the current belief z and the observer's prediction
(``pcbfopt.observer.predict``), before the observation y is known. The paper takes sup's over the
whole information-state space 𝒵; those are infinite (ψ and L grow without limit with the cloud's
spread, SPEC §E6), so a pointwise value is the only finite reading. Each function states its
equation and its mode:

``mode="paper"``
    the formulas as printed: the cloud is the x̂_j of z, r_j from N(y; x̂_j, Δ) (the fixed-x̂
    reading under which the paper's gradient formula is exact), L = ‖Δ⁻¹‖ D, c_B = 3,
    Δ_b = μA1 + (1−μ)B1, Lemma 2 with ε = sqrt(log(3/δ2) / (2N0)). Reproduction only: the
    printed Δ_b fails its own probability claim (SPEC §E2).
``mode="sound"`` (default)
    corrected and provably valid: the cloud is the likelihood centres a_j of the prediction, r_j
    from the prediction's exact quadratic ℓ_j, the increment bound g(s) = k s + dM s²/2, c_B = 1
    (one log-ratio per term of the sound bound), Δ_b = c_B(ψ + g((1−μ)D_q + e)), and Lemma 2 for
    the active term with the Hoeffding radius of N' terms in [0, 1/N0]. Lemma 2 is also
    certified for ``resampling="systematic"`` without jitter (the copies bounded with
    probability 1, :func:`systematic_log_A_max`); jittered resampling is not certified.

Only particles with w_j > 0 enter the cloud, the maxima and the minima. Δ_r is computed at
z♯(y0), y0 = x_q(t_{k+1}) unless the caller passes y: it is **conditional on y0** (the real y
may trigger a resampling that y0 did not).

Performance: :func:`certificates` makes one fused pass over the particles (numba, when
importable and not disabled by ``PCBFOPT_NO_NUMBA=1``; the numpy reference path gives the same
values, tested) after the Chebyshev-centre passes; the update z♯(y0) is formed only when
resampling may trigger.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import erf, erfc, i0e, logsumexp

from . import chebyshev as _cheb
from ._optional import numba_allowed
from .belief import Belief
from .errors import ParameterError
from .leakage import (
    KINDS,
    bounds_from_log_S,
    log_kernel_matrix,
    log_S,
    log_S_arrays,
    log_S_batch,
)
from .observer import (
    Prediction,
    effective_sample_size,
    log_likelihood,
    paper_copies,
    top_weights,
)
from .params import check_point

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = [
    "MODES",
    "TERMS",
    "CloudStats",
    "DeltaR",
    "Increment",
    "bound_kind",
    "c_B",
    "cloud_points",
    "chebyshev_cloud",
    "log_r",
    "B",
    "psi",
    "spectral_norms",
    "curvature_bounds",
    "L_paper",
    "increment_bound",
    "increment_bound_inverse",
    "kappa_n",
    "u_p",
    "u_t",
    "u_b",
    "e_radius",
    "D_q",
    "Delta_b_at",
    "A1_B1",
    "Delta_b",
    "hoeffding_epsilon",
    "E_pi_gamma",
    "Delta_r_paper",
    "Delta_r_sound",
    "systematic_count_bounds",
    "systematic_log_A_max",
    "systematic_fp_slack",
    "Delta_r",
    "Delta_tot",
    "delta_f",
    "alpha_thm2",
    "per_step_delta",
    "horizon_guarantee",
    "mu_max",
    "privacy_radius",
    "mu_interval",
    "barrier_sharp",
    "barrier_sharp_gradient",
    "certificates",
    "REASONS",
]

#: Certificate modes (SPEC §D).
MODES = ("sound", "paper")
#: Terms of the sound bound, in the order that breaks ties (SPEC §D, Δ_r).
TERMS = ("joint", "x", "r", "t")
#: Identifiers of the analytic checks of :func:`certificates` (``reasons``), in report order.
REASONS = (
    "envelope",
    "privacy_radius",
    "balls_disjoint",
    "Delta_r_uncertified",
    "barrier_below_beta",
    "beta_too_small",
    "mu_interval_empty",
)
_CH = {"x": 0, "r": 1, "t": 2, "joint": 3}  # rows of leakage.log_kernel_matrix
_CHUNK_BYTES = 64 * 2**20


# ============================================================================ validation
def _check_scenario(sc: object) -> None:
    from .scenario import Scenario

    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario")


def _check_mode(sc: Scenario, mode: object) -> str:
    if mode is None:
        return sc.privacy.mode
    if mode not in MODES:
        raise ParameterError.of("mode", mode, "None or one of " + ", ".join(map(repr, MODES)))
    return mode  # type: ignore[return-value]


def _check_zp(z: object, pred: object, sc: Scenario) -> None:
    _check_scenario(sc)
    if not isinstance(z, Belief):
        raise ParameterError.of("z", type(z).__name__, "a pcbfopt.Belief")
    if z.n != sc.n:
        raise ParameterError.of("z.n", z.n, f"the scenario's n = {sc.n}")
    if not isinstance(pred, Prediction):
        raise ParameterError.of("pred", type(pred).__name__, "a pcbfopt.Prediction (predict())")
    N, n = z.N, z.n
    for name, arr, shape in (
        ("pred.a", pred.a, (N, n)),
        ("pred.M", pred.M, (N, n, n)),
        ("pred.c", pred.c, (N,)),
    ):
        if np.shape(arr) != shape:
            raise ParameterError(
                f"{name} has shape {np.shape(arr)}: shape {shape} (the belief's N, n) is accepted",
                name,
            )


def _check_points(name: str, v: object, n: int) -> tuple[np.ndarray, bool]:
    """y of shape (n,) or (K, n); returns (array (K, n), was_single)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, f"a point ({n},) or a batch (K, {n})") from None
    if a.ndim == 1 and a.shape == (n,):
        single = True
        a = a[None, :]
    elif a.ndim == 2 and a.shape[1] == n and a.shape[0] >= 1:
        single = False
    else:
        raise ParameterError(
            f"{name} has shape {a.shape}: a point ({n},) or a batch (K, {n}) is accepted", name
        )
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} contains non-finite values: finite numbers only", name)
    return a, single


def _check_real(name: str, v: object, accepted: str, lo: float = -math.inf) -> float:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, accepted) from None
    if isinstance(v, bool) or not math.isfinite(f) or f < lo:
        raise ParameterError.of(name, v, accepted)
    return f


def _check_unit(name: str, v: object) -> float:
    f = _check_real(name, v, "a number in the open interval (0, 1)")
    if not 0.0 < f < 1.0:
        raise ParameterError.of(name, v, "a number in the open interval (0, 1)")
    return f


def bound_kind(sc: Scenario, mode: str | None = None, bound: str | None = None) -> str:
    """The lower-bound kind of the barrier b(z) = H_lower(z) − γ for a mode (SPEC §C).

    ``bound`` if given; else the scenario's ``privacy.bound`` — except that when ``mode``
    overrides the scenario's mode and the scenario's bound is its mode's default, the new mode's
    default is taken ("paper" for mode paper, "sound" for mode sound).
    """
    _check_scenario(sc)
    mode = _check_mode(sc, mode)
    if bound is not None:
        if bound not in KINDS:
            raise ParameterError.of("bound", bound, "None or one of " + ", ".join(map(repr, KINDS)))
        return bound
    pv = sc.privacy
    if mode != pv.mode and pv.bound == pv.mode:
        return mode
    return pv.bound


def c_B(mode: str, kind: str) -> int:
    """Number of log-ratios in the barrier change bound (eq. rsp_bound).

    Mode paper: 3 (as printed, Σ over ν ∈ {x, r, t}). Mode sound: 1 for the sound and joint
    bounds (b(z♯) ≥ term_f(z♯) ≥ term_f(z) − B for the term f active at z), 3 for the paper
    kind (its change is a sum of three log-ratios).
    """
    if mode not in MODES:
        raise ParameterError.of("mode", mode, "one of " + ", ".join(map(repr, MODES)))
    if kind not in KINDS:
        raise ParameterError.of("kind", kind, "one of " + ", ".join(map(repr, KINDS)))
    return 3 if (mode == "paper" or kind == "paper") else 1


# ============================================================================ cloud
def cloud_points(z: Belief, pred: Prediction, mode: str = "sound") -> np.ndarray:
    """The particle cloud of §4.2, particles with w_j > 0 only.

    Mode paper: the state estimates x̂_j of z (as printed). Mode sound: the likelihood centres
    a_j = x̂⁻_j of the prediction (the points the observation is compared with).
    """
    if mode not in MODES:
        raise ParameterError.of("mode", mode, "one of " + ", ".join(map(repr, MODES)))
    pts = z.xhat if mode == "paper" else pred.a
    s = z.support
    return pts if s.all() else pts[s]


def chebyshev_cloud(z: Belief, pred: Prediction, mode: str = "sound") -> _cheb.CloudGeometry:
    """Chebyshev centre ȳ, MEB radius ρ_c, diameter D of the cloud (§4.2, eq. lip), exact."""
    return _cheb.cloud_geometry(cloud_points(z, pred, mode))


# ============================================================================ likelihood ratios
def _ell_paper(z: Belief, Delta: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """−½ (y − x̂_j)ᵀ Δ⁻¹ (y − x̂_j) (N(y; x̂_j, Δ) up to its constant); Y (K, n) → (K, N)."""
    Di = np.linalg.inv(Delta)
    d = Y[:, None, :] - z.xhat[None, :, :]
    return -0.5 * np.einsum("kji,il,kjl->kj", d, Di, d, optimize=True)


def log_r(z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario, mode: str | None = None):
    """log r_j(y) = log p_j(y) − log Σ_i w_i p_i(y) (paper eq. observation likelihood ratio).

    Mode paper: p_j = N(y; x̂_j(z), Δ) (fixed-x̂ reading, as in the paper's gradient formula).
    Mode sound: p_j = exp ℓ_j, the prediction's exact quadratic. y (n,) gives (N,), a batch
    (K, n) gives (K, N); entries of particles with w_j = 0 are defined but enter no bound.
    """
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    Y, single = _check_points("y", y, sc.n)
    ell = _ell_paper(z, sc.Delta, Y) if mode == "paper" else log_likelihood(pred, Y)
    lw = z.logw_normalised
    out = ell - logsumexp(lw + ell, axis=-1, keepdims=True)
    return out[0] if single else out


def B(z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario, mode: str | None = None):
    """B(z, y) = max(|log max_j r_j(y)|, |log min_j r_j(y)|) over w_j > 0 (eq. rsp_bound)."""
    lr = np.atleast_2d(log_r(z, pred, y, sc, mode))
    s = z.support
    lr = lr[:, s]
    out = np.maximum(np.abs(lr.max(axis=1)), np.abs(lr.min(axis=1)))
    return float(out[0]) if np.ndim(y) == 1 else out


def psi(z: Belief, pred: Prediction, sc: Scenario, mode: str | None = None) -> float:
    """ψ(z) = B(z, ȳ(z)), ȳ the Chebyshev centre of the mode's cloud (§4.2), pointwise."""
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    ybar = chebyshev_cloud(z, pred, mode).center
    return B(z, pred, ybar, sc, mode)


# ============================================================================ increments
def spectral_norms(M: np.ndarray) -> np.ndarray:
    """Spectral norms ‖M_j‖ = max |eigenvalue| of a batch (N, n, n) of symmetric matrices.

    Closed forms, vectorised: n = 2 from the 2×2 eigenvalues, n = 3 by the trigonometric
    solution of the characteristic cubic (accurate to rounding relative to ‖M_j‖).
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 3 or M.shape[1] != M.shape[2] or M.shape[1] not in (2, 3):
        raise ParameterError(
            f"M has shape {M.shape}: a batch (N, n, n), n in (2, 3), is accepted", "M"
        )
    if M.shape[1] == 2:
        a, b, d = M[:, 0, 0], 0.5 * (M[:, 0, 1] + M[:, 1, 0]), M[:, 1, 1]
        return np.abs(0.5 * (a + d)) + np.hypot(0.5 * (a - d), b)
    S = 0.5 * (M + np.swapaxes(M, 1, 2))
    a00, a11, a22 = S[:, 0, 0], S[:, 1, 1], S[:, 2, 2]
    a01, a02, a12 = S[:, 0, 1], S[:, 0, 2], S[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    rr = np.clip(det / (2.0 * ps**3), -1.0, 1.0)
    phi = np.arccos(rr) / 3.0
    lmax = q + 2.0 * p * np.cos(phi)
    lmin = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.maximum(np.abs(lmax), np.abs(lmin))


def curvature_bounds(M: np.ndarray, support: np.ndarray | None = None) -> tuple[float, float]:
    """m = max_j ‖M_j‖ and dM = 2 max_j ‖M_j − M_1‖ over w_j > 0 (SPEC §D, mode sound).

    M_1 is the first particle with w > 0; dM = 0 when all M_j are equal.
    """
    M = np.asarray(M, dtype=np.float64)
    if support is not None:
        M = M[np.asarray(support, dtype=bool)]
    if M.shape[0] == 0:
        raise ParameterError("M has no particle with w > 0: one at least is needed", "M")
    m = float(spectral_norms(M).max())
    dM = 2.0 * float(spectral_norms(M - M[0]).max())
    return m, dM


def L_paper(Delta: np.ndarray, D: float) -> float:
    """L(z) = ‖Δ⁻¹‖ D(z) (paper eq. lip), mode paper; ‖·‖ spectral."""
    return float(1.0 / np.linalg.eigvalsh(np.asarray(Delta, dtype=np.float64))[0]) * float(D)


def increment_bound(s, k: float, dM: float):
    """g(s) = k s + dM s²/2 ≥ |log r_j(y) − log r_j(ȳ)| for ‖y − ȳ‖ ≤ s (SPEC §D, mode sound).

    With k = m D + dM ρ_c it bounds the increment of every log r_j: ‖∇ log r_j(ȳ + v)‖ ≤
    Σ_i w♯_i ‖∇ℓ_j − ∇ℓ_i‖ ≤ dM(‖v‖ + ρ_c) + m D. With dM = 0 and k = L it is the paper's L s.
    """
    s = np.asarray(s, dtype=np.float64)
    out = k * s + 0.5 * dM * s * s
    return float(out) if out.ndim == 0 else out


def increment_bound_inverse(v: float, k: float, dM: float) -> float | None:
    """g⁻¹(v) = 2v / (sqrt(k² + 2 dM v) + k), the stable form of (sqrt(k² + 2 dM v) − k)/dM.

    v/k when dM = 0; +inf when k = dM = 0 and v ≥ 0 (also the paper's L⁻¹ with L = 0);
    ``None`` (undefined: no s ≥ 0 has g(s) ≤ v) when v < 0.
    """
    v = float(v)
    if math.isnan(v) or v < 0:
        return None
    if v == math.inf:
        return math.inf
    if k == 0.0 and dM == 0.0:
        return math.inf
    if v == 0.0:
        return 0.0
    return 2.0 * v / (math.sqrt(k * k + 2.0 * dM * v) + k)


class Increment(NamedTuple):
    """The increment bound G(s) = k s + dM s²/2 and its inverse (SPEC §D).

    Mode paper: k = L = ‖Δ⁻¹‖ D, dM = 0 (G(s) = L s); mode sound: g with k = m D + dM ρ_c.
    """

    k: float
    dM: float

    def __call__(self, s):
        return increment_bound(s, self.k, self.dM)

    def inverse(self, v: float) -> float | None:
        return increment_bound_inverse(v, self.k, self.dM)


@lru_cache(maxsize=64)
def _largest_eigenvalue(data: bytes, shape: tuple) -> float:
    """‖Δ‖ of a symmetric matrix given by its bytes: Δ is fixed per scenario, and an eigvalsh
    at every step cost a tenth of the certificates' fixed overhead."""
    return float(np.linalg.eigvalsh(np.frombuffer(data).reshape(shape))[-1])


def kappa_n(delta1: float, Delta: np.ndarray, n: int) -> float:
    """κ_n(δ1) = sqrt(‖Δ‖ (n + 2 sqrt(n log(1/δ1)) − 2 log δ1)) (Lemma 1, Laurent–Massart).

    P[‖ξ‖ ≤ κ_n(δ1)] ≥ 1 − δ1 for ξ ~ N(0, Δ) in ℝⁿ (both modes).
    """
    d1 = _check_unit("delta1", delta1)
    D = np.ascontiguousarray(Delta, dtype=np.float64)
    lam = _largest_eigenvalue(D.tobytes(), D.shape)
    L = math.log(1.0 / d1)
    return math.sqrt(lam * (n + 2.0 * math.sqrt(n * L) + 2.0 * L))


def u_p(ybar: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """Privacy control u_p = (ȳ − x_k)/Δt: x_k + Δt u_p = ȳ (Lemma 1's proof)."""
    return (np.asarray(ybar, dtype=np.float64) - x) / dt


def u_t(xq: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """Tracking control u_t = (x_q(t_{k+1}) − x_k)/Δt (Lemma 1's proof, with the 1/Δt)."""
    return (np.asarray(xq, dtype=np.float64) - x) / dt


def u_b(mu: float, up: np.ndarray, ut: np.ndarray) -> np.ndarray:
    """u_b(μ) = μ u_p + (1 − μ) u_t; x_k + Δt u_b = μ ȳ + (1 − μ) x_q (SPEC §D; the printed
    u_b lacks the 1/Δt, SPEC §E2)."""
    return mu * np.asarray(up) + (1.0 - mu) * np.asarray(ut)


def e_radius(dbar: float, dt: float, kappa: float) -> float:
    """e = d̄Δt + κ: ‖y − p‖ ≤ e with probability ≥ 1 − δ1, p = x_k + Δt u (Lemma 1)."""
    return dbar * dt + kappa


def D_q(xq: np.ndarray, ybar: np.ndarray) -> float:
    """D_q = ‖x_q(t_{k+1}) − ȳ‖ (Lemma 1's B1, Remark 3)."""
    return float(np.linalg.norm(np.asarray(xq, dtype=np.float64) - ybar))


def Delta_b_at(p: np.ndarray, ybar: np.ndarray, psi: float, G: Increment, e: float, cB: int):
    """Δ_b at the next nominal position p: c_B (ψ + G(‖p − ȳ‖ + e)) (Lemma 1's proof; both
    modes with the mode's ψ, G, c_B). P[b(z♯) ≥ b(z) − Δ_b] ≥ 1 − δ1 in mode sound."""
    dist = float(np.linalg.norm(np.asarray(p, dtype=np.float64) - ybar))
    return cB * (psi + G(dist + e))


def A1_B1(psi: float, G: Increment, e: float, Dq: float, cB: int, mode: str):
    """(A1, B1) of Lemma 1, pointwise.

    Mode paper (as printed): A1 = c_B(ψ + L e), B1 = c_B L D_q. Mode sound: A1 = Δ_b(μ=1) =
    c_B(ψ + g(e)) and B1 = Δ_b(μ=0) − Δ_b(μ=1) = c_B(g(D_q + e) − g(e)).
    """
    if mode == "paper":
        return cB * (psi + G.k * e), cB * G.k * Dq
    A1 = cB * (psi + G(e))
    return A1, cB * (psi + G(Dq + e)) - A1


def Delta_b(mu: float, psi: float, G: Increment, e: float, Dq: float, cB: int, mode: str) -> float:
    """Δ_b(μ) at u_b(μ) (Lemma 1).

    Mode paper, **as printed**: μ A1 + (1 − μ) B1 — it drops (1 − μ) A1 and fails its
    probability claim where x_q passes through ȳ with small μ (SPEC §E2). Mode sound:
    c_B (ψ + g((1 − μ) D_q + e)), since ‖p − ȳ‖ = (1 − μ) D_q at u_b(μ).
    """
    if mode == "paper":
        A1, B1 = A1_B1(psi, G, e, Dq, cB, mode)
        return mu * A1 + (1.0 - mu) * B1
    return cB * (psi + G((1.0 - mu) * Dq + e))


# ============================================================================ Lemma 2
def hoeffding_epsilon(N0: int, N_prime: int, delta2: float, mode: str, terms: int = 1) -> float:
    """Hoeffding radius of Lemma 2.

    Mode paper (as printed): ε = sqrt(log(3/δ2) / (2 N0)). Mode sound: N' terms in [0, 1/N0],
    ε = sqrt(N' log(terms/δ2) / (2 N0²)) (δ2 split over ``terms`` terms; 1 for the sound and
    joint bounds, 3 for the paper kind).
    """
    if mode == "paper":
        return math.sqrt(math.log(3.0 / delta2) / (2.0 * N0))
    return math.sqrt(N_prime * math.log(terms / delta2) / (2.0 * N0 * N0))


def _erf_diff(a: float, b: float) -> float:
    """erf(b) − erf(a), b ≥ a, without cancellation in the tails."""
    if a >= 0:
        return float(erfc(a) - erfc(b))
    if b <= 0:
        return float(erfc(-b) - erfc(-a))
    return float(erf(b) - erf(a))


@lru_cache(maxsize=256)
def _E_gamma_x(n: int, R: float, a: float, c: float) -> float:
    from scipy.integrate import quad

    if n == 2:

        def A(s: float) -> float:
            return float(i0e(2.0 * a * s / c)) * math.exp(-((a - s) ** 2) / c)
    else:

        def A(s: float) -> float:
            u = 4.0 * a * s / c
            f = 1.0 if u == 0.0 else -math.expm1(-u) / u
            return math.exp(-((a - s) ** 2) / c) * f

    def integrand(s: float) -> float:
        return n * s ** (n - 1) / R**n * A(s)

    pts = [a] if 0.0 < a < R else None
    val, _ = quad(integrand, 0.0, R, points=pts, limit=200, epsabs=0.0, epsrel=1e-12)
    return float(val)


def E_pi_gamma(nu: str, sc: Scenario) -> float:
    """E_π[γ_ν] for fresh particles θ ~ π, deterministic (Lemma 2; SPEC §D).

    ν = r, t: uniform on [lo, hi], E = σ√π [erf((hi − ν*)/(2σ)) − erf((lo − ν*)/(2σ))]/(hi − lo).
    ν = x: uniform in R𝔹, c = 4σ_x², a = ‖x*‖: E = ∫_0^R n s^{n−1}/Rⁿ A(s) ds with the shell
    average A(s) = e^{−(a−s)²/c} i0e(2as/c) (n = 2) or (c/(4as))(e^{−(a−s)²/c} − e^{−(a+s)²/c})
    (n = 3, limit e^{−s²/c} at a = 0), by adaptive quadrature (scipy.integrate.quad).
    ν = joint: E_π[Γ] = Π_ν E_π[γ_ν] (π is a product measure). Both modes.
    """
    _check_scenario(sc)
    if nu == "joint":
        return E_pi_gamma("x", sc) * E_pi_gamma("r", sc) * E_pi_gamma("t", sc)
    d, ob, th = sc.domain, sc.observer, sc.task
    if nu == "r":
        lo, hi, star, s = d.r_min, d.r_max, th.r, ob.sigma_r
    elif nu == "t":
        lo, hi, star, s = d.t_min, d.t_max, th.t, ob.sigma_t
    elif nu == "x":
        return _E_gamma_x(d.n, float(d.R), float(np.linalg.norm(th.x)), 4.0 * ob.sigma_x**2)
    else:
        raise ParameterError.of("nu", nu, "one of 'x', 'r', 't', 'joint'")
    return (
        s * math.sqrt(math.pi) * _erf_diff((lo - star) / (2 * s), (hi - star) / (2 * s)) / (hi - lo)
    )


def _log_add(la: float, b: float) -> float:
    """log(e^la + b), b ≥ 0."""
    if b <= 0.0:
        return la
    return float(np.logaddexp(la, math.log(b)))


def Delta_r_paper(
    log_A: dict, log_S_sharp: dict, N: int, N0: int, N_prime: int, E: dict, delta2: float
) -> float:
    """Lemma 2 as printed (mode paper), at z♯:

    Δ_r = Σ_ν log((A_ν + N0(E_π[Ȳ_ν] + ε)) / (N S_ν(z♯))), E_π[Ȳ_ν] = (N'/N0) E_π[γ_ν],
    ε = sqrt(log(3/δ2)/(2N0)); ν ∈ {x, r, t}. ``log_A``, ``log_S_sharp`` in log space.
    """
    eps = hoeffding_epsilon(N0, N_prime, delta2, "paper")
    tot = 0.0
    for nu in ("x", "r", "t"):
        num = _log_add(log_A[nu], N_prime * E[nu] + N0 * eps)
        tot += num - math.log(N) - log_S_sharp[nu]
    return tot


def Delta_r_sound(
    log_A_f: float,
    log_S_f: float,
    N: int,
    N0: int,
    N_prime: int,
    E_f: float,
    delta2: float,
    terms: int = 1,
) -> float:
    """Lemma 2 for one term f of the sound bound (mode sound), at z♯:

    Δ_r = log((A_f + N0((N'/N0) E_π[f] + ε)) / (N S_f(z♯))), ε = sqrt(N' log(terms/δ2)/(2N0²))
    (Hoeffding for the N' fresh terms f(θ_b)/N0 ∈ [0, 1/N0]). Then b(z') ≥ b(z♯) − Δ_r with
    probability ≥ 1 − δ2/terms for this term.
    """
    eps = hoeffding_epsilon(N0, N_prime, delta2, "sound", terms)
    return _log_add(log_A_f, N_prime * E_f + N0 * eps) - math.log(N) - log_S_f


# ---------------------------------------------------------------- Lemma 2, systematic scheme
#: Count-space tolerance per ancestor of :func:`systematic_count_bounds` (floating point).
_SYS_TOL = 1e-9


def systematic_fp_slack(N: int, M: int) -> float:
    """Probability charged to floating-point events of the systematic certificate (sound mode).

    η = (N + 1) M 2⁻⁴⁸, a generous cover of (i) the last grid point (U + M − 1)/M rounding to
    1.0, which ``systematic_ancestors`` clips to particle N − 1 (possibly of zero weight), and
    (ii) a particle whose cumulative-weight interval is empty in the certificate's cumsum but
    not in the observer's (weights below one ulp of the running sum); each has probability
    ≤ M 2⁻⁵¹ per particle. It is taken out of δ2 (the Hoeffding part gets δ2 − η).
    """
    return (N + 1) * M * 2.0**-48


def systematic_count_bounds(w: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic bounds lo ≤ c ≤ hi on the ancestor counts of systematic resampling of M
    ancestors by the weights w (:func:`pcbfopt.observer.systematic_ancestors`), for every
    uniform draw. Sound certificate for Lemma 2 (§4.3) under ``resampling="systematic"``.

    Claim (exact arithmetic). With C_i = Σ_{j≤i} w_j / Σ w (C_{−1} = 0) and the grid
    u_k = (U + k)/M, k = 0..M−1, U ∈ [0, 1), ``searchsorted(C, u, side="right")`` gives the least
    i with C_i > u, i.e. u ∈ [C_{i−1}, C_i); so c_i = #{k ∈ {0..M−1}: M C_{i−1} − U ≤ k < M C_i
    − U}. Because M C_{i−1} − U > −1 and M C_i − U ≤ M, the restriction k ∈ {0..M−1} is void
    and c_i = ⌈M C_i − U⌉ − ⌈M C_{i−1} − U⌉. For reals p ≤ q, ⌈q⌉ − ⌈p⌉ is an integer in
    (q − p − 1, q − p + 1), hence ⌊q − p⌋ or ⌈q − p⌉ (exactly q − p when that is an integer).
    With q − p = M w_i/Σw = x_i: c_i ∈ {⌊x_i⌋, ⌈x_i⌉}, c_i = 0 when w_i = 0, and Σ c_i = M (the
    intervals partition [0, 1), which holds every u_k). Each particle thus gets at most one copy
    above ⌊x_i⌋, and exactly x_i copies when x_i is an integer.

    Floating point. The observer works with the float cumsum Ĉ and rounded grid points; a
    rounded grid point can cross a boundary Ĉ_i it is within a few ulps of. This moves one copy
    between neighbours, and only matters when x_i is within rounding of an integer (seen in
    practice: uniform weights, U = 0 or U near 1). So the bounds are taken on the float
    interval lengths x_i = M(Ĉ_i − Ĉ_{i−1}) with a tolerance τ = 10⁻⁹ max(M, 1) (far above
    the rounding, and above the ~10⁻¹² relative difference between the certificate's and the
    observer's weights): lo_i = ⌊x_i⌋, hi_i = ⌈x_i⌉ when x_i is farther than τ from an integer;
    lo_i = k − 1, hi_i = k + 1 when |x_i − k| ≤ τ, k ≥ 1; lo_i = 0, hi_i = 1 for 0 < x_i ≤ τ;
    lo_i = hi_i = 0 when the interval is empty (Ĉ_i = Ĉ_{i−1}: no grid point can land in it);
    hi ≤ M. The two float events this does not cover are charged to δ2
    (:func:`systematic_fp_slack`).

    Returns
    -------
    lo, hi : int64 arrays (N,), with Σ lo ≤ M ≤ Σ hi.
    """
    w = np.asarray(w, dtype=np.float64)
    if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ParameterError.of("w", w, "a 1-D array of finite weights >= 0 with a positive sum")
    if isinstance(M, bool) or not isinstance(M, int | np.integer) or M < 0:
        raise ParameterError.of("M", M, "an integer >= 0")
    C = np.cumsum(w)
    C /= C[-1]  # the observer's normalisation, bit for bit
    om = np.diff(C, prepend=0.0)
    x = M * om
    tau = _SYS_TOL * max(int(M), 1)
    lo = np.maximum(np.ceil(x - tau) - 1.0, 0.0)
    hi = np.minimum(np.floor(x + tau) + 1.0, float(M))
    empty = om <= 0.0
    lo[empty] = 0.0
    hi[empty] = 0.0
    return lo.astype(np.int64), hi.astype(np.int64)


def systematic_log_A_max(log_f: np.ndarray, w: np.ndarray, M: int) -> float | np.ndarray:
    """log A_max, the largest copies' contribution A = Σ_i c_i f_i over all count vectors
    lo ≤ c ≤ hi, Σ c = M of :func:`systematic_count_bounds` (Lemma 2 for ``resampling=
    "systematic"``, sound).

    A_max = Σ_i lo_i f_i + the R = M − Σ lo largest f among the extra units (particle i offers
    hi_i − lo_i units of f_i; in exact arithmetic one unit per particle with non-integer x_i).
    This greedy choice is the exact maximum over that set (exchange argument: a feasible c
    lacking a larger unit while using a smaller one is improved by swapping them). Systematic
    resampling realises only a one-parameter family c(U) of that set, so A_max may exceed
    max_U A(U); it holds with probability 1 (up to :func:`systematic_fp_slack`).

    Parameters
    ----------
    log_f : (N,) or (K, N) log-kernels log f(θ_i) (f ∈ (0, 1]: Γ or γ_ν), one row per kernel.
    w : (N,) weights of z♯ (normalised or not); M : the number of ancestors (N − round(fresh N)).

    Returns
    -------
    float, or (K,) array for 2-D ``log_f``; −inf when M = 0.
    """
    lf = np.asarray(log_f, dtype=np.float64)
    one = lf.ndim == 1
    lf2 = np.atleast_2d(lf)
    lo, hi = systematic_count_bounds(w, M)
    if lf2.shape[1] != lo.shape[0]:
        raise ParameterError.of("log_f", lf.shape, f"shape (N,) or (K, N) with N = {lo.shape[0]}")
    R = int(M - lo.sum())
    base_idx = np.flatnonzero(lo > 0)
    base = logsumexp(np.log(lo[base_idx].astype(np.float64)) + lf2[:, base_idx], axis=1)
    if R > 0:
        units = np.repeat(np.arange(lo.shape[0]), hi - lo)
        vals = lf2[:, units]
        if R < units.shape[0]:
            vals = -np.partition(-vals, R - 1, axis=1)[:, :R]
        extra = logsumexp(vals, axis=1)
        base = np.logaddexp(base, extra)
    return float(base[0]) if one else base


class DeltaR(NamedTuple):
    """Result of :func:`Delta_r`.

    value: Δ_r (0 when resampling is not triggered at z♯(y0); None when triggered but the
    configured resampling is jittered, see ``reason``);
    triggered: N_eff(z♯) ≤ N0; N_eff: N_eff(z♯); N_prime: fresh slots N'; term: the term(s) used;
    epsilon: the Hoeffding radius; y0: the observation z♯ was formed with; conditional_on_y0:
    always True.
    """

    value: float | None
    triggered: bool
    N_eff: int
    N_prime: int | None
    term: str | None
    epsilon: float | None
    y0: np.ndarray
    reason: str | None = None
    conditional_on_y0: bool = True


def _top_copies(w: np.ndarray, N: int, neff: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The copies of :func:`pcbfopt.observer.paper_copies` in O(N): the same set (the N_eff
    largest weights, ties to the lower index) and counts, in index order instead of weight
    order (the order matters only for the ``fresh`` truncation)."""
    if neff is None:
        neff = effective_sample_size(w)
    sel = top_weights(w, neff)
    weff = w[sel].sum()
    counts = np.floor((1.0 + 1e-12) * w[sel] * N / weff).astype(np.int64)
    return sel, counts


def _copies(w: np.ndarray, sc: Scenario, neff: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic copies of the resampling at z♯: (idx, counts), as the observer makes them.

    The paper scheme's N_a copies of the top-N_eff particles, truncated to N − round(fresh N)
    slots when ``observer.fresh`` > 0 (the observer keeps the first slots of the copy list).
    """
    N = w.shape[0]
    n_keep = N - int(round(sc.observer.fresh * N))
    if n_keep == N:
        return _top_copies(w, N, neff)
    idx, counts = paper_copies(w, N)
    cum = np.cumsum(counts)
    if cum.size and cum[-1] > n_keep:
        counts = np.minimum(counts, np.maximum(n_keep - (cum - counts), 0))
    return idx, counts


class _Sharp:
    """z♯(y0): its weights ``w`` (computed on first use: Lemma 2 needs them only when the
    resampling triggers), Σ (w♯_j)², log S_ν(z♯) (ν = x, r, t, joint)."""

    __slots__ = ("_w", "_make", "sum_w2", "log_S")

    def __init__(self, make, sum_w2: float, log_S: dict) -> None:
        self._w = None
        self._make = make
        self.sum_w2 = sum_w2
        self.log_S = log_S

    @property
    def w(self) -> np.ndarray:
        if self._w is None:
            self._w = self._make()
        return self._w


def _sharp(
    z: Belief, pred: Prediction, sc: Scenario, y0: np.ndarray, st: CloudStats | None = None
) -> _Sharp:
    """The weights of z♯(y0) = update(z, pred, y0, sc) (paper eq. weight update, log w + ℓ(y0)
    − lse; tested equal to the observer's), without its Kalman update, with Σ w♯² and the
    log-sums of z♯. ``st``: the fused pass at this y0, whose sums are reused (only the
    weights are computed then, when asked for)."""
    if _use_numba:
        if st is None:
            ybar = np.zeros(sc.n)  # ℓ(ȳ) is not used here
            st = _stats_numba(z, pred, sc, ybar, y0, "sound", int(np.argmax(z.support)))
        lse = st.lse_sharp
        if st.v_sharp is not None:
            make = lambda: _cloud.sharp_weights_from_v(st.v_sharp, lse)  # noqa: E731
        else:  # the numpy reference of the pass was used (non-finite terms at w = 0)
            make = lambda: _cloud.sharp_weights(z.logw, pred.a, pred.M, pred.c, y0, lse)  # noqa: E731
        return _Sharp(make, st.sum_w2_sharp, st.log_S_sharp)
    v = z.logw + log_likelihood(pred, y0)
    lws = v - logsumexp(v)
    w = np.exp(lws)
    return _Sharp(
        lambda: w, float(w @ w), log_S_arrays(lws, z.x, z.r, z.t, sc, engine="numpy")
    )


def _paper_copies_log_A(w: np.ndarray, z: Belief, sc: Scenario, neff: int) -> tuple[int, dict]:
    """The paper scheme's copies at z♯ (weights w): N' = N − Σ N_a and log A_ν = log Σ_a N_a
    γ_ν(θ_a) (ν = x, r, t, joint). numba: one fused kernel (:func:`_cloud.copies_kernel_sums`)
    when ``fresh`` = 0, else the copies of :func:`_copies` and a gathered kernel sum."""
    ob, th = sc.observer, sc.task
    N = z.N
    if _use_numba and int(round(ob.fresh * N)) == 0:
        fused = _cloud.copies_kernel_sums(
            w, neff, N, z.x, z.r, z.t, th.x, th.r, th.t, *_log_kernel_coefs(ob)
        )
        if fused is not None:
            n_copies, la = fused
            return N - n_copies, {nu: float(la[_CH[nu]]) for nu in _CH}
    idx, counts = _copies(w, sc, neff)
    keep = counts > 0
    lc = np.log(counts[keep].astype(np.float64))
    if _use_numba:
        la = _cloud.log_kernel_sums(
            lc, idx[keep], z.x, z.r, z.t, th.x, th.r, th.t, *_log_kernel_coefs(ob)
        )
        log_A = {nu: float(la[_CH[nu]]) for nu in _CH}
    else:
        Lk = log_kernel_matrix(z.x[idx[keep]], z.r[idx[keep]], z.t[idx[keep]], sc)
        log_A = {nu: float(logsumexp(lc + Lk[_CH[nu]])) for nu in _CH}
    return int(N - counts.sum()), log_A


def _Delta_r_at(
    sh: _Sharp, z: Belief, sc: Scenario, mode: str, kind: str, y0: np.ndarray
) -> DeltaR:
    """Lemma 2 at z♯ given by :func:`_sharp` (its θ are those of z).

    Paper scheme: the deterministic copies of :func:`_copies`. Systematic scheme without jitter:
    the copies' contribution bounded by :func:`systematic_log_A_max` (probability 1), the
    F = round(fresh N) fresh particles by Hoeffding, δ2 less :func:`systematic_fp_slack`.
    Jitter: uncertified (see :func:`Delta_r`).
    """
    ob, pv = sc.observer, sc.privacy
    N, N0 = z.N, ob.N0
    # N_eff = ⌊(1 + 1e-9)/Σw²⌋, the observer's formula (effective_sample_size), from the fused Σw²
    neff = int(math.floor((1.0 + 1e-9) / sh.sum_w2))
    if neff > N0:
        return DeltaR(0.0, False, neff, None, None, None, y0)
    d2 = pv.delta2
    if ob.jitter > 0:
        return DeltaR(
            None, True, neff, None, None, None, y0,
            reason="Lemma 2 has no bound for jittered copies (jitter > 0 moves them at random, "
            "reflected into Θ, possibly towards θ*)",
        )  # fmt: skip
    if ob.resampling == "paper":
        N_prime, log_A = _paper_copies_log_A(sh.w, z, sc, neff)
    else:  # systematic, jitter 0
        F = int(round(ob.fresh * N))
        M = N - F
        eta = systematic_fp_slack(N, M)
        if not d2 > eta:
            return DeltaR(
                None, True, neff, F, None, None, y0,
                reason=f"delta2 = {d2} is below the floating-point slack {eta:.3g}",
            )  # fmt: skip
        d2 = d2 - eta
        N_prime = F
        la = systematic_log_A_max(log_kernel_matrix(z.x, z.r, z.t, sc), sh.w, M)
        log_A = {nu: float(la[_CH[nu]]) for nu in _CH}
        # mode paper: no printed Lemma 2 for this scheme; the valid bound of the barrier's kind
        # below (the paper kind, mode paper's default: the per-ν sum with δ2/3 each)
    lS = sh.log_S
    if mode == "paper" and ob.resampling == "paper":
        E = {nu: E_pi_gamma(nu, sc) for nu in ("x", "r", "t")}
        val = Delta_r_paper(log_A, lS, N, N0, N_prime, E, d2)
        return DeltaR(
            val, True, neff, N_prime, "x+r+t", hoeffding_epsilon(N0, N_prime, d2, mode), y0
        )
    if kind == "paper":
        val = sum(
            Delta_r_sound(log_A[nu], lS[nu], N, N0, N_prime, E_pi_gamma(nu, sc), d2, terms=3)
            for nu in ("x", "r", "t")
        )
        eps = hoeffding_epsilon(N0, N_prime, d2, "sound", 3)
        return DeltaR(val, True, neff, N_prime, "x+r+t", eps, y0)
    if kind == "joint":
        f = "joint"
    else:
        bd = bounds_from_log_S(lS, sc.n, ob.sigma_x)
        f = TERMS[int(np.argmax([bd[t] for t in TERMS]))]
    val = Delta_r_sound(log_A[f], lS[f], N, N0, N_prime, E_pi_gamma(f, sc), d2)
    return DeltaR(val, True, neff, N_prime, f, hoeffding_epsilon(N0, N_prime, d2, "sound"), y0)


def Delta_r(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    y0: np.ndarray,
    mode: str | None = None,
    bound: str | None = None,
) -> DeltaR:
    """Δ_r of Lemma 2 at z♯ = update(z, pred, y0, sc) (its weights), pointwise, **conditional
    on y0**.

    0 when N_eff(z♯) > N0 (no resampling). Otherwise, with the copies A_ν = Σ_copies γ_ν and
    N' = N − Σ N_a fresh slots: mode paper — :func:`Delta_r_paper`; mode sound —
    :func:`Delta_r_sound` for the term f of the sound bound attaining the max at z♯ (ties: joint,
    x, r, t), the joint term for the joint bound, the three marginals with δ2/3 each for the
    paper kind. ``fresh`` > 0 is accounted for (fewer copies, more fresh slots).

    ``resampling="systematic"`` with ``jitter = 0`` (sound, both modes): the M = N − F ancestors
    (F = round(fresh N)) get counts c_i ∈ {⌊M w_i⌋, ⌈M w_i⌉} summing to M for every uniform
    draw (:func:`systematic_count_bounds`, proof there), so A_f ≤ A_max = Σ ⌊M w_i⌋ f_i + the
    R = M − Σ⌊M w_i⌋ largest f_i among particles with non-integer M w_i
    (:func:`systematic_log_A_max`) with probability 1, and the F fresh θ ~ π i.i.d. give
    Y = Σ_fresh f ∈ [0, F] with P[Y ≥ F(E_π f + ε')] ≤ exp(−2Fε'²), ε' = sqrt(log(1/δ2)/(2F)) —
    the sound radius N0 ε with N' = F. So Δ_r = log((A_max + F E_π f + N0 ε) / (N S_f(z♯))),
    and b(z') ≥ b(z♯) − Δ_r with probability ≥ 1 − δ2 (F = 0: no randomness left; δ2 only
    covers :func:`systematic_fp_slack`, which is also taken out of δ2 when F > 0). For the paper
    kind the three marginals with δ2/3 each, as above. Mode paper has no printed Lemma 2 for this
    scheme: the same valid construction for the barrier's kind (the paper kind by default).

    ``jitter > 0``: a triggered Δ_r is None (reason given). The jittered copy θ_i + σξ, reflected
    into Θ, can land closer to θ* than θ_i (f can rise from ≈ 0 to 1), the reflection folds the
    Gaussian into a non-Gaussian law on Θ, and E[f] after jitter has no closed form; a
    deterministic A_max would be M (all copies at θ*), which certifies nothing.
    """
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    kind = bound_kind(sc, mode, bound)
    y0 = check_point("y0", y0, sc.n)
    return _Delta_r_at(_sharp(z, pred, sc, y0), z, sc, mode, kind, y0)


# ============================================================================ Theorem 2, horizon
def Delta_tot(Db: float, Dr: float) -> float:
    """Δ_tot = Δ_b + Δ_r (Theorem 2)."""
    return Db + Dr


def delta_f(delta1: float, delta2: float) -> float:
    """δ_f = 1 − (1 − δ1)(1 − δ2) (Theorem 2): P[E1 ∩ E2] ≥ 1 − δ_f (ξ, ζ independent)."""
    return 1.0 - (1.0 - delta1) * (1.0 - delta2)


def alpha_thm2(Dtot: float, beta: float) -> float | None:
    """α = 1 − Δ_tot/β when β > Δ_tot (Theorem 2), else None. Needs b(z) ≥ β (z ∈ C^β)."""
    if beta is None or Dtot is None or not beta > Dtot:
        return None
    return 1.0 - Dtot / beta


def per_step_delta(epsilon: float, H: int) -> float:
    """Largest per-step δ with (1 − δ)^H ≥ 1 − ε: δ = 1 − (1 − ε)^{1/H} (§3, horizon)."""
    eps = _check_unit("epsilon", epsilon)
    if isinstance(H, bool) or not isinstance(H, int | np.integer) or H < 1:
        raise ParameterError.of("H", H, "an integer >= 1")
    return -math.expm1(math.log1p(-eps) / int(H))


def horizon_guarantee(b0: float, Delta_tots, delta_f: float) -> tuple[float, float]:
    """What holds over a horizon (SPEC §D): b(z_H) ≥ b(z_0) − Σ_k Δ_tot,k with probability
    ≥ (1 − δ_f)^H (per-step additive bounds chained; Theorem 2 itself cannot be iterated,
    SPEC §E6). Returns (the lower bound on b(z_H), the probability)."""
    D = np.asarray(Delta_tots, dtype=np.float64).ravel()
    if not np.all(np.isfinite(D)):
        raise ParameterError(
            "Delta_tots contains non-finite values: finite numbers only", "Delta_tots"
        )
    return float(b0 - D.sum()), float((1.0 - delta_f) ** D.size)


# ============================================================================ Remark 3, §6
def mu_max(rho_next: float, dbar: float, dt: float, Dq: float) -> float:
    """μ_max = min{1, (ϱ(t_{k+1}) − d̄Δt)/D_q} (Remark 3), 1 if D_q = 0 (both modes).

    Negative when ϱ(t_{k+1}) < d̄Δt (the envelope alone is then infeasible).
    """
    if Dq == 0.0:
        return 1.0
    return min(1.0, (rho_next - dbar * dt) / Dq)


def privacy_radius(
    budget: float, Delta_r: float | None, psi: float, G: Increment, e: float, cB: int
) -> float | None:
    """ρ_priv = G⁻¹((budget − Δ_r)/c_B − ψ) − e (SPEC §F): the ball ‖p − ȳ‖ ≤ ρ_priv is where
    Δ_b(p) + Δ_r ≤ budget. Negative when negative, +inf possible, None when undefined (the
    argument of G⁻¹ is negative, or Δ_r is None). Both modes (the mode's G, ψ, c_B)."""
    if Delta_r is None or budget is None:
        return None
    g = G.inverse((budget - Delta_r) / cB - psi)
    if g is None:
        return None
    return g - e


def mu_interval(
    beta: float | None,
    mu_max: float,
    mode: str,
    *,
    Delta_r: float | None,
    A1: float | None = None,
    B1: float | None = None,
    rho_priv: float | None = None,
    Dq: float | None = None,
) -> list[float] | None:
    """The closed μ-interval within [0, μ_max] where Δ_tot ≤ β (§6); None when β is None.

    Returned as [lo, hi], empty iff lo > hi. Endpoints give Δ_tot = β (α = 0).
    Mode paper, as printed: μ(A1 − B1) ≤ β − Δ_r − B1 (and β > min(A1, B1) + Δ_r).
    Mode sound: with ρ_priv = ρ_priv(β) (:func:`privacy_radius` with budget β), μ ≥
    1 − ρ_priv/D_q (any μ when D_q ≤ ρ_priv); empty if ρ_priv is undefined (None) or < 0.
    When no bound exists (undefined ρ_priv, D_q = 0 with ρ_priv < 0, Δ_r None, or the paper's
    conditions fail for every μ) the empty interval is reported as [1.0, 0.0].
    """
    if beta is None:
        return None
    hi = min(1.0, mu_max)
    empty = [1.0, 0.0]
    if Delta_r is None:
        return empty
    if mode == "paper":
        rhs = beta - Delta_r - B1
        slope = A1 - B1
        if slope > 0:
            return [0.0, min(hi, rhs / slope)]
        if slope < 0:
            return [max(0.0, rhs / slope), hi]
        return [0.0, hi] if rhs >= 0 else empty
    if rho_priv is None or rho_priv < 0:
        return empty
    if Dq == 0.0 or rho_priv == math.inf or Dq <= rho_priv:
        return [0.0, hi]
    return [max(0.0, 1.0 - rho_priv / Dq), hi]


# ============================================================================ b♯(y)
def _sharp_rows(z: Belief, pred: Prediction, Y: np.ndarray):
    """Chunks of log w + ℓ(y) for the rows of Y: yields (row slice, (k, N) array)."""
    K, N = Y.shape[0], z.N
    rows = max(1, _CHUNK_BYTES // (8 * 4 * max(N, 1)))
    for k0 in range(0, K, rows):
        sl = slice(k0, min(K, k0 + rows))
        yield sl, z.logw + log_likelihood(pred, Y[sl])


def barrier_sharp(
    z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario, kind: str | None = None
):
    """b♯(y) = b(z♯(y)), the barrier after the Bayesian update with observation y (§4.2).

    y (n,) gives a float, a batch (K, n) gives (K,) (vectorised over K and the particles).
    ``kind`` None takes ``sc.privacy.bound``. Uses the configured filter's exact update.
    """
    _check_zp(z, pred, sc)
    kind = bound_kind(sc, None, kind)
    Y, single = _check_points("y", y, sc.n)
    L4 = log_kernel_matrix(z.x, z.r, z.t, sc)
    out = np.empty(Y.shape[0])
    for sl, lw in _sharp_rows(z, pred, Y):
        S = log_S_batch(lw, L4)
        bd = bounds_from_log_S(
            {"x": S[:, 0], "r": S[:, 1], "t": S[:, 2], "joint": S[:, 3]}, sc.n, sc.observer.sigma_x
        )
        out[sl] = np.asarray(bd[kind]) - sc.privacy.gamma
    return float(out[0]) if single else out


def _softmax_rows(A: np.ndarray) -> np.ndarray:
    m = A.max(axis=1, keepdims=True)
    E = np.exp(A - m)
    E /= E.sum(axis=1, keepdims=True)
    return E


def barrier_sharp_gradient(
    z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario, kind: str | None = None
):
    """Exact gradient ∇_y b♯(y) of b♯(y) = b(z♯(y)) through the weight update (SPEC §F).

    d/dy log S_f(z♯(y)) = Σ_j (ŵ^f_j − w♯_j) ∇ℓ_j(y), ∇ℓ_j(y) = −M_j (y − a_j), ŵ^f ∝ w♯ f, so
    a term C_f − log S_f has gradient Σ_j (ŵ^f_j − w♯_j) M_j (y − a_j). The sound bound's
    gradient is its active term's (ties: joint, x, r, t); the paper kind sums the three
    marginal terms. y (n,) gives (n,), a batch (K, n) gives (K, n).
    """
    _check_zp(z, pred, sc)
    kind = bound_kind(sc, None, kind)
    Y, single = _check_points("y", y, sc.n)
    n, N = sc.n, z.N
    L4 = log_kernel_matrix(z.x, z.r, z.t, sc)
    s = z.support
    o = pred.a[int(np.argmax(s))]
    Mf = pred.M.reshape(N, n * n)
    Ma = np.einsum("jik,jk->ji", pred.M, pred.a - o)  # M_j (a_j − o)
    Ma[~s] = 0.0
    Mf = np.where(s[:, None], Mf, 0.0)
    out = np.empty(Y.shape)
    for sl, lw in _sharp_rows(z, pred, Y):
        ws = _softmax_rows(lw)
        if kind == "paper":
            C = sum(_softmax_rows(lw + L4[_CH[nu]]) for nu in ("x", "r", "t")) - 3.0 * ws
        elif kind == "joint":
            C = _softmax_rows(lw + L4[3]) - ws
        else:
            S = log_S_batch(lw, L4)
            bd = bounds_from_log_S(
                {"x": S[:, 0], "r": S[:, 1], "t": S[:, 2], "joint": S[:, 3]},
                n,
                sc.observer.sigma_x,
            )
            act = np.argmax(np.stack([bd[t] for t in TERMS], axis=1), axis=1)
            C = np.empty_like(lw)
            for i, term in enumerate(TERMS):
                rows = act == i
                if np.any(rows):
                    C[rows] = _softmax_rows(lw[rows] + L4[_CH[term]]) - ws[rows]
        C[:, ~s] = 0.0
        Msum = (C @ Mf).reshape(-1, n, n)  # Σ_j C_kj M_j
        out[sl] = np.einsum("kil,kl->ki", Msum, Y[sl] - o) - C @ Ma
    return out[0] if single else out


# ============================================================================ the fused pass
class CloudStats(NamedTuple):
    """What one pass over the particles gives the certificates (w_j > 0 particles only).

    lse_w: log Σ w_j (unnormalised log-weights); log_r_max, log_r_min: max/min of log r_j(ȳ);
    m, dM: curvature bounds (mode sound; 0 in mode paper); sum_w2_sharp: Σ (w♯_j)² at z♯(y0);
    log_S: log S_ν(z) for x, r, t, joint; n_support: number of particles with w > 0;
    log_S_sharp: log S_ν(z♯(y0)); lse_sharp: log Σ_j w_j p_j(y0) (z♯(y0)'s normaliser);
    v_sharp: log w_j + ℓ_j(y0) per particle (the fused pass only), from which z♯'s weights are
    one exponential each.
    """

    lse_w: float
    log_r_max: float
    log_r_min: float
    m: float
    dM: float
    sum_w2_sharp: float
    log_S: dict
    n_support: int
    log_S_sharp: dict
    lse_sharp: float
    v_sharp: np.ndarray | None = None  # the fused pass's log w + ℓ(y0) (−inf where w = 0)


def _stats_numpy(
    z: Belief, pred: Prediction, sc: Scenario, ybar: np.ndarray, y0: np.ndarray, mode: str
) -> CloudStats:
    """Reference implementation of the fused pass, from the library's own functions."""
    s = z.support
    lw = z.logw[s]
    lse_w = float(logsumexp(lw))
    ellb = (
        _ell_paper(z, sc.Delta, ybar[None])[0] if mode == "paper" else log_likelihood(pred, ybar)
    )[s]
    shift = float(logsumexp(lw + ellb)) - lse_w
    ell0 = log_likelihood(pred, y0)[s]
    v = lw + ell0
    lse_sh = float(logsumexp(v))
    lws = v - lse_sh
    sum_w2 = float(np.sum(np.exp(2.0 * lws)))
    if not (np.all(np.isfinite(ellb)) and np.all(np.isfinite(ell0))):
        raise ParameterError(
            "pred or the belief has non-finite values at particles with w > 0: finite only", "pred"
        )
    if mode == "sound":
        m, dM = curvature_bounds(pred.M, s)
    else:
        m, dM = 0.0, 0.0
    return CloudStats(
        lse_w,
        float(ellb.max() - shift),
        float(ellb.min() - shift),
        m,
        dM,
        sum_w2,
        log_S(z, sc, engine="numpy"),
        int(s.sum()),
        log_S_arrays(lws, z.x[s], z.r[s], z.t[s], sc, engine="numpy"),
        lse_sh,
    )


# The fused passes (numba) are in pcbfopt._cloud, chunked and vectorised (threaded from
# pcbfopt._kernels.PARALLEL_MIN_N particles on); this module keeps the numpy reference above.
if _cheb._HAVE_NUMBA:  # pragma: no cover - compiled
    from . import _cloud


def _log_kernel_coefs(ob) -> tuple[float, float, float]:
    """−1/(4σ_ν²), ν = x, r, t: log γ_ν = coefficient × squared distance (SPEC §C)."""
    return (
        -1.0 / (4.0 * ob.sigma_x**2),
        -1.0 / (4.0 * ob.sigma_r**2),
        -1.0 / (4.0 * ob.sigma_t**2),
    )


def _stats_numba(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    ybar: np.ndarray,
    y0: np.ndarray,
    mode: str,
    j1: int,
) -> CloudStats:
    ob, th = sc.observer, sc.task
    paper = mode == "paper"
    Dinv = np.linalg.inv(sc.Delta) if paper else np.zeros((sc.n, sc.n))
    res = _cloud.cloud_pass(
        z.logw, pred.a, pred.M, pred.c, z.xhat, Dinv, paper, not paper, z.x, z.r, z.t,
        th.x, th.r, th.t, *_log_kernel_coefs(ob), ybar, y0, j1,
    )  # fmt: skip
    if res is None:  # non-finite terms at particles with w = 0: the reference drops them first
        return _stats_numpy(z, pred, sc, ybar, y0, mode)
    m, sums, e, v = res
    if e[5] != 0.0:
        raise ParameterError(
            "pred or the belief has non-finite values at particles with w > 0: finite only", "pred"
        )
    lse = m + np.log(sums)  # log Σ exp(family)
    lse_w = float(lse[0])
    shift = float(lse[1]) - lse_w
    log_S_z = {nu: float(lse[q] - lse_w) for nu, q in (("x", 3), ("r", 4), ("t", 5), ("joint", 6))}
    log_S_sh = {
        nu: float(lse[q] - lse[2]) for nu, q in (("x", 7), ("r", 8), ("t", 9), ("joint", 10))
    }
    dM = 2.0 * float(e[3]) if not paper else 0.0
    return CloudStats(
        lse_w,
        float(e[0] - shift),
        float(e[1] - shift),
        float(e[2]),
        dM,
        float(e[6]),
        log_S_z,
        int(e[4]),
        log_S_sh,
        float(lse[2]),
        v,
    )


_use_numba = _cheb._HAVE_NUMBA and numba_allowed()


def _stats(z, pred, sc, ybar, y0, mode, j1: int | None = None) -> CloudStats:
    """The fused pass (numba) or its numpy reference; j1: the first particle with w > 0, if
    known."""
    if _use_numba:
        if j1 is None:
            j1 = int(np.argmax(np.isfinite(z.logw)))
        return _stats_numba(z, pred, sc, ybar, y0, mode, max(j1, 0))
    return _stats_numpy(z, pred, sc, ybar, y0, mode)


# ============================================================================ certificates()
def _num(v) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _vec(v) -> list | None:
    if v is None:
        return None
    return [_num(a) for a in np.asarray(v, dtype=np.float64).ravel()]


def certificates(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    mode: str | None = None,
    mu: float | None = None,
    u: np.ndarray | None = None,
    y: np.ndarray | None = None,
    beta: float | None = None,
    bound: str | None = None,
) -> dict:
    """All certificates of one step at (z, pred), agent at x = x_k, time t = t_k (SPEC §D, §G).

    Parameters
    ----------
    z, pred : the belief and ``predict(z, sc, rng)``.
    sc : Scenario (θ*, the agent, the envelope, the observer, ``privacy`` options).
    x : (n,) the agent's position x_k; t : t_k ≥ 0 (t_{k+1} = t_k + Δt).
    mode : "sound" | "paper" | None (the scenario's ``privacy.mode``).
    mu, u : Δ_b is reported at u if given (next nominal position p = x + Δt u), else at u_b(μ)
        if μ ∈ [0, 1] is given, else at μ = 0, i.e. the tracking control u_t (key
        ``Delta_b_at`` says which).
    y : the observation for z♯ (default y0 = x_q(t_{k+1})); Δ_r is conditional on it.
    beta : the level β of C^β (default ``privacy.beta``); enables alpha_thm2, mu_interval and the
        β checks.
    bound : the barrier's lower-bound kind (default :func:`bound_kind`).

    Returns
    -------
    dict
        The keys of SPEC §G minus the solver's: H_lower, b, log_S_x, log_S_r, log_S_t,
        log_S_joint, chebyshev_center, chebyshev_radius, psi, L (paper: ‖Δ⁻¹‖D; sound: k),
        kappa, A1, B1, Delta_b, Delta_r, Delta_tot, alpha, alpha_thm2, delta_f, mu_max,
        mu_interval, privacy_radius (budget (1 − α) b(z), or β when ``privacy.budget = "beta"``),
        envelope_center (x_q(t_{k+1})), envelope_radius (ϱ(t_{k+1}) − d̄Δt), feasible, reasons,
        conditional_on_y0 (always True); and extra keys: mode, bound, D, m, k, dM, c_B, e, D_q,
        u_p, u_t, t_next, rho_next, y0, budget, Delta_b_at, N_eff_sharp, resampling_triggered,
        N_prime, Delta_r_term, epsilon, beta. Vectors are lists; None = not applicable or not
        finite.

    ``feasible`` / ``reasons`` are the analytic checks of the *certified* program (Lemma 1's
    ball and §6), whatever ``privacy.privacy`` is configured; the verdict of the configured
    program (e.g. the default linearised one) is :func:`pcbfopt.feasibility.analyse`'s, which
    ``pcbfopt step`` reports. Identifiers (in :data:`REASONS`): "envelope"
    (ϱ(t_{k+1}) < d̄Δt), "privacy_radius" (ρ_priv undefined or < 0), "balls_disjoint" (the
    privacy ball B(ȳ, ρ_priv) misses the envelope ball B(x_q, ϱ − d̄Δt)),
    "Delta_r_uncertified" (resampling triggers but Lemma 2 does not apply to the configured
    scheme: jitter > 0; systematic without jitter is certified); with β: "barrier_below_beta"
    (b(z) < β), "beta_too_small" (β ≤ the least Δ_tot: min(A1, B1) + Δ_r in mode paper,
    A1 + Δ_r in mode sound), "mu_interval_empty".
    """
    # ---------------------------------------------------------------- validation (before work)
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    kind = bound_kind(sc, mode, bound)
    n = sc.n
    x = check_point("x", x, n)
    t = _check_real("t", t, "a finite time >= 0", lo=0.0)
    if mu is not None:
        mu = _check_real("mu", mu, "a number in [0, 1]")
        if not 0.0 <= mu <= 1.0:
            raise ParameterError.of("mu", mu, "a number in [0, 1]")
    if u is not None:
        u = check_point("u", u, n)
    if y is not None:
        y = check_point("y", y, n)
    beta = sc.privacy.beta if beta is None else _check_real("beta", beta, "a finite number > 0")
    if beta is not None and not beta > 0:
        raise ParameterError.of("beta", beta, "a finite number > 0")

    pv, ob = sc.privacy, sc.observer
    dt, dbar = sc.dt, sc.dbar
    t1 = t + dt
    xq = sc.reference(t1)
    rho1 = float(sc.envelope(t1))
    y0 = xq if y is None else y

    # ---------------------------------------------------------------- cloud and one pass
    core0 = None
    if _use_numba:  # the same checks in two scans (no N-sized masks unless some w = 0)
        src = z.xhat if mode == "paper" else pred.a
        j1, every = _cloud.support_scan(z.logw)
        pts = src if every else src[z.support]
        core0, finite = _cheb.extremes_and_finite(pts) if len(pts) else (None, True)
    else:
        pts = cloud_points(z, pred, mode)
        finite = bool(np.all(np.isfinite(pts)))
        j1 = None
    if not finite:
        raise ParameterError(
            ("belief.xhat" if mode == "paper" else "pred.a")
            + " has non-finite values at particles with w > 0: finite only",
            "pred",
        )
    geo = _cheb._geometry(pts, want_diameter=True, want_support=False, core0=core0)
    ybar, rho_c, D = geo.center, geo.radius, geo.diameter
    st = _stats(z, pred, sc, ybar, y0, mode, j1)

    bounds = bounds_from_log_S(st.log_S, n, ob.sigma_x)
    H = float(bounds[kind])
    b = H - pv.gamma
    ps = max(abs(st.log_r_max), abs(st.log_r_min))
    if mode == "paper":
        Lval = L_paper(sc.Delta, D)
        G = Increment(Lval, 0.0)
        m, dM = None, None
    else:
        m, dM = st.m, st.dM
        G = Increment(m * D + dM * rho_c, dM)
        Lval = G.k
    kap = kappa_n(pv.delta1, sc.Delta, n)
    e = e_radius(dbar, dt, kap)
    Dq = D_q(xq, ybar)
    cB = c_B(mode, kind)
    A1, B1 = A1_B1(ps, G, e, Dq, cB, mode)
    up, ut = u_p(ybar, x, dt), u_t(xq, x, dt)
    if u is not None:
        Db = Delta_b_at(x + dt * u, ybar, ps, G, e, cB)
        at = "u"
    else:
        Db = Delta_b(0.0 if mu is None else mu, ps, G, e, Dq, cB, mode)
        at = "u_t" if mu is None else "mu"

    # ---------------------------------------------------------------- Lemma 2 at z♯(y0)
    q = (1.0 + 1e-9) / st.sum_w2_sharp
    if math.floor(q * (1.0 - 1e-9)) > ob.N0:  # clearly no resampling (exact check otherwise)
        dr = DeltaR(0.0, False, int(math.floor(q)), None, None, None, y0)
    else:
        dr = _Delta_r_at(_sharp(z, pred, sc, y0, st), z, sc, mode, kind, y0)
    Dr = dr.value
    Dtot = None if Dr is None else Delta_tot(Db, Dr)

    # ---------------------------------------------------------------- Remark 3, §6, §F
    mmax = mu_max(rho1, dbar, dt, Dq)
    env_r = rho1 - dbar * dt
    budget = (1.0 - pv.alpha) * b if pv.budget == "alpha" else beta
    rho_priv = privacy_radius(budget, Dr, ps, G, e, cB)
    rho_beta = privacy_radius(beta, Dr, ps, G, e, cB) if beta is not None else None
    interval = mu_interval(beta, mmax, mode, Delta_r=Dr, A1=A1, B1=B1, rho_priv=rho_beta, Dq=Dq)

    reasons = []
    if env_r < 0:
        reasons.append("envelope")
    if rho_priv is None or rho_priv < 0:
        reasons.append("privacy_radius")
    elif env_r >= 0 and Dq > rho_priv + env_r:
        reasons.append("balls_disjoint")
    if dr.triggered and Dr is None:
        reasons.append("Delta_r_uncertified")
    if beta is not None:
        if b < beta:
            reasons.append("barrier_below_beta")
        if Dr is not None:
            least = (min(A1, B1) if mode == "paper" else A1) + Dr
            if beta <= least:
                reasons.append("beta_too_small")
        if interval[0] > interval[1]:
            reasons.append("mu_interval_empty")

    return {
        "H_lower": _num(H),
        "b": _num(b),
        "log_S_x": _num(st.log_S["x"]),
        "log_S_r": _num(st.log_S["r"]),
        "log_S_t": _num(st.log_S["t"]),
        "log_S_joint": _num(st.log_S["joint"]),
        "chebyshev_center": _vec(ybar),
        "chebyshev_radius": _num(rho_c),
        "psi": _num(ps),
        "L": _num(Lval),
        "kappa": _num(kap),
        "A1": _num(A1),
        "B1": _num(B1),
        "Delta_b": _num(Db),
        "Delta_r": _num(Dr),
        "Delta_tot": _num(Dtot),
        "alpha": _num(pv.alpha),
        "alpha_thm2": _num(alpha_thm2(Dtot, beta)),
        "delta_f": _num(delta_f(pv.delta1, pv.delta2)),
        "mu_max": _num(mmax),
        "mu_interval": None if interval is None else [float(interval[0]), float(interval[1])],
        "privacy_radius": _num(rho_priv),
        "envelope_center": _vec(xq),
        "envelope_radius": _num(env_r),
        "feasible": not reasons,
        "reasons": reasons,
        "conditional_on_y0": True,
        # extra keys
        "mode": mode,
        "bound": kind,
        "D": _num(D),
        "m": _num(m),
        "k": _num(G.k) if mode == "sound" else None,
        "dM": _num(dM),
        "c_B": cB,
        "e": _num(e),
        "D_q": _num(Dq),
        "u_p": _vec(up),
        "u_t": _vec(ut),
        "t_next": _num(t1),
        "rho_next": _num(rho1),
        "y0": _vec(y0),
        "budget": _num(budget),
        "beta": _num(beta),
        "Delta_b_at": at,
        "N_eff_sharp": int(dr.N_eff),
        "resampling_triggered": bool(dr.triggered),
        "N_prime": dr.N_prime,
        "Delta_r_term": dr.term,
        "epsilon": _num(dr.epsilon),
    }
