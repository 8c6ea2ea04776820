"""Certificates (method.md §4) against independent computations.

References: per-particle Python loops (log r_j, B, ψ, m, dM, copies, A_ν, N', S_ν), scipy's
multivariate normal log-density, np.linalg.norm(·, 2) per matrix, finite differences (∇b♯), the
χ² quantile (κ), scipy.integrate over the ball (E_π[γ_x]) and over the interval (E_π[γ_r,t]),
and the observer's own update/paper_copies and the leakage module's barrier.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.special import logsumexp
from scipy.stats import chi2, multivariate_normal

from pcbfopt import _compiled
from pcbfopt.errors import ParameterError
from pcbfopt.leakage import bounds as leakage
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    effective_sample_size,
    paper_copies,
    predict,
    resample,
    step,
    update,
)
from pcbfopt.pcbf import chebyshev as _cheb
from pcbfopt.pcbf import common, fused, lemma1, lemma2, resampling, sharp, theorem2
from pcbfopt.pcbf import step as pcbf_step
from pcbfopt.scenario import Scenario

SPEC_KEYS = {
    "H_lower", "b", "log_S_x", "log_S_r", "log_S_t", "log_S_joint", "chebyshev_center",
    "chebyshev_radius", "psi", "L", "kappa", "A1", "B1", "Delta_b", "Delta_r", "Delta_tot",
    "alpha", "alpha_thm2", "delta_f", "mu_max", "mu_interval", "privacy_radius",
    "envelope_center", "envelope_radius", "feasible", "reasons", "conditional_on_y0",
}  # fmt: skip


# ----------------------------------------------------------------------------- states
def make_state(n=2, filt="consistent", N=120, N0=60, seed=0, steps=6, obs_std=0.3, zero=3, **obs):
    """A belief after a few tracking steps (diverse weights, P and x̂), some weights set to 0."""
    sc = Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.5] * (n - 2)},
        task={"goal": [6.0, 4.0] + [1.0] * (n - 2)},
        observer={"N": N, "N0": N0, "obs_std": obs_std, "filter": filt, **obs},
    )
    rng = np.random.default_rng(seed)
    z = Belief.initial(sc, sc.agent.x0, rng)
    x = sc.agent.x0.copy()
    for k in range(steps):
        x = sc.reference((k + 1) * sc.dt) + 0.02 * rng.standard_normal(n)
        y = x + obs_std * rng.standard_normal(n)
        z = step(z, y, sc, rng)
    if zero:
        lw = z.logw.copy()
        lw[rng.choice(N, zero, replace=False)] = -np.inf
        z = Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
    pred = predict(z, sc, rng)
    return sc, z, pred, x, steps * sc.dt


STATES = [
    dict(n=2, filt="consistent"),
    dict(n=2, filt="paper", seed=1),
    dict(n=3, filt="consistent", seed=2),
    dict(n=3, filt="paper", seed=3),
]


_STATES_BY_N = {n: make_state(n=n, N=300, N0=150, seed=9) for n in (2, 3)}


@pytest.fixture(params=range(len(STATES)), ids=lambda i: "{n}d-{filt}".format(**STATES[i]))
def state(request):
    return make_state(**STATES[request.param])


# ----------------------------------------------------------------------------- references
def ref_v_sharp(z, pred, sc, y0):
    """log w_j + log p_j(y0) by a per-particle loop with scipy (−inf where w_j = 0)."""
    return np.array([
        z.logw[j] + multivariate_normal.logpdf(y0, pred.a[j], pred.Pminus[j] + sc.Delta)
        if z.logw[j] > -np.inf else -np.inf
        for j in range(z.N)
    ])  # fmt: skip


def ref_log_r(z, pred, sc, y, mode):
    """log r_j(y) by a per-particle loop with scipy's log-density."""
    out = []
    for j in range(z.N):
        if mode == "paper":
            out.append(multivariate_normal.logpdf(y, z.xhat[j], sc.Delta))
        elif pred.filter == "consistent":
            out.append(multivariate_normal.logpdf(y, pred.a[j], pred.Pminus[j] + sc.Delta))
        else:  # the printed posterior likelihood N(y; x̂♯_j(y), Δ)
            K = pred.Pminus[j] @ np.linalg.inv(pred.Pminus[j] + sc.Delta)
            xs = pred.a[j] + K @ (y - pred.a[j])
            out.append(multivariate_normal.logpdf(y, xs, sc.Delta))
    ell = np.array(out)
    w = z.w
    top = max(ell[j] for j in range(z.N) if w[j] > 0)
    den = top + math.log(sum(w[j] * math.exp(ell[j] - top) for j in range(z.N) if w[j] > 0))
    return ell - den


def ref_B(z, pred, sc, y, mode):
    lr = ref_log_r(z, pred, sc, y, mode)
    vals = [lr[j] for j in range(z.N) if z.w[j] > 0]
    return max(abs(max(vals)), abs(min(vals)))


# ----------------------------------------------------------------------------- log r, B, ψ
@pytest.mark.parametrize("mode", ["sound", "paper"])
def test_log_r_and_B_match_a_particle_loop(state, mode) -> None:
    sc, z, pred, x, t = state
    rng = np.random.default_rng(4)
    for _ in range(3):
        y = x + 0.5 * rng.standard_normal(sc.n)
        lr = lemma1.log_r(z, pred, y, sc, mode)
        ref = ref_log_r(z, pred, sc, y, mode)
        np.testing.assert_allclose(lr, ref, rtol=1e-9, atol=1e-9)
        assert lemma1.B(z, pred, y, sc, mode) == pytest.approx(ref_B(z, pred, sc, y, mode),
                                                               rel=1e-9)
    Y = x + rng.standard_normal((4, sc.n))
    np.testing.assert_allclose(lemma1.log_r(z, pred, Y, sc, mode)[2],
                               lemma1.log_r(z, pred, Y[2], sc, mode))


@pytest.mark.parametrize("mode", ["sound", "paper"])
def test_psi_is_B_at_the_chebyshev_centre_of_the_mode_cloud(state, mode) -> None:
    sc, z, pred, x, t = state
    pts = [(z.xhat if mode == "paper" else pred.a)[j] for j in range(z.N) if z.w[j] > 0]
    g = lemma1.chebyshev_cloud(z, pred, mode)
    assert np.max(np.linalg.norm(np.array(pts) - g.center, axis=1)) <= g.radius * (1 + 1e-9)
    assert lemma1.psi(z, pred, sc, mode) == pytest.approx(ref_B(z, pred, sc, g.center, mode),
                                                          rel=1e-9)


# ----------------------------------------------------------------------------- norms, m, dM
@settings(max_examples=40, deadline=None)
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**31 - 1), kind=st.sampled_from("rsid"))
def test_spectral_norms_match_numpy(n, seed, kind) -> None:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(20, n, n)) * 10.0 ** rng.uniform(-3, 3)
    A = A + np.swapaxes(A, 1, 2)
    if kind == "s":  # SPD
        A = A @ np.swapaxes(A, 1, 2)
    if kind == "i":  # nearly isotropic
        A = np.eye(n) * 5.0 + 1e-9 * A
    if kind == "d":  # repeated eigenvalues
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        A = np.stack([Q @ np.diag([2.0] * (n - 1) + [-7.0]) @ Q.T] * 20)
    ref = np.array([np.linalg.norm(a, 2) for a in A])
    np.testing.assert_allclose(lemma1.spectral_norms(A), ref, rtol=1e-9, atol=1e-12 * ref.max())


def test_curvature_bounds_loop(state) -> None:
    sc, z, pred, x, t = state
    sup = [j for j in range(z.N) if z.w[j] > 0]
    m = max(np.linalg.norm(pred.M[j], 2) for j in sup)
    dM = 2 * max(np.linalg.norm(pred.M[j] - pred.M[sup[0]], 2) for j in sup)
    mm, dd = lemma1.curvature_bounds(pred.M, z.support)
    assert mm == pytest.approx(m, rel=1e-12)
    assert dd == pytest.approx(dM, rel=1e-9, abs=1e-12 * m)


# ----------------------------------------------------------------------------- increments
def test_increment_bound_holds_on_random_y(state) -> None:
    """|log r_j(y) − log r_j(ȳ)| ≤ g(‖y − ȳ‖) for every j with w > 0 (mode sound)."""
    sc, z, pred, x, t = state
    g = lemma1.chebyshev_cloud(z, pred, "sound")
    m, dM = lemma1.curvature_bounds(pred.M, z.support)
    k = m * g.diameter + dM * g.radius
    rng = np.random.default_rng(9)
    base = lemma1.log_r(z, pred, g.center, sc, "sound")[z.support]
    for scale in (1e-3, 0.05, 0.5, 3.0, 30.0):
        Y = g.center + scale * rng.standard_normal((40, sc.n))
        lr = lemma1.log_r(z, pred, Y, sc, "sound")[:, z.support]
        s = np.linalg.norm(Y - g.center, axis=1)
        lhs = np.max(np.abs(lr - base), axis=1)
        assert np.all(lhs <= lemma1.increment_bound(s, k, dM) * (1 + 1e-9) + 1e-9)


@settings(max_examples=60, deadline=None)
@given(
    k=st.just(0.0) | st.floats(1e-100, 1e4),
    dM=st.just(0.0) | st.floats(1e-100, 1e4),
    v=st.just(0.0) | st.floats(1e-100, 1e6),
)
def test_increment_inverse_inverts(k, dM, v) -> None:
    s = lemma1.increment_bound_inverse(v, k, dM)
    if k == 0 and dM == 0:
        assert s == math.inf
        return
    assert s >= 0
    assert lemma1.increment_bound(s, k, dM) == pytest.approx(v, rel=1e-9, abs=1e-300)


def test_increment_inverse_edge_cases() -> None:
    assert lemma1.increment_bound_inverse(-1e-12, 1.0, 1.0) is None
    assert lemma1.increment_bound_inverse(0.0, 0.0, 0.0) == math.inf
    assert lemma1.increment_bound_inverse(3.0, 2.0, 0.0) == 1.5
    assert lemma1.increment_bound_inverse(0.0, 2.0, 5.0) == 0.0
    # stable form: no cancellation for tiny v
    assert lemma1.increment_bound_inverse(1e-20, 1.0, 1e6) == pytest.approx(1e-20, rel=1e-12)
    G = lemma1.Increment(2.0, 4.0)
    assert G(1.5) == 2.0 * 1.5 + 2.0 * 1.5**2
    assert G.inverse(G(1.5)) == pytest.approx(1.5)
    assert lemma1.L_paper(np.diag([0.25, 4.0]), 3.0) == pytest.approx(12.0)


# ----------------------------------------------------------------------------- κ
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("d1", [0.5, 0.1, 0.01, 1e-4])
def test_kappa_bounds_the_chi2_quantile(n, d1) -> None:
    D = np.diag([0.3, 2.0, 0.7][:n])
    kap = lemma1.kappa_n(d1, D, n)
    assert kap**2 / 2.0 >= chi2.ppf(1 - d1, n)  # Laurent–Massart ≥ the exact quantile
    assert kap == pytest.approx(
        math.sqrt(2.0 * (n + 2 * math.sqrt(n * math.log(1 / d1)) - 2 * math.log(d1)))
    )
    xi = np.random.default_rng(1).multivariate_normal(np.zeros(n), D, size=20000)
    assert np.mean(np.linalg.norm(xi, axis=1) <= kap) >= 1 - d1


# ----------------------------------------------------------------------------- E_π[γ]
@pytest.mark.parametrize("goal", [[6.0, 4.0], [0.0, 0.0], [10.0, 0.0], [3.0, -2.0]])
def test_E_pi_gamma_x_2d_against_dblquad(goal) -> None:
    sc = Scenario.default().with_(task={"goal": goal}, observer={"sigma_x": 1.3})
    R, c, xs = sc.domain.R, 4 * 1.3**2, np.array(goal)

    def f(yy, xx):
        return math.exp(-((xx - xs[0]) ** 2 + (yy - xs[1]) ** 2) / c) / (math.pi * R**2)

    ref, _ = integrate.dblquad(
        f,
        -R,
        R,
        lambda u: -math.sqrt(R * R - u * u),
        lambda u: math.sqrt(R * R - u * u),
        epsabs=1e-13,
        epsrel=1e-11,
    )
    assert lemma2.E_pi_gamma("x", sc) == pytest.approx(ref, rel=1e-7)


@pytest.mark.parametrize("goal", [[6.0, 4.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 9.5]])
def test_E_pi_gamma_x_3d_against_tplquad(goal) -> None:
    sc = Scenario.default().with_(
        domain={"n": 3, "R": 4.0},
        agent={"x0": [-2.0, -1.0, 0.0]},
        task={"goal": [g * 0.4 for g in goal]},
        observer={"sigma_x": 0.8, "obs_std": 0.05},
    )
    R, c, xs = 4.0, 4 * 0.8**2, 0.4 * np.array(goal)
    vol = 4 / 3 * math.pi * R**3

    def f(zz, yy, xx):
        return math.exp(-((xx - xs[0]) ** 2 + (yy - xs[1]) ** 2 + (zz - xs[2]) ** 2) / c) / vol

    ref, _ = integrate.tplquad(
        f, -R, R,
        lambda u: -math.sqrt(R * R - u * u), lambda u: math.sqrt(R * R - u * u),
        lambda u, v: -math.sqrt(max(R * R - u * u - v * v, 0.0)),
        lambda u, v: math.sqrt(max(R * R - u * u - v * v, 0.0)),
        epsabs=1e-10, epsrel=1e-8,
    )  # fmt: skip
    assert lemma2.E_pi_gamma("x", sc) == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("nu", ["r", "t"])
@pytest.mark.parametrize("sig", [0.05, 0.5, 5.0])
def test_E_pi_gamma_r_t_against_quad(nu, sig) -> None:
    sc = Scenario.default().with_(observer={"sigma_r": sig, "sigma_t": sig})
    d = sc.domain
    lo, hi, star = (d.r_min, d.r_max, 1.0) if nu == "r" else (d.t_min, d.t_max, 10.0)
    ref, _ = integrate.quad(
        lambda v: math.exp(-((v - star) ** 2) / (4 * sig * sig)), lo, hi,
        points=[star], epsabs=0, epsrel=1e-12,
    )  # fmt: skip
    assert lemma2.E_pi_gamma(nu, sc) == pytest.approx(ref / (hi - lo), rel=1e-10)
    assert lemma2.E_pi_gamma("joint", sc) == pytest.approx(
        lemma2.E_pi_gamma("x", sc) * lemma2.E_pi_gamma("r", sc) * lemma2.E_pi_gamma("t", sc),
        rel=1e-14
    )


def test_E_pi_gamma_x_monte_carlo_sanity() -> None:
    sc = Scenario.default()
    x, r, t = sc.domain.sample(np.random.default_rng(0), 200000)
    g = np.exp(leakage.log_kernels(x, r, t, sc)["x"])
    assert lemma2.E_pi_gamma("x", sc) == pytest.approx(g.mean(),
                                                       abs=4 * g.std() / math.sqrt(len(g)))


# ----------------------------------------------------------------------------- Lemma 2
def test_top_copies_equal_paper_copies() -> None:
    rng = np.random.default_rng(0)
    for trial in range(60):
        N = int(rng.integers(2, 200))
        w = rng.random(N) ** rng.uniform(1, 30)
        if trial % 3 == 0:  # ties, also at the N_eff boundary
            w = np.round(w * 4) / 4 + 1e-3
        if trial % 5 == 0:
            w[rng.integers(0, N, size=N // 3)] = 0.0
        w = w / w.sum()
        idx, cnt = paper_copies(w, N)
        sel, cnt2 = resampling._top_copies(w, N)
        a = dict(zip(idx.tolist(), cnt.tolist(), strict=True))
        b = dict(zip(sel.tolist(), cnt2.tolist(), strict=True))
        assert a == b


def ref_Delta_r(z, pred, sc, y0, mode, kind):
    """Lemma 2 from the observer's z♯ and paper_copies, by loops."""
    zs = update(z, pred, y0, sc)
    w = zs.w
    N, N0 = z.N, sc.observer.N0
    neff = int(math.floor((1 + 1e-9) / sum(v * v for v in w)))
    if neff > N0:
        return 0.0, None
    idx, counts = paper_copies(w, N)
    Np = N - int(sum(counts))
    th, ob = sc.task, sc.observer

    def gam(j):
        gx = math.exp(-float(np.sum((z.x[j] - th.x) ** 2)) / (4 * ob.sigma_x**2))
        gr = math.exp(-((z.r[j] - th.r) ** 2) / (4 * ob.sigma_r**2))
        gt = math.exp(-((z.t[j] - th.t) ** 2) / (4 * ob.sigma_t**2))
        return {"x": gx, "r": gr, "t": gt, "joint": gx * gr * gt}

    A = {f: 0.0 for f in ("x", "r", "t", "joint")}
    S = {f: 0.0 for f in A}
    for a, cnt in zip(idx, counts, strict=True):
        for f, v in gam(a).items():
            A[f] += cnt * v
    for j in range(N):
        for f, v in gam(j).items():
            S[f] += w[j] * v
    E = {f: lemma2.E_pi_gamma(f, sc) for f in A}
    d2 = sc.privacy.delta2
    if mode == "paper":
        eps = math.sqrt(math.log(3 / d2) / (2 * N0))
        return sum(
            math.log((A[f] + N0 * (Np / N0 * E[f] + eps)) / (N * S[f])) for f in ("x", "r", "t")
        ), Np
    if kind == "joint":
        f = "joint"
    else:
        c = 1 - math.log(2)
        n = sc.n
        terms = {
            "joint": -(n + 2) / 2 * c - math.log(S["joint"]),
            "x": -n / 2 * c - math.log(S["x"]),
            "r": -c / 2 - math.log(S["r"]),
            "t": -c / 2 - math.log(S["t"]),
        }
        f = max(("joint", "x", "r", "t"), key=lambda k: terms[k])
    eps = math.sqrt(Np * math.log(1 / d2) / (2 * N0 * N0))
    return math.log((A[f] + N0 * (Np / N0 * E[f] + eps)) / (N * S[f])), Np


@pytest.mark.parametrize("mode,kind", [("sound", "sound"), ("sound", "joint"), ("paper", "paper")])
def test_Delta_r_matches_loop(mode, kind) -> None:
    """Against the loop, with N0 = N and with N0 < N (where N and N0 are not interchangeable
    in Lemma 2: the denominator is N S_f(z♯), the fresh mass N' E_π[f], the radius N0 ε)."""
    for N0 in (80, 50):
        hits = 0
        for seed in range(4):
            sc, z, pred, x, t = make_state(N=80, N0=N0, seed=seed, obs_std=0.2)
            y0 = sc.reference(t + sc.dt)
            dr = lemma2.Delta_r(z, pred, sc, y0, mode=mode, bound=kind)
            ref, Np = ref_Delta_r(z, pred, sc, y0, mode, kind)
            assert dr.conditional_on_y0 is True
            assert dr.value == pytest.approx(ref, rel=1e-9, abs=1e-12)
            if dr.triggered:
                hits += 1
                assert dr.N_prime == Np
        assert hits >= 2, N0


def test_Delta_r_zero_without_resampling_and_none_for_jittered_schemes() -> None:
    sc, z, pred, x, t = make_state(N=80, N0=1, seed=0)
    dr = lemma2.Delta_r(z, pred, sc, x, mode="sound")
    assert not dr.triggered and dr.value == 0.0
    for obs in ({"jitter": 0.1}, {"resampling": "systematic", "jitter": 0.1}):
        sc, z, pred, x, t = make_state(N=80, N0=80, seed=0, **obs)
        dr = lemma2.Delta_r(z, pred, sc.with_(privacy={"resampling_bound": "none"}), x,
                            mode="sound")
        assert dr.triggered and dr.value is None and "none" in dr.reason
        dr = lemma2.Delta_r(z, pred, sc, x, mode="sound")  # default: the jittered bound
        assert dr.triggered and dr.value >= 0.0 and dr.resampling_bound == "jitter"
    # systematic without jitter is certified (tests/test_systematic_lemma2.py checks the value)
    for mode in ("sound", "paper"):
        sc, z, pred, x, t = make_state(N=80, N0=80, seed=0, resampling="systematic")
        dr = lemma2.Delta_r(z, pred, sc, x, mode=mode)
        assert dr.triggered and dr.reason is None and math.isfinite(dr.value)
        assert dr.N_prime == 0


def test_Delta_r_with_fresh_fraction_counts_the_observers_slots() -> None:
    sc, z, pred, x, t = make_state(N=80, N0=80, seed=1, fresh=0.25)
    y0 = sc.reference(t + sc.dt)
    dr = lemma2.Delta_r(z, pred, sc, y0, mode="sound")
    zs = update(z, pred, y0, sc)
    z1 = resample(zs, sc, np.random.default_rng(0), y=y0)
    # the observer's fresh particles are the slots after the copies: count the non-copies
    idx, counts = paper_copies(zs.w, z.N)
    n_copy = min(int(counts.sum()), z.N - round(0.25 * z.N))
    assert dr.N_prime == z.N - n_copy
    assert z1.N == z.N


# ----------------------------------------------------------------------------- b♯ and ∇b♯
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
def test_barrier_sharp_matches_update_and_barrier(state, kind, compiled, monkeypatch) -> None:
    """Both paths of b♯ (the compiled pass of the sampled draws, its numpy reference) against
    the observer's own update and the barrier of the updated belief."""
    if compiled and not _compiled.ENABLED:
        pytest.skip("the compiled passes are off")
    monkeypatch.setitem(_compiled.FORCED, "sampled", compiled)
    sc, z, pred, x, t = state
    rng = np.random.default_rng(2)
    Y = x + 0.3 * rng.standard_normal((5, sc.n))
    got = sharp.barrier_sharp(z, pred, Y, sc, kind=kind)
    for k in range(5):
        ref = leakage.barrier(update(z, pred, Y[k], sc), sc, kind=kind)
        assert got[k] == pytest.approx(ref, rel=1e-10, abs=1e-10)
    assert sharp.barrier_sharp(z, pred, Y[1], sc, kind=kind) == pytest.approx(got[1])


@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
def test_barrier_sharp_gradient_finite_differences(state, kind) -> None:
    sc, z, pred, x, t = state
    rng = np.random.default_rng(3)
    Y = x + 0.3 * rng.standard_normal((4, sc.n))
    G = sharp.barrier_sharp_gradient(z, pred, Y, sc, kind=kind)
    h = 1e-6
    for k in range(4):
        fd = np.empty(sc.n)
        for i in range(sc.n):
            e = np.zeros(sc.n)
            e[i] = h
            fd[i] = (
                sharp.barrier_sharp(z, pred, Y[k] + e, sc, kind=kind)
                - sharp.barrier_sharp(z, pred, Y[k] - e, sc, kind=kind)
            ) / (2 * h)
        np.testing.assert_allclose(G[k], fd, rtol=1e-5, atol=1e-5 * (1 + np.abs(fd).max()))
    np.testing.assert_allclose(sharp.barrier_sharp_gradient(z, pred, Y[0], sc, kind=kind), G[0])


# ----------------------------------------------------------------------------- fused pass
def _cloud():
    """The compiled cloud pass (these tests compare it with its numpy reference)."""
    k = fused.cloud_kernels()
    if k is None:
        pytest.skip("the compiled passes are off (PCBFOPT_NO_NUMBA or no numba)")
    return k


@pytest.mark.parametrize("chunk", [4096, 37])
@pytest.mark.parametrize("mode", ["sound", "paper"])
def test_fused_pass_equals_numpy_reference(state, mode, chunk, monkeypatch) -> None:
    """One chunk (chunk 0's two sweeps) or many (the one-sweep chunks), both modes."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setattr(_kernels, "CHUNK", chunk)
    sc, z, pred, x, t = state
    ybar = lemma1.chebyshev_cloud(z, pred, mode).center
    y0 = sc.reference(t + sc.dt)
    a = fused._stats_numpy(z, pred, sc, ybar, y0, mode)
    b = fused._stats_numba(z, pred, sc, ybar, y0, mode, int(np.argmax(z.support)), False,
                               _cloud())
    for f in ("lse_w", "log_r_max", "log_r_min", "m", "dM", "sum_w2_sharp", "lse_sharp"):
        assert getattr(b, f) == pytest.approx(getattr(a, f), rel=1e-10, abs=1e-10), f
    for nu in ("x", "r", "t", "joint"):
        assert b.log_S[nu] == pytest.approx(a.log_S[nu], rel=1e-10, abs=1e-10)
        assert b.log_S_sharp[nu] == pytest.approx(a.log_S_sharp[nu], rel=1e-10, abs=1e-10)
    assert a.n_support == b.n_support == int(z.support.sum())
    zs = update(z, pred, y0, sc)
    ws = zs.w
    assert a.sum_w2_sharp == pytest.approx(float(ws @ ws), rel=1e-10)
    ref_S = leakage.log_S(zs, sc)
    for use in (True, False):  # z♯(y0): weights, Σw², log S against the observer and leakage
        monkeypatch.setitem(_compiled.FORCED, "cloud", use)
        sh = lemma2._sharp(z, pred, sc, y0)
        np.testing.assert_allclose(sh.w, ws, rtol=1e-9, atol=1e-300)
        assert sh.sum_w2 == pytest.approx(float(ws @ ws), rel=1e-10)
        assert math.floor((1 + 1e-9) / sh.sum_w2) == effective_sample_size(zs)
        for nu in ("x", "r", "t", "joint"):
            assert sh.log_S[nu] == pytest.approx(ref_S[nu], rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("threaded", [False, True])
def test_fused_pass_chunked_threaded_and_curvature_norms_match_a_loop(threaded, monkeypatch):
    """Many chunks (threaded or not): the fused pass against the numpy reference, and its
    pruned curvature norms against numpy's eigenvalues particle by particle."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setattr(_kernels, "CHUNK", 37)
    if threaded:
        monkeypatch.setattr(_kernels, "PARALLEL_MIN_N", 0)
    for n in (2, 3):
        sc, z, pred, x, t = make_state(n=n, N=700, N0=350, seed=5)
        ybar = lemma1.chebyshev_cloud(z, pred, "sound").center
        y0 = sc.reference(t + sc.dt)
        a = fused._stats_numpy(z, pred, sc, ybar, y0, "sound")
        j1 = int(np.argmax(z.support))
        b = fused._stats_numba(z, pred, sc, ybar, y0, "sound", j1, False, _cloud())
        s = z.support
        Ms = 0.5 * (pred.M + np.swapaxes(pred.M, 1, 2))[s]
        m_loop = max(np.abs(np.linalg.eigvalsh(Mj)).max() for Mj in Ms)
        d_loop = max(np.abs(np.linalg.eigvalsh(Mj - Ms[0])).max() for Mj in Ms)
        assert b.m == pytest.approx(m_loop, rel=1e-12)
        assert b.dM == pytest.approx(2.0 * d_loop, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(b.v_sharp, ref_v_sharp(z, pred, sc, y0), rtol=1e-12)
        assert np.isneginf(b.v_sharp[~s]).all() and (~s).any()
        for f in ("lse_w", "log_r_max", "log_r_min", "sum_w2_sharp", "lse_sharp"):
            assert getattr(b, f) == pytest.approx(getattr(a, f), rel=1e-10, abs=1e-10), f


@settings(max_examples=60, deadline=None)
@given(
    n=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(1, 60),
    dead=st.floats(0.0, 0.9),
    kind=st.sampled_from(["spd", "indefinite", "zero", "equal"]),
)
def test_chunk_curvature_norms_match_eigenvalues(n, seed, m, dead, kind) -> None:
    """The chunk kernel's curvature norms (bounds maximised on their bit patterns, n = 3 exact
    norms pruned by them) against numpy's eigenvalues over the live particles; dead particles
    (w = 0) carry NaN matrices that must not count, and a live non-finite one sets the flag."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import cloud as _cloud

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n, n)) * 10.0 ** rng.uniform(-3, 3)
    if kind == "spd":
        A = A @ np.swapaxes(A, 1, 2)
    elif kind == "zero":
        A[:] = 0.0
    elif kind == "equal":
        A[:] = A[0]
    logw = np.where(rng.random(m) < dead, -np.inf, -1.0)
    logw[rng.integers(m)] = -1.0  # at least one live particle
    A[logw == -np.inf] = np.nan
    live = np.flatnonzero(logw > -np.inf)
    R = A[live[0]]
    o = np.zeros(_cloud._ROW)
    _cloud._chunk_norms(logw, A.reshape(-1), tuple(R.ravel()), (0.0,) * (n * n), o)
    S = 0.5 * (A + np.swapaxes(A, 1, 2))[live]
    m_ref = max(np.abs(np.linalg.eigvalsh(Mj)).max() for Mj in S)
    d_ref = max(np.abs(np.linalg.eigvalsh(Mj - S[0])).max() for Mj in S)
    scale = max(m_ref, 1e-300)
    assert o[_cloud._NRM] == pytest.approx(m_ref, rel=1e-12, abs=1e-13 * scale)
    assert o[_cloud._NRM + 1] == pytest.approx(d_ref, rel=1e-9, abs=1e-12 * scale)
    assert o[_cloud._NRM + 2] == 0.0
    A[live[-1], 0, 0] = np.inf  # a live non-finite matrix: flagged
    _cloud._chunk_norms(logw, A.reshape(-1), tuple(R.ravel()), (0.0,) * (n * n), o)
    assert o[_cloud._NRM + 2] > 0.0


@pytest.mark.parametrize("where", ["first", "later"])
def test_fused_pass_sweeps_a_chunk_again_when_its_terms_overflow(where, monkeypatch) -> None:
    """Chunks after the first are summed at the first chunk's maxima; a chunk whose weights
    exceed them by e^800 (its terms overflow there) is summed again at its own maxima, and the
    result is the numpy reference's (or the first chunk is the light one: nothing overflows,
    and the heavy chunks' sums are taken relative to a shift far below them)."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setattr(_kernels, "CHUNK", 37)
    for n in (2, 3):
        sc, z, pred, x, t = make_state(n=n, N=400, N0=200, seed=6, zero=0)
        lw = z.logw.copy()
        light = slice(0, 37) if where == "first" else slice(37 * 4, 37 * 5)
        lw[light] -= 800.0
        lw -= np.logaddexp.reduce(lw)
        z = Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
        ybar = lemma1.chebyshev_cloud(z, pred, "sound").center
        y0 = sc.reference(t + sc.dt)
        a = fused._stats_numpy(z, pred, sc, ybar, y0, "sound")
        b = fused._stats_numba(z, pred, sc, ybar, y0, "sound", int(np.argmax(z.support)), False,
                               _cloud())
        for f in ("lse_w", "log_r_max", "log_r_min", "m", "dM", "sum_w2_sharp", "lse_sharp"):
            assert getattr(b, f) == pytest.approx(getattr(a, f), rel=1e-10, abs=1e-10), f
        # v from every kind of chunk: chunk 0, the one-sweep chunks, the swept-again chunk
        np.testing.assert_allclose(b.v_sharp, ref_v_sharp(z, pred, sc, y0), rtol=1e-12)
        for nu in ("x", "r", "t", "joint"):
            assert b.log_S[nu] == pytest.approx(a.log_S[nu], rel=1e-10, abs=1e-10)
            assert b.log_S_sharp[nu] == pytest.approx(a.log_S_sharp[nu], rel=1e-10, abs=1e-10)
        assert b.n_support == a.n_support == z.N


@pytest.mark.parametrize("sigma", [0.02, 1.0, 30.0])
def test_fused_pass_kernel_widths_product_and_direct_forms(sigma, monkeypatch) -> None:
    """Narrow kernels (log γ far below 0 at every particle: the kernel families' sums one
    exponential each) and wide ones (the product form E·G): both equal the reference."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setattr(_kernels, "CHUNK", 37)
    for n in (2, 3):
        sc, z, pred, x, t = make_state(n=n, N=500, N0=250, seed=8, sigma_x=sigma,
                                       sigma_r=sigma, sigma_t=sigma)  # fmt: skip
        ybar = lemma1.chebyshev_cloud(z, pred, "sound").center
        y0 = sc.reference(t + sc.dt)
        a = fused._stats_numpy(z, pred, sc, ybar, y0, "sound")
        b = fused._stats_numba(z, pred, sc, ybar, y0, "sound", int(np.argmax(z.support)), False,
                               _cloud())
        for f in ("lse_w", "log_r_max", "log_r_min", "sum_w2_sharp", "lse_sharp"):
            assert getattr(b, f) == pytest.approx(getattr(a, f), rel=1e-10, abs=1e-10), f
        for nu in ("x", "r", "t", "joint"):
            assert b.log_S[nu] == pytest.approx(a.log_S[nu], rel=1e-10, abs=1e-10)
            assert b.log_S_sharp[nu] == pytest.approx(a.log_S_sharp[nu], rel=1e-10, abs=1e-10)


def test_fused_pass_flags_a_non_finite_particle_in_a_later_chunk(monkeypatch) -> None:
    """A later chunk (summed in one sweep) with a NaN at a particle of w = 0 falls back to the
    reference, and with an inf at a particle of w > 0 is an error, as in the first chunk."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setattr(_kernels, "CHUNK", 37)
    sc, z, pred, x, t = make_state(n=2, N=300, N0=150, seed=2, zero=0)
    lw = z.logw.copy()
    lw[200] = -np.inf
    z = Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
    ybar = lemma1.chebyshev_cloud(z, pred, "sound").center
    y0 = sc.reference(t + sc.dt)
    a = pred.a.copy()
    a[200] = np.nan
    bad = dataclasses.replace(pred, a=a)
    got = fused._stats_numba(z, bad, sc, ybar, y0, "sound", 0, False, _cloud())
    want = fused._stats_numpy(z, pred, sc, ybar, y0, "sound")
    assert got.log_S_sharp["joint"] == pytest.approx(want.log_S_sharp["joint"], rel=1e-10)
    assert got.log_r_min == pytest.approx(want.log_r_min, rel=1e-10)
    c = pred.c.copy()
    c[150] = np.inf
    with pytest.raises(ParameterError, match="non-finite"):
        fused._stats_numba(z, dataclasses.replace(pred, c=c), sc, ybar, y0, "sound", 0, False,
                           _cloud())


def test_fused_pass_falls_back_when_a_dead_particle_is_not_finite() -> None:
    """A particle with w = 0 and a NaN likelihood is dropped, as by the reference."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    sc, z, pred, x, t = make_state(n=2, N=200, N0=100, seed=2)
    j = int(np.flatnonzero(~z.support)[0])
    a = pred.a.copy()
    a[j] = np.nan
    bad = type(pred)(a=a, M=pred.M, c=pred.c, prior=pred.Pminus, Sinv=pred.Sinv,
                     filter=pred.filter)  # fmt: skip
    ybar = lemma1.chebyshev_cloud(z, pred, "sound").center
    y0 = sc.reference(t + sc.dt)
    got = fused._stats_numba(z, bad, sc, ybar, y0, "sound", int(np.argmax(z.support)), False,
                               _cloud())
    want = fused._stats_numpy(z, pred, sc, ybar, y0, "sound")
    assert got.log_S_sharp["joint"] == pytest.approx(want.log_S_sharp["joint"], rel=1e-10)
    assert got.sum_w2_sharp == pytest.approx(want.sum_w2_sharp, rel=1e-10)


def test_log_kernel_sums_match_logsumexp() -> None:
    """The copies' kernel sums (Lemma 2's A_ν) against scipy's logsumexp of the kernel matrix."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import cloud as _cloud

    for n in (2, 3):
        sc, z, pred, x, t = make_state(n=n, N=300, N0=150, seed=3)
        rng = np.random.default_rng(4)
        idx = np.sort(rng.choice(z.N, 120, replace=False))
        lc = np.log(rng.integers(1, 9, 120).astype(float))
        th, ob = sc.task, sc.observer
        got = _cloud.log_kernel_sums(lc, idx, z.x, z.r, z.t, th.x, th.r, th.t,
                                     *fused._log_kernel_coefs(ob))  # fmt: skip
        L = leakage.log_kernel_matrix(z.x[idx], z.r[idx], z.t[idx], sc)
        want = logsumexp(lc[None, :] + L, axis=1)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        assert np.all(_cloud.log_kernel_sums(lc[:0], idx[:0], z.x, z.r, z.t, th.x, th.r, th.t,
                                             -1.0, -1.0, -1.0) == -np.inf)  # fmt: skip


@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]), ties=st.booleans(),
       frac=st.floats(0.01, 1.0))
@settings(max_examples=40, deadline=None)
def test_copies_kernel_sums_match_paper_copies_and_logsumexp(seed, n, ties, frac) -> None:
    """The fused copies of Lemma 2 (set, counts, A_ν) against the observer's paper_copies (a
    stable sort) and scipy's logsumexp over the kernel matrix, ties at the threshold included."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import cloud as _cloud

    sc, z, pred, x, t = _STATES_BY_N[n]
    rng = np.random.default_rng(seed)
    w = rng.random(z.N) ** 3
    if ties:
        w = np.round(w * 8) / 8  # many equal weights, some zero
    w[rng.integers(z.N)] = 1.0
    w = w / w.sum()
    k = max(1, int(frac * z.N))
    th, ob = sc.task, sc.observer
    got = _cloud.copies_kernel_sums(w, k, z.N, z.x, z.r, z.t, th.x, th.r, th.t,
                                    *fused._log_kernel_coefs(ob))  # fmt: skip
    assert got is not None
    order = np.argsort(-w, kind="stable")[:k]
    counts = np.floor((1.0 + 1e-12) * w[order] * z.N / w[order].sum()).astype(np.int64)
    keep = counts > 0
    L = leakage.log_kernel_matrix(z.x[order[keep]], z.r[order[keep]], z.t[order[keep]], sc)
    want = logsumexp(np.log(counts[keep])[None, :] + L, axis=1)
    assert got[0] == int(counts.sum())
    np.testing.assert_allclose(got[1], want, rtol=1e-12, atol=1e-12)


def test_copies_kernel_sums_hand_over_when_a_kernel_overflows() -> None:
    """A copy whose log-kernel exceeds the heaviest copy's by more than ~709: the fused sums are
    not finite, None is returned, and Δ_r's gathered path gives the logsumexp value."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import cloud as _cloud

    sc, z, pred, x, t = _STATES_BY_N[2]
    sc = sc.with_(observer={"sigma_x": 0.01})
    w = np.full(z.N, 1.0)
    X = z.x.copy()
    X[0] = sc.task.x  # log γ_x = 0 at a copy
    w[1] = 2.0  # the heaviest particle, far from θ*: log γ_x ≈ −2500 · distance²
    X[1] = sc.task.x + 3.0
    w /= w.sum()
    zz = Belief(X, z.r, z.t, z.xhat, z.P, z.logw)
    th, ob = sc.task, sc.observer
    args = (zz.x, zz.r, zz.t, th.x, th.r, th.t, *fused._log_kernel_coefs(ob))
    assert _cloud.copies_kernel_sums(w, z.N, z.N, *args) is None
    Np, log_A = lemma2._paper_copies_log_A(w, zz, sc, z.N)
    counts = np.floor((1.0 + 1e-12) * w * z.N / w.sum())
    L = leakage.log_kernel_matrix(X, zz.r, zz.t, sc)
    keep = counts > 0
    assert Np == z.N - int(counts.sum())
    for nu, q in (("x", 0), ("r", 1), ("t", 2), ("joint", 3)):
        assert log_A[nu] == pytest.approx(logsumexp(np.log(counts[keep]) + L[q][keep]), rel=1e-12)


def test_certificates_numba_and_numpy_paths_agree(state, monkeypatch) -> None:
    sc, z, pred, x, t = state
    for mode in ("sound", "paper"):
        monkeypatch.setitem(_compiled.FORCED, "cloud", False)
        a = pcbf_step.certificates(z, pred, sc, x, t, mode=mode, beta=0.5)
        monkeypatch.setitem(_compiled.FORCED, "cloud", _compiled.ENABLED)
        b = pcbf_step.certificates(z, pred, sc, x, t, mode=mode, beta=0.5)
        a, b = a.to_dict(), b.to_dict()
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float):
                assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-9), k
            elif isinstance(a[k], list) and a[k] and isinstance(a[k][0], float):
                np.testing.assert_allclose(b[k], a[k], rtol=1e-9, atol=1e-9)
            else:
                assert a[k] == b[k], k


# ----------------------------------------------------------------------------- certificates()
def test_certificates_keys_and_consistency(state) -> None:
    sc, z, pred, x, t = state
    d = pcbf_step.certificates(z, pred, sc, x, t, beta=0.7)
    assert SPEC_KEYS <= d.to_dict().keys()
    assert not ({"status", "u", "mu", "backend", "solve_time_s"} & d.to_dict().keys())
    assert json.loads(json.dumps(d.to_dict())) == d.to_dict()  # plain types only
    assert list(d.to_dict()) == [f.name for f in dataclasses.fields(d)]  # method.md §10.4's order
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.Delta_r = 0.0  # a result, not a scratch pad
    d.to_dict()["reasons"].append("x")  # the dict is the caller's: the result is unchanged
    assert "x" not in d.reasons
    assert d.conditional_on_y0 is True
    assert d.mode == "sound" and d.bound == "sound" and d.c_B == 1
    assert d.H_lower == pytest.approx(leakage.lower_bound(z, sc, "sound"), rel=1e-10)
    ls = leakage.log_S(z, sc)
    for nu in ("x", "r", "t", "joint"):
        assert getattr(d, f"log_S_{nu}") == pytest.approx(ls[nu], rel=1e-10, abs=1e-12)
    g = lemma1.chebyshev_cloud(z, pred, "sound")
    np.testing.assert_allclose(d.chebyshev_center, g.center)
    assert d.D == pytest.approx(g.diameter)
    assert d.psi == pytest.approx(ref_B(z, pred, sc, g.center, "sound"), rel=1e-9)
    m, dM = lemma1.curvature_bounds(pred.M, z.support)
    assert d.L == d.k == pytest.approx(m * g.diameter + dM * g.radius, rel=1e-9)
    xq = sc.reference(t + sc.dt)
    np.testing.assert_allclose(d.envelope_center, xq)
    assert d.envelope_radius == pytest.approx(sc.envelope(t + sc.dt) - sc.dbar * sc.dt)
    assert d.D_q == pytest.approx(np.linalg.norm(xq - g.center))
    # default: Δ_b at the tracking control u_t (μ = 0)
    assert d.Delta_b_at == "u_t"
    G = lemma1.Increment(d.k, d.dM)
    assert d.Delta_b == pytest.approx(d.psi + G(d.D_q + d.e), rel=1e-12)
    assert d.A1 == pytest.approx(d.psi + G(d.e), rel=1e-12)
    assert d.A1 + d.B1 == pytest.approx(d.Delta_b, rel=1e-12)
    assert d.Delta_tot == pytest.approx(d.Delta_b + d.Delta_r)
    assert d.delta_f == pytest.approx(1 - 0.99 * 0.99)
    ut = np.asarray(d.u_t)
    e = pcbf_step.certificates(z, pred, sc, x, t, u=ut)
    assert e.Delta_b_at == "u" and e.Delta_b == pytest.approx(d.Delta_b, rel=1e-12)
    f = pcbf_step.certificates(z, pred, sc, x, t, mu=1.0)
    assert f.Delta_b == pytest.approx(d.A1, rel=1e-12)


def test_certificates_paper_mode_as_printed(state) -> None:
    sc, z, pred, x, t = state
    d = pcbf_step.certificates(z, pred, sc, x, t, mode="paper", mu=0.3)
    assert d.mode == "paper" and d.bound == "paper" and d.c_B == 3
    g = lemma1.chebyshev_cloud(z, pred, "paper")
    L = np.linalg.norm(np.linalg.inv(sc.Delta), 2) * g.diameter
    assert d.L == pytest.approx(L, rel=1e-12)
    assert d.psi == pytest.approx(ref_B(z, pred, sc, g.center, "paper"), rel=1e-9)
    assert d.A1 == pytest.approx(3 * (d.psi + L * d.e), rel=1e-12)
    assert d.B1 == pytest.approx(3 * L * d.D_q, rel=1e-12)
    assert d.Delta_b == pytest.approx(0.3 * d.A1 + 0.7 * d.B1, rel=1e-12)
    assert d.H_lower == pytest.approx(leakage.lower_bound(z, sc, "paper"), rel=1e-10)
    assert d.m is None and d.k is None


def test_mode_override_follows_the_bound_default() -> None:
    sc, z, pred, x, t = make_state()
    assert common.bound_kind(sc, "paper") == "paper"
    sj = sc.with_(privacy={"bound": "joint"})
    assert common.bound_kind(sj, "paper") == "joint"
    assert common.bound_kind(sj, "sound", bound="paper") == "paper"
    assert lemma1.c_B("sound", "paper") == 3 and lemma1.c_B("sound", "joint") == 1
    assert lemma1.c_B("paper", "sound") == 3
    sp = sc.with_(privacy={"mode": "paper"})
    assert pcbf_step.certificates(z, pred, sp, x, t).mode == "paper"
    assert pcbf_step.certificates(z, pred, sp, x, t, mode="sound").bound == "sound"


# ----------------------------------------------------------------------------- Remark 3, §6
def test_mu_max_and_interval_formulas() -> None:
    assert theorem2.mu_max(0.5, 0.1, 0.1, 0.0) == 1.0
    assert theorem2.mu_max(0.5, 0.1, 0.1, 2.0) == pytest.approx(0.245)
    assert theorem2.mu_max(0.005, 0.1, 0.1, 2.0) < 0
    assert theorem2.mu_max(5.0, 0.1, 0.1, 2.0) == 1.0
    assert theorem2.mu_interval(None, 1.0, "sound", Delta_r=0.0, rho_priv=1.0, Dq=1.0) is None
    # sound: μ ≥ 1 − ρ/D_q
    assert theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=0.5, Dq=2.0) == [0.75, 0.9]
    assert theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=3.0, Dq=2.0) == [0.0, 0.9]
    assert theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=-0.1, Dq=2.0) == [1.0, 0.0]
    assert theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=None, Dq=2.0) == [1.0, 0.0]
    lo, hi = theorem2.mu_interval(1.0, 0.6, "sound", Delta_r=0.0, rho_priv=0.2, Dq=2.0)
    assert lo == 0.9 and hi == 0.6  # empty: lo > hi
    # paper as printed: μ(A1 − B1) ≤ β − Δ_r − B1
    assert theorem2.mu_interval(5.0, 1.0, "paper", Delta_r=1.0, A1=6.0, B1=2.0) == [0.0, 0.5]
    assert theorem2.mu_interval(5.0, 1.0, "paper", Delta_r=1.0, A1=2.0, B1=6.0) == [0.5, 1.0]
    assert theorem2.mu_interval(5.0, 1.0, "paper", Delta_r=1.0, A1=3.0, B1=3.0) == [0.0, 1.0]
    assert theorem2.mu_interval(1.0, 1.0, "paper", Delta_r=1.0, A1=3.0, B1=3.0) == [1.0, 0.0]
    # the arguments a mode needs: a ParameterError naming them, not a TypeError on None
    with pytest.raises(ParameterError, match="A1 and B1"):
        theorem2.mu_interval(5.0, 1.0, "paper", Delta_r=1.0, A1=6.0)
    with pytest.raises(ParameterError, match="Dq"):
        theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=0.5)
    # ... only where it is read: ρ_priv = inf allows any μ whatever D_q
    assert theorem2.mu_interval(1.0, 0.9, "sound", Delta_r=0.0, rho_priv=math.inf) == [0.0, 0.9]


def test_sound_mu_interval_is_where_Delta_tot_is_at_most_beta() -> None:
    sc, z, pred, x, t = make_state(obs_std=1.0, N=60, N0=1)
    sc = sc.with_(task={"envelope": {"rho0": 0.9}})
    d = pcbf_step.certificates(z, pred, sc, x, t)
    beta = d.A1 + 0.6 * d.B1  # feasible for μ close enough to 1
    d = pcbf_step.certificates(z, pred, sc, x, t, beta=beta)
    lo, hi = d.mu_interval
    for mu in np.linspace(0, 1, 41):
        Db = pcbf_step.certificates(z, pred, sc, x, t, mu=float(mu)).Delta_b
        inside = lo - 1e-9 <= mu <= hi + 1e-9
        if mu <= d.mu_max:
            assert inside == (Db + d.Delta_r <= beta * (1 + 1e-12)), mu


def test_privacy_radius_is_the_budget_ball() -> None:
    G = lemma1.Increment(3.0, 2.0)
    rho = theorem2.privacy_radius(10.0, 1.0, 2.0, G, 0.1, 1)
    assert lemma1.Delta_b_at(np.array([rho, 0.0]), np.zeros(2), 2.0, G, 0.1, 1) + 1.0 == (
        pytest.approx(10.0)
    )
    assert theorem2.privacy_radius(10.0, 1.0, 2.0, lemma1.Increment(0.0, 0.0), 0.1, 1) == math.inf
    assert theorem2.privacy_radius(2.0, 1.0, 2.0, G, 0.1, 1) is None
    assert theorem2.privacy_radius(10.0, None, 2.0, G, 0.1, 1) is None
    assert theorem2.privacy_radius(3.01, 1.0, 2.0, G, 0.1, 1) < 0


def test_composite_and_horizon_helpers() -> None:
    assert theorem2.delta_f(0.01, 0.02) == pytest.approx(1 - 0.99 * 0.98)
    assert theorem2.alpha_thm2(1.0, 4.0) == pytest.approx(0.75)
    assert theorem2.alpha_thm2(4.0, 4.0) is None
    assert theorem2.alpha_thm2(1.0, None) is None
    d = theorem2.per_step_delta(0.05, 20)
    assert (1 - d) ** 20 == pytest.approx(0.95)
    b, p = theorem2.horizon_guarantee(10.0, [1.0, 2.0, 0.5], 0.01)
    assert b == 6.5 and p == pytest.approx(0.99**3)
    assert theorem2.Delta_tot(1.0, 2.0) == 3.0
    with pytest.raises(ParameterError, match="H"):
        theorem2.per_step_delta(0.1, 0)
    with pytest.raises(ParameterError, match="epsilon"):
        theorem2.per_step_delta(1.5, 3)


def test_feasibility_reasons() -> None:
    sc, z, pred, x, t = make_state(obs_std=0.05)
    d = pcbf_step.certificates(z, pred, sc, x, t, beta=1e-3)
    # tiny Δ: ψ is huge, nothing is certified
    assert "privacy_radius" in d.reasons and not d.feasible
    assert d.privacy_radius is None
    assert "beta_too_small" in d.reasons and "mu_interval_empty" in d.reasons
    # envelope infeasible: ϱ(t1) < d̄Δt
    sc2, z2, pred2, x2, t2 = make_state(obs_std=2.0, N0=1, steps=0, zero=0)
    sc2 = sc2.with_(agent={"dbar": 5.0}, task={"envelope": {"rho0": 0.0}})
    d2 = pcbf_step.certificates(z2, pred2, sc2, x2, 0.0)
    assert "envelope" in d2.reasons and d2.envelope_radius < 0
    assert d2.mu_max < 0 or d2.D_q == 0
    # a generous observation noise and a loose envelope: feasible
    sc3, z3, pred3, x3, t3 = make_state(obs_std=3.0, N0=1, steps=2, zero=0)
    sc3 = sc3.with_(task={"envelope": {"rho0": 0.9}})
    d3 = pcbf_step.certificates(z3, pred3, sc3, x3, t3)
    assert d3.privacy_radius is not None
    if d3.privacy_radius >= 0:
        disjoint = d3.D_q > d3.privacy_radius + d3.envelope_radius
        assert ("balls_disjoint" in d3.reasons) == disjoint
    d4 = pcbf_step.certificates(z3, pred3, sc3, x3, t3, beta=d3.b + 1.0)
    assert "barrier_below_beta" in d4.reasons
    # Lemma 2 does not apply to jittered resampling; it does to systematic without jitter
    sc5, z5, pred5, x5, t5 = make_state(N0=120, resampling="systematic", jitter=0.1)
    sc5n = sc5.with_(privacy={"resampling_bound": "none"})  # (default: pcbf.jitter's bound)
    d5 = pcbf_step.certificates(z5, pred5, sc5n, x5, t5)
    assert d5.resampling_triggered
    assert "Delta_r_uncertified" in d5.reasons and d5.Delta_r is None
    assert d5.Delta_tot is None
    sc6 = sc5.with_(observer={"jitter": 0.0})
    d6 = pcbf_step.certificates(z5, pred5, sc6, x5, t5)
    assert d6.resampling_triggered and "Delta_r_uncertified" not in d6.reasons
    assert d6.Delta_r is not None and d6.Delta_tot == pytest.approx(
        d6.Delta_b + d6.Delta_r
    )


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_before_work() -> None:
    sc, z, pred, x, t = make_state()
    cases = [
        (dict(x=np.zeros(3)), "x"),
        (dict(x=[np.nan, 0.0]), "x"),
        (dict(t=-1.0), "t"),
        (dict(t=float("nan")), "t"),
        (dict(t="soon"), "t"),
        (dict(mode="exact"), "mode"),
        (dict(mu=1.5), "mu"),
        (dict(mu=-0.1), "mu"),
        (dict(u=np.zeros(5)), "u"),
        (dict(y=[1.0]), "y"),
        (dict(beta=0.0), "beta"),
        (dict(beta=-2.0), "beta"),
        (dict(bound="tight"), "bound"),
    ]
    for kw, field in cases:
        args = dict(x=x, t=t)
        args.update(kw)
        with pytest.raises(ParameterError, match=field):
            pcbf_step.certificates(z, pred, sc, **args)
    with pytest.raises(ParameterError, match="pred"):
        pcbf_step.certificates(z, "pred", sc, x, t)
    with pytest.raises(ParameterError, match="z"):
        pcbf_step.certificates(None, pred, sc, x, t)
    with pytest.raises(ParameterError, match="sc"):
        pcbf_step.certificates(z, pred, {}, x, t)
    sc3 = make_state(n=3)[0]
    with pytest.raises(ParameterError, match="z.n"):
        pcbf_step.certificates(z, pred, sc3, x, t)
    other = make_state(N=50, N0=10)[2]
    with pytest.raises(ParameterError, match="pred.a"):
        pcbf_step.certificates(z, other, sc, x, t)
    with pytest.raises(ParameterError, match="delta1"):
        lemma1.kappa_n(1.0, sc.Delta, 2)
    with pytest.raises(ParameterError, match="nu"):
        lemma2.E_pi_gamma("s", sc)
    with pytest.raises(ParameterError, match="y"):
        sharp.barrier_sharp(z, pred, np.zeros((2, 3)), sc)
    with pytest.raises(ParameterError, match="M"):
        lemma1.spectral_norms(np.zeros((3, 4, 4)))


def test_non_finite_prediction_is_rejected(monkeypatch) -> None:
    sc, z, pred, x, t = make_state(zero=0)
    bad = type(pred)(pred.a, pred.M.copy(), pred.c, pred.Pminus, pred.Sinv, pred.filter)
    bad.M[5, 0, 0] = np.nan
    for use in (False, _compiled.ENABLED):
        monkeypatch.setitem(_compiled.FORCED, "cloud", use)
        with pytest.raises(ParameterError, match="non-finite"):
            pcbf_step.certificates(z, bad, sc, x, t)


@pytest.mark.parametrize("n", [2, 3])
def test_top_copies_equal_paper_copies_with_ties(n) -> None:
    """The O(N) copies of Lemma 2 are the observer's (the same set and counts; index order),
    on weights with many exact ties (clones after resampling) and with zero-count particles."""
    rng = np.random.default_rng(8)
    N = 400
    for trial in range(6):
        w = rng.dirichlet(np.ones(N) * 0.3)
        if trial % 2:  # ties: blocks of clones share a weight
            w = np.repeat(w[: N // 8], 8)[:N]
            w /= w.sum()
        idx, counts = resampling._top_copies(w, N)
        ref_idx, ref_counts = paper_copies(w, N)
        order = np.argsort(ref_idx)
        np.testing.assert_array_equal(idx, ref_idx[order])
        np.testing.assert_array_equal(counts, ref_counts[order])


@settings(max_examples=60, deadline=None)
@given(
    N=st.integers(1, 300),
    n=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    dead=st.floats(0.0, 1.0),
    bad=st.sampled_from([None, np.nan, -np.nan, np.inf, -np.inf, 1.7e308, -1.7e308]),
)
def test_support_scan_matches_numpy(N, n, seed, dead, bad) -> None:
    """The certificates' one-pass checks against numpy: first particle with w > 0 (−1 if none),
    all w > 0; and, from the extremes' order keys, every coordinate of the cloud finite (NaN of
    either sign, ±inf, and the largest finite values, which are finite), with the extremes
    themselves those of numpy's argmax/argmin when it is."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import cloud as _cloud

    rng = np.random.default_rng(seed)
    logw = np.where(rng.random(N) < dead, -np.inf, -rng.random(N))
    pts = rng.normal(size=(N, n))
    if bad is not None:
        pts[rng.integers(N), rng.integers(n)] = bad
    j1, every = _cloud.support_scan(logw)
    alive = np.isfinite(logw)
    assert j1 == (int(np.argmax(alive)) if alive.any() else -1)
    assert every == bool(alive.all())
    for nbk in (_compiled.kernels("chebyshev"), None):  # the compiled pass and its reference
        core, finite = _cheb.extremes_and_finite(pts, nbk)
        assert finite == bool(np.isfinite(pts).all())
        if finite:
            assert core == (set(np.argmax(pts, axis=0).tolist())
                            | set(np.argmin(pts, axis=0).tolist()))
