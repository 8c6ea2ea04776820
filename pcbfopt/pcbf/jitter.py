"""The resampling against jitter: the bound on b(z') after a jittered resampling, and the
one-step certificate it completes.

Lemma 2 bounds the resampling's drop for exact copies only. With jitter the copies' intents are
θ'_j = R(θ_{a_j} + σ ⊙ ε_j), ε_j ~ N(0, I) independent of everything the agent does, so the
jitter (and the fresh draws θ ~ π) is bounded with probability, as the observation noise in
Lemma 1: per-particle kernel bounds, Bennett's inequality over the independent terms, and the
integer boxes of the resampling's counts. Three modules below this one hold it, each importing
only the ones above it in this list:

- :mod:`pcbfopt.pcbf.resampling` — the primitives Lemma 2 shares (E_π[γ], the copies, the
  systematic count boxes, the floating-point slack, which bound applies);
- :mod:`pcbfopt.pcbf.jitter_point` — the derivation and the bound at one y
  (:func:`resampling_bound_at`, used by Lemma 2's Δ_r);
- :mod:`pcbfopt.pcbf.jitter_ball` — the bound over a ball of y (:func:`resampling_bound`, used by
  privacy "tight");
- this module — :func:`certify_resampled`, the certificate of one step after the observer's
  resampling (it needs the tight machinery, so it sits above :mod:`pcbfopt.pcbf.tight`), and
  the public names of the three below.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.params import check_point
from pcbfopt.pcbf.certify import certify
from pcbfopt.pcbf.common import bound_kind
from pcbfopt.pcbf.jitter_ball import resampling_bound
from pcbfopt.pcbf.jitter_point import (
    E_pi_square,
    JitterKernels,
    ResamplingBound,
    bennett_t,
    bernstein_t,
    deviation_t,
    folded_kernel_mean,
    greedy_max,
    kernel_bounds,
    p_out_ball,
    resampling_bound_at,
)
from pcbfopt.pcbf.lemma1 import e_radius, kappa_n
from pcbfopt.pcbf.resampling import RESAMPLING_BOUNDS, resampling_bound_kind
from pcbfopt.pcbf.theorem2 import delta_f
from pcbfopt.pcbf.tight import delta_r_over_ball

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = [
    "JitterKernels", "ResamplingBound", "kernel_bounds", "p_out_ball", "folded_kernel_mean",
    "E_pi_square", "bernstein_t", "bennett_t", "deviation_t", "greedy_max",
    "resampling_bound", "resampling_bound_at", "RESAMPLING_BOUNDS", "resampling_bound_kind",
    "ResampledCertificate", "certify_resampled",
]


# ============================================================================ one step
@dataclass(frozen=True)
class ResampledCertificate:
    """The certificate of one step after the observer's resampling.

    lower_bound : b(z') ≥ lower_bound with probability ≥ 1 − δ_f for the control u (None: the
        resampling's drop is uncertified, see ``reason``): min(L, J) with the jittered bound J
        ("jitter"), L − D with Lemma 2's worst case D over the ball ("lemma2", "systematic"),
        or L where no resampling can trigger ("none").
    sharp : the certificate of b♯ over the noise ball (:func:`pcbfopt.pcbf.certify.certify`).
    resampling : the jittered bound (resampling_bound "jitter"), else None.
    Delta_r : the scalar drop L − lower_bound (≥ 0).
    resampling_bound, delta_f, reason.
    """

    lower_bound: float | None
    sharp: object
    resampling: ResamplingBound | None
    Delta_r: float | None
    resampling_bound: str
    delta_f: float
    reason: str | None = None


def certify_resampled(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
                      u: np.ndarray, *, kind: str | None = None,
                      max_cells: int = 2_000) -> ResampledCertificate:
    """b(z') ≥ lower_bound for the control u with probability ≥ 1 − δ_f, δ_f = 1 − (1 − δ1)
    (1 − δ2): y ∈ B(x + Δt u, e) w.p. ≥ 1 − δ1 (Lemma 1), b♯ ≥ L there
    (:func:`pcbfopt.pcbf.certify.certify`), and the resampling by the bound
    ``privacy.resampling_bound`` selects (:mod:`pcbfopt.pcbf.jitter_ball`; the jitter, the
    offset and the fresh draws come after y and are independent of it, so the probabilities
    multiply)."""
    kind = bound_kind(sc, None, kind)
    cert = certify(z, pred, sc, x, t, u, kind=kind)
    n = sc.n
    p = check_point("x", x, n) + sc.dt * check_point("u", u, n)
    e = e_radius(sc.dbar, sc.dt, kappa_n(sc.privacy.delta1, sc.Delta, n))
    pv = sc.privacy
    df = delta_f(pv.delta1, pv.delta2)
    which = resampling_bound_kind(sc)
    L = float(cert.lower_bound)
    if which in ("jitter", "none"):
        jb = resampling_bound(z, pred, sc, (p, e), pv.delta2, kind=kind, max_cells=max_cells)
        if not jb.can_trigger:
            return ResampledCertificate(L, cert, jb, 0.0, "none", df)
        if which == "none":
            return ResampledCertificate(None, cert, None, None, "none", df,
                                        "resampling can trigger on the ball and "
                                        "resampling_bound = 'none'")
        low = min(L, jb.value)
        return ResampledCertificate(low, cert, jb, L - low, "jitter", df)
    d = delta_r_over_ball(z, pred, sc, p, e, kind=kind, max_cells=max_cells)
    if d.value is None:
        return ResampledCertificate(None, cert, None, None, which, df, d.reason)
    return ResampledCertificate(L - d.value, cert, None, d.value,
                                which if d.can_trigger else "none", df)
