"""Observer (method.md §2) against a direct per-particle loop, plus its laws as property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pcbfopt as po
from pcbfopt.observer.filter import (
    Prediction,
    ScaledPrior,
    distinct_count,
    effective_sample_size,
    log_likelihood,
    neff_distinct,
    paper_copies,
    predict,
    resample,
    step_detailed,
    update,
)


def scenario(n: int = 2, **observer) -> po.Scenario:
    return po.Scenario.from_dict({"domain": {"n": n}, "observer": {"N": 40, "N0": 20, **observer}})


def random_belief(sc: po.Scenario, rng: np.random.Generator, spread: float = 1.0) -> po.Belief:
    N, n = sc.observer.N, sc.n
    x, r, t = sc.domain.sample(rng, N)
    xhat = spread * rng.normal(size=(N, n))
    A = rng.normal(size=(N, n, n))
    P = 0.01 * (A @ np.swapaxes(A, 1, 2)) + 0.002 * np.eye(n)
    logw = rng.normal(size=N)
    return po.Belief(x, r, t, xhat, P, logw)


def mvn_logpdf(y, mean, cov):
    d = y - mean
    return -0.5 * (len(y) * math.log(2 * math.pi) + math.log(np.linalg.det(cov))) - 0.5 * (
        d @ np.linalg.solve(cov, d)
    )


def loop_step(z, sc, y, xi=None):
    """Reference: the filter of method.md §2 written particle by particle."""
    ob = sc.observer
    n = sc.n
    Sigma = (ob.sigma * sc.dbar) ** 2 * np.eye(n)
    dt = sc.dt
    w = np.exp(z.logw - np.max(z.logw))
    w /= w.sum()
    new_xhat, new_P, lik = [], [], []
    for j in range(z.N):
        lam = max(sc.dbar / z.r[j], math.log(sc.domain.R / z.r[j]) / z.t[j])
        f = -lam * (z.xhat[j] - z.x[j])
        a = z.xhat[j] + dt * f
        if ob.filter == "consistent":
            Pm = (1 - lam * dt) ** 2 * z.P[j] + dt**2 * Sigma
        else:
            a = a + xi[j]
            Pm = lam**2 * z.P[j] + Sigma
        K = Pm @ np.linalg.inv(Pm + ob.Delta)
        xs = a + K @ (y - a)
        Ps = (np.eye(n) - K) @ Pm
        if ob.filter == "consistent":
            lik.append(mvn_logpdf(y, a, Pm + ob.Delta))
        else:
            lik.append(mvn_logpdf(y, xs, ob.Delta))
        new_xhat.append(xs)
        new_P.append(Ps)
    lik = np.array(lik)
    ws = w * np.exp(lik - lik.max())
    ws /= ws.sum()
    return np.array(new_xhat), np.array(new_P), ws, lik


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("filt", ["consistent", "paper"])
@pytest.mark.parametrize("delta", ["diagonal", "full"])
def test_predict_update_match_per_particle_loop(n, filt, delta):
    """Diagonal Δ: P♯ computed as KΔ; a full Δ: as P⁻ − KP⁻. Both against the loop's (I − K)P⁻."""
    extra = {}
    if delta == "full":
        B = np.random.default_rng(9).normal(size=(n, n))
        extra["Delta"] = (0.003 * (B @ B.T) + 0.002 * np.eye(n)).tolist()
    sc = scenario(n, filter=filt, **extra)
    assert (delta == "full") == bool(np.any(sc.Delta - np.diag(np.diag(sc.Delta))))
    rng = np.random.default_rng(1)
    z = random_belief(sc, rng)
    y = rng.normal(size=n)
    pred = predict(z, sc, np.random.default_rng(7))
    xi = None
    if filt == "paper":
        xi = np.sqrt(sc.dt**2 * (sc.observer.sigma * sc.dbar) ** 2) * np.random.default_rng(
            7
        ).standard_normal((z.N, n))
    xs_ref, Ps_ref, ws_ref, lik_ref = loop_step(z, sc, y, xi)
    zs = update(z, pred, y, sc)
    np.testing.assert_allclose(zs.xhat, xs_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(zs.P, Ps_ref, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(zs.w, ws_ref, rtol=1e-9, atol=1e-15)
    # the quadratic ℓ_j equals the printed likelihood of each variant
    np.testing.assert_allclose(log_likelihood(pred, y), lik_ref, rtol=1e-10, atol=1e-9)
    # θ unchanged by the Bayesian update
    assert np.array_equal(zs.x, z.x) and np.array_equal(zs.r, z.r) and np.array_equal(zs.t, z.t)


def test_covariance_update_without_cancellation_when_the_prior_dwarfs_delta():
    """P⁻ ≫ Δ (10⁸×): (I − K)P⁻ ≈ Δ. As P⁻ − KP⁻ it loses the digits of Δ (KP⁻ ≈ P⁻); as KΔ
    (diagonal Δ) it keeps them. Reference: exact rational arithmetic on the same float inputs
    (P⁻, Δ), K = P⁻(P⁻ + Δ)⁻¹ exactly."""
    from fractions import Fraction as F

    from pcbfopt._compiled import observer as _kernels

    if not _kernels.enabled():
        pytest.skip("numba not installed")
    rng = np.random.default_rng(4)
    N = 6
    A = rng.normal(size=(N, 2, 2))
    Pm = 1e6 * (A @ np.swapaxes(A, 1, 2) + np.eye(2))
    Pm = 0.5 * (Pm + np.swapaxes(Pm, 1, 2))
    Delta = np.diag([0.01, 0.02])
    Sinv = np.linalg.inv(Pm + Delta)
    a = rng.normal(size=(N, 2))
    c = np.zeros(N)
    y = np.zeros(2)
    exact = []
    for j in range(N):
        p = [[F(v) for v in row] for row in Pm[j]]
        s = [[p[0][0] + F(0.01), p[0][1]], [p[1][0], p[1][1] + F(0.02)]]
        det = s[0][0] * s[1][1] - s[0][1] * s[1][0]
        si = [[s[1][1] / det, -s[0][1] / det], [-s[1][0] / det, s[0][0] / det]]
        K = [[sum(p[i][k] * si[k][m] for k in range(2)) for m in range(2)] for i in range(2)]
        IK = [[(1 if i == m else 0) - K[i][m] for m in range(2)] for i in range(2)]
        exact.append([[float(sum(IK[i][k] * p[k][m] for k in range(2))) for m in range(2)]
                      for i in range(2)])  # fmt: skip
    exact = np.array(exact)
    _, P_kd, _ = _kernels.update_fused(a, Sinv, c, Pm, Sinv, np.zeros(N), y, Delta)
    _, P_sub, _ = _kernels.update_fused(a, Sinv, c, Pm, Sinv, np.zeros(N), y, None)
    err = lambda P: float(np.max(np.abs(P - exact)) / np.max(np.abs(exact)))  # noqa: E731
    assert err(P_kd) < 1e-12
    assert err(P_sub) > 1e-10  # the cancellation that KΔ avoids


def test_update_rejects_a_prediction_of_other_shapes():
    """A hand-made Prediction whose P⁻ (array or ScaledPrior) or S⁻¹ does not match the belief
    is refused, naming the field, before any work (the kernels index them by the belief's N)."""
    sc = scenario(2, N=50, N0=25)
    z = random_belief(sc, np.random.default_rng(5))
    p = predict(z, sc)
    y = np.zeros(2)
    short = z.P[:-1]
    bad = [
        (Prediction(p.a, p.M, p.c, short, p.Sinv, p.filter), "pred.Pminus"),
        (Prediction(p.a, p.M, p.c, ScaledPrior(short, np.ones(z.N - 1), 0.1), p.Sinv,
                    p.filter), "pred.Pminus.P"),  # fmt: skip
        (Prediction(p.a, p.M, p.c, ScaledPrior(z.P, np.ones(3), 0.1), p.Sinv, p.filter),
         "pred.Pminus.s"),  # fmt: skip
        (Prediction(p.a, p.M, p.c, p.Pminus, p.Sinv[:, :1], p.filter), "pred.Sinv"),
    ]
    for q, name in bad:
        with pytest.raises(po.ParameterError, match=name.replace(".", r"\.")):
            update(z, q, y, sc)


def test_log_likelihood_batch_matches_single():
    sc = scenario(3)
    rng = np.random.default_rng(2)
    z = random_belief(sc, rng)
    pred = predict(z, sc)
    Y = rng.normal(size=(5, 3))
    batch = log_likelihood(pred, Y)
    assert batch.shape == (5, z.N)
    for k in range(5):
        np.testing.assert_allclose(batch[k], log_likelihood(pred, Y[k]), rtol=1e-13)


def test_weights_survive_underflow_in_log_space():
    sc = scenario(2)
    rng = np.random.default_rng(3)
    z = random_belief(sc, rng, spread=50.0)  # likelihoods underflow in linear space
    y = np.array([200.0, -200.0])
    zs = update(z, predict(z, sc), y, sc)
    assert np.all(np.isfinite(zs.logw)) and abs(zs.w.sum() - 1) < 1e-12


def test_neff_uniform_weights_give_N():
    for N in (1, 3, 7, 10, 1000, 99991):
        assert effective_sample_size(np.full(N, 1.0 / N)) == N


def test_paper_copies_against_direct_rule():
    w = np.array([0.3, 0.05, 0.3, 0.2, 0.1, 0.05])
    idx, counts = paper_copies(w, 6)
    neff = int(np.floor((1 + 1e-9) / np.sum(w**2)))
    assert len(idx) == neff == 4
    # stable descending sort: the tie 0.3/0.3 goes to index 0 first
    assert list(idx) == [0, 2, 3, 4]
    weff = w[[0, 2, 3, 4]].sum()
    assert list(counts) == [math.floor(w[a] * 6 / weff + 1e-12) for a in (0, 2, 3, 4)]


@st.composite
def beliefs(draw):
    n = draw(st.sampled_from([2, 3]))
    N = draw(st.integers(2, 60))
    N0 = draw(st.integers(1, N))
    seed = draw(st.integers(0, 2**31))
    conc = draw(st.floats(0.1, 8.0))
    rng = np.random.default_rng(seed)
    sc = po.Scenario.from_dict({"domain": {"n": n}, "observer": {"N": N, "N0": N0}})
    z = random_belief(sc, rng)
    logw = conc * rng.normal(size=N)
    z = po.Belief(z.x, z.r, z.t, z.xhat, z.P, logw)
    return sc, z, rng


@settings(max_examples=60, deadline=None)
@given(beliefs())
def test_update_normalises_and_resampling_laws(args):
    sc, z, rng = args
    y = rng.normal(size=sc.n)
    zs = update(z, predict(z, sc), y, sc)
    assert abs(zs.w.sum() - 1.0) < 1e-12
    neff = effective_sample_size(zs)
    z1 = resample(zs, sc, rng, y=y)
    assert z1.N == zs.N
    if neff > sc.observer.N0:
        assert z1 is zs
        return
    idx, counts = paper_copies(zs.w, zs.N)
    n_copies = int(counts.sum())
    n_fresh = zs.N - n_copies
    assert n_fresh < neff  # N' < N_eff: each of the N_eff floors loses less than one copy
    anc = np.repeat(idx, counts)
    # copies inherit θ, x̂ and P, in descending weight order
    for name in ("x", "r", "t", "xhat", "P"):
        assert np.array_equal(getattr(z1, name)[:n_copies], getattr(zs, name)[anc])
    # fresh particles: x̂ = y (consistent filter), P = P0, θ in Θ
    assert np.array_equal(z1.xhat[n_copies:], np.broadcast_to(y, (n_fresh, sc.n)))
    assert np.array_equal(z1.P[n_copies:], np.broadcast_to(sc.observer.P0, (n_fresh, sc.n, sc.n)))
    assert np.all(sc.domain.contains(z1.x, z1.r, z1.t))
    np.testing.assert_allclose(z1.w, 1.0 / zs.N)


@pytest.mark.parametrize("filt", ["consistent", "paper"])
@pytest.mark.parametrize("scheme", ["paper", "systematic"])
def test_no_resampling_when_neff_exceeds_N0_and_resampling_at_N0(filt, scheme):
    """The branch N_eff(z♯) > N0 of method.md §2, forced (the property test above may not reach it):
    K equal weights and N − K zeros give Σ w² = 1/K, so N_eff = K exactly. K = N0 + 1 returns
    z♯ itself and draws nothing; K = N0 resamples (uniform weights, not the same object)."""
    sc = scenario(2, filter=filt, resampling=scheme)
    N, N0 = sc.observer.N, sc.observer.N0
    rng = np.random.default_rng(31)
    z = random_belief(sc, rng)
    y = np.array([0.3, -0.2])
    for K, triggered in ((N0 + 1, False), (N0, True), (N, False)):
        lw = np.full(N, -np.inf)
        lw[rng.permutation(N)[:K]] = math.log(3.0)  # any common value: normalised away
        zs = po.Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
        w = np.exp(lw - lw.max())
        assert math.floor((1 + 1e-9) / np.sum((w / w.sum()) ** 2)) == K  # N_eff by hand
        assert effective_sample_size(zs) == K
        g = np.random.default_rng(5)
        before = g.bit_generator.state
        z1 = resample(zs, sc, g, y=y)
        if triggered:
            assert z1 is not zs
            np.testing.assert_allclose(z1.w, 1.0 / N)
            if scheme == "systematic":  # (the paper copies 20 equal weights twice each: N' = 0)
                assert g.bit_generator.state != before  # the systematic U was drawn
        else:
            assert z1 is zs  # no resampling: the belief itself, no random number drawn
            assert g.bit_generator.state == before


def test_paper_filter_reinitialises_xhat_uniformly_in_workspace():
    sc = scenario(2, filter="paper", N=2000, N0=2000)
    rng = np.random.default_rng(4)
    z = random_belief(sc, rng)
    z = po.Belief(z.x, z.r, z.t, z.xhat, z.P, np.zeros(z.N))
    z1 = resample(z, sc, rng)  # N_eff = N ≤ N0 → triggered, N' = 0 with uniform weights
    assert z1.N == z.N
    lw = np.full(z.N, -np.inf)
    lw[:3] = 0.0  # N_eff = 3: 3 copies of N/3 … and fresh particles for the remainder
    z2 = resample(po.Belief(z.x, z.r, z.t, z.xhat, z.P, lw), sc, rng)
    fresh = z2.xhat[3 * (z.N // 3) :]
    assert len(fresh) == z.N - 3 * (z.N // 3)
    assert np.all(np.linalg.norm(z2.xhat, axis=1)[-len(fresh) :] <= sc.domain.R)


def test_systematic_resampling_is_unbiased():
    sc = scenario(2, resampling="systematic", N=50, N0=50)
    rng = np.random.default_rng(5)
    z = random_belief(sc, rng)
    w = z.w
    counts = np.zeros(z.N)
    reps = 4000
    for _ in range(reps):
        z1 = resample(z, sc, rng, y=np.zeros(2))
        # identify ancestors by r (continuous, distinct with probability one)
        anc = np.searchsorted(np.sort(z.r), z1.r)
        order = np.argsort(z.r)
        counts += np.bincount(order[anc], minlength=z.N)
    np.testing.assert_allclose(counts / reps, w * z.N, atol=0.05 + 0.05 * w.max() * z.N)


def test_jitter_and_fresh_keep_theta_in_domain_and_unfreeze():
    sc = scenario(2, jitter=0.5, fresh=0.2, N=200, N0=100)
    rng = np.random.default_rng(6)
    z = random_belief(sc, rng)
    lw = np.full(z.N, -np.inf)
    lw[0] = 0.0  # one particle holds all the mass: the paper scheme would clone it N times
    zf = po.Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
    z1 = resample(zf, sc, rng, y=np.zeros(2))
    assert np.all(sc.domain.contains(z1.x, z1.r, z1.t))
    assert distinct_count(z1) == z1.N  # jitter makes every copy distinct
    frozen = resample(zf, scenario(2, N=200, N0=100), rng, y=np.zeros(2))
    assert distinct_count(frozen) == 1 and neff_distinct(frozen) == pytest.approx(1.0)


def test_freeze_diagnostic_sums_identical_theta():
    sc = scenario(2)
    rng = np.random.default_rng(8)
    z = random_belief(sc, rng)
    x = np.repeat(z.x[:4], 10, axis=0)
    r = np.repeat(z.r[:4], 10)
    t = np.repeat(z.t[:4], 10)
    zz = po.Belief(x, r, t, z.xhat, z.P, np.zeros(40))
    assert distinct_count(zz) == 4
    assert neff_distinct(zz) == pytest.approx(4.0)


def test_step_is_reproducible_with_seeded_generator():
    sc = scenario(2, filter="paper", resampling="systematic", jitter=0.1)
    z0 = random_belief(sc, np.random.default_rng(9))
    outs = []
    for _ in range(2):
        rng = np.random.default_rng(123)
        z = z0
        for k in range(15):
            z = step_detailed(z, np.array([0.1 * k, 0.0]), sc, rng).belief
        outs.append(z)
    for name in ("x", "r", "t", "xhat", "P", "logw"):
        assert np.array_equal(getattr(outs[0], name), getattr(outs[1], name))


def test_bad_inputs_are_named():
    sc = scenario(2)
    z = random_belief(sc, np.random.default_rng(10))
    with pytest.raises(po.ParameterError, match="rng"):
        predict(z, scenario(2, filter="paper"), rng=None)
    pred = predict(z, sc)
    with pytest.raises(po.ParameterError, match="y"):
        update(z, pred, np.array([np.nan, 0.0]), sc)
    with pytest.raises(po.ParameterError, match="y"):
        update(z, pred, np.zeros(3), sc)
    with pytest.raises(po.ParameterError, match="z.n"):
        predict(z, scenario(3))
    zs = update(z, pred, np.zeros(2), sc)
    lw = np.full(z.N, -np.inf)
    lw[0] = 0
    with pytest.raises(po.ParameterError, match="y"):
        resample(po.Belief(z.x, z.r, z.t, z.xhat, z.P, lw), sc, np.random.default_rng(0))
    assert zs.N == z.N


@pytest.mark.parametrize("threaded", [False, True])
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("filt", ["consistent", "paper"])
def test_fused_kernels_equal_numpy_reference(n, filt, threaded, monkeypatch):
    from pcbfopt._compiled import observer as _kernels
    from pcbfopt.observer.filter import _predict_numpy, _update_numpy

    if not _kernels.HAVE_NUMBA:
        pytest.skip("numba not installed: only the numpy path exists")
    if threaded:
        monkeypatch.setattr(_kernels, "PARALLEL_MIN_N", 0)
    sc = scenario(n, filter=filt, N=500, N0=250)
    rng = np.random.default_rng(11)
    z = random_belief(sc, rng)
    xi = rng.normal(size=(z.N, n)) if filt == "paper" else None
    ref = _predict_numpy(z, sc, xi)
    a, M, c, (scale, e), Sinv = _kernels.predict_fused(
        z.x,
        z.r,
        z.t,
        z.xhat,
        z.P,
        sc.dt,
        sc.dbar,
        sc.domain.R,
        (sc.observer.sigma * sc.dbar) ** 2,
        sc.Delta,
        filt == "paper",
        xi,
    )
    # P⁻ is kept as scale·P + e I (not formed); formed, it is the reference's
    Pm = ScaledPrior(z.P, scale, e).array()
    for got, want in ((a, ref.a), (M, ref.M), (c, ref.c), (Pm, ref.Pminus), (Sinv, ref.Sinv)):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    y = rng.normal(size=n)
    want = _update_numpy(z, ref, y)
    # P⁻ given (scale 1) or as predict keeps it (z.P, scale, e); P♯ as P⁻ − KP⁻ (any Δ) and as
    # KΔ (diagonal Δ, the scenario's)
    assert not np.any(sc.Delta - np.diag(np.diag(sc.Delta)))
    for Delta in (None, sc.Delta):
        for args in ((ref.Pminus, ref.Sinv, z.logw, y, Delta),
                     (z.P, ref.Sinv, z.logw, y, Delta, scale, e)):  # fmt: skip
            fused = _kernels.update_fused(ref.a, ref.M, ref.c, *args)
            for got, w in zip(fused, want, strict=True):
                np.testing.assert_allclose(got, w, rtol=1e-10, atol=1e-12)


def test_prediction_forms_its_prior_covariance_when_read():
    """predict's fused path keeps P⁻ = s P + e I unformed (a ScaledPrior); reading Pminus
    forms it (the numpy reference's P⁻), update gives the same belief whether or not it was
    read, and a Prediction with an explicit P⁻ (or dataclasses.replace) updates alike."""
    import dataclasses

    from pcbfopt.observer.filter import _predict_numpy

    sc = scenario(3, N=300, N0=150)
    z = random_belief(sc, np.random.default_rng(12))
    y = np.array([0.1, -0.2, 0.3])
    p1, p2 = predict(z, sc), predict(z, sc)
    from pcbfopt._compiled import observer as _kernels

    if _kernels.enabled():
        assert isinstance(p1.prior, ScaledPrior)
    u1 = update(z, p1, y, sc)
    np.testing.assert_allclose(p2.Pminus, _predict_numpy(z, sc, None).Pminus, rtol=1e-13)
    u2 = update(z, p2, y, sc)  # after the read
    for f in ("xhat", "P", "logw"):
        np.testing.assert_array_equal(getattr(u1, f), getattr(u2, f))
    p3 = dataclasses.replace(p1, a=p1.a.copy())  # the same ScaledPrior, its array formed
    p4 = Prediction(p1.a, p1.M, p1.c, p1.Pminus.copy(), p1.Sinv, p1.filter)  # the array
    for p in (p3, p4):
        u = update(z, p, y, sc)
        for f in ("xhat", "P", "logw"):
            np.testing.assert_allclose(getattr(u, f), getattr(u1, f), rtol=1e-12, atol=1e-15)


def test_parallel_threshold_from_environment(monkeypatch):
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setenv("PCBFOPT_PARALLEL_MIN_N", "12345")
    assert _kernels._parallel_min_n() == 12345
    monkeypatch.setenv("PCBFOPT_PARALLEL_MIN_N", "many")
    with pytest.raises(po.ParameterError, match="PCBFOPT_PARALLEL_MIN_N"):
        _kernels._parallel_min_n()
    monkeypatch.delenv("PCBFOPT_PARALLEL_MIN_N")
    monkeypatch.setattr(_kernels.os, "cpu_count", lambda: 2)
    assert _kernels._parallel_min_n() > 10**12  # serial on small machines
    monkeypatch.setattr(_kernels.os, "cpu_count", lambda: 16)
    assert _kernels._parallel_min_n() == 1_000_000


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), N=st.integers(1, 300), blocks=st.integers(1, 40))
def test_paper_copies_order_is_the_full_stable_sort(seed, N, blocks):
    """The partition-based selection equals the first N_eff entries of a full stable
    descending sort, ties (clones share a weight) included."""
    from pcbfopt.observer.filter import top_weights

    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.ones(min(blocks, N)) * 0.5)[rng.integers(0, min(blocks, N), N)]
    w /= w.sum()
    neff = effective_sample_size(w)
    idx, counts = paper_copies(w, N)
    want = np.argsort(-w, kind="stable")[:neff]
    np.testing.assert_array_equal(idx, want)
    weff = w[want].sum()
    np.testing.assert_array_equal(counts, np.floor((1 + 1e-12) * w[want] * N / weff))
    for k in (1, max(1, N // 3), N):
        np.testing.assert_array_equal(top_weights(w, k),
                                      np.sort(np.argsort(-w, kind="stable")[:k]))  # fmt: skip
