"""The step program builder (method.md §5) against independent references.

- certified + track: the solution is the projection of u_nom onto the intersection of the two
  balls, computed here in closed form (2-D) or by dense sampling (3-D);
- the linearised constraint's gradient is a finite difference of b♯ (certificates.barrier_sharp);
- the certified ball keeps the barrier event of Lemma 1 at the claimed probability (Monte Carlo,
  one-sided 95 % Clopper–Pearson lower bound);
- every construction-level empty constraint gives a program every backend calls infeasible, and
  solve_step reports it without a backend call; bad input raises ParameterError.

Radii are chosen through β: β(s) = Δ_r + c_B(ψ + G(s + e)) with G(s) = L s (paper) or
k s + dM s²/2 (sound), written out here from method.md §4.4, so the privacy ball has radius s.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import beta as beta_dist

from pcbfopt.analysis.report import step_report
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import barrier
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict, update
from pcbfopt.pcbf.chebyshev import chebyshev_center
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.step import Certificates, certificates
from pcbfopt.program.builder import EPS_PRIVACY, build_step, step_data
from pcbfopt.program.solution import Status
from pcbfopt.program.solve import solve_step
from pcbfopt.scenario import Scenario
from pcbfopt.solvers import Solver, available, solve

HYP = settings(max_examples=30, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- random steps
def make_scenario(n: int = 2, obs_std: float = 0.5, N: int = 30, N0: int = 1, **privacy):
    return Scenario.from_dict({
        "domain": {"n": n},
        "observer": {"N": N, "N0": N0, "obs_std": obs_std},
        "privacy": privacy,
    })


def make_step(seed: int, n: int = 2, obs_std: float = 0.5, N: int = 30, spread: float = 0.3,
              N0: int = 1, **privacy):
    """A random belief near the reference, the agent near x_q(t_{k+1})."""
    rng = np.random.default_rng(seed)
    sc = make_scenario(n, obs_std, N, N0, **privacy)
    t = float(rng.uniform(0.0, 8.0))
    xq = sc.reference(t + sc.dt)
    x = xq + rng.normal(0.0, 0.08, n)
    center = xq + rng.normal(0.0, 0.3, n)
    xs, rs, ts = sc.domain.sample(rng, N)
    xhat = center + spread * rng.standard_normal((N, n))
    P = np.broadcast_to(sc.observer.P0, (N, n, n)).copy()
    logw = rng.normal(0.0, 1.0, N)
    z = Belief(xs, rs, ts, xhat, P, logw)
    return sc, z, predict(z, sc), x, t


def beta_for_radius(c: Certificates, s: float) -> float:
    """β with ρ_priv(β) = s: Δ_r + c_B(ψ + G(s + e)) (method.md §5),
    from the certificate scalars."""
    u = s + c.e
    G = c.L * u if c.mode == "paper" else c.k * u + 0.5 * c.dM * u * u
    return c.Delta_r + c.c_B * (c.psi + G)


def cloud_center(z, pred, mode):
    return chebyshev_center(z.xhat if mode == "paper" else pred.a)[0]


# --------------------------------------------------------------------------- references
def project_ball(v, c, r):
    d = v - c
    nd = np.linalg.norm(d)
    return v.copy() if nd <= r else c + d * (r / nd)


def project_two_balls_2d(v, c1, r1, c2, r2):
    """Projection of v onto B(c1, r1) ∩ B(c2, r2) in the plane (None if empty), by cases."""
    D = np.linalg.norm(c2 - c1)
    if r1 < 0 or r2 < 0 or D > r1 + r2:
        return None
    tol = 1e-12 * (1 + r1 + r2)
    if np.linalg.norm(v - c1) <= r1 and np.linalg.norm(v - c2) <= r2:
        return v.copy()
    p1 = project_ball(v, c1, r1)
    if np.linalg.norm(p1 - c2) <= r2 + tol:
        return p1
    p2 = project_ball(v, c2, r2)
    if np.linalg.norm(p2 - c1) <= r1 + tol:
        return p2
    # both constraints active: one of the two intersection points of the circles
    a = (r1**2 - r2**2 + D**2) / (2 * D)
    h = math.sqrt(max(r1**2 - a**2, 0.0))
    e = (c2 - c1) / D
    m = c1 + a * e
    perp = np.array([-e[1], e[0]])
    cands = [m + h * perp, m - h * perp]
    return min(cands, key=lambda p: np.linalg.norm(p - v))


def clopper_pearson_lower(k: int, n: int, conf: float = 0.95) -> float:
    return 0.0 if k == 0 else float(beta_dist.ppf(1 - conf, k, n - k + 1))


# --------------------------------------------------------------------------- certified + track
@HYP
@given(seed=st.integers(0, 10_000), f1=st.floats(0.05, 1.2), f2=st.floats(0.05, 1.2),
       mode=st.sampled_from(["sound", "paper"]), w0=st.floats(-2.0, 2.0),
       w1=st.floats(-2.0, 2.0))
def test_certified_track_is_projection_onto_two_balls_2d(seed, f1, f2, mode, w0, w1):
    sc, z, pred, x, t = make_step(seed, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    ybar = cloud_center(z, pred, mode)
    xq = sc.reference(t + sc.dt)
    dt = sc.dt
    Dq = float(np.linalg.norm(ybar - xq))
    s, rho = f1 * Dq, f2 * Dq  # radii of the privacy and the envelope ball in p-space
    beta = beta_for_radius(c, s)
    up, ut = (ybar - x) / dt, (xq - x) / dt
    u_nom = 0.5 * (up + ut) + np.array([w0, w1]) * (Dq / dt)
    prog = build_step(z, pred, sc, x, t, u_nom=u_nom, privacy="certified", mode=mode,
                      budget="beta", beta=beta, rho_next=sc.dbar * dt + rho, certs=c)
    ref = project_two_balls_2d(u_nom, up, s / dt, ut, rho / dt)
    sol = solve(prog, backend="clarabel")
    slack = (s + rho - Dq) / dt
    if abs(slack) < 1e-6 * (1 + Dq / dt):
        return  # tangent balls: the solver's tolerance decides
    if ref is None:
        assert sol.status is Status.infeasible
        return
    assert sol.status is Status.optimal
    np.testing.assert_allclose(sol.u, ref, rtol=0, atol=1e-6 * (1 + np.abs(ref).max()))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_certified_track_3d_beats_dense_sampling(seed):
    sc, z, pred, x, t = make_step(seed, n=3)
    c = certificates(z, pred, sc, x=x, t=t)
    dt = sc.dt
    ybar = cloud_center(z, pred, "sound")
    xq = sc.reference(t + dt)
    s = 0.6 * np.linalg.norm(ybar - xq) + 0.05
    rho = 0.6 * np.linalg.norm(ybar - xq) + 0.05
    up, ut = (ybar - x) / dt, (xq - x) / dt
    u_nom = ut + np.array([2.0, -1.0, 0.5]) * (s / dt)
    sol = solve_step(z, pred, sc, x, t, u_nom=u_nom, certs=c,
                     options=dict(privacy="certified", budget="beta",
                                  beta=beta_for_radius(c, s), rho_next=sc.dbar * dt + rho))
    assert sol.status is Status.optimal
    u = sol.u
    assert np.linalg.norm(u - up) <= s / dt * (1 + 1e-7)
    assert np.linalg.norm(u - ut) <= rho / dt * (1 + 1e-7)
    # dense sampling of the smaller ball, kept where both constraints hold
    rng = np.random.default_rng(seed)
    r = min(s, rho) / dt
    cen = up if s <= rho else ut
    g = rng.standard_normal((400_000, 3))
    g *= (r * rng.random(400_000) ** (1 / 3) / np.linalg.norm(g, axis=1))[:, None]
    P = cen + g
    ok = (np.linalg.norm(P - up, axis=1) <= s / dt) & (np.linalg.norm(P - ut, axis=1) <= rho / dt)
    assert ok.sum() > 100
    best = np.linalg.norm(P[ok] - u_nom, axis=1).min()
    dist = np.linalg.norm(u - u_nom)
    assert dist <= best + 1e-7
    assert dist >= best - 0.05 * r  # sampling resolution


# --------------------------------------------------------------------------- linearised
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("margin", ["nominal", "robust"])
def test_linearised_constraint_matches_finite_differences(n, margin):
    sc, z, pred, x, t = make_step(7 + n, n=n, obs_std=0.4)
    rng = np.random.default_rng(n)
    u_nom = (sc.reference(t + sc.dt) - x) / sc.dt + rng.normal(0, 0.5, n)
    c = certificates(z, pred, sc, x=x, t=t, y=x + sc.dt * u_nom)
    prog = build_step(z, pred, sc, x, t, u_nom=u_nom, privacy="linearised", margin=margin,
                      certs=c)
    assert prog.n_in == 1
    y0 = x + sc.dt * u_nom
    h = 1e-6
    fd = np.array([
        (barrier_sharp(z, pred, y0 + h * e, sc) - barrier_sharp(z, pred, y0 - h * e, sc)) / (2 * h)
        for e in np.eye(n)
    ])
    grad = prog.G[0] / (-sc.dt)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * (1 + np.abs(fd).max()))
    # at u = u_nom the constraint reads b♯(y0) − margin ≥ α b(z) + Δ_r
    m = 0.0
    if margin == "robust":
        ee = c.e
        m = c.c_B * (c.k * ee + 0.5 * c.dM * ee * ee)
    lhs_at_nom = prog.h[0] - prog.G[0] @ u_nom
    expect = barrier_sharp(z, pred, y0, sc) - m - sc.privacy.alpha * c.b - c.Delta_r
    assert lhs_at_nom == pytest.approx(expect, rel=1e-9, abs=1e-9)


def test_privacy_objective_is_the_linearised_gain():
    sc, z, pred, x, t = make_step(11, obs_std=0.4)
    prog = build_step(z, pred, sc, x, t, objective="privacy")
    y0 = sc.reference(t + sc.dt)
    h = 1e-6
    fd = np.array([(barrier_sharp(z, pred, y0 + h * e, sc) - barrier_sharp(z, pred, y0 - h * e,
                                                                            sc)) / (2 * h)
                   for e in np.eye(2)])
    ut = (y0 - x) / sc.dt
    np.testing.assert_allclose(prog.P, EPS_PRIVACY * np.eye(2))
    np.testing.assert_allclose(prog.q, -sc.dt * fd - EPS_PRIVACY * ut, rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------- Monte Carlo
@pytest.mark.parametrize("seed", [0, 1])
def test_certified_ball_boundary_keeps_lemma1_event(seed):
    """u on the certified ball's boundary: P[b(z♯) ≥ b(z) − Δ_b(p)] ≥ 1 − δ1 (mode sound)."""
    sc, z, pred, x, t = make_step(100 + seed, obs_std=0.3, N=40, spread=0.2)
    c = certificates(z, pred, sc, x=x, t=t)
    s = 0.05
    beta = beta_for_radius(c, s)
    d = step_data(z, pred, sc, x, t, privacy="certified", budget="beta", beta=beta, certs=c)
    assert d.rho_priv == pytest.approx(s, rel=1e-9)
    ybar = cloud_center(z, pred, "sound")
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(2)
    direction /= np.linalg.norm(direction)
    p = ybar + s * direction  # on the boundary
    u = (p - x) / sc.dt
    # Δ_b at p, from method.md §4.7: c_B(ψ + g(‖p − ȳ‖ + e)); equals β − Δ_r by construction
    Db = beta - c.Delta_r
    b0 = barrier(z, sc)
    draws = 2000
    L = np.linalg.cholesky(sc.Delta)
    g = rng.standard_normal((draws, 2))
    dist = sc.dbar * np.sqrt(rng.random(draws))[:, None] * g / np.linalg.norm(g, axis=1)[:, None]
    Y = x + sc.dt * (u + dist) + rng.standard_normal((draws, 2)) @ L.T  # d uniform in d̄𝔹
    ok = sum(barrier(update(z, pred, y, sc), sc) >= b0 - Db for y in Y)
    lower = clopper_pearson_lower(ok, draws)
    assert lower >= 1 - sc.privacy.delta1, (ok, draws, lower)


# --------------------------------------------------------------------------- empty constraints
def _empty_cases(sc, z, pred, x, t, c):
    return {
        "privacy_undefined": dict(privacy="certified", budget="beta",
                                  beta=max(1e-9, c.Delta_r + c.psi * 0.5)),
        "privacy_negative": dict(privacy="certified", budget="beta",
                                 beta=beta_for_radius(c, -0.5 * c.e)),
        "envelope": dict(rho_next=0.5 * sc.dbar * sc.dt),
        "mu_interval": dict(family="interpolation", rho_next=0.5 * sc.dbar * sc.dt),
    }


@pytest.mark.parametrize("case", ["privacy_undefined", "privacy_negative", "envelope",
                                  "mu_interval"])
def test_empty_constraint_is_infeasible_everywhere(case):
    sc, z, pred, x, t = make_step(5)
    c = certificates(z, pred, sc, x=x, t=t)
    opts = _empty_cases(sc, z, pred, x, t, c)[case]
    if case == "privacy_undefined":
        assert opts["beta"] < c.Delta_r + c.psi
    prog = build_step(z, pred, sc, x, t, certs=c, **opts)
    for backend in [b for b in ("clarabel", "daqp", "piqp") if b in available()]:
        assert solve(prog, backend=backend).status is Status.infeasible, backend
    sol = solve_step(z, pred, sc, x, t, certs=c, options=opts)
    assert sol.status is Status.infeasible
    assert sol.u is None and sol.x is None
    assert "before solving" in sol.backend_status


def test_uncertified_delta_r_is_infeasible():
    # systematic resampling with jitter triggers at z♯(y0) (N0 = N): Lemma 2 gives no Δ_r
    # (without jitter it is certified since the systematic Lemma 2)
    sc, z, pred, x, t = make_step(3, N=20, N0=20)
    sc = sc.with_(observer={"resampling": "systematic", "jitter": 0.1},
                  privacy={"resampling_bound": "none"})  # default: pcbf.jitter's bound
    c = certificates(z, pred, sc, x=x, t=t)
    assert c.resampling_triggered and c.Delta_r is None
    for priv in ("certified", "linearised"):
        prog = build_step(z, pred, sc, x, t, certs=c, privacy=priv)
        assert solve(prog, backend="clarabel").status is Status.infeasible
        sol = solve_step(z, pred, sc, x, t, certs=c, options={"privacy": priv})
        assert sol.status is Status.infeasible and "Delta_r_uncertified" in sol.backend_status


# --------------------------------------------------------------------------- family, box
@pytest.mark.parametrize("mode", ["sound", "paper"])
def test_interpolation_family_takes_the_least_mu(mode):
    sc, z, pred, x, t = make_step(21, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    ybar = cloud_center(z, pred, mode)
    xq = sc.reference(t + sc.dt)
    Dq = np.linalg.norm(ybar - xq)
    s = 0.4 * Dq  # the ball on the segment needs μ ≥ 1 − s/D_q = 0.6
    rho_next = sc.dbar * sc.dt + 0.9 * Dq  # envelope: μ ≤ 0.9
    sol = solve_step(z, pred, sc, x, t, certs=c,
                     options=dict(family="interpolation", privacy="certified", mode=mode,
                                  budget="alpha", alpha=0.0, rho_next=rho_next,
                                  beta=None))
    # budget (1 − α) b(z) = b(z): the radius that gives, by hand
    b = c.b
    v = (b - c.Delta_r) / c.c_B - c.psi
    if v < 0:
        assert sol.status is Status.infeasible
        return
    k, dM = (c.L, 0.0) if mode == "paper" else (c.k, c.dM)
    ginv = 2 * v / (math.sqrt(k * k + 2 * dM * v) + k)
    rp = ginv - c.e
    lo = max(0.0, 1 - rp / Dq) if rp >= 0 else math.inf
    hi = min(1.0, 0.9)
    if lo > hi:
        assert sol.status is Status.infeasible
        return
    assert sol.status is Status.optimal
    assert sol.mu == pytest.approx(lo, abs=1e-6)
    up, ut = (ybar - x) / sc.dt, (xq - x) / sc.dt
    np.testing.assert_allclose(sol.u, ut + sol.mu * (up - ut), atol=1e-6 * (1 + np.abs(up).max()))
    del s


@pytest.mark.parametrize("mode,seed,obs_std,spread", [
    ("paper", 21, 0.5, 0.3), ("paper", 23, 0.05, 0.05), ("sound", 21, 0.5, 0.3)])
def test_interpolation_family_least_mu_on_a_feasible_step(mode, seed, obs_std, spread):
    """The least μ of the interpolation family (track objective: ½μ²‖u_p − u_t‖² grows with μ)
    on a step that is feasible, against a hand computation from method.md §4/paper §6 with e = d̄Δt
    + κ_n and L (paper) recomputed here: the ball (1 − μ)D_q ≤ ρ_priv, the printed interval
    μA1 + (1 − μ)B1 + Δ_r ≤ β (paper; A1 > B1 in the first case, A1 < B1 in the second) and the
    envelope μ ≤ μ_max; checked on a μ grid too. With ρ_priv from the same β the ball is the
    binding constraint: 1 − s/(D_q − e − ψ/L) < 1 − s/D_q for the printed interval."""
    sc, z, pred, x, t = make_step(seed, mode=mode, obs_std=obs_std, spread=spread)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    n = sc.n
    d1 = sc.privacy.delta1
    lam = np.linalg.eigvalsh(sc.Delta)
    e = sc.dbar * sc.dt + math.sqrt(lam[-1] * (n + 2 * math.sqrt(n * math.log(1 / d1))
                                               - 2 * math.log(d1)))
    ybar = cloud_center(z, pred, mode)
    xq = sc.reference(t + sc.dt)
    Dq = float(np.linalg.norm(ybar - xq))
    pts = z.xhat if mode == "paper" else pred.a
    D = max(float(np.linalg.norm(p - q)) for p in pts for q in pts)
    cB = 3 if mode == "paper" else 1
    if mode == "paper":
        k, dM = D / lam[0], 0.0
    else:
        k, dM = c.k, c.dM
    G = lambda s: k * s + 0.5 * dM * s * s  # noqa: E731
    psi, Dr = c.psi, c.Delta_r
    s = 0.4 * Dq  # the ball alone needs μ ≥ 0.6
    beta = Dr + cB * (psi + G(s + e))
    rho_next = sc.dbar * sc.dt + 0.9 * Dq  # envelope: μ ≤ 0.9
    sol = solve_step(z, pred, sc, x, t, certs=c,
                     options=dict(family="interpolation", privacy="certified", mode=mode,
                                  budget="beta", beta=beta, rho_next=rho_next))
    A1, B1 = cB * (psi + k * e), cB * k * Dq  # paper, as printed
    lo = 0.6
    if mode == "paper":  # μ(A1 − B1) ≤ β − Δ_r − B1
        slope, rhs = A1 - B1, beta - Dr - B1
        assert (slope > 0) == (seed == 21)
        if slope < 0:
            lo = max(lo, rhs / slope)
        else:
            assert rhs >= 0.9 * slope
    assert lo <= 0.9 and sol.status is Status.optimal, (lo, sol.status)
    assert sol.mu == pytest.approx(lo, abs=1e-6)
    # a grid: every μ below the solver's violates a constraint, the solver's satisfies all
    for mu in np.linspace(0.0, 0.9, 901):
        ok = (1 - mu) * Dq <= s * (1 + 1e-12)
        if mode == "paper":
            ok = ok and mu * A1 + (1 - mu) * B1 + Dr <= beta * (1 + 1e-12)
        assert ok == (mu >= sol.mu - 1e-6), mu
    up, ut = (ybar - x) / sc.dt, (xq - x) / sc.dt
    np.testing.assert_allclose(sol.u, ut + sol.mu * (up - ut), atol=1e-6 * (1 + np.abs(up).max()))


def test_interpolation_segment_with_beta_matches_hand_interval():
    sc, z, pred, x, t = make_step(22)
    c = certificates(z, pred, sc, x=x, t=t)
    ybar = cloud_center(z, pred, "sound")
    xq = sc.reference(t + sc.dt)
    Dq = np.linalg.norm(ybar - xq)
    s = 0.3 * Dq
    beta = beta_for_radius(c, s)
    sol = solve_step(z, pred, sc, x, t, certs=c,
                     options=dict(family="interpolation", privacy="certified",
                                  budget="beta", beta=beta, rho_next=1.0))
    assert sol.status is Status.optimal
    assert sol.mu == pytest.approx(1 - s / Dq, abs=1e-6)


def test_input_box_is_respected_and_optimal():
    sc, z, pred, x, t = make_step(31)
    ut = (sc.reference(t + sc.dt) - x) / sc.dt
    u_max = 0.5 * np.abs(ut).max()
    sol = solve_step(z, pred, sc, x, t, options=dict(privacy="certified", budget="beta",
                                                     beta=1e6, u_max=u_max, rho_next=5.0))
    assert sol.status is Status.optimal
    assert np.all(np.abs(sol.u) <= u_max * (1 + 1e-8))
    # with huge balls the answer is the projection of u_t onto the box: a clip
    np.testing.assert_allclose(sol.u, np.clip(ut, -u_max, u_max), atol=1e-6)


def test_polytope_backend_stays_inside_the_balls():
    if "daqp" not in available():
        pytest.skip("daqp not installed")
    sc, z, pred, x, t = make_step(41)
    c = certificates(z, pred, sc, x=x, t=t)
    ybar = cloud_center(z, pred, "sound")
    xq = sc.reference(t + sc.dt)
    Dq = np.linalg.norm(ybar - xq)
    opts = dict(privacy="certified", budget="beta", beta=beta_for_radius(c, 0.7 * Dq),
                rho_next=sc.dbar * sc.dt + 0.7 * Dq)
    prog = build_step(z, pred, sc, x, t, certs=c, **opts)
    a = solve(prog, backend="clarabel")
    b = solve(prog, backend="daqp")
    assert a.status is Status.optimal and b.status is Status.optimal
    for cone in prog.cones:
        assert np.linalg.norm(cone.F @ b.x + cone.g) <= cone.d * (1 + 1e-9)
    # the polytope program is a restriction: its optimum is no better
    assert a.objective <= b.objective + 1e-9 * (1 + abs(b.objective))
    assert a.objective >= b.objective - 0.05 * (1 + abs(b.objective))


# --------------------------------------------------------------------------- report, reuse
SPEC_KEYS = (
    "H_lower b log_S_x log_S_r log_S_t log_S_joint chebyshev_center chebyshev_radius psi L "
    "kappa A1 B1 Delta_b Delta_r Delta_tot alpha alpha_thm2 delta_f mu_max mu_interval "
    "privacy_radius envelope_center envelope_radius feasible reasons status u mu backend "
    "solve_time_s conditional_on_y0"
).split()


def test_step_report_has_every_spec_key_and_delta_b_at_u():
    sc, z, pred, x, t = make_step(51)
    rep = step_report(z, pred, sc, x, t)
    for k in SPEC_KEYS:
        assert k in rep, k
    json.dumps(rep, allow_nan=False)
    assert rep["status"] == "optimal"
    u = np.array(rep["u"])
    p = x + sc.dt * u
    c = certificates(z, pred, sc, x=x, t=t)
    dist = np.linalg.norm(p - np.array(c.chebyshev_center)) + c.e
    expect = c.c_B * (c.psi + c.k * dist + 0.5 * c.dM * dist * dist)
    assert rep["Delta_b"] == pytest.approx(expect, rel=1e-12)
    assert rep["Delta_tot"] == pytest.approx(expect + c.Delta_r, rel=1e-12)
    # infeasible: Delta_b null, u null
    rep = step_report(z, pred, sc, x, t, options={"privacy": "certified", "budget": "beta",
                                                  "beta": 1e-6})
    assert rep["status"] == "infeasible" and rep["u"] is None and rep["Delta_b"] is None
    assert rep["feasible"] is False and "privacy_radius" in rep["reasons"]
    json.dumps(rep, allow_nan=False)


def test_reusing_certificates_gives_the_same_program():
    sc, z, pred, x, t = make_step(61)
    c = certificates(z, pred, sc, x=x, t=t)
    a = build_step(z, pred, sc, x, t)
    b = build_step(z, pred, sc, x, t, certs=c)
    for name in ("P", "q", "G", "h", "lb", "ub"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert [(k.F.tolist(), k.g.tolist(), k.d) for k in a.cones] == [
        (k.F.tolist(), k.g.tolist(), k.d) for k in b.cones]


def test_solve_step_default_backend_and_settings():
    """The backend defaults to ``sc.solver.backend``, the settings to ``sc.solver.settings``
    (they reach the backend: max_iter = 1 stops clarabel); a backend name takes the scenario's
    settings, a Solver made with its own settings does not read the scenario's."""
    sc, z, pred, x, t = make_step(62)
    sol = solve_step(z, pred, sc, x, t)
    assert sol.backend == sc.solver.backend == "clarabel" and sol.status is Status.optimal
    sol2 = solve_step(z, pred, sc, x, t, solver=Solver("clarabel", max_iter=50))
    np.testing.assert_allclose(sol.u, sol2.u, atol=1e-8)
    if "daqp" in available():  # another default backend, from the scenario
        sd = solve_step(z, pred, sc.with_(solver={"backend": "daqp"}), x, t)
        assert sd.backend == "daqp" and sd.status is Status.optimal
        np.testing.assert_allclose(sd.u, sol.u, atol=1e-6)
    s1 = sc.with_(solver={"settings": {"max_iter": 1}})
    stopped = solve_step(z, pred, s1, x, t)
    assert stopped.backend == "clarabel" and stopped.status is Status.max_iter
    assert solve_step(z, pred, s1, x, t, solver="clarabel").status is Status.max_iter
    own = solve_step(z, pred, s1, x, t, solver=Solver("clarabel", max_iter=50))
    assert own.status is Status.optimal  # the Solver's own settings


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kw, field", [
    ({"privacy": "exact"}, "privacy"),
    ({"family": "line"}, "family"),
    ({"objective": "max"}, "objective"),
    ({"budget": "gamma"}, "budget"),
    ({"mode": "exact"}, "mode"),
    ({"beta": -1.0}, "beta"),
    ({"beta": float("nan")}, "beta"),
    ({"budget": "beta"}, "beta"),
    ({"u_max": 0.0}, "u_max"),
    ({"alpha": 1.0}, "alpha"),
    ({"rho_next": -0.1}, "rho_next"),
    ({"colour": 1}, "colour"),
])
def test_bad_options_raise_naming_the_field(kw, field):
    sc, z, pred, x, t = make_step(71)
    with pytest.raises(ParameterError) as e:
        build_step(z, pred, sc, x, t, **kw)
    assert field in str(e.value)


def test_bad_inputs_raise():
    sc, z, pred, x, t = make_step(72)
    with pytest.raises(ParameterError, match="x"):
        build_step(z, pred, sc, np.zeros(3), t)
    with pytest.raises(ParameterError, match="t"):
        build_step(z, pred, sc, x, -1.0)
    with pytest.raises(ParameterError, match="u_nom"):
        build_step(z, pred, sc, x, t, u_nom=np.array([np.nan, 0.0]))
    c = certificates(z, pred, sc, x=x, t=t, mode="paper")
    with pytest.raises(ParameterError, match="mode"):
        build_step(z, pred, sc, x, t, certs=c)
    with pytest.raises(ParameterError, match="certs"):
        build_step(z, pred, sc, x, t, certs={"a": 1})
    from pcbfopt.errors import SolverNotFound

    with pytest.raises(SolverNotFound):
        solve_step(z, pred, sc, x, t, solver="nope")
    with pytest.raises(SolverNotFound):  # also on the short-circuit path
        solve_step(z, pred, sc, x, t, solver="nope", options={"rho_next": 0.0})


def test_po_step_and_po_certificates_stay_functions_after_importing_the_modules():
    import pcbfopt as po
    import pcbfopt.pcbf.step  # noqa: F401
    import pcbfopt.program.builder  # noqa: F401
    from pcbfopt.observer.filter import step as observer_step

    sc, z, pred, x, t = make_step(80)
    a = po.step(z, x, sc, np.random.default_rng(1))
    b = observer_step(z, x, sc, np.random.default_rng(1))
    np.testing.assert_array_equal(a.logw, b.logw)
    np.testing.assert_array_equal(a.xhat, b.xhat)
    assert callable(po.certificates) and po.certificates is pcbfopt.pcbf.step.certificates


# --------------------------------------------------------------------------- trusted builder
def _validated_copy(p):
    from pcbfopt.program.cone import SOC, Program

    return Program(np.array(p.P), np.array(p.q), A=np.array(p.A), b=np.array(p.b),
                   G=np.array(p.G), h=np.array(p.h), lb=np.array(p.lb), ub=np.array(p.ub),
                   cones=tuple(SOC(np.array(c.F), np.array(c.g), np.array(c.c), c.d)
                               for c in p.cones), names=p.names)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("opts", [
    {}, {"u_max": 3.0}, {"privacy": "linearised"}, {"objective": "privacy"},
    {"family": "interpolation", "beta": 0.05},
])
def test_trusted_builder_equals_validated_program(seed, opts):
    """program_from_data's unchecked construction gives the program the checks accept, and
    the same solution as the validated copy (also when infeasible)."""
    from pcbfopt.program.builder import program_from_data
    from pcbfopt.solvers import Solver

    sc, z, pred, x, t = make_step(seed, n=2 + seed % 2)
    d = step_data(z, pred, sc, x, t, **opts)
    p = program_from_data(d)
    v = _validated_copy(p)  # raises ProgramError if the trusted build were malformed
    for name in ("P", "q", "A", "b", "G", "h", "lb", "ub"):
        assert np.array_equal(getattr(p, name), getattr(v, name)), name
        assert not getattr(p, name).flags.writeable
    fast = Solver("clarabel")
    a, b = fast.solve(p), solve(v, "clarabel")
    assert a.status == b.status
    if a.u is not None:
        assert np.allclose(a.u, b.u, atol=1e-12)
    # the Solver object through solve_step equals the string backend
    s1 = solve_step(z, pred, sc, x, t, options=opts, solver=fast)
    s2 = solve_step(z, pred, sc, x, t, solver="clarabel", options=opts)
    assert s1.status == s2.status
    assert (s1.u is None) == (s2.u is None)
    if s1.u is not None:
        assert np.allclose(s1.u, s2.u, atol=1e-12)


def test_trusted_builder_rejects_non_finite_data():
    import dataclasses

    from pcbfopt.errors import ProgramError
    from pcbfopt.program.builder import program_from_data

    sc, z, pred, x, t = make_step(5)
    d = step_data(z, pred, sc, x, t)
    with pytest.raises(ProgramError, match="q"):
        program_from_data(dataclasses.replace(d, u_nom=np.array([np.nan, 0.0])))
    with pytest.raises(ProgramError):
        program_from_data(dataclasses.replace(d, ut=np.array([np.inf, 0.0])))


def test_solve_step_solver_is_a_name_a_solver_or_a_step_qp():
    sc, z, pred, x, t = make_step(6)
    with pytest.raises(ParameterError, match="solver"):
        solve_step(z, pred, sc, x, t, solver=3)
    with pytest.raises(ParameterError, match="solver"):
        solve_step(z, pred, sc, x, t, solver="")
    with pytest.raises(ParameterError, match="solver"):  # sampled re-solves: a name only
        solve_step(z, pred, sc, x, t, solver=Solver("clarabel"), options={"privacy": "sampled"},
                   rng=np.random.default_rng(0))
