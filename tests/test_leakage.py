"""Leakage (method.md §3) against independent computations: per-particle loops, closed forms, a
Gauss–Hermite quadrature of the KL in the paper's literal (x, R, T) coordinates with log-normal
densities, and the laws lower ≤ exact ≤ upper as property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial.hermite_e import hermegauss
from scipy import stats
from scipy.special import logsumexp

import pcbfopt as po
from pcbfopt.errors import ParameterError
from pcbfopt.leakage import bounds as lk

LOG_E2 = 1.0 - math.log(2.0)


# --------------------------------------------------------------------------- helpers
def scenario(n=2, sx=1.0, sr=0.5, st_=0.5, goal=None, R=10.0, r=1.0, t=10.0, **privacy):
    goal = [6.0, 4.0, 0.0][:n] if goal is None else list(goal)
    return po.Scenario.from_dict(
        {
            "domain": {"n": n, "R": R},
            "agent": {"x0": [0.0] * n},
            "task": {"goal": goal, "radius": r, "time": t},
            "observer": {"sigma_x": sx, "sigma_r": sr, "sigma_t": st_},
            "privacy": privacy,
        }
    )


def belief(x, r, t, logw):
    x = np.atleast_2d(np.asarray(x, dtype=float))
    N, n = x.shape
    P = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    return po.Belief(x, np.asarray(r, float), np.asarray(t, float), np.zeros((N, n)), P,
                     np.asarray(logw, float))


def random_belief(rng, sc, K, spread=1.0):
    n = sc.n
    ob = sc.observer
    s = spread * np.exp(rng.uniform(np.log(0.1), np.log(5.0), size=(K, 3)))
    x = sc.task.x + ob.sigma_x * s[:, :1] * rng.standard_normal((K, n))
    r = np.abs(sc.task.r + ob.sigma_r * s[:, 1] * rng.standard_normal(K)) + 1e-6
    t = np.abs(sc.task.t + ob.sigma_t * s[:, 2] * rng.standard_normal(K)) + 1e-6
    return belief(x, r, t, 2.0 * rng.standard_normal(K))


def loop_log_kernels(z, sc):
    """log γ_ν(θ_j), particle by particle, straight from Theorem 1."""
    ob, th = sc.observer, sc.task
    out = {"x": [], "r": [], "t": []}
    for j in range(z.N):
        dx2 = sum((float(z.x[j, k]) - float(th.x[k])) ** 2 for k in range(z.n))
        out["x"].append(-dx2 / (4 * ob.sigma_x**2))
        out["r"].append(-((float(z.r[j]) - th.r) ** 2) / (4 * ob.sigma_r**2))
        out["t"].append(-((float(z.t[j]) - th.t) ** 2) / (4 * ob.sigma_t**2))
    return out


def loop_log_S(z, sc):
    """log S_ν by a per-particle loop in log space with a Python max shift (w > 0 only)."""
    g = loop_log_kernels(z, sc)
    lw = [float(v) for v in z.logw]
    live = [j for j in range(z.N) if lw[j] > -math.inf]

    def lse(vals):
        m = max(vals)
        return m + math.log(math.fsum(math.exp(v - m) for v in vals))

    norm = lse([lw[j] for j in live])
    out = {nu: lse([lw[j] + g[nu][j] for j in live]) - norm for nu in ("x", "r", "t")}
    out["joint"] = lse([lw[j] + g["x"][j] + g["r"][j] + g["t"][j] for j in live]) - norm
    return out


def loop_linear_S(z, sc):
    """S_ν = Σ_j w_j γ_ν(θ_j) in linear space (where it does not underflow)."""
    g = loop_log_kernels(z, sc)
    w = z.w
    out = {nu: math.fsum(w[j] * math.exp(g[nu][j]) for j in range(z.N)) for nu in ("x", "r", "t")}
    out["joint"] = math.fsum(
        w[j] * math.exp(g["x"][j] + g["r"][j] + g["t"][j]) for j in range(z.N)
    )
    return out


def loop_upper(z, sc):
    ob, th = sc.observer, sc.task
    w = z.w
    tot = []
    for j in range(z.N):
        dx2 = sum((z.x[j, k] - th.x[k]) ** 2 for k in range(z.n))
        kl_j = (dx2 / (2 * ob.sigma_x**2) + (z.r[j] - th.r) ** 2 / (2 * ob.sigma_r**2)
                + (z.t[j] - th.t) ** 2 / (2 * ob.sigma_t**2))
        tot.append(w[j] * kl_j)
    return math.fsum(tot)


def quad_kl(z, sc, nodes=16):
    """KL(q_θ* ‖ Σ w_j q_θj) by tensor Gauss–Hermite quadrature under q_θ*, the integrand
    written with scipy.stats densities in the literal coordinates: x Gaussian, R and T
    log-normal (log R ~ N(r(θ), σ_r²)); the Jacobians of R = e^ρ, T = e^τ cancel in the ratio."""
    n = sc.n
    d = n + 2
    ob = sc.observer
    sig = np.array([ob.sigma_x] * n + [ob.sigma_r, ob.sigma_t])
    mu = np.concatenate([sc.task.x, [sc.task.r, sc.task.t]])
    g, wg = hermegauss(nodes)
    G = np.stack(np.meshgrid(*([g] * d), indexing="ij"), -1).reshape(-1, d)
    Wg = np.prod(np.stack(np.meshgrid(*([wg] * d), indexing="ij"), -1).reshape(-1, d), axis=1)
    Wg /= (2 * math.pi) ** (d / 2)
    u = mu + sig * G
    X, R, T = u[:, :n], np.exp(u[:, n]), np.exp(u[:, n + 1])

    def logq(xc, rc, tc):
        return (
            stats.norm.logpdf(X, loc=xc, scale=ob.sigma_x).sum(axis=1)
            + stats.lognorm.logpdf(R, s=ob.sigma_r, scale=math.exp(rc))
            + stats.lognorm.logpdf(T, s=ob.sigma_t, scale=math.exp(tc))
        )

    w = z.w
    comps = np.stack(
        [math.log(w[j]) + logq(z.x[j], z.r[j], z.t[j]) for j in range(z.N) if w[j] > 0]
    )
    return float(np.sum(Wg * (logq(sc.task.x, sc.task.r, sc.task.t) - logsumexp(comps, axis=0))))


# --------------------------------------------------------------------------- kernels and S
@pytest.mark.parametrize("n", [2, 3])
def test_log_kernels_match_loop(n):
    rng = np.random.default_rng(1)
    sc = scenario(n, sx=1.7, sr=0.3, st_=0.8)
    z = random_belief(rng, sc, 7)
    got = lk.log_kernels(z.x, z.r, z.t, sc)
    want = loop_log_kernels(z, sc)
    assert set(got) == {"x", "r", "t"}
    for nu in "xrt":
        np.testing.assert_allclose(got[nu], want[nu], rtol=1e-13, atol=1e-300)
    M = lk.log_kernel_matrix(z.x, z.r, z.t, sc)
    np.testing.assert_allclose(M[3], np.add(np.add(want["x"], want["r"]), want["t"]), rtol=1e-13)
    assert lk.CHANNELS == ("x", "r", "t", "joint")


@pytest.mark.parametrize("n", [2, 3])
def test_log_S_matches_linear_loop_and_ignores_zero_weights(n):
    rng = np.random.default_rng(2)
    sc = scenario(n, sx=1.2, sr=0.4, st_=0.6)
    z = random_belief(rng, sc, 8, spread=0.3)
    # a zero-weight particle sitting exactly at θ* must not count
    x = np.vstack([z.x, sc.task.x])
    zz = belief(x, np.r_[z.r, sc.task.r], np.r_[z.t, sc.task.t], np.r_[z.logw, -np.inf])
    want = loop_linear_S(z, sc)
    for b in (z, zz):
        got = lk.log_S(b, sc)
        for key in lk.CHANNELS:
            assert got[key] == pytest.approx(math.log(want[key]), rel=1e-12, abs=1e-12)
    arr = lk.log_S_arrays(zz.logw, zz.x, zz.r, zz.t, sc)
    assert arr == pytest.approx(lk.log_S(zz, sc), rel=1e-14)


def test_log_S_in_log_space_when_S_underflows():
    sc = scenario(2, sx=1.0, sr=0.5, st_=0.5)
    rng = np.random.default_rng(3)
    # all particles 120 σ_x away in x: γ_x = e^{-3600} = 0 in float64, log S_x = −3600 exactly
    ang = rng.uniform(0, 2 * np.pi, 5)
    x = sc.task.x + 120.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    r = sc.task.r + 60.0 * np.ones(5)  # γ_r = e^{-3600}
    t = sc.task.t + rng.uniform(30.0, 50.0, 5)  # distinct distances: compare with the loop
    z = belief(x, r, t, rng.normal(size=5))
    assert math.exp(-3600.0) == 0.0
    got = lk.log_S(z, sc)
    assert got["x"] == pytest.approx(-3600.0, rel=1e-12)
    assert got["r"] == pytest.approx(-3600.0, rel=1e-12)
    ref = loop_log_S(z, sc)
    for key in lk.CHANNELS:
        assert math.isfinite(got[key])
        assert got[key] == pytest.approx(ref[key], rel=1e-12)
    b = lk.lower_bound_terms(z, sc)
    assert b["joint"] == pytest.approx(-2 * LOG_E2 - ref["joint"], rel=1e-12)
    assert math.isfinite(lk.lower_bound(z, sc, "paper"))


@pytest.mark.parametrize("n", [2, 3])
def test_bounds_match_spec_formulas(n):
    rng = np.random.default_rng(4)
    for _ in range(5):
        sc = scenario(n, *np.exp(rng.uniform(-1.5, 1.5, 3)))
        z = random_belief(rng, sc, int(rng.integers(1, 9)))
        S = loop_log_S(z, sc)
        sx = sc.observer.sigma_x
        joint = -(n + 2) / 2 * LOG_E2 - S["joint"]
        marg = {"x": -n / 2 * LOG_E2 - S["x"], "r": -LOG_E2 / 2 - S["r"],
                "t": -LOG_E2 / 2 - S["t"]}
        paper = -math.log(sx ** (1 - n) * (math.e / 2) ** ((n + 2) / 2)) - (
            S["x"] + S["r"] + S["t"]
        )
        terms = lk.lower_bound_terms(z, sc)
        assert set(terms) == {"joint", "x", "r", "t"}
        assert terms["joint"] == pytest.approx(joint, rel=1e-12, abs=1e-12)
        for nu in "xrt":
            assert terms[nu] == pytest.approx(marg[nu], rel=1e-12, abs=1e-12)
        assert lk.lower_bound(z, sc, "joint") == pytest.approx(joint, rel=1e-12, abs=1e-12)
        sound = max(joint, *marg.values())
        assert lk.lower_bound(z, sc) == pytest.approx(sound, rel=1e-12, abs=1e-12)
        assert lk.lower_bound(z, sc, "sound") == lk.lower_bound(z, sc)
        assert lk.lower_bound(z, sc, "paper") == pytest.approx(paper, rel=1e-12, abs=1e-12)
        assert lk.upper_bound(z, sc) == pytest.approx(loop_upper(z, sc), rel=1e-12, abs=1e-14)


def test_bounds_from_log_S_broadcasts_over_arrays():
    sc = scenario(3, sx=2.0)
    rng = np.random.default_rng(5)
    zs = [random_belief(rng, sc, 4) for _ in range(6)]
    S = [lk.log_S(z, sc) for z in zs]
    arr = {k: np.array([s[k] for s in S]) for k in lk.CHANNELS}
    out = lk.bounds_from_log_S(arr, 3, 2.0)
    for i, z in enumerate(zs):
        for kind in lk.KINDS:
            assert out[kind][i] == pytest.approx(lk.lower_bound(z, sc, kind), rel=1e-14)


def test_barrier_is_bound_minus_gamma():
    rng = np.random.default_rng(6)
    sc = scenario(2, gamma=0.7)
    z = random_belief(rng, sc, 5)
    assert lk.barrier(z, sc) == pytest.approx(lk.lower_bound(z, sc, "sound") - 0.7)
    assert lk.barrier(z, sc, kind="joint") == pytest.approx(lk.lower_bound(z, sc, "joint") - 0.7)
    scp = scenario(2, gamma=0.7, mode="paper")
    assert lk.barrier(z, scp) == pytest.approx(lk.lower_bound(z, scp, "paper") - 0.7)
    scj = scenario(2, gamma=0.7, mode="sound", bound="joint")
    assert lk.barrier(z, scj) == pytest.approx(lk.lower_bound(z, scj, "joint") - 0.7)


# --------------------------------------------------------------------------- batches
def test_log_S_batch_matches_rowwise_and_chunks(monkeypatch):
    rng = np.random.default_rng(7)
    sc = scenario(2)
    N, K = 50, 9
    x, r, t = sc.domain.sample(rng, N)
    lw = rng.normal(size=(K, N)) * 3
    lw[2, :10] = -np.inf
    lw[5, 1:] = -np.inf  # one live particle
    L = lk.log_kernel_matrix(x, r, t, sc)
    want = np.array([[lk.log_S_arrays(lw[k], x, r, t, sc)[c] for c in lk.CHANNELS]
                     for k in range(K)])
    got = lk.log_S_batch(lw, L)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lk.log_S_batch(lw, L[3]), want[:, 3], rtol=1e-12, atol=1e-12)
    lwn = lw - logsumexp(lw, axis=1, keepdims=True)
    np.testing.assert_allclose(lk.log_S_batch(lwn, L, normalised=True), want, rtol=1e-12,
                               atol=1e-12)
    monkeypatch.setattr(lk, "_CHUNK_BYTES", 8 * 4 * N * 2)  # two rows a chunk
    np.testing.assert_allclose(lk.log_S_batch(lw, L), want, rtol=1e-12, atol=1e-12)


def test_log_S_batch_bad_input():
    L = np.zeros((4, 5))
    with pytest.raises(ParameterError, match="logw"):
        lk.log_S_batch(np.zeros((3, 4)), L)
    with pytest.raises(ParameterError, match="logw"):
        lk.log_S_batch(np.zeros(5), L)
    with pytest.raises(ParameterError, match="log_kernel"):
        lk.log_S_batch(np.zeros((3, 5)), np.zeros((2, 2, 5)))
    bad = np.zeros((2, 5))
    bad[1] = -np.inf
    with pytest.raises(ParameterError, match=r"logw\[1\]"):
        lk.log_S_batch(bad, L)
    bad = np.zeros((2, 5))
    bad[0, 0] = np.nan
    with pytest.raises(ParameterError, match="NaN"):
        lk.log_S_batch(bad, L)


# --------------------------------------------------------------------------- numba engine
needs_numba = pytest.mark.skipif(not lk.numba_available(), reason="numba not installed ([fast])")


@needs_numba
@pytest.mark.parametrize("n", [2, 3])
def test_numba_log_S_equals_numpy(n):
    rng = np.random.default_rng(8)
    sc = scenario(n)
    N = 20000
    x, r, t = sc.domain.sample(rng, N)
    lw = rng.normal(size=N) * 4
    lw[::7] = -np.inf
    a = lk.log_S_arrays(lw, x, r, t, sc, engine="numpy")
    b = lk.log_S_arrays(lw, x, r, t, sc, engine="numba")
    for c in lk.CHANNELS:
        assert b[c] == pytest.approx(a[c], rel=1e-12, abs=1e-12)
    # and far away (S underflows): still equal
    a = lk.log_S_arrays(lw, x + 200.0, r, t, sc, engine="numpy")
    b = lk.log_S_arrays(lw, x + 200.0, r, t, sc, engine="numba")
    for c in lk.CHANNELS:
        assert b[c] == pytest.approx(a[c], rel=1e-12)


@needs_numba
def test_numba_exact_kl_equals_numpy():
    rng = np.random.default_rng(9)
    sc = scenario(3)
    z = random_belief(rng, sc, 300)
    a = lk.exact_kl(z, sc, samples=3000, rng=np.random.default_rng(1), engine="numpy")
    b = lk.exact_kl(z, sc, samples=3000, rng=np.random.default_rng(1), engine="numba")
    assert b[0] == pytest.approx(a[0], rel=1e-10)
    assert b[1] == pytest.approx(a[1], rel=1e-6)


# --------------------------------------------------------------------------- exact KL
@pytest.mark.parametrize("n", [2, 3])
def test_exact_kl_single_particle_is_closed_form(n):
    rng = np.random.default_rng(10)
    sc = scenario(n, sx=0.7, sr=0.3, st_=1.1)
    z = random_belief(rng, sc, 1)
    th, ob = sc.task, sc.observer
    closed = (np.sum((z.x[0] - th.x) ** 2) / (2 * ob.sigma_x**2)
              + (z.r[0] - th.r) ** 2 / (2 * ob.sigma_r**2)
              + (z.t[0] - th.t) ** 2 / (2 * ob.sigma_t**2))
    v, se = lk.exact_kl(z, sc, samples=500, rng=rng)
    assert v == pytest.approx(closed, rel=1e-10)  # the summand is linear: the controls are exact
    assert se < 1e-8 * max(1.0, closed)
    v, se = lk.exact_kl(z, sc, samples=20000, rng=rng, control="none")
    assert abs(v - closed) < 4 * se
    assert lk.upper_bound(z, sc) == pytest.approx(closed, rel=1e-12)


def test_exact_kl_two_atoms_far_apart_is_minus_log_w():
    sc = scenario(2)
    for w in (0.01, 0.3, 0.9):
        z = belief([sc.task.x, [-6.0, -6.0]], [sc.task.r, 2.0], [sc.task.t, 20.0],
                   np.log([w, 1 - w]))
        v, se = lk.exact_kl(z, sc, samples=2000, rng=np.random.default_rng(0))
        assert v == pytest.approx(-math.log(w), rel=1e-9)
        assert se < 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_kl_matches_quadrature_in_literal_coordinates(seed):
    rng = np.random.default_rng(100 + seed)
    sc = scenario(2, *np.exp(rng.uniform(-0.7, 0.5, 3)))
    z = random_belief(rng, sc, 3, spread=0.4)
    if seed == 2:  # add a far particle with real mass: the pruning must keep the others right
        z = belief(np.vstack([z.x, z.x[0] + 40.0]), np.r_[z.r, 2.0], np.r_[z.t, 19.0],
                   np.r_[z.logw, z.logw.max()])
    ref = quad_kl(z, sc, nodes=22)
    assert ref == pytest.approx(quad_kl(z, sc, nodes=18), abs=1e-5)  # the quadrature converged
    v, se = lk.exact_kl(z, sc, samples=20000, rng=rng)
    assert abs(v - ref) < 4 * se + 1e-9
    assert se < 0.02


def test_exact_kl_stderr_is_the_monte_carlo_error():
    """Spread of independent estimates ≈ the reported standard error, for every control."""
    rng = np.random.default_rng(11)
    sc = scenario(2)
    z = random_belief(rng, sc, 6, spread=0.5)
    ref = quad_kl(z, sc, nodes=16)
    for control in lk.CONTROLS:
        vals, ses = [], []
        for s in range(60):
            v, se = lk.exact_kl(z, sc, samples=1000, rng=np.random.default_rng(s),
                                control=control)
            vals.append(v)
            ses.append(se)
        ratio = np.std(vals, ddof=1) / np.mean(ses)
        assert 0.7 < ratio < 1.4, (control, ratio)
        assert abs(np.mean(vals) - ref) < 4 * np.mean(ses) / math.sqrt(60) + 1e-3


def test_exact_kl_groups_clones_exactly():
    rng = np.random.default_rng(12)
    sc = scenario(3)
    z = random_belief(rng, sc, 5)
    counts = np.array([1, 40, 3, 1, 200])
    idx = np.repeat(np.arange(5), counts)
    # clone j keeps weight w_j / count_j: the mixture is unchanged
    lw = z.logw_normalised[idx] - np.log(counts[idx])
    zc = belief(z.x[idx], z.r[idx], z.t[idx], lw)
    a = lk.exact_kl(z, sc, samples=3000, rng=np.random.default_rng(5))
    b = lk.exact_kl(zc, sc, samples=3000, rng=np.random.default_rng(5))
    assert b[0] == pytest.approx(a[0], rel=1e-12)
    assert b[1] == pytest.approx(a[1], rel=1e-8)
    # weights too small for linear space survive the grouping (log-space sums)
    zt = belief(z.x[idx], z.r[idx], z.t[idx], lw - 1000.0)
    c = lk.exact_kl(zt, sc, samples=3000, rng=np.random.default_rng(5))
    assert c[0] == pytest.approx(a[0], rel=1e-12)


def test_exact_kl_chunks_give_the_same_value(monkeypatch):
    rng = np.random.default_rng(13)
    sc = scenario(2)
    z = random_belief(rng, sc, 40)
    a = lk.exact_kl(z, sc, samples=999, rng=np.random.default_rng(3), engine="numpy")
    monkeypatch.setattr(lk, "_CHUNK_BYTES", 8 * 40 * 7)  # 7 samples a chunk
    b = lk.exact_kl(z, sc, samples=999, rng=np.random.default_rng(3), engine="numpy")
    assert b == pytest.approx(a, rel=1e-13)


def test_exact_kl_small_sample_counts_degrade_controls():
    """Below 10 × (controls + 1) samples the controls degrade quadratic → linear → none (n = 2:
    d = 4 coordinates, 14 quadratic and 4 linear controls: thresholds 150 and 50). The degraded
    estimate is the one the lower control gives from the same draws, exactly; at "none" it is
    the plain mean of the summands, whose standard error is the sample std over √samples."""
    rng = np.random.default_rng(14)
    sc = scenario(2)
    z = random_belief(rng, sc, 3)
    for samples in (2, 3, 30, 100):
        v, se = lk.exact_kl(z, sc, samples=samples, rng=rng)
        assert math.isfinite(v) and math.isfinite(se) and se >= 0

    def kl(samples, control):
        return lk.exact_kl(z, sc, samples=samples, rng=np.random.default_rng(7),
                           control=control, engine="numpy")

    for samples, used in ((2, "none"), (49, "none"), (50, "linear"), (149, "linear"),
                          (150, "quadratic")):
        for control in ("quadratic", "linear", "none"):
            rank = {"none": 0, "linear": 1, "quadratic": 2}
            expect = control if rank[control] <= rank[used] else used
            assert kl(samples, control) == kl(samples, expect), (samples, control)
    # the undegraded controls differ from each other (so the equalities above are not trivial)
    assert kl(150, "quadratic") != kl(150, "linear") != kl(150, "none")
    assert kl(50, "linear") != kl(50, "none")
    # "none" is the plain Monte-Carlo mean: against a direct evaluation of the summand
    # log q_θ*(u) − log Σ_j w_j q_θj(u) from the same draws (ε ~ N(0, I_4) through rng)
    eps = np.random.default_rng(7).standard_normal((30, 4))
    ob, th = sc.observer, sc.task
    sig = np.array([ob.sigma_x, ob.sigma_x, ob.sigma_r, ob.sigma_t])
    mu_star = np.array([*th.x, th.r, th.t])
    mus = np.column_stack([z.x, z.r, z.t])
    f = []
    for e in eps:
        u = mu_star + sig * e
        terms = [math.log(z.w[j]) - 0.5 * float(np.sum(((u - mus[j]) / sig) ** 2))
                 for j in range(z.N)]
        f.append(-0.5 * float(e @ e) - float(logsumexp(terms)))
    v, se = kl(30, "none")
    assert v == pytest.approx(np.mean(f), rel=1e-12, abs=1e-12)
    assert se == pytest.approx(np.std(f, ddof=1) / math.sqrt(30), rel=1e-10)


# --------------------------------------------------------------------------- laws
@st.composite
def cases(draw):
    n = draw(st.sampled_from([2, 3]))
    sig = [draw(st.floats(0.2, 3.0)) for _ in range(3)]
    K = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**32 - 1))
    spread = draw(st.floats(0.05, 3.0))
    sc = scenario(n, *sig)
    rng = np.random.default_rng(seed)
    return sc, random_belief(rng, sc, K, spread=spread), rng


@settings(max_examples=50, deadline=None)
@given(cases())
def test_lower_bounds_below_exact_below_upper(case):
    sc, z, rng = case
    kl, se = lk.exact_kl(z, sc, samples=4000, rng=rng)
    tol = 4 * se + 1e-9
    terms = lk.lower_bound_terms(z, sc)
    up = lk.upper_bound(z, sc)
    for key, v in terms.items():
        assert v <= kl + tol, key
        assert v <= up + 1e-9 * max(1.0, abs(up)), key  # no MC here: sandwich of the exact KL
    for kind in ("joint", "sound"):
        assert lk.lower_bound(z, sc, kind) <= kl + tol
    assert up >= kl - tol
    assert kl >= -tol  # KL ≥ 0


@settings(max_examples=40, deadline=None)
@given(cases(), st.floats(0.05, 20.0))
def test_unit_of_length_invariance(case, c):
    """Scale x, θ*.x, σ_x (and R) by c: exact KL, joint and sound do not move; the paper's
    bound moves by (n − 1) log c (method.md §11.1)."""
    sc, z, _ = case
    n = sc.n
    ob = sc.observer
    sc2 = scenario(n, ob.sigma_x * c, ob.sigma_r, ob.sigma_t, goal=c * sc.task.x,
                   R=c * sc.domain.R)
    z2 = belief(c * z.x, z.r, z.t, z.logw)
    a = lk.exact_kl(z, sc, samples=1000, rng=np.random.default_rng(1))
    b = lk.exact_kl(z2, sc2, samples=1000, rng=np.random.default_rng(1))
    assert b[0] == pytest.approx(a[0], rel=1e-8, abs=1e-9)
    for kind in ("joint", "sound"):
        assert lk.lower_bound(z2, sc2, kind) == pytest.approx(
            lk.lower_bound(z, sc, kind), rel=1e-9, abs=1e-9)
    for key, v in lk.lower_bound_terms(z2, sc2).items():
        assert v == pytest.approx(lk.lower_bound_terms(z, sc)[key], rel=1e-9, abs=1e-9)
    assert lk.upper_bound(z2, sc2) == pytest.approx(lk.upper_bound(z, sc), rel=1e-9, abs=1e-12)
    shift = lk.lower_bound(z2, sc2, "paper") - lk.lower_bound(z, sc, "paper")
    assert shift == pytest.approx((n - 1) * math.log(c), rel=1e-7, abs=1e-7)


# --------------------------------------------------------------------------- bad input
def test_unknown_kind_names_kind_and_choices():
    sc = scenario(2)
    z = random_belief(np.random.default_rng(0), sc, 2)
    with pytest.raises(ParameterError) as e:
        lk.lower_bound(z, sc, kind="tight")
    msg = str(e.value)
    assert e.value.field == "kind" and "'tight'" in msg
    assert all(repr(k) in msg for k in lk.KINDS)
    with pytest.raises(ParameterError, match="kind"):
        lk.barrier(z, sc, kind="tight")


def test_exact_kl_bad_input():
    sc = scenario(2)
    z = random_belief(np.random.default_rng(0), sc, 2)
    rng = np.random.default_rng(0)
    for bad in (1, 0, -5, 2.5, True, "100"):
        with pytest.raises(ParameterError, match="samples") as e:
            lk.exact_kl(z, sc, samples=bad, rng=rng)
        assert e.value.field == "samples"
    for bad in (None, 0, np.random.RandomState(0)):
        with pytest.raises(ParameterError, match="rng") as e:
            lk.exact_kl(z, sc, rng=bad)
        assert "Generator" in str(e.value)
    with pytest.raises(ParameterError, match="control"):
        lk.exact_kl(z, sc, rng=rng, control="cubic")
    with pytest.raises(ParameterError, match="engine"):
        lk.exact_kl(z, sc, rng=rng, engine="cuda")


def test_belief_and_array_checks():
    sc2, sc3 = scenario(2), scenario(3)
    z = random_belief(np.random.default_rng(0), sc2, 3)
    for f in (lk.log_S, lk.lower_bound, lk.lower_bound_terms, lk.upper_bound, lk.barrier):
        with pytest.raises(ParameterError, match="z.n"):
            f(z, sc3)
        with pytest.raises(ParameterError, match="z ="):
            f("belief", sc2)
    with pytest.raises(ParameterError, match="sc"):
        lk.log_S(z, {"n": 2})
    with pytest.raises(ParameterError, match="x has shape"):
        lk.log_kernels(z.x[:, :1], z.r, z.t, sc2)
    with pytest.raises(ParameterError, match="r has shape"):
        lk.log_kernels(z.x, z.r[:2], z.t, sc2)
    bad = z.x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ParameterError, match="x contains non-finite"):
        lk.log_S_arrays(z.logw, bad, z.r, z.t, sc2)
    with pytest.raises(ParameterError, match="logw"):
        lk.log_S_arrays(z.logw[:2], z.x, z.r, z.t, sc2)
    with pytest.raises(ParameterError, match="logw"):
        lk.log_S_arrays(np.full(3, -np.inf), z.x, z.r, z.t, sc2)
    with pytest.raises(ParameterError, match="logw"):
        lk.log_S_arrays(np.array([0.0, np.nan, 0.0]), z.x, z.r, z.t, sc2)
    with pytest.raises(ParameterError, match="engine"):
        lk.log_S(z, sc2, engine="gpu")
