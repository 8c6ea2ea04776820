"""Chebyshev centre (minimum enclosing ball) and diameter, against independent computations.

References: brute force over every subset of at most n + 1 points (the MEB is the circumball of
such a subset), brute-force O(N²) distances (scipy pdist), and the optimality certificate of the
MEB (its centre lies in the convex hull of the points on its boundary).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import nnls
from scipy.spatial.distance import pdist

from pcbfopt import chebyshev as ch
from pcbfopt.chebyshev import chebyshev_center, cloud_geometry, diameter
from pcbfopt.errors import ParameterError

PATHS = [False] + ([True] if ch._HAVE_NUMBA else [])


@pytest.fixture(params=PATHS, ids=lambda v: "numba" if v else "numpy", autouse=True)
def path(request, monkeypatch):
    monkeypatch.setattr(ch, "_use_numba", request.param)
    return request.param


# ----------------------------------------------------------------------------- references
def brute_meb(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Smallest circumball, over all subsets of <= n + 1 points, that contains every point."""
    n = P.shape[1]
    scale = max(float(np.abs(P).max()), 1.0)
    best_c, best_r = None, math.inf
    for k in range(1, n + 2):
        for sub in itertools.combinations(range(len(P)), k):
            S = P[list(sub)]
            p0 = S[0]
            Q = S[1:] - p0
            if k == 1:
                c = p0
            else:
                if np.linalg.matrix_rank(Q, tol=1e-9 * scale) < k - 1:
                    continue
                G = Q @ Q.T
                lam = np.linalg.solve(G, 0.5 * np.diag(G))
                c = p0 + lam @ Q
            r = float(np.max(np.linalg.norm(S - c, axis=1)))
            if np.all(np.linalg.norm(P - c, axis=1) <= r * (1 + 1e-9) + 1e-9 * scale):
                if r < best_r:
                    best_c, best_r = c, r
    return best_c, best_r


def brute_diameter(P: np.ndarray) -> float:
    return float(pdist(P).max()) if len(P) > 1 else 0.0


def assert_meb_certificate(P: np.ndarray, c: np.ndarray, r: float, support: np.ndarray) -> None:
    """Every point inside; the support on the boundary; c in the support's convex hull."""
    scale = max(float(np.abs(P).max()), 1e-300)
    d = np.linalg.norm(P - c, axis=1)
    assert np.all(d <= r * (1 + 1e-9) + 1e-12 * scale)
    S = P[support]
    assert 1 <= len(S) <= P.shape[1] + 1
    np.testing.assert_allclose(np.linalg.norm(S - c, axis=1), r, rtol=1e-7, atol=1e-10 * scale)
    # c = Σ λ_i s_i, λ >= 0, Σ λ = 1: nonnegative least squares with the sum row weighted
    A = np.vstack([S.T, 1e3 * scale * np.ones(len(S))])
    b = np.concatenate([c, [1e3 * scale]])
    lam, res = nnls(A, b)
    assert res <= 1e-7 * scale + 1e-12, (lam, res)


# ----------------------------------------------------------------------------- brute force
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("seed", range(6))
def test_meb_matches_brute_force(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    N = int(rng.integers(1, 12))
    P = rng.normal(size=(N, n)) * rng.uniform(0.1, 5) + rng.uniform(-10, 10, size=n)
    c, r = chebyshev_center(P)
    cb, rb = brute_meb(P)
    assert r == pytest.approx(rb, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(c, cb, atol=1e-7 * max(1.0, rb))
    assert diameter(P) == pytest.approx(brute_diameter(P), rel=1e-12, abs=1e-12)


grid_clouds = st.integers(2, 3).flatmap(
    lambda n: hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 10), st.just(n)),
        elements=st.integers(-6, 6).map(lambda v: v / 2),  # a coarse grid: ties, collinear
    )
)


@settings(max_examples=40, deadline=None)
@given(P=grid_clouds)
def test_meb_property_on_grid_clouds(P: np.ndarray) -> None:
    g = cloud_geometry(P)
    assert_meb_certificate(P, g.center, g.radius, g.support)
    _, rb = brute_meb(P)
    assert g.radius == pytest.approx(rb, rel=1e-9, abs=1e-12)
    assert g.diameter == pytest.approx(brute_diameter(P), rel=1e-12, abs=1e-12)


float_clouds = st.integers(2, 3).flatmap(
    lambda n: hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 60), st.just(n)),
        elements=st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=False),
    )
)


@settings(max_examples=40, deadline=None)
@given(P=float_clouds)
def test_meb_certificate_and_diameter_on_float_clouds(P: np.ndarray) -> None:
    g = cloud_geometry(P)
    assert_meb_certificate(P, g.center, g.radius, g.support)
    assert g.diameter == pytest.approx(brute_diameter(P), rel=1e-12, abs=1e-9)
    # Jung's theorem and the trivial bound: D/2 <= rho <= D sqrt(n / (2(n+1)))
    n = P.shape[1]
    assert g.diameter / 2 <= g.radius * (1 + 1e-9) + 1e-9
    assert g.radius <= g.diameter * math.sqrt(n / (2 * (n + 1))) * (1 + 1e-9) + 1e-9


# ----------------------------------------------------------------------------- larger clouds
@pytest.mark.parametrize("cap", [4096, 3])
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kind", ["gauss", "ball", "sphere", "far", "dup"])
def test_larger_clouds_against_pdist(n: int, kind: str, cap: int, monkeypatch) -> None:
    """cap = 3: the diameter's candidates overflow the double-normal pass (a second pass)."""
    monkeypatch.setattr(ch, "_CAND_CAP", cap)
    rng = np.random.default_rng(7)
    N = 1500
    P = rng.normal(size=(N, n))
    if kind in ("ball", "sphere"):
        P /= np.linalg.norm(P, axis=1, keepdims=True)
        if kind == "ball":
            P *= rng.random(N)[:, None] ** (1 / n)
    if kind == "far":
        P = 1e-3 * P + 1e3
    if kind == "dup":  # resampled clouds: many exact copies
        P = P[rng.integers(0, 40, size=N)]
    g = cloud_geometry(P)
    assert_meb_certificate(P, g.center, g.radius, g.support)
    assert g.diameter == pytest.approx(brute_diameter(P), rel=1e-12)


def test_one_million_points() -> None:
    rng = np.random.default_rng(3)
    for n in (2, 3):
        P = rng.normal(size=(1_000_000, n))
        g = cloud_geometry(P)
        assert_meb_certificate(P, g.center, g.radius, g.support)
        # the diametral pair lies among the points far from the centre: brute force there
        far = P[np.linalg.norm(P - g.center, axis=1) >= g.diameter - g.radius * (1 + 1e-9)]
        assert len(far) < 5000
        assert g.diameter == pytest.approx(brute_diameter(far), rel=1e-12)


# ----------------------------------------------------------------------------- degenerate
@pytest.mark.parametrize("n", [2, 3])
def test_one_point_and_identical_points(n: int) -> None:
    p = np.arange(1.0, n + 1)
    c, r = chebyshev_center(p[None, :])
    np.testing.assert_array_equal(c, p)
    assert r == 0.0
    assert diameter(p[None, :]) == 0.0
    P = np.tile(p, (1000, 1))
    c, r = chebyshev_center(P)
    np.testing.assert_allclose(c, p)
    assert r == pytest.approx(0.0, abs=1e-12)
    assert diameter(P) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_collinear_points(n: int) -> None:
    rng = np.random.default_rng(0)
    s = rng.uniform(-3, 5, size=500)
    u = np.ones(n) / math.sqrt(n)
    P = 2.0 + s[:, None] * u
    g = cloud_geometry(P)
    span = s.max() - s.min()
    assert g.radius == pytest.approx(span / 2, rel=1e-12)
    np.testing.assert_allclose(g.center, 2.0 + 0.5 * (s.max() + s.min()) * u, atol=1e-12)
    assert g.diameter == pytest.approx(span, rel=1e-12)
    assert_meb_certificate(P, g.center, g.radius, g.support)


def test_coplanar_points_in_space() -> None:
    rng = np.random.default_rng(1)
    Q = rng.normal(size=(400, 2))
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2]
    P = Q @ basis.T + np.array([1.0, -2.0, 3.0])
    g3 = cloud_geometry(P)
    g2 = cloud_geometry(Q)
    assert g3.radius == pytest.approx(g2.radius, rel=1e-9)
    assert g3.diameter == pytest.approx(brute_diameter(P), rel=1e-12)
    assert_meb_certificate(P, g3.center, g3.radius, g3.support)


def test_points_on_a_circle_use_antipodal_pairs() -> None:
    # many hull vertices: the rotating-calipers path, checked against brute force
    ang = np.sort(np.random.default_rng(2).uniform(0, 2 * np.pi, 3000))
    P = np.c_[np.cos(ang), np.sin(ang)] * 4.0 + 1.0
    assert diameter(P) == pytest.approx(brute_diameter(P), rel=1e-13)
    V = P[::7]
    assert ch._calipers(V[np.argsort(np.arctan2(V[:, 1] - 1, V[:, 0] - 1))])[0] == pytest.approx(
        brute_diameter(V), rel=1e-13
    )


def test_numba_and_numpy_paths_agree(monkeypatch) -> None:
    if not ch._HAVE_NUMBA:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(5)
    for n in (2, 3):
        P = rng.normal(size=(20000, n)) * [1.0, 3.0, 0.5][:n]
        monkeypatch.setattr(ch, "_use_numba", True)
        a = cloud_geometry(P)
        monkeypatch.setattr(ch, "_use_numba", False)
        b = cloud_geometry(P)
        np.testing.assert_allclose(a.center, b.center, atol=1e-12)
        assert a.radius == pytest.approx(b.radius, rel=1e-13)
        assert a.diameter == pytest.approx(b.diameter, rel=1e-14)


@settings(max_examples=40, deadline=None)
@given(
    n=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    N=st.sampled_from([1, 2, 255, 256, 257, 700, 3000]),
    dup=st.booleans(),
)
def test_vectorised_passes_match_numpy(n: int, seed: int, N: int, dup: bool) -> None:
    """The numba passes (maxima on order keys, block by block, the index found by rescanning the
    block) against the numpy expressions: the same maxima and the first index attaining them,
    per orthant, per coordinate; the same candidates. Clouds of exact copies (ties), sizes
    around the block length, points on the centre's axes (d = 0 goes to the lower orthant)."""
    if not ch._HAVE_NUMBA:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(N, n))
    if dup:
        P = P[rng.integers(0, max(1, N // 10), size=N)]
    c = P[rng.integers(N)].copy()
    if N > 1:
        P[rng.integers(N), 0] = c[0]  # a point on an axis through c
    a = P.mean(axis=0)
    # off any point's distance (the numpy path sums the squares in another order: 1 ulp)
    lim2 = float(np.quantile(((P - c) ** 2).sum(axis=1), 0.9)) * (1 + 1e-9) + 1e-12
    out = {}
    keep = ch._use_numba
    try:
        for use in (True, False):
            ch._use_numba = use
            out[use] = (ch._far(P, c), ch._extremes(P), ch._far_select(P, a, c, lim2, 50),
                        ch._select(P, c, lim2))  # fmt: skip
    finally:
        ch._use_numba = keep
    (fa, ea, sa, la), (fb, eb, sb, lb) = out[True], out[False]
    np.testing.assert_allclose(fa[0], fb[0], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(fa[1], fb[1])
    assert ea == eb
    np.testing.assert_allclose(sa[0], sb[0], rtol=1e-14, atol=0)
    for u, v in zip(sa[1:3], sb[1:3], strict=True):
        np.testing.assert_array_equal(u, v)
    assert sa[3] == sb[3]
    np.testing.assert_array_equal(la, lb)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((0, 2)),
        np.zeros((5, 4)),
        np.zeros(3),
        np.array([[0.0, np.nan]]),
        np.array([[0.0, np.inf], [1.0, 2.0]]),
        [["a", "b"]],
    ],
)
def test_bad_points_raise(bad) -> None:
    for f in (chebyshev_center, diameter, cloud_geometry):
        with pytest.raises(ParameterError, match="points"):
            f(bad)


def test_cached_meb_kernel_runs_in_a_new_process() -> None:
    """The numba MEB loop calls the recursive Welzl kernel; loading both from numba's on-disk
    cache in a fresh process crashed when the call's argument types made a second
    specialisation of it (numba issues 6061, 6713; see chebyshev._meb_nb). Two processes in
    turn: the second loads what the first compiled."""
    if not ch._HAVE_NUMBA:
        pytest.skip("numba not installed")
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from pcbfopt.chebyshev import chebyshev_center\n"
        "for n in (2, 3):\n"
        "    P = np.random.default_rng(n).normal(size=(5000, n))\n"
        "    c, r = chebyshev_center(P)\n"
        "    assert np.linalg.norm(P - c, axis=1).max() <= r * (1 + 1e-9)\n"
        "print('ok')\n"
    )
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=300)  # fmt: skip
        assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
