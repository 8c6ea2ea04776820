"""Monte Carlo: the sound Δ_b (Lemma 1) and Δ_r (Lemma 2) hold with their claimed probabilities.

Per seeded state, 2000 draws: the agent's disturbance d uniform in d̄𝔹 and ξ ~ N(0, Δ) give
y = x_k + Δt(u + d) + ξ, the observer's own update gives z♯, and b(z♯) ≥ b(z) − Δ_b is counted;
for Δ_r, the observer's own resampling of z♯(y0) is drawn 2000 times and b(z') ≥ b(z♯) − Δ_r is
counted. A claim passes when the one-sided 95 % Clopper–Pearson lower bound on the success
probability is ≥ 1 − δ (2000 successes out of 2000 give 0.9985). The printed Δ_b of the paper
fails the same test (method.md §11.2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import beta as beta_dist

from pcbfopt.leakage import bounds as leakage
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import log_likelihood, predict, resample, step, update
from pcbfopt.pcbf import step as pcbf_step
from pcbfopt.scenario import Scenario

DRAWS = 2000


def cp_lower(k: int, n: int) -> float:
    return 0.0 if k == 0 else float(beta_dist.ppf(0.05, k, n - k + 1))


def uniform_ball(rng, K, n, radius):
    g = rng.standard_normal((K, n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return g * radius * rng.random(K)[:, None] ** (1.0 / n)


def b_sharp_batch(z, pred, sc, Y, kind):
    """b(z♯(y)) for the rows of Y with the observer's likelihood and the leakage bounds."""
    ell = log_likelihood(pred, Y)
    lS = leakage.log_S_batch(z.logw + ell, leakage.log_kernel_matrix(z.x, z.r, z.t, sc))
    cols = {"x": lS[:, 0], "r": lS[:, 1], "t": lS[:, 2], "joint": lS[:, 3]}
    return leakage.bounds_from_log_S(cols, sc.n, sc.observer.sigma_x)[kind] - sc.privacy.gamma


def tracked_state(n, filt, seed, obs_std, N=150, N0=75, steps=8):
    sc = Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.5] * (n - 2)},
        task={"goal": [6.0, 4.0] + [1.0] * (n - 2), "envelope": {"rho0": 0.5}},
        observer={"N": N, "N0": N0, "obs_std": obs_std, "filter": filt},
        privacy={"delta1": 0.01, "delta2": 0.01},
    )
    rng = np.random.default_rng(seed)
    z = Belief.initial(sc, sc.agent.x0, rng)
    x = sc.agent.x0.copy()
    for k in range(steps):
        x = sc.reference((k + 1) * sc.dt) + 0.05 * rng.standard_normal(n)
        z = step(z, x + obs_std * rng.standard_normal(n), sc, rng)
    return sc, z, predict(z, sc, rng), x, steps * sc.dt


STATES = [
    (2, "consistent", 0, 0.5),
    (2, "paper", 1, 0.3),
    (3, "consistent", 2, 1.0),
]


@pytest.mark.parametrize("n,filt,seed,obs_std", STATES)
def test_sound_Delta_b_holds_with_probability_1_minus_delta1(n, filt, seed, obs_std) -> None:
    sc, z, pred, x, t = tracked_state(n, filt, seed, obs_std)
    rng = np.random.default_rng(100 + seed)
    base = pcbf_step.certificates(z, pred, sc, x, t)
    ut, up = np.asarray(base.u_t), np.asarray(base.u_p)
    u_rand = ut + rng.normal(size=n) * 0.5 * base.envelope_radius / sc.dt
    b0 = leakage.barrier(z, sc, kind="sound")
    assert b0 == pytest.approx(base.b, rel=1e-10)
    for kw, u in (
        (dict(mu=0.0), ut),
        (dict(mu=0.6), 0.6 * up + 0.4 * ut),
        (dict(u=u_rand), u_rand),
    ):
        d = pcbf_step.certificates(z, pred, sc, x, t, **kw)
        Y = x + sc.dt * (u + uniform_ball(rng, DRAWS, n, sc.dbar))
        Y = Y + rng.multivariate_normal(np.zeros(n), sc.Delta, size=DRAWS)
        bs = b_sharp_batch(z, pred, sc, Y, "sound")
        k = int(np.sum(bs >= b0 - d.Delta_b))
        assert cp_lower(k, DRAWS) >= 1 - sc.privacy.delta1, (kw, k, d.Delta_b)
    # the batch b♯ above is the observer's update followed by the leakage barrier
    for y in Y[:3]:
        ref = leakage.barrier(update(z, pred, y, sc), sc, kind="sound")
        assert b_sharp_batch(z, pred, sc, y[None], "sound")[0] == pytest.approx(ref, rel=1e-10)


def resampling_state(seed, n=2, N=200):
    sc = Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.0] * (n - 2)},
        task={"goal": [6.0, 4.0] + [0.0] * (n - 2)},
        observer={"N": N, "N0": N, "obs_std": 0.2},
        privacy={"delta2": 0.01},
    )
    rng = np.random.default_rng(seed)
    x, r, t = sc.domain.sample(rng, N)
    k = N // 8
    x[:k] = sc.task.x + 0.7 * rng.standard_normal((k, n))
    r[:k] = np.clip(sc.task.r + 0.2 * rng.standard_normal(k), sc.domain.r_min, sc.domain.r_max)
    z = Belief(
        x, r, t, np.tile(sc.agent.x0, (N, 1)) + 0.3 * rng.standard_normal((N, n)),
        np.broadcast_to(sc.observer.P0, (N, n, n)).copy(), np.log(rng.dirichlet(np.ones(N))),
    )  # fmt: skip
    return sc, z, predict(z, sc), sc.agent.x0, 0.0


@pytest.mark.parametrize("seed,n,kind", [(0, 2, "sound"), (1, 2, "joint"), (2, 3, "sound")])
def test_sound_Delta_r_holds_with_probability_1_minus_delta2(seed, n, kind) -> None:
    sc, z, pred, x, t = resampling_state(seed, n)
    sc = sc.with_(privacy={"bound": kind})
    d = pcbf_step.certificates(z, pred, sc, x, t)
    assert d.resampling_triggered and d.Delta_r is not None and d.conditional_on_y0
    y0 = np.asarray(d.y0)
    zs = update(z, pred, y0, sc)
    b_sharp = leakage.barrier(zs, sc, kind=kind)
    rng = np.random.default_rng(200 + seed)
    ok = 0
    for _ in range(DRAWS):
        ok += leakage.barrier(resample(zs, sc, rng, y=y0), sc, kind=kind) >= b_sharp - d.Delta_r
    assert cp_lower(int(ok), DRAWS) >= 1 - sc.privacy.delta2, (ok, d.Delta_r)


def test_composite_bound_over_both_noises() -> None:
    """Theorem 2's event E1 ∩ E2: b(z') ≥ b(z) − Δ_tot with probability ≥ 1 − δ_f, where the
    resampling is drawn at the real z♯(y). Δ_r is conditional on y0; here N0 = N, so resampling
    triggers for every y as it does for y0."""
    sc, z, pred, x, t = resampling_state(3, N=120)
    d = pcbf_step.certificates(z, pred, sc, x, t, mu=0.0)
    rng = np.random.default_rng(300)
    ut = np.asarray(d.u_t)
    ok = 0
    for _ in range(DRAWS // 4):
        y = x + sc.dt * (ut + uniform_ball(rng, 1, 2, sc.dbar)[0])
        y = y + rng.multivariate_normal(np.zeros(2), sc.Delta)
        z1 = resample(update(z, pred, y, sc), sc, rng, y=y)
        ok += leakage.barrier(z1, sc) >= d.b - d.Delta_tot
    assert ok == DRAWS // 4
    assert cp_lower(int(ok), DRAWS // 4) >= 1 - 0.05  # 500 draws: 1 − δ_f is not resolvable


def test_printed_Delta_b_fails_the_same_test() -> None:
    """method.md §11.2 in the Monte-Carlo harness: x_q(t_{k+1}) = ȳ, μ = 0.001, mode paper."""
    sc = Scenario.default().with_(
        privacy={"mode": "paper", "bound": "paper"}, observer={"N": 3, "N0": 1}
    )
    t = 2.0
    xq = sc.reference(t + sc.dt)
    z = Belief(
        x=np.array([sc.task.x, [-6.0, -6.0], [-6.0, 6.0]]), r=np.array([1.0, 2.0, 0.5]),
        t=np.array([10.0, 20.0, 5.0]), xhat=np.array([xq, xq + [1.0, 0.0], xq - [1.0, 0.0]]),
        P=np.broadcast_to(sc.observer.P0, (3, 2, 2)).copy(), logw=np.full(3, -math.log(3)),
    )  # fmt: skip
    pred = predict(z, sc)
    x = sc.reference(t)
    mu = 1e-3
    rng = np.random.default_rng(7)
    for mode, holds in (("paper", False), ("sound", True)):
        d = pcbf_step.certificates(z, pred, sc, x, t, mode=mode, mu=mu)
        u = mu * np.asarray(d.u_p) + (1 - mu) * np.asarray(d.u_t)
        Y = x + sc.dt * (u + uniform_ball(rng, DRAWS, 2, sc.dbar))
        Y = Y + rng.multivariate_normal(np.zeros(2), sc.Delta, size=DRAWS)
        bs = b_sharp_batch(z, pred, sc, Y, d.bound)
        k = int(np.sum(bs >= d.b - d.Delta_b))
        assert (cp_lower(k, DRAWS) >= 1 - sc.privacy.delta1) == holds, (mode, k)
        if not holds:
            assert k / DRAWS < 0.05
