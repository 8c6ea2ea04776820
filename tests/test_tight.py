"""pcbf.tight.tight_ball (method.md §6.3 privacy "tight") against independent computations.

- valid: on random beliefs (n = 2, 3; narrow and wide clouds; dead particles; clones), dense
  sampling of b♯ over B(c, ρ_tight + e) is never below level + Δ_r;
- tight: just beyond the bracket's upper end, dense sampling finds a point below level + Δ_r
  (the bisection did not stop early), and the bracket is below its tolerance;
- closed form: one particle (b♯ ≡ b(z): everything or nothing qualifies); two particles with
  equal curvature (the minimum over B(c, R) is b♯ at c + R u, so ρ* solves a scalar equation,
  found here by brentq on the written-out two-particle barrier);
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
from pcbfopt.observer.filter import Prediction
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.tight import TightBall, TightSearch, tight_ball


# --------------------------------------------------------------------------- helpers
def scenario(n: int = 2, N: int = 30, **observer) -> po.Scenario:
    d: dict = {"domain": {"n": n}, "observer": {"N": N, "N0": max(1, N // 2), **observer}}
    if n == 3:
        d.update(agent={"x0": [-4.0, -3.0, -2.0]}, task={"goal": [6.0, 4.0, 2.0]})
    return po.Scenario.from_dict(d)


def random_case(rng, sc, N, spread, dead=0.0, clones=0):
    """A belief around the origin (the form of tests/test_certify.py's)."""
    n = sc.n
    x, r, t = sc.domain.sample(rng, N)
    near = rng.random(N) < 0.5
    x[near] = sc.task.x + 0.7 * rng.standard_normal((near.sum(), n))
    r[near] = np.clip(sc.task.r + 0.3 * rng.standard_normal(near.sum()), 0.05, None)
    t[near] = np.clip(sc.task.t + 0.3 * rng.standard_normal(near.sum()), 0.05, None)
    xhat = spread * rng.standard_normal((N, n))
    A = rng.standard_normal((N, n, n))
    P = 0.003 * (A @ np.swapaxes(A, 1, 2)) + 0.001 * np.eye(n)
    logw = rng.standard_normal(N)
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


def e_of(sc, n):
    """e = d̄Δt + κ_n(δ1), written out (Laurent–Massart)."""
    lam = float(np.linalg.eigvalsh(sc.Delta)[-1])
    L = math.log(1 / sc.privacy.delta1)
    return sc.dbar * sc.dt + math.sqrt(lam * (n + 2 * math.sqrt(n * L) + 2 * L))


def few_points(rng, c, R, n, k=60):
    """k uniform points in B(c, R), k/2 on its sphere, and c."""
    g = rng.standard_normal((k, n))
    g /= np.linalg.norm(g, axis=1)[:, None]
    inner = g * (R * rng.random((k, 1)) ** (1.0 / n))
    return c + np.concatenate([inner, g[: k // 2] * R, np.zeros((1, n))])


def ball_points(rng, c, R, n, k=4000):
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


def dense_min(z, pred, sc, c, R, kind, rng, refine=0):
    """The least b♯ at dense points of B(c, R); ``refine`` rounds of a random local search
    around the best point (each 2000 points in a ball of a third of the last one's radius,
    projected into B(c, R)): an independent minimiser, never below the true minimum."""
    P = ball_points(rng, c, R, sc.n)
    v = barrier_sharp(z, pred, P, sc, kind=kind)
    i = int(np.argmin(v))
    best, val, h = P[i], float(v[i]), 0.2 * R
    for _ in range(refine):
        Q = ball_points(rng, best, h, sc.n, k=2000)
        d = Q - c
        nr = np.linalg.norm(d, axis=1)
        Q = np.where((nr > R)[:, None], c + d * (R / np.maximum(nr, 1e-300))[:, None], Q)
        v = barrier_sharp(z, pred, Q, sc, kind=kind)
        i = int(np.argmin(v))
        if v[i] < val:
            best, val = Q[i], float(v[i])
        h /= 3.0
    return val


# --------------------------------------------------------------------------- validity
CT = 1e-2  # the certificates' gap tolerance in the property test (nats)


@settings(max_examples=12, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    spread=st.sampled_from([0.02, 0.1, 0.4]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    dead=st.sampled_from([0.0, 0.3]),
    clones=st.sampled_from([0, 10]),
    q=st.sampled_from([0.1, 0.5, 0.9]),
)
def test_ball_is_certified_and_tight(seed, n, spread, kind, dead, clones, q):
    """b♯ ≥ level + Δ_r on B(c, ρ_tight + e) at dense points; beyond the bracket (plus its
    tolerance), a dense point below level + Δ_r + the certificates' gap tolerance."""
    rng = np.random.default_rng(seed)
    sc = scenario(n)
    z, pred = random_case(rng, sc, 30, spread, dead, clones)
    x, t = np.zeros(n), 1.0
    certs = po.certificates(z, pred, sc, x, t, bound=kind)
    c = spread * 0.5 * rng.standard_normal(n)
    e = e_of(sc, n)
    rho_max = 2.0 * spread + 0.2
    # a level between the minimum over the largest ball and b♯ at c: the radius is interior
    Dr = certs.Delta_r if certs.Delta_r is not None else 0.0
    m_hi = dense_min(z, pred, sc, c, rho_max + e, kind, rng)
    b_c = float(barrier_sharp(z, pred, c, sc, kind=kind))
    level = m_hi + q * (b_c - m_hi) - Dr
    tb = tight_ball(z, pred, sc, centre=c, level=level, rho_max=rho_max, certs=certs,
                    search=TightSearch(cert_tol=CT, max_cells=3000, delta_r="y0"))
    assert tb.e == pytest.approx(e)
    assert tb.conditional_on_y0
    if certs.Delta_r is None:
        assert tb.radius is None and tb.reason.startswith("Delta_r_uncertified")
        return
    assert tb.Delta_r == certs.Delta_r
    target = level + tb.Delta_r
    lo, hi = tb.bracket
    if tb.radius is None and tb.inconclusive == 0:
        # nothing qualifies: b♯ at points of B(c, e) comes within the certificate's gap of it
        assert dense_min(z, pred, sc, c, e, kind, rng, refine=4) < target + CT
    if tb.radius is None:
        return
    assert tb.radius == lo and 0.0 <= lo <= hi <= rho_max
    assert tb.lower_bound == tb.certificate.lower_bound >= target
    assert tb.certificate.radius == pytest.approx(tb.radius + e)
    m = dense_min(z, pred, sc, c, tb.radius + e, kind, rng)
    assert m >= target, (m, target)
    if hi < rho_max and tb.inconclusive == 0:
        assert hi - lo <= tb.tol * (1 + 1e-12)
    if hi < rho_max and tb.inconclusive == 0:
        # ρ_hi did not qualify: points of B(c, ρ_hi + e + slack) come below target + gap
        m2 = dense_min(z, pred, sc, c, hi + e + 3 * tb.tol, kind, rng, refine=4)
        assert m2 < target + CT, (m2, target)
    elif hi == rho_max:
        assert lo == hi


# --------------------------------------------------------------------------- closed forms
def test_one_particle_all_or_nothing():
    """b♯ ≡ b(z): the whole range qualifies when b − Δ_r ≥ level, none otherwise."""
    rng = np.random.default_rng(1)
    for n in (2, 3):
        sc = scenario(n, N=1)
        z, pred = random_case(rng, sc, 1, 0.1)
        b = po.barrier(z, sc)
        certs = po.certificates(z, pred, sc, np.zeros(n), 0.0)
        Dr = certs.Delta_r
        tb = tight_ball(z, pred, sc, centre=np.zeros(n), level=b - Dr - 1e-4, rho_max=0.7,
                        certs=certs, search=TightSearch(delta_r="y0"))
        assert tb.radius == 0.7 and tb.bracket == (0.7, 0.7) and tb.evaluations == 2
        tb = tight_ball(z, pred, sc, centre=np.zeros(n), level=b - Dr + 1e-4, rho_max=0.7,
                        certs=certs, search=TightSearch(delta_r="y0"))
        assert tb.radius is None and tb.certificate is None and "no radius" in tb.reason
        assert tb.to_dict()["radius"] is None


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kind", ["sound", "joint"])
def test_two_particles_radius_in_closed_form(n, kind):
    """m(R) = b♯(c + R u) (u from a_2 to a_1) is decreasing; ρ* solves m(ρ* + e) = target.
    The radius returned is ≤ ρ* (it is certified) and within the tolerance of it."""
    from scipy.optimize import brentq

    sc, z, pred = two_particle_case(scenario(n, N=2), m=40.0, sep=0.2, w1=0.3)
    c = np.zeros(n)
    u = (pred.a[0] - pred.a[1]) / np.linalg.norm(pred.a[0] - pred.a[1])
    e = e_of(sc, n)
    certs = po.certificates(z, pred, sc, np.zeros(n), 0.0, bound=kind)
    assert certs.Delta_r is not None
    rho_true = 0.1
    target = two_particle_barrier(sc, z, pred, c + (rho_true + e) * u, kind)
    level = target - certs.Delta_r

    def f(rho):
        return two_particle_barrier(sc, z, pred, c + (rho + e) * u, kind) - target

    rho_star = brentq(f, 0.0, 0.5, xtol=1e-14)
    assert rho_star == pytest.approx(rho_true, abs=1e-9)
    tb = tight_ball(z, pred, sc, centre=c, level=level, rho_max=0.5, certs=certs,
                    search=TightSearch(tol=1e-5, cert_tol=1e-7, delta_r="y0"))
    lo, hi = tb.bracket
    assert tb.radius == lo <= rho_star + 1e-12
    # the certificates' gap (1e-7 nats) over the slope of m gives a radius error ≪ 1e-4
    assert rho_star - 1e-4 <= lo and hi - lo <= 1e-5
    assert lo - 1e-4 <= rho_star <= hi + 1e-4


def test_refuting_point_shortens_the_bracket():
    """A certificate whose b♯(y_min) is below the target refutes every ρ ≥ ‖y_min − c‖ − e: on
    the two-particle case the bisection needs far fewer calls than log2(rho_max/tol)."""
    sc, z, pred = two_particle_case(scenario(2, N=2), m=40.0, sep=0.2, w1=0.3)
    certs = po.certificates(z, pred, sc, np.zeros(2), 0.0, bound="joint")
    e = e_of(sc, 2)
    u = np.array([1.0, 0.0])
    target = two_particle_barrier(sc, z, pred, (0.1 + e) * u, "joint")
    tb = tight_ball(z, pred, sc, centre=np.zeros(2), level=target - certs.Delta_r, rho_max=5.0,
                    certs=certs, search=TightSearch(tol=1e-4, delta_r="y0"))
    assert tb.radius is not None and tb.radius <= 0.1 + 1e-12
    # (+ 3: the finer second tries at radii whose certificate straddles the target)
    assert tb.evaluations < math.log2(5.0 / 1e-4) + 3


def test_the_y0_drop_needs_the_certificates():
    rng = np.random.default_rng(3)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.1)
    certs = po.certificates(z, pred, sc, np.zeros(2), 1.0)
    with pytest.raises(ParameterError) as ei:  # their Δ_r is the one "y0" uses
        tight_ball(z, pred, sc, centre=np.zeros(2), level=1.0, rho_max=0.3,
                   search=TightSearch(delta_r="y0"))
    assert ei.value.field == "certs"
    a = tight_ball(z, pred, sc, centre=np.zeros(2), level=1.0, rho_max=0.3, certs=certs,
                   search=TightSearch(delta_r="y0"))
    assert isinstance(a, TightBall)
    assert a.Delta_r == certs.Delta_r
    d = a.to_dict()
    assert set(d) >= {"centre", "radius", "bracket", "level", "e", "Delta_r",
                      "conditional_on_y0", "lower_bound", "certificate", "evaluations",
                      "seconds", "reason"}
    import json

    json.dumps(d)


def test_jittered_resampling_is_uncertified():
    """Jitter with resampling_bound "none": a triggered Δ_r has no certificate, so no radius
    (reason given); by default the jittered bound (pcbf.jitter) gives one, and says so."""
    rng = np.random.default_rng(4)
    sc0 = scenario(2, N=30, resampling="systematic", jitter=0.05)
    sc = sc0.with_(privacy={"resampling_bound": "none"})
    z, pred = random_case(rng, sc, 30, 0.3)
    z = po.Belief(z.x, z.r, z.t, z.xhat, z.P, 8.0 * z.logw)  # N_eff ≪ N0: triggers
    certs = po.certificates(z, pred, sc, np.zeros(2), 1.0)
    assert certs.resampling_triggered and certs.Delta_r is None
    tb = tight_ball(z, pred, sc, centre=np.zeros(2), level=0.0, rho_max=0.3, certs=certs,
                    search=TightSearch(delta_r="y0"))
    assert tb.radius is None and tb.evaluations == 0
    assert tb.reason.startswith("Delta_r_uncertified")
    certs = po.certificates(z, pred, sc0, np.zeros(2), 1.0)
    assert certs.Delta_r is not None and certs.resampling_bound == "jitter"


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "change, field",
    [
        ({"centre": [0.0]}, "centre"),
        ({"centre": [0.0, float("nan")]}, "centre"),
        ({"level": float("inf")}, "level"),
        ({"level": "a"}, "level"),
        ({"rho_max": -0.1}, "rho_max"),
        ({"rho_max": float("nan")}, "rho_max"),
        ({"kind": "exact"}, "bound"),
        ({"certs": "c"}, "certs"),
        ({"search": {"tol": 1e-3}}, "search"),
        ({"deadline": "soon"}, "deadline"),
    ],
)
def test_bad_input(change, field):
    rng = np.random.default_rng(6)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.1)
    kw = {"centre": np.zeros(2), "level": 1.0, "rho_max": 0.2, **change}
    with pytest.raises(ParameterError) as ei:
        tight_ball(z, pred, sc, **kw)
    assert ei.value.field == field


@pytest.mark.parametrize(
    "change, field",
    [
        ({"tol": 0.0}, "tol"),
        ({"tol": -1.0}, "tol"),
        ({"tol": float("nan")}, "tol"),
        ({"cert_tol": 0.0}, "cert_tol"),
        ({"cert_tol": "a"}, "cert_tol"),
        ({"max_cells": 0}, "max_cells"),
        ({"max_cells": 2.5}, "max_cells"),
        ({"max_cells": True}, "max_cells"),
        ({"delta_r": "worst"}, "delta_r"),
    ],
)
def test_search_settings_refused_by_name(change, field):
    with pytest.raises(ParameterError) as ei:
        TightSearch(**change)
    assert ei.value.field == field


def test_kind_must_match_the_certificates():
    rng = np.random.default_rng(7)
    sc = scenario(2)
    z, pred = random_case(rng, sc, 30, 0.1)
    certs = po.certificates(z, pred, sc, np.zeros(2), 0.0, bound="joint")
    with pytest.raises(ParameterError) as ei:
        tight_ball(z, pred, sc, centre=np.zeros(2), level=1.0, rho_max=0.2, certs=certs,
                   kind="sound")
    assert ei.value.field == "kind"


# --------------------------------------------------------------------------- Δ_r over a ball
def _near_trigger_case(rng, sc, N, spread, wscale):
    """A belief whose N_eff(z♯(y)) crosses N0 inside the ball for some wscale."""
    z, pred = random_case(rng, sc, N, spread)
    return po.Belief(z.x, z.r, z.t, z.xhat, z.P, wscale * z.logw), pred


@settings(max_examples=25, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    resampling=st.sampled_from(["paper", "systematic"]),
    fresh=st.sampled_from([0.0, 0.1]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    mode=st.sampled_from(["sound", "paper"]),
    wscale=st.sampled_from([0.0, 0.3, 1.0, 3.0]),
    spread=st.sampled_from([0.02, 0.1]),
)
def test_delta_r_over_ball_bounds_every_point(seed, n, resampling, fresh, kind, mode, wscale,
                                              spread):
    """D ≥ Lemma 2's Δ_r(y) (pcbf.lemma2.Delta_r, an independent pointwise computation) at
    dense points y of the ball; can_trigger False ⇒ no point triggers and D = 0."""
    from pcbfopt.pcbf.lemma2 import Delta_r
    from pcbfopt.pcbf.tight import delta_r_over_ball

    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, spread, wscale)
    c, R = spread * 0.3 * rng.standard_normal(n), 0.15
    d = delta_r_over_ball(z, pred, sc, c, R, kind=kind, mode=mode, max_cells=400)
    assert d.value is not None and not d.conditional_on_y0
    P = few_points(rng, c, R, n)
    vals = [Delta_r(z, pred, sc, p, mode=mode, bound=kind) for p in P]
    worst = max(v.value for v in vals)
    assert worst <= d.value + 1e-9, (worst, d.value)
    assert d.lower <= d.value
    if not d.can_trigger:
        assert d.value == 0.0 and not any(v.triggered for v in vals)


def test_delta_r_over_ball_zero_when_no_resampling_can_happen():
    """Equal centres and curvatures and equal weights: z♯(y) = z for every y, N_eff = N > N0:
    Δ_r = 0 on any ball, proven on the first cell — also under jitter (no resampling at all)."""
    from pcbfopt.pcbf.tight import delta_r_over_ball

    rng = np.random.default_rng(8)
    for jitter in (0.0, 0.05):
        sc = scenario(2, N=30, resampling="systematic", jitter=jitter)
        z, _ = random_case(rng, sc, 30, 0.0)
        z = po.Belief(z.x, z.r, z.t, z.xhat, z.P, np.zeros(30))
        M = np.broadcast_to(400.0 * np.eye(2), (30, 2, 2)).copy()
        pred = Prediction(a=np.zeros((30, 2)), M=M, c=np.zeros(30), prior=np.linalg.inv(M),
                          Sinv=M.copy(), filter="consistent")
        d = delta_r_over_ball(z, pred, sc, np.zeros(2), 0.5)
        assert d.value == 0.0 and not d.can_trigger and d.cells == 1


def test_delta_r_over_ball_jitter_uncertified_when_it_can_trigger():
    from pcbfopt.pcbf.tight import delta_r_over_ball

    rng = np.random.default_rng(9)
    sc = scenario(2, N=30, resampling="systematic", jitter=0.05)
    z, pred = _near_trigger_case(rng, sc, 30, 0.2, 8.0)
    d = delta_r_over_ball(z, pred, sc, np.zeros(2), 0.2)
    assert d.value is None and d.can_trigger and d.reason.startswith("Delta_r_uncertified")
    none = sc.with_(privacy={"resampling_bound": "none"})
    tb = tight_ball(z, pred, none, centre=np.zeros(2), level=-50.0, rho_max=0.2)
    assert tb.radius is None and tb.reason.startswith("Delta_r_uncertified")
    # the jittered bound (default): b(z') ≥ min(L, J) ≥ a level far below
    tb = tight_ball(z, pred, sc, centre=np.zeros(2), level=-50.0, rho_max=0.2)
    assert tb.radius == 0.2 and tb.resampling_bound == "jitter"
    assert tb.resampling is not None and tb.resampling.value >= -50.0


@settings(max_examples=8, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       resampling=st.sampled_from(["paper", "systematic"]), q=st.sampled_from([0.3, 0.7]))
def test_unconditional_ball_is_certified(seed, n, resampling, q):
    """delta_r="ball": b♯(y) − Δ_r(y) ≥ level at dense points y of B(c, ρ_tight + e), Δ_r(y) the
    pointwise Lemma 2 at y (what the statement needs for every observable y of the ball)."""
    from pcbfopt.pcbf.lemma2 import Delta_r

    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c = 0.03 * rng.standard_normal(n)
    e = e_of(sc, n)
    m_hi = dense_min(z, pred, sc, c, 0.3 + e, "sound", rng)
    b_c = float(barrier_sharp(z, pred, c, sc))
    level = m_hi + q * (b_c - m_hi)
    tb = tight_ball(z, pred, sc, centre=c, level=level, rho_max=0.3,
                    search=TightSearch(cert_tol=1e-2, max_cells=3000))
    assert not tb.conditional_on_y0
    if tb.radius is None:
        return
    P = few_points(rng, c, tb.radius + e, n)
    b = barrier_sharp(z, pred, P, sc)
    D = np.array([Delta_r(z, pred, sc, p).value for p in P])
    assert np.all(b - D >= level - 1e-9), float(np.min(b - D - level))
    assert np.all(D <= tb.Delta_r + 1e-9)


# --------------------------------------------------------------------------- Monte Carlo
def _tracking_case(resampling, fresh, t_snap, seed=1, N=200):
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = po.Scenario.from_dict({"observer": {"N": N, "N0": N // 2, "resampling": resampling,
                                             "fresh": fresh}})
    res = simulate(sc, SimulationSettings(controller="track", seed=seed, exact_kl_every=0),
                   snapshot_times=[t_snap])
    t, z = res.snapshots[0]
    k = int(round(t / sc.dt))
    x = np.array([res.log["x0"][k], res.log["x1"][k]])
    return sc, z, po.predict(z, sc), x, t


def _boundary_frequency(sc, z, pred, x, tb, draws, rng):
    """The observer's real step at p(u) on the ball's boundary (towards the certificate's
    minimiser): y = x + Δt(u + d) + ξ, d uniform in d̄𝔹, ξ ~ N(0, Δ), then
    pcbfopt.observer.filter.update and resample (its own random numbers). Returns the count of
    b(z') ≥ level, and how many steps resampled."""
    from pcbfopt.observer.filter import resample, update

    v = tb.certificate.y_min - tb.centre
    nv = float(np.linalg.norm(v))
    v = v / nv if nv > 0 else np.eye(sc.n)[0]
    p = tb.centre + tb.radius * v
    u = (p - x) / sc.dt
    Lc = np.linalg.cholesky(sc.Delta)
    ok = trig = 0
    for _ in range(draws):
        g = rng.standard_normal(sc.n)
        d = sc.dbar * g / np.linalg.norm(g) * rng.random() ** (1.0 / sc.n)
        y = x + sc.dt * (u + d) + Lc @ rng.standard_normal(sc.n)
        zs = update(z, pred, y, sc)
        z1 = resample(zs, sc, rng, y=y)
        trig += z1 is not zs
        ok += po.barrier(z1, sc) >= tb.level
    return ok, trig


@pytest.mark.slow
@pytest.mark.parametrize("resampling, fresh, t_snap, alpha, resamples", [
    ("systematic", 0.0, 2.0, 0.5, True),
    ("systematic", 0.0, 4.0, 0.2, True),
    ("paper", 0.05, 4.0, 0.2, False),
    ("systematic", 0.05, 1.0, 0.2, True),  # fresh particles: Bennett/Markov tail, paired cells
])
def test_boundary_event_monte_carlo(resampling, fresh, t_snap, alpha, resamples):
    """At p(u) on the tight ball's boundary, the real observation noise, disturbance,
    update and resampling keep b(z') ≥ level with frequency whose one-sided Clopper–Pearson
    lower bound (confidence 0.99) is ≥ 1 − δ_f (beliefs of the default scenario's tracking
    run, N = 200, N0 = 100, Δ_r the worst case over the ball). In the systematic cases the real
    step resamples on every draw (Δ_r > 0 is what the ball pays for)."""
    from pcbfopt.pcbf.sampled import clopper_pearson_lower
    from pcbfopt.pcbf.theorem2 import delta_f

    sc, z, pred, x, t = _tracking_case(resampling, fresh, t_snap)
    certs = po.certificates(z, pred, sc, x, t)
    c, xq = np.array(certs.chebyshev_center), np.array(certs.envelope_center)
    rho_max = float(np.linalg.norm(c - xq) + certs.envelope_radius)
    tb = tight_ball(z, pred, sc, centre=c, level=alpha * certs.b, rho_max=rho_max, certs=certs)
    assert tb.radius is not None and tb.radius > 0 and not tb.conditional_on_y0
    if fresh > 0 and resampling == "systematic":
        assert tb.paired is not None  # the case exercises the drop paired per cell
    M = 300
    ok, trig = _boundary_frequency(sc, z, pred, x, tb, M, np.random.default_rng(0))
    if resamples:
        # the drop is paid: subtracted from L, or inside the paired bound of a ball that triggers
        assert trig > M // 2
        assert tb.Delta_r > 0 or (tb.paired is not None and tb.paired.can_trigger)
    df = delta_f(sc.privacy.delta1, sc.privacy.delta2)
    assert clopper_pearson_lower(ok, M, 0.99) >= 1 - df, (ok, M)


@pytest.mark.slow
def test_conditional_ball_fails_where_the_real_y_resamples():
    """Why Δ_r is the worst case over the ball by default: with Δ_r conditional on y0 (no
    resampling at z♯(y0), Δ_r = 0) the ball reaches where the real y triggers a resampling (5 %
    fresh particles here), and at its boundary the event fails far more often than δ_f — the
    Clopper–Pearson upper bound is below 1 − δ_f; the unconditional ball keeps it."""
    from scipy.stats import beta

    from pcbfopt.pcbf.sampled import clopper_pearson_lower
    from pcbfopt.pcbf.theorem2 import delta_f

    sc, z, pred, x, t = _tracking_case("paper", 0.05, 5.0)
    certs = po.certificates(z, pred, sc, x, t)
    c, xq = np.array(certs.chebyshev_center), np.array(certs.envelope_center)
    rho_max = float(np.linalg.norm(c - xq) + certs.envelope_radius)
    df = delta_f(sc.privacy.delta1, sc.privacy.delta2)
    tb = tight_ball(z, pred, sc, centre=c, level=0.2 * certs.b, rho_max=rho_max, certs=certs,
                    search=TightSearch(delta_r="y0"))
    assert tb.conditional_on_y0 and tb.Delta_r == 0.0 and not certs.resampling_triggered
    M = 200
    ok, trig = _boundary_frequency(sc, z, pred, x, tb, M, np.random.default_rng(1))
    assert trig > 0
    upper = float(beta.ppf(0.99, ok + 1, M - ok)) if ok < M else 1.0
    assert upper < 1 - df, (ok, M)
    tu = tight_ball(z, pred, sc, centre=c, level=0.2 * certs.b, rho_max=rho_max, certs=certs)
    assert not tu.conditional_on_y0
    assert tu.radius is None or tu.radius < tb.radius
    if tu.radius is not None and tu.radius > 0:
        ok, _ = _boundary_frequency(sc, z, pred, x, tu, 300, np.random.default_rng(2))
        assert clopper_pearson_lower(ok, 300, 0.99) >= 1 - df


@settings(max_examples=12, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       resampling=st.sampled_from(["paper", "systematic"]), fresh=st.sampled_from([0.0, 0.1]),
       kind=st.sampled_from(["sound", "joint", "paper"]))
def test_delta_r_over_a_small_ball_is_the_pointwise_value(seed, n, resampling, fresh, kind):
    """On a ball of radius 1e-6 around a triggering y the cells' brackets are exact to ~1e-4,
    so D is Lemma 2's Δ_r(y) to within 0.1 nats (and never below it): the bound is tight, not
    only valid (what is left: the paper scheme's copy total, bracketed by N − N_eff ≤ Σ N_a)."""
    from pcbfopt.pcbf.lemma2 import Delta_r
    from pcbfopt.pcbf.tight import delta_r_over_ball

    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 3.0)
    c = 0.03 * rng.standard_normal(n)
    dr = Delta_r(z, pred, sc, c, bound=kind)
    d = delta_r_over_ball(z, pred, sc, c, 1e-6, kind=kind)
    if not dr.triggered:
        assert d.value >= 0.0
        return
    assert dr.value <= d.value + 1e-9, (dr.value, d.value)
    if resampling == "paper" and fresh > 0:
        return  # the truncated copy list has no floors: valid, not tight (module docstring)
    assert d.value <= dr.value + 0.1, (dr.value, d.value)


# --------------------------------------------------------------------------- monotone in level
def _check_witness(tb, z, pred, sc, kind, level, Dr0):
    """The refutation at ρ_hi, checked from scratch: the witness points lie in B(c, ρ_hi + e)
    and b♯(y_b) − d < level, d = Lemma 2 at y_d (pointwise), the constant Δ_r, or 0."""
    from pcbfopt.pcbf.lemma2 import Delta_r

    yb, yd = tb.witness
    R = tb.bracket[1] + tb.e
    for p in (yb, yd):
        if p is not None:
            assert np.linalg.norm(p - tb.centre) <= R * (1 + 1e-9) + 1e-12
    b = float(barrier_sharp(z, pred, yb, sc, kind=kind))
    if yd is not None:
        d = Delta_r(z, pred, sc, yd, bound=kind).value
        assert d is None or b - d < level, (b, d, level)
    else:
        assert b - (Dr0 if Dr0 is not None else 0.0) < level, (b, Dr0, level)


@settings(max_examples=16, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    delta_r=st.sampled_from(["y0", "ball", "cells"]),
    wscale=st.sampled_from([0.3, 1.0]),
    q=st.sampled_from([(0.2, 0.6), (0.5, 0.8)]),
    cells=st.sampled_from([3000, 1]),
    resampling=st.sampled_from(["paper", "systematic"]),
)
def test_radius_monotone_in_level_and_bracket_refuted(seed, n, delta_r, wscale, q, cells,
                                                       resampling):
    _monotone_case(seed, n, delta_r, wscale, q, cells, resampling)


@pytest.mark.parametrize("seed, n, wscale, resampling", [
    (2, 2, 1.0, "paper"), (5, 2, 1.0, "systematic"),
])
def test_radius_monotone_worst_case_delta_r(seed, n, wscale, resampling):
    """The same with Δ_r the worst case over the ball (the default) and the full budget."""
    _monotone_case(seed, n, "ball", wscale, (0.2, 0.6), 3000, resampling)


def _monotone_case(seed, n, delta_r, wscale, q, cells, resampling):
    """For levels l1 < l2: radius(l1) ≥ radius(l2) − tol (a radius that qualifies at l2
    qualifies at l1, and ρ_hi(l1) is refuted at l1), and each bracket's upper end is refuted by
    its witness or is rho_max, unless an evaluation was inconclusive. cells = 1 (no split, 4 on
    the second try) makes most certificates undecided: they must not count as failing."""
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=0.0)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, wscale)
    x, t = np.zeros(n), 1.0
    certs = po.certificates(z, pred, sc, x, t)
    c = 0.03 * rng.standard_normal(n)
    e = e_of(sc, n)
    rho_max = 0.4
    m_hi = dense_min(z, pred, sc, c, rho_max + e, "sound", rng)
    m_e = dense_min(z, pred, sc, c, e, "sound", rng)  # levels between: interior radii
    levels = [m_hi + f * (m_e - m_hi) for f in q]
    if delta_r == "y0" and certs.Delta_r is not None:
        levels = [lv - certs.Delta_r for lv in levels]
    if delta_r in ("ball", "cells"):  # below by the worst Δ_r over B(c, e): some radius can
        # qualify
        from pcbfopt.pcbf.tight import delta_r_over_ball

        De = delta_r_over_ball(z, pred, sc, c, e).value
        levels = [lv - (De if De is not None else 0.0) for lv in levels]
    search = TightSearch(cert_tol=1e-2, max_cells=cells, delta_r=delta_r)
    tbs = [tight_ball(z, pred, sc, centre=c, level=lv, rho_max=rho_max, certs=certs,
                      search=search) for lv in levels]
    for tb, lv in zip(tbs, levels, strict=True):
        if tb.radius is None:
            continue
        lo, hi = tb.bracket
        assert tb.radius == lo <= hi <= rho_max
        if tb.inconclusive == 0:
            assert hi - lo <= tb.tol * (1 + 1e-12) or hi == rho_max
            if hi < rho_max:
                _check_witness(tb, z, pred, sc, "sound", lv, certs.Delta_r)
        elif tb.witness is not None:
            _check_witness(tb, z, pred, sc, "sound", lv, certs.Delta_r)
    r1, r2 = tbs[0], tbs[1]
    if r2.radius is not None:
        assert r1.radius is not None
        if r1.inconclusive == 0:
            assert r1.radius >= r2.radius - r1.tol * (1 + 1e-12), (r1.bracket, r2.bracket)


def test_undecided_certificate_is_not_a_refutation():
    """The finding of the wiring helper, in the form it takes: with one cell per certificate
    nothing is decided past the root, and no radius may then be reported as failing — the
    bracket's upper end stays rho_max (or carries a witness) and the radius is never above
    the one a full budget certifies."""
    rng = np.random.default_rng(5)
    sc = scenario(2, N=40)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 0.3)
    c = np.zeros(2)
    certs = po.certificates(z, pred, sc, np.zeros(2), 1.0)
    e = e_of(sc, 2)
    m_hi = dense_min(z, pred, sc, c, 0.4 + e, "sound", rng)
    level = m_hi + 0.5 * (dense_min(z, pred, sc, c, e, "sound", rng) - m_hi) - certs.Delta_r
    full = tight_ball(z, pred, sc, centre=c, level=level, rho_max=0.4, certs=certs,
                      search=TightSearch(delta_r="y0"))
    tiny = tight_ball(z, pred, sc, centre=c, level=level, rho_max=0.4, certs=certs,
                      search=TightSearch(delta_r="y0", max_cells=1))
    assert full.radius is not None and full.inconclusive == 0 and full.witness is not None
    assert tiny.radius is None or tiny.radius <= full.bracket[1]
    if tiny.witness is None:
        assert tiny.bracket[1] == 0.4 or tiny.radius is None
        assert tiny.inconclusive > 0
    else:
        _check_witness(tiny, z, pred, sc, "sound", level, certs.Delta_r)


def test_an_undecided_end_stops_the_bisection_coarser_and_the_radius_stays_valid():
    """Against the robust observer the jittered bound leaves radii undecided (neither certified
    nor refuted). Those above the least undecided one are not known to fail: the bisection stops
    within 1/32 of e + rho_max of it, in fewer questions than the tolerance alone would take,
    and the radius it returns is still one whose certificate and jittered bound qualified."""
    from pcbfopt.experiments.builtin import builtin_step
    from pcbfopt.program.builder import step_data

    sc = po.Scenario.from_dict({"observer": {"N": 200, "N0": 100, "resampling": "systematic",
                                             "jitter": 0.1}, "privacy": {"objective": "privacy"}})
    z, pred, x, t, _ = builtin_step(sc, t=3.0)
    d = step_data(z, pred, sc, x, t, privacy="tight")
    rho_max = float(np.linalg.norm(d.tight_centre() - d.xq)) + max(d.env_r, 0.0)
    tb = tight_ball(z, pred, sc, centre=d.tight.centre, level=d.tight.level, rho_max=rho_max,
                    certs=d.certs, kind=d.bound, search=TightSearch(method="bisection"))
    assert tb.radius is not None and tb.unresolved is not None and tb.inconclusive > 0
    top = min(tb.unresolved, tb.bracket[1])
    assert tb.tol < top - tb.radius <= (tb.e + rho_max) / 32 * (1 + 1e-12)
    assert tb.evaluations < math.log2((tb.e + rho_max) / tb.tol)
    assert tb.lower_bound >= tb.level
    assert tb.resampling is not None
    assert not tb.resampling.can_trigger or tb.resampling.value >= tb.level


def test_rho_max_gets_the_second_try():
    """The privacy agent's first step against the systematic observer: the whole range
    qualifies, but only after the paired search's second, finer try at rho_max (the first stops
    short of the level). A bisection that skipped that try would bisect down below rho_max; the
    cover search must split until every cell of the whole ball reaches the level."""
    from pcbfopt.experiments.builtin import builtin_step
    from pcbfopt.program.builder import step_data

    sc = po.Scenario.from_dict({"observer": {"N": 1000, "N0": 500, "resampling": "systematic"},
                                "privacy": {"objective": "privacy"}})
    z, pred, x, t, _ = builtin_step(sc, t=0.0)
    d = step_data(z, pred, sc, x, t, privacy="tight")
    rho_max = float(np.linalg.norm(d.tight_centre() - d.xq)) + max(d.env_r, 0.0)
    for method in ("bisection", "cover"):
        tb = tight_ball(z, pred, sc, centre=d.tight.centre, level=d.tight.level,
                        rho_max=rho_max, certs=d.certs, kind=d.bound,
                        search=TightSearch(method=method))
        assert tb.radius == pytest.approx(rho_max) and tb.paired is not None
        assert tb.paired.value >= tb.level
        assert tb.evaluations <= 6
