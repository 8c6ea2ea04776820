"""Lemma 1: the barrier's drop over the observation ball, Δ_b (method.md §4.7, eqs. rsp_bound, lip).

The cloud (paper: the x̂_j of z; sound: the likelihood centres a_j), the log-ratios log r_j(y)
and ψ = B(z, ȳ), the increment bound (paper: L s, L = ‖Δ⁻¹‖ D; sound: g(s) = k s + dM s²/2),
κ_n(δ1) (Laurent–Massart), the controls u_p, u_t, u_b(μ), e = d̄Δt + κ_n, and Δ_b itself
(paper: μA1 + (1−μ)B1 as printed, method.md §11.2; sound: c_B(ψ + g((1−μ)D_q + e))). Every quantity
is evaluated pointwise at (belief, prediction) (method.md §11.6).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import logsumexp

from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    KINDS,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
    log_likelihood,
)
from pcbfopt.pcbf import chebyshev as _cheb
from pcbfopt.pcbf.common import MODES, _check_mode, _check_points, _check_unit, _check_zp

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = [
    "c_B", "cloud_points", "chebyshev_cloud", "log_r", "B", "psi", "spectral_norms",
    "curvature_bounds", "L_paper", "increment_bound", "increment_bound_inverse", "Increment",
    "kappa_n", "u_p", "u_t", "u_b", "e_radius", "D_q", "Delta_b_at", "A1_B1", "Delta_b",
]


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
    """m = max_j ‖M_j‖ and dM = 2 max_j ‖M_j − M_1‖ over w_j > 0 (method.md §4.4, mode sound).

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
    """g(s) = k s + dM s²/2 ≥ |log r_j(y) − log r_j(ȳ)| for ‖y − ȳ‖ ≤ s (method.md §4.4,
    mode sound).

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
    """The increment bound G(s) = k s + dM s²/2 and its inverse (method.md §4.7).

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
    """u_b(μ) = μ u_p + (1 − μ) u_t; x_k + Δt u_b = μ ȳ + (1 − μ) x_q (method.md §4.7; the printed
    u_b lacks the 1/Δt, method.md §11.2)."""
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
    probability claim where x_q passes through ȳ with small μ (method.md §11.2). Mode sound:
    c_B (ψ + g((1 − μ) D_q + e)), since ‖p − ȳ‖ = (1 − μ) D_q at u_b(μ).
    """
    if mode == "paper":
        A1, B1 = A1_B1(psi, G, e, Dq, cB, mode)
        return mu * A1 + (1.0 - mu) * B1
    return cB * (psi + G((1.0 - mu) * Dq + e))
