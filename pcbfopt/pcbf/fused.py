"""The certificates' one pass over the particles (method.md §4): :class:`CloudStats` at (z, pred, ȳ,
y0).

One fused pass (numba: :func:`pcbfopt._compiled.cloud.cloud_pass`, chunked, threaded from
``PARALLEL_MIN_N`` particles) or its numpy reference :func:`_stats_numpy` (same values, tested)
gives what Lemma 1 and Lemma 2 need: log r_j's extremes at ȳ, the curvature norms m and dM, the
sums S_ν at z and at z♯(y0), Σ w♯², and (``grad=True``) what the linearised step program needs
at y0: the gradients of the four bound terms C_ν − log S_ν(z♯(y)) at y0 (method.md §5), from the
same pass. :func:`pcbfopt._compiled.kernels` selects the path.
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import logsumexp

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    log_kernel_matrix,
    log_S,
    log_S_arrays,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
    log_likelihood,
)
from pcbfopt.pcbf.lemma1 import _ell_paper, curvature_bounds

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["CloudStats"]

# ============================================================================ the fused pass
class CloudStats(NamedTuple):
    """What one pass over the particles gives the certificates (w_j > 0 particles only).

    lse_w: log Σ w_j (unnormalised log-weights); log_r_max, log_r_min: max/min of log r_j(ȳ);
    m, dM: curvature bounds (mode sound; 0 in mode paper); sum_w2_sharp: Σ (w♯_j)² at z♯(y0);
    log_S: log S_ν(z) for x, r, t, joint; n_support: number of particles with w > 0;
    log_S_sharp: log S_ν(z♯(y0)); lse_sharp: log Σ_j w_j p_j(y0) (z♯(y0)'s normaliser);
    v_sharp: log w_j + ℓ_j(y0) per particle (the fused pass only), from which z♯'s weights are
    one exponential each; grad_terms (``grad=True`` only): (4, n), row ν = x, r, t, joint the
    gradient at y0 of the bound term C_ν − log S_ν(z♯(y)), Σ_j (ŵ^ν_j − w♯_j) M_j (y0 − a_j)
    with ŵ^ν ∝ w♯ γ_ν (method.md §5; :func:`pcbfopt.pcbf.sharp.barrier_sharp_gradient`).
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
    grad_terms: np.ndarray | None = None  # (4, n): ∇ of each bound term at y0 (grad=True)


def _stats_numpy(
    z: Belief, pred: Prediction, sc: Scenario, ybar: np.ndarray, y0: np.ndarray, mode: str,
    grad: bool = False,
) -> CloudStats:
    """Reference implementation of the fused pass, from the library's own functions."""
    s = z.support
    lw = z.logw[s]
    lse_w = float(logsumexp(lw))
    with np.errstate(invalid="ignore", over="ignore"):  # particles with w = 0: dropped here
        ellb = (
            _ell_paper(z, sc.Delta, ybar[None])[0] if mode == "paper"
            else log_likelihood(pred, ybar)
        )[s]
        ell0 = log_likelihood(pred, y0)[s]
    shift = float(logsumexp(lw + ellb)) - lse_w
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
    gt = None
    if grad:  # Σ_j (ŵ^ν_j − w♯_j) M_j (y0 − a_j), ŵ^ν = softmax(log w♯ + log γ_ν)
        ws = np.exp(lws)
        mj = np.einsum("jik,jk->ji", pred.M[s], y0 - pred.a[s])
        L4 = log_kernel_matrix(z.x[s], z.r[s], z.t[s], sc)
        gt = np.empty((4, sc.n))
        for q in range(4):  # CHANNELS order: x, r, t, joint
            e = lws + L4[q]
            wf = np.exp(e - logsumexp(e))
            gt[q] = (wf - ws) @ mj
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
        None,
        gt,
    )


# The fused passes (numba) are in pcbfopt._compiled.cloud, chunked and vectorised (threaded from
# pcbfopt._compiled.observer.PARALLEL_MIN_N particles on); this module keeps the numpy reference
# above.
def cloud_kernels() -> ModuleType | None:
    """:mod:`pcbfopt._compiled.cloud`, or None: then the numpy references run (the switch of
    :mod:`pcbfopt._compiled` is off, or the kernels are not compiled yet)."""
    return kernels("cloud")


def _log_kernel_coefs(ob) -> tuple[float, float, float]:
    """−1/(4σ_ν²), ν = x, r, t: log γ_ν = coefficient × squared distance (method.md §3)."""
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
    grad: bool,
    k: ModuleType,
) -> CloudStats:
    """The fused pass by the compiled module ``k`` (:func:`cloud_kernels`, decided by the
    caller for its whole pass)."""
    ob, th = sc.observer, sc.task
    paper = mode == "paper"
    Dinv = np.linalg.inv(sc.Delta) if paper else np.zeros((sc.n, sc.n))
    res = k.cloud_pass(
        z.logw, pred.a, pred.M, pred.c, z.xhat, Dinv, paper, not paper, z.x, z.r, z.t,
        th.x, th.r, th.t, *_log_kernel_coefs(ob), ybar, y0, j1, grad,
    )  # fmt: skip
    if res is None:  # non-finite terms at particles with w = 0: the reference drops them first
        return _stats_numpy(z, pred, sc, ybar, y0, mode, grad)
    m, sums, e, v, gt = res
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
        gt,
    )


def _stats(
    z, pred, sc, ybar, y0, mode, j1: int | None, grad: bool, *, k: ModuleType | None
) -> CloudStats:
    """The fused pass: compiled (``k``, :func:`cloud_kernels` as the caller decided it for its
    whole pass) or its numpy reference (``k`` None); j1: the first particle with w > 0, if
    known; grad: also the gradients of the bound terms at y0 (``CloudStats.grad_terms``)."""
    if k is not None:
        if j1 is None:
            j1 = int(np.argmax(np.isfinite(z.logw)))
        return _stats_numba(z, pred, sc, ybar, y0, mode, max(j1, 0), grad, k)
    return _stats_numpy(z, pred, sc, ybar, y0, mode, grad)
