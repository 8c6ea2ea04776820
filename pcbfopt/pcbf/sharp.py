"""b♯(y) = b(z♯(y)) and its exact gradient through the weight update (method.md §5, "linearised").

z♯(y) is the observer's update after observation y; the weights are w♯_j ∝ w_j e^{ℓ_j(y)}
(method.md §2), so log S♯_ν(y) = LSE_j(log w_j + ℓ_j(y) + log k_{ν,j}) − LSE_j(log w_j + ℓ_j(y)).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt._optional import flat
from pcbfopt.leakage.bounds import (
    CHANNELS,
    bounds_from_log_S,
    log_kernel_matrix,
    log_S_batch,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
    log_likelihood,
)
from pcbfopt.pcbf.common import _CH, _CHUNK_BYTES, TERMS, _check_points, _check_zp, bound_kind

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["barrier_sharp", "barrier_sharp_gradient"]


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
    ``kind`` None takes ``sc.privacy.bound``. Uses the configured filter's exact update. One
    pass over the particles per row: compiled (:func:`pcbfopt._compiled.sampled.sharp_draws`,
    the sampled draws' pass) when :func:`pcbfopt._compiled.kernels` gives it, else numpy by
    log-sum-exp; the two agree to ~1e-13 (tests/test_certificates.py). The searches over balls
    (``tight``, ``certify``) ask it at a few points many times: at N = 10⁴, 16 points take
    0.8 ms compiled against 2.1 ms in numpy (this machine).
    """
    _check_zp(z, pred, sc)
    kind = bound_kind(sc, None, kind)
    Y, single = _check_points("y", y, sc.n)
    L4 = log_kernel_matrix(z.x, z.r, z.t, sc)
    nb = kernels("sampled")
    if nb is not None:  # one compiled pass over the particles per row (no gradient: the
        # kind code and the bounds' constants are not read)
        logS = np.empty((Y.shape[0], 4))
        nb.sharp_draws(flat(Y), (0.0,) * sc.n, *compiled_cloud(z, pred), np.exp(L4), L4,
                       0, (0.0,) * 4, False, -1, logS, np.empty(Y.shape[0]),
                       np.empty((1, sc.n)), np.empty((1, z.N)),
                       np.empty(Y.shape[0], dtype=np.int64))  # fmt: skip
        bd = bounds_from_log_S({c: logS[:, i] for i, c in enumerate(CHANNELS)}, sc.n,
                               sc.observer.sigma_x)  # fmt: skip
        out = np.asarray(bd[kind], dtype=np.float64) - sc.privacy.gamma
    else:
        out = np.empty(Y.shape[0])
        for sl, lw in _sharp_rows(z, pred, Y):
            out[sl] = _barrier_of_rows(lw, L4, sc, kind)
    return float(out[0]) if single else out


def compiled_cloud(z: Belief, pred: Prediction) -> tuple[np.ndarray, ...]:
    """(a, M, c, log w) in the compiled passes' form (flat, C-contiguous float64), a, M and c
    set to 0 where w_j = 0 (their terms are 0 in every sum; the arithmetic stays finite)."""
    a, M, c = pred.a, pred.M, pred.c
    dead = ~z.support
    if dead.any():
        a, M, c = a.copy(), M.copy(), c.copy()
        a[dead], M[dead], c[dead] = 0.0, 0.0, 0.0
    return flat(a), flat(M), np.ascontiguousarray(c, dtype=np.float64), np.ascontiguousarray(
        z.logw, dtype=np.float64)


def _barrier_of_rows(lw: np.ndarray, L4: np.ndarray, sc: Scenario, kind: str) -> np.ndarray:
    """b♯ for a chunk of rows of log-weights ``lw`` (K, N) (unnormalised log w♯ at K points):
    the bound of kind ``kind`` from the four log-sums with the kernel rows ``L4``, minus γ."""
    S = log_S_batch(lw, L4)
    bd = bounds_from_log_S(
        {"x": S[:, 0], "r": S[:, 1], "t": S[:, 2], "joint": S[:, 3]}, sc.n, sc.observer.sigma_x
    )
    return np.asarray(bd[kind]) - sc.privacy.gamma


def _softmax_rows(A: np.ndarray) -> np.ndarray:
    m = A.max(axis=1, keepdims=True)
    E = np.exp(A - m)
    E /= E.sum(axis=1, keepdims=True)
    return E


def barrier_sharp_gradient(
    z: Belief, pred: Prediction, y: np.ndarray, sc: Scenario, kind: str | None = None
):
    """Exact gradient ∇_y b♯(y) of b♯(y) = b(z♯(y)) through the weight update (method.md §5).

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
