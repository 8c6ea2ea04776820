"""Information leakage H(z) = KL(q_θ* ‖ Σ_j w_j q_θj) and its bounds (paper §2, §4.1; method.md §3).

q_θ is the paper's eq. (probabilistic representation of intent) read literally: a product of
N(x(θ), σ_x² I_n) in the goal centre and log-normals in the radius and time, log R ~ N(r(θ), σ_r²),
log T ~ N(t(θ), σ_t²). The KL divergence does not depend on the coordinates, so everything here
works in (x, ρ = log R, τ = log T), where every q_θ is a Gaussian with mean (x(θ), r(θ), t(θ)) and
covariance diag(σ_x² I_n, σ_r², σ_t²).

Kernels (Theorem 1): γ_ν(θ) = exp(−‖ν(θ*) − ν(θ)‖² / (4σ_ν²)), ν ∈ {x, r, t};
S_ν(z) = Σ_j w_j γ_ν(θ_j); the joint kernel Γ = γ_x γ_r γ_t and S_J(z) = Σ_j w_j Γ(θ_j). The kernels
underflow long before the bounds are uninteresting, so everything is computed in log space
(log-sum-exp over the particles with w_j > 0), never as exp followed by log.

- ``lower_bound(kind="paper")``: C_paper − Σ_ν log S_ν,
  C_paper = (n−1) log σ_x − ((n+2)/2) log(e/2). Mode paper: Theorem 1 as printed;
  **not a lower bound** (method.md §11.1).
- ``lower_bound(kind="joint")``: −((n+2)/2) log(e/2) − log S_J. Sound (Jensen).
- marginal bound ν: −(d_ν/2) log(e/2) − log S_ν, d_x = n, d_r = d_t = 1. Sound (data processing).
- ``lower_bound(kind="sound")`` (default): max(joint, the three marginals). Sound.
- ``upper_bound``: Σ_j w_j Σ_ν ‖ν(θ*) − ν(θ_j)‖² / (2σ_ν²). Sound (convexity).
- ``exact_kl``: Monte Carlo from q_θ*, the log mixture by log-sum-exp. Estimator.

Why the joint bound holds: KL(p ‖ m) = −h(p) − E_p[log m] ≥ −h(p) − log E_p[m] (Jensen), and for
Gaussians of equal covariance σ²I_d, ∫ N(μ*, σ²I) N(μ_j, σ²I) = (4πσ²)^{−d/2} exp(−‖Δ‖²/(4σ²)), so
E_p[m] = (4πσ²)^{−d/2} S and −h(p) − log E_p[m] = −(d/2) log(e/2) − log S. Applied to the full
(n+2)-dimensional q it gives the joint bound; applied to the ν-marginal (KL does not grow under
marginalisation) it gives the marginal bounds. Theorem 1 multiplies the marginal sums, which is
not the joint sum, and carries σ_x^{n−1}, which makes it depend on the unit of length.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt import _compiled
from pcbfopt.errors import ParameterError
from pcbfopt.observer.belief import Belief

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = [
    "KINDS",
    "CHANNELS",
    "LOG_E_HALF",
    "log_kernels",
    "log_kernel_matrix",
    "log_S",
    "log_S_arrays",
    "log_S_batch",
    "bounds_from_log_S",
    "lower_bound_terms",
    "lower_bound",
    "upper_bound",
    "exact_kl",
    "barrier",
    "effective_mass_bound",
    "numba_available",
]

#: Accepted ``kind`` of :func:`lower_bound`.
KINDS = ("sound", "joint", "paper")
#: Row order of :func:`log_kernel_matrix` and column order of :func:`log_S_batch` outputs.
CHANNELS = ("x", "r", "t", "joint")
#: log(e/2) = 1 − log 2, the per-dimension constant of the Gaussian bounds.
LOG_E_HALF = 1.0 - math.log(2.0)
#: Accepted ``engine`` of :func:`log_S_arrays` / :func:`log_S`.
ENGINES = ("numpy", "numba")
#: Accepted ``control`` of :func:`exact_kl`.
CONTROLS = ("quadratic", "linear", "none")

# Bytes allowed for one temporary array of the chunked computations (exact_kl, log_S_batch).
_CHUNK_BYTES = 64 * 2**20
# engine=None in exact_kl uses numba (if importable) from this many (sample, particle) pairs on.
_NUMBA_MIN_PAIRS = 10_000_000


# --------------------------------------------------------------------------- validation helpers
def _check_scenario(sc: object) -> None:
    from pcbfopt.scenario import Scenario

    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario")


def _check_belief(z: object, sc: Scenario) -> None:
    _check_scenario(sc)
    if not isinstance(z, Belief):
        raise ParameterError.of("z", type(z).__name__, "a pcbfopt.Belief")
    if z.n != sc.n:
        raise ParameterError.of("z.n", z.n, f"the scenario's n = {sc.n}")


def _check_arrays(x, r, t, sc: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    _check_scenario(sc)
    n = sc.n
    out = []
    for name, a in (("x", x), ("r", r), ("t", t)):
        try:
            a = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise ParameterError.of(name, a, "a real array") from None
        out.append(a)
    x, r, t = out
    if x.ndim != 2 or x.shape[1] != n or x.shape[0] < 1:
        raise ParameterError(
            f"x has shape {x.shape}: an array of shape (N, {n}), N >= 1, is accepted", "x"
        )
    N = x.shape[0]
    for name, a in (("r", r), ("t", t)):
        if a.shape != (N,):
            raise ParameterError(f"{name} has shape {a.shape}: shape ({N},) is accepted", name)
    for name, a in (("x", x), ("r", r), ("t", t)):
        if not np.all(np.isfinite(a)):
            raise ParameterError(f"{name} contains non-finite values: finite numbers only", name)
    return x, r, t


def _check_logw(logw, N: int | None = None, ndim: int = 1) -> np.ndarray:
    try:
        lw = np.asarray(logw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of("logw", logw, "a real array of log-weights") from None
    if lw.ndim != ndim or (N is not None and lw.shape[-1] != N):
        want = "(N,)" if ndim == 1 else "(K, N)"
        if N is not None:
            want = want.replace("N", str(N))
        raise ParameterError(f"logw has shape {lw.shape}: shape {want} is accepted", "logw")
    return lw


def _check_kind(kind: object) -> str:
    if kind not in KINDS:
        raise ParameterError.of("kind", kind, "one of " + ", ".join(repr(k) for k in KINDS))
    return kind


def _check_engine(engine: object) -> None:
    if engine is not None and engine not in ENGINES:
        raise ParameterError.of("engine", engine, "None, " + ", ".join(repr(e) for e in ENGINES))
    if engine == "numba" and not numba_available():
        raise ParameterError.of(
            "engine", engine, "'numpy' or None (numba is missing or PCBFOPT_NO_NUMBA is set; "
            "numba: pip install 'pcbfopt[fast]')"
        )


def _sigmas(sc: Scenario) -> tuple[float, float, float]:
    ob = sc.observer
    return ob.sigma_x, ob.sigma_r, ob.sigma_t


# --------------------------------------------------------------------------- log-sum-exp
def _lse_last_inplace(A: np.ndarray) -> np.ndarray:
    """log Σ exp over the last axis, overwriting ``A`` (a temporary owned by the caller).

    Rows that are −inf everywhere give −inf (not NaN).
    """
    m = A.max(axis=-1, keepdims=True)
    m[~np.isfinite(m)] = 0.0  # all −inf rows: exp(−inf − 0) = 0 → log 0 = −inf; +inf/NaN stay
    A -= m
    np.exp(A, out=A)
    with np.errstate(divide="ignore"):
        return np.log(A.sum(axis=-1)) + m[..., 0]


def _lse(a: np.ndarray) -> float:
    """log Σ exp(a) of a 1-D array (−inf if every entry is −inf)."""
    m = float(np.max(a))
    if not math.isfinite(m):
        return m
    return m + math.log(float(np.sum(np.exp(a - m))))


# --------------------------------------------------------------------------- kernels
def _log_kernel_matrix(x, r, t, sc: Scenario, out: np.ndarray | None = None) -> np.ndarray:
    """Unchecked body of :func:`log_kernel_matrix`."""
    sx, sr, st = _sigmas(sc)
    th = sc.task
    N = x.shape[0]
    L = np.empty((4, N)) if out is None else out
    d = x - th.x  # the one (N, n) temporary
    np.einsum("ij,ij->i", d, d, out=L[0])
    L[0] *= -1.0 / (4.0 * sx * sx)
    np.subtract(r, th.r, out=L[1])
    np.square(L[1], out=L[1])
    L[1] *= -1.0 / (4.0 * sr * sr)
    np.subtract(t, th.t, out=L[2])
    np.square(L[2], out=L[2])
    L[2] *= -1.0 / (4.0 * st * st)
    np.add(L[0], L[1], out=L[3])
    L[3] += L[2]
    return L


def log_kernel_matrix(x, r, t, sc: Scenario) -> np.ndarray:
    """Log-kernels as one (4, N) array, rows in :data:`CHANNELS` order (x, r, t, joint).

    Row ν is log γ_ν(θ_j) = −‖ν(θ*) − ν(θ_j)‖² / (4σ_ν²) (paper Theorem 1); the joint row is
    log Γ = log γ_x + log γ_r + log γ_t (method.md §3). This is the form :func:`log_S_batch` takes.

    Parameters
    ----------
    x, r, t : arrays (N, n), (N,), (N,)
        Particle intents.
    sc : Scenario
        Gives θ* (``sc.task``) and σ_x, σ_r, σ_t (``sc.observer``).
    """
    x, r, t = _check_arrays(x, r, t, sc)
    return _log_kernel_matrix(x, r, t, sc)


def log_kernels(x, r, t, sc: Scenario) -> dict[str, np.ndarray]:
    """Log-kernels log γ_ν(θ_j) = −‖ν(θ*) − ν(θ_j)‖² / (4σ_ν²), ν ∈ {x, r, t} (paper Theorem 1).

    Returns
    -------
    dict
        ``"x"``, ``"r"``, ``"t"``: arrays (N,). (The joint log-kernel is their sum; see
        :func:`log_kernel_matrix` for all four at once.)
    """
    L = log_kernel_matrix(x, r, t, sc)
    return {"x": L[0], "r": L[1], "t": L[2]}


# --------------------------------------------------------------------------- log S
def log_S_batch(logw, log_kernel, *, normalised: bool = False) -> np.ndarray:
    """log S = log Σ_j w_j γ(θ_j) for a batch of weight vectors (method.md §3), in log space.

    The hot-path form for the certificates, which evaluate S at z♯(y) for many y: the particles
    (hence the kernels) are fixed and only the weights change. Particles with w_j = 0 (log-weight
    −inf) drop out exactly. Computed in chunks of at most 64 MB of temporaries.

    Parameters
    ----------
    logw : array (K, N)
        Log-weights, one belief a row; normalised per row unless ``normalised`` is True.
    log_kernel : array (N,) or (M, N)
        One log-kernel, or M of them (e.g. :func:`log_kernel_matrix`, M = 4).
    normalised : bool
        Skip the per-row normalisation (the caller guarantees logsumexp(row) = 0).

    Returns
    -------
    array (K,) for a 1-D kernel, (K, M) for a 2-D one.
    """
    L = np.asarray(log_kernel, dtype=np.float64)
    if L.ndim not in (1, 2) or L.shape[-1] < 1:
        raise ParameterError(
            f"log_kernel has shape {L.shape}: shape (N,) or (M, N) is accepted", "log_kernel"
        )
    one = L.ndim == 1
    L2 = L[None] if one else L
    M, N = L2.shape
    lw = _check_logw(logw, N, ndim=2)
    K = lw.shape[0]
    out = np.empty((K, M))
    rows = max(1, _CHUNK_BYTES // (8 * M * N))
    Lmax = L2.max(axis=1)
    G = np.exp(L2 - Lmax[:, None]) if np.all(np.isfinite(Lmax)) else None
    for k0 in range(0, K, rows):
        c = lw[k0 : k0 + rows]
        fast = _lse_rows_fast(c, G, Lmax)
        if fast is not None:  # one exp of the weights and a product: ~3x the form below
            out[k0 : k0 + rows], norm = fast
        else:
            A = c[:, None, :] + L2[None, :, :]
            out[k0 : k0 + rows] = _lse_last_inplace(A)
            norm = None if normalised else _lse_last_inplace(c.copy())
        if not normalised:
            if np.any(norm == -np.inf):
                k = k0 + int(np.argmax(norm == -np.inf))
                raise ParameterError(
                    f"logw[{k}] is -inf everywhere: some weight must be > 0", "logw"
                )
            out[k0 : k0 + rows] -= norm[:, None]
    if np.any(np.isnan(out)) or np.any(out == np.inf):
        raise ParameterError("logw or log_kernel contains NaN or +inf: finite values only", "logw")
    return out[:, 0] if one else out


def _lse_rows_fast(c: np.ndarray, G: np.ndarray | None, Lmax: np.ndarray):
    """(log Σ_j exp(c_kj + L_mj) (k, M), log Σ_j exp(c_kj) (k,)) as log((e^(c − m) G^T)) + m +
    max L with G = exp(L − max L): one exponential of the rows instead of M. None when it
    would lose accuracy (a row's sum underflows, or non-finite maxima): then the caller takes
    the log-sum-exp of every term."""
    if G is None:
        return None
    m = c.max(axis=1)
    if not np.all(np.isfinite(m)):
        return None
    E = np.exp(c - m[:, None])
    S = np.einsum("kj,mj->km", E, G)
    if not np.all(S > 1e-250):  # underflow (or NaN): the exact form
        return None
    return np.log(S) + (m[:, None] + Lmax), np.log(E.sum(axis=1)) + m


def _log_S_numpy(logw: np.ndarray, x, r, t, sc: Scenario) -> np.ndarray:
    L = _log_kernel_matrix(x, r, t, sc)
    L += logw
    s = _lse_last_inplace(L)
    return s - _lse(logw)


def numba_available() -> bool:
    """True when the compiled engines may be used: the switch of :mod:`pcbfopt._compiled`
    (numba importable, ``PCBFOPT_NO_NUMBA`` unset)."""
    return _compiled.ENABLED


def _log_S_numba(logw: np.ndarray, x, r, t, sc: Scenario) -> np.ndarray:
    """The certificates' fused weighted kernel sums
    (:func:`pcbfopt._compiled.cloud.log_kernel_sums`)
    over every particle, normalised by log Σ w."""
    from pcbfopt._compiled import cloud as _cloud

    sx, sr, st = _sigmas(sc)
    th = sc.task
    lw = np.ascontiguousarray(logw, dtype=np.float64)
    la = _cloud.log_kernel_sums(
        lw, np.arange(lw.shape[0]), np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(r, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64),
        th.x, th.r, th.t, -1.0 / (4.0 * sx * sx), -1.0 / (4.0 * sr * sr),
        -1.0 / (4.0 * st * st),
    )  # fmt: skip
    return la - _lse(lw)


def _log_S_vector(logw, x, r, t, sc: Scenario, engine: str | None) -> np.ndarray:
    _check_engine(engine)
    top = float(np.max(logw))  # NaN if any NaN
    if top == -math.inf:
        raise ParameterError("logw is -inf everywhere: some weight must be > 0", "logw")
    if not math.isfinite(top):
        raise ParameterError("logw contains NaN or +inf: finite values or -inf only", "logw")
    if engine == "numba":
        out = _log_S_numba(logw, x, r, t, sc)
    else:
        out = _log_S_numpy(logw, x, r, t, sc)
    if not np.all(np.isfinite(out)):  # pragma: no cover - excluded by the checks above
        raise ParameterError("log S is not finite: check logw and the intents", "logw")
    return out


def log_S_arrays(logw, x, r, t, sc: Scenario, *, engine: str | None = None) -> dict[str, float]:
    """log S_ν = log Σ_j w_j γ_ν(θ_j), ν ∈ {x, r, t}, and log S_J (paper Theorem 1, method.md §3).

    Pure-array form of :func:`log_S` (no :class:`Belief` needed). ``logw`` need not be
    normalised; particles with log-weight −inf (w = 0) drop out exactly.

    Parameters
    ----------
    logw : array (N,)
    x, r, t : arrays (N, n), (N,), (N,)
    sc : Scenario
    engine : None, "numpy" or "numba"
        None means numpy (about 35 ms for N = 10⁶ on 2 cores). "numba" is the certificates'
        fused pass (:func:`pcbfopt._compiled.cloud.log_kernel_sums`: per chunk a maxima and a sums
        sweep, vectorised, no (N,) temporaries); opt-in. Both give the same values up to
        rounding (tested).

    Returns
    -------
    dict
        ``"x"``, ``"r"``, ``"t"``, ``"joint"``: floats (log space).
    """
    x, r, t = _check_arrays(x, r, t, sc)
    lw = _check_logw(logw, x.shape[0])
    out = _log_S_vector(lw, x, r, t, sc, engine)
    return {c: float(v) for c, v in zip(CHANNELS, out, strict=True)}


def log_S(z: Belief, sc: Scenario, *, engine: str | None = None) -> dict[str, float]:
    """log S_ν(z), ν ∈ {x, r, t}, and log S_J(z) of a belief (paper §4.1, method.md §3), log space.

    Only particles with w_j > 0 contribute. See :func:`log_S_arrays`.
    """
    _check_belief(z, sc)
    out = _log_S_vector(z.logw, z.x, z.r, z.t, sc, engine)
    return {c: float(v) for c, v in zip(CHANNELS, out, strict=True)}


# --------------------------------------------------------------------------- bounds
def bounds_from_log_S(log_s: Mapping[str, object], n: int, sigma_x: float) -> dict:
    """All lower bounds of method.md §3.3 from the log-sums (floats or arrays, broadcast).

    The one place the bound formulas live; :func:`lower_bound` and the certificates use it.

    Returns
    -------
    dict
        ``"joint"``: −((n+2)/2) log(e/2) − log S_J (sound, Jensen);
        ``"x"``, ``"r"``, ``"t"``: −(d_ν/2) log(e/2) − log S_ν, d_x = n, d_r = d_t = 1 (sound,
        data processing); ``"sound"``: the maximum of those four;
        ``"paper"``: (n−1) log σ_x − ((n+2)/2) log(e/2) − Σ_ν log S_ν (Theorem 1 as printed,
        mode paper — **not a lower bound**, method.md §11.1).
    """
    lx = np.asarray(log_s["x"], dtype=np.float64)
    lr = np.asarray(log_s["r"], dtype=np.float64)
    lt = np.asarray(log_s["t"], dtype=np.float64)
    lj = np.asarray(log_s["joint"], dtype=np.float64)
    c = LOG_E_HALF
    out = {
        "joint": -0.5 * (n + 2) * c - lj,
        "x": -0.5 * n * c - lx,
        "r": -0.5 * c - lr,
        "t": -0.5 * c - lt,
    }
    out["sound"] = np.maximum(np.maximum(out["joint"], out["x"]), np.maximum(out["r"], out["t"]))
    c_paper = (n - 1) * math.log(sigma_x) - 0.5 * (n + 2) * c
    out["paper"] = c_paper - (lx + lr + lt)
    return {k: (float(v) if np.ndim(v) == 0 else v) for k, v in out.items()}


def lower_bound_terms(z: Belief, sc: Scenario) -> dict[str, float]:
    """The four valid lower bounds on H(z) (method.md §3): ``"joint"``, ``"x"``, ``"r"``, ``"t"``.

    joint: −((n+2)/2) log(e/2) − log S_J(z); marginal ν: −(d_ν/2) log(e/2) − log S_ν(z),
    d_x = n, d_r = d_t = 1. Mode sound. Their maximum is ``lower_bound(kind="sound")``.
    """
    b = bounds_from_log_S(log_S(z, sc), sc.n, sc.observer.sigma_x)
    return {k: b[k] for k in ("joint", "x", "r", "t")}


def lower_bound(z: Belief, sc: Scenario, kind: str = "sound") -> float:
    """Lower bound H_lower(z) on the leakage H(z) = KL(q_θ* ‖ Σ_j w_j q_θj) (method.md §3).

    Parameters
    ----------
    kind : "sound" (default), "joint" or "paper"
        ``"sound"``: max of the joint and the three marginal bounds (valid);
        ``"joint"``: −((n+2)/2) log(e/2) − log S_J (valid);
        ``"paper"``: Theorem 1 as printed, C_paper − Σ_ν log S_ν with
        C_paper = (n−1) log σ_x − ((n+2)/2) log(e/2) — mode paper, **not a lower bound**: it
        exceeds the exact KL and changes with the unit of length (method.md §11.1).
    """
    kind = _check_kind(kind)
    _check_belief(z, sc)
    return bounds_from_log_S(log_S(z, sc), sc.n, sc.observer.sigma_x)[kind]


def upper_bound(z: Belief, sc: Scenario) -> float:
    """H̄(z) = Σ_j w_j Σ_ν ‖ν(θ*) − ν(θ_j)‖² / (2σ_ν²) ≥ H(z) (paper §4.1, convexity; sound).

    Σ_ν ‖Δν‖²/(2σ_ν²) is KL(q_θ* ‖ q_θj); the mixture's KL is at most their weighted mean.
    """
    _check_belief(z, sc)
    L = _log_kernel_matrix(z.x, z.r, z.t, sc)
    # ‖Δν‖²/(2σ_ν²) = −2 log γ_ν; w_j = 0 particles give 0 · finite = 0.
    return float(-2.0 * np.dot(z.w, L[3]))


def barrier(z: Belief, sc: Scenario, kind: str | None = None) -> float:
    """Barrier b(z) = H_lower(z) − γ (paper §4.2, method.md §3).

    ``kind`` None takes ``sc.privacy.bound`` (which defaults to the mode: "paper" in mode paper,
    "sound" in mode sound); γ is ``sc.privacy.gamma``.
    """
    _check_scenario(sc)
    if kind is None:
        kind = sc.privacy.bound
    kind = _check_kind(kind)
    return lower_bound(z, sc, kind) - sc.privacy.gamma


# --------------------------------------------------------------------------- exact KL
def _grouped(z: Belief, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Distinct intents among w > 0 particles as scaled offsets δ and summed log-weights.

    δ_u = (θ_u − θ*) / σ coordinate-wise in (x, ρ, τ); log W_u = logsumexp of the log-weights
    of the particles holding θ_u (so weights too small for linear space are kept).
    """
    sx, sr, st = _sigmas(sc)
    s = z.support
    lw = z.logw_normalised[s]
    theta = np.column_stack([z.x[s], z.r[s], z.t[s]])
    uniq, inv = np.unique(theta, axis=0, return_inverse=True)
    inv = inv.ravel()
    U = uniq.shape[0]
    if U == theta.shape[0]:
        logW = lw[np.argsort(inv)]
    else:
        mx = np.full(U, -np.inf)
        np.maximum.at(mx, inv, lw)
        acc = np.bincount(inv, weights=np.exp(lw - mx[inv]), minlength=U)
        logW = mx + np.log(acc)
    star = np.concatenate([sc.task.x, [sc.task.r, sc.task.t]])
    scale = np.array([sx] * sc.n + [sr, st])
    delta = (uniq - star) / scale
    return delta, logW


def _control_matrix(eps: np.ndarray, control: str) -> np.ndarray | None:
    """Zero-mean control variates of ε ~ N(0, I_d): ε_k, and ε_k ε_l − δ_kl (k ≤ l)."""
    if control == "none":
        return None
    S, d = eps.shape
    cols = [eps]
    if control == "quadratic":
        iu, ju = np.triu_indices(d)
        q = eps[:, iu] * eps[:, ju]
        q[:, iu == ju] -= 1.0
        cols.append(q)
    return np.hstack(cols)


def _n_controls(d: int, control: str) -> int:
    return {"none": 0, "linear": d, "quadratic": d + d * (d + 1) // 2}[control]


def exact_kl(
    z: Belief,
    sc: Scenario,
    samples: int = 20000,
    rng: np.random.Generator | None = None,
    *,
    control: str = "quadratic",
    engine: str | None = None,
) -> tuple[float, float]:
    """Monte-Carlo estimate of H(z) = KL(q_θ* ‖ Σ_j w_j q_θj) and its standard error (method.md §3).

    Draws u ~ q_θ* in (x, ρ, τ) (``samples`` draws, all through ``rng``) and averages
    log q_θ*(u) − log Σ_j w_j q_θj(u), the mixture by log-sum-exp. With ε = (u − μ*)/σ and
    δ_j = (μ_j − μ*)/σ the summand is −logsumexp_j(log w_j − ½‖δ_j‖² + ε·δ_j).

    Cost control: particles with identical θ are merged first (resampled beliefs hold many exact
    clones; their weights are summed in log space); particles whose term is below the largest by
    more than log(U) + 40 nats for every drawn ε are dropped (changes the sum by < e^−40
    relative); the samples are processed in chunks of at most 64 MB of temporaries.

    Variance reduction: the summand's regression on zero-mean control variates of ε (``control``:
    ``"quadratic"`` — ε_k and ε_kε_l − δ_kl; ``"linear"`` — ε_k; ``"none"``) is subtracted. It is
    exact for a single distinct θ (the summand is then linear in ε, the standard error 0).
    The standard error is the sample standard deviation of the adjusted summands (ddof = number
    of fitted coefficients) over √samples; it is the Monte-Carlo error up to O(1/samples).
    If samples < 10 × (controls + 1), fewer controls are used (quadratic → linear → none).
    The value is not clipped at 0 (it is ≥ 0 only up to the error).

    Parameters
    ----------
    samples : int >= 2
    rng : numpy.random.Generator
        Required, seeded by the caller (reproducibility: every draw goes through it).
    control : "quadratic" (default), "linear" or "none"
    engine : None, "numpy" or "numba"
        numpy: chunked matrix products and log-sum-exp; numba: a fused parallel loop that skips
        the exponential of negligible terms (same values up to rounding, tested). None: numba
        when samples × distinct θ ≥ 10⁷ and numba is importable.

    Returns
    -------
    (value, stderr) : tuple of floats
    """
    _check_belief(z, sc)
    if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 2:
        raise ParameterError.of("samples", samples, "an integer >= 2")
    samples = int(samples)
    if not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "a numpy.random.Generator (seeded by the caller)")
    if control not in CONTROLS:
        raise ParameterError.of("control", control, "one of " + ", ".join(map(repr, CONTROLS)))
    _check_engine(engine)

    delta, logW = _grouped(z, sc)
    d = delta.shape[1]
    eps = rng.standard_normal((samples, d))

    half = 0.5 * np.einsum("ij,ij->i", delta, delta)
    b = logW - half
    # prune: a_j(ε) = b_j + ε·δ_j ∈ [b_j − R‖δ_j‖, b_j + R‖δ_j‖] for every drawn ε, R = max ‖ε‖
    if delta.shape[0] > 1:
        R = float(np.sqrt(np.max(np.einsum("ij,ij->i", eps, eps))))
        nd = np.sqrt(2.0 * half)
        floor = float(np.max(b - R * nd))
        keep = b + R * nd >= floor - (math.log(delta.shape[0]) + 40.0)
        delta, b = delta[keep], b[keep]
    U = delta.shape[0]

    if engine is None:
        big = samples * U >= _NUMBA_MIN_PAIRS
        engine = "numba" if big and _compiled.kernels("kl") is not None else "numpy"
    if engine == "numba":
        from pcbfopt._compiled import kl

        cut = math.log(U) + 40.0
        f = kl.kl_summands(eps, np.ascontiguousarray(delta), np.ascontiguousarray(b), cut)
    else:
        f = np.empty(samples)
        rows = max(1, _CHUNK_BYTES // (8 * U))
        dT = np.ascontiguousarray(delta.T)
        for s0 in range(0, samples, rows):
            A = eps[s0 : s0 + rows] @ dT
            A += b
            f[s0 : s0 + rows] = -_lse_last_inplace(A)

    while control != "none" and samples < 10 * (_n_controls(d, control) + 1):
        control = "linear" if control == "quadratic" else "none"
    C = _control_matrix(eps, control)
    if C is None:
        value = float(np.mean(f))
        se = float(np.std(f, ddof=1) / math.sqrt(samples))
    else:
        X = np.hstack([np.ones((samples, 1)), C])
        coef, *_ = np.linalg.lstsq(X, f, rcond=None)
        adj = f - C @ coef[1:]
        value = float(np.mean(adj))
        dof = samples - X.shape[1]
        se = float(np.sqrt(np.sum((adj - value) ** 2) / dof / samples))
    if not (math.isfinite(value) and math.isfinite(se)):  # pragma: no cover - defensive
        raise ParameterError("exact_kl produced a non-finite value: check the belief", "z")
    return value, se


# --------------------------------------------------------------- method.md §11.5
def effective_mass_bound(N: int, N_eff: int) -> float:
    """The paper's quoted effective-mass bound (§2, citing [wang2025effective, Prop. 1]).

    Returns ((N − N_eff)/N) · (1 − sqrt((N − N_eff − 1) / ((N_eff + 1)(N − 1)))), the printed
    right-hand side of 1 − w_eff ≤ …. **The claim is false** (method.md §11.5): N = 10,
    w = (0.501, 0.499, ≈0, …) has N_eff = 1 and 1 − w_eff = 0.499 > 0.300. Implemented for
    reproduction only (mode paper); nothing in pcbfopt relies on it. N_eff = N gives 0.
    """
    if isinstance(N, bool) or not isinstance(N, int | np.integer) or N < 2:
        raise ParameterError.of("N", N, "an integer >= 2")
    if isinstance(N_eff, bool) or not isinstance(N_eff, int | np.integer) or not 1 <= N_eff <= N:
        raise ParameterError.of("N_eff", N_eff, f"an integer with 1 <= N_eff <= N = {N}")
    N, N_eff = int(N), int(N_eff)
    if N_eff == N:
        return 0.0
    return (N - N_eff) / N * (1.0 - math.sqrt((N - N_eff - 1) / ((N_eff + 1) * (N - 1))))
