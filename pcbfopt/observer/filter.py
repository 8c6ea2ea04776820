"""The observer: a Rao–Blackwellized particle filter over intents (paper §2, method.md §2).

Each particle j carries an intent θ_j = (x_j, r_j, t_j) and a Kalman estimate (x̂_j, P_j) of the
agent's position under the observer's model ẋ = f_θ(x) + d̄𝔹, f_θ(x) = −λ(θ)(x − x(θ)).
Everything is vectorised over particles; weights live in log space.

Two filter variants (``observer.filter``):

``"consistent"`` (default)
    the textbook RBPF: x̂⁻ = x̂ + Δt f_θ(x̂), P⁻ = (1 − λΔt)² P + Δt² Σ, and the marginal
    likelihood p_j(y) = N(y; x̂⁻_j, P⁻_j + Δ).
``"paper"``
    as printed: x̂⁻ gets an extra draw ξ ~ N(0, Δt² Σ), P⁻ = λ² P + Σ, and the likelihood
    N(y; x̂♯_j, Δ) of the *posterior* estimate.

In both, log p_j(y) is the exact quadratic ℓ_j(y) = c_j − ½ (y − a_j)ᵀ M_j (y − a_j) returned by
:func:`predict` as a :class:`Prediction`; certificates and step programs are built from it before
y is known.

Resampling (``observer.resampling``): ``"paper"`` — the top-N_eff replication scheme of §2
(copies of the N_eff highest-weight particles, the rest re-initialised from π); ``"systematic"``
— systematic resampling of all N by weight. Remedies against freezing (method.md §2): ``jitter``
(Gaussian jitter of the copies' θ, reflected into Θ) and ``fresh`` (a fraction of particles
re-drawn from π at every resampling).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import logsumexp

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.observer.belief import Belief
from pcbfopt.params import check_point, lambda_gain

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = [
    "Prediction",
    "ScaledPrior",
    "StepResult",
    "predict",
    "log_likelihood",
    "log_likelihood_ratio",
    "update",
    "effective_sample_size",
    "paper_copies",
    "top_weights",
    "systematic_ancestors",
    "resample",
    "step",
    "step_detailed",
    "distinct_count",
    "neff_distinct",
    "prior_std",
]

_LOG_2PI = float(np.log(2.0 * np.pi))


class ScaledPrior(NamedTuple):
    """P⁻_j = s_j P_j + e I, as :func:`predict`'s fused path keeps it instead of the array:
    P the belief's (N, n, n) covariances (not copied), s (N,) the scales ((1 − λΔt)², or λ² for
    the paper filter), e the added variance (Δt² Σ, or Σ)."""

    P: np.ndarray
    s: np.ndarray
    e: float

    def array(self) -> np.ndarray:
        return self.s[:, None, None] * self.P + self.e * np.eye(self.P.shape[1])


@dataclass(frozen=True, eq=False)
class Prediction:
    """The likelihood quadratic of one filter step (method.md §2), known before y.

    ℓ_j(y) = c_j − ½ (y − a_j)ᵀ M_j (y − a_j) = log p_j(y).

    Attributes
    ----------
    a : (N, n) prior means x̂⁻_j (for ``"paper"``, including the drawn ξ_j).
    M : (N, n, n) SPD curvature: (P⁻+Δ)⁻¹ (consistent) or (P⁻+Δ)⁻¹Δ(P⁻+Δ)⁻¹ (paper).
    c : (N,) log-normalisers: −½ log det 2π(P⁻+Δ) (consistent) or −½ log det 2πΔ (paper).
    prior : the prior covariances P⁻_j as given: an (N, n, n) array, or a :class:`ScaledPrior`
        (predict's fused path gives one: writing P⁻, n² doubles a particle, cost about a quarter
        of the prediction's time, and :func:`update` forms each P⁻_j in registers from it).
    Pminus : (N, n, n) P⁻_j as an array (formed from a ScaledPrior on first access and kept,
        from the belief's P, which must not be modified in place meanwhile; pcbfopt never does).
    Sinv : (N, n, n) (P⁻_j + Δ)⁻¹, used by the Kalman gain.
    filter : the filter variant that produced it.
    """

    a: np.ndarray
    M: np.ndarray
    c: np.ndarray
    prior: np.ndarray | ScaledPrior
    Sinv: np.ndarray
    filter: str

    @functools.cached_property
    def Pminus(self) -> np.ndarray:
        """P⁻_j as an (N, n, n) array (see ``prior``)."""
        p = self.prior
        return p.array() if isinstance(p, ScaledPrior) else p

    def _scaled(self) -> bool:
        """Whether P⁻ was given as a :class:`ScaledPrior`."""
        return isinstance(self.prior, ScaledPrior)

    def _prior_parts(self) -> ScaledPrior:
        """P⁻ as (P, s, e) for the fused update: the ScaledPrior given (also after the array
        was formed: the update is the same whether or not P⁻ was read), or (P⁻, 1, 0)."""
        p = self.prior
        if isinstance(p, ScaledPrior):
            return p
        return ScaledPrior(p, np.ones(p.shape[0]), 0.0)

    @property
    def N(self) -> int:
        return self.a.shape[0]

    @property
    def from_predict(self) -> bool:
        """Whether :func:`predict` made it (M_j SPD by construction; a hand-made prediction is
        validated by the certificates before any work)."""
        return bool(self.__dict__.get("_from_predict", False))


def _mark(pred: Prediction) -> Prediction:
    pred.__dict__["_from_predict"] = True
    return pred


def _check_belief(z: Belief, sc: Scenario) -> None:
    if not isinstance(z, Belief):
        raise ParameterError.of("z", type(z).__name__, "a pcbfopt.Belief")
    if z.n != sc.n:
        raise ParameterError.of("z.n", z.n, f"the scenario's n = {sc.n}")


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "a numpy.random.Generator (seeded by the caller)")
    return rng


def _inv_spd(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse and log-determinant of SPD (N, n, n) matrices."""
    _, logdet = np.linalg.slogdet(S)
    return np.linalg.inv(S), logdet


def predict(z: Belief, sc: Scenario, rng: np.random.Generator | None = None) -> Prediction:
    """Propagation step and likelihood quadratic (paper §2 "Propagation Step", method.md §2).

    ``filter="paper"`` draws ξ_j ~ N(0, Δt² Σ) per particle and needs ``rng``. With the fused
    kernels, ``Pminus`` is held as a :class:`ScaledPrior` (s_j P_j + e I over the belief's own
    P) and formed when first read.
    """
    _check_belief(z, sc)
    ob = sc.observer
    paper = ob.filter == "paper"
    xi = None
    if paper:
        rng = _check_rng(rng)
        xi = (sc.dt * ob.sigma * sc.dbar) * rng.standard_normal(z.xhat.shape)
    kern = kernels("observer")
    if kern is not None:
        a, M, c, (scale, e), Sinv = kern.predict_fused(
            z.x,
            z.r,
            z.t,
            z.xhat,
            z.P,
            sc.dt,
            sc.dbar,
            sc.domain.R,
            (ob.sigma * sc.dbar) ** 2,
            ob.Delta,
            paper,
            xi,
        )
        Pm = ScaledPrior(z.P, scale, e)  # P⁻ = s P + e I, formed when read (or by update)
        return _mark(Prediction(a=a, M=M, c=c, prior=Pm, Sinv=Sinv, filter=ob.filter))
    return _mark(_predict_numpy(z, sc, xi))


def _predict_numpy(z: Belief, sc: Scenario, xi: np.ndarray | None) -> Prediction:
    """Reference numpy implementation of :func:`predict` (ξ given for the paper filter)."""
    ob = sc.observer
    dt, dbar = sc.dt, sc.dbar
    lam = lambda_gain(z.r, z.t, dbar, sc.domain.R)
    a = z.xhat - (dt * lam)[:, None] * (z.xhat - z.x)
    n = sc.n
    eye = np.eye(n)
    Sigma = (ob.sigma * dbar) ** 2
    if ob.filter == "consistent":
        Pm = ((1.0 - lam * dt) ** 2)[:, None, None] * z.P + (dt * dt * Sigma) * eye
    else:
        a = a + xi
        Pm = (lam * lam)[:, None, None] * z.P + Sigma * eye
    Sinv, logdetS = _inv_spd(Pm + ob.Delta)
    if ob.filter == "consistent":
        M = Sinv
        c = -0.5 * (n * _LOG_2PI + logdetS)
    else:
        M = Sinv @ ob.Delta @ Sinv
        _, logdetD = np.linalg.slogdet(ob.Delta)
        c = np.full(z.N, -0.5 * (n * _LOG_2PI + logdetD))
    return Prediction(a=a, M=M, c=c, prior=Pm, Sinv=Sinv, filter=ob.filter)


def log_likelihood(pred: Prediction, y: np.ndarray) -> np.ndarray:
    """ℓ_j(y) = c_j − ½ (y − a_j)ᵀ M_j (y − a_j) (method.md §2).

    ``y`` of shape (n,) gives (N,); a batch (K, n) gives (K, N).
    """
    y = np.asarray(y, dtype=np.float64)
    a, M = pred.a, pred.M
    n = a.shape[-1]
    d = [y[..., None, i] - a[:, i] for i in range(n)]  # d_i = y_i − a_ji, each (..., N)
    q = None
    for i in range(n):  # Σ_i M_ii d_i² + Σ_{i<k} (M_ik + M_ki) d_i d_k: 3-4× an einsum
        for k in range(i, n):
            term = d[i] * d[k]
            term *= M[:, i, i] if k == i else M[:, i, k] + M[:, k, i]
            q = term if q is None else np.add(q, term, out=q)
    assert q is not None  # n ≥ 1
    return pred.c - 0.5 * q


def log_likelihood_ratio(z: Belief, pred: Prediction, y: np.ndarray) -> np.ndarray:
    """log r_j(y) = ℓ_j(y) − log Σ_i w_i p_i(y) (paper eq. observation likelihood ratio)."""
    ell = log_likelihood(pred, y)
    lw = z.logw_normalised
    return ell - logsumexp(lw + ell, axis=-1, keepdims=True)


def update(z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario) -> Belief:
    """Kalman update and weight update z ↦ z♯ (paper eq. weight update, in log space).

    log w♯_j = log w_j + ℓ_j(y) − logsumexp(log w + ℓ(y)); x̂♯ = a + K(y − a),
    P♯ = (I − K)P⁻ with K = P⁻(P⁻ + Δ)⁻¹. θ is unchanged. The fused path computes P♯ as KΔ
    when Δ is diagonal (the same matrix: (I − K)P⁻ = P⁻S⁻¹Δ; it avoids the cancellation of
    P⁻ − KP⁻ when P⁻ ≫ Δ) and forms P⁻ from predict's :class:`ScaledPrior` in registers.
    """
    _check_belief(z, sc)
    y = check_point("y", y, sc.n)
    if pred.N != z.N:
        raise ParameterError.of("pred.N", pred.N, f"the belief's N = {z.N}")
    N, n = z.N, z.n
    prior = pred._prior_parts()
    for name, arr, shape in (
        ("pred.Pminus.P" if pred._scaled() else "pred.Pminus", prior.P, (N, n, n)),
        ("pred.Pminus.s", prior.s, (N,)),
        ("pred.Sinv", pred.Sinv, (N, n, n)),
        ("pred.a", pred.a, (N, n)),
    ):
        if np.shape(arr) != shape:
            raise ParameterError(
                f"{name} has shape {np.shape(arr)}: shape {shape} (the belief's N, n) is accepted",
                name,
            )
    kern = kernels("observer")
    if kern is not None:
        xhat, P, lw = kern.update_fused(
            pred.a, pred.M, pred.c, prior.P, pred.Sinv, z.logw, y, sc.observer.Delta, prior.s,
            prior.e,
        )
    else:
        xhat, P, lw = _update_numpy(z, pred, y)
    return Belief.trusted(z.x, z.r, z.t, xhat, P, lw)


def _update_numpy(z: Belief, pred: Prediction, y: np.ndarray):
    """Reference numpy implementation of :func:`update`: (x̂♯, P♯, log w♯)."""
    K = pred.Pminus @ pred.Sinv
    d = y - pred.a
    xhat = pred.a + np.einsum("jik,jk->ji", K, d)
    P = pred.Pminus - K @ pred.Pminus
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    ell = pred.c - 0.5 * np.einsum("ji,jik,jk->j", d, pred.M, d)
    lw = z.logw + ell
    return xhat, P, lw - logsumexp(lw)


# --------------------------------------------------------------------------- resampling
def effective_sample_size(z: Belief | np.ndarray) -> int:
    """N_eff = ⌊(1 + 1e-9) / Σ w²⌋ (paper eq. effective sample size; method.md §2.4 tolerance)."""
    w = z.w if isinstance(z, Belief) else np.asarray(z, dtype=np.float64)
    return int(np.floor((1.0 + 1e-9) / np.dot(w, w)))


def top_weights(w: np.ndarray, k: int) -> np.ndarray:
    """Indices, in index order, of the k largest weights, ties to the lower index — the set of
    the first k entries of a stable descending sort, in O(N) (a partition, not a sort)."""
    N = w.shape[0]
    if k >= N:
        return np.arange(N)
    # the k-th largest weight (partitioning w itself: 4× faster than partitioning −w, a copy)
    th = float(np.partition(w, N - k)[N - k])
    mask = w > th
    mask[np.flatnonzero(w == th)[: k - int(np.count_nonzero(mask))]] = True
    return np.flatnonzero(mask)


def paper_copies(w: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the paper's scheme (§2 "Resampling Step"): indices and counts.

    M♯ = the N_eff highest-weight particles (stable descending sort: ties to the lower index),
    w_eff = Σ_{a∈M♯} w_a, N_a = ⌊(1 + 1e-12) w_a N / w_eff⌋ (may be 0). Returns
    (idx (N_eff,), counts (N_eff,)) in descending weight order.
    """
    w = np.asarray(w, dtype=np.float64)
    neff = effective_sample_size(w)
    sel = top_weights(w, neff)
    order = sel[np.argsort(-w[sel], kind="stable")]  # = argsort(-w, "stable")[:neff]
    weff = w[order].sum()
    counts = np.floor((1.0 + 1e-12) * w[order] * N / weff).astype(np.int64)
    return order, counts


def systematic_ancestors(w: np.ndarray, M: int, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: M ancestor indices by weight (one uniform draw)."""
    cw = np.cumsum(w)
    cw /= cw[-1]
    u = (rng.random() + np.arange(M)) / M
    return np.minimum(np.searchsorted(cw, u, side="right"), len(w) - 1)


def prior_std(sc: Scenario) -> tuple[float, float, float]:
    """Per-coordinate standard deviations of π: x (R/√(n+2)), r and t (width/√12)."""
    d = sc.domain
    return (
        d.R / np.sqrt(d.n + 2.0),
        (d.r_max - d.r_min) / np.sqrt(12.0),
        (d.t_max - d.t_min) / np.sqrt(12.0),
    )


def _reflect(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Reflect values into [lo, hi] (any distance: folded with period 2(hi − lo))."""
    L = hi - lo
    u = np.mod(v - lo, 2.0 * L)
    return lo + np.where(u > L, 2.0 * L - u, u)


def _jitter(sc: Scenario, x, r, t, rng: np.random.Generator):
    """Gaussian jitter of θ with sd = jitter × prior sd per coordinate, reflected into Θ."""
    sx, sr, st = (sc.observer.jitter * s for s in prior_std(sc))
    d = sc.domain
    x = x + sx * rng.standard_normal(x.shape)
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    out = norm > d.R
    if np.any(out):
        # radial reflection at the sphere, then clip what jumped beyond 2R
        refl = np.clip(2.0 * d.R - norm, 0.0, d.R) / np.where(norm > 0, norm, 1.0)
        x = np.where(out, x * refl, x)
    r = _reflect(r + sr * rng.standard_normal(r.shape), d.r_min, d.r_max)
    t = _reflect(t + st * rng.standard_normal(t.shape), d.t_min, d.t_max)
    return x, r, t


def resample(
    zs: Belief, sc: Scenario, rng: np.random.Generator, y: np.ndarray | None = None
) -> Belief:
    """Resampling z♯ ↦ z' (paper §2 "Resampling Step", method.md §2).

    Triggered iff N_eff(z♯) ≤ N0 (paper §4.3); otherwise ``zs`` itself is returned. ``y`` (the
    current observation) is needed by the consistent filter to re-initialise x̂ = y.
    """
    _check_belief(zs, sc)
    ob = sc.observer
    N, n = zs.N, zs.n
    w = zs.w
    if effective_sample_size(w) > ob.N0:
        return zs
    rng = _check_rng(rng)
    if ob.filter == "consistent":
        if y is None:
            raise ParameterError.of(
                "y", None, 'the current observation (filter="consistent" re-initialises x̂ = y)'
            )
        y = check_point("y", y, n)
    n_fresh_min = int(round(ob.fresh * N))
    n_keep = N - n_fresh_min
    if ob.resampling == "paper":
        idx, counts = paper_copies(w, N)
        anc = np.repeat(idx, counts)[:n_keep]
    else:
        anc = systematic_ancestors(w, n_keep, rng)
    n_new = N - anc.shape[0]
    x, r, t = zs.x[anc], zs.r[anc], zs.t[anc]
    if ob.jitter > 0:
        x, r, t = _jitter(sc, x, r, t, rng)
    xhat, P = zs.xhat[anc], zs.P[anc]
    if n_new > 0:
        xf, rf, tf = sc.domain.sample(rng, n_new)
        if ob.filter == "consistent":
            xhf = np.broadcast_to(y, (n_new, n))  # type: ignore[arg-type]  # y checked above
        else:
            xhf = sc.domain.sample_x(rng, n_new)
        Pf = np.broadcast_to(ob.P0, (n_new, n, n))
        x = np.concatenate([x, xf])
        r = np.concatenate([r, rf])
        t = np.concatenate([t, tf])
        xhat = np.concatenate([xhat, xhf])
        P = np.concatenate([P, Pf])
    logw = np.full(N, -np.log(N))
    return Belief.trusted(
        np.ascontiguousarray(x), r, t, np.ascontiguousarray(xhat), np.ascontiguousarray(P), logw
    )


class StepResult(NamedTuple):
    """One observer step with its intermediate states."""

    prediction: Prediction
    sharp: Belief  # z♯, after the Bayesian update
    belief: Belief  # z', after resampling (z♯ itself when not triggered)
    neff: int  # N_eff(z♯)
    resampled: bool


def step_detailed(z: Belief, y: np.ndarray, sc: Scenario, rng: np.random.Generator) -> StepResult:
    """predict + update + resample, keeping the intermediate states."""
    pred = predict(z, sc, rng)
    zs = update(z, pred, y, sc)
    neff = effective_sample_size(zs)
    z1 = resample(zs, sc, rng, y=y)
    return StepResult(pred, zs, z1, neff, z1 is not zs)


def step(z: Belief, y: np.ndarray, sc: Scenario, rng: np.random.Generator) -> Belief:
    """One RBPF step z ↦ z' = R(F♯(z, y)) (paper §4.1): predict, update, resample."""
    return step_detailed(z, y, sc, rng).belief


# --------------------------------------------------------------------------- freeze diagnostics
def _theta_groups(z: Belief) -> tuple[np.ndarray, np.ndarray]:
    """Inverse indices of identical θ among particles with w > 0, and their weights."""
    s = z.support
    theta = np.column_stack([z.x[s], z.r[s], z.t[s]])
    _, inv = np.unique(theta, axis=0, return_inverse=True)
    return inv.ravel(), z.w[s]


def distinct_count(z: Belief) -> int:
    """Number of distinct intents θ among the particles with w > 0 (freeze diagnostic)."""
    inv, _ = _theta_groups(z)
    return int(inv.max()) + 1


def neff_distinct(z: Belief) -> float:
    """N_eff over distinct θ: 1 / Σ_g W_g², W_g the summed weight of identical θ (method.md §2)."""
    inv, w = _theta_groups(z)
    W = np.bincount(inv, weights=w)
    return float(1.0 / np.dot(W, W))
