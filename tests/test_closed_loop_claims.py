"""The per-step claims of privacy "sampled" / "tight" in closed loop (method.md §6):
the log's claim columns against independent recomputations, and ``pcbfopt mc --check``'s
episodes, estimates and resume."""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest
from _sampled_checks import first_look_draws, look_confidence
from scipy.stats import beta as beta_dist

import pcbfopt.experiments.montecarlo as mc
from pcbfopt.errors import ParameterError
from pcbfopt.experiments import SimulationSettings
from pcbfopt.experiments.simulate import log_columns, read_log, simulate, streams
from pcbfopt.scenario import Scenario

CLAIM = ["privacy", "level", "event", "certified", "verified", "p_hat", "p_lo", "draws",
         "failures", "rounds", "margin", "bounded", "bound_tail", "tight_radius"]


@pytest.fixture(scope="module")
def small() -> Scenario:
    return Scenario.default().with_(observer={"N": 80, "N0": 40},
                                    privacy={"objective": "privacy"})


@pytest.fixture(scope="module")
def sampled_run(small, tmp_path_factory):
    path = tmp_path_factory.mktemp("claims") / "log.csv"
    # α = 0.8, seed 5: checks with failures, re-solves, infeasible programs (no check: draws
    # 0) and verified steps
    sc = small.with_(privacy={"alpha": 0.8})
    r = simulate(sc, SimulationSettings(controller="program", privacy="sampled", seed=5,
                                        observer="robust", horizon=0.6, exact_kl_every=0),
                 log_path=path)
    return sc, r, path


def test_claim_columns_exist_in_the_log_and_the_csv(sampled_run):
    sc, r, path = sampled_run
    cols = log_columns(sc.n)
    assert all(c in cols for c in CLAIM)
    disk = read_log(path)
    for c in CLAIM:
        a, b = r.log[c], disk[c]
        if a.dtype == object:
            assert list(a) == list(b)
        else:
            np.testing.assert_array_equal(a, b)
    assert list(r.log["privacy"][:-1]) == ["sampled"] * (r.log["t"].size - 1)
    # the last row makes no decision: every claim column empty
    assert r.log["privacy"][-1] == "" and all(np.isnan(r.log[c][-1]) for c in CLAIM[1:])
    # tight's columns do not apply to the sampled mode
    assert np.all(np.isnan(r.log["certified"])) and np.all(np.isnan(r.log["tight_radius"]))


def test_p_lo_and_verdict_recomputed_with_scipy(sampled_run):
    sc, r, _ = sampled_run
    L = r.log
    k = slice(0, -1)
    M, fail = L["draws"][k].astype(int), L["failures"][k].astype(int)
    pv = sc.privacy
    # a step whose last program was infeasible has no check (0 draws, p_lo undefined) and
    # falls back; every other step was checked with the first look's M₁ draws (all of them
    # successes) or all M = verify_draws
    df = 1.0 - (1.0 - pv.delta1) * (1.0 - pv.delta2)
    m1 = first_look_draws(pv.confidence, pv.rounds, df)
    checked = L["feasible"][k] > 0.5
    assert np.all(np.isin(M[checked], (m1, pv.verify_draws))) and np.all(M[~checked] == 0)
    assert np.all(fail[checked & (M == m1)] == 0)
    assert np.any(M[checked] == m1)  # the first look does stop a check
    assert np.all(np.isnan(L["p_lo"][k][~checked])) and not np.any(L["verified"][k][~checked])
    M, fail = M[checked], fail[checked]
    c = M - fail
    conf_look = look_confidence(pv.confidence, pv.rounds)  # each look at 1 − ε/(2R)
    p_lo = np.where(c > 0, beta_dist.ppf(1.0 - conf_look, np.maximum(c, 1), M - c + 1), 0.0)
    # the robust observer's check bounds draws and gives up their tail η (method.md §6.4)
    tail = L["bound_tail"][k][checked]
    assert np.all(tail == 1e-6)  # the run's observer is the robust one (jitter)
    assert np.all(L["bounded"][k][checked] <= M)
    p_lo = np.maximum(p_lo - tail, 0.0)
    np.testing.assert_allclose(L["p_lo"][k][checked], p_lo, rtol=1e-12, atol=0)
    np.testing.assert_allclose(L["p_hat"][k][checked], c / M, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(L["verified"][k][checked] > 0.5, p_lo >= 1.0 - df)
    rounds = L["rounds"][k]
    assert np.all((rounds >= 1) & (rounds <= pv.rounds))
    # a failed check on a feasible step's last round means every round was spent
    unverified = checked & (L["verified"][k] < 0.5)
    assert np.all(rounds[unverified] == pv.rounds)


def test_event_and_level_recomputed_from_the_logged_barriers(sampled_run):
    sc, r, _ = sampled_run
    L = r.log
    b = L["b"]
    np.testing.assert_allclose(L["level"][:-1], sc.privacy.alpha * b[:-1], rtol=1e-12)
    np.testing.assert_array_equal(L["event"][:-1] > 0.5, b[1:] >= L["level"][:-1])
    # b is the scenario's barrier of the observer's belief: the summary's fractions follow
    s = r.summary
    assert s["verified_fraction"] == pytest.approx(np.mean(L["verified"][:-1] > 0.5))
    v = L["verified"][:-1] > 0.5
    if v.any():
        assert s["event_fraction_claimed"] == pytest.approx(np.mean(L["event"][:-1][v] > 0.5))


def test_a_run_that_makes_the_check_fail_logs_it(sampled_run):
    _, r, _ = sampled_run
    L = r.log
    # the fixture exercises failed draws, re-solves, verified and unverified steps
    assert np.nansum(L["failures"]) > 0 and np.nanmax(L["rounds"]) > 1
    assert np.any(L["verified"] == 1) and np.any(L["verified"] == 0)
    # an infeasible program falls back to tracking (u = u_t), logged as such
    fb = L["fallback"][:-1] > 0.5
    assert np.all(fb == (L["feasible"][:-1] < 0.5))


def test_sampled_run_is_reproducible_and_its_draws_come_from_their_own_stream(small):
    kw = SimulationSettings(controller="program", privacy="sampled", observer="robust",
                            horizon=0.2, exact_kl_every=0, seed=9)
    a = simulate(small, kw).log
    b = simulate(small, kw).log
    for c in CLAIM + ["u0", "u1", "b"]:
        if a[c].dtype == object:
            assert list(a[c]) == list(b[c])
        else:
            np.testing.assert_array_equal(a[c], b[c])
    # the "sampled" stream is the sixth child, and the first five are those of spawn(5)
    s = streams(9)
    old = np.random.SeedSequence(9).spawn(5)
    assert [q.spawn_key for q in list(s.values())[:5]] == [q.spawn_key for q in old]
    assert s["sampled"].spawn_key == (5,)
    # the disturbance and noise do not depend on the privacy mode's draws
    t = simulate(small, SimulationSettings(seed=9, controller="track", observer="robust",
                                           horizon=0.2, exact_kl_every=0)).log
    np.testing.assert_array_equal(a["d0"][:-1], t["d0"][:-1])


def test_linearised_and_baselines_log_the_event_but_claim_nothing(small):
    r = simulate(small, SimulationSettings(controller="program", privacy="linearised", seed=2,
                                           horizon=0.3, exact_kl_every=0))
    L = r.log
    assert set(L["privacy"][:-1]) == {"linearised"}
    assert np.all(np.isnan(L["verified"])) and np.all(np.isnan(L["certified"]))
    np.testing.assert_array_equal(L["event"][:-1] > 0.5,
                                  L["b"][1:] >= small.privacy.alpha * L["b"][:-1])
    assert r.summary["verified_fraction"] is None and r.summary["claimed_steps"] == 0
    t = simulate(small,
                 SimulationSettings(controller="track", seed=2, horizon=0.3, exact_kl_every=0))
    assert set(t.log["privacy"]) == {""} and np.all(np.isfinite(t.log["event"][:-1]))


def test_tight_claim_columns_come_from_the_solution(small, monkeypatch):
    """privacy "tight": certified iff the program was solved and its tight ball has a radius;
    the level is the tight ball's (a stand-in solve_step supplies both, alternating)."""
    import pcbfopt.program.solve as ps

    real = ps.solve_step
    calls = []

    def fake(z, pred, sc, x, t, **kw):
        sol = real(z, pred, sc.with_(privacy={"privacy": "linearised"}), x, t, **kw)
        k = len(calls)
        calls.append(k)
        sol.tight = SimpleNamespace(radius=None if k % 2 else 0.1 * (k + 1), level=0.5 * k)
        return sol

    monkeypatch.setattr(ps, "solve_step", fake)
    r = simulate(small, SimulationSettings(controller="program", privacy="tight", seed=3,
                                           horizon=0.4, exact_kl_every=0))
    L = r.log
    k = np.arange(4)
    rad = np.where(k % 2, np.nan, 0.1 * (k + 1))
    np.testing.assert_allclose(L["tight_radius"][:-1], rad)
    solved = L["feasible"][:-1] > 0.5
    np.testing.assert_array_equal(L["certified"][:-1] > 0.5, solved & (k % 2 == 0))
    np.testing.assert_allclose(L["level"][:-1], 0.5 * k)
    np.testing.assert_array_equal(L["event"][:-1] > 0.5, L["b"][1:] >= 0.5 * k)
    assert set(L["privacy"][:-1]) == {"tight"} and np.all(np.isnan(L["verified"]))


def test_start_from_a_state_continues_another_run(small):
    pre = simulate(small, SimulationSettings(controller="track", seed=1, observer="robust",
                                             horizon=1.0, exact_kl_every=0), snapshot_times=(1.0,))
    (t1, z1), = pre.snapshots
    x1 = pre.vector("x")[10]
    r = simulate(small, SimulationSettings(controller="track", seed=5, observer="robust",
                                           horizon=0.3, exact_kl_every=0), start=(z1, x1, t1))
    np.testing.assert_array_equal(r.log["k"], [10, 11, 12, 13])
    np.testing.assert_allclose(r.log["t"], [1.0, 1.1, 1.2, 1.3])
    np.testing.assert_array_equal(r.vector("x")[0], x1)
    assert np.isnan(r.log["y0"][0])
    # the first row's barrier is the snapshot's, computed independently
    from pcbfopt.leakage.bounds import barrier

    assert r.log["b"][0] == pytest.approx(barrier(z1, pre.scenario), rel=1e-12)
    with pytest.raises(ParameterError, match="start"):
        simulate(small, SimulationSettings(controller="track"), start=(z1, x1))
    with pytest.raises(ParameterError, match="start"):
        simulate(small, SimulationSettings(controller="program", observer_model="proxy"),
                 start=(z1, x1, t1))
    with pytest.raises(ParameterError, match="privacy"):
        simulate(small, SimulationSettings(controller="program", privacy="psychic"))


# --------------------------------------------------------------------------- pcbfopt mc
_HAND_POOL: dict = {}


def _episode_by_hand(sc: Scenario, seed: int, horizon: float, pool: int = 0,
                     pool_seed: int = 0) -> dict:
    """closed_loop_episode's construction, redone from its documented recipe."""
    ss = np.random.SeedSequence(seed)
    a, b, c = ss.spawn(3)
    H = round(horizon / sc.dt)
    K = round(sc.horizon / sc.dt)
    ra = np.random.default_rng(a)
    k_s = int(ra.integers(0, K - H + 1))
    start = None
    if pool:
        p = int(ra.integers(0, pool))
        if (pool_seed, p) not in _HAND_POOL:
            _HAND_POOL[(pool_seed, p)] = simulate(
                sc, SimulationSettings(controller="track", seed=mc.episode_seed(pool_seed, p),
                                       observer="robust", horizon=K * sc.dt, exact_kl_every=0),
                snapshot_times=[j * sc.dt for j in range(K + 1)])
        run = _HAND_POOL[(pool_seed, p)]
        start = (run.snapshots[k_s][1], run.vector("x")[k_s], k_s * sc.dt)
    elif k_s:
        pre = simulate(sc, SimulationSettings(controller="track",
                                              seed=int(b.generate_state(1, np.uint32)[0]),
                                              observer="robust", horizon=k_s * sc.dt,
                                              exact_kl_every=0), snapshot_times=(k_s * sc.dt,))
        start = (pre.snapshots[0][1], pre.vector("x")[k_s], k_s * sc.dt)
    r = simulate(sc, SimulationSettings(controller="program", privacy="sampled",
                                        seed=int(c.generate_state(1, np.uint32)[0]),
                                        observer="robust", horizon=horizon, exact_kl_every=0),
                 start=start)
    v = r.log["verified"][:-1] > 0.5
    ev = r.log["b"][1:] >= r.log["level"][:-1]
    return {"k_s": k_s, "first": ev[v][:1], "pooled": ev[v], "unclaimed": ev[~v]}


@pytest.mark.slow
def test_mc_claim_check_on_a_tiny_run(small, tmp_path):
    res = mc.run_closed_loop_mc(small, mc.CLOSED_LOOP_EPISODE.replace(horizon=0.2), episodes=5,
                                chunk=5, n_jobs=1, out_dir=tmp_path, progress=False, seed=3)
    est = {e.name: e for e in res.estimates}
    hand = [_episode_by_hand(small, mc.episode_seed(3, e), 0.2) for e in range(5)]
    for key in ("first", "pooled", "unclaimed"):
        a = np.concatenate([h[key] for h in hand])
        e = est[f"sampled_{key}"]
        assert (e.successes, e.trials) == (int(a.sum()), a.size)
    e = est["sampled_first"]
    assert e.trials <= 5 and e.bound == pytest.approx((1 - 0.01) ** 2)
    assert e.confidence == small.privacy.confidence
    lo = 0.0 if e.successes == 0 else beta_dist.ppf(0.01, e.successes,
                                                    e.trials - e.successes + 1)
    assert e.lower == pytest.approx(lo, rel=1e-12)
    assert e.verdict != "fails"
    cfg = json.loads((tmp_path / "closed_loop_sampled.json").read_text())
    assert cfg["episodes"] == 5 and cfg["n"] == 2 and cfg["observer"] == "robust"
    assert (tmp_path / "closed_loop_sampled.md").read_text().count("\n| sampled") == 3


@pytest.mark.slow
def test_mc_with_a_pool_of_start_runs(small):
    res = mc.run_closed_loop_mc(small, mc.CLOSED_LOOP_EPISODE.replace(horizon=0.1), episodes=4,
                                chunk=4, n_jobs=1, progress=False, seed=6, pool=2)
    hand = [_episode_by_hand(small, mc.episode_seed(6, e), 0.1, pool=2, pool_seed=6)
            for e in range(4)]
    est = {e.name: e for e in res.estimates}
    for key in ("first", "pooled", "unclaimed"):
        a = np.concatenate([h[key] for h in hand])
        assert (est[f"sampled_{key}"].successes, est[f"sampled_{key}"].trials) == (
            int(a.sum()), a.size)
    assert res.config["pool"] == 2


@pytest.mark.slow
def test_mc_resume_after_an_interruption_gives_the_uninterrupted_result(small, tmp_path):
    kw = dict(settings=mc.CLOSED_LOOP_EPISODE.replace(horizon=0.1), episodes=4, chunk=1,
              n_jobs=1, progress=False, seed=8)
    full = mc.run_closed_loop_mc(small, out_dir=tmp_path / "full", **kw)

    real = mc._run_chunk
    calls = []

    def interrupted(sc, seeds, opts):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(seeds)
        return real(sc, seeds, opts)

    mp = pytest.MonkeyPatch()
    mp.setattr(mc, "_run_chunk", interrupted)
    try:
        with pytest.raises(KeyboardInterrupt):
            mc.run_closed_loop_mc(small, out_dir=tmp_path / "cut", **kw)
    finally:
        mp.undo()
    kept = sorted(p.name for p in (tmp_path / "cut" / "sampled").iterdir())
    assert kept == ["chunk_00000.npz", "chunk_00001.npz"]  # what was done is kept
    ran = []
    mp.setattr(mc, "_run_chunk", lambda sc, seeds, opts: ran.append(seeds) or real(sc, seeds,
                                                                                  opts))
    try:
        resumed = mc.run_closed_loop_mc(small, out_dir=tmp_path / "cut", **kw)
    finally:
        mp.undo()
    assert len(ran) == 2  # only the two missing episodes ran
    key = lambda r: [(e.name, e.successes, e.trials, e.bound) for e in r.estimates]  # noqa: E731
    assert key(resumed) == key(full) and resumed.to_markdown() == full.to_markdown()
    assert resumed.config == full.config


def test_mc_closed_loop_validation(small):
    with pytest.raises(ParameterError, match="privacy"):
        mc.run_closed_loop_mc(small, SimulationSettings(privacy="linearised"), episodes=1)
    with pytest.raises(ParameterError, match="privacy"):  # the scenario's: linearised
        mc.run_closed_loop_mc(small, SimulationSettings(horizon=0.1), episodes=1)
    with pytest.raises(ParameterError, match="disturbance"):
        mc.run_closed_loop_mc(small.with_(agent={"disturbance": "none"}), episodes=1)
    with pytest.raises(ParameterError, match="disturbance"):
        mc.run_closed_loop_mc(small, mc.CLOSED_LOOP_EPISODE.replace(disturbance="worst"),
                              episodes=1)
    for field, v in (("controller", "track"), ("seed", 1), ("exact_kl_every", 1)):
        with pytest.raises(ParameterError) as e:  # the check's own: not silently replaced
            mc.run_closed_loop_mc(small, mc.CLOSED_LOOP_EPISODE.replace(**{field: v}),
                                  episodes=1)
        assert e.value.field == f"settings.{field}"
    from pcbfopt.cli import main

    assert main(["mc", "--check", "sampled", "--N", "1", "--draws", "1"]) == 2
    with pytest.raises(ParameterError, match="episode"):
        mc.run_episodes(small, 1, episode="nope")


def test_cli_mc_check_parses_and_rejects_dim_with_scenario(tmp_path):
    from pcbfopt.cli import build_parser, main

    a = build_parser().parse_args(["mc", "--check", "sampled", "--dim", "3", "--N", "200",
                                   "--draws", "10"])
    assert (a.check, a.dim, a.N, a.draws, a.observer, a.chunk) == ("sampled", 3, 200, 10,
                                                                   None, None)
    f = tmp_path / "s.toml"
    f.write_text(Scenario.default().to_toml())
    assert main(["mc", "--check", "sampled", "--dim", "3", "--scenario", str(f)]) == 2
    b = build_parser().parse_args(["simulate", "--privacy", "sampled", "--objective", "privacy"])
    assert (b.privacy, b.objective) == ("sampled", "privacy")
    assert isinstance(b, argparse.Namespace)


@pytest.mark.slow
def test_mc_check_tight_runs_end_to_end(small):
    """privacy "tight" through the same machinery (against the paper's observer, where its Δ_r
    is certified): estimates named tight_*, trials only on certified steps."""
    res = mc.run_closed_loop_mc(small, SimulationSettings(privacy="tight", horizon=0.1,
                                                          observer="paper"),
                                episodes=2, chunk=2, n_jobs=1, progress=False, seed=1, pool=1)
    est = {e.name: e for e in res.estimates}
    assert set(est) == {"tight_first", "tight_pooled", "tight_unclaimed"}
    assert est["tight_pooled"].trials + est["tight_unclaimed"].trials == 2
    assert est["tight_first"].trials == est["tight_pooled"].trials
    assert res.config["privacy"] == "tight" and res.config["p_lo_median"] is None


def test_cli_mc_time_budget_reaches_the_run_and_bad_budgets_stop_first(monkeypatch, capsys):
    """``mc --check tight --time-budget S``: the scenario's [solver] time_budget of the run (and
    of its config record); a budget that is not a number > 0 exits 2 before any work."""
    from pcbfopt.cli import main
    from pcbfopt.experiments import montecarlo

    seen = {}

    def fake(sc, settings, **kw):
        seen["budget"] = sc.solver.time_budget
        seen["privacy"] = settings.privacy
        return mc.MCResult([], config={"claimed_fraction": 0.0, "p_lo_median": None})

    monkeypatch.setattr(montecarlo, "run_closed_loop_mc", fake)
    assert main(["mc", "--check", "tight", "--time-budget", "0.1", "--draws", "1",
                 "--quiet"]) == 0
    assert seen == {"budget": 0.1, "privacy": "tight"}
    seen.clear()
    assert main(["mc", "--check", "tight", "--time-budget", "-1", "--draws", "1"]) == 2
    assert not seen and "time-budget" in capsys.readouterr().err
