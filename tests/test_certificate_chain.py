"""The certificate chain of Lemma 1 (method.md §4, §5) term by term,
against independent computations.

Every term of Δ_b is recomputed here from the belief and the scenario alone, with a
**non-diagonal** Δ (so ‖Δ‖ is not an entry of Δ, and the largest eigenvalue differs from the
smallest):

- κ_n(δ1) = sqrt(‖Δ‖(n + 2 sqrt(n log(1/δ1)) − 2 log δ1)) with ‖Δ‖ = np.linalg.norm(Δ, 2), and
  e = d̄Δt + κ_n;
- the cloud (the a_j with w_j > 0), its diameter D by brute force over all pairs, ρ_c as the
  largest distance from the reported centre ȳ;
- ψ = B(z, ȳ) by a per-particle loop with scipy's Gaussian log-density N(y; a_j, P⁻_j + Δ);
- m = max_j ‖M_j‖ and dM = 2 max_j ‖M_j − M_1‖ with M_j = (P⁻_j + Δ)⁻¹ (np.linalg.inv,
  np.linalg.norm(·, 2)); L = D/λ_min(Δ) in mode paper;
- c_B from method.md §4.7 (1 for the sound and joint kinds in mode sound, 3 otherwise);
- G⁻¹ by a root finder (scipy.optimize.brentq), not the closed form.

From these: A1, B1, Δ_b (at μ, at u), ρ_priv and the step program's privacy ball. A last test
builds a two-particle belief where Lemma 1's sound bound is nearly attained, so a bound that is
too large (c_B = 3 where 1 is due) or too small (e without κ) is caught.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import logsumexp
from scipy.stats import chi2, multivariate_normal

from pcbfopt.leakage.bounds import barrier
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict, step, update
from pcbfopt.params import lambda_gain
from pcbfopt.pcbf import lemma1
from pcbfopt.pcbf import step as pcbf_step
from pcbfopt.program.builder import build_step
from pcbfopt.scenario import Scenario

# non-diagonal, eigenvalues ≈ 0.0234 and 0.1466 (2-D); ≈ 0.0265 … 0.1688 (3-D)
DELTA = {
    2: np.array([[0.06, 0.05], [0.05, 0.11]]),
    3: np.array([[0.06, 0.05, 0.01], [0.05, 0.11, -0.03], [0.01, -0.03, 0.05]]),
}


def make_state(n, seed, N=80, N0=1, steps=6, zero=4, **privacy):
    """A belief after a few tracking steps under a non-diagonal Δ, some weights set to 0."""
    Delta = DELTA[n]
    sc = Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.5] * (n - 2)},
        task={"goal": [6.0, 4.0] + [1.0] * (n - 2)},
        observer={"N": N, "N0": N0, "Delta": Delta.tolist(), "P0": Delta.tolist(),
                  "filter": "consistent"},
        privacy=privacy,
    )
    rng = np.random.default_rng(seed)
    z = Belief.initial(sc, sc.agent.x0, rng)
    x = sc.agent.x0.copy()
    Lc = np.linalg.cholesky(Delta)
    for k in range(steps):
        x = sc.reference((k + 1) * sc.dt) + 0.02 * rng.standard_normal(n)
        z = step(z, x + Lc @ rng.standard_normal(n), sc, rng)
    lw = z.logw.copy()
    lw[rng.choice(N, zero, replace=False)] = -np.inf
    z = Belief(z.x, z.r, z.t, z.xhat, z.P, lw)
    return sc, z, predict(z, sc, rng), x, steps * sc.dt


# ----------------------------------------------------------------------------- references
def kappa_ref(delta1, Delta, n):
    lam = np.linalg.norm(Delta, 2)
    return math.sqrt(lam * (n + 2 * math.sqrt(n * math.log(1 / delta1)) - 2 * math.log(delta1)))


def e_ref(sc):
    return sc.dbar * sc.dt + kappa_ref(sc.privacy.delta1, sc.Delta, sc.n)


def support(z):
    return [j for j in range(z.N) if z.w[j] > 0]


def diameter_ref(pts):
    return max(float(np.linalg.norm(p - q)) for p in pts for q in pts)


def psi_ref(z, pred, sc, y, mode):
    """B(z, y) = max(|log max_j r_j|, |log min_j r_j|) over w_j > 0, particle by particle."""
    sup = support(z)
    if mode == "paper":
        ell = [multivariate_normal.logpdf(y, z.xhat[j], sc.Delta) for j in sup]
    else:
        ell = [multivariate_normal.logpdf(y, pred.a[j], pred.Pminus[j] + sc.Delta) for j in sup]
    ell = np.array(ell)
    lr = ell - logsumexp(np.log(z.w[sup]) + ell)
    return max(abs(lr.max()), abs(lr.min()))


def curvature_ref(z, pred, sc):
    sup = support(z)
    M = [np.linalg.inv(pred.Pminus[j] + sc.Delta) for j in sup]
    m = max(np.linalg.norm(Mj, 2) for Mj in M)
    dM = 2 * max(np.linalg.norm(Mj - M[0], 2) for Mj in M)
    return m, dM


def g_inverse_ref(v, k, dM):
    """The s ≥ 0 with k s + dM s²/2 = v, by bisection (brentq), v ≥ 0."""
    if v == 0:
        return 0.0
    hi = 1.0
    while k * hi + 0.5 * dM * hi * hi < v:
        hi *= 2.0
    return brentq(lambda s: k * s + 0.5 * dM * s * s - v, 0.0, hi, xtol=1e-15, rtol=1e-14)


def chain_ref(sc, z, pred, x, t, c, mode):
    """Every term of Lemma 1 recomputed; ȳ (the exact MEB centre) is taken from ``c``."""
    ybar = np.asarray(c.chebyshev_center)
    pts = [z.xhat[j] if mode == "paper" else pred.a[j] for j in support(z)]
    D = diameter_ref(pts)
    rho_c = max(float(np.linalg.norm(p - ybar)) for p in pts)
    psi = psi_ref(z, pred, sc, ybar, mode)
    if mode == "paper":
        k, dM = D / np.linalg.eigvalsh(sc.Delta)[0], 0.0
    else:
        m, dM = curvature_ref(z, pred, sc)
        k = m * D + dM * rho_c
    cB = 3 if (mode == "paper" or c.bound == "paper") else 1
    xq = sc.reference(t + sc.dt)
    return dict(ybar=ybar, D=D, rho_c=rho_c, psi=psi, k=k, dM=dM, cB=cB, e=e_ref(sc),
                Dq=float(np.linalg.norm(xq - ybar)), xq=xq,
                g=lambda s: k * s + 0.5 * dM * s * s)


STATES = [(2, 0), (2, 1), (3, 2)]


# ----------------------------------------------------------------------------- κ_n
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("d1", [0.2, 0.01, 1e-4])
def test_kappa_with_a_non_diagonal_Delta(n, d1) -> None:
    """κ_n(δ1) of method.md §4.5 with ‖Δ‖ the spectral norm; it bounds ‖ξ‖, ξ ~ N(0, Δ), at 1 − δ1:
    ‖ξ‖² ≤ ‖Δ‖ χ²_n, so κ²/‖Δ‖ ≥ the χ²_n quantile, and by Monte Carlo."""
    D = DELTA[n]
    kap = lemma1.kappa_n(d1, D, n)
    assert kap == pytest.approx(kappa_ref(d1, D, n), rel=1e-13)
    assert kap**2 / np.linalg.norm(D, 2) >= chi2.ppf(1 - d1, n)
    xi = np.random.default_rng(4).multivariate_normal(np.zeros(n), D, size=20000)
    assert np.mean(np.linalg.norm(xi, axis=1) <= kap) >= 1 - d1


# ----------------------------------------------------------------------------- Δ_b, A1, B1
@pytest.mark.parametrize("n,seed", STATES)
def test_every_term_of_the_sound_Delta_b_against_a_loop(n, seed) -> None:
    sc, z, pred, x, t = make_state(n, seed)
    c = pcbf_step.certificates(z, pred, sc, x, t)
    r = chain_ref(sc, z, pred, x, t, c, "sound")
    assert c.mode == "sound" and c.c_B == r["cB"] == 1
    assert c.kappa == pytest.approx(kappa_ref(sc.privacy.delta1, sc.Delta, n), rel=1e-12)
    assert c.e == pytest.approx(r["e"], rel=1e-12)
    assert c.D == pytest.approx(r["D"], rel=1e-12)
    assert c.chebyshev_radius == pytest.approx(r["rho_c"], rel=1e-9)
    assert c.psi == pytest.approx(r["psi"], rel=1e-9, abs=1e-12)
    m, dM = curvature_ref(z, pred, sc)
    assert c.m == pytest.approx(m, rel=1e-9)
    assert c.dM == pytest.approx(dM, rel=1e-7, abs=1e-12 * m)
    assert dM > 1e-3 * m  # the curvatures differ: dM's terms matter here
    assert c.k == c.L == pytest.approx(r["k"], rel=1e-9)
    assert c.D_q == pytest.approx(r["Dq"], rel=1e-12)
    g, e, psi, Dq = r["g"], r["e"], r["psi"], r["Dq"]
    assert c.A1 == pytest.approx(psi + g(e), rel=1e-9)
    assert c.B1 == pytest.approx(g(Dq + e) - g(e), rel=1e-9)
    assert c.Delta_b == pytest.approx(psi + g(Dq + e), rel=1e-9)  # at u_t (μ = 0)
    for mu in (0.3, 0.8, 1.0):
        d = pcbf_step.certificates(z, pred, sc, x, t, mu=mu)
        assert d.Delta_b == pytest.approx(psi + g((1 - mu) * Dq + e), rel=1e-9), mu
    rng = np.random.default_rng(seed)
    u = np.asarray(c.u_t) + rng.normal(size=n)
    d = pcbf_step.certificates(z, pred, sc, x, t, u=u)
    s = float(np.linalg.norm(x + sc.dt * u - r["ybar"]))
    assert d.Delta_b == pytest.approx(psi + g(s + e), rel=1e-9)


@pytest.mark.parametrize("n,seed", STATES[:2])
def test_every_term_of_the_printed_Delta_b_against_a_loop(n, seed) -> None:
    sc, z, pred, x, t = make_state(n, seed)
    c = pcbf_step.certificates(z, pred, sc, x, t, mode="paper", mu=0.35)
    r = chain_ref(sc, z, pred, x, t, c, "paper")
    assert c.c_B == r["cB"] == 3
    assert c.L == pytest.approx(r["k"], rel=1e-12)
    assert c.psi == pytest.approx(r["psi"], rel=1e-9)
    A1 = 3 * (r["psi"] + r["k"] * r["e"])
    B1 = 3 * r["k"] * r["Dq"]
    assert c.A1 == pytest.approx(A1, rel=1e-12)
    assert c.B1 == pytest.approx(B1, rel=1e-12)
    assert c.Delta_b == pytest.approx(0.35 * A1 + 0.65 * B1, rel=1e-12)


# ----------------------------------------------------------------------------- ρ_priv, ball
@pytest.mark.parametrize("n,seed", STATES)
@pytest.mark.parametrize("mode", ["sound", "paper"])
def test_privacy_radius_and_the_step_programs_ball(n, seed, mode) -> None:
    """ρ_priv = G⁻¹((β − Δ_r)/c_B − ψ) − e (method.md §5) with G⁻¹ by a root finder; the program's
    privacy ball is ‖u − u_p‖ ≤ ρ_priv/Δt, its envelope ball ‖u − u_t‖ ≤ (ϱ − d̄Δt)/Δt."""
    sc, z, pred, x, t = make_state(n, seed)
    c = pcbf_step.certificates(z, pred, sc, x, t, mode=mode)
    r = chain_ref(sc, z, pred, x, t, c, mode)
    assert c.Delta_r == 0.0  # N0 = 1: no resampling at z♯(y0)
    # a β whose ball radius is 0.3: β = c_B(ψ + G(0.3 + e)) with the reference e
    beta = r["cB"] * (r["psi"] + r["g"](0.3 + r["e"]))
    sb = sc.with_(privacy={"budget": "beta", "beta": beta})
    d = pcbf_step.certificates(z, pred, sb, x, t, mode=mode)
    v = beta / r["cB"] - r["psi"]
    rho = g_inverse_ref(v, r["k"], r["dM"]) - r["e"]
    assert rho == pytest.approx(0.3, rel=1e-9)
    assert d.privacy_radius == pytest.approx(rho, rel=1e-9)
    # the alpha budget: (1 − α) b(z)
    budget = (1 - sc.privacy.alpha) * c.b
    v = budget / r["cB"] - r["psi"]
    if v >= 0:
        assert c.privacy_radius == pytest.approx(
            g_inverse_ref(v, r["k"], r["dM"]) - r["e"], rel=1e-9, abs=1e-12)
    else:
        assert c.privacy_radius is None
    prog = build_step(z, pred, sc, x, t, privacy="certified", budget="beta", beta=beta,
                      mode=mode)
    assert len(prog.cones) == 2
    priv, env = prog.cones
    assert priv.is_ball and env.is_ball
    np.testing.assert_allclose(-priv.g, (r["ybar"] - x) / sc.dt, rtol=1e-12)
    assert priv.d == pytest.approx(rho / sc.dt, rel=1e-9)
    np.testing.assert_allclose(-env.g, (r["xq"] - x) / sc.dt, rtol=1e-12)
    env_r = sc.envelope(t + sc.dt) - sc.dbar * sc.dt
    assert env.d == pytest.approx(env_r / sc.dt, rel=1e-12)


# ----------------------------------------------------------------------------- near-tight
def two_particle_state(e_scale=1.0):
    """Two particles with equal curvature M: θ_1 = θ* (weight 1e-4) and θ_2 far from θ* in x.
    Their likelihood centres a_1, a_2 are placed along the top eigenvector of M, so at ȳ (the
    midpoint) ψ = 0 and log r_1 grows at the rate m D in that direction: Lemma 1's increment
    bound g(s) = m D s is attained up to log(w_2 + w_1 e^{mDs}) (method.md §4.4, mode sound)."""
    n = 2
    Delta = DELTA[2]
    sc = Scenario.default().with_(
        observer={"N": 2, "N0": 1, "Delta": Delta.tolist(), "filter": "consistent"},
        privacy={"bound": "joint"},
    )
    th = sc.task
    x = np.array([th.x, th.x + np.array([12.0, 9.0])])
    r = np.full(2, th.r)
    tt = np.full(2, th.t)
    P = np.broadcast_to(Delta, (2, n, n)).copy()
    logw = np.log([1e-4, 1.0 - 1e-4])
    probe = predict(Belief(x, r, tt, np.zeros((2, n)), P, logw), sc)
    M = probe.M[0]
    assert np.allclose(probe.M[1], M, rtol=1e-12)
    v = np.linalg.eigh(M)[1][:, -1]
    centre = np.array([1.0, 2.0])
    a = np.array([centre + 0.05 * v, centre - 0.05 * v])  # D = 0.1 along the top eigenvector
    lam = lambda_gain(r, tt, sc.dbar, sc.domain.R)
    f = (sc.dt * lam)[:, None]
    xhat = (a - f * x) / (1.0 - f)  # a = x̂ − Δt λ (x̂ − x) solved for x̂
    z = Belief(x, r, tt, xhat, P, logw)
    pred = predict(z, sc)
    np.testing.assert_allclose(pred.a, a, atol=1e-12)
    return sc, z, pred, centre, v


def test_sound_Delta_b_is_nearly_attained_on_a_two_particle_belief() -> None:
    sc, z, pred, centre, v = two_particle_state()
    x = centre - sc.dt * np.array([0.3, 0.1])
    t = 0.0
    ybar = centre
    u_p = (ybar - x) / sc.dt
    c = pcbf_step.certificates(z, pred, sc, x, t, u=u_p)
    np.testing.assert_allclose(c.chebyshev_center, ybar, atol=1e-12)
    assert c.psi == pytest.approx(0.0, abs=1e-9)
    assert c.dM == pytest.approx(0.0, abs=1e-9 * c.m)
    e = e_ref(sc)
    m = np.linalg.norm(pred.M[0], 2)
    assert c.Delta_b == pytest.approx(m * 0.1 * e, rel=1e-9)  # c_B (ψ + g(‖p − ȳ‖ + e))
    assert c.Delta_b > 2.0  # a few nats: a real drop, not rounding
    # the attained drop at the worst y of the ball B(p, e), p = ȳ (y − p = e v): b(z) − b(z♯(y))
    b0 = barrier(z, sc)
    drops = []
    for s in np.linspace(0.0, 1.0, 11):
        y = ybar + s * e * v
        drops.append(b0 - barrier(update(z, pred, y, sc), sc))
    worst = max(drops)
    assert worst <= c.Delta_b * (1 + 1e-12)  # Lemma 1 holds on the ball ...
    assert c.Delta_b <= 1.05 * worst  # ... and is attained within 5 %
    # and along other directions of the ball the drop is smaller (v is the worst direction)
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.standard_normal(2)
        w /= np.linalg.norm(w)
        assert b0 - barrier(update(z, pred, ybar + e * w, sc), sc) <= worst * (1 + 1e-9)
