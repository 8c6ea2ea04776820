"""method.md §1.3 validation: one test per rule; the scenario TOML of method.md §10;
the belief file."""

from __future__ import annotations

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt.params import Envelope, IntentDomain, ObserverParams, PrivacyParams


def sc_with(**tables) -> po.Scenario:
    return po.Scenario.from_dict(tables)


@pytest.mark.parametrize(
    ("tables", "field"),
    [
        ({"domain": {"n": 4}}, "domain.n"),
        ({"domain": {"n": True}}, "domain.n"),
        ({"domain": {"R": 0}}, "domain.R"),
        ({"domain": {"R": float("nan")}}, "domain.R"),
        ({"domain": {"r_min": 0}}, "domain.r_min"),
        ({"domain": {"r_min": 2, "r_max": 2}}, "domain.r_max"),
        ({"domain": {"t_min": -1}}, "domain.t_min"),
        ({"domain": {"t_min": 5, "t_max": 4}}, "domain.t_max"),
        ({"agent": {"dbar": 0}}, "agent.dbar"),
        ({"agent": {"dt": -0.1}}, "agent.dt"),
        ({"agent": {"x0": [1.0, float("inf")]}}, "agent.x0"),
        ({"agent": {"x0": [1.0, 2.0, 3.0]}}, "agent.x0"),
        ({"agent": {"disturbance": "gauss"}}, "agent.disturbance"),
        ({"observer": {"sigma": 0}}, "observer.sigma"),
        ({"observer": {"Delta": [[1, 0.5], [0.4, 1]]}}, "observer.Delta"),
        ({"observer": {"Delta": [[1, 2], [2, 1]]}}, "observer.Delta"),
        ({"observer": {"Delta": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}}, "observer.Delta"),
        ({"observer": {"obs_std": 0.1, "Delta": [[1, 0], [0, 1]]}}, "observer.obs_std"),
        ({"observer": {"obs_std": -1}}, "observer.obs_std"),
        ({"observer": {"P0": [[0, 0], [0, 1]]}}, "observer.P0"),
        ({"observer": {"sigma_x": 0}}, "observer.sigma_x"),
        ({"observer": {"sigma_r": -1}}, "observer.sigma_r"),
        ({"observer": {"sigma_t": float("inf")}}, "observer.sigma_t"),
        ({"observer": {"N": 0}}, "observer.N"),
        ({"observer": {"N": 10, "N0": 11}}, "observer.N0"),
        ({"observer": {"N0": 0}}, "observer.N0"),
        ({"observer": {"N": 2.5}}, "observer.N"),
        ({"observer": {"filter": "ekf"}}, "observer.filter"),
        ({"observer": {"resampling": "multinomial"}}, "observer.resampling"),
        ({"observer": {"jitter": -0.1}}, "observer.jitter"),
        ({"observer": {"fresh": 1.0}}, "observer.fresh"),
        ({"privacy": {"gamma": -1}}, "privacy.gamma"),
        ({"privacy": {"delta1": 0}}, "privacy.delta1"),
        ({"privacy": {"delta2": 1}}, "privacy.delta2"),
        ({"privacy": {"alpha": 1}}, "privacy.alpha"),
        ({"privacy": {"alpha": -0.1}}, "privacy.alpha"),
        ({"privacy": {"beta": 0}}, "privacy.beta"),
        ({"privacy": {"budget": "beta"}}, "privacy.beta"),
        ({"privacy": {"mode": "exact"}}, "privacy.mode"),
        ({"privacy": {"bound": "upper"}}, "privacy.bound"),
        ({"privacy": {"privacy": "none"}}, "privacy.privacy"),
        ({"privacy": {"u_max": 0}}, "privacy.u_max"),
        ({"task": {"radius": 5}}, "task.radius"),
        ({"task": {"time": 30}}, "task.time"),
        ({"task": {"goal": [20, 0]}}, "task.goal"),
        ({"task": {"reference": "spline"}}, "task.reference"),
        ({"task": {"envelope": {"rho0": 1.0}}}, "task.envelope.rho0"),
        ({"task": {"envelope": {"kind": "exp"}}}, "task.envelope.kind"),
        ({"solver": {"facets": 2}}, "solver.facets"),
        ({"simulate": {"controller": "mpc"}}, "simulate.controller"),
        ({"simulate": {"horizon": 0}}, "simulate.horizon"),
        ({"simulate": {"exact_kl_every": -1}}, "simulate.exact_kl_every"),
        ({"simulate": {"seed": -3}}, "simulate.seed"),
        ({"observer": {"bogus": 1}}, "observer.bogus"),
        ({"nonsense": {}}, "nonsense"),
    ],
)
def test_every_validation_rule_names_its_field(tables, field):
    with pytest.raises(po.ParameterError) as err:
        sc_with(**tables)
    assert err.value.field == field, str(err.value)
    assert field.split(".")[-1] in str(err.value)


def test_default_scenario_matches_spec_table():
    sc = po.Scenario.default()
    assert sc.n == 2 and sc.domain.R == 10 and (sc.domain.r_min, sc.domain.r_max) == (0.5, 2)
    assert (sc.domain.t_min, sc.domain.t_max) == (5, 20)
    assert sc.agent.x0.tolist() == [-4, -3] and sc.dbar == 0.1 and sc.dt == 0.1
    assert sc.task.x.tolist() == [6, 4] and sc.task.r == 1 and sc.task.t == 10
    assert sc.observer.N == 1000 and sc.observer.N0 == 500
    np.testing.assert_array_equal(sc.Delta, 0.05**2 * np.eye(2))
    np.testing.assert_array_equal(sc.observer.P0, sc.Delta)
    assert sc.privacy.mode == "sound" and sc.privacy.bound == "sound"
    assert sc.privacy.privacy == "linearised" and sc.solver.backend == "clarabel"
    assert sc.horizon == 12.0


def test_toml_round_trip(tmp_path):
    sc = sc_with(
        domain={"n": 3},
        observer={"Delta": np.diag([0.01, 0.02, 0.03]).tolist(), "filter": "paper"},
        privacy={"beta": 2.0, "budget": "beta", "u_max": 3.0},
        solver={"settings": {"max_iter": 50}},
        task={"envelope": {"kind": "power", "exponent": 2.0}},
    )
    p = tmp_path / "s.toml"
    p.write_text(sc.to_toml())
    assert po.Scenario.from_toml(p) == sc


def test_toml_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[domain\nn = 2")
    with pytest.raises(po.ParameterError, match="bad.toml"):
        po.Scenario.from_toml(p)
    with pytest.raises(po.ParameterError, match="cannot be read"):
        po.Scenario.from_toml(tmp_path / "missing.toml")


def test_envelope_and_reference_paths():
    env = Envelope(1.0, 10.0, rho0=0.2)
    assert env(0.0) == pytest.approx(0.2) and env(10.0) == pytest.approx(1.0)
    assert env(50.0) == pytest.approx(1.0) and env(5.0) == pytest.approx(0.6)
    pw = Envelope(1.0, 10.0, kind="power", rho0=0.2, exponent=2.0)
    assert pw(5.0) == pytest.approx(0.2 + 0.8 * 0.25)
    sc = po.Scenario.default()
    np.testing.assert_allclose(sc.reference(5.0), [1.0, 0.5])
    np.testing.assert_allclose(sc.reference(20.0), [6.0, 4.0])
    scc = sc_with(task={"reference": "compliant"})
    lam = max(0.1 / 1.0, np.log(10 / 1.0) / 10.0)
    np.testing.assert_allclose(
        scc.reference(3.0), [6, 4] + (np.array([-4, -3]) - [6, 4]) * np.exp(-lam * 3.0)
    )


def test_prior_samples_stay_in_domain():
    d = IntentDomain(n=3)
    x, r, t = d.sample(np.random.default_rng(0), 20000)
    assert np.all(d.contains(x, r, t))
    # uniform in the ball: P(‖x‖ ≤ R/2) = 1/8 in 3-D
    assert abs(np.mean(np.linalg.norm(x, axis=1) <= d.R / 2) - 1 / 8) < 0.01
    with pytest.raises(po.ParameterError, match="rng"):
        d.sample(0, 3)


def test_direct_dataclass_validation():
    with pytest.raises(po.ParameterError, match="N0"):
        ObserverParams(n=2, N=5, N0=6)
    with pytest.raises(po.ParameterError, match="delta1"):
        PrivacyParams(delta1=1.5)


def _belief(N=5, n=2):
    rng = np.random.default_rng(0)
    return dict(
        x=rng.normal(size=(N, n)),
        r=np.ones(N),
        t=np.ones(N),
        xhat=rng.normal(size=(N, n)),
        P=np.broadcast_to(np.eye(n), (N, n, n)).copy(),
        logw=np.zeros(N),
    )


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"r": -np.ones(5)}, "r"),
        ({"t": np.zeros(5)}, "t"),
        ({"r": np.ones(4)}, "shape"),
        ({"xhat": np.zeros((5, 3))}, "shape"),
        ({"x": np.zeros((5, 4))}, "belief.x"),
        ({"P": np.broadcast_to(-np.eye(2), (5, 2, 2)).copy()}, "positive definite"),
        ({"P": np.broadcast_to([[1, 2], [0, 1]], (5, 2, 2)).astype(float)}, "symmetric"),
        ({"logw": np.full(5, -np.inf)}, "-inf"),
        ({"logw": np.array([0, 0, np.nan, 0, 0])}, "NaN"),
        ({"xhat": np.full((5, 2), np.inf)}, "non-finite"),
    ],
)
def test_belief_validation(change, match):
    kw = _belief()
    kw.update(change)
    with pytest.raises(po.ParameterError, match=match):
        po.Belief(**kw)


def test_belief_file_round_trip_and_bad_files(tmp_path):
    b = po.Belief(**_belief())
    p = tmp_path / "z.npz"
    b.save(p)
    c = po.Belief.load(p)
    for f in ("x", "r", "t", "xhat", "P", "logw"):
        assert np.array_equal(getattr(b, f), getattr(c, f))
    np.savez(tmp_path / "partial.npz", x=b.x)
    with pytest.raises(po.ParameterError, match="lacks array 'r'"):
        po.Belief.load(tmp_path / "partial.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(po.ParameterError, match="not an .npz file"):
        po.Belief.load(tmp_path / "junk.npz")
    kw = _belief()
    kw["r"] = -kw["r"]
    np.savez(tmp_path / "neg.npz", **kw)
    with pytest.raises(po.ParameterError, match="neg.npz"):
        po.Belief.load(tmp_path / "neg.npz")


def test_initial_belief():
    sc = po.Scenario.default()
    z = po.Belief.initial(sc, np.array([1.0, 2.0]), np.random.default_rng(0))
    assert z.N == 1000 and np.allclose(z.w, 1e-3)
    assert np.all(z.xhat == [1.0, 2.0]) and np.all(z.P == sc.observer.P0)
    with pytest.raises(po.ParameterError, match="y0"):
        po.Belief.initial(sc, np.array([1.0]), np.random.default_rng(0))


def test_with_mode_change_moves_a_defaulted_bound_along():
    sc = po.Scenario.default()
    assert sc.with_(privacy={"mode": "paper"}).privacy.bound == "paper"
    explicit = sc.with_(privacy={"mode": "paper", "bound": "joint"})
    assert explicit.with_(privacy={"gamma": 1.0}).privacy.bound == "joint"
