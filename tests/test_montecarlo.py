"""Monte-Carlo machinery: Clopper–Pearson against an independent inversion of the binomial
tail, event extraction against hand-computed logs, resumable chunks; and the closed-loop check
of the paper's claims (sound claims hold, the printed Δ_b fails where method.md §11.2 says)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binom

import pcbfopt.experiments.montecarlo as mc
from pcbfopt.errors import ParameterError
from pcbfopt.experiments import SimulationSettings
from pcbfopt.experiments.montecarlo import Estimate, clopper_pearson, episode_seed, run_episodes
from pcbfopt.scenario import Scenario


# --------------------------------------------------------------------------- Clopper–Pearson
def _bisect(f, lo=0.0, hi=1.0, it=200):
    """Root of an increasing function on [lo, hi] by bisection."""
    for _ in range(it):
        m = 0.5 * (lo + hi)
        if f(m) < 0:
            lo = m
        else:
            hi = m
    return 0.5 * (lo + hi)


def _cp_by_inversion(k, n, a):
    """One-sided bounds from the binomial tails: P_p[X ≥ k] = a (lower), P_p[X ≤ k] = a (upper)."""
    lo = 0.0 if k == 0 else _bisect(lambda p: (1 - binom.cdf(k - 1, n, p)) - a)
    hi = 1.0 if k == n else _bisect(lambda p: a - binom.cdf(k, n, p))
    return lo, hi


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 3000), frac=st.floats(0, 1), conf=st.sampled_from([0.9, 0.95, 0.99]))
def test_clopper_pearson_inverts_the_binomial_tails(n, frac, conf):
    k = int(round(frac * n))
    lo, _ = clopper_pearson(k, n, conf, "lower")
    _, hi = clopper_pearson(k, n, conf, "upper")
    elo, ehi = _cp_by_inversion(k, n, 1 - conf)
    assert abs(lo - elo) < 1e-8 and abs(hi - ehi) < 1e-8
    tlo, thi = clopper_pearson(k, n, conf, "two")
    elo2, ehi2 = _cp_by_inversion(k, n, (1 - conf) / 2)
    assert abs(tlo - elo2) < 1e-8 and abs(thi - ehi2) < 1e-8
    assert tlo <= lo <= k / n <= hi <= thi


def test_clopper_pearson_known_values_and_coverage():
    # k = n: lower bound is α^{1/n}; k = 0: upper bound is 1 − α^{1/n}
    assert clopper_pearson(2000, 2000, 0.95, "lower")[0] == pytest.approx(0.05 ** (1 / 2000))
    assert clopper_pearson(0, 50, 0.95, "upper")[1] == pytest.approx(1 - 0.05 ** (1 / 50))
    # coverage of the one-sided lower bound ≥ 95 % (simulated, p = 0.99, n = 500)
    rng = np.random.default_rng(0)
    ks = rng.binomial(500, 0.99, size=3000)
    cover = np.mean([clopper_pearson(int(k), 500, 0.95, "lower")[0] <= 0.99 for k in ks])
    assert cover >= 0.95


@pytest.mark.parametrize(
    ("args", "field"),
    [((3, 2), "k"), ((-1, 5), "k"), ((1.5, 5), "k"), ((1, 0), "k"), ((1, 5, 1.5), "confidence")],
)
def test_clopper_pearson_bad_input(args, field):
    with pytest.raises(ParameterError, match=field):
        clopper_pearson(*args)


def test_estimate_verdicts():
    assert Estimate("x", "sound", "t", "c", 2000, 2000, 0.99).verdict == "holds"
    assert Estimate("x", "sound", "t", "c", 1978, 2000, 0.99).verdict == "inconclusive"
    assert Estimate("x", "paper", "t", "c", 10, 2000, 0.99).verdict == "fails"
    assert Estimate("x", "paper", "t", "c", 0, 0, 0.99).verdict == "no draws"


# --------------------------------------------------------------------------- events from a log
def test_events_from_a_hand_made_log():
    sc = Scenario.default().with_(privacy={"alpha": 0.5, "beta": 1.0})
    nan = np.nan
    log = {
        "t": np.array([0.0, 0.1, 0.2, 0.3]),
        "resampled": np.array([0, 1, 0, 1.0]),
        "b_sound": np.array([3.0, 2.0, 2.5, 0.4]),
        "b_sharp_sound": np.array([nan, 2.4, 2.5, 1.6]),
        "Delta_b_sound": np.array([0.5, 0.2, 1.0, nan]),
        "Delta_r_sound": np.array([0.5, 9.0, 0.1, nan]),
        "alpha_thm2_sound": np.array([0.6, nan, 0.5, nan]),
    }
    ev = mc._events_from_log(log, sc, ("sound",))
    # lemma 1: b♯_{k+1} ≥ b_k − Δ_b,k : 2.4 ≥ 2.5 no; 2.5 ≥ 1.8 yes; 1.6 ≥ 1.5 yes
    assert ev["lemma1_sound"].tolist() == [False, True, True]
    # lemma 2 on resampled steps (rows 1, 3): 2.0 ≥ 2.4 − 0.5 yes; 0.4 ≥ 1.6 − 1.0 no
    assert ev["lemma2_sound"].tolist() == [True, False]
    # Δ_r counts only where resampled: tot = 1.0, 0.2, 1.1
    assert ev["step_sound"].tolist() == [True, True, False]
    assert ev["pcbf_sound"].tolist() == [True, True, False]
    # thm2 where b_k ≥ β = 1 and β > Δ_tot: rows 0 (tot 1.0: no), 1 (0.2: yes), 2 (1.1: no)
    assert ev["thm2_sound"].tolist() == [False]  # row 1 has α_thm2 = nan → False
    # horizon: 0.4 ≥ 3.0 − 2.3 no
    assert ev["horizon_sound"].tolist() == [False]
    assert ev["H_steps"].tolist() == [3]


def test_episode_seeds_are_distinct_and_stable():
    s = [episode_seed(0, e) for e in range(5000)]
    assert len(set(s)) == 5000
    assert episode_seed(3, 7) == episode_seed(3, 7) != episode_seed(7, 3)


# --------------------------------------------------------------------------- resumable chunks
def test_run_episodes_resumes_from_chunk_files(tmp_path, monkeypatch):
    calls = []

    def fake(sc, seed, **kw):
        calls.append(seed)
        rng = np.random.default_rng(seed % 2**32)
        return {"lemma1_sound": rng.random(3) < 0.5, "H_steps": np.array([3])}

    monkeypatch.setattr(mc, "episode_events", fake)
    sc = Scenario.default()
    a = run_episodes(sc, 25, chunk=10, n_jobs=1, out_dir=tmp_path, progress=False,
                     settings=SimulationSettings(horizon=0.3))
    assert len(calls) == 25 and sorted(p.name for p in tmp_path.iterdir()) == [
        "chunk_00000.npz", "chunk_00001.npz", "chunk_00002.npz"
    ]
    assert a["lemma1_sound"].shape == (75,)
    (tmp_path / "chunk_00001.npz").unlink()
    b = run_episodes(sc, 25, chunk=10, n_jobs=1, out_dir=tmp_path, progress=False,
                     settings=SimulationSettings(horizon=0.3))
    assert len(calls) == 35  # only the missing chunk ran again
    np.testing.assert_array_equal(a["lemma1_sound"], b["lemma1_sound"])
    run_episodes(sc, 25, chunk=10, n_jobs=1, out_dir=tmp_path, progress=False,
                 settings=SimulationSettings(horizon=0.5))
    assert len(calls) == 60  # another configuration: nothing reused


def test_run_episodes_validation():
    sc = Scenario.default()
    with pytest.raises(ParameterError, match="episodes"):
        run_episodes(sc, 0)
    with pytest.raises(ParameterError, match="chunk"):
        run_episodes(sc, 5, chunk=0)
    with pytest.raises(ParameterError, match="controller"):
        run_episodes(sc, 5, settings=SimulationSettings(controller="nope"))
    with pytest.raises(ParameterError, match="settings"):
        run_episodes(sc, 5, settings={"controller": "track"})


# --------------------------------------------------------------------------- closed loop
def test_closed_loop_sound_claims_hold_and_printed_delta_b_fails():
    """Seeded closed-loop Monte Carlo (400 episodes × 10 steps of the default scenario with
    N = 100, the paper's observer, straight-line tracking: μ = 0): ≥ 2000 draws per per-step
    estimate. Sound Lemma 1, Lemma 2, the one-step bound and the horizon statement hold (one-sided
    95 % Clopper–Pearson lower bound ≥ the claim); the printed Lemma 1 (mode paper) fails (upper
    bound < 1 − δ1). In closed loop its failures sit at the first step, where the paper's cloud
    x̂_j = y_0 is one point: L = ψ = 0 gives Δ_b = 0 — printed and proof's form alike — while the
    real update moves the weights. The one-step state where only the printed form fails (x_q
    through ȳ, small μ, the fixed-x̂ likelihood) is `pcbfopt.experiments.audit.lemma1` (tested
    there)."""
    sc = Scenario.default().with_(observer={"N": 100, "N0": 50})
    ev = run_episodes(sc, 400, seed=11, chunk=50, n_jobs=2, progress=False,
                      settings=SimulationSettings(controller="track", horizon=1.0,
                                                  observer="paper"))
    est = {(e.name, e.mode): e for e in mc.estimates_from_events(ev, sc, controller="track")}
    for name in ("lemma1", "lemma2", "step"):
        e = est[(name, "sound")]
        assert e.trials >= 2000, (name, e.trials)
        assert e.lower >= e.bound, (name, e.successes, e.trials)
    h = est[("horizon", "sound")]
    assert h.trials == 400 and h.verdict == "holds"
    p = est[("lemma1", "paper")]
    assert p.trials >= 2000 and p.upper < p.bound
    fails_k = ev["lemma1_k_paper"][~ev["lemma1_paper"]]
    assert np.mean(fails_k == 0) > 0.9
    # paper-mode Lemma 2 holds too (conservative, method.md §11.4)
    assert est[("lemma2", "paper")].verdict == "holds"


def test_dask_scheduler_gives_the_serial_result():
    distributed = pytest.importorskip("distributed")
    sc = Scenario.default().with_(observer={"N": 40, "N0": 20})
    kw = {"chunk": 4, "progress": False,
          "settings": SimulationSettings(controller="track", horizon=0.3)}
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        a = run_episodes(sc, 8, scheduler=cluster.scheduler_address, **kw)
    b = run_episodes(sc, 8, n_jobs=1, **kw)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
