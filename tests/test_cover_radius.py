"""The tight radius in one branch and bound (pcbf.cover_radius; tight's search "cover").

- closed form: a value whose level set is a ball B(w, ρ0) (the cells' bound is its exact least
  value over each box, the point test exact): the radius found is ≤ ρ* = ρ0 − ‖w‖ − e (it is
  certified), within the tolerance of it, and the refuted upper end is ≥ ρ*; the whole range
  and nothing at all are found as such; a point test that says "undecided" instead leaves the
  radius within the undecided gap, never counted as refuted; a deadline already passed gives
  no radius and says it was cut;
- tight_ball against the observer without jitter (both schemes, n = 2, 3): b♯(y) − Δ_r(y) ≥
  level at dense points of B(c, ρ + e), each value computed from scratch (barrier_sharp and
  Lemma 2's pointwise Δ_r), and the cover's and the bisection's brackets agree (each certified
  radius below the other's refuted end);
- against the robust observer (jitter): at dense points of the ball b♯(y) ≥ level and, where
  the resampling triggers, the jittered bound at y itself (pcbf.jitter_point) ≥ level.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_paired import pointwise
from test_tight import _near_trigger_case, ball_points, e_of, scenario

import pcbfopt as po
from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import effective_sample_size, update
from pcbfopt.pcbf.cover_radius import cover_radius
from pcbfopt.pcbf.jitter_point import resampling_bound_at
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.tight import TightSearch, tight_ball


# --------------------------------------------------------------------------- closed form
def _ball_level_set(c, w, rho0, slope, level, undecided=False):
    """f(y) = level + slope (ρ0 − ‖y − c − w‖): ≥ level exactly on B(c + w, ρ0). The cell
    value is f's least value over the box (at its corner farthest from w: exact for a box)."""
    n = c.shape[0]
    corners = np.array(list(itertools.product((0, 1), repeat=n)), dtype=bool)

    def values(lo, hi):
        pts = np.where(corners[None, :, :], hi[:, None, :], lo[:, None, :])  # (K, 2ⁿ, n)
        far = np.linalg.norm(pts - w[None, None, :], axis=2).max(axis=1)
        # the farthest point of a box from w is a corner, unless w is inside (then too)
        return {"value": level + slope * (rho0 - far)}

    def f(P):
        return level + slope * (rho0 - np.linalg.norm(np.atleast_2d(P) - c - w, axis=1))

    def point(p):
        if f(p)[0] >= level:
            return "above"
        return "undecided" if undecided else "below"

    def sharp(P):
        return np.full(np.atleast_2d(P).shape[0], np.inf) if undecided else f(P)

    return values, point, sharp


@pytest.mark.parametrize("n", [2])  # (n = 3 needs ~10⁶ cells at this resolution)
def test_a_coarse_tolerance_still_finds_a_small_radius_with_tol_zero(n):
    """The level set reaches just past B(c, e) (ρ* = 0.3 tol): with a coarse ``tol`` alone the
    cells straddling ‖y − c‖ = e stop undecided (no radius), with the finer ``tol_zero`` near
    B(c, e) the search splits on and certifies a radius in [0, ρ*]."""
    c = np.zeros(n)
    e, rho_max, level, tol = 0.2, 0.8, 2.0, 1e-2
    star = 0.3 * tol
    values, point, sharp = _ball_level_set(c, np.zeros(n), e + star, 5.0, level)
    kw = dict(centre=c, rho_max=rho_max, e=e, level=level, tol=tol, gap_undecided=0.05,
              max_cells=200_000)
    coarse = cover_radius(values, point, sharp, **kw)
    fine = cover_radius(values, point, sharp, tol_zero=1e-3 * (e + rho_max), **kw)
    assert coarse.radius is None  # stopped short of e: undecided there, refuted just past
    assert fine.radius is not None and 0.0 <= fine.radius <= star
    assert fine.upper <= star + tol  # refuted just past it


@settings(max_examples=40, derandomize=True, deadline=None)
@given(n=st.sampled_from([2, 3]), wx=st.floats(-0.3, 0.3), wy=st.floats(-0.3, 0.3),
       rho0=st.floats(0.35, 1.2), e=st.floats(0.05, 0.3), slope=st.floats(0.5, 20.0))
def test_radius_of_a_ball_shaped_level_set(n, wx, wy, rho0, e, slope):
    c = np.array([0.3, -0.2, 0.1][:n])
    w = np.array([wx, wy, 0.5 * wx][:n])
    rho_max, level, tol = 0.8, 2.0, (1e-3 if n == 2 else 1e-2)
    values, point, sharp = _ball_level_set(c, w, rho0, slope, level)
    budget = 40_000
    rc = cover_radius(values, point, sharp, centre=c, rho_max=rho_max, e=e, level=level,
                      tol=tol, gap_undecided=0.05, max_cells=budget)
    star = rho0 - float(np.linalg.norm(w)) - e  # B(c, ρ + e) ⊆ B(c + w, ρ0) iff ρ ≤ star
    assert not rc.cut
    if star >= rho_max:  # the whole range qualifies (to the tolerance: the boxes' corners
        # outside B(c, rho_max + e) count in this value, not in the real cells')
        assert rc.radius is not None and rc.radius >= rho_max - tol * 1.01
        assert rc.upper == rho_max
        return
    if star < 0:
        assert rc.radius is None or rc.radius <= 1e-9
        return
    assert rc.radius is not None
    assert rc.radius <= star + 1e-9  # certified
    assert rc.upper >= star - 1e-9  # a refuted radius really fails
    if rc.cells + 2**n <= budget:  # found to the tolerance (a level set nearly concentric
        # with c needs its whole sphere resolved: in 3-D the budget can run out first, and
        # then the radius stops short, left undecided there)
        assert rc.radius >= star - tol * 1.01
        if rc.unresolved is None:
            assert rc.upper - rc.radius <= tol * 1.01
    else:
        assert rc.unresolved is not None


def test_nothing_qualifies_and_the_refutation_says_so():
    c = np.zeros(2)
    values, point, sharp = _ball_level_set(c, np.array([0.5, 0.0]), 0.3, 4.0, 1.0)
    rc = cover_radius(values, point, sharp, centre=c, rho_max=0.5, e=0.1, level=1.0, tol=1e-3,
                      gap_undecided=0.05, max_cells=100_000)
    assert rc.radius is None and rc.refuted_at_zero and rc.witness is not None
    assert float(sharp(rc.witness)[0]) < 1.0


def test_an_undecided_end_is_not_refuted():
    """A point test that cannot refute (its bound is not exact) leaves the radii past the level
    set undecided: the radius stays certified, within the undecided gap of the truth, and the
    upper end stays rho_max."""
    c = np.zeros(2)
    w, rho0, e, gap = np.array([0.1, -0.05]), 0.6, 0.15, 0.02
    values, point, sharp = _ball_level_set(c, w, rho0, 3.0, 0.0, undecided=True)
    rc = cover_radius(values, point, sharp, centre=c, rho_max=0.8, e=e, level=0.0, tol=1e-4,
                      gap_undecided=gap, max_cells=200_000)
    star = rho0 - float(np.linalg.norm(w)) - e
    assert rc.radius is not None and rc.radius <= star + 1e-9
    assert rc.upper == 0.8 and rc.witness is None
    assert rc.unresolved is not None and rc.radius >= star - gap * 1.01


def test_a_passed_deadline_cuts_before_any_radius():
    c = np.zeros(2)
    values, point, sharp = _ball_level_set(c, np.zeros(2), 0.5, 3.0, 0.0)
    rc = cover_radius(values, point, sharp, centre=c, rho_max=0.8, e=0.1, level=0.0, tol=1e-4,
                      gap_undecided=0.02, max_cells=10_000, deadline=0.0)
    assert rc.cut and rc.radius is None and rc.cells == 1


def test_method_is_checked():
    with pytest.raises(ParameterError, match="method"):
        TightSearch(method="newton")
    with pytest.raises(ParameterError, match="method"):
        TightSearch(method="cover", delta_r="y0")
    assert TightSearch(delta_r="y0").method is None  # bisection there


# --------------------------------------------------------------------------- tight_ball
@settings(max_examples=10, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([2, 3]),
       resampling=st.sampled_from(["paper", "systematic"]), fresh=st.sampled_from([0.0, 0.1]),
       q=st.sampled_from([0.3, 0.7]))
def test_cover_radius_is_certified_and_agrees_with_the_bisection(seed, n, resampling, fresh,
                                                                  q):
    rng = np.random.default_rng(seed)
    sc = scenario(n, N=40, resampling=resampling, fresh=fresh)
    z, pred = _near_trigger_case(rng, sc, 40, 0.1, 1.0)
    c = 0.03 * rng.standard_normal(n)
    e = e_of(sc, n)
    rho_max = 0.3
    P = ball_points(rng, c, rho_max + e, n, k=400)
    v, _ = pointwise(z, pred, sc, P, "sound", "sound")
    b_c = float(barrier_sharp(z, pred, c[None, :], sc)[0])
    level = float(v.min()) + q * (b_c - float(v.min()))
    out = {m: tight_ball(z, pred, sc, centre=c, level=level, rho_max=rho_max,
                         search=TightSearch(cert_tol=1e-2, method=m))
           for m in ("cover", "bisection")}
    cov, bis = out["cover"], out["bisection"]
    for tb in (cov, bis):
        if tb.radius is not None:
            other = bis if tb is cov else cov
            assert tb.radius <= other.bracket[1] + 1e-12  # below what the other refutes
    if cov.radius is None:
        return
    assert cov.paired is not None and cov.paired.value >= level
    assert cov.lower_bound - cov.Delta_r >= level - 1e-12
    Q = ball_points(rng, c, cov.radius + e, n, k=300)
    vq, _ = pointwise(z, pred, sc, Q, "sound", "sound")
    assert float(vq.min()) >= level - 1e-9
    # the certificate the cover's cells give the ball: L below b♯ at every dense point, the
    # upper value b♯ itself at a point of the ball
    cert = cov.certificate
    assert cert is not None and cert.radius == pytest.approx(cov.radius + e)
    bs_q = barrier_sharp(z, pred, Q, sc)
    assert cert.lower_bound <= float(bs_q.min()) + 1e-9
    assert np.linalg.norm(cert.y_min - c) <= cert.radius * (1 + 1e-12)
    assert cert.upper_bound == pytest.approx(
        float(barrier_sharp(z, pred, cert.y_min[None, :], sc)[0]), rel=1e-9, abs=1e-12)
    if cov.witness is not None and cov.inconclusive == 0:
        (w,), _ = pointwise(z, pred, sc, cov.witness[0][None, :], "sound", "sound")
        assert w < level


@pytest.mark.parametrize("t", [2.0, 3.0, 3.5])
def test_cover_radius_against_the_robust_observer(t):
    """The privacy agent's steps against the robust observer (N = 200): the ball the cover
    certifies keeps b♯ ≥ level at dense points and, where the resampling triggers, the
    jittered bound at the point itself ≥ level (every cell's bound is at most it)."""
    from pcbfopt.experiments.builtin import builtin_step
    from pcbfopt.program.builder import step_data

    sc = po.Scenario.from_dict({"observer": {"N": 200, "N0": 100, "resampling": "systematic",
                                             "jitter": 0.1}, "privacy": {"objective": "privacy"}})
    z, pred, x, t_, _ = builtin_step(sc, t=t)
    d = step_data(z, pred, sc, x, t_, privacy="tight")
    tb = d.tight
    assert tb is not None and tb.radius is not None  # the default search is the cover's
    assert tb.lower_bound >= tb.level and tb.resampling is not None
    assert not tb.resampling.can_trigger or tb.resampling.value >= tb.level
    rng = np.random.default_rng(int(t))
    Q = ball_points(rng, tb.centre, tb.radius + tb.e, 2, k=300)
    assert float(barrier_sharp(z, pred, Q, sc).min()) >= tb.level - 1e-9
    checked = 0
    for y in Q[::3]:
        zs = update(z, pred, y, sc)
        if effective_sample_size(zs) <= sc.observer.N0:
            checked += 1
            assert resampling_bound_at(z, zs.w, sc, sc.privacy.delta2).value >= tb.level - 1e-9
    assert checked > 0  # the ball holds triggering points: the jittered bound was needed
