"""pcbf.jitter, the bound on b(z') after a jittered resampling, against independent computations.

Components (they catch what a whole-bound test cannot, the bound being conservative):
- f̃ and f̃₂ against Monte Carlo of the observer's own ``_jitter`` (10⁶ draws), particles at the
  edges of Θ (‖x‖ near R, draws beyond 2R, r at r_min, t at t_min), n = 2, 3;
- P[out] against ``scipy.stats.ncx2.sf`` (exact for n = 3, an upper bound for n = 2);
- the folded densities of r and t against Monte Carlo of the reflection;
- E_π[f²] against Monte Carlo of π; Bernstein's t solves its equation;
- the greedy count maximum against brute force over small integer boxes;
- the counts of systematic resampling at U = 0 and U → 1 inside the boxes; fresh N = k + ½;
- a ball whose cells straddle N_eff = N0: the trigger is decided from the weight brackets.
Whole bound: the observer's own update + resample + jitter, run many times, on adversarial
beliefs: the frequency of b(z') < bound is ≤ δ at 99 % confidence (Clopper–Pearson).
"""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import beta as beta_dist
from scipy.stats import ncx2

import pcbfopt as po
from pcbfopt._compiled import kernels
from pcbfopt.leakage.bounds import log_kernel_matrix
from pcbfopt.observer import filter as F
from pcbfopt.pcbf import jitter as J
from pcbfopt.pcbf import jitter_point
from pcbfopt.pcbf.common import _CH as _CH_ROWS


def scenario(n=2, N=200, N0=None, **observer):
    d: dict = {"domain": {"n": n},
               "observer": {"N": N, "N0": N0 if N0 is not None else N // 2,
                            "resampling": "systematic", "jitter": 0.1, **observer}}
    if n == 3:
        d.update(agent={"x0": [-4.0, -3.0, -2.0]}, task={"goal": [6.0, 4.0, 2.0]})
    return po.Scenario.from_dict(d)


def _mc_kernels(sc, x, r, t, draws, rng):
    """E f and E f² of the jittered, mapped copies (the observer's _jitter), by Monte Carlo."""
    K = x.shape[0]
    f1 = np.zeros((4, K))
    f2 = np.zeros((4, K))
    se = np.zeros((2, 4, K))
    for i in range(K):
        X = np.repeat(x[i:i + 1], draws, 0)
        xs, rs, ts = F._jitter(sc, X, np.full(draws, r[i]), np.full(draws, t[i]), rng)
        f = np.exp(log_kernel_matrix(xs, rs, ts, sc))
        f1[:, i] = f.mean(axis=1)
        f2[:, i] = (f * f).mean(axis=1)
        se[0, :, i] = f.std(axis=1) / math.sqrt(draws)
        se[1, :, i] = (f * f).std(axis=1) / math.sqrt(draws)
    return f1, f2, se


def test_belief_kernels_are_the_kernel_bounds_once_per_belief_and_scenario():
    sc = scenario()
    z = po.Belief.initial(sc, np.array(sc.agent.x0, dtype=float), np.random.default_rng(0))
    a = jitter_point.belief_kernels(z, sc)
    ref = jitter_point.kernel_bounds(z.x, z.r, z.t, sc)
    for f in ("f1", "f2", "g1"):
        np.testing.assert_array_equal(getattr(a, f), getattr(ref, f))
    assert jitter_point.belief_kernels(z, sc) is a  # the same belief and scenario: cached
    wider = sc.with_(observer={"jitter": 0.5})
    b = jitter_point.belief_kernels(z, wider)  # another scenario: recomputed, not reused
    np.testing.assert_array_equal(b.f1, jitter_point.kernel_bounds(z.x, z.r, z.t, wider).f1)
    assert not np.array_equal(b.f1, a.f1)
    z2 = z.copy()  # another belief with the same numbers: its own entry
    assert jitter_point.belief_kernels(z2, sc) is not a


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("jit", [0.1, 1.0])
def test_kernel_bounds_against_monte_carlo(n, jit):
    """Particles at θ*, at ‖x‖ near R (towards θ*), at the edges of r and t, and a wide jitter
    (draws beyond 2R go to the origin): f̃ ≥ E f and f̃₂ ≥ E f² (10⁶ draws each)."""
    sc = scenario(n, jitter=jit)
    d, th = sc.domain, sc.task
    u = th.x / np.linalg.norm(th.x)
    x = np.stack([th.x, 0.999 * d.R * u, 0.98 * d.R * u, th.x, -0.9 * d.R * u])
    r = np.array([th.r, th.r, d.r_min, d.r_min + 1e-3, d.r_max])
    t = np.array([th.t, d.t_min, th.t, d.t_min, d.t_max])
    rng = np.random.default_rng(11)
    mc1, mc2, se = _mc_kernels(sc, x, r, t, 10**6, rng)
    kb = J.kernel_bounds(x, r, t, sc)
    assert np.all(kb.f1 >= mc1 - 5 * se[0]), (kb.f1 - mc1) / se[0]
    assert np.all(kb.f2 >= mc2 - 5 * se[1]), (kb.f2 - mc2) / se[1]
    # and not absurdly loose at θ* (the Gaussian form is exact there up to the map)
    if jit <= 0.1:
        assert kb.f1[3, 0] <= 1.5 * mc1[3, 0] + 0.02


def test_variance_is_halved_not_the_width():
    """f² is the kernel with s → s/√2: at θ* without edges the Gaussian form is exact, so f̃₂
    matches Monte Carlo closely (s/2 would be far below it)."""
    sc = scenario(2, jitter=0.1)
    th = sc.task
    x, r, t = th.x[None, :], np.array([th.r]), np.array([th.t])
    rng = np.random.default_rng(12)
    mc1, mc2, se = _mc_kernels(sc, x, r, t, 10**6, rng)
    kb = J.kernel_bounds(x, r, t, sc)
    assert np.all(kb.f2[:, 0] >= mc2[:, 0] - 5 * se[1, :, 0])
    assert kb.f2[0, 0] <= mc2[0, 0] * 1.01 + 1e-6  # the x row: no P[out] to speak of


@pytest.mark.parametrize("b", [0.5, 2.0, 5.0, 10.0])
def test_p_out_against_ncx2(b):
    alpha = np.array([0.0, 1e-7, 0.3, 1.0, 3.0, 4.9, 9.5])
    p3 = J.p_out_ball(alpha, b, 3)
    np.testing.assert_allclose(p3, ncx2.sf(b * b, 3, alpha**2), rtol=1e-6, atol=1e-12)
    p2 = J.p_out_ball(alpha, b, 2)
    assert np.all(p2 >= ncx2.sf(b * b, 2, alpha**2) - 1e-12)


@pytest.mark.parametrize("m", [0.5, 0.5001, 1.2, 2.0])
@pytest.mark.parametrize("sigma", [0.05, 0.4, 3.0])
def test_folded_kernel_mean_against_monte_carlo(m, sigma):
    lo, hi, s, star = 0.5, 2.0, 0.5, 1.0
    rng = np.random.default_rng(13)
    v = F._reflect(m + sigma * rng.standard_normal(10**6), lo, hi)
    for sk in (s, s / math.sqrt(2.0)):
        f = np.exp(-((v - star) ** 2) / (4 * sk * sk))
        mc, se = f.mean(), f.std() / 1e3
        val = float(J.folded_kernel_mean(np.array([m]), lo, hi, sigma, sk, star)[0])
        assert val >= mc - 5 * se, (val, mc)
        assert val <= mc + 5 * se + 1e-9, (val, mc)  # exact up to Monte Carlo


@pytest.mark.parametrize("n", [2, 3])
def test_E_pi_square_against_monte_carlo(n):
    sc = scenario(n)
    rng = np.random.default_rng(14)
    x, r, t = sc.domain.sample(rng, 10**6)
    f = np.exp(log_kernel_matrix(x, r, t, sc))
    for nu, row in (("x", 0), ("r", 1), ("t", 2), ("joint", 3)):
        mc = float((f[row] ** 2).mean())
        se = float((f[row] ** 2).std()) / 1e3
        assert J.E_pi_square(nu, sc) == pytest.approx(mc, abs=5 * se + 1e-12)


def test_bernstein_t_solves_its_equation():
    for V, ell in ((0.0, 4.6), (3.0, 4.6), (250.0, 2.0)):
        t = J.bernstein_t(V, ell)
        assert t * t / (2 * (V + t / 3)) == pytest.approx(ell, rel=1e-12)


def _bennett_brentq(V, ell):
    from scipy.optimize import brentq

    def g(t):
        u = t / V
        return V * ((1 + u) * math.log1p(u) - u) - ell

    return brentq(g, 0.0, 10 * ell + 10 * math.sqrt(V * ell) + 1.0, xtol=1e-14, rtol=1e-14)


def test_bennett_t_against_brentq():
    for V, ell in ((1e-6, 4.6), (1e-3, 4.6), (0.5, 4.6), (3.0, 4.6), (250.0, 2.0), (9e3, 5.3)):
        t = J.bennett_t(V, ell)
        ref = _bennett_brentq(V, ell)
        assert ref <= t <= ref * (1 + 1e-9) + 1e-12, (V, t, ref)
        assert t <= J.bernstein_t(V, ell)


def test_bennett_tail_against_monte_carlo():
    """Sums of independent [0, 1] terms with tiny means (the regime that matters): the
    frequency of Σ X ≥ E Σ X + t is ≤ e^{−ℓ}."""
    rng = np.random.default_rng(23)
    p = np.full(1000, 2e-3)  # Bernoulli terms: Var ≤ E X² = p
    ell = math.log(100)
    t = J.bennett_t(p.sum(), ell)
    S = rng.binomial(1000, 2e-3, size=200_000)
    assert np.mean(S >= p.sum() + t) <= 0.01


def test_greedy_max_against_brute_force():
    rng = np.random.default_rng(15)
    for _ in range(40):
        N = 4
        floors = rng.integers(0, 3, size=N).astype(float)
        extra = rng.integers(0, 3, size=N).astype(float)
        units = float(rng.integers(0, int(extra.sum()) + 1))
        v = rng.random(N)
        best = max(sum((floors[i] + e[i]) * v[i] for i in range(N))
                   for e in itertools.product(*[range(int(k) + 1) for k in extra])
                   if sum(e) <= units)
        got = J.greedy_max(floors[None], extra[None], np.array([units]), v)[0]
        assert got == pytest.approx(best, rel=1e-12)


@pytest.mark.skipif(kernels("cells") is None, reason="numba is missing or switched off")
@settings(max_examples=30, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), K=st.integers(1, 6), N=st.integers(1, 9),
       kind=st.sampled_from(["sound", "joint", "paper"]), spare=st.integers(0, 12))
def test_compiled_count_parts_agree_with_numpy(seed, K, N, kind, spare):
    """The jittered bound's parts from count boxes: the compiled pass (greedy fill, Bennett's
    bisection, Markov's cap) against its numpy reference on random boxes and kernels, and its
    greedy means against the best count vector by brute force."""
    from pcbfopt.pcbf.jitter_point import _bound_from_counts, _Parts

    rng = np.random.default_rng(seed)
    sc = scenario(2, N=N, N0=max(1, N // 2), fresh=0.1)
    floors = rng.integers(0, 3, (K, N)).astype(float)
    extra = rng.integers(0, 3, (K, N)).astype(float)
    units = np.minimum(rng.integers(0, spare + 1, K), extra.sum(axis=1)).astype(float)
    parts = _Parts(floors, extra, units, rng.integers(0, 3, K).astype(float))
    f = rng.random((4, N)) ** 3
    jk = J.JitterKernels(f, f * f * rng.random((4, N)), f * rng.random((4, N)))
    a = _bound_from_counts(parts, jk, N, sc, kind, 0.01)
    b = _bound_from_counts(parts, jk, N, sc, kind, 0.01, kernels("cells"))
    np.testing.assert_allclose(b[0], a[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(b[1], a[1])
    for ia, ib in zip(a[2], b[2], strict=True):
        assert ia[0] == ib[0]
        for u, v in zip(ia[1:], ib[1:], strict=True):
            np.testing.assert_allclose(v, u, rtol=1e-12, atol=1e-12)
    k, row = 0, _CH_ROWS[a[2][0][0]]
    best = max(sum((floors[k, i] + e[i]) * jk.f1[row, i] for i in range(N))
               for e in itertools.product(*[range(int(x) + 1) for x in extra[k]])
               if sum(e) <= units[k]) if N <= 5 else None
    if best is not None:
        assert b[2][0][1][k] == pytest.approx(best, rel=1e-12)


@pytest.mark.skipif(kernels("cells") is None, reason="numba is missing or switched off")
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("width", [0.02, 0.3, 3.0])
def test_compiled_cell_weights_agree_with_numpy(seed, n, width):
    """The cells' weight brackets and N_eff's bracket: the compiled pass against its numpy
    reference on the same random cells (narrow, and wide ones where brackets under/overflow)."""
    from pcbfopt.pcbf.certify import _WeightCloud
    from pcbfopt.pcbf.jitter_ball import _cell_weights

    rng = np.random.default_rng(seed)
    sc = scenario(n, N=60, N0=30, fresh=0.1)
    z, pred = _adversarial(rng, sc, 60, 1.2)
    c, R = pred.a[int(np.argmax(z.logw))], width
    wc = _WeightCloud(z, pred, sc, c)
    lo = rng.uniform(-R, R, (50, n))
    hi = lo + rng.uniform(0.01, 1.0, (50, n)) * width
    a = _cell_weights(wc, lo, hi, R, None)
    b = _cell_weights(wc, lo, hi, R, kernels("cells"))
    for u, v in zip(a[:2], b[:2], strict=True):
        np.testing.assert_allclose(v, u, rtol=1e-9, atol=1e-300)
    # N_eff's bracket exactly where it can matter (a bracket above 1e6 ≫ N is never ≤ N0;
    # beyond, the two sums' rounding differs in the 12th digit)
    for u, v in zip(a[2:], b[2:], strict=True):
        np.testing.assert_array_equal(np.minimum(v, 1e6), np.minimum(u, 1e6))
    # the systematic count boxes in the same pass (cell_counts) against the numpy counts of
    # the numpy brackets
    from pcbfopt.pcbf.certify import _FLUSH, _cell_geometry
    from pcbfopt.pcbf.jitter_ball import _systematic_counts

    Mk, tau = 54, 54e-9
    g = _cell_geometry(lo, hi, R)
    got = kernels("cells").cell_counts(g["y0"], g["vl"], g["vh"], g["r2"], wc.A, wc.M, wc.lwc,
                                       wc.dneg, wc.dpos, _FLUSH, math.log1p(1e-9), float(Mk), tau)
    want = _systematic_counts(a[0], a[1], Mk, tau)
    for u, v in zip(want, got[:3], strict=True):
        np.testing.assert_array_equal(v, u)


@pytest.mark.skipif(kernels("cells") is None, reason="numba is missing or switched off")
def test_jittered_search_is_the_same_through_either_pass(monkeypatch):
    """One jittered bound over a ball with the compiled cell passes and once with the numpy
    references (``_compiled.FORCED``): the same value and cells."""
    from pcbfopt import _compiled
    from pcbfopt.pcbf.jitter_ball import resampling_bound

    rng = np.random.default_rng(18)
    sc = scenario(2, N=60, N0=30, fresh=0.1)
    z, pred = _adversarial(rng, sc, 60, 1.2)
    c = pred.a[int(np.argmax(z.logw))]
    out = []
    for forced in (True, False):
        monkeypatch.setitem(_compiled.FORCED, "cells", forced)
        jb = resampling_bound(z, pred, sc, (c, 0.15), 0.01, max_cells=200)
        out.append((jb.value, jb.cells, jb.can_trigger))
    assert out[0][2] and out[0][1:] == out[1][1:]
    assert out[0][0] == pytest.approx(out[1][0], rel=1e-9)


@pytest.mark.parametrize("U", [0.0, 1.0 - 1e-16, 0.5])
def test_systematic_counts_inside_the_boxes(U):
    from pcbfopt.pcbf.lemma2 import systematic_count_bounds

    class _Fixed(np.random.Generator):
        pass

    for w in (np.full(10, 0.1), np.random.default_rng(16).dirichlet(np.ones(10))):
        M = 7
        cw = np.cumsum(w)
        cw /= cw[-1]
        u = (U + np.arange(M)) / M
        anc = np.minimum(np.searchsorted(cw, u, side="right"), len(w) - 1)
        c = np.bincount(anc, minlength=len(w))
        lo, hi = systematic_count_bounds(w, M)
        assert np.all(lo <= c) and np.all(c <= hi)


@pytest.mark.parametrize("fresh", [0.1, 0.025])  # 0.025 × 200 = 5; 0.0125 × 200 = 2.5
def test_fresh_count_is_the_observers(fresh):
    sc = scenario(N=200, fresh=fresh)
    assert jitter_point._fresh_count(sc, 200) == int(round(fresh * 200))
    sc = scenario(N=200, fresh=0.0125)  # 2.5: Python rounds half to even
    assert jitter_point._fresh_count(sc, 200) == 2


# --------------------------------------------------------------------------- whole bound
def _adversarial(rng, sc, N, heavy, spread=0.05, clones=0, far=False):
    """``far``: every particle far from θ* (the fresh draws then decide b(z'))."""
    n = sc.n
    x, r, t = sc.domain.sample(rng, N)
    if far:
        x = -0.5 * sc.task.x + 0.3 * rng.standard_normal((N, n))
    near = (rng.random(N) < 0.5) & (not far)
    x[near] = sc.task.x + 0.7 * rng.standard_normal((near.sum(), n))
    r[near] = np.clip(sc.task.r + 0.3 * rng.standard_normal(near.sum()), sc.domain.r_min,
                      sc.domain.r_max)
    if clones:
        src = rng.integers(0, N, size=clones)
        x[:clones], r[:clones], t[:clones] = x[src], r[src], t[src]
    xhat = spread * rng.standard_normal((N, n))
    P = np.broadcast_to(0.002 * np.eye(n), (N, n, n)).copy()
    lw = heavy * rng.standard_normal(N)
    z = po.Belief(x, r, t, xhat, P, lw)
    return z, po.predict(z, sc, rng)


def _clopper_pearson_upper(k, n, conf=0.99):
    return 1.0 if k == n else float(beta_dist.ppf(conf, k + 1, n - k))


@pytest.mark.parametrize("case", [
    dict(n=2, N=200, heavy=2.5, fresh=0.1),  # N_eff ≈ 10
    dict(n=2, N=40, heavy=0.6, fresh=0.0, N0=39),  # N_eff just below N0
    dict(n=2, N=30, heavy=4.0, fresh=0.1, clones=10),  # a few heavy particles, clones
    dict(n=3, N=100, heavy=2.0, fresh=0.1),
    dict(n=2, N=8, heavy=1.0, fresh=0.25, N0=8),  # small N
    dict(n=2, N=60, heavy=2.0, fresh=0.1, resampling="paper"),
    dict(n=2, N=60, heavy=2.0, fresh=0.1, kind="paper"),
    dict(n=2, N=60, heavy=2.0, fresh=0.1, kind="joint", jitter=1.0),
    dict(n=2, N=200, heavy=2.0, fresh=0.5, far=True),  # the fresh draws decide b(z')
    dict(n=2, N=200, heavy=2.0, fresh=0.0, far=True, jitter=0.3),  # tiny mean: Markov's regime
    dict(n=2, N=400, heavy=0.3, fresh=0.05, N0=399),  # many copies: the deviation matters
])
def test_whole_bound_against_the_observer(case):
    case = dict(case)
    n, N, heavy = case.pop("n"), case.pop("N"), case.pop("heavy")
    clones, kind, far = case.pop("clones", 0), case.pop("kind", None), case.pop("far", False)
    sc = scenario(n, N=N, **case)
    if kind is not None:
        sc = sc.with_(privacy={"bound": kind})
    rng = np.random.default_rng(17)
    z, pred = _adversarial(rng, sc, N, heavy, clones=clones, far=far)
    y = pred.a[int(np.argmax(z.logw))] + 0.02
    zs = po.update(z, pred, y, sc)
    assert F.effective_sample_size(zs) <= sc.observer.N0
    delta = 0.01
    rb = J.resampling_bound_at(z, zs.w, sc, delta)
    ball = J.resampling_bound(z, pred, sc, (y, 0.0), delta)
    assert ball.value <= rb.value + 1e-9  # the cell boxes contain the point's
    runs = 1500
    b = np.array([po.barrier(F.resample(zs, sc, rng, y=y), sc) for _ in range(runs)])
    fails = int(np.sum(b < rb.value))
    assert _clopper_pearson_upper(fails, runs) <= 0.05 or fails / runs <= delta, (fails, rb)
    assert fails / runs <= delta


def test_ball_value_below_every_points_value():
    """The ball's value (cells, boxes) ≤ the pointwise value at every triggering y of it."""
    sc = scenario(2, N=60, N0=30, fresh=0.1)
    rng = np.random.default_rng(18)
    z, pred = _adversarial(rng, sc, 60, 1.2)
    c, R = pred.a[int(np.argmax(z.logw))], 0.15
    ball = J.resampling_bound(z, pred, sc, (c, R), 0.01)
    g = rng.standard_normal((150, 2))
    Y = c + g / np.linalg.norm(g, axis=1)[:, None] * R * np.sqrt(rng.random((150, 1)))
    trig = 0
    for y in Y:
        zs = po.update(z, pred, y, sc)
        if F.effective_sample_size(zs) <= sc.observer.N0:
            trig += 1
            assert ball.value <= J.resampling_bound_at(z, zs.w, sc, 0.01).value + 1e-9
    assert trig > 0 and ball.can_trigger


def test_trigger_decided_on_the_cells_not_at_the_centre():
    """A ball whose centre does not trigger but whose edge does: the bound must see the
    triggering part (can_trigger True, a finite value)."""
    sc = scenario(2, N=40, N0=10, fresh=0.1)
    rng = np.random.default_rng(19)
    for _ in range(60):
        z, pred = _adversarial(rng, sc, 40, 0.2, spread=0.01)
        c = np.zeros(2)
        if F.effective_sample_size(po.update(z, pred, c, sc)) <= 10:
            continue
        R = 0.3
        g = rng.standard_normal((400, 2))
        Y = c + g / np.linalg.norm(g, axis=1)[:, None] * R
        hit = [y for y in Y if F.effective_sample_size(po.update(z, pred, y, sc)) <= 10]
        if hit:
            ball = J.resampling_bound(z, pred, sc, (c, R), 0.01, max_cells=1)
            assert ball.can_trigger and math.isfinite(ball.value)
            return
    pytest.skip("no crossing case found")


def test_no_overflow_warning_on_wide_cells():
    """Σ w² over a wide cell: the weight bracket's upper end capped at 1 (no exp overflow)."""
    from pcbfopt.pcbf.tight import delta_r_over_ball

    sc = scenario(2, N=40, N0=20, jitter=0.0)
    rng = np.random.default_rng(20)
    z, pred = _adversarial(rng, sc, 40, 3.0, spread=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        delta_r_over_ball(z, pred, sc, np.zeros(2), 8.0, max_cells=50)
        J.resampling_bound(z, pred, sc, (np.zeros(2), 8.0), 0.01, max_cells=50)


def test_bad_input():
    sc = scenario()
    rng = np.random.default_rng(21)
    z, pred = _adversarial(rng, sc, 200, 1.0)
    with pytest.raises(po.ParameterError, match="delta"):
        J.resampling_bound(z, pred, sc, (np.zeros(2), 0.1), 1.5)
    with pytest.raises(po.ParameterError, match="ball"):
        J.resampling_bound(z, pred, sc, np.zeros(2), 0.01)
    with pytest.raises(po.ParameterError, match="radius"):
        J.resampling_bound(z, pred, sc, (np.zeros(2), -1.0), 0.01)
    with pytest.raises(po.ParameterError, match="resampling_bound"):
        J.resampling_bound_kind(sc.with_(privacy={"resampling_bound": "lemma2"}))
    with pytest.raises(po.ParameterError, match="resampling_bound"):
        sc.with_(privacy={"resampling_bound": "magic"})


def test_setting_labels():
    assert J.resampling_bound_kind(scenario()) == "jitter"
    assert J.resampling_bound_kind(scenario(jitter=0.0)) == "systematic"
    assert J.resampling_bound_kind(scenario(jitter=0.0, resampling="paper")) == "lemma2"
    sc = scenario(jitter=0.0).with_(privacy={"resampling_bound": "jitter"})
    assert J.resampling_bound_kind(sc) == "jitter"


@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
@pytest.mark.parametrize("fresh", [0.0, 0.2])
def test_assembly_written_out(kind, fresh):
    """The bound from its parts, written out here: the paper scheme's deterministic copies
    c_a (the observer's ``paper_copies``, truncated to N − round(fresh N)), N_f = N − Σ c,
    M = Σ c f̃ + N_f E_π f, V = Σ c f̃₂ + N_f E_π f², t = min(Bennett's (V h(t/V) = ℓ, by
    brentq), Markov's M(e^ℓ − 1)), value =
    C_f − log((M + t)/N) (the best f for "sound", Γ for "joint", the sum over x, r, t with
    δ/3 each for "paper"). Systematic: the value is at most the one of the counts at any U."""
    from pcbfopt.leakage.bounds import bounds_from_log_S
    from pcbfopt.pcbf.lemma2 import E_pi_gamma

    sc = scenario(2, N=80, N0=40, fresh=fresh, resampling="paper").with_(
        privacy={"bound": kind})
    rng = np.random.default_rng(22)
    z, pred = _adversarial(rng, sc, 80, 1.5)
    y = pred.a[int(np.argmax(z.logw))]
    zs = po.update(z, pred, y, sc)
    assert F.effective_sample_size(zs) <= 40
    N = 80
    idx, counts = F.paper_copies(zs.w, N)
    keep = N - int(round(fresh * N))
    c = np.zeros(N)
    left = keep
    for i, k in zip(idx, counts, strict=True):
        c[i] += min(k, left)
        left -= min(k, left)
    Nf = N - c.sum()
    kb = J.kernel_bounds(z.x, z.r, z.t, sc)
    C = bounds_from_log_S({"x": 0.0, "r": 0.0, "t": 0.0, "joint": 0.0}, 2, sc.observer.sigma_x)
    delta = 0.01

    def U(row, nu, ell):
        M = c @ kb.f1[row] + Nf * E_pi_gamma(nu, sc)
        V = c @ kb.f2[row] + Nf * J.E_pi_square(nu, sc)
        t = min(_bennett_brentq(V, ell), M * (math.exp(ell) - 1.0))  # Bennett or Markov
        return min((M + t) / N, 1.0)

    rows = {"x": 0, "r": 1, "t": 2, "joint": 3}
    if kind == "paper":
        want = C["paper"] - sum(math.log(U(rows[nu], nu, math.log(3 / delta)))
                                for nu in ("x", "r", "t"))
    elif kind == "joint":
        want = C["joint"] - math.log(U(3, "joint", math.log(1 / delta)))
    else:
        want = max(C[nu] - math.log(U(rows[nu], nu, math.log(1 / delta))) for nu in rows)
    got = J.resampling_bound_at(z, zs.w, sc, delta).value
    assert got <= want + 1e-9 and got == pytest.approx(want, rel=1e-7, abs=1e-7)

    # systematic: the boxes hold every U's counts, so the value is ≤ each U's own value
    ss = sc.with_(observer={"resampling": "systematic"})
    got_s = J.resampling_bound_at(z, zs.w, ss, delta).value
    M_k = N - int(round(fresh * N))
    cw = np.cumsum(zs.w)
    cw /= cw[-1]
    for Uo in np.linspace(0.0, 1.0, 41)[:-1]:
        anc = np.minimum(np.searchsorted(cw, (Uo + np.arange(M_k)) / M_k, side="right"), N - 1)
        c = np.bincount(anc, minlength=N).astype(float)
        Nf = N - M_k
        if kind == "joint":
            own = C["joint"] - math.log(U(3, "joint", math.log(1 / delta)))
        elif kind == "sound":
            own = max(C[nu] - math.log(U(rows[nu], nu, math.log(1 / delta))) for nu in rows)
        else:
            own = C["paper"] - sum(math.log(U(rows[nu], nu, math.log(3 / delta)))
                                   for nu in ("x", "r", "t"))
        assert got_s <= own + 1e-9


def test_certify_resampled_against_the_observer():
    """One step's certificate after the resampling: the frequency of b(z') below it over the
    observer's whole step (y in the noise ball by the scenario's own noise, d uniform)."""
    sc = scenario(2, N=100, N0=50, fresh=0.05)
    rng = np.random.default_rng(24)
    z, pred = _adversarial(rng, sc, 100, 1.5)
    x = pred.a[int(np.argmax(z.logw))] - 0.05
    u = np.zeros(2)
    rc = J.certify_resampled(z, pred, sc, x, 0.0, u)
    assert rc.resampling_bound == "jitter" and rc.lower_bound is not None
    assert rc.lower_bound <= rc.sharp.lower_bound
    runs, fails = 600, 0
    for _ in range(runs):
        d = sc.dbar * rng.standard_normal(2)
        d *= min(1.0, sc.dbar / max(np.linalg.norm(d), 1e-300)) * rng.random() ** 0.5
        y = x + sc.dt * (u + d) + rng.multivariate_normal(np.zeros(2), sc.Delta)
        zs = po.update(z, pred, y, sc)
        fails += po.barrier(F.resample(zs, sc, rng, y=y), sc) < rc.lower_bound
    assert fails / runs <= rc.delta_f
    none = J.certify_resampled(z, pred, sc.with_(privacy={"resampling_bound": "none"}), x, 0.0,
                               u)
    assert none.lower_bound is None and "none" in none.reason
