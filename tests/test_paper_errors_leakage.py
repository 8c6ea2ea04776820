"""Known errors of the paper in the leakage part (method.md §11.1, §11.5),
each shown with numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt.leakage import bounds as lk
from pcbfopt.observer.filter import effective_sample_size

LOG_E2 = 1.0 - math.log(2.0)


def scenario(n=2, sx=1.0, sr=0.5, st=0.5, goal=(6.0, 4.0), R=10.0):
    return po.Scenario.from_dict(
        {
            "domain": {"n": n, "R": R},
            "agent": {"x0": [0.0] * n},
            "task": {"goal": list(goal), "radius": 1.0, "time": 10.0},
            "observer": {"sigma_x": sx, "sigma_r": sr, "sigma_t": st},
        }
    )


def belief(x, r, t, logw):
    x = np.atleast_2d(np.asarray(x, dtype=float))
    N, n = x.shape
    P = np.broadcast_to(np.eye(n), (N, n, n)).copy()
    return po.Belief(x, np.asarray(r, float), np.asarray(t, float), np.zeros((N, n)), P,
                     np.asarray(logw, float))


def example(unit=1.0):
    """method.md §11.1: n = 2, σ_x = 1, σ_r = σ_t = 0.5, θ* = (6, 4, 1, 10); particles θ* (w = 0.01)
    and (−6, −6, 2, 20) (w = 0.99). ``unit`` rescales lengths (x, θ*.x, σ_x, R)."""
    sc = scenario(sx=unit, goal=(6.0 * unit, 4.0 * unit), R=10.0 * unit)
    z = belief(unit * np.array([[6.0, 4.0], [-6.0, -6.0]]), [1.0, 2.0], [10.0, 20.0],
               np.log([0.01, 0.99]))
    return z, sc


# --------------------------------------------------------------- method.md §11.1
def test_E1_theorem1_exceeds_the_exact_kl_in_the_example():
    z, sc = example()
    kl, se = lk.exact_kl(z, sc, samples=20000, rng=np.random.default_rng(0))
    # by hand: the far atom is 324 nats from q_θ* (KL(q*‖q_2) = 244/2 + 1/0.5 + 100/0.5), so
    # the mixture is 0.01 q_θ* up to e^{-300}: KL = log 100
    assert 244 / 2 + 1 / (2 * 0.25) + 100 / (2 * 0.25) == 324.0
    assert kl == pytest.approx(math.log(100), abs=1e-9) and se < 1e-9
    # the printed bound, by hand: C_paper = (n−1) log σ_x − 2 log(e/2) = −0.614; S_x ≈ S_t ≈ 0.01
    # (the far atom's kernels e^{-61}, e^{-100}), S_r = 0.01 + 0.99 e^{-1}
    S_x = 0.01 + 0.99 * math.exp(-244 / 4)
    S_r = 0.01 + 0.99 * math.exp(-1.0)
    S_t = 0.01 + 0.99 * math.exp(-100.0)
    S_J = 0.01 + 0.99 * math.exp(-244 / 4 - 1.0 - 100.0)
    printed = -2 * LOG_E2 - math.log(S_x) - math.log(S_r) - math.log(S_t)
    joint = -2 * LOG_E2 - math.log(S_J)
    sound = max(joint, -LOG_E2 - math.log(S_x), -LOG_E2 / 2 - math.log(S_r),
                -LOG_E2 / 2 - math.log(S_t))
    assert lk.lower_bound(z, sc, "paper") == pytest.approx(printed, rel=1e-12)
    assert lk.lower_bound(z, sc, "joint") == pytest.approx(joint, rel=1e-12)
    assert lk.lower_bound(z, sc, "sound") == pytest.approx(sound, rel=1e-12)
    # the numbers of method.md §11.1
    assert round(kl, 2) == 4.61
    assert round(printed, 2) == 9.58
    assert round(joint, 2) == 3.99
    assert round(sound, 2) == 4.45
    assert printed > kl + 4.9  # "lower bound" 4.97 nats above the exact value
    assert lk.lower_bound(z, sc, "joint") <= kl <= lk.upper_bound(z, sc)
    assert lk.lower_bound(z, sc, "sound") <= kl


def test_E1_theorem1_depends_on_the_unit_of_length():
    z1, sc1 = example(1.0)  # lengths in metres
    z2, sc2 = example(10.0)  # the same problem in decimetres
    kl1, _ = lk.exact_kl(z1, sc1, samples=2000, rng=np.random.default_rng(0))
    kl2, _ = lk.exact_kl(z2, sc2, samples=2000, rng=np.random.default_rng(0))
    assert kl2 == pytest.approx(kl1, rel=1e-12)  # the leakage does not care about units
    for kind in ("joint", "sound"):
        assert lk.lower_bound(z2, sc2, kind) == pytest.approx(lk.lower_bound(z1, sc1, kind))
    p1, p2 = lk.lower_bound(z1, sc1, "paper"), lk.lower_bound(z2, sc2, "paper")
    assert p2 - p1 == pytest.approx(math.log(10.0), rel=1e-10)  # (n − 1) log 10 = 2.30 nats
    # and in kilometres the printed bound drops by (n − 1) log 1000 = 6.9 nats, below the KL
    z3, sc3 = example(1e-3)
    p3 = lk.lower_bound(z3, sc3, "paper")
    assert p3 == pytest.approx(p1 - math.log(1000.0), rel=1e-10)
    assert round(p1, 2) == 9.58 and round(p2, 2) == 11.88 and round(p3, 2) == 2.67


def random_case(rng):
    """A random belief: n ∈ {2, 3}, 1–6 particles, σ's log-uniform, offsets 0.1–10 σ."""
    n = int(rng.integers(2, 4))
    sx, sr, st = np.exp(rng.uniform(np.log([0.2, 0.1, 0.1]), np.log([5.0, 2.0, 2.0])))
    sc = po.Scenario.from_dict(
        {"domain": {"n": n}, "observer": {"sigma_x": sx, "sigma_r": sr, "sigma_t": st}}
    )
    K = int(rng.integers(1, 7))
    s = np.exp(rng.uniform(np.log(0.1), np.log(10.0), size=(K, 3)))
    x = sc.task.x + sx * s[:, :1] * rng.standard_normal((K, n))
    r = np.abs(sc.task.r + sr * s[:, 1] * rng.standard_normal(K)) + 1e-6
    t = np.abs(sc.task.t + st * s[:, 2] * rng.standard_normal(K)) + 1e-6
    return belief(x, r, t, 2.0 * rng.standard_normal(K)), sc


def test_E1_theorem1_fails_on_random_beliefs():
    rng = np.random.default_rng(2024)
    cases, exceed, worst, sound_fail = 300, 0, 0.0, 0
    for _ in range(cases):
        z, sc = random_case(rng)
        kl, se = lk.exact_kl(z, sc, samples=4000, rng=rng)
        p = lk.lower_bound(z, sc, "paper")
        if p > kl + 4 * se:
            exceed += 1
            worst = max(worst, p - kl)
        sound_fail += lk.lower_bound(z, sc, "sound") > kl + 4 * se
    print(f"Theorem 1 above the Monte-Carlo KL (+4 se) in {exceed} of {cases} random beliefs,"
          f" by up to {worst:.2f} nats; sound bound above it in {sound_fail}")
    # this seed (numpy 2.4): 69 of 300, by up to 3.41 nats
    assert exceed >= 0.15 * cases and worst > 2.0
    assert sound_fail == 0


# --------------------------------------------------------------- method.md §11.5
def test_E5_quoted_effective_mass_bound_is_false():
    N = 10
    w = np.array([0.501, 0.499] + [1e-12] * 8)
    w /= w.sum()
    z = belief(np.zeros((N, 2)), np.ones(N), np.ones(N), np.log(w))
    N_eff = effective_sample_size(z)
    assert N_eff == math.floor((1 + 1e-9) / np.sum(w**2)) == 1  # 1/Σw² = 1.999992
    w_eff = np.sort(w)[::-1][:N_eff].sum()  # mass of the N_eff heaviest particles
    assert 1 - w_eff == pytest.approx(0.499, abs=1e-9)
    rhs = (N - N_eff) / N * (1 - math.sqrt((N - N_eff - 1) / ((N_eff + 1) * (N - 1))))
    assert rhs == pytest.approx(0.3, abs=1e-12)  # 0.9 · (1 − √(8/18)) = 0.9 · (1/3)
    assert lk.effective_mass_bound(N, N_eff) == pytest.approx(rhs, rel=1e-14)
    assert 1 - w_eff > lk.effective_mass_bound(N, N_eff) + 0.19  # 0.499 > 0.300


def test_effective_mass_bound_values_and_bad_input():
    assert lk.effective_mass_bound(10, 10) == 0.0
    assert lk.effective_mass_bound(10, 9) == pytest.approx(0.1)  # (1/10)(1 − 0)
    assert lk.effective_mass_bound(2, 1) == pytest.approx(0.5)
    for N, Ne in ((1, 1), (10, 0), (10, 11), (10.0, 2), (True, 1)):
        with pytest.raises(po.ParameterError, match="N"):
            lk.effective_mass_bound(N, Ne)
