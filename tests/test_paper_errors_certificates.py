"""Known errors of the paper in its certificates (method.md §11.2, §11.3, §11.4, §11.6),
each shown with numbers.

Every check is against an independent computation: Monte Carlo over the agent's disturbance and
the observation noise (E2) or over the resampling's fresh particles (E4), finite differences of
the log-likelihood ratio (E3), a closed form (E6, ψ) and the observer's own steps (E6, Theorem 2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import beta as beta_dist

from pcbfopt.leakage import bounds as leakage
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import log_likelihood, predict, resample, update
from pcbfopt.pcbf import common, lemma1, lemma2, theorem2
from pcbfopt.pcbf import step as pcbf_step
from pcbfopt.scenario import Scenario

DRAWS = 2000


def cp_lower(k: int, n: int) -> float:
    """One-sided 95 % Clopper–Pearson lower bound on a success probability."""
    return 0.0 if k == 0 else float(beta_dist.ppf(0.05, k, n - k + 1))


def cp_upper(k: int, n: int) -> float:
    return 1.0 if k == n else float(beta_dist.ppf(0.95, k + 1, n - k))


def uniform_ball(rng, K, n, radius):
    g = rng.standard_normal((K, n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return g * radius * rng.random(K)[:, None] ** (1.0 / n)


# ----------------------------------------------------------------- method.md §11.2
def through_ybar_state():
    """x_q(t_{k+1}) = ȳ: particle A (θ = θ*) sits at x_q, B and C (far intents) at x_q ± (1, 0).

    The cloud's Chebyshev centre is x_q itself, so D_q = 0, B1 = 0 and the printed Δ_b with
    μ → 0 is ≈ 0, with A1 (the ψ-dependent part) dropped.
    """
    sc = Scenario.default().with_(
        privacy={"mode": "paper", "bound": "paper"}, observer={"N": 3, "N0": 1}
    )
    t = 2.0
    xq = sc.reference(t + sc.dt)
    xhat = np.array([xq, xq + [1.0, 0.0], xq - [1.0, 0.0]])
    z = Belief(
        x=np.array([sc.task.x, [-6.0, -6.0], [-6.0, 6.0]]),
        r=np.array([sc.task.r, 2.0, 0.5]),
        t=np.array([sc.task.t, 20.0, 5.0]),
        xhat=xhat,
        P=np.broadcast_to(sc.observer.P0, (3, 2, 2)).copy(),
        logw=np.full(3, -math.log(3)),
    )
    return sc, z, predict(z, sc), sc.reference(t), t


def observations(sc, x, u, rng, K=DRAWS):
    """y = x + Δt(u + d) + ξ, d uniform in d̄𝔹, ξ ~ N(0, Δ)."""
    d = uniform_ball(rng, K, sc.n, sc.dbar)
    xi = rng.multivariate_normal(np.zeros(sc.n), sc.Delta, size=K)
    return x + sc.dt * (u + d) + xi


def b_from_loglik(z, sc, ell, kind):
    """b(z♯) for a batch of observations, from log-likelihoods ell (K, N), via the leakage
    module's log-sums and bounds (weights w♯ ∝ w e^ℓ)."""
    lS = leakage.log_S_batch(z.logw + ell, leakage.log_kernel_matrix(z.x, z.r, z.t, sc))
    cols = {"x": lS[:, 0], "r": lS[:, 1], "t": lS[:, 2], "joint": lS[:, 3]}
    return leakage.bounds_from_log_S(cols, sc.n, sc.observer.sigma_x)[kind] - sc.privacy.gamma


def b_fixed_xhat(z, sc, Y):
    """b(z♯) under the paper's own reading: weights ∝ w_j N(y; x̂_j, Δ) (kind paper)."""
    Di = np.linalg.inv(sc.Delta)
    d = Y[:, None, :] - z.xhat[None]
    return b_from_loglik(z, sc, -0.5 * np.einsum("kji,il,kjl->kj", d, Di, d), "paper")


def test_E2_printed_Delta_b_fails_where_x_q_passes_through_ybar() -> None:
    sc, z, pred, x, t = through_ybar_state()
    mu = 1e-3
    d = pcbf_step.certificates(z, pred, sc, x, t, mode="paper", mu=mu)
    assert d.bound == "paper" and d.c_B == 3
    assert d.D_q < 1e-12 and d.B1 < 1e-9
    printed = d.Delta_b
    assert printed == pytest.approx(mu * d.A1 + (1 - mu) * d.B1)
    proof = d.A1 + (1 - mu) * d.B1  # what the proof gives for a linear G
    assert printed < 0.01 * proof
    b0 = d.b
    u = np.asarray(d.u_p) * mu + np.asarray(d.u_t) * (1 - mu)
    rng = np.random.default_rng(11)
    Y = observations(sc, x, u, rng)
    # the paper's own likelihood reading: the printed claim fails, the proof's bound holds
    bs = b_fixed_xhat(z, sc, Y)
    k_printed = int(np.sum(bs >= b0 - printed))
    k_proof = int(np.sum(bs >= b0 - proof))
    assert cp_upper(k_printed, DRAWS) < 0.05  # claimed: >= 0.99
    assert cp_lower(k_proof, DRAWS) >= 0.99
    # the filter's real update: the printed claim fails too; the sound Δ_b holds
    for y in Y[:5]:  # the batch form below is the observer's update
        assert leakage.barrier(update(z, pred, y, sc), sc, kind="paper") == pytest.approx(
            b_from_loglik(z, sc, log_likelihood(pred, y[None]), "paper")[0], rel=1e-10
        )
    bs_real = b_from_loglik(z, sc, log_likelihood(pred, Y), "paper")
    assert cp_upper(int(np.sum(bs_real >= b0 - printed)), DRAWS) < 0.05
    ds = pcbf_step.certificates(z, pred, sc, x, t, mode="sound", mu=mu)
    bs_sound = b_from_loglik(z, sc, log_likelihood(pred, Y), "sound")
    assert cp_lower(int(np.sum(bs_sound >= ds.b - ds.Delta_b)), DRAWS) >= 0.99


def test_E2_printed_u_b_lacks_the_one_over_dt() -> None:
    sc, z, pred, x, t = through_ybar_state()
    d = pcbf_step.certificates(z, pred, sc, x, t, mode="paper")
    ybar, xq = np.asarray(d.chebyshev_center), np.asarray(d.envelope_center)
    mu = 0.4
    ours = lemma1.u_b(mu, lemma1.u_p(ybar, x, sc.dt), lemma1.u_t(xq, x, sc.dt))
    np.testing.assert_allclose(x + sc.dt * ours, mu * ybar + (1 - mu) * xq, atol=1e-12)
    printed = mu * lemma1.u_p(ybar, x, sc.dt) + (1 - mu) * (xq - x)  # as printed
    miss = np.linalg.norm(x + sc.dt * printed - (mu * ybar + (1 - mu) * xq))
    assert miss > 0.5 * (1 - mu) * (1 - sc.dt) * np.linalg.norm(xq - x)


# ----------------------------------------------------------------- method.md §11.3
def small_belief(filt, seed=0, N=5, obs_std=0.3):
    sc = Scenario.default().with_(observer={"N": N, "N0": 1, "filter": filt, "obs_std": obs_std})
    rng = np.random.default_rng(seed)
    x, r, t = sc.domain.sample(rng, N)
    xhat = rng.normal(size=(N, 2))
    A = rng.normal(size=(N, 2, 2)) * 0.3
    P = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(2)  # unequal covariances
    z = Belief(x, r, t, xhat, P, np.log(rng.dirichlet(np.ones(N))))
    return sc, z, predict(z, sc, rng)


def fd_grad(f, y, h=1e-6):
    g = np.empty_like(y)
    for i in range(len(y)):
        e = np.zeros_like(y)
        e[i] = h
        g[i] = (f(y + e) - f(y - e)) / (2 * h)
    return g


def test_E3_gradient_formula_exact_for_the_fixed_xhat_likelihood() -> None:
    sc, z, pred = small_belief("consistent")
    Di = np.linalg.inv(sc.Delta)
    for y in (np.array([0.3, -0.2]), np.array([1.5, 2.0])):
        lr = lemma1.log_r(z, pred, y, sc, mode="paper")  # N(y; x̂_j, Δ)
        ell = -0.5 * np.einsum("ji,il,jl->j", y - z.xhat, Di, y - z.xhat)
        ws = np.exp(z.logw + ell - logsumexp(z.logw + ell))
        mu_sharp = ws @ z.xhat
        for j in range(z.N):
            fd = fd_grad(lambda v, j=j: lemma1.log_r(z, pred, v, sc, mode="paper")[j], y)
            np.testing.assert_allclose(fd, Di @ (z.xhat[j] - mu_sharp), rtol=1e-6, atol=1e-6)
        assert lr.shape == (z.N,)


def test_E3_gradient_formula_wrong_for_the_printed_posterior_likelihood() -> None:
    sc, z, pred = small_belief("paper", seed=1, obs_std=0.05)  # p_j(y) = N(y; x̂♯_j(y), Δ)
    Di = np.linalg.inv(sc.Delta)
    y = np.array([0.4, -0.7])
    zs = update(z, pred, y, sc)
    mu_sharp = zs.w @ zs.xhat
    worst = 0.0
    for j in range(z.N):
        fd = fd_grad(lambda v, j=j: lemma1.log_r(z, pred, v, sc, mode="sound")[j], y)
        formula = Di @ (zs.xhat[j] - mu_sharp)  # the paper's formula with the x̂♯ in use
        worst = max(worst, np.linalg.norm(fd - formula) / np.linalg.norm(fd))
        # the exact gradient: −M_j(y − a_j) + Σ_i w♯_i M_i(y − a_i)
        gl = -np.einsum("jik,jk->ji", pred.M, y - pred.a)
        np.testing.assert_allclose(fd, gl[j] - zs.w @ gl, rtol=1e-5, atol=1e-6)
    assert worst > 1.0  # off by more than the gradient itself


def test_E3_no_global_lipschitz_constant_with_unequal_curvatures() -> None:
    sc, z, pred = small_belief("consistent", seed=2)
    g = lemma1.chebyshev_cloud(z, pred, "sound")
    v = np.array([0.6, 0.8])
    norms = []
    for s in (10.0, 100.0, 1000.0):
        y = g.center + s * v
        gl = -np.einsum("jik,jk->ji", pred.M, y - pred.a)
        ws = np.exp(lemma1.log_r(z, pred, y, sc) + z.logw_normalised)
        norms.append(np.max(np.linalg.norm(gl - ws @ gl, axis=1)))
    assert norms[1] > 5 * norms[0] and norms[2] > 5 * norms[1]  # grows linearly in ‖y‖


# ----------------------------------------------------------------- method.md §11.4
def resampling_state(seed=0):
    sc = Scenario.default().with_(
        observer={"N": 200, "N0": 200, "obs_std": 0.2}, privacy={"delta2": 0.05}
    )
    rng = np.random.default_rng(seed)
    x, r, t = sc.domain.sample(rng, 200)
    x[:20] = sc.task.x + 0.5 * rng.standard_normal((20, 2))  # some mass near θ*
    z = Belief(
        x, r, t, np.tile(sc.agent.x0, (200, 1)) + 0.3 * rng.standard_normal((200, 2)),
        np.broadcast_to(sc.observer.P0, (200, 2, 2)).copy(), np.full(200, -math.log(200)),
    )  # fmt: skip
    return sc, z, predict(z, sc), sc.agent.x0, 0.0


@pytest.mark.parametrize("mode", ["paper", "sound"])
def test_E4_lemma2_radius_holds_but_is_conservative(mode) -> None:
    sc, z, pred, x, t = resampling_state()
    y0 = sc.reference(t + sc.dt)
    dr = lemma2.Delta_r(z, pred, sc, y0, mode=mode)
    assert dr.triggered and dr.value is not None
    zs = update(z, pred, y0, sc)
    kind = common.bound_kind(sc, mode)
    b_sharp = leakage.barrier(zs, sc, kind=kind)
    rng = np.random.default_rng(5)
    drops = np.array(
        [
            b_sharp - leakage.barrier(resample(zs, sc, rng, y=y0), sc, kind=kind)
            for _ in range(DRAWS)
        ]
    )
    k = int(np.sum(drops <= dr.value))
    assert cp_lower(k, DRAWS) >= 1 - sc.privacy.delta2  # it holds ...
    q = float(np.quantile(drops, 1 - sc.privacy.delta2))
    spread = float(np.quantile(drops, 0.999) - np.quantile(drops, 0.001))
    assert dr.value - q > 0.5 * spread  # ... with room to spare: conservative, not tight


# ----------------------------------------------------------------- method.md §11.6
@pytest.mark.parametrize("sigma", [0.05, 0.3])
def test_E6_psi_grows_without_limit_with_the_spread(sigma) -> None:
    sc = Scenario.default().with_(observer={"N": 3, "N0": 1, "obs_std": sigma})
    vals = []
    for a in (1.0, 3.0, 10.0):
        a = a * 4 * sigma
        z = Belief(
            x=np.zeros((3, 2)), r=np.ones(3), t=np.full(3, 10.0),
            xhat=np.array([[-a, 0.0], [0.0, 0.0], [a, 0.0]]),
            P=np.broadcast_to(sc.observer.P0, (3, 2, 2)).copy(), logw=np.full(3, -math.log(3)),
        )  # fmt: skip
        pred = predict(z, sc)
        psi = lemma1.psi(z, pred, sc, mode="paper")
        q = a * a / (2 * sigma**2)
        # log r_outer = −q − log((1 + 2e^{−q})/3): ψ = q − log 3 + log(1 + 2e^{−q}) ≈ q − log 3
        assert psi == pytest.approx(q - math.log(3) + math.log1p(2 * math.exp(-q)), rel=1e-9)
        assert psi == pytest.approx(q - math.log(3), rel=1e-3)
        d = pcbf_step.certificates(z, pred, sc, np.zeros(2), 0.0, mode="paper")
        assert d.L == pytest.approx(2 * a / sigma**2, rel=1e-9)
        vals.append((psi, d.L, pcbf_step.certificates(z, pred, sc, np.zeros(2), 0.0).psi))
    psis, Ls, sound = zip(*vals, strict=True)
    assert psis[2] > 50 * psis[0] and Ls[2] > 5 * Ls[0] and sound[2] > 50 * sound[0]


def tight_cloud_state(seed=0, N=60, spread=0.001):
    """A belief whose likelihood centres a_j lie within ~spread of x_q(t_{k+1}) (the goals x_j
    spread over the workspace, x̂_j solved from a_j = x̂_j − Δt λ_j (x̂_j − x_j)): a small cloud,
    so Δ_tot < b(z) and Theorem 2's α = 1 − Δ_tot/β is in (0, 1) at β = b(z)."""
    from pcbfopt.params import lambda_gain

    sc = Scenario.default().with_(observer={"N": N, "N0": 1})
    rng = np.random.default_rng(seed)
    x, r, t = sc.domain.sample(rng, N)
    t0 = 1.0
    c0 = sc.reference(t0 + sc.dt)
    a = c0 + spread * rng.standard_normal((N, 2))
    f = (sc.dt * lambda_gain(r, t, sc.dbar, sc.domain.R))[:, None]
    P = np.broadcast_to(sc.observer.P0, (N, 2, 2)).copy()
    z = Belief(x, r, t, (a - f * x) / (1 - f), P, rng.normal(0.0, 0.5, N))
    pred = predict(z, sc)
    np.testing.assert_allclose(pred.a, a, atol=1e-12)
    return sc, z, pred, sc.reference(t0), t0


def test_E6_theorem2_cannot_be_iterated_on_C_beta() -> None:
    """Theorem 2 at z ∈ C^β, β = b(z): P[b(z') ≥ αb(z)] ≥ 1 − δ_f with α = 1 − Δ_tot/β ∈ (0, 1),
    all computed (certificates at u = u_p, the observer's own update and resampling over 300
    draws of d and ξ). The event holds — and in a large share of those draws z' has left C^β
    (b(z') < β), where the theorem no longer applies: the certificates at z' report
    barrier_below_beta. What does chain is the additive bound b(z') ≥ b(z) − Δ_tot."""
    from pcbfopt.observer.filter import step

    sc, z, pred, x, t = tight_cloud_state()
    b0 = leakage.barrier(z, sc)
    beta = b0
    u = (np.asarray(lemma1.chebyshev_cloud(z, pred).center) - x) / sc.dt  # u_p: p = ȳ
    c = pcbf_step.certificates(z, pred, sc, x, t, u=u, beta=beta)
    assert c.b == pytest.approx(b0, rel=1e-12) and not c.resampling_triggered
    Dtot = c.Delta_tot
    alpha = 1.0 - Dtot / beta  # Theorem 2
    assert c.alpha_thm2 == pytest.approx(alpha, rel=1e-12)
    assert theorem2.alpha_thm2(Dtot, beta) == pytest.approx(alpha, rel=1e-12)
    assert 0.5 < alpha < 1.0 and Dtot == pytest.approx(c.Delta_b + c.Delta_r)
    rng = np.random.default_rng(1)
    K = 300
    Y = observations(sc, x, u, rng, K)
    b1 = np.array([leakage.barrier(resample(update(z, pred, y, sc), sc, rng, y=y), sc)
                   for y in Y])
    held = b1 >= alpha * b0
    left = held & (b1 < beta)
    assert cp_lower(int(held.sum()), K) >= 1 - c.delta_f  # Theorem 2's event holds ...
    assert left.sum() > 0.2 * K  # ... and z' leaves C^β in a large share of the draws
    assert np.all(b1 >= b0 - Dtot)  # additive: the same event, the form that chains
    # at such a z', Theorem 2 cannot be applied again: b(z') < β is its own failed check
    y = Y[int(np.flatnonzero(left)[0])]
    z1 = step(z, y, sc, np.random.default_rng(2))
    assert leakage.barrier(z1, sc) < beta
    pred1 = predict(z1, sc)
    c1 = pcbf_step.certificates(z1, pred1, sc, x + sc.dt * u, t + sc.dt, beta=beta)
    assert "barrier_below_beta" in c1.reasons
    # what does hold over the horizon: b(z_H) ≥ b(z_0) − Σ Δ_tot,k w.p. ≥ (1 − δ_f)^H
    b_H, p = theorem2.horizon_guarantee(b0, [Dtot, c1.Delta_tot], c.delta_f)
    assert b_H == pytest.approx(b0 - Dtot - c1.Delta_tot)
    assert p == pytest.approx((1 - theorem2.delta_f(sc.privacy.delta1, sc.privacy.delta2)) ** 2)
