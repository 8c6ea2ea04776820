"""pcbf.drop_ball.paired_bound (b♯ and Lemma 2's drop paired per cell) and tight_ball's default
``delta_r="cells"``, against independent pointwise computations.

- valid: P ≤ b♯(y) − Δ_r(y) at dense points y of the ball (barrier_sharp and Lemma 2's
  pointwise Delta_r, both computed from scratch), n = 2, 3, both schemes, fresh particles,
  every kind and mode; upper ≥ P and upper is a value at a point of the ball;
- tight: on a small ball around a triggering y, P is within 0.1 nats of b♯(y) − Δ_r(y); on
  a ball of the 2-D cases above the worst cases apart (min b♯ − max Δ_r, by dense sampling);
- tight_ball: the radius "cells" returns keeps b♯(y) − Δ_r(y) ≥ level at dense points of
  B(c, ρ + e); it is never below the radius of "ball" (by more than the tolerance).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_tight import _near_trigger_case, ball_points, e_of, few_points, scenario

from pcbfopt._compiled import kernels
from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.drop_ball import delta_r_over_ball, paired_bound
from pcbfopt.pcbf.lemma2 import Delta_r
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.tight import TightSearch, tight_ball


def pointwise(z, pred, sc, P, kind, mode):
    """b♯(y) − Δ_r(y) at the rows of P, one Lemma 2 per point."""
    b = barrier_sharp(z, pred, P, sc, kind=kind)
    d = np.array([Delta_r(z, pred, sc, p, mode=mode, bound=kind).value for p in P])
    return b - d, d


@settings(max_examples=20, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    resampling=st.sampled_from(["paper", "systematic"]),
    fresh=st.sampled_from([0.0, 0.1]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    mode=st.sampled_from(["sound", "paper"]),
    wscale=st.sampled_from([0.3, 1.0, 3.0]),
)
def test_paired_bound_below_every_point(seed, n, resampling, fresh, kind, mode, wscale):
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, wscale)
    c, R = 0.03 * rng.standard_normal(n), 0.15
    pb = paired_bound(z, pred, sc, c, R, kind=kind, mode=mode, max_cells=400)
    assert pb.value is not None and pb.value <= pb.upper
    assert np.linalg.norm(pb.y_upper - c) <= R * (1 + 1e-9)
    u, _ = pointwise(z, pred, sc, pb.y_upper[None, :], kind, mode)
    assert u[0] == pytest.approx(pb.upper, abs=1e-9)
    v, d = pointwise(z, pred, sc, few_points(rng, c, R, n), kind, mode)
    assert float(v.min()) >= pb.value - 1e-9, (float(v.min()), pb.value)
    if not pb.can_trigger:
        assert np.all(d == 0.0)


@pytest.mark.parametrize("seed, n, resampling, fresh", [
    (0, 2, "systematic", 0.1), (1, 3, "systematic", 0.1), (2, 2, "paper", 0.0),
    (3, 3, "paper", 0.0),
])
def test_paired_bound_is_tight_at_a_point(seed, n, resampling, fresh):
    """A small ball around a triggering y: P is b♯(y) − Δ_r(y) to 0.1 nats (the count boxes'
    one copy is what is left; the paper scheme with fresh particles has no floors — valid, not
    tight — as for delta_r_over_ball)."""
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c = 0.03 * rng.standard_normal(n)
    (v0,), (d0,) = pointwise(z, pred, sc, c[None, :], "sound", "sound")
    assert d0 > 0  # the case triggers at c
    small = paired_bound(z, pred, sc, c, 1e-6)
    assert v0 - 0.1 <= small.value <= v0 + 1e-9


@pytest.mark.parametrize("seed, resampling", [(0, "systematic"), (2, "paper"), (4, "paper")])
def test_paired_bound_beats_the_worst_cases_apart(seed, resampling):
    """The ball of radius 0.15 (n = 2): P is above min b♯ − max Δ_r estimated by dense
    sampling (an upper value of the first, a lower value of the second), so above every valid
    bound of the worst cases apart."""
    rng = np.random.default_rng(seed)
    n = 2
    sc = scenario(n, N=40, resampling=resampling, fresh=0.1)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c, R = 0.03 * rng.standard_normal(n), 0.15
    pb = paired_bound(z, pred, sc, c, R, max_cells=4000)
    P = ball_points(rng, c, R, n, k=600)
    v, d = pointwise(z, pred, sc, P, "sound", "sound")
    apart = float(barrier_sharp(z, pred, P, sc).min()) - float(d.max())
    assert pb.value > apart, (pb.value, apart)
    assert pb.value <= float(v.min()) + 1e-9


def test_paired_bound_refuses_what_it_cannot_bound():
    rng = np.random.default_rng(4)
    sc = scenario(2, N=40, resampling="systematic", jitter=0.1)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 3.0)
    pb = paired_bound(z, pred, sc, np.zeros(2), 0.15)
    assert pb.value is None and pb.can_trigger and "jitter" in pb.reason
    with pytest.raises(ParameterError, match="radius"):
        paired_bound(z, pred, sc, np.zeros(2), -1.0)
    with pytest.raises(ParameterError, match="delta_r"):
        tight_ball(z, pred, sc, centre=np.zeros(2), level=0.0, rho_max=0.1,
                   search=TightSearch(delta_r="pairs"))


@pytest.mark.parametrize("seed, n, resampling", [(0, 2, "paper"), (2, 2, "systematic"),
                                                 (2, 2, "paper")])
def test_tight_cells_radius_valid_and_never_below_ball(seed, n, resampling):
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=0.1)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c = 0.03 * rng.standard_normal(n)
    level = float(barrier_sharp(z, pred, c[None, :], sc)[0]) - 1.0
    e = e_of(sc, n)
    De = delta_r_over_ball(z, pred, sc, c, e).value
    out = {}
    for dr in ("ball", "cells"):
        out[dr] = tight_ball(z, pred, sc, centre=c, level=level, rho_max=0.3,
                             search=TightSearch(delta_r=dr))
    tc, tb = out["cells"], out["ball"]
    assert De > 0  # the worst case over B(c, e) triggers: the drop matters
    assert tc.radius is not None and tc.paired is not None and not tc.conditional_on_y0
    v, _ = pointwise(z, pred, sc, ball_points(rng, c, tc.radius + e, n, k=600), "sound",
                     "sound")
    assert float(v.min()) >= level - 1e-9
    assert tc.lower_bound - tc.Delta_r >= level - 1e-12
    assert tc.to_dict()["paired"]["value"] >= level
    if tb.radius is not None:
        assert tc.radius >= tb.radius - tc.tol * (1 + 1e-12)
    if tc.witness is not None and tc.inconclusive == 0:  # refuted by one point: b♯ − Δ_r < level
        (w,), _ = pointwise(z, pred, sc, tc.witness[0][None, :], "sound", "sound")
        assert w < level


@pytest.mark.parametrize("seed, n, resampling", [(0, 2, "systematic"), (1, 3, "paper")])
def test_paired_bound_from_a_larger_cover_stays_valid(seed, n, resampling):
    """A search started from the cells of a larger ball (what tight's bisection does) keeps
    P ≤ b♯(y) − Δ_r(y) at dense points of the smaller ball, spends only its own cells, and a
    cover of another centre or a smaller radius is refused."""
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=0.1)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c = 0.03 * rng.standard_normal(n)
    big = paired_bound(z, pred, sc, c, 0.3, max_cells=3000)
    assert big.cover is not None and big.cover.lo.shape[0] == big.cover.value.shape[0]
    small = paired_bound(z, pred, sc, c, 0.15, max_cells=500, cover=big.cover)
    v, _ = pointwise(z, pred, sc, ball_points(rng, c, 0.15, n, k=600), "sound", "sound")
    assert float(v.min()) >= small.value - 1e-9
    assert small.cells <= 500 and small.value >= big.value - 1e-9
    assert np.linalg.norm(small.y_upper - c) <= 0.15 * (1 + 1e-9)
    with pytest.raises(ParameterError, match="cover"):
        paired_bound(z, pred, sc, c, 0.4, cover=big.cover)
    with pytest.raises(ParameterError, match="cover"):
        paired_bound(z, pred, sc, c + 0.01, 0.1, cover=big.cover)


@pytest.mark.skipif(kernels("cells") is None, reason="numba is missing or switched off")
@settings(max_examples=60, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.sampled_from([2, 3]),
    resampling=st.sampled_from(["systematic", "paper"]),
    mode=st.sampled_from(["sound", "paper"]),
    fresh=st.sampled_from([0.0, 0.1]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    wscale=st.sampled_from([0.3, 1.0, 3.0]),
    width=st.sampled_from([0.02, 0.3, 3.0]),
)
def test_compiled_drop_pass_agrees_with_numpy(seed, n, resampling, mode, fresh, kind, wscale,
                                              width):
    """Both schemes' cell bound of Δ_r (the paper scheme in both modes: Hoeffding's ε and the
    paper's constant one): the compiled pass and its numpy reference on the same random cells
    (narrow ones, and wide ones where the weight brackets underflow and the upper factor
    overflows), the same trigger verdicts and values to 1e-9."""
    from pcbfopt.pcbf.certify import _WeightCloud
    from pcbfopt.pcbf.drop_ball import _DropPass, _terms_of

    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, wscale)
    c, R = 0.03 * rng.standard_normal(n), 0.15 * width / 0.3
    wc = _WeightCloud(z, pred, sc, c)
    spec = _terms_of(mode, resampling, kind)
    lo = rng.uniform(-R, R, (60, n))
    hi = lo + rng.uniform(0.01, 1.0, (60, n)) * width
    v0, c0 = _DropPass(wc, sc, spec, 0.009, None)(lo, hi, R)
    v1, c1 = _DropPass(wc, sc, spec, 0.009, kernels("cells"))(lo, hi, R)
    np.testing.assert_array_equal(c1, c0)
    np.testing.assert_array_equal(np.isfinite(v1), np.isfinite(v0))
    f = np.isfinite(v0)
    np.testing.assert_allclose(v1[f], v0[f], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("resampling", ["systematic", "paper"])
def test_paired_search_is_the_same_through_either_pass(monkeypatch, resampling):
    """One paired search with the compiled drop pass and once with the numpy reference
    (``_compiled.FORCED``): the same bound, the same cells."""
    from pcbfopt import _compiled

    if kernels("cells") is None:
        pytest.skip("numba is missing or switched off")
    rng = np.random.default_rng(5)
    sc = scenario(2, N=40, resampling=resampling, fresh=0.1)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    out = []
    for forced in (True, False):
        monkeypatch.setitem(_compiled.FORCED, "cells", forced)
        pb = paired_bound(z, pred, sc, np.zeros(2), 0.15, max_cells=400)
        out.append((pb.value, pb.cells, pb.can_trigger))
    assert out[0][1:] == out[1][1:] and out[0][0] == pytest.approx(out[1][0], abs=1e-9)
    assert out[0][2]  # the case does trigger: the drop pass ran on cells that count


def test_kernel_sums_by_one_product_agree_with_logsumexp():
    """drop_ball._lse_kernels (one exponential, one matrix product) against scipy's logsumexp,
    with rows whose kernel sums underflow (the exact fallback) and rows that do not."""
    from scipy.special import logsumexp

    from pcbfopt.pcbf.drop_ball import _lse_kernels

    rng = np.random.default_rng(0)
    A = 30.0 * rng.standard_normal((50, 200))
    LK = -rng.exponential(5.0, (4, 200))
    LK[2, :100] = -900.0  # kernel 2 negligible on half the particles …
    A[:10, 100:] = -2000.0  # … and on ten rows the other half carries no weight: underflow
    lse, out = _lse_kernels(A, LK)
    np.testing.assert_allclose(lse, logsumexp(A, axis=1), rtol=1e-12, atol=1e-9)
    ref = np.stack([logsumexp(A + LK[ch][None, :], axis=1) for ch in range(4)], axis=1)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 3])
def test_wide_cells_raise_no_floating_point_warning(seed):
    """Balls far wider than the cloud (every weight's lower bracket underflows on the first
    cells; the second-order curvature overflows): the bounds stay valid numbers and nothing
    reaches the caller's stderr (a user saw "overflow encountered in divide" from tight)."""
    import warnings

    from pcbfopt.pcbf.jitter_ball import resampling_bound

    rng = np.random.default_rng(seed)
    sc = scenario(2, N=40, resampling="paper", fresh=0.0)
    z, pred = _near_trigger_case(rng, sc, 40, 1.0, 3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for R in (3.0, 10.0):
            d = delta_r_over_ball(z, pred, sc, np.zeros(2), R, max_cells=200)
            p = paired_bound(z, pred, sc, np.zeros(2), R, max_cells=200)
            j = resampling_bound(z, pred, scenario(2, N=40, resampling="paper", jitter=0.1),
                                 (np.zeros(2), R), 0.01, max_cells=200)
            assert np.isfinite(d.value) and np.isfinite(p.value) and not np.isnan(j.value)
