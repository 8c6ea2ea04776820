"""Lemma 2 for systematic resampling without jitter (pcbfopt.pcbf.step, method.md §4.8 Δ_r).

Independent computations: ancestor counts of the observer's own ``systematic_ancestors`` over
many fixed uniform draws (U = 0, U near 1, random) and the same counts in exact rational
arithmetic; A_max against a brute-force maximum over all admissible count vectors on small N;
Δ_r against a per-particle Python loop; and Monte Carlo over 2000 real resamplings
(``pcbfopt.observer.filter.resample``) of the probability that b(z') ≥ b(z♯) − Δ_r, judged by the
one-sided 95 % Clopper–Pearson lower bound (and in every draw when fresh = 0: the bound is then
deterministic).
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import beta as beta_dist

from pcbfopt.errors import ParameterError
from pcbfopt.leakage import bounds as leakage
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict, resample, systematic_ancestors, update
from pcbfopt.pcbf import common, lemma2
from pcbfopt.pcbf import step as pcbf_step
from pcbfopt.scenario import Scenario

DRAWS = 2000
HYP = settings(max_examples=40, deadline=None, derandomize=True)


class FixedU:
    """A stand-in generator whose ``random()`` returns a fixed uniform draw."""

    def __init__(self, u: float) -> None:
        self.u = u

    def random(self) -> float:
        return self.u


def counts_of(w, M, u):
    return np.bincount(systematic_ancestors(np.asarray(w, float), M, FixedU(u)), minlength=len(w))


def exact_counts(w_frac, M, U):
    """Systematic counts in exact rational arithmetic (per-point loop over the grid)."""
    C_ = list(itertools.accumulate(w_frac))
    tot = C_[-1]
    C_ = [c / tot for c in C_]
    out = [0] * len(w_frac)
    for k in range(M):
        u = (U + k) / M
        i = next(j for j, c in enumerate(C_) if c > u)  # searchsorted side="right"
        out[i] += 1
    return out


def u_values(rng, M):
    near1 = [1.0 - 2.0**-53, 1.0 - 2.0**-40, 1.0 - 1e-12, float(np.nextafter(1.0, 0.0))]
    return [0.0, 2.0**-53, 1e-15, 0.5, *near1, *rng.random(30)]


def weight_cases(rng):
    """Generic, sparse (zeros), integer-like (M w_i ∈ ℤ) and uniform weight vectors."""
    for trial in range(240):
        N = int(rng.integers(1, 12))
        M = int(rng.integers(0, 40))
        kind = trial % 4
        if kind == 0:
            w = rng.dirichlet(np.ones(N))
        elif kind == 1:
            w = rng.dirichlet(np.ones(N)) * (rng.random(N) < 0.6)
            w[rng.integers(N)] += 0.1
        elif kind == 2:
            a = rng.integers(0, 4, N).astype(float)
            a[0] += 1
            w = a / a.sum()
        else:
            w = np.full(N, 1.0 / N)
        yield w / w.sum(), M


# ------------------------------------------------------------------------- count property
def test_exact_arithmetic_counts_are_floor_or_ceil() -> None:
    """The claim of systematic_count_bounds in exact arithmetic, including integer M w_i."""
    rng = np.random.default_rng(0)
    for trial in range(300):
        N = int(rng.integers(1, 8))
        M = int(rng.integers(1, 25))
        num = [int(v) for v in rng.integers(0, 5, N)]
        num[int(rng.integers(N))] += 1
        if trial % 3 == 0:
            num = [1] * N  # uniform: M w_i is an integer when N | M
        w = [Fraction(v) for v in num]
        tot = sum(w)
        near1 = Fraction(1) - Fraction(1, 10**9)
        for U in [Fraction(0), Fraction(1, 2), Fraction(999, 1000), near1,
                  *(Fraction(int(v), 997) for v in rng.integers(0, 997, 8))]:  # fmt: skip
            c = exact_counts(w, M, U)
            assert sum(c) == M
            for ci, wi in zip(c, w, strict=True):
                x = M * wi / tot
                assert math.floor(x) <= ci <= math.ceil(x), (num, M, U, c)


def test_implementation_counts_lie_in_the_bounds() -> None:
    """The observer's float systematic_ancestors over fixed draws: counts in [lo, hi] (floor/ceil
    of M w_i for generic weights), except the documented clip event at U ≥ 1 − M·2⁻⁵¹."""
    rng = np.random.default_rng(1)
    clip_seen = 0
    for w, M in weight_cases(rng):
        lo, hi = lemma2.systematic_count_bounds(w, M)
        x = M * w
        generic = np.abs(x - np.round(x)) > 1e-6
        assert np.all(lo[generic] == np.floor(x[generic]))
        assert np.all(hi[generic] == np.ceil(x[generic]))
        assert np.all(hi[w == 0] == 0) and lo.sum() <= M <= max(hi.sum(), M * (w.sum() > 0))
        for u in u_values(rng, M):
            c = counts_of(w, M, u)
            assert c.sum() == M
            ok = np.all((lo <= c) & (c <= hi))
            if not ok:
                # only the clip: the last grid point rounds to 1.0 and goes to particle N − 1
                assert u >= 1.0 - M * 2.0**-51, (w, M, u, c, lo, hi)
                c2 = c.copy()
                c2[-1] -= 1
                last = int(np.flatnonzero(w > 0)[-1])
                c2[last] += 1
                assert np.all((lo <= c2) & (c2 <= hi))
                clip_seen += 1
    assert clip_seen > 0  # the edge case exists and is what systematic_fp_slack covers
    assert lemma2.systematic_fp_slack(11, 40) >= 40 * 2.0**-51


def test_count_bounds_validate_input() -> None:
    for w, M, name in (([0.5, -0.1], 2, "w"), ([0.0, 0.0], 2, "w"), ([np.nan], 1, "w"),
                       ([0.5, 0.5], -1, "M"), ([0.5, 0.5], 1.5, "M")):  # fmt: skip
        with pytest.raises(ParameterError, match=name):
            lemma2.systematic_count_bounds(np.asarray(w), M)


# ------------------------------------------------------------------------------ A_max
def brute_A_max(f, lo, hi, M):
    best = -math.inf
    for c in itertools.product(*(range(a, b + 1) for a, b in zip(lo, hi, strict=True))):
        if sum(c) == M:
            best = max(best, sum(ci * fi for ci, fi in zip(c, f, strict=True)))
    return best


@HYP
@given(
    st.lists(st.floats(0.0, 1.0), min_size=1, max_size=6),
    st.integers(0, 9),
    st.integers(0, 2**32 - 1),
)
def test_A_max_is_the_brute_force_maximum(raw, M, seed) -> None:
    w = np.asarray(raw)
    if w.sum() <= 0:
        w = np.ones_like(w)
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.01, 1.0, w.shape[0])
    lo, hi = lemma2.systematic_count_bounds(w, M)
    ref = brute_A_max(f, lo, hi, M)
    got = lemma2.systematic_log_A_max(np.log(f), w, M)
    if M == 0:
        assert got == -math.inf
        return
    assert math.exp(got) == pytest.approx(ref, rel=1e-12)
    # generic weights: the set is {⌊Mw⌋, ⌈Mw⌉}^N ∩ {Σ = M}, enumerated from w directly
    x = M * w / w.sum()
    if np.all(np.abs(x - np.round(x)) > 1e-6):
        ref2 = brute_A_max(f, np.floor(x).astype(int), np.ceil(x).astype(int), M)
        assert math.exp(got) == pytest.approx(ref2, rel=1e-12)
    # and no draw of the real scheme exceeds it
    for u in rng.random(20):
        A = float(counts_of(w, M, u) @ f)
        assert A <= math.exp(got) * (1 + 1e-12)


def test_A_max_rows_and_scheme_family() -> None:
    """Rows are independent maxima; the scheme's own maximum over U can be strictly smaller."""
    w = np.full(4, 0.25)
    f = np.array([1.0, 0.9, 0.1, 0.05])
    L = np.log(np.vstack([f, f[::-1]]))
    got = np.exp(lemma2.systematic_log_A_max(L, w, 2))
    assert got == pytest.approx([1.9, 1.9])
    # M = 2 over four equal weights: one copy in {0, 1}, one in {2, 3}, never both of 0 and 1
    scheme = max(float(counts_of(w, 2, u) @ f) for u in np.linspace(0, 1, 101)[:-1])
    assert scheme == pytest.approx(1.1) and scheme < got[0]


# ------------------------------------------------------------------------------- Δ_r
def resampling_state(seed, n=2, N=200, fresh=0.0, **obs):
    """A belief whose update at y0 triggers resampling (N0 = N), some mass near θ*."""
    sc = Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.0] * (n - 2)},
        task={"goal": [6.0, 4.0] + [0.0] * (n - 2)},
        observer={"N": N, "N0": N, "obs_std": 0.2, "resampling": "systematic", "fresh": fresh,
                  **obs},
        privacy={"delta2": 0.01},
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    x, r, t = sc.domain.sample(rng, N)
    k = N // 8
    x[:k] = sc.task.x + 0.7 * rng.standard_normal((k, n))
    r[:k] = np.clip(sc.task.r + 0.2 * rng.standard_normal(k), sc.domain.r_min, sc.domain.r_max)
    logw = np.log(rng.dirichlet(np.full(N, 0.3)))
    z = Belief(
        x, r, t, np.tile(sc.agent.x0, (N, 1)) + 0.3 * rng.standard_normal((N, n)),
        np.broadcast_to(sc.observer.P0, (N, n, n)).copy(), logw,
    )  # fmt: skip
    return sc, z, predict(z, sc), sc.agent.x0, 0.0


def fresh_tail_ref(F, nu, sc, delta):
    """The fresh sum's tail written out: the least of Hoeffding sqrt(F ℓ/2), Bennett (the root
    of V h(t/V) = ℓ by brentq, V = F E_π f²) and Markov F E_π f (e^ℓ − 1), ℓ = log(1/δ)."""
    from scipy.optimize import brentq

    from pcbfopt.pcbf.jitter_point import E_pi_square

    if F == 0:
        return 0.0
    ell = math.log(1.0 / delta)
    V = F * E_pi_square(nu, sc)
    h = lambda u: (1 + u) * math.log1p(u) - u  # noqa: E731
    t_ben = brentq(lambda t: V * h(t / V) - ell, 0.0, 10.0 * (ell + math.sqrt(V * ell) + 1))
    return min(math.sqrt(F * ell / 2.0), t_ben, F * lemma2.E_pi_gamma(nu, sc) * math.expm1(ell))


def ref_Delta_r(zs, sc, kind, mode):
    """Δ_r by a per-particle loop: floor/ceil counts, the R largest fractional f, the fresh
    sum's tail (fresh_tail_ref)."""
    N = zs.N
    F = round(sc.observer.fresh * N)
    M = N - F
    w = zs.w / zs.w.sum()
    d2 = sc.privacy.delta2 - lemma2.systematic_fp_slack(N, M)
    th, ob = sc.task, sc.observer

    def f_of(nu, j):
        gx = math.exp(-float(np.sum((th.x - zs.x[j]) ** 2)) / (4 * ob.sigma_x**2))
        gr = math.exp(-((th.r - zs.r[j]) ** 2) / (4 * ob.sigma_r**2))
        gt = math.exp(-((th.t - zs.t[j]) ** 2) / (4 * ob.sigma_t**2))
        return {"x": gx, "r": gr, "t": gt, "joint": gx * gr * gt}[nu]

    def term(nu, split):
        A, frac = 0.0, []
        for j in range(N):
            xj = M * w[j]
            A += math.floor(xj) * f_of(nu, j)
            if w[j] > 0 and xj != math.floor(xj):
                frac.append(f_of(nu, j))
        R = M - sum(math.floor(M * w[j]) for j in range(N))
        A += sum(sorted(frac, reverse=True)[:R])
        Y = F * lemma2.E_pi_gamma(nu, sc) + fresh_tail_ref(F, nu, sc, d2 / split)
        S = sum(w[j] * f_of(nu, j) for j in range(N))
        return math.log((A + Y) / (N * S))

    if kind == "paper":
        return sum(term(nu, 3) for nu in ("x", "r", "t")), "x+r+t"
    lb = leakage.lower_bound_terms(zs, sc)
    f = "joint" if kind == "joint" else max(common.TERMS,
                                            key=lambda t: (lb[t], -common.TERMS.index(t)))
    return term(f, 1), f


@pytest.mark.parametrize("fresh", [0.0, 0.1])
@pytest.mark.parametrize("mode,kind", [("sound", "sound"), ("sound", "joint"),
                                       ("sound", "paper"), ("paper", "paper")])  # fmt: skip
def test_Delta_r_matches_a_particle_loop(fresh, mode, kind) -> None:
    sc, z, pred, x, t = resampling_state(3, N=80, fresh=fresh)
    y0 = sc.reference(t + sc.dt)
    dr = lemma2.Delta_r(z, pred, sc, y0, mode=mode, bound=kind)
    zs = update(z, pred, y0, sc)
    ref, term = ref_Delta_r(zs, sc, kind, mode)
    assert dr.triggered and dr.reason is None and dr.term == term
    assert dr.N_prime == round(fresh * 80)
    assert dr.value == pytest.approx(ref, rel=1e-9, abs=1e-12)


def cp_lower(k: int, n: int) -> float:
    return 0.0 if k == 0 else float(beta_dist.ppf(0.05, k, n - k + 1))


@pytest.mark.parametrize("fresh", [0.0, 0.1])
@pytest.mark.parametrize("seed,n,kind", [(0, 2, "sound"), (1, 2, "joint"), (2, 3, "sound"),
                                         (4, 2, "paper")])  # fmt: skip
def test_Delta_r_holds_over_real_resamplings(fresh, seed, n, kind) -> None:
    sc, z, pred, x, t = resampling_state(seed, n, fresh=fresh)
    mode = "paper" if kind == "paper" else "sound"
    sc = sc.with_(privacy={"bound": kind, "mode": mode})
    d = pcbf_step.certificates(z, pred, sc, x, t)
    assert d.resampling_triggered and d.Delta_r is not None
    assert "Delta_r_uncertified" not in d.reasons
    y0 = np.asarray(d.y0)
    zs = update(z, pred, y0, sc)
    b_sharp = leakage.barrier(zs, sc, kind=kind)
    rng = np.random.default_rng(300 + seed)
    drops = np.array([b_sharp - leakage.barrier(resample(zs, sc, rng, y=y0), sc, kind=kind)
                      for _ in range(DRAWS)])  # fmt: skip
    ok = int(np.sum(drops <= d.Delta_r))
    if fresh == 0.0:
        assert ok == DRAWS, (drops.max(), d.Delta_r)  # deterministic bound
    assert cp_lower(ok, DRAWS) >= 1 - sc.privacy.delta2, (ok, d.Delta_r)
    assert drops.max() > 0.0  # the resampling does lower the barrier: the test has teeth


# ------------------------------------------------------------------------ certificates
def test_certificates_certify_systematic_and_not_jitter() -> None:
    for obs in ({"fresh": 0.0}, {"fresh": 0.05}):
        sc, z, pred, x, t = resampling_state(5, N=100, **obs)
        d = pcbf_step.certificates(z, pred, sc, x, t)
        assert d.resampling_triggered and "Delta_r_uncertified" not in d.reasons
        assert math.isfinite(d.Delta_r) and math.isfinite(d.Delta_tot)
        assert d.N_prime == round(obs["fresh"] * 100)
    for obs in ({"jitter": 0.1}, {"jitter": 0.1, "fresh": 0.05}):
        sc, z, pred, x, t = resampling_state(5, N=100, **obs)
        # resampling_bound "none": the jittered drop left uncertified, as Lemma 2 leaves it
        none = sc.with_(privacy={"resampling_bound": "none"})
        d = pcbf_step.certificates(z, pred, none, x, t)
        assert d.resampling_triggered and d.Delta_r is None and d.Delta_tot is None
        assert "Delta_r_uncertified" in d.reasons
        dr = lemma2.Delta_r(z, pred, none, np.asarray(d.y0))
        assert dr.value is None and "none" in dr.reason
        # default: the jittered bound (pcbf.jitter) at z♯(y0)
        d = pcbf_step.certificates(z, pred, sc, x, t)
        assert d.resampling_bound == "jitter" and math.isfinite(d.Delta_r)
        assert "Delta_r_uncertified" not in d.reasons


def test_step_program_no_longer_short_circuits_systematic() -> None:
    from pcbfopt.program.solve import solve_step

    sc, z, pred, x, t = resampling_state(6, N=60)
    c = pcbf_step.certificates(z, pred, sc, x, t)
    assert c.resampling_triggered and c.Delta_r is not None
    sol = solve_step(z, pred, sc, x, t, certs=c, options={"privacy": "linearised"})
    assert "Delta_r_uncertified" not in (sol.backend_status or "")
    scj = sc.with_(observer={"jitter": 0.1}, privacy={"resampling_bound": "none"})
    cj = pcbf_step.certificates(z, pred, scj, x, t)
    solj = solve_step(z, pred, scj, x, t, certs=cj, options={"privacy": "linearised"})
    assert "Delta_r_uncertified" in solj.backend_status
    scj = sc.with_(observer={"jitter": 0.1})
    cj = pcbf_step.certificates(z, pred, scj, x, t)
    solj = solve_step(z, pred, scj, x, t, certs=cj, options={"privacy": "linearised"})
    assert "Delta_r_uncertified" not in (solj.backend_status or "")
