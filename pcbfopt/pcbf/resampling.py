"""The observer's resampling as the certificates see it: what Lemma 2 and the jittered bound
both stand on.

- which resampling bound applies to a scenario (:func:`resampling_bound_kind`);
- the fresh particles θ ~ π: E_π[γ_ν] in closed form (:func:`E_pi_gamma`; erf and the shell
  averages), and the helpers the second moments reuse;
- the copies: the paper scheme's deterministic copies at z♯ (:func:`_copies`), and for
  systematic resampling the integer boxes of every offset's counts
  (:func:`systematic_count_bounds`) with the probability charged to floating point
  (:func:`systematic_fp_slack`).

Nothing here bounds the drop itself: :mod:`pcbfopt.pcbf.lemma2` (exact copies) and
:mod:`pcbfopt.pcbf.jitter_point` (jittered copies) do, from these pieces.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import erf, erfc, i0e

from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import effective_sample_size, paper_copies, top_weights
from pcbfopt.pcbf.common import _check_scenario

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = [
    "RESAMPLING_BOUNDS", "resampling_bound_kind", "E_pi_gamma", "systematic_fp_slack",
    "delta_less_fp_slack", "systematic_count_bounds",
]

#: The resampling bounds a report can name: no resampling can trigger ("none"), Lemma 2 for the
#: paper scheme's exact copies ("lemma2"), its systematic extension without jitter
#: ("systematic"), the jittered bound of :mod:`pcbfopt.pcbf.jitter` ("jitter").
RESAMPLING_BOUNDS = ("none", "lemma2", "systematic", "jitter")


def resampling_bound_kind(sc: Scenario) -> str:
    """Which resampling bound applies to the scenario's observer when resampling triggers.

    The setting ``privacy.resampling_bound`` ("auto" by default: "jitter" when jitter > 0, else
    "systematic" or "lemma2" by the scheme). A forced "jitter" is valid without jitter too
    (σ = 0: the kernels are then exact); "lemma2"/"systematic" are refused where they do not
    apply; "none" leaves the drop uncertified wherever resampling can trigger.
    """
    ob = sc.observer
    want = getattr(sc.privacy, "resampling_bound", "auto")
    natural = ("jitter" if ob.jitter > 0 else
               "systematic" if ob.resampling == "systematic" else "lemma2")
    if want == "auto":
        return natural
    if want in ("lemma2", "systematic") and want != natural:
        raise ParameterError.of("privacy.resampling_bound", want,
                                f"'auto', 'none', 'jitter' or {natural!r} for this observer "
                                f"(resampling = {ob.resampling!r}, jitter = {ob.jitter})")
    return want


# ============================================================================ fresh particles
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
    """E_π[γ_ν] for fresh particles θ ~ π, deterministic (Lemma 2; method.md §4.8).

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


# ============================================================================ the copies
def _top_copies(w: np.ndarray, N: int, neff: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The copies of :func:`pcbfopt.observer.filter.paper_copies` in O(N): the same set (the N_eff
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


def delta_less_fp_slack(sc: Scenario, N: int, delta: float) -> float:
    """δ less :func:`systematic_fp_slack` under the systematic scheme (M = N less the fresh
    particles, the ancestors it draws), δ itself under the paper scheme: the probability the
    count boxes' Hoeffding or Bennett part may use (the caller checks it is > 0)."""
    ob = sc.observer
    if ob.resampling != "systematic":
        return delta
    return delta - systematic_fp_slack(N, N - int(round(ob.fresh * N)))


def systematic_count_bounds(w: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic bounds lo ≤ c ≤ hi on the ancestor counts of systematic resampling of M
    ancestors by the weights w (:func:`pcbfopt.observer.filter.systematic_ancestors`), for every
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
