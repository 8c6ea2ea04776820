"""certify: a guaranteed lower bound of b♯ over a ball, by branch and bound (method.md §6.1).

m(Y) = min_{y ∈ Y} b♯(y), b♯(y) = b(z♯(y)), Y = B(c, R), n = 2 or 3. The ball is covered by
boxes (cells); on a cell with centre y₀ and v = y − y₀ ranging over the cell, every
log-likelihood is

    ℓ_j(y) = ℓ_j(y₀) + ḡᵀv + [(g_j − ḡ)ᵀv − ½ vᵀM_j v],   g_j = M_j(a_j − y₀),

with ḡ the z♯(y₀)-weighted mean of the g_j. S♯_ν(y) = Σ w_j e^{ℓ_j(y)} k_{ν,j} / Σ w_j e^{ℓ_j(y)}
does not see the common term ḡᵀv, and the bracket lies in [−δ⁻_j, δ⁺_j]:
δ⁺_j = max_v (g_j − ḡ)ᵀv (+ ½ max(0, −λ_min(M_j)) r₀², zero for M_j ⪰ 0),
δ⁻_j = −min_v (g_j − ḡ)ᵀv + ½ min(λ_max(M_j) r₀², mᵀ|M_j| m), m the cell's half-extents around
y₀, r₀ = ‖m‖. Both are at most method.md §6.1's δ_j = ‖g_j − ḡ‖ r + ½‖M_j‖ r² (the box's support
function is at most the circumscribed ball's). Two lower bounds on each term −log S♯_ν:

1. zeroth order (method.md §6.1): −log S♯_ν(y) ≥ LSE_j(log w_j + ℓ_j(y₀) − δ⁻_j)
   − LSE_j(log w_j + log k_{ν,j} + ℓ_j(y₀) + δ⁺_j);
2. second order (Taylor with Lagrange remainder, valid because the segment [y₀, y] lies in the
   cell): f(y) ≥ f(y₀) + min_v ∇f(y₀)ᵀv − ½ H r₀², v over the cell ∩ Y (the larger of the box's
   and the ball's linear minimum), ∇f = E_{w♯}[g] − E_{ŵ_ν}[g] and
   ∇²f = Cov_{w♯}(g) − Cov_{ŵ_ν}(g) − E_{w♯}[M] + E_{ŵ_ν}[M] ⪰ −H I with
   H = Σ_j ŵ⁺_j (‖g_j(y₀) − ĝ_ν‖ + ‖M_j‖ r₀)² + max_j λ_max(M_j) + max(0, −min_j λ_min(M_j)),
   ŵ⁺_j = exp(log w_j + log k_{ν,j} + ℓ_j(y₀) + δ⁺_j − LSE_i(… − δ⁻_i)) ≥ ŵ_{ν,j}(y) on the
   cell, ĝ_ν = E_{ŵ_ν(y₀)}[g] (Cov ⪯ E‖g − ĝ‖² I for any fixed ĝ).

The cell's bound of a term is the larger of the two. Barrier kinds (method.md §3): sound = the
largest of the four terms' lower bounds (joint, x, r, t), joint = the joint term's, paper =
C_paper − Σ_ν log S♯_ν (the sum of the per-ν bounds, or the second-order bound of the sum,
whichever is larger); b = H − γ. Upper values are b♯ at the cells' centres that lie in Y,
at the centres' projections on the sphere for the cells that straddle it, and along a few
projected-gradient steps from the best point found. The live cell with the least lower
bound is split (in batches, one numpy expression per batch over cells and particles) until
upper − lower ≤ tol or the cell budget is spent; the lower bound returned, the least over
live (and discarded) cells, is valid whenever it stops.

Exact reductions before the search: particles with w_j = 0 drop out; exact clones (equal a_j,
M_j, c_j and kernels, as after resampling) are merged, their weights summed. Particles whose
share of every sum is provably below ε over the whole ball are dropped with a valid bound ρ_ν
on what they could add: over Y, Σ_drop w k e^ℓ / Σ_keep w k e^ℓ ≤ ρ_ν = Σ_drop e^{U_j},
U_j = s_j − s_i + ‖g_j(c) − g_i(c)‖R + ½ λ_max(M_i)R² (s = log w + log k + ℓ(c), i its
argmax), so each lower bound is lowered by log(1 + ρ_ν) and each upper value raised by
log(1 + ρ_den) (×3 for the paper kind); the reported upper bound is b♯ itself at y_min (all
particles, :func:`pcbfopt.pcbf.sharp.barrier_sharp`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import bounds_from_log_S, log_kernel_matrix
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import Prediction
from pcbfopt.params import check_point
from pcbfopt.pcbf.common import _CH, _check_real, _check_zp, bound_kind
from pcbfopt.pcbf.lemma1 import e_radius, kappa_n
from pcbfopt.pcbf.sharp import barrier_sharp

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["Certificate", "certify", "certify_ball", "eig_extremes"]

#: Channels of the terms, rows of :func:`pcbfopt.leakage.bounds.log_kernel_matrix`.
_CHANNELS = ("x", "r", "t", "joint")
#: Elements of one (cells × particles) array a batch may hold (~16 MB of float64).
_BATCH_ELEMS = 2_000_000
#: Relative rounding margin taken off the returned lower bound.
_ROUND = 1e-10
#: Exponents below this are raised to it (no subnormals): each such term is < e^-600 of its
#: row's largest, so a sum of N of them moves a log-sum by < N e^-600 (far inside _ROUND).
_FLUSH = -600.0
#: A kernel-weighted sum below this (relative to its largest possible term) sends the batch to
#: the log-space reference.
_TINY = 1e-250
#: Local search for upper values: iterations, their step lengths (× R/‖∇b♯‖), and how often.
_POLISH_STEPS = 4
_POLISH_T = 0.5 ** np.arange(12)
_POLISH_MAX = 6


# ============================================================================ result
@dataclass(frozen=True)
class Certificate:
    """A guaranteed lower bound of b♯ over a ball Y = B(center, radius) (method.md §6.1).

    Attributes
    ----------
    lower_bound : L ≤ min_{y ∈ Y} b♯(y), guaranteed (whether or not the search converged).
    upper_bound : b♯(y_min) ≥ min_Y b♯, the best value found.
    y_min : (n,) the best point found, in Y.
    gap : upper_bound − lower_bound (≥ 0).
    cells : cells whose bounds were computed.
    seconds : wall time of the call.
    converged : gap ≤ tol.
    center, radius : the ball Y.
    kind : the barrier's bound kind ("sound", "joint" or "paper"); b = H_kind − γ.
    tol : the tolerance asked for.
    particles : particles the search used (after dropping w = 0, merging clones and pruning).
    pruned : log(1 + ρ) taken off the lower bounds for the pruned particles (0: none pruned).
    """

    lower_bound: float
    upper_bound: float
    y_min: np.ndarray
    gap: float
    cells: int
    seconds: float
    converged: bool
    center: np.ndarray
    radius: float
    kind: str
    tol: float
    particles: int
    pruned: float = 0.0
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def to_dict(self) -> dict:
        """JSON-ready dict (vectors as lists)."""
        return {
            "lower_bound": self.lower_bound,
            "upper_bound": self.upper_bound,
            "y_min": self.y_min.tolist(),
            "gap": self.gap,
            "cells": self.cells,
            "seconds": self.seconds,
            "converged": self.converged,
            "center": self.center.tolist(),
            "radius": self.radius,
            "kind": self.kind,
            "tol": self.tol,
            "particles": self.particles,
            "pruned": self.pruned,
        }


# ============================================================================ helpers
def eig_extremes(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(λ_min, λ_max) of the symmetric parts of a batch (N, n, n), n = 2, 3, in closed form.

    n = 2 from the 2×2 eigenvalues; n = 3 by the trigonometric solution of the characteristic
    cubic (the form of :func:`pcbfopt.pcbf.lemma1.spectral_norms`).
    """
    S = 0.5 * (M + np.swapaxes(M, 1, 2))
    n = S.shape[1]
    if n == 2:
        a, b, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
        mid, rad = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
        return mid - rad, mid + rad
    a00, a11, a22 = S[:, 0, 0], S[:, 1, 1], S[:, 2, 2]
    a01, a02, a12 = S[:, 0, 1], S[:, 0, 2], S[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01**2 + a02**2 + a12**2)) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    phi = np.arccos(np.clip(det / (2.0 * ps**3), -1.0, 1.0)) / 3.0
    lmax = q + 2.0 * p * np.cos(phi)
    lmin = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    # rounding of the closed form: widen by a few ulps of the scale
    slack = 1e-12 * (np.abs(q) + 3.0 * p)
    return lmin - slack, lmax + slack


def _lse_rows(A: np.ndarray) -> np.ndarray:
    """log Σ_j exp(A[k, j]) per row k (rows of −inf give −inf)."""
    m = A.max(axis=1)
    ms = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.exp(A - ms[:, None]).sum(axis=1)) + ms


#: Fixed projection of a key row to one number (hashing for the clone merge; any vector works:
#: the groups are verified row by row).
_HASH_SEED = 0x5EED
_HASH_V: dict[int, np.ndarray] = {}


def _group_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, inv): one representative index per group of equal rows of ``keys`` and each
    row's group. Fast path: sort one projection h = keys @ v (v fixed random) and check that
    every row equals its group's representative exactly; when a projection is not finite or
    two different rows collide, the exact row sort ``np.unique(keys, axis=0)`` (the reference,
    5-10x slower at 1e4 rows)."""
    width: int = keys.shape[1]
    v = _HASH_V.get(width)
    if v is None:
        v = _HASH_V[width] = np.random.default_rng(_HASH_SEED).standard_normal(width)
    with np.errstate(invalid="ignore", over="ignore"):
        h = keys @ v
    if np.all(np.isfinite(h)):
        _, first, inv = np.unique(h, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        if np.array_equal(keys, keys[first[inv]]):
            return first, inv
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return first, inv.reshape(-1)


def _merge_groups(keys: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of one representative per group of equal rows of ``keys`` and the groups'
    log Σ w (exact: equal rows give equal terms in every sum)."""
    first, inv = _group_rows(keys)
    G = first.shape[0]
    gmax = np.full(G, -np.inf)
    np.maximum.at(gmax, inv, lw)
    s = np.bincount(inv, weights=np.exp(lw - gmax[inv]), minlength=G)
    return first, gmax + np.log(s)


def _centred(z: Belief, pred: Prediction, c: np.ndarray) -> tuple:
    """The particles with w > 0 in coordinates centred on c: (support mask, log w − max, a − c,
    M symmetrised, c of ℓ), what both clouds start from."""
    s = z.support
    M = pred.M[s]
    return (s, z.logw[s] - float(np.max(z.logw[s])), pred.a[s] - c,
            0.5 * (M + np.swapaxes(M, 1, 2)), pred.c[s])


class _Cloud:
    """The particles the search uses, in coordinates centred on the ball's centre."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray, R: float,
                 channels: tuple[int, ...], eps: float) -> None:
        n = sc.n
        s, lw, A, M, cc = _centred(z, pred, c)
        LK = log_kernel_matrix(z.x[s], z.r[s], z.t[s], sc)  # (4, N)
        N0 = lw.shape[0]
        index = np.flatnonzero(s)  # rows of the belief the search's particles stand for
        # exact clones: merge (cheap pre-test on one coordinate first)
        if N0 > 1 and np.unique(A[:, 0]).shape[0] < N0:
            keys = np.concatenate([A, M.reshape(N0, n * n), cc[:, None], LK.T], axis=1)
            idx, lw = _merge_groups(keys, lw)
            A, M, cc, LK, index = A[idx], M[idx], cc[idx], LK[:, idx], index[idx]
        self.merged = A.shape[0]
        lmin, lmax = eig_extremes(M)
        Ma = np.einsum("jik,jk->ji", M, A)
        ell0 = cc - 0.5 * np.einsum("ji,ji->j", A, Ma)  # ℓ_j(c)
        # prune: particles negligible over the whole ball in the denominator and every term
        self.rho = np.zeros(4)
        self.rho_den = 0.0
        Nm = A.shape[0]
        if Nm > 1 and R > 0 and eps > 0:
            thr = math.log(eps) - math.log(Nm)
            rows = [np.zeros(Nm)] + [LK[ch] for ch in channels]
            Us = []
            for lk in rows:
                sj = lw + lk + ell0
                i = int(np.argmax(sj))
                U = (sj - sj[i] + np.linalg.norm(Ma - Ma[i], axis=1) * R
                     + 0.5 * max(float(lmax[i]), 0.0) * R * R)
                U[i] = 0.0  # the reference is always kept
                Us.append(U)
            Ust = np.stack(Us)
            drop = np.all(Ust < thr, axis=0)
            if np.any(drop):
                self.rho_den = float(np.exp(Ust[0, drop]).sum())
                for r_, ch in enumerate(channels, start=1):
                    self.rho[ch] = float(np.exp(Ust[r_, drop]).sum())
                keep = ~drop
                A, M, cc, LK, lw = A[keep], M[keep], cc[keep], LK[:, keep], lw[keep]
                index = index[keep]
                lmin, lmax, Ma, ell0 = lmin[keep], lmax[keep], Ma[keep], ell0[keep]
        N = A.shape[0]
        self.N, self.n, self.index = N, n, index
        self.A, self.M = np.ascontiguousarray(A), np.ascontiguousarray(M)
        self.lwc = np.ascontiguousarray(lw + cc)
        self.lw, self.LK = lw, LK
        self.norm = np.maximum(np.abs(lmin), np.abs(lmax))  # ‖M_j‖
        self.Mtop = float(max(lmax.max(), 0.0)) + float(max(0.0, -lmin.min()))
        self.Ma = Ma
        # ‖M_j − M̄‖, M̄ the curvature of the heaviest particle at the centre: E_ŵ M − E_w♯ M
        # = Σ_j (ŵ_j − w♯_j)(M_j − M̄) has norm ≤ Σ_j (ŵ⁺_j + w♯⁺_j) ‖M_j − M̄‖
        jm = int(np.argmax(lw + ell0))
        dl, dh = eig_extremes(M - M[jm])
        self.dnorm = np.maximum(np.abs(dl), np.abs(dh))
        # −½ vᵀ(M_j − M̄)v ∈ [−½ dpos r², ½ dneg r²] (the common −½ vᵀM̄v leaves S♯ unchanged)
        self.dpos, self.dneg = np.maximum(dh, 0.0), np.maximum(-dl, 0.0)
        # kernels for the fast path: k_{ν,j} / max_j k_{ν,j} as an (N, 4) matrix
        self.mk = LK.max(axis=1)
        self.Kexp = np.exp(np.maximum(LK - self.mk[:, None], _FLUSH)).T.copy()
        self.Kt = np.ascontiguousarray(self.Kexp.T)  # (4, N): the compiled kernel's rows
        # ℓ_j(y) = W0_j + (M_j a_j)ᵀ y − ½ yᵀ M_j y as one matrix product
        self.W = np.concatenate([(lw + cc - 0.5 * np.einsum("ji,ji->j", A, Ma))[:, None], Ma,
                                 -0.5 * M.reshape(N, n * n)], axis=1).T.copy()
        self.Mflat_T = M.reshape(N * n, n).T.copy()  # y @ Mflat_T = (M_j y)_j, flattened

    def features(self, Y: np.ndarray) -> np.ndarray:
        K, n = Y.shape
        quad = (Y[:, :, None] * Y[:, None, :]).reshape(K, n * n)
        return np.concatenate([np.ones((K, 1)), Y, quad], axis=1)


def _cell_geometry(lo: np.ndarray, hi: np.ndarray, R: float) -> dict:
    """Cells [lo, hi] (K, n): centre y₀ (where the bounds expand: the smallest r₀), the
    extents v ∈ [vl, vh] around it, r₀², and the point of Y whose b♯ is the cell's upper value
    (the centre, or its projection on the sphere when that lies in the cell: ``proj``)."""
    K = lo.shape[0]
    yc = 0.5 * (lo + hi)
    nc = np.linalg.norm(yc, axis=1)
    out = nc > R
    pt = yc.copy()
    proj = np.zeros(K, dtype=bool)
    if np.any(out):
        p = yc[out] * (R / nc[out])[:, None]
        inside = np.all((p >= lo[out]) & (p <= hi[out]), axis=1)
        proj[np.flatnonzero(out)[inside]] = True
        pt[proj] = p[inside]
    vl, vh = lo - yc, hi - yc  # ≤ 0 ≤
    m = np.maximum(-vl, vh)
    r2 = np.einsum("ki,ki->k", m, m)
    return dict(K=K, y0=yc, in_ball=~out, pt=pt, proj=proj, vl=vl, vh=vh, r2=r2)


def _cell_prep(cl: _Cloud | _WeightCloud, lo: np.ndarray, hi: np.ndarray, R: float) -> dict:
    """What both term evaluators share on cells [lo, hi] (K, n): y₀, the cell's extents, ℓ(y₀),
    g_j(y₀), ḡ, U = g − ḡ and δ⁺, δ⁻ (module docstring), log w + ℓ(y₀) and its LSE."""
    g = _cell_geometry(lo, hi, R)
    K, n, N = g["K"], lo.shape[1], cl.N
    y0, vl, vh, r2 = g["y0"], g["vl"], g["vh"], g["r2"]
    L0 = cl.features(y0) @ cl.W  # log w_j + ℓ_j(y₀), (K, N)
    G = cl.Ma[None, :, :] - (y0 @ cl.Mflat_T).reshape(K, N, n)  # g_j(y₀) = M_j(a_j − y₀)
    m0 = L0.max(axis=1)
    E0 = np.exp(np.maximum(L0 - m0[:, None], _FLUSH))
    S0 = E0.sum(axis=1)
    lse0 = m0 + np.log(S0)
    gbar = np.einsum("kj,kji->ki", E0, G) / S0[:, None]
    U = G - gbar[:, None, :]
    # the bracket (g_j − ḡ)ᵀv − ½ vᵀ(M_j − M̄)v lies in [−dm, dp] on the cell; per coordinate
    # (vl ≤ 0 ≤ vh) max(U vh, U vl) = ½(|U|(vh − vl) + U(vh + vl)), −min(…) = ½(|U|(vh − vl)
    # − U(vh + vl)): two products instead of four arrays
    a = np.einsum("kji,ki->kj", np.abs(U), 0.5 * (vh - vl))
    b = np.einsum("kji,ki->kj", U, 0.5 * (vh + vl))
    dp = a + b + (0.5 * cl.dneg)[None, :] * r2[:, None]
    dm = a - b + (0.5 * cl.dpos)[None, :] * r2[:, None]
    g.update(L0=L0, G=G, m0=m0, E0=E0, lse0=lse0, gbar=gbar, U=U, dp=dp, dm=dm)
    return g


def _terms_reference(cl: _Cloud, c: dict, chans: tuple[int, ...]) -> dict:
    """Per channel ν: (f(y₀), ∇f(y₀), the zeroth-order bound, H) of f = −log S♯_ν, every sum
    in log space (the reference of :func:`_terms_fast`)."""
    L0, G, U, dp, dm, gbar = c["L0"], c["G"], c["U"], c["dp"], c["dm"], c["gbar"]
    den_lo = _lse_rows(L0 - dm)
    wsup = np.exp(L0 + dp - den_lo[:, None])  # ≥ w♯_j(y) on the cell
    U2 = np.einsum("kji,kji->kj", U, U)
    normr = cl.norm[None, :] * np.sqrt(c["r2"])[:, None]
    res = {}
    for ch in chans:
        Lv = L0 + cl.LK[ch][None, :]
        lsev = _lse_rows(Lv)
        f = c["lse0"] - lsev
        lb1 = den_lo - _lse_rows(Lv + dp)
        wv = np.exp(Lv - lsev[:, None])
        ghat = np.einsum("kj,kji->ki", wv, G)
        e = ghat - gbar
        d2 = U2 - 2.0 * np.einsum("kji,ki->kj", U, e) + np.einsum("ki,ki->k", e, e)[:, None]
        dist = np.sqrt(np.maximum(d2, 0.0))
        num_lo = _lse_rows(Lv - dm)
        wup = np.exp(Lv + dp - num_lo[:, None])
        hcov = np.einsum("kj,kj->k", wup, (dist + normr) ** 2)
        hM = np.minimum(cl.Mtop, (wup + wsup) @ cl.dnorm)
        res[ch] = (f, -e, lb1, hcov + hM)
    return res


def _sums_numpy(cl: _Cloud, c: dict) -> tuple:
    """The fast path's sums over the particles as numpy expressions over (cells × particles):
    (m0, S0, ḡ, m0p, m0m, Σ E0m, Σ E0p ‖M_j − M̄‖, X), X[k, f, ν] = Σ_j F_f[k, j] k_{ν,j}/max k_ν
    for the channel-free arrays F of :func:`_terms_fast` (the reference of
    :func:`pcbfopt._compiled.certify.cell_sums`)."""
    K, n = c["K"], cl.n
    E0, G, U, dp, dm, m0 = c["E0"], c["G"], c["U"], c["dp"], c["dm"], c["m0"]
    L0 = c["L0"]
    Tp = L0 + dp
    m0p = Tp.max(axis=1)
    E0p = np.exp(np.maximum(Tp - m0p[:, None], _FLUSH))
    Tm = L0 - dm
    m0m = Tm.max(axis=1)
    E0m = np.exp(np.maximum(Tm - m0m[:, None], _FLUSH))
    U2 = np.einsum("kji,kji->kj", U, U)
    normr = cl.norm[None, :] * np.sqrt(c["r2"])[:, None]
    F = np.empty((K, 2 * n + 8, cl.N))
    F[:, 0] = E0
    F[:, 1:1 + n] = E0[:, None, :] * np.moveaxis(G, 2, 1)
    F[:, 1 + n] = E0p
    F[:, 2 + n] = E0p * U2
    F[:, 3 + n:3 + 2 * n] = E0p[:, None, :] * np.moveaxis(U, 2, 1)
    F[:, 3 + 2 * n] = E0p * normr * normr
    F[:, 4 + 2 * n] = E0p * normr * np.sqrt(U2)
    F[:, 5 + 2 * n] = E0p * normr
    F[:, 6 + 2 * n] = E0p * cl.dnorm[None, :]
    F[:, 7 + 2 * n] = E0m
    X = (F.reshape(-1, cl.N) @ cl.Kexp).reshape(K, 2 * n + 8, 4)
    return (m0, E0.sum(axis=1), c["gbar"], m0p, m0m, E0m.sum(axis=1), E0p @ cl.dnorm, X)


#: Batches below this many (cell, particle) pairs (~40 ms of sums on one core) run the
#: kernel on the calling thread alone: a parallel launch waits for a second core, which on a
#: loaded machine cost 2-18 ms per batch (N = 1e4, load 4-5: 180-320 ms a call with two
#: threads against 30-70 ms with one, benchmarks/results/certify_report.md).
_SERIAL_PAIRS = 1_000_000


def _sums_numba(cl: _Cloud, g: dict) -> tuple:
    """:func:`_sums_numpy` by the compiled kernel (from the cells' geometry alone)."""
    import numba

    from pcbfopt._compiled import certify as _k

    args = (g["y0"], g["vl"], g["vh"], g["r2"], cl.A, cl.M, cl.lwc, cl.dneg, cl.dpos, cl.norm,
            cl.dnorm, cl.Kt, _FLUSH)
    if g["y0"].shape[0] * cl.N >= _SERIAL_PAIRS:
        return _k.cell_sums(*args)
    prev = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        return _k.cell_sums(*args)
    finally:
        numba.set_num_threads(prev)


def _terms_fast(cl: _Cloud, c: dict, chans: tuple[int, ...], sums: tuple | None = None,
                ) -> dict | None:
    """:func:`_terms_reference` with three exponentials a (cell, particle) pair: the kernels
    enter as one matrix product of channel-free arrays with k_{ν,j}/max_j k_{ν,j}, and
    ‖g_j − ĝ_ν‖ ≤ ‖g_j − ḡ‖ + ‖ĝ_ν − ḡ‖ in the cross term of H (H ≥ the reference's).
    ``sums`` from :func:`_sums_numba` (default: :func:`_sums_numpy` of the prepared cells).
    None when a kernel-weighted sum underflows (the caller then takes the reference)."""
    n = cl.n
    m0, S0, gbar, m0p, m0m, den, hM0, X = _sums_numpy(cl, c) if sums is None else sums
    lse0 = m0 + np.log(S0)
    den_lo = m0m + np.log(den)
    with np.errstate(divide="ignore", over="ignore"):
        hMs = np.exp(m0p - den_lo) * hM0  # Σ_j w♯⁺_j ‖M_j − M̄‖
    res = {}
    for ch in chans:
        Sv, Ap, Am = X[:, 0, ch], X[:, 1 + n, ch], X[:, 7 + 2 * n, ch]
        if min(Sv.min(), Ap.min(), Am.min()) < _TINY:
            return None
        mk = cl.mk[ch]
        f = lse0 - (m0 + np.log(Sv) + mk)
        e = X[:, 1:1 + n, ch] / Sv[:, None] - gbar
        num_hi = m0p + np.log(Ap) + mk
        num_lo = m0m + np.log(Am) + mk
        lb1 = den_lo - num_hi
        ee = np.einsum("ki,ki->k", e, e)
        with np.errstate(over="ignore"):
            scale = np.exp(m0p + mk - num_lo)
        cov = (X[:, 2 + n, ch] - 2.0 * np.einsum("ki,ki->k", e, X[:, 3 + n:3 + 2 * n, ch])
               + ee * Ap + X[:, 3 + 2 * n, ch]
               + 2.0 * (X[:, 4 + 2 * n, ch] + np.sqrt(ee) * X[:, 5 + 2 * n, ch]))
        with np.errstate(invalid="ignore", over="ignore"):
            hcov = scale * np.maximum(cov, 0.0)
            hM = np.minimum(cl.Mtop, scale * X[:, 6 + 2 * n, ch] + hMs)
        H = np.where(np.isnan(hcov), np.inf, hcov) + hM
        res[ch] = (f, -e, lb1, H)
    return res


def _cell_bounds(cl: _Cloud, lo: np.ndarray, hi: np.ndarray, R: float, kind: str,
                 consts: dict, gamma: float, engine: str = "fast",
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower bounds of b♯ on cells [lo, hi] (K, n) ∩ B(0, R), upper values and their points.

    Returns (lb (K,), up (K,) = b♯ at y₀ (+inf where y₀ ∉ Y), y₀ (K, n)), vectorised over
    cells and particles; the formulas are the module docstring's. ``engine`` "fast" (falls
    back to the reference where a sum underflows) or "reference".
    """
    chans = (0, 1, 2) if kind == "paper" else ((3,) if kind == "joint" else (3, 0, 1, 2))
    res = None
    if engine == "numba":
        c = _cell_geometry(lo, hi, R)
        res = _terms_fast(cl, c, chans, _sums_numba(cl, c))
        if res is None:
            c = _cell_prep(cl, lo, hi, R)
    else:
        c = _cell_prep(cl, lo, hi, R)
        if engine == "fast":
            res = _terms_fast(cl, c, chans)
    if res is None:
        res = _terms_reference(cl, c, chans)
    K, y0, vl, vh, r2 = c["K"], c["y0"], c["vl"], c["vh"], c["r2"]

    def linmin(grad: np.ndarray) -> np.ndarray:
        box = np.minimum(grad * vl, grad * vh).sum(axis=1)
        ball = -np.einsum("ki,ki->k", grad, y0) - np.linalg.norm(grad, axis=1) * R
        return np.maximum(box, ball)

    if kind == "paper":
        fs, gs, lbs, hs = zip(*(res[ch] for ch in chans), strict=True)
        Cp = consts["paper"]
        drop = sum(math.log1p(cl.rho[ch]) for ch in chans)
        F = sum(fs)
        with np.errstate(over="ignore", invalid="ignore"):  # H = inf: that bound is void
            lb_sum = Cp + sum(
                np.fmax(lbs[i], fs[i] + linmin(gs[i]) - 0.5 * hs[i] * r2) for i in range(3)
            )
            lb_F = Cp + F + linmin(cast(np.ndarray, sum(gs))) - 0.5 * sum(hs) * r2
        lb = np.fmax(lb_sum, lb_F) - drop
        up = Cp + F + 3.0 * math.log1p(cl.rho_den)
    else:
        lb = np.full(K, -np.inf)
        up = np.full(K, -np.inf)
        for ch in chans:
            f, grad, lb1, H = res[ch]
            C = consts[_CHANNELS[ch]]
            with np.errstate(over="ignore", invalid="ignore"):  # H = inf: lb2 is void
                lb2 = f + linmin(grad) - 0.5 * H * r2
            lb = np.fmax(lb, C + np.fmax(lb1, lb2) - math.log1p(cl.rho[ch]))
            up = np.maximum(up, C + f)
        up = up + math.log1p(cl.rho_den)
    up = np.where(c["in_ball"], up, np.inf)
    if np.any(c["proj"]):
        up[c["proj"]] = _values_at(cl, c["pt"][c["proj"]], kind, consts)
    lb = np.where(np.isnan(lb), -np.inf, lb) - gamma
    return lb, up - gamma, c["pt"]


def _values_at(cl: _Cloud, P: np.ndarray, kind: str, consts: dict) -> np.ndarray:
    """b♯ + γ at the rows of P from the search's particles, raised by the pruning's
    log(1 + ρ_den) (so ≥ the b♯ of all particles): upper values at points of Y."""
    L = cl.features(P) @ cl.W
    m = L.max(axis=1)
    E = np.exp(np.maximum(L - m[:, None], _FLUSH))
    lS0 = np.log(E.sum(axis=1))
    X = E @ cl.Kexp
    chans = (0, 1, 2) if kind == "paper" else ((3,) if kind == "joint" else (3, 0, 1, 2))
    f = {}
    for ch in chans:
        if X[:, ch].min() >= _TINY:
            f[ch] = lS0 - np.log(X[:, ch]) - cl.mk[ch]
        else:
            f[ch] = (m + lS0) - _lse_rows(L + cl.LK[ch][None, :])
    if kind == "paper":
        return consts["paper"] + sum(f.values()) + 3.0 * math.log1p(cl.rho_den)
    return (np.max(np.stack([consts[_CHANNELS[ch]] + f[ch] for ch in chans]), axis=0)
            + math.log1p(cl.rho_den))


def _gradient_at(cl: _Cloud, y: np.ndarray, kind: str, consts: dict) -> np.ndarray:
    """∇b♯ at y (shifted coordinates) from the search's particles (merged, pruned): for each
    term f = −log S♯_ν, ∇f = E_{w♯}[g] − E_{ŵ_ν}[g], g_j = M_j(a_j − y) (the sound kind: the
    term attaining the max; paper: the sum of x, r, t). A search direction (the pruned
    particles are left out), tested against :func:`pcbfopt.pcbf.sharp.barrier_sharp_gradient`."""
    L = (cl.features(y[None, :]) @ cl.W)[0]
    G = cl.Ma - (y @ cl.Mflat_T).reshape(cl.N, cl.n)
    m = L.max()
    w = np.exp(L - m)
    sw = w.sum()
    Ew = w @ G / sw
    chans = (0, 1, 2) if kind == "paper" else ((3,) if kind == "joint" else (3, 0, 1, 2))
    best, grads = -math.inf, []
    for ch in chans:
        Lk = L + cl.LK[ch]
        mk = Lk.max()
        wk = np.exp(Lk - mk)
        swk = wk.sum()
        gr = Ew - wk @ G / swk
        if kind == "paper":
            grads.append(gr)
            continue
        val = consts[_CHANNELS[ch]] + (m + math.log(sw)) - (mk + math.log(swk))
        if val > best:
            best, grads = val, [gr]
    return np.sum(grads, axis=0)


def _children(lo: np.ndarray, hi: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
    """Split each box into 2ⁿ halves; keep the children that meet B(0, R)."""
    K, n = lo.shape
    mid = 0.5 * (lo + hi)
    bits = ((np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)  # (2ⁿ, n)
    clo = np.where(bits[None], mid[:, None, :], lo[:, None, :]).reshape(-1, n)
    chi = np.where(bits[None], hi[:, None, :], mid[:, None, :]).reshape(-1, n)
    near = np.clip(0.0, clo, chi)
    keep = np.einsum("ki,ki->k", near, near) <= R * R
    return clo[keep], chi[keep]


class _WeightCloud:
    """The particles with w > 0, every one (no merging, no pruning: the resampling's counts are
    per particle), in coordinates centred on the ball's centre: what
    :func:`pcbfopt.pcbf.certify._cell_prep` needs for the cells' weight brackets."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray) -> None:
        n = sc.n
        s, lw, A, M, cc = _centred(z, pred, c)
        N = lw.shape[0]
        Ma = np.einsum("jik,jk->ji", M, A)
        ell0 = cc - 0.5 * np.einsum("ji,ji->j", A, Ma)
        jm = int(np.argmax(lw + ell0))
        dl, dh = eig_extremes(M - M[jm])
        self.N, self.n = N, n
        self.N_belief = z.N  # the resampling's N: the observer resamples the belief's own N
        # the compiled drop pass's form (pcbfopt._compiled.cells): a_j, M_j, log w_j + c_j
        self.A, self.M = np.ascontiguousarray(A), np.ascontiguousarray(M)
        self.lwc = np.ascontiguousarray(lw + cc)
        self.dpos, self.dneg = np.maximum(dh, 0.0), np.maximum(-dl, 0.0)
        self.Ma = Ma
        self.W = np.concatenate([(lw + ell0)[:, None], Ma, -0.5 * M.reshape(N, n * n)],
                                axis=1).T.copy()
        self.Mflat_T = M.reshape(N * n, n).T.copy()
        self.LK = log_kernel_matrix(z.x[s], z.r[s], z.t[s], sc)  # (4, N)
        self.C = bounds_from_log_S({k: 0.0 for k in _CH}, n, sc.observer.sigma_x)  # C_ν

    def features(self, Y: np.ndarray) -> np.ndarray:
        K, n = Y.shape
        quad = (Y[:, :, None] * Y[:, None, :]).reshape(K, n * n)
        return np.concatenate([np.ones((K, 1)), Y, quad], axis=1)


def _systematic_counts(whi: np.ndarray, wlo: np.ndarray, Mk: int, tau: float):
    """The systematic scheme's count boxes from the weight brackets: floors, extra (K, N) with
    c_j ∈ [⌈M w^lo_j − τ⌉ − 1, ⌊M w^hi_j + τ⌋ + 1] ∩ [0, M] = [floors_j, floors_j + extra_j],
    and the spare units M − Σ floors (K,)."""
    caps = np.minimum(np.floor(Mk * whi + tau) + 1.0, float(Mk))
    floors = np.minimum(np.maximum(np.ceil(Mk * wlo - tau) - 1.0, 0.0), caps)
    units = np.maximum(Mk - floors.sum(axis=1), 0.0)
    return floors, caps - floors, units


def _ratio_cap(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """⌊(1 + 1e-12)(1 + 1e-9) num / den⌋ per row (den (K,) ≥ 0), +inf where den underflowed to
    0 (no cap from the ratio: the caller's min with N applies), without a floating-point
    warning on the caller's stderr."""
    with np.errstate(over="ignore"):  # a tiny den: q = inf, as for den = 0
        q = np.divide(num, den[:, None], out=np.full_like(num, np.inf), where=den[:, None] > 0)
        return np.floor((1.0 + 1e-12) * (1.0 + 1e-9) * q)


def _lse(A: np.ndarray) -> np.ndarray:
    m = A.max(axis=1)
    return m + np.log(np.exp(A - m[:, None]).sum(axis=1))



# ============================================================================ public
def _check_tol(tol: object) -> float:
    t = _check_real("tol", tol, "a finite number > 0")
    if not t > 0:
        raise ParameterError.of("tol", tol, "a finite number > 0")
    return t


def _check_cells(max_cells: object) -> int:
    if isinstance(max_cells, bool) or not isinstance(max_cells, (int, np.integer)) or max_cells < 1:
        raise ParameterError.of("max_cells", max_cells, "an integer >= 1")
    return int(max_cells)


def _channels(kind: str) -> tuple[int, ...]:
    """The kernel rows (x, r, t = 0, 1, 2; joint = 3) the barrier kind's terms use."""
    return (3,) if kind == "joint" else ((0, 1, 2) if kind == "paper" else (0, 1, 2, 3))


def _check_ball_search(z: Belief, pred: Prediction, sc: Scenario, centre: object,
                       radius: object, tol: object, max_cells: object, target: object,
                       deadline: object, centre_name: str = "centre") -> tuple:
    """The arguments every search over a ball of observations shares, checked before any work:
    (centre (n,), radius ≥ 0, tol > 0, max_cells ≥ 1, target, deadline); the prediction must be
    finite at the particles with w > 0."""
    c = check_point(centre_name, centre, sc.n)
    R = _check_real("radius", radius, "a finite number >= 0", lo=0.0)
    tol_ = _check_tol(tol)
    cells = _check_cells(max_cells)
    if target is not None:
        target = _check_real("target", target, "None or a finite number")
    if deadline is not None:
        deadline = _check_real("deadline", deadline, "None or a time.perf_counter() value")
    for name, arr in (("pred.a", pred.a), ("pred.M", pred.M), ("pred.c", pred.c)):
        if not np.all(np.isfinite(arr[z.support])):
            raise ParameterError(f"{name} has non-finite values at particles with w > 0: "
                                 "finite only", name)
    return c, R, tol_, cells, target, deadline


def certify_ball(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    center: np.ndarray,
    radius: float,
    *,
    kind: str | None = None,
    mode: str | None = None,
    tol: float = 1e-3,
    max_cells: int = 20_000,
    prune: float | None = None,
    target: float | None = None,
    deadline: float | None = None,
) -> Certificate:
    """Guaranteed lower bound L ≤ m(Y) = min_{y ∈ Y} b♯(y) over Y = B(center, radius)
    (method.md §6.1).

    Branch and bound over boxes covering Y with the cell bounds of the module docstring (method.md
    §6.1's per-particle bound and a second-order one, the larger); n = 2 and 3.

    Parameters
    ----------
    z, pred : the belief and ``predict(z, sc, rng)``.
    sc : the scenario (θ*, the kernels' σ, γ, the bound kind).
    center : (n,) the ball's centre; radius : its radius ≥ 0.
    kind : the barrier's bound kind (default :func:`pcbfopt.pcbf.common.bound_kind` of ``mode``).
    mode : "sound" | "paper" | None, only to choose the default kind.
    tol : stop when upper − lower ≤ tol (nats), > 0.
    max_cells : the cell budget (cells whose bounds are computed), ≥ 1.
    prune : ε of the particle pruning (default tol/100; 0 keeps every particle).
    target : a level to decide (a finite number, or None): the search also stops as soon as the
        lower bound is ≥ target (decided "yes": m(Y) ≥ L ≥ target) or an upper value is
        < target (decided "no": b♯ at a point of Y is below it, so no valid bound can reach
        it); ``extra["decided"]`` is then True. The bound returned is as valid as without it.
    deadline : a ``time.perf_counter()`` value (or None): the search stops once it is passed,
        between two batches of cells (``extra["cut"]`` True); the lower bound stays valid, only
        looser.

    Returns
    -------
    Certificate
        ``lower_bound`` is valid whenever the search stops; ``converged`` says gap ≤ tol.
    """
    t0 = time.perf_counter()
    _check_zp(z, pred, sc)
    kind = bound_kind(sc, mode, kind)
    n = sc.n
    c, R, tol, max_cells, target, deadline = _check_ball_search(
        z, pred, sc, center, radius, tol, max_cells, target, deadline, "center")
    eps = tol / 100.0 if prune is None else _check_real("prune", prune, "a number in [0, 1)", 0.0)
    if eps >= 1.0:
        raise ParameterError.of("prune", prune, "a number in [0, 1)")

    channels = _channels(kind)
    cl = _Cloud(z, pred, sc, c, R, channels, eps)
    z0 = {k: 0.0 for k in _CHANNELS}
    consts = bounds_from_log_S(z0, n, sc.observer.sigma_x)  # the kinds' constants C
    gamma = sc.privacy.gamma

    per = max(1, _BATCH_ELEMS // max(1, cl.N * n))  # cells per evaluation chunk
    engine = "numba" if kernels("certify") is not None else "fast"

    def evaluate(lo, hi):
        lbs, ups, ys = [], [], []
        for k0 in range(0, lo.shape[0], per):
            a, b_, y = _cell_bounds(cl, lo[k0:k0 + per], hi[k0:k0 + per], R, kind, consts, gamma,
                                    engine=engine)
            lbs.append(a)
            ups.append(b_)
            ys.append(y)
        return np.concatenate(lbs), np.concatenate(ups), np.concatenate(ys)

    def polish(y: np.ndarray, val: float) -> tuple[np.ndarray, float]:
        """A few projected-gradient steps on b♯ from y (shifted coordinates; the gradient of
        the search's particles, :func:`_gradient_at`; the search's upper values), all step
        lengths of one iteration in one call: better upper values (any point of Y gives one;
        the direction only steers the search)."""
        for _ in range(_POLISH_STEPS):
            g = _gradient_at(cl, y, kind, consts)
            gn = float(np.linalg.norm(g))
            if not gn > 0 or R == 0:
                break
            Y = y[None, :] - (R / gn) * _POLISH_T[:, None] * g[None, :]
            nr = np.linalg.norm(Y, axis=1)
            Y = np.where((nr > R)[:, None], Y * (R / np.maximum(nr, 1e-300))[:, None], Y)
            v = _values_at(cl, Y, kind, consts) - gamma  # ≥ b♯ at the points of Y
            i = int(np.argmin(v))
            if not v[i] < val:
                break
            y, val = Y[i].copy(), float(v[i])
        return y, val

    lo = np.full((1, n), -R)
    hi = np.full((1, n), R)
    lb, up, y0 = evaluate(lo, hi)
    cells = 1
    best_i = int(np.argmin(up))
    ybest, U = polish(y0[best_i].copy(), float(up[best_i]))
    polishes = 1
    floor = math.inf  # least lower bound of the discarded cells
    prune_at = 0.5 * tol
    kids = 2**n
    decided = cut = False
    while True:
        Lcur = min(float(lb.min()) if lb.size else math.inf, floor)
        if U - Lcur <= tol or lb.size == 0:
            break
        if deadline is not None and time.perf_counter() >= deadline:
            cut = True
            break
        if target is not None and (Lcur - _ROUND * (1.0 + abs(Lcur)) >= target or U < target):
            decided = True
            break
        room = (max_cells - cells) // kids
        if room < 1:
            break
        B = int(min(lb.size, room, max(1, per // kids), 256))
        sel = np.argpartition(lb, B - 1)[:B] if B < lb.size else np.arange(lb.size)
        clo, chi = _children(lo[sel], hi[sel], R)
        rest = np.ones(lb.size, dtype=bool)
        rest[sel] = False
        lo, hi, lb = lo[rest], hi[rest], lb[rest]
        if clo.shape[0]:
            clb, cup, cy = evaluate(clo, chi)
            cells += clo.shape[0]
            i = int(np.argmin(cup))
            if cup[i] < U:
                U, ybest = float(cup[i]), cy[i].copy()
                if polishes < _POLISH_MAX:
                    ybest, U = polish(ybest, U)
                    polishes += 1
            lo, hi = np.concatenate([lo, clo]), np.concatenate([hi, chi])
            lb = np.concatenate([lb, clb])
        dead = lb >= U - prune_at
        if np.any(dead):
            floor = min(floor, float(lb[dead].min()))
            lo, hi, lb = lo[~dead], hi[~dead], lb[~dead]

    L = min(float(lb.min()) if lb.size else math.inf, floor)
    y_min = ybest + c
    if cl.rho_den == 0.0 and not np.any(cl.rho):
        # nothing pruned: the search's particles (zero weights dropped, clones merged) give
        # b♯ itself, up to rounding (tested against barrier_sharp); ~5 ms less at N = 1e4
        upper = float(_values_at(cl, ybest[None, :], kind, consts)[0]) - gamma
    else:
        upper = float(barrier_sharp(z, pred, y_min, sc, kind=kind))  # the exact value, ≤ U
    L = min(L, upper)  # a finite upper value always exists (the root's centre is c)
    L -= _ROUND * (1.0 + abs(L))
    gap = upper - L
    return Certificate(
        lower_bound=L, upper_bound=upper, y_min=y_min, gap=gap, cells=cells,
        seconds=time.perf_counter() - t0, converged=bool(gap <= tol), center=c, radius=R,
        kind=kind, tol=tol, particles=cl.N,
        pruned=float(max(math.log1p(r) for r in cl.rho)),
        extra={"merged": cl.merged, "search_upper": U, "live": int(lb.size), "decided": decided,
               "cut": cut},
    )


def certify(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u: np.ndarray,
    *,
    kind: str | None = None,
    mode: str | None = None,
    tol: float = 1e-3,
    max_cells: int = 20_000,
    prune: float | None = None,
    target: float | None = None,
) -> Certificate:
    """The certificate of one step (method.md §1, §6.1): :func:`certify_ball` on the noise ball
    B(x + Δt u, e), e = d̄Δt + κ_n(δ1) (Lemma 1): y ∈ that ball with probability ≥ 1 − δ1, so
    b(z♯) ≥ lower_bound with probability ≥ 1 − δ1 (before resampling: Δ_r is not included).

    x = x_k, t = t_k ≥ 0 (the ball does not depend on t; it is checked for the API's sake),
    u the control. The other arguments are :func:`certify_ball`'s.
    """
    _check_zp(z, pred, sc)
    n = sc.n
    x = check_point("x", x, n)
    _check_real("t", t, "a finite time >= 0", lo=0.0)
    u = check_point("u", u, n)
    e = e_radius(sc.dbar, sc.dt, kappa_n(sc.privacy.delta1, sc.Delta, n))
    return certify_ball(z, pred, sc, x + sc.dt * u, e, kind=kind, mode=mode, tol=tol,
                        max_cells=max_cells, prune=prune, target=target)
