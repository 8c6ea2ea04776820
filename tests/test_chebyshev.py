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

from pcbfopt import _compiled
from pcbfopt.errors import ParameterError
from pcbfopt.pcbf import chebyshev as ch
from pcbfopt.pcbf.chebyshev import chebyshev_center, cloud_geometry, diameter

PATHS = [False] + ([True] if _compiled.ENABLED else [])


@pytest.fixture(params=PATHS, ids=lambda v: "numba" if v else "numpy", autouse=True)
def path(request, monkeypatch):
    monkeypatch.setitem(_compiled.FORCED, "chebyshev", request.param)
    return request.param


def _numba():
    """The compiled passes (the tests that call this compare them with the numpy ones)."""
    nbk = _compiled.kernels("chebyshev") if _compiled.ENABLED else None
    if nbk is None:
        pytest.skip("compares the compiled passes with the numpy ones: runs in the numba case")
    return nbk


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
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(5)
    for n in (2, 3):
        P = rng.normal(size=(20000, n)) * [1.0, 3.0, 0.5][:n]
        monkeypatch.setitem(_compiled.FORCED, "chebyshev", True)
        a = cloud_geometry(P)
        monkeypatch.setitem(_compiled.FORCED, "chebyshev", False)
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
    if not _compiled.ENABLED:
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
    for use, nbk in ((True, _numba()), (False, None)):
        out[use] = (ch._far(P, c, nbk), ch._extremes(P, nbk),
                    ch._far_select(P, a, c, lim2, 50, nbk), ch._select(P, c, lim2, nbk))
    (fa, ea, sa, la), (fb, eb, sb, lb) = out[True], out[False]
    np.testing.assert_allclose(fa[0], fb[0], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(fa[1], fb[1])
    assert ea == eb
    np.testing.assert_allclose(sa[0], sb[0], rtol=1e-14, atol=0)
    for u, v in zip(sa[1:3], sb[1:3], strict=True):
        np.testing.assert_array_equal(u, v)
    assert sa[3] == sb[3]
    np.testing.assert_array_equal(la, lb)


def _cloud(kind: str, n: int, N: int, rng: np.random.Generator) -> np.ndarray:
    P = rng.normal(size=(N, n)) * rng.uniform(0.2, 3.0, size=n)
    if kind in ("ball", "sphere"):
        P /= np.linalg.norm(P, axis=1, keepdims=True)
        if kind == "ball":
            P *= rng.random(N)[:, None] ** (1 / n)
    if kind == "dup":
        P = P[rng.integers(0, max(1, N // 20), size=N)]
    if kind == "far":
        P = 1e-4 * P + 1e4
    if kind == "heavy":  # heavy tails: a few points far out
        P = P * np.exp(rng.normal(size=(N, 1)))
    return P


@settings(max_examples=30, deadline=None)
@given(
    n=st.sampled_from([2, 3]),
    kind=st.sampled_from(["gauss", "ball", "sphere", "dup", "far", "heavy"]),
    N=st.sampled_from([2, 50, 700, 3000, 20000]),
    seed=st.integers(0, 2**31 - 1),
)
def test_pruned_rounds_are_the_full_rounds(n: int, kind: str, N: int, seed: int) -> None:
    """The numba loop's rounds after the first run over the points farther than τ from the first
    centre only; by the nested-MEB lemma (chebyshev._meb) they select what full passes select.
    The reference: the numpy loop's full passes. The same core, round by round (so the same
    final core), and the same ball."""
    if _compiled.kernels("chebyshev") is None:  # set by the path fixture
        pytest.skip("the numba loop's pruning (the numpy path passes over all points)")
    P = _cloud(kind, n, N, np.random.default_rng(seed))
    c_a, r_a, _, core_a, hint = ch._meb(P, False, None, _numba())
    c_b, r_b, _, core_b, _ = ch._meb(P, False, None, None)
    assert core_a == core_b
    np.testing.assert_allclose(c_a, c_b, rtol=0, atol=1e-12 * (1 + np.abs(c_b).max()))
    assert r_a == pytest.approx(r_b, rel=1e-12)
    # the first round's distances are those from c1, and the kept points are those beyond τ
    np.testing.assert_allclose(hint.D2, ((P - hint.c1) ** 2).sum(axis=1), rtol=1e-13, atol=0)
    if hint.tau >= 0:
        np.testing.assert_array_equal(hint.ids, np.flatnonzero(hint.D2 > hint.tau**2))


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kind", ["gauss", "heavy", "ball"])
def test_pruning_too_far_is_caught_by_the_final_check(n: int, kind: str, path) -> None:
    """τ widened beyond the safe value (grow > 0, a test hook) leaves out points the later
    balls need; the final check (the points left out lie within τ + ‖c − c1‖ ≤ r of c) then
    fails and a round over all points runs: the result is still the exact MEB."""
    if not path:
        pytest.skip("the numba loop's pruning (the numpy path passes over all points)")
    rng = np.random.default_rng(11)
    P = _cloud(kind, n, 20000, rng)
    core0 = np.asarray(sorted(ch._extremes(P, None)), dtype=np.int64)
    like = (0.0,) * n
    nbk = _compiled.kernels("chebyshev")
    ref = nbk._meb_nb(P.ravel(), like, core0, ch._MAX_ROUNDS, ch._REL, ch._EPS, 0.0)
    r0 = ref[1]
    for grow in (0.3 * r0, 0.9 * r0, 2.0 * r0):
        c, r, _, core, _, _, _, _ = nbk._meb_nb(P.ravel(), like, core0, ch._MAX_ROUNDS, ch._REL,
                                              ch._EPS, grow)  # fmt: skip
        d = np.linalg.norm(P - c, axis=1)
        assert d.max() <= r * (1 + 1e-9)
        assert r == pytest.approx(r0, rel=1e-12)
        np.testing.assert_allclose(c, ref[0], atol=1e-12 * (1 + np.abs(c).max()))


@settings(max_examples=30, deadline=None)
@given(
    n=st.sampled_from([2, 3]),
    kind=st.sampled_from(["gauss", "ball", "sphere", "dup", "heavy"]),
    N=st.sampled_from([700, 3000, 20000]),
    q=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_far_candidates_hold_every_far_point(n: int, kind: str, N: int, q: float,
                                             seed: int) -> None:  # fmt: skip
    """The diameter's candidates from the MEB's first-round distances (triangle inequality)
    against brute force: every point whose squared distance from the centre reaches
    lim0²(1 − 1e-12) is among them, in index order, for a lim0 at any quantile of the
    distances (and exactly at a point's distance)."""
    if _compiled.kernels("chebyshev") is None:  # set by the path fixture
        pytest.skip("the numba loop's pruning (the numpy path passes over all points)")
    P = _cloud(kind, n, N, np.random.default_rng(seed))
    c, r, _, _, hint = ch._meb(P, False, None, _compiled.kernels("chebyshev"))
    d = np.sqrt(ch._sqdist(P, c))
    d2 = ch._sqdist(P, c)
    for lim0 in (float(np.quantile(d, q)), float(d[int(q * (N - 1))]), 0.0):
        ids = ch._far_candidates(hint, c, lim0)
        need = np.flatnonzero(d2 >= lim0 * lim0 * (1 - 1e-12))
        if ids is None:  # all points
            continue
        assert np.all(np.diff(ids) > 0)
        assert np.isin(need, ids).all(), np.setdiff1d(need, ids)


@settings(max_examples=40, deadline=None)
@given(n=st.sampled_from([2, 3]), m=st.integers(1, 300), seed=st.integers(0, 2**31 - 1),
       grid=st.booleans())  # fmt: skip
def test_small_pairwise_max_matches_numpy(n: int, m: int, seed: int, grid: bool) -> None:
    """The numba pairwise maximum of small sets against the blocked numpy one: the same distance
    bit for bit and the same first pair in row-major order (ties on a coarse grid)."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(seed)
    A = rng.integers(-3, 4, size=(m, n)).astype(float) if grid else rng.normal(size=(m, n))
    out = {use: ch._pairwise_max(A, nbk) for use, nbk in ((True, _numba()), (False, None))}
    assert out[True] == out[False]
    assert out[True][0] == pytest.approx(brute_diameter(A), rel=1e-15, abs=0)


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
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from pcbfopt.pcbf.chebyshev import chebyshev_center\n"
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
