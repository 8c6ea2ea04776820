"""benchmarks/bench_claims.py: its oracle and its collapse shortcut against independent values.

- where every supported particle is the same (θ, a, M, c) the script takes b♯ ≡ b(z); checked
  against barrier_sharp at random points;
- the dense-sampling oracle is a value of b♯ at points of the ball, so it is ≥ certify_ball's
  guaranteed lower bound and ≥ its true minimum; and a shifted ball gives another value.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt.leakage.bounds import barrier
from pcbfopt.pcbf.certify import certify_ball
from pcbfopt.pcbf.sharp import barrier_sharp

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bm():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("bench_claims", ROOT / "benchmarks" /
                                                  "bench_claims.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _belief(N=120, steps=5, seed=3):
    sc = po.Scenario.default().with_(observer={"N": N, "N0": N // 2})
    rng = np.random.default_rng(seed)
    z = po.Belief.initial(sc, sc.agent.x0, rng)
    for k in range(1, steps + 1):
        z = po.step(z, sc.reference(k * sc.dt) + 0.05 * rng.standard_normal(2), sc, rng)
    return sc, z, po.predict(z, sc, rng)


def test_collapsed_cloud_has_constant_b_sharp(bm):
    sc, z, pred = _belief()
    assert not bm._collapsed(z, pred)
    # every particle a copy of particle 0: z♯(y) = z for every y
    idx = np.zeros(z.N, dtype=int)
    zc = po.Belief(z.x[idx], z.r[idx], z.t[idx], z.xhat[idx], z.P[idx], z.logw[idx])
    pc = po.predict(zc, sc, np.random.default_rng(0))
    assert bm._collapsed(zc, pc)
    Y = sc.reference(0.6) + 0.3 * np.random.default_rng(1).standard_normal((50, 2))
    np.testing.assert_allclose(barrier_sharp(zc, pc, Y, sc), barrier(zc, sc), rtol=1e-9,
                               atol=1e-9)


def test_dense_oracle_is_an_upper_value_of_the_minimum(bm):
    sc, z, pred = _belief()
    c, R = sc.reference(0.6), 0.3
    cert = certify_ball(z, pred, sc, c, R)
    m = bm.dense_min(z, pred, sc, c, R, np.random.default_rng(2), extra=[cert.y_min])
    assert m >= cert.lower_bound - 1e-9
    assert m <= cert.upper_bound + 1e-12  # y_min is one of its points
    # a point outside the ball is ignored
    far = c + np.array([5.0, 0.0])
    m2 = bm.dense_min(z, pred, sc, c, R, np.random.default_rng(2), extra=[cert.y_min, far])
    assert m2 == m
