"""Lemma 2: the resampling's drop Δ_r (method.md §4.8), and its extension to systematic resampling.

Paper: Δ_r = Σ_ν log((A_ν + N0(E_π[Ȳ_ν] + ε)) / (N S_ν(z♯))), ε = sqrt(log(3/δ2) / (2 N0)).
Sound: the active term f of the sound bound only, with the Hoeffding radius of N' terms in
[0, 1/N0]. Systematic resampling without jitter: the copies' sum bounded with probability 1
(:func:`systematic_log_A_max`). With jitter: the bound of :mod:`pcbfopt.pcbf.jitter_point`.
Δ_r is computed at z♯(y0) and is conditional on y0. E_π[γ_ν] in closed form, the copies and the
systematic count boxes are in :mod:`pcbfopt.pcbf.resampling` (shared with the jittered bound).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, cast

import numpy as np
from scipy.special import logsumexp

from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    _lse_last_inplace,
    bounds_from_log_S,
    log_kernel_matrix,
    log_S_arrays,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
    log_likelihood,
)
from pcbfopt.params import check_point
from pcbfopt.pcbf import fused
from pcbfopt.pcbf.common import _CH, TERMS, _check_mode, _check_zp, bound_kind
from pcbfopt.pcbf.fused import _log_kernel_coefs, _stats_numba
from pcbfopt.pcbf.jitter_point import fresh_tail, resampling_bound_at
from pcbfopt.pcbf.resampling import (
    E_pi_gamma,
    _copies,
    resampling_bound_kind,
    systematic_count_bounds,
    systematic_fp_slack,
)

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = [
    "hoeffding_epsilon", "E_pi_gamma", "Delta_r_paper", "Delta_r_sound", "systematic_fp_slack",
    "systematic_count_bounds", "systematic_log_A_max", "DeltaR", "Delta_r",
]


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
    tail: float | None = None,
) -> float:
    """Lemma 2 for one term f of the sound bound (mode sound), at z♯:

    Δ_r = log((A_f + N0((N'/N0) E_π[f] + ε)) / (N S_f(z♯))), ε = sqrt(N' log(terms/δ2)/(2N0²))
    (Hoeffding for the N' fresh terms f(θ_b)/N0 ∈ [0, 1/N0]). Then b(z') ≥ b(z♯) − Δ_r with
    probability ≥ 1 − δ2/terms for this term. ``tail``: another valid deviation of the fresh
    sum at level δ2/terms in place of N0 ε (the systematic scheme's
    :func:`pcbfopt.pcbf.jitter_point.fresh_tail`).
    """
    if tail is None:
        tail = N0 * hoeffding_epsilon(N0, N_prime, delta2, "sound", terms)
    return _log_add(log_A_f, N_prime * E_f + tail) - math.log(N) - log_S_f


# ---------------------------------------------------------------- Lemma 2, systematic scheme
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
    # log-sum-exps of fresh temporaries (scipy's logsumexp costs ~6x: ~0.2 ms a call at N = 10³)
    if base_idx.size:
        base = _lse_last_inplace(np.log(lo[base_idx].astype(np.float64)) + lf2[:, base_idx])
    else:
        base = np.full(lf2.shape[0], -np.inf)
    if R > 0:
        units = np.repeat(np.arange(lo.shape[0]), hi - lo)
        vals = lf2[:, units]
        if R < units.shape[0]:
            vals = -np.partition(-vals, R - 1, axis=1)[:, :R]
        extra = _lse_last_inplace(vals)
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
    #: which bound applied: "none" (no resampling at z♯(y0)), "lemma2", "systematic", "jitter"
    resampling_bound: str = "none"
    #: the jittered bound's parts (resampling_bound "jitter"), else None
    jitter: object | None = None


class _Sharp:
    """z♯(y0): its weights ``w`` (computed on first use: Lemma 2 needs them only when the
    resampling triggers), Σ (w♯_j)², log S_ν(z♯) (ν = x, r, t, joint)."""

    __slots__ = ("_w", "_make", "sum_w2", "log_S")

    def __init__(self, make: Callable[[], np.ndarray], sum_w2: float, log_S: dict) -> None:
        self._w: np.ndarray | None = None
        self._make = make
        self.sum_w2 = sum_w2
        self.log_S = log_S

    @property
    def w(self) -> np.ndarray:
        if self._w is None:
            self._w = self._make()
        return self._w


def _sharp(
    z: Belief, pred: Prediction, sc: Scenario, y0: np.ndarray, st: fused.CloudStats | None = None
) -> _Sharp:
    """The weights of z♯(y0) = update(z, pred, y0, sc) (paper eq. weight update, log w + ℓ(y0)
    − lse; tested equal to the observer's), without its Kalman update, with Σ w♯² and the
    log-sums of z♯. ``st``: the fused pass at this y0, whose sums are reused (only the
    weights are computed then, when asked for)."""
    cloud = fused.cloud_kernels()
    if cloud is not None:
        if st is None:
            ybar = np.zeros(sc.n)  # ℓ(ȳ) is not used here
            st = _stats_numba(z, pred, sc, ybar, y0, "sound", int(np.argmax(z.support)), False,
                              cloud)
        lse = st.lse_sharp
        if st.v_sharp is not None:
            make = lambda: cloud.sharp_weights_from_v(st.v_sharp, lse)  # noqa: E731
        else:  # the numpy reference of the pass was used (non-finite terms at w = 0)
            make = lambda: cloud.sharp_weights(z.logw, pred.a, pred.M, pred.c, y0, lse)  # noqa: E731
        return _Sharp(make, st.sum_w2_sharp, st.log_S_sharp)
    v = z.logw + log_likelihood(pred, y0)
    lws = v - logsumexp(v)
    w = np.exp(lws)
    return _Sharp(
        lambda: w, float(w @ w), log_S_arrays(lws, z.x, z.r, z.t, sc, engine="numpy")
    )


def _paper_copies_log_A(w: np.ndarray, z: Belief, sc: Scenario, neff: int) -> tuple[int, dict]:
    """The paper scheme's copies at z♯ (weights w): N' = N − Σ N_a and log A_ν = log Σ_a N_a
    γ_ν(θ_a) (ν = x, r, t, joint). numba: one fused kernel
    (:func:`pcbfopt._compiled.cloud.copies_kernel_sums`) when ``fresh`` = 0, else the copies of
    :func:`_copies` and a gathered kernel sum."""
    ob, th = sc.observer, sc.task
    N = z.N
    cloud = fused.cloud_kernels()
    if cloud is not None and int(round(ob.fresh * N)) == 0:
        hit = cloud.copies_kernel_sums(
            w, neff, N, z.x, z.r, z.t, th.x, th.r, th.t, *_log_kernel_coefs(ob)
        )
        if hit is not None:
            n_copies, la = hit
            return N - n_copies, {nu: float(la[_CH[nu]]) for nu in _CH}
    idx, counts = _copies(w, sc, neff)
    keep = counts > 0
    lc = np.log(counts[keep].astype(np.float64))
    if cloud is not None:
        la = cloud.log_kernel_sums(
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
    F = round(fresh N) fresh particles by the least of Hoeffding, Bennett and Markov
    (:func:`pcbfopt.pcbf.jitter_point.fresh_tail`), δ2 less :func:`systematic_fp_slack`.
    Jitter: uncertified (see :func:`Delta_r`).
    """
    ob, pv = sc.observer, sc.privacy
    N, N0 = z.N, ob.N0
    # N_eff = ⌊(1 + 1e-9)/Σw²⌋, the observer's formula (effective_sample_size), from the fused Σw²
    neff = int(math.floor((1.0 + 1e-9) / sh.sum_w2))
    if neff > N0:
        return DeltaR(0.0, False, neff, None, None, None, y0)
    d2 = pv.delta2
    which = resampling_bound_kind(sc)
    if which == "none":
        return DeltaR(None, True, neff, None, None, None, y0,
                      reason="resampling_bound = 'none': the resampling's drop is not bounded")
    if which == "jitter":
        # b(z') ≥ J with probability ≥ 1 − δ2 (pcbf.jitter), J fixed before the jitter is drawn;
        # the scalar drop is b♯(y0) − J (≥ 0 kept: Δ_r ≥ 0 is assumed downstream)
        jb = resampling_bound_at(z, sh.w, sc, d2, kind=kind)
        bs = float(bounds_from_log_S(sh.log_S, sc.n, ob.sigma_x)[kind]) - pv.gamma
        return DeltaR(max(0.0, bs - jb.value), True, neff, int(round(ob.fresh * N)), jb.term,
                      jb.deviation_part, y0, resampling_bound="jitter", jitter=jb)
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
        # the (4, N) log-kernels: one log A_max per row, an array
        la = cast(np.ndarray, systematic_log_A_max(log_kernel_matrix(z.x, z.r, z.t, sc), sh.w, M))
        log_A = {nu: float(la[_CH[nu]]) for nu in _CH}
        # mode paper: no printed Lemma 2 for this scheme; the valid bound of the barrier's kind
        # below (the paper kind, mode paper's default: the per-ν sum with δ2/3 each)
    lS = sh.log_S
    if mode == "paper" and ob.resampling == "paper":
        E = {nu: E_pi_gamma(nu, sc) for nu in ("x", "r", "t")}
        val = Delta_r_paper(log_A, lS, N, N0, N_prime, E, d2)
        return DeltaR(
            val, True, neff, N_prime, "x+r+t", hoeffding_epsilon(N0, N_prime, d2, mode), y0,
            resampling_bound=which,
        )
    syst = ob.resampling == "systematic"  # F fixed: the fresh sum's tail by fresh_tail

    def tail(nu: str, terms: int) -> float | None:
        return fresh_tail(N_prime, nu, sc, d2 / terms) if syst else None

    if kind == "paper":
        val = sum(
            Delta_r_sound(log_A[nu], lS[nu], N, N0, N_prime, E_pi_gamma(nu, sc), d2, terms=3,
                          tail=tail(nu, 3))
            for nu in ("x", "r", "t")
        )
        eps = hoeffding_epsilon(N0, N_prime, d2, "sound", 3)
        return DeltaR(val, True, neff, N_prime, "x+r+t", eps, y0, resampling_bound=which)
    if kind == "joint":
        f = "joint"
    else:
        bd = bounds_from_log_S(lS, sc.n, ob.sigma_x)
        f = TERMS[int(np.argmax([bd[t] for t in TERMS]))]
    tf = tail(f, 1)
    val = Delta_r_sound(log_A[f], lS[f], N, N0, N_prime, E_pi_gamma(f, sc), d2, tail=tf)
    eps = hoeffding_epsilon(N0, N_prime, d2, "sound") if tf is None else tf / N0
    return DeltaR(val, True, neff, N_prime, f, eps, y0, resampling_bound=which)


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
    Y = Σ_fresh f ∈ [0, F] with P[Y ≥ F E_π f + t] ≤ δ2, t the least of Hoeffding's
    sqrt(F log(1/δ2)/2), Bennett's (variance F E_π f²) and Markov's
    (:func:`pcbfopt.pcbf.jitter_point.fresh_tail`). So
    Δ_r = log((A_max + F E_π f + t) / (N S_f(z♯))), and b(z') ≥ b(z♯) − Δ_r with probability
    ≥ 1 − δ2 (F = 0: no randomness left; δ2 only covers :func:`systematic_fp_slack`, which is
    also taken out of δ2 when F > 0). For the paper
    kind the three marginals with δ2/3 each, as above. Mode paper has no printed Lemma 2 for this
    scheme: the same valid construction for the barrier's kind (the paper kind by default).

    ``jitter > 0`` (or ``privacy.resampling_bound = "jitter"``): Lemma 2's copies are not exact
    (the jittered copy θ_i + σξ, reflected into Θ, can land closer to θ* than θ_i), so the
    bound of :mod:`pcbfopt.pcbf.jitter` applies instead: b(z') ≥ J with probability ≥ 1 − δ2
    over the jitter and the fresh draws, J from closed-form kernel bounds, Bennett's inequality
    and the count boxes of every offset; Δ_r = max(0, b♯(y0) − J), ``resampling_bound``
    "jitter" and the parts in ``jitter``. ``resampling_bound = "none"``: a triggered Δ_r is None
    (reason given).
    """
    _check_zp(z, pred, sc)
    mode = _check_mode(sc, mode)
    kind = bound_kind(sc, mode, bound)
    y0 = check_point("y0", y0, sc.n)
    return _Delta_r_at(_sharp(z, pred, sc, y0), z, sc, mode, kind, y0)
