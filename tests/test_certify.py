"""po.certify / certify_ball (method.md §6.1) against independent computations.

- never claims more than holds: on random beliefs (n = 2, 3; narrow and wide clouds; dead
  particles; resampled clones; both filters; the three bound kinds; budgets from one cell on),
  the lower bound is ≤ b♯ at dense random points of the ball and on a fine grid in it;
- tight where the minimum is known in closed form: one particle (b♯ is constant), two particles
  with equal curvature (b♯ is monotone along the line through their centres, so the minimum is
  the sphere's point in that direction, evaluated here by its own two-particle formula);
- the fast engine is never above the log-space reference and gives the same values;
- bad input raises ParameterError naming the field.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _two_particles import two_particle_barrier, two_particle_case
from hypothesis import given, settings
from hypothesis import strategies as st

import pcbfopt as po
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import bounds_from_log_S
from pcbfopt.observer.filter import Prediction
from pcbfopt.pcbf import certify as cm
from pcbfopt.pcbf.sharp import barrier_sharp

LOG_E2 = 1.0 - math.log(2.0)


# --------------------------------------------------------------------------- helpers
def scenario(n: int = 2, filter: str = "consistent", N: int = 30, **privacy) -> po.Scenario:
    d: dict = {"domain": {"n": n}, "observer": {"N": N, "N0": max(1, N // 2), "filter": filter},
               "privacy": privacy}
    if n == 3:
        d.update(agent={"x0": [-4.0, -3.0, -2.0]}, task={"goal": [6.0, 4.0, 2.0]})
    return po.Scenario.from_dict(d)


def random_case(rng, sc, N, spread, dead=0.0, clones=0, wscale=1.0):
    """A belief around the origin: intents partly near θ*, partly from the prior; random SPD
    covariances; optional dead particles (w = 0) and exact clones (as resampling makes)."""
    n = sc.n
    x, r, t = sc.domain.sample(rng, N)
    near = rng.random(N) < 0.5
    x[near] = sc.task.x + 0.7 * rng.standard_normal((near.sum(), n))
    r[near] = np.clip(sc.task.r + 0.3 * rng.standard_normal(near.sum()), 0.05, None)
    t[near] = np.clip(sc.task.t + 0.3 * rng.standard_normal(near.sum()), 0.05, None)
    xhat = spread * rng.standard_normal((N, n))
    A = rng.standard_normal((N, n, n))
    P = 0.003 * (A @ np.swapaxes(A, 1, 2)) + 0.001 * np.eye(n)
    logw = wscale * rng.standard_normal(N)
    if clones:
        src = rng.integers(0, N, size=clones)
        dst = rng.choice(N, size=clones, replace=False)
        for arr in (x, r, t, xhat, P):
            arr[dst] = arr[src]
        logw[dst] = 0.0
    if dead:
        kill = rng.random(N) < dead
        kill[int(np.argmax(logw))] = False
        logw[kill] = -np.inf
    z = po.Belief(x, r, t, xhat, P, logw)
    return z, po.predict(z, sc, rng)


def ball_points(rng, c, R, n, k=3000):
    """k uniform points in B(c, R), k/2 on its sphere, and a grid of the ball."""
    g = rng.standard_normal((k, n))
    g /= np.linalg.norm(g, axis=1)[:, None]
    inner = g * (R * rng.random((k, 1)) ** (1.0 / n))
    sphere = g[: k // 2] * R
    m = 41 if n == 2 else 15
    ax = np.linspace(-R, R, m)
    grid = np.stack(np.meshgrid(*([ax] * n)), axis=-1).reshape(-1, n)
    grid = grid[np.linalg.norm(grid, axis=1) <= R]
    return c + np.concatenate([inner, sphere, grid, np.zeros((1, n))])


def dense_min(z, pred, sc, c, R, kind, rng):
    return float(np.min(barrier_sharp(z, pred, ball_points(rng, c, R, sc.n), sc, kind=kind)))


def check_certificate(cert, z, pred, sc, c, R, kind, rng):
    """The laws every certificate obeys, against dense sampling and a grid."""
    assert cert.lower_bound <= cert.upper_bound
    assert np.linalg.norm(cert.y_min - c) <= R * (1 + 1e-9) + 1e-12
    assert cert.upper_bound == pytest.approx(
        float(barrier_sharp(z, pred, cert.y_min, sc, kind=kind)), abs=1e-12, rel=1e-12
    )
    m = dense_min(z, pred, sc, c, R, kind, rng)
    assert cert.lower_bound <= m, (cert.lower_bound, m)
    assert cert.gap == pytest.approx(cert.upper_bound - cert.lower_bound)
    if cert.converged:
        assert cert.gap <= cert.tol
    return m


# --------------------------------------------------------------------------- validity
@settings(max_examples=40, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    spread=st.sampled_from([0.02, 0.1, 0.5]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    filt=st.sampled_from(["consistent", "paper"]),
    dead=st.sampled_from([0.0, 0.3]),
    clones=st.sampled_from([0, 10]),
    max_cells=st.sampled_from([1, 6, 60, 600]),
    R=st.sampled_from([0.0, 0.03, 0.15, 0.4]),
)
def test_lower_bound_never_above_the_minimum(seed, n, spread, kind, filt, dead, clones, max_cells,
                                             R):
    rng = np.random.default_rng(seed)
    sc = scenario(n, filt)
    z, pred = random_case(rng, sc, 30, spread, dead, clones)
    c = spread * 0.5 * rng.standard_normal(n)
    cert = cm.certify_ball(z, pred, sc, c, R, kind=kind, tol=1e-2, max_cells=max_cells)
    assert cert.cells <= max(1, max_cells)
    check_certificate(cert, z, pred, sc, c, R, kind, rng)


@settings(max_examples=12, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       kind=st.sampled_from(["sound", "joint", "paper"]))
def test_valid_with_pruned_particles(seed, n, kind):
    """Very unequal weights: particles are pruned (with their bound), and L stays valid."""
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=200)
    z, pred = random_case(rng, sc, 200, 0.3, wscale=25.0)
    c = 0.1 * rng.standard_normal(n)
    cert = cm.certify_ball(z, pred, sc, c, 0.2, kind=kind, tol=1e-2, max_cells=400,
                           prune=1e-3)
    assert cert.particles < 200
    check_certificate(cert, z, pred, sc, c, 0.2, kind, rng)


def test_converges_on_a_tracking_belief():
    """A belief of the default scenario's tracking run (consistent filter): converged, gap ≤ tol,
    and the bound below the dense-sampling minimum."""
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = po.Scenario.from_dict({"observer": {"N": 300, "N0": 150}})
    res = simulate(sc, SimulationSettings(controller="track", seed=3, exact_kl_every=0),
                   snapshot_times=[2.0])
    t, z = res.snapshots[0]
    k = int(round(t / sc.dt))
    x = np.array([res.log["x0"][k], res.log["x1"][k]])
    u = (sc.reference(t + sc.dt) - x) / sc.dt
    pred = po.predict(z, sc)
    cert = po.certify(z, pred, sc, x=x, t=t, u=u, tol=1e-3)
    assert cert.converged and cert.gap <= 1e-3
    rng = np.random.default_rng(0)
    check_certificate(cert, z, pred, sc, cert.center, cert.radius, cert.kind, rng)


# --------------------------------------------------------------------------- tight
def test_one_particle_is_exact():
    """One particle (and N clones of it): the weights never change, b♯ ≡ b(z)."""
    rng = np.random.default_rng(1)
    for n in (2, 3):
        sc = scenario(n, N=1)
        z, pred = random_case(rng, sc, 1, 0.1)
        b = po.barrier(z, sc)
        cert = cm.certify_ball(z, pred, sc, np.zeros(n), 0.3, tol=1e-6)
        assert cert.converged and cert.cells == 1
        assert b - 1e-8 <= cert.lower_bound <= b
        assert cert.upper_bound == pytest.approx(b, abs=1e-12)
        # the same particle 20 times, as after a resampling onto one θ
        Z = po.Belief(*(np.repeat(a, 20, axis=0) for a in (z.x, z.r, z.t, z.xhat, z.P, z.logw)))
        P2 = po.predict(Z, sc)
        cert = cm.certify_ball(Z, P2, sc, np.zeros(n), 0.3, tol=1e-6)
        assert cert.particles == 1 and cert.cells == 1
        assert b - 1e-8 <= cert.lower_bound <= b


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
def test_two_particles_minimum_on_the_line(n, kind):
    """b♯ rises as y moves toward particle 2 (far from θ*); the minimum over B(c, R) is at
    c + R u, u the unit vector from a_2 to a_1."""
    sc, z, pred = two_particle_case(scenario(n, N=2), m=40.0, sep=0.2, w1=0.3)
    rng = np.random.default_rng(2)
    c = 0.05 * rng.standard_normal(n)
    R = 0.15
    u = (pred.a[0] - pred.a[1]) / np.linalg.norm(pred.a[0] - pred.a[1])
    exact = two_particle_barrier(sc, z, pred, c + R * u, kind)
    # the closed form is the minimum: no denser point beats it
    pts = ball_points(rng, c, R, n)
    vals = [two_particle_barrier(sc, z, pred, p, kind) for p in pts[::7]]
    assert exact <= min(vals) + 1e-12
    cert = cm.certify_ball(z, pred, sc, c, R, kind=kind, tol=1e-4)
    assert cert.converged
    assert exact - 1e-4 <= cert.lower_bound <= exact
    assert cert.upper_bound == pytest.approx(exact, abs=1e-4)
    assert np.linalg.norm(cert.y_min - (c + R * u)) < 0.05


# --------------------------------------------------------------------------- engines
@settings(max_examples=15, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       kind=st.sampled_from(["sound", "joint", "paper"]), h=st.sampled_from([0.005, 0.05, 0.3]))
def test_fast_engine_matches_reference(seed, n, kind, h):
    """Same upper values; the fast bound is never above the reference's (its H is larger)."""
    rng = np.random.default_rng(seed)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 30, 0.2)
    R = 0.3
    cl = cm._Cloud(z, pred, sc, np.zeros(n), R, (0, 1, 2, 3), 0.0)
    lo = rng.uniform(-R, R - h, size=(20, n))
    hi = lo + h
    consts = bounds_from_log_S({k: 0.0 for k in ("x", "r", "t", "joint")}, n, 1.0)
    f = cm._cell_bounds(cl, lo, hi, R, kind, consts, 0.0, engine="fast")
    r = cm._cell_bounds(cl, lo, hi, R, kind, consts, 0.0, engine="reference")
    fin = np.isfinite(r[1])
    np.testing.assert_allclose(f[1][fin], r[1][fin], rtol=1e-10, atol=1e-10)
    assert np.all(f[0] <= r[0] + 1e-9 * (1 + np.abs(r[0])))


def test_eig_extremes_against_eigvalsh():
    rng = np.random.default_rng(4)
    for n in (2, 3):
        A = rng.standard_normal((500, n, n))
        lo, hi = cm.eig_extremes(A)
        ev = np.linalg.eigvalsh(0.5 * (A + np.swapaxes(A, 1, 2)))
        assert np.all(lo <= ev[:, 0] + 1e-12) and np.all(hi >= ev[:, -1] - 1e-12)
        np.testing.assert_allclose(lo, ev[:, 0], atol=1e-9)
        np.testing.assert_allclose(hi, ev[:, -1], atol=1e-9)


# --------------------------------------------------------------------------- certify()
def test_certify_is_the_noise_ball():
    rng = np.random.default_rng(5)
    sc = scenario(2, delta1=0.05)
    z, pred = random_case(rng, sc, 30, 0.1)
    x, u = np.array([0.01, -0.02]), np.array([0.3, 0.1])
    cert = po.certify(z, pred, sc, x=x, t=1.0, u=u, tol=1e-2)
    lam = float(np.linalg.eigvalsh(sc.Delta)[-1])
    L = math.log(1 / 0.05)
    e = sc.dbar * sc.dt + math.sqrt(lam * (2 + 2 * math.sqrt(2 * L) + 2 * L))
    np.testing.assert_allclose(cert.center, x + sc.dt * u)
    assert cert.radius == pytest.approx(e)
    assert cert.kind == "sound"
    assert set(cert.to_dict()) >= {"lower_bound", "upper_bound", "y_min", "gap", "cells",
                                   "seconds", "converged", "center", "radius", "kind"}


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "change, field",
    [
        ({"radius": -0.1}, "radius"),
        ({"radius": float("nan")}, "radius"),
        ({"center": [0.0]}, "center"),
        ({"center": [0.0, float("inf")]}, "center"),
        ({"tol": 0.0}, "tol"),
        ({"tol": -1.0}, "tol"),
        ({"tol": "a"}, "tol"),
        ({"max_cells": 0}, "max_cells"),
        ({"max_cells": 2.5}, "max_cells"),
        ({"max_cells": True}, "max_cells"),
        ({"kind": "exact"}, "bound"),
        ({"prune": 1.5}, "prune"),
        ({"prune": -1.0}, "prune"),
    ],
)
def test_bad_input(change, field):
    rng = np.random.default_rng(6)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.1)
    kw = {"center": np.zeros(2), "radius": 0.1, **change}
    with pytest.raises(ParameterError) as ei:
        cm.certify_ball(z, pred, sc, kw.pop("center"), kw.pop("radius"), **kw)
    assert ei.value.field == field


def test_bad_input_certify():
    rng = np.random.default_rng(7)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.1)
    with pytest.raises(ParameterError) as ei:
        po.certify(z, pred, sc, x=np.zeros(2), t=-1.0, u=np.zeros(2))
    assert ei.value.field == "t"
    with pytest.raises(ParameterError) as ei:
        po.certify(z, pred, sc, x=np.zeros(2), t=0.0, u=np.zeros(3))
    assert ei.value.field == "u"
    with pytest.raises(ParameterError) as ei:
        po.certify("z", pred, sc, x=np.zeros(2), t=0.0, u=np.zeros(2))
    assert ei.value.field == "z"
    sc3 = scenario(3)
    with pytest.raises(ParameterError) as ei:
        po.certify(z, pred, sc3, x=np.zeros(3), t=0.0, u=np.zeros(3))
    assert ei.value.field == "z.n"


# --------------------------------------------------------------------------- each bound alone
def _terms_dense(z, pred, sc, Y):
    """−log S♯_ν(y) + C_ν for ν = x, r, t, joint at the rows of Y, written out in log space."""
    from scipy.special import logsumexp

    ob, th = sc.observer, sc.task
    d = Y[:, None, :] - pred.a[None]
    ell = pred.c[None] - 0.5 * np.einsum("kji,jil,kjl->kj", d, pred.M, d)
    lw = z.logw[None] + ell
    lk = {
        "x": -np.sum((z.x - th.x) ** 2, axis=1) / (4 * ob.sigma_x**2),
        "r": -((z.r - th.r) ** 2) / (4 * ob.sigma_r**2),
        "t": -((z.t - th.t) ** 2) / (4 * ob.sigma_t**2),
    }
    lk["joint"] = lk["x"] + lk["r"] + lk["t"]
    C = {"joint": -0.5 * (sc.n + 2) * LOG_E2, "x": -0.5 * sc.n * LOG_E2, "r": -0.5 * LOG_E2,
         "t": -0.5 * LOG_E2}
    den = logsumexp(lw, axis=1)
    return {nu: C[nu] + den - logsumexp(lw + lk[nu][None], axis=1) for nu in lk}


@settings(max_examples=20, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       engine=st.sampled_from(["fast", "reference"]), h=st.sampled_from([0.01, 0.05, 0.2]),
       filt=st.sampled_from(["consistent", "paper"]))
def test_each_cell_bound_is_valid(seed, n, engine, h, filt):
    """On every cell, the zeroth-order bound and the second-order bound of every term are each
    ≤ the term's minimum over dense points of the cell ∩ ball (neither hides the other)."""
    rng = np.random.default_rng(seed)
    sc = scenario(n, filt)
    z, pred = random_case(rng, sc, 25, 0.15)
    c0, R = 0.05 * rng.standard_normal(n), 0.3
    cl = cm._Cloud(z, pred, sc, c0, R, (0, 1, 2, 3), 0.0)
    lo = rng.uniform(-R, R - h, size=(6, n))
    hi = lo + h
    cp = cm._cell_prep(cl, lo, hi, R)
    res = (cm._terms_fast if engine == "fast" else cm._terms_reference)(cl, cp, (0, 1, 2, 3))
    assert res is not None
    C = {"joint": -0.5 * (n + 2) * LOG_E2, "x": -0.5 * n * LOG_E2, "r": -0.5 * LOG_E2,
         "t": -0.5 * LOG_E2}
    for k in range(lo.shape[0]):
        P = rng.uniform(lo[k], hi[k], size=(1500, n))
        corners = lo[k] + (hi[k] - lo[k]) * (
            (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1)
        P = np.concatenate([P, corners, cp["y0"][k][None]])
        P = P[np.linalg.norm(P, axis=1) <= R]
        if P.shape[0] == 0:
            continue
        T = _terms_dense(z, pred, sc, P + c0)
        y0, vl, vh, r2 = cp["y0"][k], cp["vl"][k], cp["vh"][k], cp["r2"][k]
        for ch, nu in enumerate(cm._CHANNELS):
            f, grad, lb1, H = (np.asarray(v)[k] for v in res[ch])
            mn = T[nu].min()
            assert C[nu] + lb1 <= mn + 1e-9, (nu, "zeroth", C[nu] + lb1, mn)
            box = np.minimum(grad * vl, grad * vh).sum()
            ball = -grad @ y0 - np.linalg.norm(grad) * R
            lb2 = C[nu] + f + max(box, ball) - 0.5 * H * r2
            assert lb2 <= mn + 1e-9, (nu, "second", lb2, mn)


@pytest.mark.parametrize("n", [2, 3])
def test_pruning_bound_covers_the_dropped_particles(n):
    """ρ_ν ≥ Σ_drop w k e^ℓ / Σ_keep w k e^ℓ at every dense point of the ball (each channel and
    the denominator), computed here from the prediction directly."""
    from scipy.special import logsumexp

    rng = np.random.default_rng(11)
    sc = scenario(n, N=300)
    z, pred = random_case(rng, sc, 300, 0.3, wscale=25.0)
    c0, R = 0.1 * rng.standard_normal(n), 0.25
    cl = cm._Cloud(z, pred, sc, c0, R, (0, 1, 2, 3), 1e-3)
    keep = np.zeros(z.N, dtype=bool)
    keep[cl.index] = True
    drop = ~keep & z.support
    assert drop.sum() > 0
    Y = ball_points(rng, c0, R, n)
    d = Y[:, None, :] - pred.a[None]
    lw = z.logw[None] + pred.c[None] - 0.5 * np.einsum("kji,jil,kjl->kj", d, pred.M, d)
    lk = po.leakage.bounds.log_kernel_matrix(z.x, z.r, z.t, sc)
    rows = [("den", np.zeros(z.N), cl.rho_den)] + [(ch, lk[ch], cl.rho[ch]) for ch in range(4)]
    for name, k, rho in rows:
        ratio = np.exp(logsumexp(lw[:, drop] + k[drop], axis=1)
                       - logsumexp(lw[:, keep] + k[keep], axis=1))
        assert ratio.max() <= rho, (name, ratio.max(), rho)


@pytest.mark.parametrize("engine", ["fast", "reference"])
@pytest.mark.parametrize("n", [2, 3])
def test_zeroth_order_bound_with_curvature_only(engine, n):
    """Equal centres a_j, unequal curvatures M_j: at y₀ = a every g_j vanishes, so the cell
    bound is made of the ½ (M_j − M̄) r² terms alone; it must still be below the minimum."""
    rng = np.random.default_rng(12)
    sc = scenario(n, N=12)
    z, _ = random_case(rng, sc, 12, 0.1)
    M = np.zeros((12, n, n))
    for j in range(12):
        Q, _r = np.linalg.qr(rng.standard_normal((n, n)))
        M[j] = Q @ np.diag(rng.uniform(20.0, 400.0, n)) @ Q.T
    a = np.zeros((12, n))
    cst = 0.5 * np.log(np.linalg.det(M / (2 * math.pi)))
    pred = Prediction(a=a, M=M, c=cst, prior=np.linalg.inv(M), Sinv=M.copy(),
                      filter="consistent")
    R = 0.3
    cl = cm._Cloud(z, pred, sc, np.zeros(n), R, (0, 1, 2, 3), 0.0)
    for h in (0.05, 0.1, 0.2):
        lo, hi = np.full((1, n), -h), np.full((1, n), h)
        cp = cm._cell_prep(cl, lo, hi, R)
        res = (cm._terms_fast if engine == "fast" else cm._terms_reference)(cl, cp, (0, 1, 2, 3))
        P = np.concatenate([rng.uniform(-h, h, size=(4000, n)),
                            h * (2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1) - 1)])
        T = _terms_dense(z, pred, sc, P)
        C = {"joint": -0.5 * (n + 2) * LOG_E2, "x": -0.5 * n * LOG_E2, "r": -0.5 * LOG_E2,
             "t": -0.5 * LOG_E2}
        for ch, nu in enumerate(cm._CHANNELS):
            assert C[nu] + float(res[ch][2][0]) <= T[nu].min() + 1e-9, (h, nu)


@pytest.mark.parametrize("engine", ["fast", "reference"])
@pytest.mark.parametrize("n", [2, 3])
def test_zeroth_order_bound_three_isotropic_particles(engine, n):
    """a_j = 0, M_j = m_j I with m_1 < m_3 < m_2 and particle 3 the heaviest (so M̄ = M_3):
    at a corner of the cell every bracket is at its extreme together, so the minimum is known
    in closed form and the zeroth-order bound must stay below it."""
    sc = scenario(n, N=3)
    th = sc.task
    x = np.stack([th.x, th.x + 6.0, th.x - 6.0])
    r, t = np.full(3, th.r), np.full(3, th.t)
    z = po.Belief(x, r, t, np.zeros((3, n)), np.broadcast_to(0.01 * np.eye(n), (3, n, n)).copy(),
                  np.log([0.01, 0.45, 0.54]))
    m = np.array([20.0, 300.0, 100.0])
    M = m[:, None, None] * np.eye(n)[None]
    pred = Prediction(a=np.zeros((3, n)), M=M, c=np.zeros(3), prior=np.linalg.inv(M),
                      Sinv=M.copy(), filter="consistent")
    cl = cm._Cloud(z, pred, sc, np.zeros(n), 1.0, (0, 1, 2, 3), 0.0)
    for h in (0.05, 0.1):
        cp = cm._cell_prep(cl, np.full((1, n), -h), np.full((1, n), h), 1.0)
        res = (cm._terms_fast if engine == "fast" else cm._terms_reference)(cl, cp, (0,))
        corner = np.full((1, n), h)
        T = _terms_dense(z, pred, sc, corner)
        C = -0.5 * n * LOG_E2
        assert C + float(res[0][2][0]) <= T["x"][0] + 1e-12


@settings(max_examples=20, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       kind=st.sampled_from(["sound", "joint", "paper"]), h=st.sampled_from([0.01, 0.05, 0.2]),
       engine=st.sampled_from(["fast", "reference", "numba"]))
def test_assembled_cell_bound_is_valid(seed, n, kind, h, engine):
    """The cell's bound of the barrier (kinds assembled, linear minimum over cell ∩ ball) is
    ≤ b♯ at dense points of the cell ∩ ball, and its upper value is b♯ at a point of Y."""
    rng = np.random.default_rng(seed)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 25, 0.15)
    c0, R = 0.05 * rng.standard_normal(n), 0.3
    cl = cm._Cloud(z, pred, sc, c0, R, (0, 1, 2, 3), 0.0)
    lo = rng.uniform(-R, R - h, size=(6, n))
    hi = lo + h
    consts = bounds_from_log_S({k: 0.0 for k in ("x", "r", "t", "joint")}, n, 1.0)
    lb, up, pt = cm._cell_bounds(cl, lo, hi, R, kind, consts, sc.privacy.gamma, engine=engine)
    for k in range(lo.shape[0]):
        P = rng.uniform(lo[k], hi[k], size=(1500, n))
        P = P[np.linalg.norm(P, axis=1) <= R]
        if P.shape[0]:
            assert lb[k] <= barrier_sharp(z, pred, P + c0, sc, kind=kind).min() + 1e-9
        if np.isfinite(up[k]):
            assert np.linalg.norm(pt[k]) <= R * (1 + 1e-12)
            assert up[k] == pytest.approx(barrier_sharp(z, pred, pt[k] + c0, sc, kind=kind),
                                          abs=1e-9)




@settings(max_examples=15, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]), h=st.sampled_from([0.005, 0.1]),
       dead=st.sampled_from([0.0, 0.3]))
def test_numba_sums_equal_numpy_reference(seed, n, h, dead):
    """The compiled per-cell sums equal their numpy reference (to rounding)."""
    from pcbfopt._compiled import kernels

    if kernels("certify") is None:
        pytest.skip("numba not available or PCBFOPT_NO_NUMBA set")
    rng = np.random.default_rng(seed)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 30, 0.2, dead=dead)
    R = 0.3
    cl = cm._Cloud(z, pred, sc, np.zeros(n), R, (0, 1, 2, 3), 0.0)
    lo = rng.uniform(-R, R - h, size=(15, n))
    hi = lo + h
    a = cm._sums_numpy(cl, cm._cell_prep(cl, lo, hi, R))
    b = cm._sums_numba(cl, cm._cell_geometry(lo, hi, R))
    for x, y in zip(a, b, strict=True):  # signed sums cancel: tolerance of the array's scale
        np.testing.assert_allclose(y, x, rtol=1e-11, atol=1e-12 * float(np.abs(x).max()))
    consts = bounds_from_log_S({k: 0.0 for k in ("x", "r", "t", "joint")}, n, 1.0)
    for kind in ("sound", "joint", "paper"):
        f = cm._cell_bounds(cl, lo, hi, R, kind, consts, 0.0, engine="fast")
        g = cm._cell_bounds(cl, lo, hi, R, kind, consts, 0.0, engine="numba")
        np.testing.assert_allclose(g[0], f[0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g[1], f[1], rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- target
@pytest.mark.parametrize("n", [2, 3])
def test_target_decides_early_and_correctly(n):
    """With a target the search stops once it is decided: "yes" (L ≥ target, and dense
    sampling agrees) or "no" (b♯ at y_min < target); fewer cells than the full search."""
    rng = np.random.default_rng(13)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 30, 0.2)
    c, R = 0.05 * rng.standard_normal(n), 0.2
    full = cm.certify_ball(z, pred, sc, c, R, tol=1e-4)
    m = dense_min(z, pred, sc, c, R, "sound", rng)
    yes = cm.certify_ball(z, pred, sc, c, R, tol=1e-4, target=full.lower_bound - 0.05)
    assert yes.lower_bound >= full.lower_bound - 0.05 and yes.lower_bound <= m
    assert yes.cells <= full.cells and yes.extra["decided"]
    no = cm.certify_ball(z, pred, sc, c, R, tol=1e-4, target=full.upper_bound + 0.05)
    assert no.upper_bound < full.upper_bound + 0.05 and no.lower_bound <= m
    assert float(barrier_sharp(z, pred, no.y_min, sc)) < full.upper_bound + 0.05
    assert no.cells <= full.cells
    with pytest.raises(ParameterError) as ei:
        cm.certify_ball(z, pred, sc, c, R, target=float("nan"))
    assert ei.value.field == "target"


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
def test_search_gradient_equals_the_exact_one(n, kind):
    """The polish's gradient from the search's particles (no pruning; clones merged) equals
    pcbf.sharp.barrier_sharp_gradient on the whole belief."""
    from pcbfopt.pcbf.sharp import barrier_sharp_gradient

    rng = np.random.default_rng(14)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 30, 0.2, dead=0.2, clones=8)
    c = 0.05 * rng.standard_normal(n)
    cl = cm._Cloud(z, pred, sc, c, 0.3, (0, 1, 2, 3), 0.0)
    consts = bounds_from_log_S({k: 0.0 for k in ("x", "r", "t", "joint")}, n,
                               sc.observer.sigma_x)
    for _ in range(5):
        y = 0.2 * rng.standard_normal(n)
        g = cm._gradient_at(cl, y, kind, consts)
        np.testing.assert_allclose(g, barrier_sharp_gradient(z, pred, y + c, sc, kind=kind),
                                   rtol=1e-8, atol=1e-8)


def test_clone_groups_equal_the_exact_row_sort():
    """_group_rows (one hashed projection, verified row by row) gives the groups of
    np.unique(keys, axis=0); colliding projections and non-finite keys take the exact sort."""
    rng = np.random.default_rng(4)

    def groups(first, inv):
        return sorted(tuple(np.flatnonzero(inv == g)) for g in range(first.shape[0]))

    base = rng.standard_normal((300, 11))
    keys = base[rng.integers(0, 300, size=2000)]
    keys[::7, 3] = -np.inf  # a kernel of zero: the projection is not finite
    for K in (keys, keys[1::7], base):
        first, inv = cm._group_rows(K)
        _, f2, i2 = np.unique(K, axis=0, return_index=True, return_inverse=True)
        assert groups(first, inv) == groups(f2, i2.reshape(-1))
        assert np.array_equal(K[first[inv]], K)
    # two different rows with the same projection: verified, so not merged
    v = cm._HASH_V[11]
    a = rng.standard_normal(11)
    d = np.zeros(11)
    d[0], d[1] = v[1], -v[0]  # d ⟂ v
    K = np.stack([a, a + d, a])
    first, inv = cm._group_rows(K)
    assert groups(first, inv) == [(0, 2), (1,)]


def test_small_batches_run_on_one_thread_with_the_same_sums(monkeypatch):
    """Below _SERIAL_PAIRS the kernel runs on the calling thread alone: the same sums as the
    threaded launch, and numba's thread count is restored afterwards."""
    from pcbfopt._compiled import kernels

    if kernels("certify") is None:
        pytest.skip("numba not available or PCBFOPT_NO_NUMBA set")
    import numba

    rng = np.random.default_rng(8)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.2)
    R = 0.3
    cl = cm._Cloud(z, pred, sc, np.zeros(2), R, (0, 1, 2, 3), 0.0)
    lo = rng.uniform(-R, R - 0.05, size=(40, 2))
    g = cm._cell_geometry(lo, lo + 0.05, R)
    before = numba.get_num_threads()
    monkeypatch.setattr(cm, "_SERIAL_PAIRS", 10**12)
    a = cm._sums_numba(cl, g)
    assert numba.get_num_threads() == before
    monkeypatch.setattr(cm, "_SERIAL_PAIRS", 0)
    b = cm._sums_numba(cl, g)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
