"""Two particles with a closed-form b♯ (tests of certify and of the tight ball): the exact
minimum on the line through the two predicted means is a 1-D search against which both are
checked."""

from __future__ import annotations

import math

import numpy as np

import pcbfopt as po
from pcbfopt.leakage.bounds import bounds_from_log_S
from pcbfopt.observer.filter import Prediction


def two_particle_case(sc, m, sep, w1):
    """Two particles (``sc`` with N = 2) with equal curvature M = m I: θ_1 = θ*, θ_2 far from
    it in every channel."""
    n = sc.n
    th = sc.task
    x = np.stack([th.x, th.x + 3.0])
    r = np.array([th.r, th.r + 1.0])
    t = np.array([th.t, th.t + 2.0])
    a = np.zeros((2, n))
    a[0, 0], a[1, 0] = sep / 2, -sep / 2
    z = po.Belief(x, r, t, a.copy(), np.broadcast_to(0.01 * np.eye(n), (2, n, n)).copy(),
                  np.log([w1, 1 - w1]))
    M = np.broadcast_to(m * np.eye(n), (2, n, n)).copy()
    cst = np.full(2, 0.5 * n * math.log(m / (2 * math.pi)))
    Pm = np.broadcast_to(np.eye(n) / m, (2, n, n)).copy()
    pred = Prediction(a=a, M=M, c=cst, prior=Pm, Sinv=M.copy(), filter="consistent")
    return sc, z, pred


def two_particle_barrier(sc, z, pred, y, kind):
    """b♯(y) of two particles, written out: w♯_1 = σ(log w1/w2 + ℓ_1 − ℓ_2), S♯_ν = mixture."""
    m = pred.M[0, 0, 0]
    l1 = -0.5 * m * np.sum((y - pred.a[0]) ** 2)
    l2 = -0.5 * m * np.sum((y - pred.a[1]) ** 2)
    w = np.exp(z.logw - np.logaddexp(*z.logw))
    p1 = 1.0 / (1.0 + (w[1] / w[0]) * math.exp(l2 - l1))
    ob, th = sc.observer, sc.task
    k = {
        "x": np.exp(-np.sum((z.x - th.x) ** 2, axis=1) / (4 * ob.sigma_x**2)),
        "r": np.exp(-((z.r - th.r) ** 2) / (4 * ob.sigma_r**2)),
        "t": np.exp(-((z.t - th.t) ** 2) / (4 * ob.sigma_t**2)),
    }
    k["joint"] = k["x"] * k["r"] * k["t"]
    S = {nu: math.log(p1 * kv[0] + (1 - p1) * kv[1]) for nu, kv in k.items()}
    return bounds_from_log_S(S, sc.n, ob.sigma_x)[kind] - sc.privacy.gamma
