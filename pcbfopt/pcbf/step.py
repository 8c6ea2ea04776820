"""Certificates of one control step: Lemma 1, Lemma 2, Theorem 2, Remark 3 and §6 (method.md §4).

Every quantity is evaluated **pointwise** at the current belief z and the observer's prediction
(``pcbfopt.observer.filter.predict``), before the observation y is known. The paper takes sup's
over the
whole information-state space 𝒵; those are infinite (ψ and L grow without limit with the cloud's
spread, method.md §11.6), so a pointwise value is the only finite reading. Each function states its
equation and its mode:

``mode="paper"``
    the formulas as printed: the cloud is the x̂_j of z, r_j from N(y; x̂_j, Δ) (the fixed-x̂
    reading under which the paper's gradient formula is exact), L = ‖Δ⁻¹‖ D, c_B = 3,
    Δ_b = μA1 + (1−μ)B1, Lemma 2 with ε = sqrt(log(3/δ2) / (2N0)). Reproduction only: the
    printed Δ_b fails its own probability claim (method.md §11.2).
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
resampling may trigger. With ``sharp`` (by default when the scenario's step program is the
linearised one or maximises privacy) the same pass also gives b♯(y0) and ∇b♯(y0), which the
step program needs (method.md §5): the builder then makes no pass of its own over the particles.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    bounds_from_log_S,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
)
from pcbfopt.params import check_point
from pcbfopt.pcbf import chebyshev as _cheb
from pcbfopt.pcbf import fused
from pcbfopt.pcbf.common import _CH, TERMS, _check_mode, _check_real, _check_zp, bound_kind
from pcbfopt.pcbf.lemma1 import (
    A1_B1,
    D_q,
    Delta_b,
    Delta_b_at,
    Increment,
    L_paper,
    c_B,
    cloud_points,
    e_radius,
    kappa_n,
    u_p,
    u_t,
)
from pcbfopt.pcbf.lemma2 import DeltaR, _Delta_r_at, _sharp
from pcbfopt.pcbf.theorem2 import (
    Delta_tot,
    alpha_thm2,
    delta_f,
    mu_interval,
    mu_max,
    privacy_radius,
)

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["REASONS", "certificates", "Certificates"]



#: Certificate modes (method.md §4).
MODES = ("sound", "paper")
#: Terms of the sound bound, in the order that breaks ties (method.md §4.8, Δ_r).
REASONS = (
    "envelope",
    "privacy_radius",
    "balls_disjoint",
    "Delta_r_uncertified",
    "barrier_below_beta",
    "beta_too_small",
    "mu_interval_empty",
)



# ============================================================================ certificates()

@dataclass(frozen=True, slots=True)
class Certificates:
    """What :func:`certificates` returns: every certificate of one step (method.md §4, §10.4).

    Attribute access (``c.Delta_r``, ``c.chebyshev_center``); :meth:`to_dict` gives the keys of
    ``pcbfopt step --json`` in that order (the JSON of method.md §10.4 minus the solver's keys).
    ``None`` means "does not apply, or not finite"; vectors are lists. The fields, in method.md
    §10.4's order, are documented in :func:`certificates`.
    """

    H_lower: float | None
    b: float | None
    log_S_x: float | None
    log_S_r: float | None
    log_S_t: float | None
    log_S_joint: float | None
    chebyshev_center: list[float] | None
    chebyshev_radius: float | None
    psi: float | None
    L: float | None
    kappa: float | None
    A1: float | None
    B1: float | None
    Delta_b: float | None
    Delta_r: float | None
    Delta_tot: float | None
    alpha: float | None
    alpha_thm2: float | None
    delta_f: float | None
    mu_max: float | None
    mu_interval: list[float] | None
    privacy_radius: float | None
    envelope_center: list[float] | None
    envelope_radius: float | None
    feasible: bool
    reasons: list[str]
    conditional_on_y0: bool
    mode: str
    bound: str
    D: float | None
    m: float | None
    k: float | None
    dM: float | None
    c_B: int
    e: float | None
    D_q: float | None
    u_p: list[float] | None
    u_t: list[float] | None
    t_next: float | None
    rho_next: float | None
    y0: list[float] | None
    budget: float | None
    beta: float | None
    Delta_b_at: str
    N_eff_sharp: int
    resampling_triggered: bool
    N_prime: int | None
    Delta_r_term: str | None
    epsilon: float | None
    b_sharp: float | None = None
    grad_b_sharp: list[float] | None = None
    #: which bound gave Delta_r: "none" (no resampling at z♯(y0)), "lemma2", "systematic",
    #: "jitter" (the jittered bound of pcbf.jitter at z♯(y0): Δ_r = b♯(y0) − its value)
    resampling_bound: str = "none"

    def to_dict(self) -> dict:
        """The fields as a dict with method.md §10.4's keys (lists copied:
        the dict is the caller's)."""
        return {f: (list(v) if isinstance(v := getattr(self, f), list) else v)
                for f in self.__slots__}


def _num(v) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _vec(v) -> list | None:
    if v is None:
        return None
    return [_num(a) for a in np.asarray(v, dtype=np.float64).ravel()]


#: Relative rounding margin added to ψ in mode sound (so to every Δ_b = c_B(ψ + G)).
_PSI_ROUND = 1e-11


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
    sharp: bool | None = None,
) -> Certificates:
    """All certificates of one step at (z, pred), agent at x = x_k, time t = t_k (method.md §4,
    §10.4).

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
    sharp : also b♯(y0) and ∇b♯(y0) (keys ``b_sharp``, ``grad_b_sharp``; y0 as for Δ_r), from
        the same pass over the particles: the values of :func:`pcbfopt.pcbf.sharp.barrier_sharp`
        and :func:`~pcbfopt.pcbf.sharp.barrier_sharp_gradient` at y0 for this bound kind
        (tested equal). None (default): when the scenario's step program needs them
        (``privacy.privacy = "linearised"`` or ``privacy.objective = "privacy"``, method.md §5).

    Returns
    -------
    Certificates
        A frozen dataclass; ``.to_dict()`` gives the keys of method.md §10.4 minus the solver's:
        H_lower,
        b, log_S_x, log_S_r, log_S_t,
        log_S_joint, chebyshev_center, chebyshev_radius, psi, L (paper: ‖Δ⁻¹‖D; sound: k),
        kappa, A1, B1, Delta_b, Delta_r, Delta_tot, alpha, alpha_thm2, delta_f, mu_max,
        mu_interval, privacy_radius (budget (1 − α) b(z), or β when ``privacy.budget = "beta"``),
        envelope_center (x_q(t_{k+1})), envelope_radius (ϱ(t_{k+1}) − d̄Δt), feasible, reasons,
        conditional_on_y0 (always True); and extra keys: mode, bound, D, m, k, dM, c_B, e, D_q,
        u_p, u_t, t_next, rho_next, y0, budget, Delta_b_at, N_eff_sharp, resampling_triggered,
        N_prime, Delta_r_term, epsilon, beta, b_sharp, grad_b_sharp. Vectors are lists; None =
        not applicable (b_sharp, grad_b_sharp: not asked for) or not finite.

    ``feasible`` / ``reasons`` are the analytic checks of the *certified* program (Lemma 1's
    ball and §6), whatever ``privacy.privacy`` is configured; the verdict of the configured
    program (e.g. the default linearised one) is :func:`pcbfopt.analysis.feasibility.analyse`'s,
    which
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
    if sharp is None:
        sharp = sc.privacy.privacy == "linearised" or sc.privacy.objective == "privacy"
    elif not isinstance(sharp, bool):
        raise ParameterError.of("sharp", sharp, "True, False or None (the scenario decides)")

    pv, ob = sc.privacy, sc.observer
    dt, dbar = sc.dt, sc.dbar
    t1 = t + dt
    xq = sc.reference(t1)
    rho1 = float(sc.envelope(t1))
    y0 = xq if y is None else y

    # ---------------------------------------------------------------- cloud and one pass
    # the compiled passes or their numpy references, decided once for the whole pass
    core0 = None
    cloud, cheb = fused.cloud_kernels(), kernels("chebyshev")
    if cloud is not None:  # the same checks in two scans (no N-sized masks unless some w = 0)
        src = z.xhat if mode == "paper" else pred.a
        j1, every = cloud.support_scan(z.logw)
        pts = src if every else src[z.support]
        core0, finite = _cheb.extremes_and_finite(pts, cheb) if len(pts) else (None, True)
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
    geo = _cheb._geometry(pts, want_diameter=True, want_support=False, core0=core0, nbk=cheb)
    ybar, rho_c, D = geo.center, geo.radius, geo.diameter
    st = fused._stats(z, pred, sc, ybar, y0, mode, j1, sharp, k=cloud)

    if sharp:  # z and z♯(y0) in one call (a call costs more than its arithmetic)
        both = bounds_from_log_S({nu: np.array((st.log_S[nu], st.log_S_sharp[nu]))
                                  for nu in st.log_S}, n, ob.sigma_x)
        bounds = {k: float(v[0]) for k, v in both.items()}
        bounds_sharp = {k: float(v[1]) for k, v in both.items()}
    else:
        bounds = bounds_from_log_S(st.log_S, n, ob.sigma_x)
    H = float(bounds[kind])
    b = H - pv.gamma
    ps = max(abs(st.log_r_max), abs(st.log_r_min))
    if mode == "sound":
        # rounding margin (as certify's): b(z♯) and b(z) are computed along different paths and
        # differ by ~1e-14 where Δ_b = 0 in exact arithmetic; ψ carries it into every Δ_b, A1,
        # ρ_priv and program built from these certificates
        ps += _PSI_ROUND * (1.0 + abs(b) + ps)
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
    b_sh, g_sh = _sharp_at_y0(st, bounds_sharp, kind, pv.gamma) if sharp else (None, None)

    # ------------------------------------------------------ Remark 3, §6, method.md §5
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
        if interval is None:  # mu_interval gives one for every β
            raise RuntimeError("mu_interval returned None for a β")
        if interval[0] > interval[1]:
            reasons.append("mu_interval_empty")

    return Certificates(
        H_lower=_num(H),
        b=_num(b),
        log_S_x=_num(st.log_S["x"]),
        log_S_r=_num(st.log_S["r"]),
        log_S_t=_num(st.log_S["t"]),
        log_S_joint=_num(st.log_S["joint"]),
        chebyshev_center=_vec(ybar),
        chebyshev_radius=_num(rho_c),
        psi=_num(ps),
        L=_num(Lval),
        kappa=_num(kap),
        A1=_num(A1),
        B1=_num(B1),
        Delta_b=_num(Db),
        Delta_r=_num(Dr),
        Delta_tot=_num(Dtot),
        alpha=_num(pv.alpha),
        alpha_thm2=_num(alpha_thm2(Dtot, beta)),
        delta_f=_num(delta_f(pv.delta1, pv.delta2)),
        mu_max=_num(mmax),
        mu_interval=None if interval is None else [float(interval[0]), float(interval[1])],
        privacy_radius=_num(rho_priv),
        envelope_center=_vec(xq),
        envelope_radius=_num(env_r),
        feasible=not reasons,
        reasons=reasons,
        conditional_on_y0=True,
        # extra keys
        mode=mode,
        bound=kind,
        D=_num(D),
        m=_num(m),
        k=_num(G.k) if mode == "sound" else None,
        dM=_num(dM),
        c_B=cB,
        e=_num(e),
        D_q=_num(Dq),
        u_p=_vec(up),
        u_t=_vec(ut),
        t_next=_num(t1),
        rho_next=_num(rho1),
        y0=_vec(y0),
        budget=_num(budget),
        beta=_num(beta),
        Delta_b_at=at,
        N_eff_sharp=int(dr.N_eff),
        resampling_triggered=bool(dr.triggered),
        N_prime=dr.N_prime,
        Delta_r_term=dr.term,
        resampling_bound=dr.resampling_bound,
        epsilon=_num(dr.epsilon),
        b_sharp=_num(b_sh),
        grad_b_sharp=None if g_sh is None or not all(map(math.isfinite, g_sh))
        else [float(v) for v in g_sh],
    )


def _sharp_at_y0(
    st: fused.CloudStats, bd: dict, kind: str, gamma: float
) -> tuple[float, list[float]]:
    """b♯(y0) and ∇b♯(y0) for the bound ``kind`` from the bounds ``bd`` of the pass's
    log S_ν(z♯(y0)) and the gradients of its four terms (method.md §5;
    :func:`pcbfopt.pcbf.sharp.barrier_sharp_gradient`'s rule: the sound bound's gradient is
    its active term's, ties in TERMS order; the paper kind sums the three marginal terms)."""
    if st.grad_terms is None:  # the pass ran with grad=True whenever sharp is asked for
        raise RuntimeError("the certificates' pass has no gradients of the bound terms")
    g = st.grad_terms.tolist()  # (4, n) in Python floats: n-vectors, no numpy calls
    if kind == "paper":
        grad = [a + b + c for a, b, c in zip(g[_CH["x"]], g[_CH["r"]], g[_CH["t"]], strict=True)]
    elif kind == "joint":
        grad = g[_CH["joint"]]
    else:  # the first largest in TERMS order, as numpy's argmax
        grad = g[_CH[TERMS[max(range(len(TERMS)), key=lambda i: bd[TERMS[i]])]]]
    return float(bd[kind]) - gamma, grad
