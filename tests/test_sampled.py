"""The sampled certificate (method.md §6.4 "sampled"): pcbf.sampled and program.sampled.

Independent references:
- Clopper–Pearson against scipy's exact binomial tail (and the montecarlo module's interval);
- the draws against the law written out here: mean x + Δt u, covariance Δ + Δt² d̄²/(n+2) I,
  ‖d‖ⁿ/d̄ⁿ uniform; the worst disturbance against a finite-difference gradient of b♯;
- b(z'_i) against a direct call of update + resample with the draw's own seed (and against
  b♯ bit for bit where the resampling does not trigger);
- verify_step's statement against 5000 fresh steps of the observer (observer.filter.step) with
  y drawn here (d by rejection sampling, not by the module's polar draw);
- solve_sampled: its rows recomputed from direct update + resample and finite differences, the
  rows satisfied, a verified u checked by an independent Monte Carlo, bounded rounds, margins.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import beta as beta_dist
from scipy.stats import binom, kstest

import pcbfopt as po
from pcbfopt import _compiled
from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.experiments.montecarlo import clopper_pearson
from pcbfopt.leakage.bounds import barrier
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import effective_sample_size, predict, resample, step, update
from pcbfopt.pcbf.sampled import (
    Verification,
    clopper_pearson_lower,
    draw_steps,
    sampled_level,
    sampled_rows,
    verify_step,
)
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.program.builder import program_from_data, step_data
from pcbfopt.program.sampled import first_look, raised_margin, solve_sampled
from pcbfopt.scenario import Scenario

HYP = settings(max_examples=60, deadline=None, derandomize=True)


# --------------------------------------------------------------------------- fixtures
def _scenario(n: int = 2, N: int = 200, **observer) -> Scenario:
    ob = {"N": N, "N0": N // 2, "resampling": "systematic", "jitter": 0.1, "fresh": 0.02}
    ob.update(observer)
    data: dict = {"observer": ob}
    if n == 3:
        data["domain"] = {"n": 3}
        data["agent"] = {"x0": [-4.0, -3.0, -1.0]}
        data["task"] = {"goal": [6.0, 4.0, 1.0]}
    return Scenario.from_dict(data)


def _run(sc: Scenario, steps: int = 25, seed: int = 0):
    """A belief after ``steps`` observer steps along the reference: (z, pred, x, t, u_t)."""
    rng = np.random.default_rng(seed)
    x = np.array(sc.agent.x0, dtype=float)
    z = Belief.initial(sc, x, rng)
    t = 0.0
    sd = np.sqrt(np.diag(sc.observer.Delta))
    for _ in range(steps):
        xn = sc.reference(t + sc.dt)
        z = step(z, xn + sd * rng.standard_normal(sc.n), sc, rng)
        x, t = xn, t + sc.dt
    pred = predict(z, sc, rng)
    ut = (sc.reference(t + sc.dt) - x) / sc.dt
    return z, pred, x, t, ut


@pytest.fixture(scope="module")
def robust():
    sc = _scenario()
    return (sc, *_run(sc))


def _ball(rng: np.random.Generator, K: int, n: int, r: float) -> np.ndarray:
    """Uniform in the ball of radius r by rejection from the cube (independent of the module)."""
    out = np.empty((0, n))
    while out.shape[0] < K:
        c = rng.uniform(-1.0, 1.0, (4 * K, n))
        out = np.vstack([out, c[np.einsum("ij,ij->i", c, c) <= 1.0]])
    return r * out[:K]


def _mc_frequency(sc, z, x, u, level, n_steps, seed):
    """Fresh observer steps (filter.step, its own predict) at u: #{b(z') ≥ level}, n_steps."""
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(sc.observer.Delta)
    d = _ball(rng, n_steps, sc.n, sc.dbar)
    xi = rng.standard_normal((n_steps, sc.n)) @ chol.T
    Y = x + sc.dt * (u + d) + xi
    c = sum(barrier(step(z, y, sc, rng), sc) >= level for y in Y)
    return int(c), n_steps


def _fd_grad(z, pred, sc, y, h=1e-6):
    g = np.empty(sc.n)
    for k in range(sc.n):
        e = np.zeros(sc.n)
        e[k] = h
        g[k] = (barrier_sharp(z, pred, y + e, sc) - barrier_sharp(z, pred, y - e, sc)) / (2 * h)
    return g


# --------------------------------------------------------------------------- Clopper–Pearson
@HYP
@given(n=st.integers(1, 3000), frac=st.floats(0.0, 1.0), conf=st.floats(0.5, 0.9999))
def test_clopper_pearson_lower_is_the_exact_binomial_tail(n, frac, conf):
    k = int(round(frac * n))
    p_lo = clopper_pearson_lower(k, n, conf)
    assert p_lo == clopper_pearson(k, n, conf, "lower")[0]
    if k == 0:
        assert p_lo == 0.0
        return
    # P[Bin(n, p_lo) >= k] = 1 - conf: the one-sided tail holds all of 1 - conf
    assert binom.sf(k - 1, n, p_lo) == pytest.approx(1.0 - conf, rel=1e-6, abs=1e-12)
    # and it is the smallest such p: just below p_lo the tail is below 1 - conf
    assert binom.sf(k - 1, n, p_lo * (1 - 1e-7)) < 1.0 - conf


def test_clopper_pearson_lower_covers_at_the_claimed_level():
    # exact coverage P_p[p_lo(C) <= p] by summing the binomial pmf, on a grid of p
    n, conf = 60, 0.9
    lows = np.array([clopper_pearson_lower(k, n, conf) for k in range(n + 1)])
    cover = [binom.pmf(np.arange(n + 1), n, p)[lows <= p].sum() for p in np.linspace(0, 1, 401)]
    assert min(cover) >= conf - 1e-12
    # one-sided and exact: just below a jump of p_lo the coverage comes down to ~conf
    assert min(cover) < conf + 0.05


def test_clopper_pearson_bad_input():
    for args, field in (((3, 0, 0.9), "n"), ((5, 4, 0.9), "k"), ((1, 4, 1.0), "confidence"),
                        ((1.5, 4, 0.9), "k"), ((True, 4, 0.9), "k")):
        with pytest.raises(ParameterError) as e:
            clopper_pearson_lower(*args)
        assert e.value.field == field


# --------------------------------------------------------------------------- the law of the draws
@pytest.mark.parametrize("n", [2, 3])
def test_draws_follow_the_stated_law(n):
    sc = _scenario(n, N=40, N0=1).with_(agent={"dbar": 1.0})
    z, pred, x, t, ut = _run(sc, steps=1)
    K = 12000
    dr = draw_steps(z, pred, sc, x, t, ut, K, np.random.default_rng(1))
    dt, dbar, D = sc.dt, sc.dbar, sc.observer.Delta
    cov_d = dbar**2 / (n + 2) * np.eye(n)  # uniform in the ball of radius d̄
    cov = D + dt**2 * cov_d
    se = np.sqrt(np.diag(cov) / K)
    assert np.all(np.abs(dr.y.mean(0) - (x + dt * ut)) < 4.5 * se)
    C = np.cov(dr.y.T)
    assert np.allclose(C, cov, rtol=0.06, atol=0.06 * cov[0, 0])
    assert np.allclose(np.cov(dr.xi.T), D, rtol=0.06, atol=0.06 * D[0, 0])
    r = np.linalg.norm(dr.d, axis=1)
    assert r.max() <= dbar * (1 + 1e-12)
    assert kstest((r / dbar) ** n, "uniform").pvalue > 1e-3
    assert np.allclose(dr.y, x + dt * (ut + dr.d) + dr.xi, atol=1e-12)


def test_no_disturbance_and_worst_disturbance(robust):
    sc, z, pred, x, t, ut = robust
    dr = draw_steps(z, pred, sc, x, t, ut, 50, np.random.default_rng(2), "none")
    assert np.all(dr.d == 0)
    dw = draw_steps(z, pred, sc, x, t, ut, 12, np.random.default_rng(3), "worst")
    assert np.allclose(np.linalg.norm(dw.d, axis=1), sc.dbar, rtol=1e-12)
    for i in range(12):
        g = _fd_grad(z, pred, sc, dw.y[i] - sc.dt * dw.d[i])  # at the drawn y⁰ = y − Δt d
        cos = float(dw.d[i] @ g) / (np.linalg.norm(g) * sc.dbar)
        assert cos < -0.9999
    # the worst law is worse than no disturbance on the same ξ (same seed, same first draws)
    d0 = draw_steps(z, pred, sc, x, t, ut, 12, np.random.default_rng(3), "none")
    assert np.allclose(d0.xi, dw.xi)
    assert np.all(dw.b_sharp <= d0.b_sharp + 1e-12)


# --------------------------------------------------------------------------- b(z'_i)
NUMBA = kernels("sampled") is not None
_NO_NUMBA = pytest.mark.skipif(not NUMBA, reason="numba not available or PCBFOPT_NO_NUMBA set")
ENGINES = [pytest.param("numba", marks=_NO_NUMBA), "numpy", "observer"]


@pytest.mark.parametrize("engine", ENGINES)
def test_without_resampling_b_next_is_b_sharp_exactly(engine, monkeypatch):
    sc = _scenario(N=150, N0=1, jitter=0.0, fresh=0.0)
    z, pred, x, t, ut = _run(sc, steps=10)
    dr = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(4), engine=engine)
    assert not dr.resampled.any()
    np.testing.assert_array_equal(dr.b_next, dr.b_sharp)  # z' = z♯: the same number, no copy
    monkeypatch.setitem(_compiled.FORCED, "sampled", False)  # b♯'s numpy path
    want = barrier_sharp(z, pred, dr.y, sc)
    if engine == "numba":  # its own arithmetic (products of exponentials, not log-sum-exp)
        np.testing.assert_allclose(dr.b_sharp, want, rtol=0, atol=1e-10)
    else:
        np.testing.assert_array_equal(dr.b_sharp, want)
    for i in range(0, 300, 37):  # the observer's own update, not the sharp formula
        assert dr.b_next[i] == pytest.approx(barrier(update(z, pred, dr.y[i], sc), sc), abs=1e-9)


def _direct(z, pred, sc, y, seed):
    """The observer's own step on one draw: update, then resample with the draw's generator."""
    zs = update(z, pred, y, sc)
    return zs, resample(zs, sc, np.random.default_rng(int(seed)), y=y)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("scheme", [
    {"resampling": "systematic", "jitter": 0.1, "fresh": 0.05},
    {"resampling": "systematic", "jitter": 0.0, "fresh": 0.0},
    {"resampling": "paper", "jitter": 0.0, "fresh": 0.0},
    {"resampling": "paper", "jitter": 0.2, "fresh": 0.1},
])
def test_resampled_draws_equal_a_direct_update_and_resample(scheme, engine):
    sc = _scenario(N=200, **scheme)
    z, pred, x, t, ut = _run(sc, steps=8)  # before the paper scheme freezes (N_eff all equal)
    pilot = draw_steps(z, pred, sc, x, t, ut, 60, np.random.default_rng(5), engine="observer")
    neff = [effective_sample_size(update(z, pred, y, sc)) for y in pilot.y]
    # 200: every draw triggers; the median N_eff: some do, some do not
    for N0 in (200, int(np.median(neff))):
        scN = sc.with_(observer={"N0": N0})
        dr = draw_steps(z, pred, scN, x, t, ut, 60, np.random.default_rng(5), engine=engine)
        for i in range(60):
            zs, z1 = _direct(z, pred, scN, dr.y[i], dr.seeds[i])
            assert dr.resampled[i] == (z1 is not zs)
            if dr.resampled[i] and engine == "observer":  # the same z', bit for bit
                assert dr.b_next[i] == barrier(z1, scN)
            else:  # the same random numbers, pcbfopt's arithmetic without whole beliefs
                assert dr.b_next[i] == pytest.approx(barrier(z1, scN), rel=0, abs=1e-10)
        if N0 == 200:
            assert dr.resampled.all()
            assert np.abs(dr.loss).max() > 1e-3  # the resampling does change the barrier
        else:
            assert 0 < dr.resampled.sum() < 60, dr.resampled.sum()
    again = draw_steps(z, pred, scN, x, t, ut, 60, np.random.default_rng(5), engine=engine)
    np.testing.assert_array_equal(again.b_next, dr.b_next)
    np.testing.assert_array_equal(again.y, dr.y)


def _dead_and_clones(sc, z, rng):
    """z with a quarter of the particles dead (w = 0) and a quarter clones of others."""
    N = z.N
    idx = rng.permutation(N)
    dead, src, dst = idx[: N // 4], idx[N // 4 : N // 2], idx[N // 2 : 3 * N // 4]
    x, r, t, xh, P, lw = (a.copy() for a in (z.x, z.r, z.t, z.xhat, z.P, z.logw))
    for a in (x, r, t, xh, P, lw):
        a[dst] = a[src]
    lw[dead] = -np.inf
    return Belief.trusted(x, r, t, xh, P, lw)


@_NO_NUMBA
@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), steps=st.integers(0, 10), frac=st.floats(0.05, 1.0),
       resampling=st.sampled_from(["paper", "systematic"]), jitter=st.sampled_from([0.0, 0.15]),
       fresh=st.sampled_from([0.0, 0.05]), kind=st.sampled_from(["sound", "joint", "paper"]),
       odd=st.booleans(), n=st.sampled_from([2, 3]))
def test_numba_and_numpy_paths_agree(seed, steps, frac, resampling, jitter, fresh, kind, odd, n):
    """The compiled kernels against their numpy reference on the same draws (same seed, same
    random numbers): b♯, b(z'), the trigger and ∇b♯ to 1e-10, on random beliefs with dead
    particles and clones, resampling triggered or not, jitter and fresh particles on or off."""
    sc = _scenario(n=n, N=80, resampling=resampling, jitter=jitter, fresh=fresh)
    z, pred, x, t, ut = _run(sc, steps=steps, seed=seed)
    if odd:
        z = _dead_and_clones(sc, z, np.random.default_rng(seed))
        pred = predict(z, sc, np.random.default_rng(seed))
    sc = sc.with_(observer={"N0": max(1, int(frac * 80))})
    out = [draw_steps(z, pred, sc, x, t, ut, 30, np.random.default_rng(seed + 1), gradient=True,
                      kind=kind, engine=e) for e in ("numba", "numpy")]
    a, b = out
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.resampled, b.resampled)
    np.testing.assert_allclose(a.b_sharp, b.b_sharp, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.b_next, b.b_next, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.grad, b.grad, rtol=1e-9, atol=1e-10)


def test_kernels_far_from_the_goal_do_not_underflow():
    """log S below e^−700 (every particle's kernel underflows alone): the kernels' sums fall
    back to log-sum-exp and still agree with the observer's own step (σ_x tiny)."""
    sc = _scenario(N=60, N0=60, jitter=0.1, fresh=0.1).with_(observer={"sigma_x": 0.004})
    z, pred, x, t, ut = _run(sc, steps=3)
    for engine in ("numba", "numpy") if NUMBA else ("numpy",):
        dr = draw_steps(z, pred, sc, x, t, ut, 8, np.random.default_rng(21), engine=engine)
        assert dr.resampled.all() and np.all(dr.b_next > 700) and np.all(dr.b_sharp > 700)
        for i in range(8):
            _, z1 = _direct(z, pred, sc, dr.y[i], dr.seeds[i])
            assert dr.b_next[i] == pytest.approx(barrier(z1, sc), rel=1e-12)
            assert dr.b_sharp[i] == pytest.approx(barrier_sharp(z, pred, dr.y[i], sc), rel=1e-12)


def test_draw_generator_is_default_rng_and_the_engine_is_checked(robust):
    sc, z, pred, x, t, ut = robust
    a, b = po.pcbf.sampled.draw_generator(123), np.random.default_rng(123)
    np.testing.assert_array_equal(a.standard_normal(5), b.standard_normal(5))
    with pytest.raises(ParameterError) as e:
        draw_steps(z, pred, sc, x, t, ut, 3, np.random.default_rng(0), engine="fortran")
    assert e.value.field == "engine"


# --------------------------------------------------------------------------- verify_step
def test_verify_step_statement_against_fresh_observer_steps(robust):
    sc, z, pred, x, t, ut = robust
    # a level at which the event is uncertain (p ≈ 0.85), so the comparison has teeth
    pilot = draw_steps(z, pred, sc, x, t, ut, 400, np.random.default_rng(6))
    level = float(np.quantile(pilot.b_next, 0.15))
    v = verify_step(z, pred, sc, x=x, t=t, u=ut, rng=np.random.default_rng(7), M=500,
                    level=level)
    c, m = _mc_frequency(sc, z, x, ut, level, 5000, seed=8)
    freq = c / m
    hi = beta_dist.ppf(0.999, c + 1, m - c)  # one-sided upper bound on the true p
    lo = beta_dist.ppf(0.001, c, m - c + 1)
    assert v.p_lo <= hi
    assert lo - 0.06 < v.p_hat < hi + 0.06  # two binomial estimates of the same p
    # the robust observer's check may bound draws: p_lo loses their tail η
    assert v.bound_tail == po.pcbf.sampled.BOUND_TAIL
    assert v.p_lo == clopper_pearson_lower(500 - v.failures, 500, 0.99) - v.bound_tail
    assert 0.05 < 1 - freq < 0.3
    df = 1 - (1 - sc.privacy.delta1) * (1 - sc.privacy.delta2)
    assert v.delta_f == pytest.approx(df)
    assert v.verified == (v.p_lo >= 1 - df) and not v.verified
    assert (v.draws, v.rounds, v.level, v.disturbance) == (500, 1, level, "uniform")


def test_verify_step_default_level_and_verdict(robust):
    sc, z, pred, x, t, ut = robust
    assert sampled_level(z, sc) == pytest.approx(sc.privacy.alpha * barrier(z, sc))
    scb = sc.with_(privacy={"beta": 0.7, "budget": "beta"})
    assert sampled_level(z, scb) == pytest.approx(barrier(z, sc) - 0.7)
    v = verify_step(z, pred, sc, x=x, t=t, u=ut, rng=np.random.default_rng(9))
    assert v.level == pytest.approx(sc.privacy.alpha * barrier(z, sc))
    assert isinstance(v, po.Verification) and po.verify_step is verify_step
    # an unreachable level: nothing verifies, and every draw fails
    bad = verify_step(z, pred, sc, x=x, t=t, u=ut, rng=np.random.default_rng(9), M=100,
                      level=barrier(z, sc) + 50.0)
    assert (bad.failures, bad.p_hat, bad.p_lo, bad.verified) == (100, 0.0, 0.0, False)
    # verified is decided on p_lo, not on p̂: 100 of 100 successes are not enough at 0.99
    # (p_lo = 0.01^(1/100) = 0.955 < 1 − δ_f), 500 of 500 are (0.01^(1/500) = 0.9908)
    easy = barrier(z, sc) - 50.0
    v100 = verify_step(z, pred, sc, x=x, t=t, u=ut, rng=np.random.default_rng(9), M=100,
                       level=easy)
    assert (v100.p_hat, v100.verified) == (1.0, False)
    assert v100.p_lo == pytest.approx(0.01 ** (1 / 100) - v100.bound_tail, rel=1e-12)
    v500 = verify_step(z, pred, sc, x=x, t=t, u=ut, rng=np.random.default_rng(9), M=500,
                       level=easy)
    assert (v500.p_hat, v500.verified) == (1.0, True)
    assert v500.p_lo == pytest.approx(0.01 ** (1 / 500) - v500.bound_tail, rel=1e-12)
    # an easy level: the robust observer's triggered draws are decided by their bound
    assert v500.bounded > 0 and v500.bound_tail == po.pcbf.sampled.BOUND_TAIL
    assert set(v.to_dict()) >= {"verified", "p_hat", "p_lo", "draws", "failures", "rounds",
                                "margin", "seconds", "level", "confidence", "delta_f"}


def test_verify_step_bad_input(robust):
    sc, z, pred, x, t, ut = robust
    rng = np.random.default_rng(0)
    base = dict(x=x, t=t, u=ut, rng=rng)
    for change, field in (({"M": 0}, "M"), ({"rng": 3}, "rng"), ({"u": [1.0]}, "u"),
                          ({"confidence": 1.0}, "confidence"), ({"level": np.nan}, "level"),
                          ({"disturbance": "gust"}, "disturbance"), ({"t": -1.0}, "t"),
                          ({"x": [np.inf, 0.0]}, "x")):
        with pytest.raises(ParameterError) as e:
            verify_step(z, pred, sc, **{**base, **change})
        assert e.value.field == field, change
    with pytest.raises(ParameterError) as e:
        draw_steps(z, pred, sc, x, t, ut, 0, rng)
    assert e.value.field == "K"


# --------------------------------------------------------------------------- bounded check draws
ENGINES_HERE = ("numba", "numpy") if NUMBA else ("numpy",)


@pytest.mark.parametrize("engine", ENGINES_HERE)
def test_bounded_draws_are_the_whole_draws_below_their_bound(robust, engine):
    """With a level, the same draws (same ξ, d, seeds); a bounded draw's b_next is its jittered
    bound at its own counts, and the whole draw's b(z') (its jitter really drawn) is above it;
    every other draw is the whole draw itself."""
    sc, z, pred, x, t, ut = robust
    whole = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(3), engine=engine)
    every = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(3), engine=engine,
                       level=-1e300, bound_tail=1e-6)  # every triggered draw bounded
    assert np.array_equal(every.bounded, every.resampled) and every.resampled.any()
    level = float(np.median(every.b_next[every.bounded]))
    bd = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(3), engine=engine,
                    level=level, bound_tail=1e-6)
    np.testing.assert_array_equal(bd.seeds, whole.seeds)
    np.testing.assert_array_equal(bd.y, whole.y)
    assert bd.tail == 1e-6 and whole.tail == 0.0 and not whole.bounded.any()
    b = bd.bounded
    assert 20 < b.sum() < bd.resampled.sum()  # some triggered draws bounded, not all
    assert not (b & ~bd.resampled).any()
    assert np.all(bd.b_next[b] >= level)
    assert np.all(whole.b_next[b] >= bd.b_next[b])  # each fails with probability ≤ 1e-6
    np.testing.assert_array_equal(bd.b_next[~b], whole.b_next[~b])
    # the bound leaves room: not the whole draw's value by another name
    assert np.median(whole.b_next[b] - bd.b_next[b]) > 0.05


def test_bounded_draws_engines_agree(robust):
    if not NUMBA:
        pytest.skip("numba not installed")
    sc, z, pred, x, t, ut = robust
    out = [draw_steps(z, pred, sc, x, t, ut, 200, np.random.default_rng(4), engine=e,
                      level=-1e300, bound_tail=0.01) for e in ("numba", "numpy")]
    np.testing.assert_array_equal(out[0].bounded, out[1].bounded)
    assert out[0].bounded.sum() == out[0].resampled.sum() > 0  # every triggered draw
    np.testing.assert_allclose(out[0].b_next, out[1].b_next, rtol=1e-12, atol=1e-12)


def test_bounded_value_holds_with_its_probability_against_the_observer(robust):
    """One y, 1500 seeds: each seed's bounded value B(η) at η = 0.2 (its own U), and the
    observer's own update + resample with that seed (its U and its jitter): the real b(z') is
    below B(η) for at most a fraction η of the seeds. A bound without its deviation term (the
    counts' mean alone) sits near the median and fails here."""
    from pcbfopt.pcbf.sampled import _Cloud, _whole_steps

    sc, z, pred, x, t, ut = robust
    pilot = draw_steps(z, pred, sc, x, t, ut, 50, np.random.default_rng(5))
    y = pilot.y[np.flatnonzero(pilot.resampled)[0]]
    S = 1500
    seeds = np.arange(1, S + 1, dtype=np.int64)
    cl = _Cloud(z, pred, sc, "sound", "numpy")
    _, bnd, res, bounded, _ = _whole_steps(cl, np.repeat(y[None], S, axis=0), seeds, False,
                                           -1e300, 0.2)
    assert res.all() and bounded.all()
    zs = update(z, pred, y, sc)
    real = np.array([barrier(resample(zs, sc, np.random.default_rng(int(s)), y=y), sc)
                     for s in seeds])
    below = int(np.count_nonzero(real < bnd))
    assert below <= binom.ppf(0.999, S, 0.2)
    # and it is a real bound, not −inf: within a few nats of the real values
    assert np.median(real - bnd) < 3.0


def test_bounded_values_against_the_box_bound_at_zero_width(robust):
    """bound_from_sums at a draw's counts equals the box bound of jitter_point (greedy over
    integer boxes) with boxes of width 0 at those counts."""
    from pcbfopt.pcbf.jitter_point import (
        _bound_from_counts,
        _Parts,
        bound_from_sums,
        kernel_bounds,
        kind_kernels,
    )

    sc, z, pred, x, t, ut = robust
    rng = np.random.default_rng(8)
    N = z.N
    for kind in ("sound", "joint", "paper"):
        C = rng.multinomial(N - 4, np.full(N, 1.0 / N), size=3).astype(float)
        F = np.full(3, 4.0)
        jk = kernel_bounds(z.x, z.r, z.t, sc)
        got = bound_from_sums(C @ kind_kernels(jk, kind), F, N, sc, kind, 0.01)
        want, _, _ = _bound_from_counts(_Parts(C, np.zeros_like(C), np.zeros(3), F), jk, N, sc,
                                        kind, 0.01)
        np.testing.assert_allclose(got, want, rtol=1e-12)


def test_bounded_check_takes_the_tail_off_p_lo(robust):
    sc, z, pred, x, t, ut = robust
    level = barrier(z, sc) - 50.0  # every triggered draw is bounded
    kw = dict(x=x, t=t, u=ut, M=400, level=level)
    v = verify_step(z, pred, sc, rng=np.random.default_rng(2), bound_tail=0.003, **kw)
    w = verify_step(z, pred, sc, rng=np.random.default_rng(2), bound_tail=0.0, **kw)
    assert v.bounded > 0 and w.bounded == 0 and w.bound_tail == 0.0
    assert (v.failures, w.failures) == (0, 0)
    assert v.p_lo == pytest.approx(w.p_lo - 0.003, rel=1e-12)
    # without jitter nothing is bounded, and nothing is taken off
    sc0 = sc.with_(observer={"jitter": 0.0})
    v0 = verify_step(z, pred, sc0, rng=np.random.default_rng(2), **kw)
    assert (v0.bounded, v0.bound_tail) == (0, 0.0)
    assert v0.p_lo == clopper_pearson_lower(400, 400, 0.99)
    for bad in (-0.1, 1.0, np.nan):
        with pytest.raises(ParameterError) as e:
            verify_step(z, pred, sc, rng=np.random.default_rng(2), bound_tail=bad, **kw)
        assert e.value.field == "bound_tail"


def test_bounded_rows_are_the_whole_rows_or_more_cautious(robust):
    """sampled_rows with a tail: the same draws and gradients; where a draw is bounded its h is
    the whole draw's less (b(z'_i) − its bound) ≥ 0, every other row the whole row itself."""
    sc, z, pred, x, t, ut = robust
    every = draw_steps(z, pred, sc, x, t, ut, 150, np.random.default_rng(12), level=-1e300,
                       bound_tail=1e-6)
    level = float(np.median(every.b_next[every.bounded]))
    G0, h0, d0 = sampled_rows(z, pred, sc, x, t, ut, np.random.default_rng(12), 150,
                              level=level)
    G1, h1, d1 = sampled_rows(z, pred, sc, x, t, ut, np.random.default_rng(12), 150,
                              level=level, bound_tail=1e-6)
    np.testing.assert_array_equal(G0, G1)
    b = d1.bounded
    assert b.any() and not d0.bounded.any()
    np.testing.assert_array_equal(h1[~b], h0[~b])
    assert np.all(h1[b] <= h0[b])
    np.testing.assert_allclose(h0[b] - h1[b], d0.b_next[b] - d1.b_next[b], rtol=1e-12)


def test_first_look_with_a_tail():
    df, conf_r = 1 - 0.99 * 0.99, 1 - 0.01 / 3
    m1, c2 = first_look(500, conf_r, df, tail=0.002)
    # M₁ successes of M₁ verify once the tail is taken off; one fewer do not
    assert (1 - c2) ** (1 / m1) - 0.002 >= 1 - df > (1 - c2) ** (1 / (m1 - 1)) - 0.002
    assert m1 > first_look(500, conf_r, df)[0]


# --------------------------------------------------------------------------- solve_sampled
def _solve(sc, z, pred, x, t, rng, *, level=None, options=None, **privacy):
    """solve_sampled on the step's data, the scenario's [privacy] options changed by
    ``privacy`` (samples K, verify_draws M, rounds, confidence, disturbance)."""
    if privacy:
        sc = sc.with_(privacy=privacy)
    d = step_data(z, pred, sc, x, t, **{**(options or {}), "privacy": "sampled"})
    return solve_sampled(d, rng, level=level)

def test_sampled_rows_against_direct_steps_and_finite_differences():
    sc = _scenario(N=200, N0=200)  # every draw resamples (systematic, jitter, fresh)
    z, pred, x, t, ut = _run(sc, steps=20)
    level, margin = 1.0, 0.3
    G, h, dr = sampled_rows(z, pred, sc, x, t, ut, np.random.default_rng(10), 15, level=level,
                            margin=margin)
    assert G.shape == (15, 2) and h.shape == (15,)
    for i in range(15):
        zs = update(z, pred, dr.y[i], sc)
        b1 = barrier(resample(zs, sc, np.random.default_rng(int(dr.seeds[i])), y=dr.y[i]), sc)
        g = _fd_grad(z, pred, sc, dr.y[i])
        assert np.allclose(G[i], -sc.dt * g, rtol=1e-4, atol=1e-6)
        assert h[i] == pytest.approx(b1 - sc.dt * float(g @ ut) - margin - level, abs=1e-5)
        # at u_nom the row says b(z'_i) ≥ level + margin
        assert (G[i] @ ut <= h[i]) == (b1 >= level + margin)


def _hard_level(sc, z, pred, x, t, ut):
    """A level that u_t misses on about half of the draws."""
    pilot = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(11))
    return float(np.median(pilot.b_next))


def test_solve_sampled_rows_hold_and_a_verified_u_is_really_private(robust):
    sc, z, pred, x, t, ut = robust
    level = _hard_level(sc, z, pred, x, t, ut)
    sol, v = _solve(sc, z, pred, x, t, np.random.default_rng(12), samples=200,
                    verify_draws=500, level=level)
    assert sol.u is not None and v.verified and 1 <= v.rounds <= 3
    G, h = sol.sampled.G, sol.sampled.h
    assert np.all(G @ sol.u <= h + 1e-6 * (1 + np.abs(h)))
    env = np.linalg.norm(x + sc.dt * sol.u - sc.reference(t + sc.dt))
    assert env <= sc.envelope(t + sc.dt) - sc.dbar * sc.dt + 1e-6
    assert np.linalg.norm(sol.u - ut) > 0.1  # the program had to move off u_t
    c, m = _mc_frequency(sc, z, x, sol.u, level, 3000, seed=13)
    hi = beta_dist.ppf(0.999, c + 1, m - c)
    assert hi >= 1 - v.delta_f, (c, m)
    # each check at 1 − ε/R, split over its two looks (319 draws, then all 500)
    assert v.confidence == pytest.approx(1 - 0.01 / 3 / 2)
    assert (v.looks, v.draws) in ((1, 319), (2, 500))


def test_solve_sampled_raises_the_margin_and_stops_after_R_rounds(robust):
    sc, z, pred, x, t, ut = robust
    level = _hard_level(sc, z, pred, x, t, ut)
    # K = 2 rows barely constrain u: the first check fails and the margin must grow
    seen_growth = False
    for seed in range(6):
        sol, v = _solve(sc, z, pred, x, t, np.random.default_rng(100 + seed), samples=2,
                        rounds=2, level=level)
        assert 1 <= v.rounds <= 2 and len(v.margins) == v.rounds
        assert v.margins[0] == 0.0 and v.margin == v.margins[-1]
        if v.rounds == 2:
            assert v.margins[1] > v.margins[0]
            seen_growth = True
    assert seen_growth


def test_raised_margin_by_hand():
    b = np.array([5.0, 4.0, 0.5, 1.5, 2.0, 3.0])
    level, df = 2.5, 0.02
    s = level - b
    want = 0.1 + max(np.quantile(s, 0.99), np.median([2.0, 1.0, 0.5]))
    assert raised_margin(0.1, b, level, df) == pytest.approx(want)
    assert raised_margin(0.1, b, level, df) > 0.1
    with pytest.raises(ParameterError):
        raised_margin(0.0, np.array([3.0, 4.0]), level, df)


def test_solve_sampled_bad_input(robust):
    sc, z, pred, x, t, ut = robust
    rng = np.random.default_rng(0)
    d = step_data(z, pred, sc, x, t, privacy="sampled")
    # the draws' options are the scenario's, refused there by name
    for kw, field in (({"samples": 0}, "privacy.samples"), ({"rounds": 0}, "privacy.rounds"),
                      ({"verify_draws": 0}, "privacy.verify_draws"),
                      ({"confidence": 0.0}, "privacy.confidence"),
                      ({"disturbance": 1}, "privacy.disturbance")):
        with pytest.raises(ParameterError) as e:
            sc.with_(privacy=kw)
        assert e.value.field == field, kw
    # too few check draws to verify at all: refused before any draw
    with pytest.raises(ParameterError) as e:
        _solve(sc, z, pred, x, t, rng, verify_draws=50)
    assert e.value.field == "privacy.verify_draws"
    # the data of another privacy mode, a bad generator, a level that is not a number
    for args, kw, field in (((step_data(z, pred, sc, x, t, privacy="linearised"), rng), {}, "d"),
                            ((d, 3), {}, "rng"), ((d, rng), {"level": np.nan}, "level")):
        with pytest.raises(ParameterError) as e:
            solve_sampled(*args, **kw)
        assert e.value.field == field, field


def test_verification_is_frozen():
    v = Verification(True, 1.0, 0.99, 500, 0, 1, 0.0, 0.1, 1.0, 0.99, 0.0199, "uniform")
    with pytest.raises(AttributeError):
        v.verified = False  # type: ignore[misc]


def test_solve_sampled_other_laws_families_and_n3(robust):
    sc, z, pred, x, t, ut = robust
    level = _hard_level(sc, z, pred, x, t, ut)
    sol, v = _solve(sc, z, pred, x, t, np.random.default_rng(14), level=level,
                    disturbance="worst")
    assert v.disturbance == "worst" and sol.u is not None
    G, h = sol.sampled.G, sol.sampled.h
    assert np.all(G @ sol.u <= h + 1e-6 * (1 + np.abs(h)))
    # the interpolation family: u on the segment u_t + μ(u_p − u_t), μ ∈ [0, μ_max]
    d = step_data(z, pred, sc, x, t, privacy="sampled", family="interpolation")
    sol, v = _solve(sc, z, pred, x, t, np.random.default_rng(15),
                    options={"family": "interpolation"})
    assert sol.u is not None and -1e-9 <= sol.mu <= d.mu_max + 1e-9
    assert np.allclose(sol.u, d.ut + sol.mu * (d.up - d.ut), atol=1e-6)
    sc3 = _scenario(3)
    z3, pred3, x3, t3, ut3 = _run(sc3)
    sol, v = _solve(sc3, z3, pred3, x3, t3, np.random.default_rng(16), verify_draws=300)
    assert sol.u is not None and sol.u.shape == (3,) and v.draws == 300


def test_builder_hook_for_sampled_rows(robust):
    sc, z, pred, x, t, ut = robust
    d = step_data(z, pred, sc, x, t, privacy="sampled")
    with pytest.raises(ParameterError) as e:
        program_from_data(d)
    assert e.value.field == "rows"
    # Δ_r does not enter the sampled program (the draws resample): no empty constraint
    d = dataclasses.replace(d, Delta_r=None, rows=(np.array([[1.0, 0.0]]), np.array([0.5])))
    assert d.empty_reason() is None
    prog = program_from_data(d)
    assert np.array_equal(prog.G, [[1.0, 0.0]]) and np.array_equal(prog.h, [0.5])


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), steps=st.integers(0, 12), frac=st.floats(0.05, 1.0),
       resampling=st.sampled_from(["paper", "systematic"]))
def test_the_trigger_screen_never_misses_a_resampling(seed, steps, frac, resampling):
    """Whatever the belief and N0, a draw is marked resampled iff resample() triggers on it."""
    sc = _scenario(N=60, resampling=resampling)
    z, pred, x, t, ut = _run(sc, steps=steps, seed=seed)
    sc = sc.with_(observer={"N0": max(1, int(frac * 60))})
    dr = draw_steps(z, pred, sc, x, t, ut, 25, np.random.default_rng(seed + 1))
    for i in range(25):
        zs, z1 = _direct(z, pred, sc, dr.y[i], dr.seeds[i])
        assert dr.resampled[i] == (z1 is not zs)
        assert dr.b_next[i] == pytest.approx(barrier(z1, sc), rel=0, abs=1e-9)


@pytest.fixture(scope="module")
def builtin_edge():
    """The built-in tracking run against the robust observer at t = 6.5 s, where the privacy
    objective's u* lies at the envelope's edge and every draw there resamples."""
    from pcbfopt.experiments.builtin import builtin_step
    from pcbfopt.experiments.simulate import robust_observer

    sc = robust_observer(Scenario.from_dict({}))
    z, pred, x, t, _ = builtin_step(sc, t=6.5)
    return sc, z, pred, x, t


@pytest.mark.slow
def test_privacy_objective_verifies_with_rows_relinearised_at_the_failed_u(builtin_edge):
    sc, z, pred, x, t = builtin_edge
    opts = {"objective": "privacy"}
    private = []
    for seed in range(5):
        # the rows at u_nom alone (the first round, all the privacy objective had): u* is far
        # out and the check fails badly
        sol1, v1 = _solve(sc, z, pred, x, t, np.random.default_rng(seed), rounds=1,
                          options=opts)
        assert sol1.u is not None and not v1.verified and v1.p_hat < 0.5
        # with the cuts at the failed u*: verified in the second round
        sol, v = _solve(sc, z, pred, x, t, np.random.default_rng(seed), options=opts)
        assert v.verified and v.rounds == 2, (seed, v)
        rows = sol.sampled
        assert len(rows.points) == 2 and np.allclose(rows.points[1], sol1.u)  # the cut
        assert np.all(rows.G @ sol.u <= rows.h + 1e-6 * (1 + np.abs(rows.h)))
        if rows.objective == "privacy":  # else the cuts left no u and the round tracked
            assert rows.G.shape[0] == 400
            private.append((sol, v))
    assert len(private) >= 3
    sol, v = private[0]
    # the verified u against fresh steps of the observer itself (filter.step, its own predict)
    c, m = _mc_frequency(sc, z, x, sol.u, v.level, 1500, seed=31)
    hi = 1.0 if c == m else beta_dist.ppf(0.999, c + 1, m - c)
    assert hi >= 1 - v.delta_f, (c, m)
    # and it is more private than tracking: its b(z') is larger on the same kind of draws
    dr_p = draw_steps(z, pred, sc, x, t, sol.u, 300, np.random.default_rng(32))
    ut = (sc.reference(t + sc.dt) - x) / sc.dt
    dr_t = draw_steps(z, pred, sc, x, t, ut, 300, np.random.default_rng(32))
    assert dr_p.b_next.mean() > dr_t.b_next.mean()


def test_threaded_fill_gives_the_same_numbers(monkeypatch):
    """The triggered draws' random numbers filled by two threads (from 2e5 numbers on; here
    from 1) are the ones each draw's own generator gives in order: the same b(z')."""
    import pcbfopt.pcbf.sampled as ps

    sc = _scenario(N=150, N0=150, jitter=0.1, fresh=0.05)
    z, pred, x, t, ut = _run(sc, steps=6)
    serial = draw_steps(z, pred, sc, x, t, ut, 40, np.random.default_rng(41), engine="observer")
    monkeypatch.setattr(ps, "_THREAD_MIN", 1)
    for engine in ("numba", "numpy") if NUMBA else ("numpy",):
        dr = draw_steps(z, pred, sc, x, t, ut, 40, np.random.default_rng(41), engine=engine)
        assert dr.resampled.all()
        np.testing.assert_allclose(dr.b_next, serial.b_next, rtol=0, atol=1e-10)


# --------------------------------------------------------------------------- the two looks
def _threshold(m: int, conf: float, delta_f: float) -> int:
    """The fewest successes c of m whose Clopper–Pearson bound (scipy's Beta quantile) at
    ``conf`` is ≥ 1 − δ_f (m + 1: none)."""
    c = np.arange(1, m + 1)
    ok = beta_dist.ppf(1.0 - conf, c, m - c + 1) >= 1.0 - delta_f
    return int(c[ok][0]) if ok.any() else m + 1


def _risk(p: float, M: int, m1: int, c1: float, c2: float, delta_f: float) -> float:
    """P[a check verifies | success probability p], summed exactly over the binomial outcomes:
    a first look of m1 draws at confidence c1, then (if it did not verify and m1 < M) all M at
    c2. Verifying is monotone in the successes, so each look is one threshold."""
    t1 = _threshold(m1, c1, delta_f)
    risk = binom.sf(t1 - 1, m1, p)
    if m1 < M:
        t2 = _threshold(M, c2, delta_f)
        c = np.arange(min(t1, m1 + 1))  # the first looks that did not verify
        risk += float(np.sum(binom.pmf(c, m1, p) * binom.sf(t2 - c - 1, M - m1, p)))
    return float(risk)


def test_first_look_at_the_defaults():
    df = 1 - 0.99 * 0.99
    conf_r = 1 - 0.01 / 3
    # 319 successes of 319 verify at 1 − ε/(2R); 318 do not
    m1, c2 = first_look(500, conf_r, df)
    assert (m1, c2) == (319, pytest.approx(1 - 0.01 / 6))
    assert _threshold(319, c2, df) == 319 and _threshold(318, c2, df) == 319
    # too few draws for two looks: one look of all M at the check's confidence
    assert first_look(300, conf_r, df) == (300, conf_r)


@settings(max_examples=40, deadline=None)
@given(M=st.integers(150, 2000), eps=st.floats(1e-3, 0.1), delta_f=st.floats(0.005, 0.05),
       shortfall=st.floats(0.0, 0.02))
def test_two_looks_keep_the_checks_confidence(M, eps, delta_f, shortfall):
    """Where the step is not private enough (p ≤ 1 − δ_f), the check's looks together verify
    with probability ≤ ε, as one look of M at 1 − ε would."""
    p = 1.0 - delta_f - shortfall
    m1, c = first_look(M, 1.0 - eps, delta_f)
    assert _risk(p, M, m1, c, c, delta_f) <= eps * (1 + 1e-9)


def test_a_first_look_at_the_whole_confidence_would_break_it():
    """The mutant that takes its first look at the check's whole confidence 1 − ε (284 draws at
    the defaults) and then all 500: at p = 1 − δ_f it verifies with probability above ε."""
    df, eps, M = 1 - 0.99 * 0.99, 0.01 / 3, 500
    m1 = int(np.ceil(np.log(eps) / np.log1p(-df)))
    assert m1 == 284
    assert _risk(1 - df, M, m1, 1 - eps, 1 - eps, df) > eps
    # and the real split is within ε
    m1, c = first_look(M, 1 - eps, df)
    assert _risk(1 - df, M, m1, c, c, df) <= eps
