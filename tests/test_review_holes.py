"""Three holes an outside review found in what had landed, each with an independent check.

- the particle count: a belief whose N differs from ``sc.observer.N`` is resampled by the
  observer with its own N, so every certificate must use the belief's N (the worst-case Δ_r
  over a ball is checked against Lemma 2 evaluated pointwise, which uses the belief's N);
- a hand-made ``Prediction`` with an indefinite M_j is refused (the branch and bound's pruning
  assumes M_j ⪰ 0);
- the diameter of a cloud of points within an ulp of each other is computed (no bare math
  domain error), and the sound Δ_b carries a rounding margin: b(z♯(y)) ≥ b(z) − Δ_b at every
  sampled y even where Δ_b is 0 in exact arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import Prediction
from pcbfopt.pcbf.chebyshev import diameter


def _small_belief(rng, sc, N, spread=0.05):
    n = sc.n
    x, r, t = sc.domain.sample(rng, N)
    x[0], r[0], t[0] = sc.task.x, sc.task.r, sc.task.t
    xhat = spread * rng.standard_normal((N, n))
    P = np.broadcast_to(0.002 * np.eye(n), (N, n, n)).copy()
    z = po.Belief(x, r, t, xhat, P, rng.standard_normal(N))
    return z, po.predict(z, sc, rng)


@pytest.mark.parametrize("resampling", ["paper", "systematic"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ball_delta_r_uses_the_beliefs_particle_count(resampling, seed):
    """N = 3 against the scenario's N = 1000: the ball's D bounds Lemma 2 at every point."""
    from pcbfopt.pcbf.lemma2 import Delta_r
    from pcbfopt.pcbf.tight import delta_r_over_ball

    rng = np.random.default_rng(seed)
    sc = po.Scenario.from_dict({"observer": {"resampling": resampling}})
    assert sc.observer.N == 1000
    z, pred = _small_belief(rng, sc, 3)
    c, R = np.zeros(2), 0.1
    d = delta_r_over_ball(z, pred, sc, c, R, max_cells=400)
    g = rng.standard_normal((200, 2))
    P = c + g / np.linalg.norm(g, axis=1)[:, None] * R * rng.random((200, 1))
    worst = max(Delta_r(z, pred, sc, p).value for p in P)
    assert d.value is not None and worst <= d.value + 1e-9, (worst, d.value)


def _indefinite_prediction(sc, z):
    n = sc.n
    M = np.broadcast_to(np.diag([400.0] + [-50.0] * (n - 1)), (z.N, n, n)).copy()
    a = np.zeros((z.N, n))
    return Prediction(a=a, M=M, c=np.zeros(z.N), prior=np.broadcast_to(np.eye(n), (z.N, n, n)),
                      Sinv=M.copy(), filter="consistent")


def test_indefinite_curvature_is_refused():
    rng = np.random.default_rng(3)
    sc = po.Scenario.default()
    z, _ = _small_belief(rng, sc, 5)
    pred = _indefinite_prediction(sc, z)
    with pytest.raises(ParameterError, match="pred.M"):
        po.certify(z, pred, sc, x=np.zeros(2), t=0.0, u=np.zeros(2))
    with pytest.raises(ParameterError, match="pred.M"):
        po.certificates(z, pred, sc, x=np.zeros(2), t=0.0)


def test_predictions_from_predict_are_accepted():
    rng = np.random.default_rng(4)
    sc = po.Scenario.default()
    z, pred = _small_belief(rng, sc, 5)
    po.certify(z, pred, sc, x=np.zeros(2), t=0.0, u=np.zeros(2))


@pytest.mark.parametrize("n", [2, 3])
def test_diameter_of_points_within_an_ulp(n):
    rng = np.random.default_rng(5)
    for _ in range(200):
        base = rng.normal(size=n) * 10 ** rng.uniform(-2, 3)
        ulp = np.spacing(np.abs(base)).max()
        P = base + rng.integers(-3, 4, size=(int(rng.integers(2, 60)), n)) * ulp
        D = diameter(P)
        brute = max(float(np.linalg.norm(p - q)) for p in P for q in P)
        # exact up to the rounding of the coordinates themselves (a few ulps of |p|)
        assert math.isfinite(D) and abs(D - brute) <= 1e-9 * brute + 16 * ulp, (D, brute)


def test_delta_b_has_a_rounding_margin():
    """One particle (repeated): ψ = 0 and G ≡ 0, so Δ_b = 0 in exact arithmetic while b(z♯(y))
    and b(z) are computed along different paths; the bound must still hold at every y."""
    from pcbfopt.pcbf.sharp import barrier_sharp

    rng = np.random.default_rng(6)
    sc = po.Scenario.default()
    worst = math.inf
    for _ in range(30):
        N = 7
        x, r, t = sc.domain.sample(rng, 1)
        z = po.Belief(np.repeat(x, N, 0), np.repeat(r, N), np.repeat(t, N),
                      np.repeat(rng.normal(size=(1, 2)), N, 0),
                      np.broadcast_to(0.002 * np.eye(2), (N, 2, 2)).copy(), np.zeros(N))
        pred = po.predict(z, sc)
        cs = po.certificates(z, pred, sc, x=np.zeros(2), t=0.0)
        assert cs.Delta_b is not None
        b = po.barrier(z, sc)
        Y = pred.a[0] + 0.5 * rng.standard_normal((400, 2))
        bs = barrier_sharp(z, pred, Y, sc)
        worst = min(worst, float(np.min(bs - (b - cs.Delta_b))))
    assert worst >= 0.0, worst
