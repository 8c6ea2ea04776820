"""Theorem 2, the horizon, Remark 3 and §6 (method.md §4.10): Δ_tot = Δ_b + Δ_r,
δ_f = 1 − (1−δ1)(1−δ2), α = 1 − Δ_tot/β, the per-step guarantee over a horizon, μ_max, the
privacy radius ρ_priv and the μ-interval."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.common import _check_unit
from pcbfopt.pcbf.lemma1 import Increment

if TYPE_CHECKING:
    pass

__all__ = [
    "Delta_tot", "delta_f", "alpha_thm2", "per_step_delta", "horizon_guarantee", "mu_max",
    "privacy_radius", "mu_interval",
]


# ============================================================================ Theorem 2, horizon
def Delta_tot(Db: float, Dr: float) -> float:
    """Δ_tot = Δ_b + Δ_r (Theorem 2)."""
    return Db + Dr


def delta_f(delta1: float, delta2: float) -> float:
    """δ_f = 1 − (1 − δ1)(1 − δ2) (Theorem 2): P[E1 ∩ E2] ≥ 1 − δ_f (ξ, ζ independent)."""
    return 1.0 - (1.0 - delta1) * (1.0 - delta2)


def alpha_thm2(Dtot: float | None, beta: float | None) -> float | None:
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
    """What holds over a horizon (method.md §4.10): b(z_H) ≥ b(z_0) − Σ_k Δ_tot,k with probability
    ≥ (1 − δ_f)^H (per-step additive bounds chained; Theorem 2 itself cannot be iterated,
    method.md §11.6). Returns (the lower bound on b(z_H), the probability)."""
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
    budget: float | None, Delta_r: float | None, psi: float, G: Increment, e: float, cB: int
) -> float | None:
    """ρ_priv = G⁻¹((budget − Δ_r)/c_B − ψ) − e (method.md §5): the ball ‖p − ȳ‖ ≤ ρ_priv is where
    Δ_b(p) + Δ_r ≤ budget. Negative when negative, +inf possible, None when undefined (the
    argument of G⁻¹ is negative, or Δ_r or the budget is None). Both modes (the mode's G, ψ,
    c_B)."""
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
        if A1 is None or B1 is None:
            raise ParameterError("mu_interval in mode paper needs A1 and B1", "A1")
        rhs = beta - Delta_r - B1
        slope = A1 - B1
        if slope > 0:
            return [0.0, min(hi, rhs / slope)]
        if slope < 0:
            return [max(0.0, rhs / slope), hi]
        return [0.0, hi] if rhs >= 0 else empty
    if rho_priv is None or rho_priv < 0:
        return empty
    if Dq == 0.0 or rho_priv == math.inf:
        return [0.0, hi]
    if Dq is None:
        raise ParameterError("mu_interval in mode sound needs Dq", "Dq")
    if Dq <= rho_priv:
        return [0.0, hi]
    return [max(0.0, 1.0 - rho_priv / Dq), hi]
