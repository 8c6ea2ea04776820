"""Passes over the cells of a ball of observations (numba; imported only with it): the cells'
weight brackets, Lemma 2's drop over cells (both schemes), the jittered bound's parts from
count boxes.

References, compared with these in the tests: :func:`pcbfopt.pcbf.jitter_ball._cell_weights_numpy`
(:func:`cell_weights`; with :func:`pcbfopt.pcbf.certify._systematic_counts`,
:func:`cell_counts`), :func:`pcbfopt.pcbf.drop_ball._cell_delta_r_numpy` (both schemes;
:func:`cell_delta_r`) and :func:`pcbfopt.pcbf.jitter_point._term_parts_numpy`
(:func:`counts_bound`). Per cell k (threaded over cells): ℓ_j(y₀), g_j(y₀) = M_j(a_j − y₀), ḡ
and the brackets v ± δ of log w_j + ℓ_j(y) on the cell (as
:func:`pcbfopt._compiled.certify.cell_sums`, :func:`_brackets`); the weight brackets
w♯_j ∈ [e^{lw_lo}, e^{lw_hi}] and N_eff's bracket; for the drop, where the resampling can
trigger, the count caps and floors of the systematic scheme and per term ν the greedy fill of
the spare units in the order of the kernel (largest f first): the references'
``min(cumsum(caps), R)`` written as a loop that stops when the units are spent (as in
:func:`counts_bound`); for the paper scheme its copies' count brackets (:func:`_paper_counts`:
order statistics of the weight brackets by partition) and the rest's maximum piece by piece
(:func:`_paper_term`). Sums differ from the references' order by rounding only (tested to
1e-9).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pcbfopt._compiled.certify import centre_brackets, particle_rows
from pcbfopt._compiled.vmath import vexp

#: fastmath flags: reassociation and contraction only (NaN/inf semantics kept; never "nsz" with
#: ``vexp`` inlined, :mod:`pcbfopt._compiled.vmath`).
_FM = {"reassoc", "contract"}


@numba.njit(cache=True, inline="always")
def _lse_with(e, m, kexp, mk, N):  # pragma: no cover
    """log Σ_j e^{T_j + LK_j} from e_j = e^{T_j − m} and kexp_j = e^{LK_j − mk}; the exact
    two-pass sum when the product underflows (below 1e-250, as the reference)."""
    s = 0.0
    for j in range(N):
        s += e[j] * kexp[j]
    if s > 1e-250:
        return m + mk + math.log(s)
    return -np.inf  # the caller takes the exact sum


@numba.njit(cache=True)
def _lse_exact(T, LKrow, N):  # pragma: no cover
    mx = -np.inf
    for j in range(N):
        mx = max(mx, T[j] + LKrow[j])
    if mx == -np.inf:
        return -np.inf
    s = 0.0
    for j in range(N):
        s += math.exp(T[j] + LKrow[j] - mx)
    return mx + math.log(s)


@numba.njit(cache=True, fastmath=_FM, inline="always")
def _brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, tp, tm, ep,
              em):  # pragma: no cover
    """Cell k: tp = v + δ⁺ and tm = v − δ⁻ (v_j = log w_j + ℓ_j(y₀), the brackets of
    log w_j + ℓ_j(y) on the cell, :func:`pcbfopt._compiled.certify.centre_brackets`),
    ep = e^{tp − mp}, em = e^{tm − mm}; returns (mp, mm, LSE tp, LSE tm)."""
    n, N = AT.shape
    G = np.empty((n, N))
    U = np.empty((n, N))
    L = np.empty(N)
    _, _, _, mp, mm = centre_brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, G, U,
                                      L, ep, tp, tm)  # ep: scratch for e0
    sp = 0.0
    sm = 0.0
    for j in range(N):
        a = vexp(tp[j] - mp)
        b = vexp(tm[j] - mm)
        ep[j] = a
        em[j] = b
        sp += a
        sm += b
    return mp, mm, mp + math.log(sp), mm + math.log(sm)


@numba.njit(cache=True, fastmath=_FM, inline="always")
def _weights(tp, ep, em, mp, mm, lse_up, lse_dn, lwrel, wh, wl):  # pragma: no cover
    """The weight brackets wh_j = min(e^{tp_j − LSE tm} (1 + 1e-9), 1) ≥ w♯_j(y) ≥
    wl_j = e^{tm_j − LSE tp}/(1 + 1e-9) on the cell, and N_eff's bracket (⌊(1 + 1e-9)/Σ wh²⌋,
    ⌊(1 + 1e-9)/Σ wl²⌋). e^{t − m} times one factor a cell: two exponentials a pair, not four
    (the factor of wl is ≤ 1; that of wh is taken per pair where it would overflow)."""
    N = tp.shape[0]
    s2h = 0.0
    s2l = 0.0
    fh = mp - lse_dn + lwrel
    gh = math.exp(fh) if fh < 700.0 else 0.0
    gl = math.exp(mm - lse_up - lwrel)
    for j in range(N):
        if gh > 0.0:
            w = min(ep[j] * gh, 1.0)
        else:
            w = math.exp(min(tp[j] - lse_dn + lwrel, 0.0))
        wh[j] = w
        s2h += w * w
        w = em[j] * gl
        wl[j] = w
        s2l += w * w
    return np.floor((1.0 + 1e-9) / s2h), np.floor((1.0 + 1e-9) / max(s2l, 1e-300))


@numba.njit(cache=True, fastmath=_FM, inline="always")
def _row_weights(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, lwrel, wh,
                 wl):  # pragma: no cover
    """Cell k's weight brackets into wh, wl (N,); returns N_eff's bracket."""
    N = AT.shape[1]
    tp = np.empty(N)
    tm = np.empty(N)
    ep = np.empty(N)
    em = np.empty(N)
    mp, mm, lse_up, lse_dn = _brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush,
                                       tp, tm, ep, em)
    return _weights(tp, ep, em, mp, mm, lse_up, lse_dn, lwrel, wh, wl)


@numba.njit(cache=True, inline="always")
def _row_counts(wh, wl, Mk, tau, floors, extra):  # pragma: no cover
    """The systematic scheme's count box of one cell from its weight brackets: floors_j =
    max(⌈M w^lo_j − τ⌉ − 1, 0) ≤ c_j ≤ min(⌊M w^hi_j + τ⌋ + 1, M) = floors_j + extra_j;
    returns the spare units max(M − Σ floors, 0)."""
    fsum = 0.0
    for j in range(wh.shape[0]):
        cj = min(np.floor(Mk * wh[j] + tau) + 1.0, Mk)
        fj = min(max(np.ceil(Mk * wl[j] - tau) - 1.0, 0.0), cj)
        floors[j] = fj
        extra[j] = cj - fj
        fsum += fj
    return max(Mk - fsum, 0.0)


@numba.njit(parallel=True, cache=True, fastmath=_FM)
def cell_weights(y0, vl, vh, r2, A, M, lwc, dneg, dpos, flush, lwrel):  # pragma: no cover
    """The cells' weight brackets: wh, wl (K, N) and N_eff's bracket neff_lo, neff_hi (K,)."""
    K = y0.shape[0]
    N = A.shape[0]
    AT, MT = particle_rows(A, M)
    wh = np.empty((K, N))
    wl = np.empty((K, N))
    nlo = np.empty(K)
    nhi = np.empty(K)
    for k in numba.prange(K):
        nlo[k], nhi[k] = _row_weights(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, lwrel,
                                      wh[k], wl[k])
    return wh, wl, nlo, nhi


@numba.njit(parallel=True, cache=True, fastmath=_FM)
def cell_counts(y0, vl, vh, r2, A, M, lwc, dneg, dpos, flush, lwrel, Mk, tau):  # pragma: no cover
    """The systematic scheme's count boxes on cells: floors, extra (K, N) with
    c_j ∈ [floors_j, floors_j + extra_j], the spare units Mk − Σ floors (K,), and N_eff's
    bracket (K,), (K,) — from the weight brackets of :func:`cell_weights`, without storing
    them."""
    K = y0.shape[0]
    N = A.shape[0]
    AT, MT = particle_rows(A, M)
    floors = np.empty((K, N))
    extra = np.empty((K, N))
    units = np.empty(K)
    nlo = np.empty(K)
    nhi = np.empty(K)
    for k in numba.prange(K):
        wh = np.empty(N)
        wl = np.empty(N)
        nlo[k], nhi[k] = _row_weights(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos, flush, lwrel,
                                      wh, wl)
        units[k] = _row_counts(wh, wl, Mk, tau, floors[k], extra[k])
    return floors, extra, units, nlo, nhi


@numba.njit(cache=True, inline="always")
def _logaddexp(a, b):  # pragma: no cover
    """log(e^a + e^b) (numpy's logaddexp: −inf with −inf, the larger plus log1p of the rest)."""
    m = max(a, b)
    if m == -np.inf:
        return -np.inf
    return m + math.log1p(math.exp(-abs(a - b)))


@numba.njit(cache=True)
def _top(x, k):  # pragma: no cover
    """(Σ of the k largest x, the k-th largest), 1 ≤ k ≤ len(x): one partition, not a sort
    (~40 µs against ~0.7 ms at 10⁴; the sum's order differs from the reference's by rounding)."""
    N = x.shape[0]
    p = np.partition(x, N - k)
    s = 0.0
    for i in range(N - k, N):
        s += p[i]
    return s, p[N - k]


@numba.njit(cache=True, fastmath=_FM)
def _paper_counts(wh, wl, neff_lo, neff_hi, Nfull, N0, Mk, floors, caps):  # pragma: no cover
    """The paper scheme's copy counts on one cell from its weight brackets wl ≤ w♯ ≤ wh
    (the branch of :func:`pcbfopt.pcbf.drop_ball._cell_delta_r_numpy`, line by line): caps_j
    from the weights' ratio to the least w_eff (Σ of the N_eff ≥ k_lo largest w♯ ≥ Σ of the
    k_lo largest wl), zero for a particle never among the k_max = min(N_eff_hi, N0) largest;
    without truncation (Mk = N) the floors of the particles sure to be among them (and, the set
    itself known, both from the set's own brackets). Writes floors and caps − floors; returns
    (F0 = Σ floors, Clo: the fewest copies in all)."""
    N = wh.shape[0]
    k_lo = int(max(neff_lo, 1.0))
    k_max = int(min(max(min(neff_hi, N0), 1.0), float(N)))
    weff_lo = _top(wl, min(k_lo, N))[0]
    th = _top(wl, k_max)[1]
    for j in range(N):
        cap = np.inf
        if weff_lo > 0.0:
            cap = np.floor((1.0 + 1e-12) * (1.0 + 1e-9) * (Nfull * wh[j] / weff_lo))
        caps[j] = min(cap, Nfull) if wh[j] >= th else 0.0
        floors[j] = 0.0
    Cmax = min(Nfull, Mk)
    Clo = min(max(Nfull - neff_hi, 0.0), Cmax)
    if Mk == Nfull:  # no truncation: a particle sure to be among the copies keeps its floor
        weff_hi = min(_top(wh, k_max)[0], 1.0 + 1e-9)
        nxt = _top(wh, k_lo + 1)[1] if k_lo < N else -np.inf
        nsure = 0
        Sh = 0.0
        Sl = 0.0
        for j in range(N):
            if wl[j] > nxt:  # at most k_lo − 1 others can reach it: in the top k_lo
                nsure += 1
                Sh += wh[j]
                Sl += wl[j]
                floors[j] = np.floor((1.0 - 1e-9) * Nfull * wl[j] / weff_hi)
        if k_lo == k_max and nsure == k_max:  # the set itself known
            for j in range(N):
                if wl[j] > nxt:
                    r_lo = wl[j] / (wl[j] + max(Sh - wh[j], 0.0))
                    r_hi = wh[j] / (wh[j] + max(Sl - wl[j], 0.0))
                    floors[j] = np.floor((1.0 + 1e-12) * (1.0 - 1e-14) * Nfull * r_lo)
                    caps[j] = min(caps[j],
                                  np.floor((1.0 + 1e-12) * (1.0 + 1e-14) * Nfull * r_hi))
                else:
                    floors[j] = 0.0
                    caps[j] = 0.0
        for j in range(N):
            floors[j] = min(floors[j], caps[j])
    F0 = 0.0
    for j in range(N):
        F0 += floors[j]
        caps[j] -= floors[j]
    return F0, max(Clo, min(F0, Cmax))


@numba.njit(cache=True, fastmath=_FM)
def _paper_term(caps, ft, order, fmax, base, F0, Clo, room, Nfull, E, comb_paper, h,
                kap):  # pragma: no cover
    """log of the paper scheme's largest A(C) + (N − C)E + ε(N − C) over the copies' counts
    (the per-term maximum of :func:`pcbfopt.pcbf.drop_ball._cell_delta_r_numpy`): the caps
    filled in the kernel's order (largest f first) give A piece by piece, linear on a piece
    (slope f of its particle) with the rest concave, so each piece's maximum is at
    C* = clip(N − N'*, start, end), N'* where the slopes meet; pieces that end below Clo are
    none. base: the floors' part of A / f_max. The maximum is taken over A f_max + rest itself
    (one log at the end instead of three a piece) unless e^{f_max} could underflow, where the
    log-space form of the reference is kept."""
    N = caps.shape[0]
    tot = 0.0
    for j in range(N):
        tot += caps[j]
    lo_c = min(Clo, F0 + min(tot, room))
    ef = math.exp(fmax)
    linear = fmax > -600.0  # A e^{f_max} + rest stays a normal double (A, rest ≤ N + h)
    best = 0.0
    cum = 0.0
    Cx_prev = 0.0
    Acum = base
    lT = -np.inf
    for p in range(N):
        cum += caps[order[p]]
        Cx = min(cum, room)
        inc = Cx - Cx_prev
        Cx_prev = Cx
        f = ft[p]
        Acum += inc * f
        Cc = F0 + Cx
        if Cc < lo_c:
            continue
        S0 = Cc - inc
        Cs = max(S0, lo_c)
        As = Acum - inc * f + f * (Cs - S0)
        fa = f * ef
        if comb_paper:
            Cst = Cc if fa > E else Cs
        elif fa > E:
            Cst = min(max(Nfull - kap / (4.0 * (fa - E) ** 2), Cs), Cc)
        else:
            Cst = Cs
        Np = Nfull - Cst
        rest = Np * E + (h if comb_paper else math.sqrt(Np * kap))
        a = As + f * (Cst - Cs)
        if linear:
            best = max(best, a * ef + rest)
        else:
            la = math.log(a) + fmax if a > 0.0 else -np.inf
            lr = math.log(rest) if rest > 0.0 else -np.inf
            lT = max(lT, _logaddexp(la, lr))
    if linear:
        return math.log(best) if best > 0.0 else -np.inf
    return lT


@numba.njit(parallel=True, cache=True, fastmath=_FM)
def cell_delta_r(y0, vl, vh, r2, A, M, lwc, dneg, dpos, LK, kexp, mk, flush, chans, C, order,
                 ft, ekf, fmax, lrest, comb_max, Nfull, N0, Mk, tau, lwrel, paper, comb_paper,
                 Es, h, kap):  # pragma: no cover
    """Upper bounds of Δ_r(y) over cells (K,) and whether each can trigger (K,) bool.

    y0, vl, vh, r2 : the cells' geometry (:func:`pcbfopt.pcbf.certify._cell_geometry`);
    A, M, lwc, dneg, dpos : the weight cloud; LK (4, N) the log-kernels, kexp = e^{LK − mk};
    chans (T,) the terms' kernel rows; C (T,) their constants C_ν; order (T, N) the particles
    by descending kernel, ft (T, N) = f/f_max in that order, ekf (T, N) = f/f_max unsorted,
    fmax (T,); lrest (T,) the log of the fresh particles' part (−inf: none; systematic);
    comb_max: the terms combine by max (else by sum); Nfull, N0, Mk = N − F,
    tau = 1e-9 max(Mk, 1), lwrel = log1p(1e-9); paper: the paper scheme (its copies' count
    brackets, :func:`_paper_counts`, and the rest's piecewise maximum, :func:`_paper_term`),
    else the systematic one; comb_paper: the paper's constant ε (h = N0 √(log(3/δ2)/(2 N0))),
    else Hoeffding's with kap = log(T/δ2)/2; Es (T,) the terms' E_π γ_ν.
    """
    K, n = y0.shape
    N = A.shape[0]
    AT, MT = particle_rows(A, M)
    nt = chans.shape[0]
    val = np.zeros(K)
    can = np.zeros(K, dtype=np.bool_)
    for k in numba.prange(K):
        tp = np.empty(N)
        tm = np.empty(N)
        ep = np.empty(N)
        em = np.empty(N)
        mp, mm, lse_up, lse_dn = _brackets(k, y0, vl, vh, r2, AT, MT, lwc, dneg, dpos,
                                           flush, tp, tm, ep, em)
        # log-sum-exps of the brackets with each kernel row
        lk_up = np.empty(nt)
        lk_dn = np.empty(nt)
        for c in range(nt):
            ch = chans[c]
            v = _lse_with(ep, mp, kexp[ch], mk[ch], N)
            lk_up[c] = v if v > -np.inf else _lse_exact(tp, LK[ch], N)
            v = _lse_with(em, mm, kexp[ch], mk[ch], N)
            lk_dn[c] = v if v > -np.inf else _lse_exact(tm, LK[ch], N)
        # the weight brackets and N_eff's (the observer's ⌊(1 + 1e-9)/Σw²⌋)
        wh = np.empty(N)
        wl = np.empty(N)
        neff_lo, neff_hi = _weights(tp, ep, em, mp, mm, lse_up, lse_dn, lwrel, wh, wl)
        if not neff_lo <= N0:
            continue
        can[k] = True
        must = neff_hi <= N0
        # the copies' counts: floors_j ≤ c_j ≤ floors_j + caps_j; systematic: Ru spare units;
        # paper: F0 = Σ floors, C ∈ [Clo, Cmax] copies in all, room = Cmax − F0 for the caps
        caps = np.empty(N)
        floors = np.empty(N)
        Ru = 0.0
        F0 = 0.0
        Clo = 0.0
        if paper:
            F0, Clo = _paper_counts(wh, wl, neff_lo, neff_hi, Nfull, N0, Mk, floors, caps)
        else:
            Ru = _row_counts(wh, wl, Mk, tau, floors, caps)
        room = max(min(Nfull, Mk) - F0, 0.0)
        # the active terms (max): a term whose largest value is below another's least is not
        best_lo = -np.inf
        if comb_max and nt > 1:
            for c in range(nt):
                best_lo = max(best_lo, C[c] - (lk_up[c] - lse_dn))
        V = -np.inf if comb_max else 0.0
        for c in range(nt):
            lS_lo = lk_dn[c] - lse_up
            if comb_max and nt > 1 and C[c] - lS_lo < best_lo - 1e-9:
                continue
            base = 0.0
            for j in range(N):
                base += floors[j] * ekf[c, j]
            if paper:
                lT = _paper_term(caps, ft[c], order[c], fmax[c], base, F0, Clo, room, Nfull,
                                 Es[c], comb_paper, h, kap)
            else:
                rem = Ru
                Acum = base
                for p in range(N):
                    if rem <= 0.0:
                        break
                    take = min(caps[order[c, p]], rem)
                    Acum += take * ft[c, p]
                    rem -= take
                lAe = math.log(Acum) + fmax[c] if Acum > 0.0 else -np.inf
                lT = _logaddexp(lAe, lrest[c])
            vc = lT - math.log(Nfull) - lS_lo
            if comb_max:
                V = max(V, vc)
            else:
                V += vc
        val[k] = V if must else max(V, 0.0)
    return val, can


@numba.njit(cache=True, inline="always")
def _greedy_row(floors, extra, units, v, order):  # pragma: no cover
    """One row of :func:`greedy_max`."""
    N = floors.shape[0]
    s = 0.0
    for j in range(N):
        s += floors[j] * v[j]
    rem = units
    for p in range(N):
        if rem <= 0.0:
            break
        j = order[p]
        take = min(extra[j], rem)
        s += take * v[j]
        rem -= take
    return s


@numba.njit(cache=True, inline="always")
def _bennett_t(V, ell):  # pragma: no cover
    """:func:`pcbfopt.pcbf.jitter_point.bennett_t` for one V (the same 48 halvings)."""
    Va = max(V, 1e-300)
    bern = ell / 3.0 + math.sqrt(ell * ell / 9.0 + 2.0 * max(Va, 0.0) * ell)
    lo = 0.0
    hi = bern
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        u = mid / Va
        if Va * ((1.0 + u) * math.log1p(u) - u) >= ell:
            hi = mid
        else:
            lo = mid
    return min(hi * (1.0 + 1e-12), bern)


@numba.njit(parallel=True, cache=True)
def counts_bound(floors, extra, units, nf_hi, F1, F2, G1, orders, E1, E2, C, ell, N,
                 markov):  # pragma: no cover
    """Per term ν (rows of F1, F2, G1: f̃, f̃₂, the Gaussian part) and cell k, the jittered
    bound's parts from the count boxes (the terms of
    :func:`pcbfopt.pcbf.jitter_point._term_parts_numpy`): the worst counts' mean, second
    moment and Gaussian part (greedy, ``orders`` (3T, N) the particles by descending f̃, f̃₂,
    Gaussian part), the fresh part, Bennett's deviation capped by Markov's (``markov`` =
    e^ℓ − 1) and the term's value C_ν − log Ū. Returns (value, mean, gauss, fresh, t, second
    moment V), each (T, K)."""
    K, Np = floors.shape
    T = F1.shape[0]
    val = np.empty((T, K))
    mean = np.empty((T, K))
    gauss = np.empty((T, K))
    fresh = np.empty((T, K))
    dev = np.empty((T, K))
    var = np.empty((T, K))
    for k in numba.prange(K):
        for c in range(T):
            m_c = _greedy_row(floors[k], extra[k], units[k], F1[c], orders[3 * c])
            v_c = _greedy_row(floors[k], extra[k], units[k], F2[c], orders[3 * c + 1])
            g_c = _greedy_row(floors[k], extra[k], units[k], G1[c], orders[3 * c + 2])
            fr = nf_hi[k] * E1[c]
            var[c, k] = v_c + nf_hi[k] * E2[c]
            tt = min(_bennett_t(var[c, k], ell), (m_c + fr) * markov)
            U = min((m_c + fr + tt) / N, 1.0)
            val[c, k] = C[c] - math.log(U)
            mean[c, k] = m_c
            gauss[c, k] = g_c
            fresh[c, k] = fr
            dev[c, k] = tt
    return val, mean, gauss, fresh, dev, var


@numba.njit(parallel=True, cache=True)
def box_tail_levels(floors, extra, nf_hi, tab, rows, pf, use, V, eta1, ell2, g_out,
                    t_out):  # pragma: no cover
    """g_out[c, k]: the largest g with Σ_j (floors + extra)[k, j] tab[rows[c], g, j] + nf_hi[k]
    pf[rows[c], g] ≤ eta1 (the copies' tail term of term rows[c] with every copy cell k's
    count box allows: c_j ≤ floor_j + extra_j, p ≥ 0), by bisection over g (the sum grows
    with g; g = 0 always qualifies), and t_out[c, k] = τ_g · bennett(V[c, k]/τ_g², ell2),
    τ_g = e^{−g}, the truncated terms' deviation; 0 and +inf where use[c, k] is False.
    Reference: :func:`pcbfopt.pcbf.jitter_point._box_tail_levels_numpy` and
    :func:`pcbfopt.pcbf.jitter_point.tail_deviation`."""
    K, Np = floors.shape
    T, G = rows.size, tab.shape[1]
    for k in numba.prange(K):
        for c in range(T):
            r = rows[c]
            if not use[c, k]:
                g_out[c, k] = 0
                t_out[c, k] = math.inf
                continue
            lo, hi = 0, G
            while hi - lo > 1:
                mid = (lo + hi) // 2
                s = nf_hi[k] * pf[r, mid]
                for j in range(Np):
                    s += (floors[k, j] + extra[k, j]) * tab[r, mid, j]
                if s <= eta1:
                    lo = mid
                else:
                    hi = mid
            g_out[c, k] = lo
            tau = math.exp(-lo)
            t_out[c, k] = tau * _bennett_t(V[c, k] / (tau * tau), ell2)
