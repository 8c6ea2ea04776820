"""A step under a time budget never returns more than was proven (solve_step(time_budget=)).

- a tiny budget: the stated fallback with its status (track, previous, none), in every mode;
- a budget that cuts the tight search: the radius returned is one whose certificate holds,
  checked here by dense sampling of b♯ over the ball (independent of the branch and bound);
- the time used stays within the budget plus a stated overhead (asserted generously: the
  machine is shared);
- bad budgets and fallbacks are refused before any work; the scenario and the closed loop
  carry the budget and log what it did.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from test_tight import ball_points

import pcbfopt as po
from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.sharp import barrier_sharp
from pcbfopt.pcbf.tight import TightSearch, tight_ball
from pcbfopt.program import StepDeadline
from pcbfopt.program.solution import Outcome, Status
from pcbfopt.program.solve import solve_step

#: What may still run after the deadline (one batch of cells, one Δ_r search, one QP), plus
#: the noise of a machine shared with other jobs: generous on purpose.
OVERHEAD_S = 1.0


@pytest.fixture(scope="module")
def step():
    """The step at t = 3 s of the seeded tracking run of the default scenario (N = 200, the
    systematic observer): a step whose tight program has an input."""
    from pcbfopt.experiments.builtin import builtin_step

    sc = po.Scenario.from_dict({"observer": {"N": 200, "N0": 100, "resampling": "systematic"}})
    z, pred, x, t, _ = builtin_step(sc, t=3.0)
    return sc, z, pred, x, t


@pytest.fixture(scope="module")
def robust_step():
    """The step at t = 3 s of the seeded tracking run against the robust observer (systematic
    resampling, jitter 0.1, N = 200): tight bisects its radius with the jittered resampling
    bound there (about a dozen radii, seconds of work: deadlines fall inside the bound)."""
    from pcbfopt.experiments.builtin import builtin_step

    sc = po.Scenario.from_dict({"observer": {"N": 200, "N0": 100, "resampling": "systematic",
                                             "jitter": 0.1}})
    z, pred, x, t, _ = builtin_step(sc, t=3.0)
    return sc, z, pred, x, t


def _modes_rng(mode):
    return np.random.default_rng(0) if mode == "sampled" else None


@pytest.mark.parametrize("mode", ["linearised", "tight", "sampled"])
def test_tiny_budget_gives_the_fallback(step, mode):
    sc, z, pred, x, t = step
    sol = solve_step(z, pred, sc, x, t, options={"privacy": mode}, rng=_modes_rng(mode),
                     deadline=StepDeadline(seconds=1e-9, fallback="track"))
    assert sol.budget_cut and sol.outcome is Outcome.track
    assert sol.status is Status.max_iter and not sol.ok
    d = po.certificates(z, pred, sc, x, t)
    ut = (np.asarray(d.envelope_center) - x) / sc.dt
    np.testing.assert_allclose(sol.u, ut)
    assert "not certified" in sol.backend_status
    assert sol.time_budget_s == 1e-9 and sol.time_used_s > 0

    none = solve_step(z, pred, sc, x, t, options={"privacy": mode}, rng=_modes_rng(mode),
                      deadline=StepDeadline(seconds=1e-9, fallback="none"))
    assert none.outcome is Outcome.none and none.u is None and none.status is Status.max_iter


def test_previous_fallback_only_when_certified_and_feasible(step):
    sc, z, pred, x, t = step
    full = solve_step(z, pred, sc, x, t, options={"privacy": "tight"})
    assert full.outcome is Outcome.complete and not full.budget_cut
    assert full.ok and full.u is not None
    prev = solve_step(z, pred, sc, x, t, options={"privacy": "tight"},
                      deadline=StepDeadline(seconds=1e-9, previous=full))
    assert prev.outcome is Outcome.previous and prev.status is Status.max_iter
    np.testing.assert_array_equal(prev.u, full.u)
    # a fallback is not certified: it is never passed on as a previous step's input
    again = solve_step(z, pred, sc, x, t, options={"privacy": "tight"},
                       deadline=StepDeadline(seconds=1e-9, previous=prev))
    assert again.outcome is Outcome.track
    # an input outside this step's envelope is not reused
    far = dataclasses.replace(full, u=full.u + 100.0)
    moved = solve_step(z, pred, sc, x, t, options={"privacy": "tight"},
                       deadline=StepDeadline(seconds=1e-9, previous=far))
    assert moved.outcome is Outcome.track


def _dense_ok(z, pred, sc, tb, rng) -> None:
    """b♯ ≥ level + Δ_r at dense points of B(c, radius + e): the certificate holds."""
    P = ball_points(rng, tb.centre, tb.radius + tb.e, sc.n, k=6000)
    v = barrier_sharp(z, pred, P, sc, kind=tb.certificate.kind)
    assert float(v.min()) >= tb.level + tb.Delta_r - 1e-9, (float(v.min()), tb.level, tb.Delta_r)
    assert tb.lower_bound >= tb.level + tb.Delta_r - 1e-12


@pytest.mark.parametrize("method", ["cover", "bisection"])
def test_cut_search_returns_a_proven_radius(step, method):
    """Deadlines at fractions of the full search's time: every cut answer's radius holds (the
    bisection: a deadline between the radii it asks; the cover: inside its one search)."""
    from pcbfopt.program.builder import step_data

    sc, z, pred, x, t = step
    rng = np.random.default_rng(11)
    d = step_data(z, pred, sc, x, t, privacy="tight")
    assert d.tight is not None and d.tight.radius is not None
    c = d.tight_centre()
    rho_max = float(np.linalg.norm(c - d.xq)) + max(d.env_r, 0.0)
    # a level whose radius is interior, and a fine bisection: many radii asked, so that
    # deadlines fall between them
    P = ball_points(rng, c, rho_max + d.tight.e, sc.n)
    m_hi = float(barrier_sharp(z, pred, P, sc, kind=d.bound).min())
    b_c = float(barrier_sharp(z, pred, c, sc, kind=d.bound))
    for q in (0.2, 0.4, 0.1, 0.6, 0.05):
        kw = dict(centre=c, level=m_hi + q * (b_c - m_hi), rho_max=rho_max, certs=d.certs,
                  search=TightSearch(tol=1e-7, method=method))
        t0 = time.perf_counter()
        full = tight_ball(z, pred, sc, **kw)
        T = time.perf_counter() - t0
        if full.radius is not None and 0 < full.radius < rho_max:
            break
    assert full.radius is not None and not full.cut
    assert full.evaluations >= (4 if method == "bisection" else 1)
    _dense_ok(z, pred, sc, full, rng)
    cut_with_radius = 0
    for frac in (0.1, 0.25, 0.4, 0.6, 0.8):
        tb = tight_ball(z, pred, sc, **kw, deadline=time.perf_counter() + frac * T)
        if tb.radius is None:
            assert tb.cut and "time budget" in tb.reason
            continue
        _dense_ok(z, pred, sc, tb, rng)
        assert tb.radius <= full.bracket[1] + 1e-12  # never beyond what the full search refutes
        if tb.cut:
            cut_with_radius += 1
            assert tb.radius <= full.radius + full.tol + 1e-12
    assert cut_with_radius >= 1, "no deadline cut the search after radius 0 (too fast?)"


def test_cut_solve_step_is_partial_and_inside_the_proven_ball(step):
    sc, z, pred, x, t = step
    t0 = time.perf_counter()
    full = solve_step(z, pred, sc, x, t, options={"privacy": "tight"})
    T = time.perf_counter() - t0
    rng = np.random.default_rng(5)
    seen = set()
    for frac in (0.3, 0.5, 0.7, 0.9):
        sol = solve_step(z, pred, sc, x, t, options={"privacy": "tight"},
                         deadline=StepDeadline(seconds=frac * T + 1e-4))
        seen.add(sol.outcome)
        tb = sol.tight
        if sol.outcome in (Outcome.partial, Outcome.complete):
            assert sol.ok and tb is not None and tb.radius is not None
            p = x + sc.dt * np.asarray(sol.u)
            assert np.linalg.norm(p - np.asarray(tb.centre)) <= tb.radius * (1 + 1e-6) + 1e-9
            assert sol.budget_cut == (sol.outcome is Outcome.partial) == tb.cut
            P = ball_points(rng, np.asarray(tb.centre), tb.radius + tb.e, sc.n, k=3000)
            v = barrier_sharp(z, pred, P, sc, kind=tb.certificate.kind)
            assert float(v.min()) >= tb.level + tb.Delta_r - 1e-9
        else:
            assert sol.budget_cut and not sol.ok
    assert full.outcome is Outcome.complete


@pytest.mark.parametrize("mode", ["linearised", "tight", "sampled"])
@pytest.mark.parametrize("budget", [0.02, 0.2])
def test_time_used_within_budget_plus_overhead(step, mode, budget):
    sc, z, pred, x, t = step
    solve_step(z, pred, sc, x, t, options={"privacy": mode}, rng=_modes_rng(mode))  # warm
    t0 = time.perf_counter()
    sol = solve_step(z, pred, sc, x, t, options={"privacy": mode}, rng=_modes_rng(mode),
                     deadline=StepDeadline(seconds=budget))
    wall = time.perf_counter() - t0
    assert sol.time_used_s <= wall + 1e-3
    assert sol.time_used_s <= budget + OVERHEAD_S, (sol.time_used_s, sol.outcome)
    if not sol.budget_cut:
        assert sol.outcome is Outcome.complete


def test_sampled_cut_is_never_verified(step):
    sc, z, pred, x, t = step
    sol = solve_step(z, pred, sc, x, t, options={"privacy": "sampled"},
                     rng=np.random.default_rng(1), deadline=StepDeadline(seconds=1e-9))
    assert sol.budget_cut and sol.outcome is Outcome.track
    assert sol.verification is not None and sol.verification.verified is False


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, True, "1"])
def test_bad_budget_is_refused(step, bad):
    sc, z, pred, x, t = step
    with pytest.raises(ParameterError, match="seconds"):
        solve_step(z, pred, sc, x, t, deadline=StepDeadline(seconds=bad))
    with pytest.raises(ParameterError, match="time_budget"):
        po.Scenario.from_dict({"solver": {"time_budget": bad}})


def test_bad_fallback_is_refused(step):
    sc, z, pred, x, t = step
    with pytest.raises(ParameterError, match="fallback"):
        solve_step(z, pred, sc, x, t, deadline=StepDeadline(seconds=1.0, fallback="hope"))
    with pytest.raises(ParameterError, match="budget_fallback"):
        po.Scenario.from_dict({"solver": {"budget_fallback": "hope"}})
    with pytest.raises(ParameterError, match="previous"):
        solve_step(z, pred, sc, x, t, deadline=StepDeadline(seconds=1.0, previous=np.zeros(2)))


def test_scenario_carries_the_budget(step, tmp_path):
    sc = po.Scenario.from_dict({"solver": {"time_budget": 0.05, "budget_fallback": "none"}})
    assert sc.solver.time_budget == 0.05 and sc.solver.budget_fallback == "none"
    (tmp_path / "s.toml").write_text(sc.to_toml())
    back = po.Scenario.from_toml(tmp_path / "s.toml")
    assert back.solver.time_budget == 0.05 and back.solver.budget_fallback == "none"
    assert po.Scenario.default().solver.time_budget is None
    # the scenario's budget applies when solve_step is given none
    _, z, pred, x, t = step
    sc2 = step[0].with_(solver={"time_budget": 1e-9})
    sol = solve_step(z, pred, sc2, x, t)
    assert sol.budget_cut and sol.time_budget_s == 1e-9


def test_simulate_logs_the_budget():
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = po.Scenario.default().with_(observer={"N": 60, "N0": 30})
    res = simulate(sc, SimulationSettings(controller="program", horizon=0.3, exact_kl_every=0,
                                          time_budget=1e-9))
    out = res.log["outcome"][:-1]
    assert list(out) == ["track"] * len(out)
    assert np.all(res.log["budget_cut"][:-1] == 1) and np.all(res.log["fallback"][:-1] == 1)
    assert np.all(np.isfinite(res.log["time_used_s"][:-1]))
    free = simulate(sc, SimulationSettings(controller="program", horizon=0.3, exact_kl_every=0))
    assert np.all(free.log["budget_cut"][:-1] == 0)
    assert set(free.log["outcome"][:-1]) == {"complete"}


def test_warm_runs_each_privacy_mode():
    sc = po.Scenario.from_dict({"observer": {"N": 100, "N0": 50}})
    out = po.warm(sc, ["linearised", "tight"])
    assert set(out) == {"observer", "linearised", "tight", "full_N"}
    with pytest.raises(ParameterError) as e:
        po.warm(sc, ["fast"])
    assert e.value.field == "privacy"
    with pytest.raises(ParameterError) as e:
        po.warm(sc, "tight")  # one mode, not a list of them
    assert e.value.field == "privacy"


def test_jittered_bound_cut_by_its_deadline_stays_below_every_points_bound(robust_step):
    """A deadline stops the jittered bound's branch and bound with a coarser cover, never a
    wrong value: at or below the full search's, and below the pointwise bound at every
    triggering y of the ball (the points' own count boxes, independent of the cells)."""
    from pcbfopt.observer.filter import effective_sample_size
    from pcbfopt.pcbf.jitter_ball import resampling_bound
    from pcbfopt.pcbf.jitter_point import resampling_bound_at

    sc, z, pred, x, t = robust_step
    ball, delta = (x, 0.5), sc.privacy.delta2
    full = resampling_bound(z, pred, sc, ball, delta)
    t0 = time.perf_counter()
    cut = resampling_bound(z, pred, sc, ball, delta, deadline=t0)
    assert time.perf_counter() - t0 < 0.5 * full.seconds + 0.05  # one evaluation, no splits
    assert full.can_trigger and cut.can_trigger and cut.cells < full.cells
    assert cut.value <= full.value
    later = resampling_bound(z, pred, sc, ball, delta, deadline=t0 + 0.3 * full.seconds)
    rng = np.random.default_rng(23)
    P = ball_points(rng, x, 0.5, sc.n, k=200)
    trig = 0
    for y in P:
        zs = po.update(z, pred, y, sc)
        if effective_sample_size(zs.w) <= sc.observer.N0:
            trig += 1
            at = resampling_bound_at(z, zs.w, sc, delta).value
            assert max(cut.value, later.value, full.value) <= at + 1e-9
    assert trig > 0
    with pytest.raises(ParameterError, match="deadline"):
        resampling_bound(z, pred, sc, ball, delta, deadline=math.nan)


@pytest.mark.parametrize("frac", [0.05, 0.3, 0.7])
def test_tight_against_the_robust_observer_keeps_its_deadline(robust_step, frac):
    """Tight with the jittered bound under a budget: within the budget plus the overhead, and
    a partial answer is a radius proven before the cut (b♯ ≥ level over its ball by dense
    sampling, the jittered bound ≥ level where resampling can trigger)."""
    sc, z, pred, x, t = robust_step
    t0 = time.perf_counter()
    full = solve_step(z, pred, sc, x, t, options={"privacy": "tight"})
    T = time.perf_counter() - t0
    assert full.outcome is Outcome.complete and full.tight.resampling_bound == "jitter"
    budget = frac * T
    sol = solve_step(z, pred, sc, x, t, options={"privacy": "tight"},
                     deadline=StepDeadline(seconds=budget))
    assert sol.time_used_s <= budget + OVERHEAD_S, (sol.time_used_s, budget, sol.outcome)
    tb = sol.tight
    if sol.outcome is Outcome.partial:
        assert sol.ok and tb.cut and tb.radius is not None
        assert tb.radius <= full.tight.bracket[1] + 1e-12
        P = ball_points(np.random.default_rng(7), np.asarray(tb.centre), tb.radius + tb.e,
                        sc.n, k=2000)
        v = barrier_sharp(z, pred, P, sc, kind=tb.certificate.kind)
        assert float(v.min()) >= tb.level - 1e-9
        if tb.resampling_bound == "jitter":
            assert tb.resampling.value >= tb.level
    else:
        assert sol.outcome is not Outcome.complete or not sol.budget_cut


def test_round_sizer_fits_a_round_into_half_the_time_left():
    """The cell searches' round size under a deadline: ``cap`` without one, ``first`` before
    any cost is known, then ⌊½ · time left / cost per parent⌋ within [1, cap] — recomputed
    from the clock (a plausible bug: the time left read once, at the start)."""
    from pcbfopt.pcbf.common import RoundSizer

    assert RoundSizer(None).parents() == 64
    now = time.perf_counter()
    s = RoundSizer(now + 1.0, cap=64, first=16)
    assert s.parents() == 16
    s.record(4, 0.04)  # 10 ms a parent: half of ~1 s left is ~50 parents
    assert 40 <= s.parents() <= 50
    s.record(2, 0.2)  # 100 ms a parent: ~5
    assert 3 <= s.parents() <= 5
    s.record(1, 1e-6)  # cheap parents: the cap
    assert s.parents() == 64
    late = RoundSizer(now - 1.0)
    late.record(1, 0.01)
    assert late.parents() == 1  # past the deadline: one parent (the caller stops first)
    s2 = RoundSizer(time.perf_counter() + 0.3)
    s2.record(1, 0.01)
    first = s2.parents()
    time.sleep(0.2)
    assert s2.parents() < first  # the time left shrinks as the clock runs


@pytest.mark.parametrize("search", ["paired", "jitter"])
def test_a_far_deadline_searches_as_without_one(step, robust_step, search):
    """A deadline that never binds leaves the cell searches' answers as they are without one
    (rounds as large once the cost is known): the same value, the same cells (to the first
    round's smaller split)."""
    from pcbfopt.pcbf.drop_ball import paired_bound
    from pcbfopt.pcbf.jitter_ball import resampling_bound

    if search == "paired":  # t = 0: the drop is paired over ~7,700 cells (at t = 3 none trigger)
        from pcbfopt.experiments.builtin import builtin_step

        sc = step[0]
        z, pred, x, t, _ = builtin_step(sc, t=0.0)
    else:
        sc, z, pred, x, t = robust_step
    c = sc.reference(t + sc.dt)
    if search == "paired":
        def run(deadline):
            return paired_bound(z, pred, sc, c, 0.4, deadline=deadline)
    else:
        def run(deadline):
            return resampling_bound(z, pred, sc, (c, 0.4), sc.privacy.delta2,
                                    deadline=deadline)
    a = run(None)
    b = run(time.perf_counter() + 1e6)
    assert a.can_trigger and a.cells > 100  # a search that splits
    assert b.value == pytest.approx(a.value, abs=2e-3 * (1 + abs(a.value)))
    assert b.cells <= 1.5 * a.cells + 64
