"""The feasibility analyser against brute force, and the paper's tension.

- the analytic verdict equals a brute-force verdict — dense sampling of the next position over a
  box covering both balls (or of μ on the segment), plus clarabel's infeasibility certificate on
  the built program — on random steps, n = 2 and 3, modes paper and sound (hypothesis);
- the reported least β and least ϱ(t_{k+1}) are tight: feasible just above, infeasible just below;
- on the default scenario, the paper's certified program is infeasible at most steps of an
  observer watching the reference line, and the report names the failing condition;
- b(z) < β with budget="beta" is its own failed check; reasons match certificates().

Radii are set through β(s) = Δ_r + c_B(ψ + G(s + e)) written out from method.md §5.2 (test_step).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_step import beta_for_radius, cloud_center, make_step

from pcbfopt.analysis.feasibility import CHECKS, FeasibilityReport, analyse, grid_checks
from pcbfopt.errors import ParameterError
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict, step
from pcbfopt.pcbf.step import certificates
from pcbfopt.program.builder import build_step, step_data
from pcbfopt.program.solution import Status
from pcbfopt.scenario import Scenario
from pcbfopt.solvers import solve

HYP = settings(max_examples=40, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- brute force
def grid_points(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    m = 401 if n == 2 else 61
    axes = [np.linspace(lo[i], hi[i], m) for i in range(n)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    return P, float(np.max((hi - lo) / (m - 1)))


def sampled_two_balls(c1, r1, c2, r2, n):
    """Some sampled point in B(c1, r1) ∩ B(c2, r2)? (and the grid spacing)."""
    if r1 < 0 or r2 < 0:
        return False, 0.0
    lo = np.maximum(c1 - r1, c2 - r2)
    hi = np.minimum(c1 + r1, c2 + r2)
    if np.any(lo > hi):
        return False, 0.0
    P, h = grid_points(lo, hi, n)
    ok = (np.linalg.norm(P - c1, axis=1) <= r1) & (np.linalg.norm(P - c2, axis=1) <= r2)
    return bool(ok.any()), h


def clarabel_verdict(prog) -> bool | None:
    s = solve(prog, backend="clarabel").status
    if s is Status.optimal:
        return True
    if s is Status.infeasible:
        return False
    return None


# --------------------------------------------------------------------------- certified, free
@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       mode=st.sampled_from(["sound", "paper"]), f1=st.floats(-1.0, 1.3),
       f2=st.floats(-0.2, 1.3))
def test_certified_verdict_equals_brute_force(seed, n, mode, f1, f2):
    sc, z, pred, x, t = make_step(seed, n=n, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    ybar = cloud_center(z, pred, mode)
    xq = sc.reference(t + sc.dt)
    Dq = float(np.linalg.norm(ybar - xq))
    # s < −e: undefined radius; −e ≤ s < 0: negative radius; the envelope radius may be < 0
    s = f1 * Dq if f1 >= 0 else f1 * 2 * c.e
    env_r = f2 * Dq
    rho_next = max(0.0, sc.dbar * sc.dt + env_r)
    env_r = rho_next - sc.dbar * sc.dt
    beta = beta_for_radius(c, s) if s + c.e >= 0 else max(
        1e-9, c.Delta_r + c.c_B * c.psi * (1 + f1) * 0.5)
    assume(beta > 0)
    opts = dict(mode=mode, privacy="certified", budget="beta", beta=beta, rho_next=rho_next)
    rep = analyse(z, pred, sc, x, t, certs=c, **opts)
    margin = s + env_r - Dq
    radius_ok = s + c.e >= 0 and s >= 0 and env_r >= 0
    assume(not radius_ok or abs(margin) > 1e-6 * (1 + Dq))
    assume(abs(s) > 1e-9 and abs(env_r) > 1e-9)
    found, h = sampled_two_balls(ybar, s, xq, env_r, n) if radius_ok else (False, 0.0)
    cv = clarabel_verdict(build_step(z, pred, sc, x, t, certs=c, **opts))
    if found:
        assert rep.program_feasible
    if cv is not None:
        assert rep.program_feasible == cv
    truth = radius_ok and margin >= 0
    assert rep.program_feasible == truth
    if truth and min(margin / 2, s, env_r) > 2 * h * math.sqrt(n):
        assert found  # the sampling resolves the lens
    # the failing check names the reason
    if not truth:
        assert set(rep.reasons) & {"privacy_radius", "balls_disjoint", "envelope"}


# --------------------------------------------------------------------------- linearised, free
@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       mode=st.sampled_from(["sound", "paper"]), alpha=st.floats(0.0, 0.99),
       f2=st.floats(0.0, 2.0), margin=st.sampled_from(["nominal", "robust"]))
def test_linearised_verdict_equals_brute_force(seed, n, mode, alpha, f2, margin):
    sc, z, pred, x, t = make_step(seed, n=n, mode=mode, obs_std=0.6)
    rho_next = sc.dbar * sc.dt + f2 * 0.3
    opts = dict(mode=mode, privacy="linearised", alpha=alpha, rho_next=rho_next, margin=margin)
    d = step_data(z, pred, sc, x, t, **opts)
    rep = analyse(z, pred, sc, x, t, **opts)
    # brute force in p-space: the envelope ball ∩ {b♯(y0) + gᵀ(p − y0) − m ≥ α b + Δ_r}
    from pcbfopt.pcbf.sharp import barrier_sharp, barrier_sharp_gradient

    c = d.certs
    y0 = np.array(c.y0)
    g = barrier_sharp_gradient(z, pred, y0, sc, kind=c.bound)
    b0 = barrier_sharp(z, pred, y0, sc, kind=c.bound)
    m = 0.0
    if margin == "robust":
        e = c.e
        m = c.c_B * (c.L * e if mode == "paper" else c.k * e + 0.5 * c.dM * e * e)
    need = alpha * c.b + c.Delta_r
    xq = np.array(c.envelope_center)
    env_r = rho_next - sc.dbar * sc.dt
    best = b0 + g @ (xq - y0) + np.linalg.norm(g) * env_r - m  # max over the ball, by hand
    assume(abs(best - need) > 1e-6 * (1 + abs(need)))
    P, _ = grid_points(xq - env_r, xq + env_r, n)
    P = P[np.linalg.norm(P - xq, axis=1) <= env_r]
    found = bool(np.any(b0 + (P - y0) @ g - m >= need))
    cv = clarabel_verdict(build_step(z, pred, sc, x, t, **opts))
    if found:
        assert rep.program_feasible
    if cv is not None:
        assert rep.program_feasible == cv
    assert rep.program_feasible == (best >= need)


# --------------------------------------------------------------------------- interpolation
def hand_mu_interval(c, beta, mu_max, mode, rho_beta, Dq):
    """The §6 interval written out from method.md §4.11 (closed, within [0, μ_max])."""
    hi = min(1.0, mu_max)
    if mode == "paper":
        rhs = beta - c.Delta_r - c.B1
        slope = c.A1 - c.B1
        if slope > 0:
            return 0.0, min(hi, rhs / slope)
        if slope < 0:
            return max(0.0, rhs / slope), hi
        return (0.0, hi) if rhs >= 0 else (1.0, 0.0)
    if rho_beta is None or rho_beta < 0:
        return 1.0, 0.0
    if Dq <= rho_beta:
        return 0.0, hi
    return max(0.0, 1 - rho_beta / Dq), hi


@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       mode=st.sampled_from(["sound", "paper"]), f1=st.floats(0.0, 1.3),
       f2=st.floats(0.0, 1.3), box=st.one_of(st.none(), st.floats(0.3, 3.0)))
def test_interpolation_verdict_equals_brute_force(seed, n, mode, f1, f2, box):
    sc, z, pred, x, t = make_step(seed, n=n, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    ybar = cloud_center(z, pred, mode)
    xq = sc.reference(t + sc.dt)
    dt = sc.dt
    Dq = float(np.linalg.norm(ybar - xq))
    s = f1 * Dq
    env_r = f2 * Dq
    beta = beta_for_radius(c, s)
    ut, up = (xq - x) / dt, (ybar - x) / dt
    u_max = None if box is None else box * float(np.abs(ut).max())
    opts = dict(mode=mode, privacy="certified", family="interpolation", budget="beta",
                beta=beta, rho_next=sc.dbar * dt + env_r, u_max=u_max)
    rep = analyse(z, pred, sc, x, t, certs=c, **opts)
    mu_max = min(1.0, env_r / Dq)
    lo, hi = hand_mu_interval(c, beta, mu_max, mode, s, Dq)
    mus = np.linspace(-0.2, 1.2, 28_001)
    p = xq[None, :] + mus[:, None] * (ybar - xq)[None, :]
    u = ut[None, :] + mus[:, None] * (up - ut)[None, :]
    ok = (mus >= lo) & (mus <= hi)
    ok &= np.linalg.norm(p - ybar, axis=1) <= s
    ok &= np.linalg.norm(p - xq, axis=1) <= env_r
    if u_max is not None:
        ok &= np.all(np.abs(u) <= u_max, axis=1)
    # the exact feasible μ set is an interval; its ends, by hand
    ends_lo = [lo, 1 - s / Dq, -np.inf]
    ends_hi = [hi, env_r / Dq, np.inf]
    if u_max is not None:
        v = up - ut
        for i in range(n):
            if v[i] != 0:
                a, b = sorted(((-u_max - ut[i]) / v[i], (u_max - ut[i]) / v[i]))
                ends_lo.append(a)
                ends_hi.append(b)
            elif abs(ut[i]) > u_max:
                ends_lo.append(np.inf)
    width = min(ends_hi) - max(ends_lo)
    assume(abs(width) > 1e-6)
    cv = clarabel_verdict(build_step(z, pred, sc, x, t, certs=c, **opts))
    if ok.any():
        assert rep.program_feasible
    if cv is not None:
        assert rep.program_feasible == cv
    assert rep.program_feasible == (width >= 0)
    if width > 1e-4:
        assert ok.any()


# --------------------------------------------------------------------------- input box (solver)
@pytest.mark.parametrize("seed", range(8))
def test_box_verdict_by_solver_equals_sampling(seed):
    sc, z, pred, x, t = make_step(300 + seed)
    c = certificates(z, pred, sc, x=x, t=t)
    dt = sc.dt
    ybar = cloud_center(z, pred, "sound")
    xq = sc.reference(t + dt)
    Dq = float(np.linalg.norm(ybar - xq))
    rng = np.random.default_rng(seed)
    s, env_r = rng.uniform(0.3, 1.0) * Dq, rng.uniform(0.3, 1.0) * Dq
    up, ut = (ybar - x) / dt, (xq - x) / dt
    u_max = rng.uniform(0.2, 1.5) * float(np.abs(ut).max())
    opts = dict(privacy="certified", budget="beta", beta=beta_for_radius(c, s),
                rho_next=sc.dbar * dt + env_r, u_max=u_max)
    rep = analyse(z, pred, sc, x, t, certs=c, **opts)
    P, _ = grid_points(-u_max * np.ones(2), u_max * np.ones(2), 2)
    ok = (np.linalg.norm(P - up, axis=1) <= s / dt) & (np.linalg.norm(P - ut, axis=1) <= env_r / dt)
    box = rep.check("input_box")
    if s + env_r >= Dq:
        # lhs = min ‖u‖∞ over the two balls, by sampling the intersection
        Q, _ = grid_points(np.minimum(up - s / dt, ut - env_r / dt),
                           np.maximum(up + s / dt, ut + env_r / dt), 2)
        inter = Q[(np.linalg.norm(Q - up, axis=1) <= s / dt)
                  & (np.linalg.norm(Q - ut, axis=1) <= env_r / dt)]
        assert rep.method == "solver"
        sampled_min = np.abs(inter).max(axis=1).min()
        assert box.lhs <= sampled_min + 1e-7
        assert box.lhs >= sampled_min - 0.02 * (s + env_r) / dt
        if abs(box.lhs - u_max) > 0.02 * (s + env_r) / dt:
            assert rep.program_feasible == bool(ok.any())
        cv = clarabel_verdict(build_step(z, pred, sc, x, t, certs=c, **opts))
        if cv is not None and abs(box.lhs - u_max) > 1e-6 * (1 + u_max):
            assert rep.program_feasible == cv
    else:
        assert not rep.program_feasible and box.passed is None


# --------------------------------------------------------------------------- tightness
def _ok_but_barrier(rep: FeasibilityReport) -> bool:
    return not (set(rep.reasons) - {"barrier_below_beta"})


CONFIGS = [
    dict(privacy="certified"),
    dict(privacy="certified", family="interpolation"),
    dict(privacy="linearised"),
    dict(privacy="certified", u_max="box"),
]


@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       mode=st.sampled_from(["sound", "paper"]), f2=st.floats(0.05, 1.5),
       cfg=st.integers(0, len(CONFIGS) - 1))
def test_beta_min_is_tight(seed, n, mode, f2, cfg):
    sc, z, pred, x, t = make_step(seed, n=n, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    opts = dict(CONFIGS[cfg], mode=mode)
    if opts.get("u_max") == "box":
        opts["u_max"] = 1.5 * float(np.abs(np.array(c.u_t)).max())
    Dq = c.D_q
    opts["rho_next"] = sc.dbar * sc.dt + f2 * Dq
    rep = analyse(z, pred, sc, x, t, beta=1.0, certs=c, **opts)
    bmin = rep.beta_min
    if bmin is None:
        # no β helps: the β-independent part fails even at a huge β
        big = analyse(z, pred, sc, x, t, beta=1e12, certs=c, **opts)
        assert not _ok_but_barrier(big)
        return
    tol = 1e-7 if (opts.get("u_max") is None and opts.get("family") != "interpolation") else 1e-5
    above = analyse(z, pred, sc, x, t, beta=bmin * (1 + tol) + 1e-12, certs=c, **opts)
    below = analyse(z, pred, sc, x, t, beta=bmin * (1 - tol), certs=c, **opts)
    assert _ok_but_barrier(above), above.reasons
    assert not _ok_but_barrier(below), below.reasons
    at = analyse(z, pred, sc, x, t, beta=bmin, certs=c, **opts)
    if not rep.beta_min_attained:
        assert "beta_too_small" in at.reasons or not _ok_but_barrier(at)


@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       mode=st.sampled_from(["sound", "paper"]), f1=st.floats(0.05, 1.5),
       cfg=st.integers(0, len(CONFIGS) - 1))
def test_rho_min_is_tight(seed, n, mode, f1, cfg):
    sc, z, pred, x, t = make_step(seed, n=n, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    opts = dict(CONFIGS[cfg], mode=mode)
    if opts.get("u_max") == "box":
        opts["u_max"] = 1.5 * float(np.abs(np.array(c.u_t)).max())
    beta = beta_for_radius(c, f1 * c.D_q)
    rep = analyse(z, pred, sc, x, t, beta=beta, certs=c, **opts)
    rmin = rep.rho_min
    if rmin is None:
        big = analyse(z, pred, sc, x, t, beta=beta, rho_next=1e6, certs=c, **opts)
        assert not _ok_but_barrier(big)
        return
    tol = 1e-7 if (opts.get("u_max") is None and opts.get("family") != "interpolation") else 1e-5
    above = analyse(z, pred, sc, x, t, beta=beta, rho_next=rmin * (1 + tol) + 1e-12, certs=c,
                    **opts)
    assert _ok_but_barrier(above), above.reasons
    if rmin > 1e-9:
        below = analyse(z, pred, sc, x, t, beta=beta, rho_next=rmin * (1 - tol), certs=c,
                        **opts)
        assert not _ok_but_barrier(below), below.reasons
    # the program itself (clarabel) agrees a little above and below, for the ball program
    if cfg == 0 and rmin > 1e-6:
        prog_hi = build_step(z, pred, sc, x, t, certs=c, budget="beta", beta=beta,
                             rho_next=rmin * (1 + 1e-4), **CONFIGS[0], mode=mode)
        assert clarabel_verdict(prog_hi) is True
        if "balls_disjoint" in analyse(z, pred, sc, x, t, beta=beta, rho_next=rmin * (1 - 1e-4),
                                       certs=c, **opts).reasons:
            prog_lo = build_step(z, pred, sc, x, t, certs=c, budget="beta", beta=beta,
                                 rho_next=rmin * (1 - 1e-4), **CONFIGS[0], mode=mode)
            assert clarabel_verdict(prog_lo) is False


# --------------------------------------------------------------------------- the paper's tension
def test_default_scenario_paper_bounds_are_infeasible_at_most_steps():
    """Observer watching the reference line (y = x + noise): mode paper, certified."""
    sc = Scenario.default()
    rng = np.random.default_rng(2024)
    L = np.linalg.cholesky(sc.Delta)
    x = sc.agent.x0.copy()
    z = Belief.initial(sc, x + L @ rng.standard_normal(2), rng)
    steps = 60
    infeasible = 0
    named = []
    for k in range(steps):
        t = k * sc.dt
        x = sc.reference(t)
        if k:
            z = step(z, x + L @ rng.standard_normal(2), sc, rng)
        pred = predict(z, sc)
        rep = analyse(z, pred, sc, x, t, mode="paper", privacy="certified")
        if not rep.feasible:
            infeasible += 1
            assert rep.reasons
            named.extend(rep.reasons)
            assert rep.reasons[0] in rep.explain()
    assert infeasible >= 0.8 * steps
    assert "privacy_radius" in named  # ψ alone exceeds the budget: ρ_priv undefined
    # with the §6 level β = b(z_0) (z_0 in C^β), the paper's conditions fail too
    z0 = Belief.initial(sc, sc.agent.x0, np.random.default_rng(1))
    c0 = certificates(z0, predict(z0, sc), sc, x=sc.agent.x0, t=0.0, mode="paper")
    rep = analyse(z, predict(z, sc), sc, x, t, beta=c0.b, mode="paper", privacy="certified")
    assert not rep.feasible
    assert {"beta_too_small", "privacy_radius"} & set(rep.reasons)


# --------------------------------------------------------------------------- C^β and reasons
def test_barrier_below_beta_is_its_own_failed_check():
    sc, z, pred, x, t = make_step(500)
    c = certificates(z, pred, sc, x=x, t=t)
    b = c.b
    rep = analyse(z, pred, sc, x, t, beta=b * 1.5 + 1.0, privacy="certified")
    ch = rep.check("barrier_below_beta")
    assert ch.passed is False and ch.lhs == pytest.approx(b) and ch.rhs == pytest.approx(
        b * 1.5 + 1.0)
    assert "barrier_below_beta" in rep.reasons and not rep.feasible
    assert "C^β" in rep.explain()
    rep2 = analyse(z, pred, sc, x, t, beta=0.5 * b, privacy="certified")
    assert rep2.check("barrier_below_beta").passed is True
    assert "barrier_below_beta" not in rep2.reasons


@pytest.mark.parametrize("mode", ["sound", "paper"])
@pytest.mark.parametrize("seed", range(6))
def test_reasons_match_certificates(mode, seed):
    sc, z, pred, x, t = make_step(600 + seed, mode=mode)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    for s in (0.5 * c.D_q, -0.5 * c.e, -3 * c.e):
        beta = beta_for_radius(c, s) if s + c.e >= 0 else 0.5 * (c.Delta_r + c.psi)
        for budget, bb in (("beta", beta), ("alpha", None), ("alpha", beta)):
            pv = {"privacy": "certified", "budget": budget, "mode": mode}
            if bb is not None:
                pv["beta"] = bb
            sc2 = sc.with_(privacy=pv)
            cc = certificates(z, pred, sc2, x=x, t=t)
            rep = analyse(z, pred, sc2, x, t)
            assert list(rep.reasons) == cc.reasons, (budget, bb)
            assert rep.feasible == cc.feasible


def test_report_is_json_and_explains():
    sc, z, pred, x, t = make_step(700)
    rep = analyse(z, pred, sc, x, t, privacy="certified", beta=1e-3)
    d = rep.to_dict()
    s = json.dumps(d, allow_nan=False)
    assert '"reasons"' in s and d["feasible"] is False
    assert {c["id"] for c in d["checks"]} <= set(CHECKS)
    for cid in rep.reasons:
        assert cid in rep.explain()
    assert "conditional on y0" in rep.explain()
    ok = analyse(z, pred, sc, x, t)  # linearised default
    assert "FEASIBLE" in ok.explain() or "INFEASIBLE" in ok.explain()
    # JSON: a lossless round trip of plain types, the explanation included
    assert json.loads(s) == d
    assert d["explanation"] == rep.explain() and "INFEASIBLE" in d["explanation"]
    # the reasons are exactly the failed checks, in check order, each explained with its numbers
    assert list(rep.reasons) == [c["id"] for c in d["checks"] if c["passed"] is False]
    assert set(rep.reasons) == {"privacy_radius", "beta_too_small", "mu_interval_empty"}
    c = certificates(z, pred, sc, x=x, t=t, beta=1e-3)
    least = c.A1 + c.Delta_r  # method.md §4.11: the least Δ_tot over μ, mode sound
    assert d["beta_min"] == pytest.approx(least, rel=1e-12)
    chk = {k["id"]: k for k in d["checks"]}
    assert chk["beta_too_small"]["lhs"] == 1e-3
    assert chk["beta_too_small"]["rhs"] == pytest.approx(least, rel=1e-12)
    assert chk["beta_too_small"]["margin"] == pytest.approx(1e-3 - least, rel=1e-12)
    assert chk["envelope"]["passed"] and chk["envelope"]["margin"] == pytest.approx(
        sc.envelope(t + sc.dt) - sc.dbar * sc.dt, rel=1e-12)
    text = rep.explain()
    assert f"{least:.6g}" in text and f"{d['b']:.6g}" in text and "0.001" in text
    # ... and the remedy it states is right: just above the β it names, beta_too_small is gone
    # and ρ_priv is defined; just below, it is not
    above = analyse(z, pred, sc, x, t, privacy="certified", beta=least * (1 + 1e-6))
    below = analyse(z, pred, sc, x, t, privacy="certified", beta=least * (1 - 1e-6))
    assert "beta_too_small" not in above.reasons and "privacy_radius" not in above.reasons
    assert "beta_too_small" in below.reasons


def test_envelope_radius_argument():
    sc, z, pred, x, t = make_step(701)
    a = analyse(z, pred, sc, x, t, envelope_radius=0.4)
    b = analyse(z, pred, sc, x, t, rho_next=0.4 + sc.dbar * sc.dt)
    assert a.envelope_radius == pytest.approx(0.4) and a.to_dict() == b.to_dict()
    rep = analyse(z, pred, sc, x, t, envelope_radius=-0.5 * sc.dbar * sc.dt)
    assert "envelope" in rep.reasons


def test_bad_input():
    sc, z, pred, x, t = make_step(702)
    with pytest.raises(ParameterError, match="envelope_radius"):
        analyse(z, pred, sc, x, t, envelope_radius=0.1, rho_next=0.2)
    with pytest.raises(ParameterError, match="envelope_radius"):
        analyse(z, pred, sc, x, t, envelope_radius=-1.0)
    with pytest.raises(ParameterError, match="beta"):
        analyse(z, pred, sc, x, t, beta=-1.0)
    with pytest.raises(ParameterError, match="alpha"):
        analyse(z, pred, sc, x, t, alpha=2.0)
    d = step_data(z, pred, sc, x, t)
    with pytest.raises(ParameterError, match="betas"):
        grid_checks(d, betas=[])
    with pytest.raises(ParameterError, match="betas"):
        grid_checks(d, betas=[-1.0])
    with pytest.raises(ParameterError, match="rhos"):
        grid_checks(d, rhos=[-1.0])
    with pytest.raises(ParameterError, match="betas"):
        grid_checks(d, budget_kind="beta")
    rep = analyse(z, pred, sc, x, t)
    with pytest.raises(ParameterError, match="cid"):
        rep.check("nope")
