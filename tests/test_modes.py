"""The privacy modes everywhere (method.md §5, §6): "tight" and "sampled" in the
scenario, the builder, every backend, the fast path, solve_step, the analyser and the CLI.

Independent references:
- the program's ball against the TightBall itself, through the cone's own data (‖F u + g‖ ≤
  d) at points just inside and just outside the sphere ‖p − c‖ = ρ_tight;
- the solution of the tight program against the closed-form projection of x_q onto
  B(c, ρ_tight) (the envelope inactive), for the cone backends; for the polytope backends, the
  strong-convexity bound ‖p − p*‖² ≤ ‖p_s − x_q‖² − ‖p* − x_q‖² with p_s = c + cos(π/m)(p* − c)
  a point of the inscribed m-gon;
- the analyser's least ϱ against two independent solves at ϱ_min ± ε (feasible above,
  infeasible below), its least β against dense sampling of b♯ over the ball;
- sampled: the same seed gives the same answer, and the Verification's own arithmetic
  (Clopper–Pearson from scipy's beta quantile) is recomputed here.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _sampled_checks import first_look_draws, look_confidence
from scipy.stats import beta as beta_dist

import pcbfopt as po
from pcbfopt import solvers
from pcbfopt.analysis.feasibility import CHECKS, analyse, analyse_data
from pcbfopt.analysis.report import TIGHT_KEYS, VERIFICATION_KEYS, step_report
from pcbfopt.cli import main
from pcbfopt.errors import ParameterError
from pcbfopt.experiments.builtin import builtin_step
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.program.builder import program_from_data, step_data
from pcbfopt.program.fast_path import StepQP
from pcbfopt.program.solution import Status
from pcbfopt.program.solve import solve_data, solve_step
from pcbfopt.scenario import Scenario

SPEC_STEP_KEYS = (
    "H_lower b log_S_x log_S_r log_S_t log_S_joint chebyshev_center chebyshev_radius psi L "
    "kappa A1 B1 Delta_b Delta_r Delta_tot alpha alpha_thm2 delta_f mu_max mu_interval "
    "privacy_radius envelope_center envelope_radius feasible reasons status u mu backend "
    "solve_time_s conditional_on_y0"
).split()


@pytest.fixture(scope="module")
def early():
    """The built-in tracking run's step at t = 5 s (default scenario, N = 300, N0 = 150): at
    α = 0.5 the tight ball around ȳ has a radius (≈ 0.23) smaller than its distance to x_q
    (≈ 0.33), so the tight constraint is active and the least ϱ is above d̄Δt; no resampling
    can trigger on the ball (Δ_r = 0), so the ball is quick to compute."""
    sc = Scenario.default().with_(observer={"N": 300, "N0": 150})
    z, pred, x, t, _ = builtin_step(sc, t=5.0)
    d = step_data(z, pred, sc, x, t, privacy="tight")
    return sc, z, pred, x, t, d


@pytest.fixture(scope="module")
def builtin():
    """The built-in step (t*/2), the one ``pcbfopt step`` runs on without a belief."""
    sc = Scenario.default()
    z, pred, x, t, _ = builtin_step(sc)
    return sc, z, pred, x, t


# --------------------------------------------------------------------------- scenario keys
def test_privacy_keys_defaults_round_trip_and_errors():
    pv = Scenario.default().privacy
    assert (pv.centre, pv.samples, pv.verify_draws, pv.confidence, pv.rounds,
            pv.disturbance) == ("chebyshev", 200, 500, 0.99, 3, "uniform")
    sc = Scenario.from_dict({"privacy": {"privacy": "tight", "centre": "nominal",
                                         "samples": 50, "verify_draws": 300,
                                         "confidence": 0.95, "rounds": 2,
                                         "disturbance": "worst"}})
    import tomllib

    back = Scenario.from_dict(tomllib.loads(sc.to_toml()))
    assert back.privacy == sc.privacy and back.privacy.privacy == "tight"
    for bad, field in (({"centre": "middle"}, "privacy.centre"),
                       ({"samples": 0}, "privacy.samples"),
                       ({"verify_draws": 2.5}, "privacy.verify_draws"),
                       ({"rounds": True}, "privacy.rounds"),
                       ({"confidence": 1.0}, "privacy.confidence"),
                       ({"disturbance": "none"}, "privacy.disturbance"),
                       ({"privacy": "exact"}, "privacy.privacy")):
        with pytest.raises(ParameterError) as e:
            Scenario.from_dict({"privacy": bad})
        assert e.value.field == field, (bad, e.value.field)
    with pytest.raises(ParameterError, match="unknown key 'K'"):
        Scenario.from_dict({"privacy": {"K": 3}})


# --------------------------------------------------------------------------- the tight program
def _cone_value(cone, u):
    """‖F u + g‖ − (cᵀu + d): ≤ 0 inside (the cone's own data, not the builder's)."""
    return float(np.linalg.norm(cone.F @ u + cone.g) - (cone.c @ u + cone.d))


def test_the_programs_ball_is_the_tight_ball(early):
    sc, z, pred, x, t, d = early
    tb = d.tight
    assert tb is not None and tb.radius is not None and 0 < tb.radius < tb.bracket[1] + 1e-12
    prog = program_from_data(d)
    assert len(prog.cones) == 2  # the tight ball, then the envelope
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = rng.standard_normal(2)
        v /= np.linalg.norm(v)
        for s, inside in ((1 - 1e-7, True), (1 + 1e-7, False)):
            p = tb.centre + s * tb.radius * v
            assert (_cone_value(prog.cones[0], (p - x) / sc.dt) <= 0) is inside
    # the envelope ball is the envelope's, untouched
    p = d.xq + 0.999 * d.env_r * np.array([1.0, 0.0])
    assert _cone_value(prog.cones[1], (p - x) / sc.dt) <= 0


def test_every_backend_solves_the_tight_program_and_agrees(early):
    sc, z, pred, x, t, d = early
    tb = d.tight
    c, rho = tb.centre, tb.radius
    D = float(np.linalg.norm(d.xq - c))
    assert D > rho  # the tight constraint is active; the envelope (radius ≈ 0.44) is not
    p_star = c + rho * (d.xq - c) / D  # projection of x_q = p(u_t) onto B(c, ρ)
    m = sc.solver.facets
    p_s = c + math.cos(math.pi / m) * (p_star - c)  # a point of the inscribed m-gon
    bound = math.sqrt(max(0.0, float(np.sum((p_s - d.xq) ** 2) - np.sum((p_star - d.xq) ** 2))))
    seen = []
    for name in solvers.available():
        sol = solve_data(d, name, facets=m)
        assert sol.status is Status.optimal, (name, sol.status, sol.backend_status)
        p = x + sc.dt * np.asarray(sol.u)
        cones = solvers.info(name).cones
        assert np.linalg.norm(p - c) <= rho * (1 + 1e-6) + 1e-9, name
        if cones:
            assert np.allclose(p, p_star, atol=1e-5), (name, p, p_star)
        else:  # the polytope path: inside the ball, and within the inscribed-polygon bound
            assert np.linalg.norm(p - c) <= rho * (1 + 1e-9), name
            assert np.linalg.norm(p - p_star) <= bound * (1 + 1e-3) + 1e-7, name
        seen.append(name)
    assert "clarabel" in seen and len(seen) >= 2


def test_solve_step_and_fast_path_on_tight(early):
    sc, z, pred, x, t, d = early
    sol = solve_step(z, pred, sc, x, t, options={"privacy": "tight"})
    assert sol.status is Status.optimal
    ball = sol.tight
    assert ball.radius == d.tight.radius and ball.centre.tolist() == d.tight.centre.tolist()
    assert sol.to_dict()["tight"]["radius"] == d.tight.radius
    json.dumps(sol.to_dict(), allow_nan=False)
    for backend in ("daqp", "clarabel"):
        qp = StepQP(sc, backend)
        fast = qp.solve(d)
        ref = solve_data(d, backend, facets=sc.solver.facets)
        assert fast.fast_path is True, backend
        assert fast.status is ref.status is Status.optimal
        assert np.allclose(fast.u, ref.u, atol=1e-7), backend
        assert fast.tight.radius == d.tight.radius


def test_with_levels_takes_keep_none_or_a_number_as_beta(early):
    d = early[-1]
    assert d.with_levels(beta="keep").beta == d.beta
    with pytest.raises(ParameterError, match="keep"):  # was a TypeError, or β when Δ_r is None
        d.with_levels(beta="0.5")


def test_with_levels_recomputes_the_tight_ball(early):
    sc, z, pred, x, t, d = early
    tb = d.tight
    # a different level (budget beta): a fresh ball, as tight_ball computes it directly
    dd = d.with_levels(beta=0.7 * d.b, budget_kind="beta")  # level 0.3 b(z) < α b(z)
    assert dd.tight.level == pytest.approx(0.3 * d.b)
    direct = po.pcbf.tight.tight_ball(z, pred, sc, centre=d.ybar, level=dd.tight.level,
                                      rho_max=float(np.linalg.norm(d.ybar - d.xq)) + d.env_r,
                                      certs=d.certs, kind=d.bound)
    assert dd.tight.radius == direct.radius and dd.tight.bracket == direct.bracket
    # only ϱ changes: the same ball (its radius qualified and is below the new cap)
    de = d.with_levels(rho_next=d.rho_next * 0.5)
    assert de.tight.radius == tb.radius and de.tight.level == tb.level
    # a level < 0 (β > b(z)): no ball, and the step says why before any backend call
    neg = d.with_levels(beta=d.b + 1.0, budget_kind="beta")
    assert neg.tight.radius is None and "level" in neg.tight.reason
    why = neg.empty_reason()
    assert why.startswith("tight_radius") and "< 0" in why
    sol = solve_data(neg, "clarabel")
    assert sol.status is Status.infeasible and sol.u is None
    rep = analyse_data(neg, thresholds=False)
    assert {"tight_radius", "barrier_below_beta"} <= set(rep.reasons)


def test_nominal_centre_is_the_envelope_point_nearest_p_unom(early):
    sc, z, pred, x, t, d = early
    u_nom = d.ut + np.array([30.0, -20.0])  # p(u_nom) far outside the envelope ball
    dn = step_data(z, pred, sc, x, t, u_nom, privacy="tight", centre="nominal")
    y0 = x + sc.dt * u_nom
    c = dn.tight.centre
    assert np.linalg.norm(c - dn.xq) == pytest.approx(dn.env_r, rel=1e-12)
    # nearest: no point of the envelope sphere is closer to y0 (an independent scan)
    ang = np.linspace(0, 2 * np.pi, 20001)
    ring = dn.xq + dn.env_r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert np.linalg.norm(c - y0) <= np.linalg.norm(ring - y0, axis=1).min() + 1e-9


# --------------------------------------------------------------------------- sampled
def test_sampled_through_solve_step_verifies_and_is_reproducible(builtin):
    sc, z, pred, x, t = builtin
    opts = {"privacy": "sampled"}
    a = solve_step(z, pred, sc, x, t, options=opts, rng=np.random.default_rng(7))
    b = solve_step(z, pred, sc, x, t, options=opts, rng=np.random.default_rng(7))
    va, vb = a.verification.to_dict(), b.verification.to_dict()
    assert a.to_dict()["verification"] == va and a.to_dict()["sampled"]["G"]
    assert va["verified"] is True and a.status is Status.optimal
    assert np.array_equal(a.u, b.u) and va == {**vb, "seconds": va["seconds"]}
    # the verdict's own arithmetic, recomputed: one-sided Clopper–Pearson at its confidence
    c = va["draws"] - va["failures"]
    p_lo = 0.0 if c == 0 else beta_dist.ppf(1 - va["confidence"], c, va["draws"] - c + 1)
    assert va["p_lo"] == pytest.approx(p_lo, rel=1e-12)
    assert va["verified"] == (p_lo >= 1 - va["delta_f"])
    pv = sc.privacy
    m1 = first_look_draws(pv.confidence, pv.rounds, va["delta_f"])
    assert (va["looks"], va["draws"]) in ((1, m1), (2, pv.verify_draws))
    assert va["confidence"] == pytest.approx(look_confidence(pv.confidence, pv.rounds))


def test_bad_inputs_give_clear_errors(early, builtin):
    sc, z, pred, x, t, d = early
    with pytest.raises(ParameterError) as e:
        solve_step(z, pred, sc, x, t, options={"privacy": "sampled"})
    assert e.value.field == "rng" and "sampled" in str(e.value)
    with pytest.raises(ParameterError) as e:
        solve_step(z, pred, sc, x, t, options={"privacy": "sampled"},
                   rng=np.random.default_rng(0), solver=solvers.Solver("clarabel"))
    assert e.value.field == "solver"
    with pytest.raises(ParameterError) as e:
        solve_step(z, pred, sc, x, t, options={"privacy": "tight", "centre": "middle"})
    assert e.value.field == "centre" and "'chebyshev'" in str(e.value)
    with pytest.raises(ParameterError) as e:
        solve_step(z, pred, sc, x, t, options={"privacy": "tight", "budget": "beta"})
    assert e.value.field == "beta"
    with pytest.raises(ParameterError) as e:
        StepQP(sc, "daqp").step(z, pred, x, t, options={"privacy": "sampled"})
    assert e.value.field == "data.privacy" and "solve_sampled" in str(e.value)
    with pytest.raises(ParameterError) as e:
        analyse(z, pred, sc, x, t, privacy="sampled")
    assert e.value.field == "rng"
    with pytest.raises(ParameterError) as e:
        step_report(z, pred, sc, x, t, options={"privacy": "sampled"})
    assert e.value.field == "rng"
    with pytest.raises(ParameterError) as e:
        analyse_data(step_data(z, pred, sc, x, t, privacy="sampled"))
    assert e.value.field == "verification"


# --------------------------------------------------------------------------- the analyser
def test_tight_checks_and_least_rho_is_the_boundary(early):
    sc, z, pred, x, t, d = early
    rep = analyse(z, pred, sc, x, t, privacy="tight", certs=d.certs)
    assert {"tight_radius", "tight_balls_disjoint"} <= {c.id for c in rep.checks}
    assert set(CHECKS) >= {"tight_radius", "tight_balls_disjoint", "sampled_verified"}
    assert rep.feasible and rep.extra["tight"]["radius"] == d.tight.radius
    assert rep.to_dict()["conditional_on_y0"] is d.tight.conditional_on_y0
    if not d.tight.conditional_on_y0:
        assert "not conditional on y0" in rep.explain()
    assert not rep.check("privacy_radius").applies  # Lemma 1's ball is not the program's
    assert not rep.check("Delta_r_uncertified").applies  # the TightBall's Δ_r is the one used
    tb = d.tight
    gap = float(np.linalg.norm(tb.centre - d.xq)) - tb.radius
    assert gap > 0 and rep.rho_min == pytest.approx(sc.dbar * sc.dt + gap, rel=1e-12)
    # an independent solve on each side: the balls meet just above, are disjoint just below
    eps = 1e-4
    above = d.with_levels(rho_next=rep.rho_min + eps)
    below = d.with_levels(rho_next=rep.rho_min - eps)
    assert above.tight.radius == below.tight.radius == tb.radius
    s_above = solve_data(above, "clarabel")
    assert s_above.status is Status.optimal
    p = x + sc.dt * np.asarray(s_above.u)
    assert np.linalg.norm(p - tb.centre) <= tb.radius + 1e-7
    assert np.linalg.norm(p - d.xq) <= above.env_r + 1e-7
    s_below = solve_data(below, "clarabel")
    assert s_below.status is Status.infeasible and s_below.u is None
    assert not analyse_data(below, thresholds=False).feasible
    assert "tight_balls_disjoint" in analyse_data(below, thresholds=False).reasons


def test_least_beta_of_the_tight_ball_against_dense_sampling(early):
    sc, z, pred, x, t, d = early
    rep = analyse_data(d)
    assert rep.beta_min is not None and rep.beta_min_attained
    # here ρ* = 0 (ȳ is inside the envelope ball): β_min = b(z) − min_{B(ȳ, e)} b♯ + Δ_r, with
    # the minimum by a dense polar grid (an upper estimate of the true minimum)
    r = np.sqrt(np.linspace(0.0, 1.0, 80))[:, None] * d.e
    ang = np.linspace(0.0, 2 * np.pi, 240, endpoint=False)[None, :]
    Y = d.ybar + np.stack([(r * np.cos(ang)).ravel(), (r * np.sin(ang)).ravel()], axis=1)
    m_hat = float(barrier_sharp(z, pred, Y, sc, kind=d.bound).min())
    from_sampling = d.b - m_hat + d.Delta_r
    assert rep.beta_min >= from_sampling - 1e-9  # never claims more than the sampled minimum
    assert rep.beta_min <= from_sampling + 5e-3  # and tight to the certificate's gap
    # either side of it, by a margin beyond the certificate's gap: a solve of the program
    hi = d.with_levels(beta=rep.beta_min + 0.05, budget_kind="beta")
    lo = d.with_levels(beta=max(rep.beta_min - 0.05, 1e-6), budget_kind="beta")
    assert solve_data(hi, "clarabel").status is Status.optimal
    assert solve_data(lo, "clarabel").status is Status.infeasible


def test_sampled_check_in_the_analyser(builtin):
    sc, z, pred, x, t = builtin
    rep = analyse(z, pred, sc, x, t, privacy="sampled", rng=np.random.default_rng(3))
    c = rep.check("sampled_verified")
    v = rep.extra["verification"]
    assert c.applies and c.lhs == v["p_lo"] and c.rhs == pytest.approx(1 - v["delta_f"])
    assert c.passed == v["verified"] and rep.feasible == v["verified"]
    assert rep.beta_min is None and rep.rho_min is None and rep.extra["thresholds_note"]
    assert "sampled check" in rep.explain()
    # a failed check is a reason, with its numbers in the explanation
    bad = dict(v, verified=False, p_lo=0.5, failures=250)
    rep2 = analyse_data(step_data(z, pred, sc, x, t, privacy="sampled"), verification=bad,
                        thresholds=False)
    assert "sampled_verified" in rep2.reasons and "p_lo = 0.5" in rep2.explain()


# --------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize("mode", ["certified", "linearised", "tight", "sampled"])
def test_cli_step_json_for_each_mode(early, tmp_path, capsys, mode):
    sc, z, pred, x, t, d = early
    path = tmp_path / "z.npz"
    z.save(path)
    (tmp_path / "s.toml").write_text(sc.to_toml())
    args = ["step", "--scenario", str(tmp_path / "s.toml"), "--belief", str(path),
            "--state", *map(str, x), "--time", str(t), "--privacy", mode, "--seed", "5", "--json"]
    rc = main(args)
    out, err = capsys.readouterr()
    assert rc == 0, err
    obj = json.loads(out)  # one JSON document
    assert set(SPEC_STEP_KEYS) <= set(obj), set(SPEC_STEP_KEYS) - set(obj)
    assert set(TIGHT_KEYS) <= set(obj) and set(VERIFICATION_KEYS) <= set(obj)
    assert obj["privacy"] == mode
    if mode == "tight":
        assert obj["tight_radius"] == d.tight.radius
        assert obj["tight_center"] == d.tight.centre.tolist()
        assert obj["tight_bracket"] == list(d.tight.bracket)
        assert obj["tight_conditional_on_y0"] is d.tight.conditional_on_y0
        assert obj["tight_resampling_bound"] == d.tight.resampling_bound
        assert obj["tight_paired"] == (None if d.tight.paired is None else d.tight.paired.value)
    else:
        assert all(obj[k] is None for k in TIGHT_KEYS)
    if mode == "sampled":
        pv = sc.privacy
        m1 = first_look_draws(pv.confidence, pv.rounds, obj["delta_f"])
        assert isinstance(obj["verified"], bool)
        assert (obj["looks"], obj["draws"]) in ((1, m1), (2, pv.verify_draws))
        assert obj["p_lo"] <= obj["p_hat"] <= 1 and obj["rounds"] >= 1
        main(args)  # the same seed, the same answer
        again = json.loads(capsys.readouterr()[0])
        assert again["u"] == obj["u"] and again["p_lo"] == obj["p_lo"]
    else:
        assert all(obj[k] is None for k in VERIFICATION_KEYS)


def test_cli_feasibility_shows_the_tight_checks(early, tmp_path, capsys):
    sc, z, pred, x, t, d = early
    path = tmp_path / "z.npz"
    z.save(path)
    (tmp_path / "s.toml").write_text(sc.to_toml())
    base = ["feasibility", "--scenario", str(tmp_path / "s.toml"), "--belief", str(path),
            "--state", *map(str, x), "--time", str(t), "--privacy", "tight"]
    assert main([*base, "--json"]) == 0
    obj = json.loads(capsys.readouterr()[0])
    ids = {c["id"] for c in obj["checks"]}
    assert {"tight_radius", "tight_balls_disjoint"} <= ids
    assert obj["rho_min"] == pytest.approx(analyse_data(d).rho_min)
    assert obj["tight"]["radius"] == d.tight.radius
    assert main(base) == 0
    text = capsys.readouterr()[0]
    assert "tight ball radius" in text and "ϱ(t_{k+1}) ≥" in text
