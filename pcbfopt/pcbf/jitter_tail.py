"""The copies' tails: the jittered bound where the copies lie far from θ* (method.md §7.4).

Step 2 of :mod:`pcbfopt.pcbf.jitter_point` bounds N S_f = Σ_j X_j, X_j = f(θ'_j) ∈ [0, 1],
from the terms' means and second moments alone. Where the copies are far from θ* (the privacy
agent keeps b(z') at 20–40 nats) the realised sum sits at its mean, but from [0, 1], a mean and
a variance no bound valid with probability 1 − η can exclude that one copy lands on θ*:
Markov's M/η costs log(1/η) (14 nats at η = 10⁻⁶), Bennett's range term caps b(z') near
C + log N. The jitter is Gaussian, so a copy's chance of coming near θ* has a Gaussian tail;
this module bounds it and truncates there.

**Truncation.** For τ ∈ (0, 1] let Y_j = min(X_j, τ). Then
    P[Σ X_j ≥ M + t] ≤ P[max_j X_j > τ] + P[Σ Y_j ≥ M + t]
                    ≤ Σ_j P[X_j > τ] + exp(−(V/τ²) h(tτ/V))
(a union bound; Bennett's inequality for the independent Y_j, Y − EY ≤ τ, E Y ≤ E X ≤ f̃,
Var Y ≤ E Y² ≤ E X² ≤ f̃₂; h(u) = (1 + u) log(1 + u) − u). With T(τ) = Σ_j c_j p_j(τ) +
N_f p_π(τ) ≤ η₁ (p an upper bound of P[X > τ] per copy and per fresh particle) and
t = τ · bennett_t(V/τ², log(1/η₂)): P[N S_f ≥ M_f + t] ≤ η₁ + η₂. τ runs over the grid
τ_g = e^{−g}, g < :data:`TAIL_GRID` (τ_0 = 1 needs no tail: X ≤ 1); T grows as τ falls and t
falls with it, so the least τ with T(τ) ≤ η₁ is taken; η₁ = η₂ = half a term's δ. Everything
the choice depends on (the counts, the kernels) is fixed before the jitter is drawn, so taking
this t where it is below step 2's costs no union bound.

**A copy's tail, by Chernoff on its moments.** f^k is the kernel with s → s/√k, so for each
coordinate block ν and k ≥ 1 the moments have closed forms (:func:`block_moments`):
x unreflected, G_{x,k} = E γ_x(x + σ_x ε)^k = (a/(a + σ_x²))^{n/2} e^{−‖x − x*‖²/(2a + 2σ_x²)},
a = 2s_x²/k (exact); r and t reflected into Θ, F_{ν,k} = E γ_ν(R(ν + σ_ν ε))^k by the exact
folded density (:func:`pcbfopt.pcbf.jitter_point.folded_kernel_mean` with s/√k); P_x[out] =
P[‖x + σ_x ε‖ > R] (:func:`pcbfopt.pcbf.jitter_point.p_out_ball`). Markov on the k-th power
(P[X > τ] ≤ E X^k / τ^k) with the best k of :data:`TAIL_K`, and the map R acting per block
(θ' = (R_x(v_x), R_r(v_r), R_t(v_t)), identity on Θ):

- Γ: P[Γ(θ') > τ] ≤ min_k G_{x,k} F_{r,k} F_{t,k} τ^{−k} + P_x[out] min_k F_{r,k} F_{t,k} τ^{−k}
  (v_x inside the ball: Γ(θ') = γ_x(v_x) γ_r γ_t; outside: γ_x ≤ 1, and v_x is independent
  of the r and t blocks);
- γ_x: min_k G_{x,k} τ^{−k} + P_x[out];  γ_r, γ_t: min_k F_{ν,k} τ^{−k};

each capped at 1 (:func:`tail_table`). No additive floor enters where a copy is far from the
edges of Θ: an additive P[out] of 10⁻⁹ per copy, summed over 10⁴ copies, would exceed η₁. The
fresh particles' tails: min_k E_π[f^k] τ^{−k} (:func:`~pcbfopt.pcbf.jitter_point.E_pi_power`).

The table (:func:`tail_table`, per belief :func:`belief_table`) goes over the particles the
draws copy; the sums over a draw's counts are the compiled
:func:`pcbfopt._compiled.sampled.tail_levels` or :func:`tail_levels`, their numpy reference;
:func:`~pcbfopt.pcbf.jitter_point.tail_deviation` turns the level found into t. Over a cell of
the branch and bound the counts lie in boxes, and the union term is taken at its worst counts
(:class:`pcbfopt.pcbf.jitter_point.BoxTails`, :func:`pcbfopt._compiled.cells.box_tail_levels`).
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import ndtr

from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import prior_std
from pcbfopt.pcbf.jitter_point import (
    _SLACK,
    E_pi_power,
    _terms,
    block_constants,
    block_log_moment,
    largest_level,
    p_out_ball,
    tail_deviation,
)

if TYPE_CHECKING:
    from types import ModuleType

    from pcbfopt.observer.belief import Belief
    from pcbfopt.scenario import Scenario

__all__ = ["TAIL_GRID", "TAIL_K", "belief_table", "block_moments", "copies_tail_deviation",
           "fresh_table", "tail_deviation", "tail_eta", "tail_levels", "tail_table"]

#: The powers k of the Chernoff bounds on a copy's tail (a factor 2 apart: at the best k of
#: the grid the exponent is at least 8/9 of the best real k's for a Gaussian tail).
TAIL_K: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
#: The truncation levels τ_g = e^{−g}, g < TAIL_GRID (one nat apart, down to e^{−47}).
TAIL_GRID = 48


def tail_eta(kind: str, delta: float) -> float:
    """η₁ (= η₂) of a term when the bound of ``kind`` holds at level δ: half a term's share
    (δ/3 for the paper kind's three marginals, else δ)."""
    return delta / (2.0 * _terms(kind)[2])


def _blocks(x: np.ndarray, r: np.ndarray, t: np.ndarray, sc: Scenario):
    """Per block (x, r, t): (D, P[out], σ, s, dim) of the particles θ = (x, r, t) under sc's
    jitter: the distance to θ*'s block, the chance its jitter leaves Θ
    (:func:`~pcbfopt.pcbf.jitter_point.p_out_ball` for x, the two normal tails for r and t),
    the jitter's and the kernel's widths and the block's dimension."""
    ob, d, th = sc.observer, sc.domain, sc.task
    x = np.asarray(x, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    sx, sr, st = (ob.jitter * v for v in prior_std(sc))
    n = x.shape[1]
    px = p_out_ball(np.linalg.norm(x, axis=1) / sx, d.R / sx, n)
    pr = ndtr((d.r_min - r) / sr) + ndtr((r - d.r_max) / sr)
    pt = ndtr((d.t_min - t) / st) + ndtr((t - d.t_max) / st)
    return ((np.linalg.norm(x - th.x, axis=1), px, sx, ob.sigma_x, n),
            (np.abs(r - th.r), pr, sr, ob.sigma_r, 1), (np.abs(t - th.t), pt, st, ob.sigma_t, 1))


def block_moments(x: np.ndarray, r: np.ndarray, t: np.ndarray,
                  sc: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log m_x, log m_r, log m_t), each (K, m), one row per k of :data:`TAIL_K`: upper bounds
    of E γ_ν(θ'_ν)^k for the particles θ = (x, r, t) under sc's jitter, θ'_ν the block jittered
    and mapped into Θ (:func:`~pcbfopt.pcbf.jitter_point.block_log_moment`)."""
    out = [block_log_moment(D, p, sig, s, dim, TAIL_K)
           for D, p, sig, s, dim in _blocks(x, r, t, sc)]
    return out[0], out[1], out[2]


def _envelope(logm: np.ndarray) -> np.ndarray:
    """min(1, min_k m_k τ_g^{−k}) (G, m) from log m (K, m): Markov on the k-th power, the best
    k per τ."""
    g = np.arange(TAIL_GRID, dtype=np.float64)[:, None]
    out = np.full((TAIL_GRID, logm.shape[1]), np.inf)
    for i, k in enumerate(TAIL_K):
        out = np.minimum(out, logm[i][None, :] + k * g)
    return np.exp(np.minimum(out, 0.0))


_CODES = {"joint": 0, "x": 1, "r": 2, "t": 3}


def tail_table(x: np.ndarray, r: np.ndarray, t: np.ndarray, sc: Scenario,
               kind: str | tuple[str, ...], nbk: ModuleType | None = None) -> np.ndarray:
    """(R, G, m): p ≥ P[f(θ'_j) > τ_g] for the R terms of ``kind`` (their order in
    :func:`pcbfopt.pcbf.jitter_point.kind_kernels`), every τ_g of the grid and every particle
    θ_j = (x_j, r_j, t_j) (module docstring); column g = 0 (τ = 1) is 0. ``nbk`` the compiled
    module (:func:`pcbfopt._compiled.sampled.tail_table`) or None (numpy). ``kind`` may also be
    the terms' names themselves."""
    terms = _terms(kind)[0] if isinstance(kind, str) else kind
    if nbk is not None:
        blocks = _blocks(x, r, t, sc)
        cs = [block_constants(sig, s, dim, TAIL_K) for _, _, sig, s, dim in blocks]
        with np.errstate(divide="ignore"):
            lpout = np.log(np.stack([b[1] for b in blocks]))
        out = np.empty((len(terms), TAIL_GRID, lpout.shape[1]))
        nbk.tail_table(np.stack([b[0] ** 2 for b in blocks]), lpout,
                       *(np.ascontiguousarray(np.stack([c[i] for c in cs])) for i in range(4)),
                       np.asarray(TAIL_K), np.array([_CODES[nu] for nu in terms]), _SLACK, out)
        return out
    lx, lr, lt = block_moments(x, r, t, sc)
    logs = {"x": lx, "r": lr, "t": lt, "joint": lx + lr + lt}
    rows = []
    for nu in terms:
        p = _envelope(logs[nu])
        p[0] = 0.0
        rows.append(p)
    return np.ascontiguousarray(np.stack(rows))


def fresh_table(sc: Scenario, kind: str) -> np.ndarray:
    """(R, G): p ≥ P_π[f(θ) > τ_g] for a fresh particle θ ~ π (no jitter), min over k of
    E_π[f^k] τ^{−k}, capped at 1; column 0 is 0. (The moments are cached by their closed
    forms' arguments.)"""
    logm = np.array([[math.log(max(E_pi_power(nu, sc, k), 1e-300)) for nu in _terms(kind)[0]]
                     for k in TAIL_K])  # (K, R)
    p = _envelope(logm).T.copy()
    p[:, 0] = 0.0
    return p


def tail_levels(counts: np.ndarray, F: np.ndarray, table: np.ndarray, pf: np.ndarray,
                eta1: float) -> np.ndarray:
    """(T, R): per draw and term the largest g with T(τ_g) = Σ_j c_j p_j(τ_g) + F p_π(τ_g) ≤
    η₁ (T grows with g; g = 0 always qualifies). ``counts`` (T, m) the draws' counts of the
    table's particles, F (T,) their fresh particles, ``table`` (R, G, m) :func:`tail_table`,
    ``pf`` (R, G) :func:`fresh_table`. The numpy reference of
    :func:`pcbfopt._compiled.sampled.tail_levels` (which bisects over g)."""
    Tsum = np.einsum("tm,rgm->trg", np.asarray(counts, dtype=np.float64), table)
    Tsum += np.asarray(F, dtype=np.float64)[:, None, None] * pf[None, :, :]
    return largest_level(Tsum, eta1)


#: The tail tables of a belief (and the scenario they were computed for): rows of terms and
#: columns of particles are filled as a step's draws first need them (its rows, checks and
#: looks share them); gone with the belief.
_BELIEF_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def belief_table(z: Belief, sc: Scenario, kind: str, use_terms: np.ndarray,
                 particles: np.ndarray, nbk: ModuleType | None = None) -> np.ndarray:
    """(R, G, N) :func:`tail_table` of z's particles under sc for the R terms of ``kind``, with
    at least the rows ``use_terms`` and the columns ``particles`` filled (the others may be
    unset): computed once per belief, the missing columns as they are first asked for."""
    R = len(_terms(kind)[0])
    got = _BELIEF_TABLES.get(z)
    if got is None or got[0] is not sc or got[1] != kind:
        got = (sc, kind, np.empty((R, TAIL_GRID, z.N)), np.zeros((R, z.N), dtype=bool))
        _BELIEF_TABLES[z] = got
    table, done = got[2], got[3]
    names = _terms(kind)[0]
    for i in use_terms:
        need = particles[~done[i, particles]]
        if need.size:
            table[i][:, need] = tail_table(z.x[need], z.r[need], z.t[need], sc, (names[i],),
                                           nbk)[0]
            done[i, need] = True
    return table


def copies_tail_deviation(z: Belief, sc: Scenario, kind: str, delta: float, V: np.ndarray,
                          F: np.ndarray, use: np.ndarray, *, counts: np.ndarray | None = None,
                          ancestors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                          nbk: ModuleType | None = None) -> np.ndarray:
    """The truncated deviation t (T, R) of T resamplings of z's particles (module docstring),
    valid with each term's level of the bound of ``kind`` at δ (:func:`tail_eta`): the
    alternative ``t_alt`` of :func:`pcbfopt.pcbf.jitter_point.bound_from_sums`. V (T, R) the
    terms' second moments, F (T,) the fresh particles, ``use`` (T, R) the pairs to compute
    (elsewhere t = +inf, which leaves step 2's t:
    :func:`~pcbfopt.pcbf.jitter_point.term_ceilings` says where a smaller t cannot help); the
    counts either dense (``counts`` (T, N), numpy) or as the compiled ancestors (``ancestors`` =
    (src, cnt, ns) of :func:`pcbfopt._compiled.sampled.ancestors`, with ``nbk`` that module).
    The table (:func:`belief_table`) covers the particles the resamplings copy."""
    eta = tail_eta(kind, delta)
    use = np.ascontiguousarray(use, dtype=bool)
    terms = np.flatnonzero(use.any(axis=0))
    if terms.size == 0:
        return np.full(use.shape, np.inf)
    pf = fresh_table(sc, kind)
    F = np.ascontiguousarray(F, dtype=np.float64)
    if ancestors is not None and nbk is not None:
        src, cnt, ns = ancestors
        mask = np.zeros(z.N, dtype=bool)
        for i in range(src.shape[0]):
            mask[src[i, : ns[i]]] = True
        table = belief_table(z, sc, kind, terms, np.flatnonzero(mask), nbk)
        g = np.empty(use.shape, dtype=np.int64)
        nbk.tail_levels(src, cnt, ns, np.arange(z.N), table, pf, F, use, eta, g)
    else:
        if counts is None:
            raise ParameterError.of("counts", None, "the (T, N) counts, or ancestors with nbk")
        counts = np.asarray(counts, dtype=np.float64)
        idx = np.flatnonzero(counts.sum(axis=0) > 0)
        table = belief_table(z, sc, kind, terms, idx)
        g = np.zeros(use.shape, dtype=np.int64)
        g[:, terms] = tail_levels(counts[:, idx], F, table[terms][:, :, idx], pf[terms], eta)
        g[~use] = 0
    return np.where(use, tail_deviation(g, V, eta), np.inf)
