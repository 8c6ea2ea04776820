"""Closed loop (method.md §9.1): dynamics, reproducibility, random streams, log, summary,
freezing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcbfopt.errors import ParameterError
from pcbfopt.experiments import SimulationSettings
from pcbfopt.experiments.simulate import (
    freeze_time,
    read_log,
    robust_observer,
    simulate,
    streams,
    summarise,
    time_to_inference,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import step as observer_step
from pcbfopt.scenario import Scenario


@pytest.fixture(scope="module")
def small() -> Scenario:
    return Scenario.default().with_(observer={"N": 60, "N0": 30})


def _same(a: dict, b: dict, skip=("wall_s", "solve_time_s", "time_used_s")) -> bool:
    for c in a:
        if c in skip:
            continue
        x, y = a[c], b[c]
        if x.dtype == object:
            if not np.array_equal(x, y):
                return False
        elif not np.array_equal(x, y, equal_nan=True):
            return False
    return True


# --------------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("reference", ["line", "compliant"])
def test_zero_noise_track_follows_reference(reference):
    sc = Scenario.default().with_(
        observer={"N": 40, "N0": 20, "obs_std": 1e-6},
        agent={"disturbance": "none"},
        task={"reference": reference},
    )
    r = simulate(sc, SimulationSettings(controller="track", seed=3, exact_kl_every=0))
    x = r.vector("x")
    ref = np.array([sc.reference(t) for t in r.log["t"]])
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)
    assert np.all(r.log["mu"][:-1] == 0.0)
    assert r.summary["envelope_kept"]
    # y = x + ξ with ξ ~ N(0, (1e-6)² I)
    assert np.max(np.abs(r.vector("y") - x)) < 1e-5
    if reference == "line":
        np.testing.assert_allclose(x[-1], sc.task.x, atol=1e-12)
        assert r.summary["goal_reached_by_tstar"]


def test_dynamics_and_disturbance_ball(small):
    r = simulate(small,
                 SimulationSettings(controller="compliant", seed=5, exact_kl_every=0, horizon=3.0))
    x, u, d = r.vector("x"), r.vector("u"), r.vector("d")
    dt = small.dt
    # x_{k+1} = x_k + Δt (u_k + d_k), an independent recomputation
    np.testing.assert_allclose(x[1:], x[:-1] + dt * (u[:-1] + d[:-1]), atol=1e-13)
    # compliant: u = −λ(θ*)(x − x*), λ(θ*) = max(d̄/r*, log(R/r*)/t*)
    lam = max(small.dbar / small.task.r, math.log(small.domain.R / small.task.r) / small.task.t)
    np.testing.assert_allclose(u[:-1], -lam * (x[:-1] - small.task.x), atol=1e-13)
    nd = np.linalg.norm(d[:-1], axis=1)
    assert np.all(nd <= small.dbar * (1 + 1e-12)) and np.all(nd > 0)
    # uniform in the ball: E‖d‖² = d̄² n/(n+2) — many draws from the stream's own generator
    from pcbfopt.experiments.simulate import uniform_ball

    rng = np.random.default_rng(0)
    pts = np.array([uniform_ball(rng, 2, 1.0) for _ in range(20000)])
    assert abs(np.mean(np.sum(pts**2, axis=1)) - 0.5) < 0.01
    assert np.all(np.abs(np.mean(pts, axis=0)) < 0.02)


def test_none_disturbance_and_track_envelope(small):
    r = simulate(small, SimulationSettings(controller="track", seed=1, exact_kl_every=0,
                                           disturbance="none"))
    assert np.all(r.vector("d")[:-1] == 0.0)
    assert r.summary["envelope_kept"]
    assert r.summary["feasible_fraction"] is None  # a baseline has no step program


# --------------------------------------------------------------------------- randomness
def test_seeded_run_is_bit_for_bit_reproducible(small, tmp_path):
    a = simulate(small, SimulationSettings(controller="track", seed=11, horizon=3.0),
                 log_path=tmp_path / "a.csv")
    b = simulate(small, SimulationSettings(controller="track", seed=11, horizon=3.0),
                 log_path=tmp_path / "b.csv")
    assert _same(a.log, b.log)
    ta = (tmp_path / "a.csv").read_text().splitlines()
    tb = (tmp_path / "b.csv").read_text().splitlines()
    cut = lambda lines: [ln.rsplit(",", 1)[0] for ln in lines]  # noqa: E731 - drop wall_s
    assert cut(ta) == cut(tb)
    c = simulate(small, SimulationSettings(controller="track", seed=12, horizon=3.0))
    assert not np.array_equal(a.log["y0"], c.log["y0"])


def test_streams_are_independent_spawns():
    s = streams(7)
    assert list(s) == ["disturbance", "noise", "observer", "proxy", "kl", "sampled"]
    draws = [np.random.default_rng(v).random() for v in s.values()]
    assert len(set(draws)) == 6
    again = [np.random.default_rng(v).random() for v in streams(7).values()]
    assert draws == again


def test_observer_matches_a_direct_replay(small):
    """The logged observer is exactly observer.step fed the logged y with the observer stream."""
    r = simulate(small,
                 SimulationSettings(controller="track", seed=4, exact_kl_every=0, horizon=2.0))
    rng = np.random.default_rng(streams(4)["observer"])
    y = r.vector("y")
    z = Belief.initial(small, y[0], rng)
    for k in range(1, y.shape[0]):
        z = observer_step(z, y[k], small, rng)
    np.testing.assert_array_equal(z.x, r.belief.x)
    np.testing.assert_array_equal(z.logw, r.belief.logw)
    g = z.w @ z.x
    assert abs(np.linalg.norm(g - small.task.x) - r.log["goal_err"][-1]) < 1e-12


def test_disturbance_and_noise_do_not_depend_on_controller(small):
    a = simulate(small,
                 SimulationSettings(controller="track", seed=9, exact_kl_every=0, horizon=2.0))
    b = simulate(small,
                 SimulationSettings(controller="compliant", seed=9, exact_kl_every=0, horizon=2.0))
    np.testing.assert_array_equal(a.vector("d")[:-1], b.vector("d")[:-1])
    np.testing.assert_allclose(
        a.vector("y") - a.vector("x"), b.vector("y") - b.vector("x"), atol=1e-13
    )


def test_exact_and_proxy_identical_for_baselines(small):
    """A baseline never looks at the agent's model: exact and proxy runs are the same run."""
    a = simulate(small, SimulationSettings(controller="track", seed=2, observer_model="exact",
                                           horizon=2.0))
    b = simulate(small, SimulationSettings(controller="track", seed=2, observer_model="proxy",
                                           horizon=2.0))
    assert _same(a.log, b.log)


# --------------------------------------------------------------------------- log
def test_csv_log_written_per_step_and_round_trips(small, tmp_path):
    path = tmp_path / "log.csv"
    seen = []

    def cb(row):
        seen.append(len(path.read_text().splitlines()))  # flushed before the callback

    r = simulate(small, SimulationSettings(controller="track", seed=0, horizon=1.0), log_path=path,
                 callback=cb)
    assert seen == list(range(2, len(r.log["t"]) + 2))
    back = read_log(path)
    assert _same(r.log, back)
    K = len(r.log["t"]) - 1
    assert K == 10
    # exact KL every 5 steps and at the last row
    finite = np.flatnonzero(np.isfinite(r.log["exact_kl"]))
    assert finite.tolist() == [0, 5, 10]
    # last row holds no decision
    assert math.isnan(r.log["u0"][-1]) and r.log["controller_used"][-1] == ""


def test_logged_bounds_are_the_leakage_functions(small):
    from pcbfopt.leakage.bounds import lower_bound, upper_bound

    r = simulate(small, SimulationSettings(controller="track", seed=0, horizon=1.0),
                 snapshot_times=[0.0, 1.0])
    (t0, z0), (t1, z1) = r.snapshots
    assert (t0, t1) == (0.0, 1.0)
    assert z1 is r.belief
    for k, z in ((0, z0), (-1, z1)):
        assert r.log["lb_sound"][k] == lower_bound(z, small, "sound")
        assert r.log["lb_paper"][k] == lower_bound(z, small, "paper")
        assert r.log["H_upper"][k] == upper_bound(z, small)
        assert r.log["b"][k] == lower_bound(z, small, "sound") - small.privacy.gamma


# --------------------------------------------------------------------------- summary pieces
def test_time_to_inference_and_freeze_time_by_hand():
    t = np.arange(8) * 0.5
    err = np.array([5, 0.4, 2, 0.3, 0.2, 0.1, 0.1, 0.1])
    assert time_to_inference(t, err, 0.5) == 1.5  # entered at 0.5, left, re-entered at 1.5
    assert time_to_inference(t, err, 0.05) is None
    assert time_to_inference(t, err, 10.0) == 0.0
    er = np.array([1, 1, 1, 1, 1, 0.0, 0, 0])
    assert time_to_inference(t, err, 0.5, err_r=er, tol_r=0.5) == 2.5
    nd = np.array([900, 40, 1.2, 3, 1.0, 1.0, 1.0, 1.0])
    assert freeze_time(t, nd, min_steps=4) == 2.0
    assert freeze_time(t, nd, min_steps=5) is None
    assert freeze_time(t, nd[:-1].tolist() + [2.0], min_steps=1) is None


def test_summary_against_direct_computation(small):
    r = simulate(small, SimulationSettings(controller="compliant", seed=3, horizon=12.0,
                                           exact_kl_every=10))
    s, log = r.summary, r.log
    x = r.vector("x")
    d = np.linalg.norm(x - small.task.x, axis=1)
    t = log["t"]
    manual_reached = any(d[k] <= small.task.r for k in range(len(t)) if t[k] <= 10 + 1e-9)
    assert s["goal_reached_by_tstar"] == manual_reached
    ref = np.array([small.reference(tk) for tk in t])
    err = np.linalg.norm(x - ref, axis=1)
    rho = np.array([small.envelope(tk) for tk in t])
    assert s["envelope_kept"] == bool(np.all(err <= rho + 1e-9))
    assert not s["envelope_kept"]  # the compliant path leaves the straight-line tube
    assert s["exact_kl_end"] == log["exact_kl"][-1]
    assert s["steps"] == 120 and s["resamplings"] == int(np.sum(log["resampled"]))
    assert s["controller"] == "compliant" and s["seed"] == 3


# --------------------------------------------------------------------------- the observer
def test_robust_observer_preset():
    sc = robust_observer(Scenario.default())
    assert sc.observer.resampling == "systematic" and sc.observer.jitter == 0.1


@pytest.mark.parametrize("controller", ["compliant", "track"])
def test_robust_observer_learns(controller):
    """Default scenario: against the robust observer the goal estimate ends far better than it
    starts (method.md §9.2 measured 0.3 under tracking, 0.45–0.7 compliant, from ≈ 7 at t = 0)."""
    sc = Scenario.default()
    for seed in (0, 1):
        r = simulate(sc, SimulationSettings(controller=controller, seed=seed, observer="robust",
                                            exact_kl_every=0))
        s = r.summary
        assert s["goal_err_0"] > 3.0
        assert s["goal_err_end"] < 0.2 * s["goal_err_0"]
        assert s["goal_err_end"] < 1.2
        assert not s["froze"] and s["neff_distinct_end"] > 50


def test_freeze_diagnostic_detects_paper_observer():
    sc = Scenario.default()
    r = simulate(sc,
                 SimulationSettings(controller="track", seed=1, observer="paper", exact_kl_every=0))
    s = r.summary
    assert s["froze"] and s["froze_at"] is not None and s["froze_at"] < sc.horizon
    k = int(round(s["froze_at"] / sc.dt))
    assert np.all(r.log["neff_distinct"][k:] < 1.5)
    assert s["distinct_end"] == 1
    # frozen: every particle carries the same θ
    z = r.belief
    assert np.all(z.x == z.x[0]) and np.all(z.r == z.r[0]) and np.all(z.t == z.t[0])
    rr = simulate(sc, SimulationSettings(controller="track", seed=1, observer="robust",
                                         exact_kl_every=0))
    assert not rr.summary["froze"]


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"controller": "teleport"}, "controller"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"observer": "psychic"}, "observer"),
        ({"observer_model": "oracle"}, "observer_model"),
        ({"disturbance": "gale"}, "disturbance"),
        ({"fallback": "pray"}, "fallback"),
        ({"exact_kl_every": -2}, "exact_kl_every"),
        ({"horizon": -1.0}, "horizon"),
        ({"horizon": 0.01}, "horizon"),
        ({"mu": 1.5}, "mu"),
        ({"certify_modes": ("loose",)}, "certify_modes"),
        ({"snapshot_times": [-1.0]}, "snapshot_times"),
        ({"exact_kl_samples": 1}, "exact_kl_samples"),
    ],
)
def test_bad_input_raises_naming_the_parameter(small, kw, field):
    with pytest.raises(ParameterError) as e:
        if field in ("certify_modes", "snapshot_times"):  # simulate's own keywords
            simulate(small, **kw)
        else:  # the settings' fields; a horizon under one step Δt is simulate's to refuse
            simulate(small, SimulationSettings(**kw))
    assert e.value.field == field


def test_summarise_tolerance_validation(small):
    r = simulate(small,
                 SimulationSettings(controller="track", seed=0, horizon=0.5, exact_kl_every=0))
    with pytest.raises(ParameterError, match="tol_x"):
        summarise(r.log, small, tol_x=-1.0)
    s = summarise(r.log, small, tol_x=100.0)
    assert s["time_to_inference"] == 0.0


# --------------------------------------------------------------------------- model-based agents
def _replay(sc, r, k_max):
    """The observer's z_k and prediction for k < k_max, replayed from the logged y (consistent
    filter: predict draws nothing)."""
    from pcbfopt.observer.filter import predict, resample, update

    rng = np.random.default_rng(streams(r.seed)["observer"])
    y = r.vector("y")
    z = Belief.initial(sc, y[0], rng)
    out = []
    for k in range(k_max):
        pred = predict(z, sc, rng)
        out.append((z, pred))
        z = resample(update(z, pred, y[k + 1], sc), sc, rng, y=y[k + 1])
    return out


def test_obfuscate_lands_on_the_interpolation_point(small):
    """u_b(μ_max): x_{k+1} − Δt d_k = μ ȳ + (1 − μ) x_q(t_{k+1}) with ȳ the Chebyshev centre of
    the likelihood centres (sound mode) and μ_max of Remark 3, recomputed independently."""
    from pcbfopt.pcbf.chebyshev import chebyshev_center

    r = simulate(small,
                 SimulationSettings(controller="obfuscate", seed=6, exact_kl_every=0, horizon=1.0))
    x, d = r.vector("x"), r.vector("d")
    dt = small.dt
    for k, (z, pred) in enumerate(_replay(small, r, 10)):
        ybar, _ = chebyshev_center(pred.a[z.support])
        xq = small.reference((k + 1) * dt)
        Dq = np.linalg.norm(xq - ybar)
        mu = 1.0 if Dq == 0 else min(1.0, (small.envelope((k + 1) * dt) - small.dbar * dt) / Dq)
        assert r.log["mu"][k] == pytest.approx(mu, abs=1e-9)
        np.testing.assert_allclose(x[k + 1] - dt * d[k], mu * ybar + (1 - mu) * xq, atol=1e-9)
    assert r.summary["envelope_kept"]  # Remark 3: μ ≤ μ_max keeps ‖x − x_q‖ ≤ ϱ


def test_proxy_differs_only_through_the_observer_randomness(small):
    kw = SimulationSettings(controller="obfuscate", seed=8, exact_kl_every=0, horizon=1.5)
    ex = simulate(small, kw.replace(observer_model="exact"))
    same = simulate(small, kw.replace(observer_model="proxy", proxy_seed=streams(8)["observer"]))
    assert _same(ex.log, same.log)  # a proxy seeded like the observer is the observer
    px = simulate(small, kw.replace(observer_model="proxy"))
    assert not np.array_equal(ex.log["u0"][:-1], px.log["u0"][:-1])
    # the world's randomness is untouched: same disturbances, same noise, same initial observer
    np.testing.assert_array_equal(ex.vector("d"), px.vector("d"))
    np.testing.assert_allclose(ex.vector("y") - ex.vector("x"), px.vector("y") - px.vector("x"),
                               atol=1e-13)
    assert ex.log["lb_sound"][0] == px.log["lb_sound"][0]


def test_worst_disturbance_lowers_the_barrier_most(small):
    from pcbfopt.pcbf.sharp import barrier_sharp

    r = simulate(small, SimulationSettings(controller="track", seed=2, exact_kl_every=0,
                                           horizon=0.3, disturbance="worst"))
    rng = np.random.default_rng(0)
    dt = small.dt
    for k, (z, pred) in enumerate(_replay(small, r, 3)):
        d = r.vector("d")[k]
        assert np.linalg.norm(d) == pytest.approx(small.dbar)
        p = r.vector("x")[k] + dt * r.vector("u")[k]
        worst = barrier_sharp(z, pred, p + dt * d, small)
        dirs = rng.standard_normal((64, 2))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        others = barrier_sharp(z, pred, p + dt * small.dbar * dirs, small)
        assert worst <= others.min() + 1e-6 * (1 + abs(worst))


def test_certified_columns_are_the_certificates_at_the_replayed_state(small):
    from pcbfopt.leakage.bounds import lower_bound
    from pcbfopt.pcbf.step import certificates

    r = simulate(small, SimulationSettings(controller="track", seed=3, exact_kl_every=0,
                                           horizon=0.5, observer="paper"),
                 certify_modes=("sound", "paper"))
    y = r.vector("y")
    for k, (z, pred) in enumerate(_replay(r.scenario, r, 5)):
        for m in ("sound", "paper"):
            c = certificates(z, pred, r.scenario, x=r.vector("x")[k], t=k * small.dt, mode=m,
                             mu=0.0, y=y[k + 1])
            assert r.log[f"Delta_b_{m}"][k] == c.Delta_b
            assert r.log[f"Delta_r_{m}"][k] == c.Delta_r
            assert r.log[f"b_{m}"][k] == pytest.approx(lower_bound(z, small, m), abs=0)
        cp = certificates(z, pred, r.scenario, x=r.vector("x")[k], t=k * small.dt,
                          mode="paper", mu=0.0)
        # the proof's A1 + (1 − μ)B1 at μ = 0
        assert r.log["Delta_b_proof_paper"][k] == pytest.approx(cp.A1 + cp.B1)


# --------------------------------------------------------------------------- the step program
@pytest.mark.parametrize(
    ("observer", "disturbance", "fallback"),
    [("paper", "uniform", "track"), ("paper", "worst", "max_mu"), ("robust", "uniform", "track")],
)
def test_envelope_never_exceeded_when_programs_feasible(observer, disturbance, fallback):
    sc = Scenario.default().with_(observer={"N": 100, "N0": 50}, privacy={"objective": "privacy"})
    r = simulate(sc, SimulationSettings(controller="program", seed=4, observer=observer,
                                        disturbance=disturbance, fallback=fallback,
                                        exact_kl_every=0, horizon=4.0))
    log = r.log
    x, xref = r.vector("x"), r.vector("xref")
    feas = log["feasible"][:-1] > 0.5
    assert feas.any() or observer == "robust"  # robust: Δ_r is often uncertified (method.md §4)
    err_next = np.linalg.norm(x[1:] - xref[1:], axis=1)
    assert np.all(err_next[feas] <= log["rho"][1:][feas] + 1e-9)
    # every infeasible step is logged as a fallback with the configured policy
    fb = log["fallback"][:-1] > 0.5
    assert np.array_equal(fb, ~feas)
    assert set(log["controller_used"][:-1][fb]) <= {"fallback"}
    assert r.summary["fallback_steps"] == int(fb.sum())
    assert r.summary["feasible_fraction"] == pytest.approx(feas.mean())
    if fallback == "track" and fb.any():
        np.testing.assert_array_equal(log["mu"][:-1][fb], 0.0)
    # and the fallbacks keep the envelope too (tracking lands on x_q, max_mu ≤ μ_max)
    assert r.summary["envelope_kept"]


def test_program_run_is_reproducible_and_uses_the_agent_model():
    sc = Scenario.default().with_(observer={"N": 60, "N0": 30}, privacy={"objective": "privacy"})
    kw = SimulationSettings(controller="program", seed=5, exact_kl_every=0, horizon=1.0)
    a = simulate(sc, kw)
    b = simulate(sc, kw)
    assert _same(a.log, b.log)
    px = simulate(sc, kw.replace(observer_model="proxy"))
    assert not np.array_equal(a.log["u0"][:-1], px.log["u0"][:-1])
    np.testing.assert_array_equal(a.vector("d"), px.vector("d"))
