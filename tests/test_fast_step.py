"""The per-step fast path (pcbfopt.program.fast_path.StepQP) against the normal path.

The reference is the normal path on the same backend — ``solve_data(d, backend)`` (builder,
polytope conversion, backend module, KKT check on) — and, for the polytope, clarabel's exact
cone solution: the polytope is inscribed, so its optimum is ball-feasible, no better than the
ball's, and within the polytope gap of it. The fast path's own residual/optimal rule is checked
against ``Solution.from_backend`` on the normal path's polytope program.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _backend_helpers import extras
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcbfopt.errors import ParameterError, ProgramError, SolverError
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict
from pcbfopt.pcbf.step import Certificates, certificates
from pcbfopt.program.builder import program_from_data, step_data
from pcbfopt.program.fast_path import StepQP
from pcbfopt.program.polytope import inscribed_gap
from pcbfopt.program.solution import Solution, Status
from pcbfopt.program.solve import solve_data, solve_step
from pcbfopt.scenario import Scenario
from pcbfopt.solvers import available

pytestmark = pytest.mark.skipif("daqp" not in available(), reason="daqp not installed")

HYP = settings(max_examples=40, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow])


def make_scenario(n: int, dt: float = 0.1, facets: int = 32) -> Scenario:
    return Scenario.from_dict({"domain": {"n": n}, "agent": {"dt": dt},
                               "observer": {"N": 30, "N0": 1, "obs_std": 0.5},
                               "solver": {"facets": facets}})


_SC: dict[tuple, Scenario] = {}


def scenario(n: int, dt: float = 0.1, facets: int = 32) -> Scenario:
    key = (n, dt, facets)
    if key not in _SC:
        _SC[key] = make_scenario(n, dt, facets)
    return _SC[key]


def make_step(seed: int, sc: Scenario):
    """A random belief near the reference, the agent near x_q(t_{k+1}) (as test_step)."""
    rng = np.random.default_rng(seed)
    n, N = sc.n, sc.observer.N
    t = float(rng.uniform(0.0, 8.0))
    xq = sc.reference(t + sc.dt)
    x = xq + rng.normal(0.0, 0.08, n)
    center = xq + rng.normal(0.0, 0.3, n)
    xs, rs, ts = sc.domain.sample(rng, N)
    xhat = center + 0.3 * rng.standard_normal((N, n))
    P = np.broadcast_to(sc.observer.P0, (N, n, n)).copy()
    z = Belief(xs, rs, ts, xhat, P, rng.normal(0.0, 1.0, N))
    return z, predict(z, sc), x, t, rng


def beta_for_radius(c: Certificates, s: float) -> float:
    """β with ρ_priv(β) = s (method.md §5.7), written out from the certificate scalars."""
    u = s + c.e
    G = c.L * u if c.mode == "paper" else c.k * u + 0.5 * c.dM * u * u
    return c.Delta_r + c.c_B * (c.psi + G)


def random_data(seed: int, n: int, privacy: str, objective: str, box: float | None,
                f_priv: float, f_env: float, mode: str = "sound"):
    """StepData of a random step: privacy radius f_priv·D_q (through β), envelope f_env·D_q."""
    sc = scenario(n)
    z, pred, x, t, rng = make_step(seed, sc)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    Dq = max(float(c.D_q), 1e-3)
    opts = dict(privacy=privacy, objective=objective, u_max=box, mode=mode,
                rho_next=sc.dbar * sc.dt + f_env * Dq)
    if privacy == "certified" and c.Delta_r is not None:
        opts.update(budget="beta", beta=beta_for_radius(c, f_priv * Dq))
    u_nom = (np.asarray(c.envelope_center) - x) / sc.dt + rng.normal(0.0, 2.0, n)
    d = step_data(z, pred, sc, x, t, u_nom=u_nom, certs=None if privacy != "certified" else c,
                  **opts)
    return sc, z, pred, x, t, d


def assert_same(a: Solution, b: Solution, tol: float = 1e-7) -> None:
    assert a.status is b.status, (a, b)
    assert a.backend == b.backend
    if b.u is None:
        assert a.u is None and a.x is None
        return
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=tol * (1 + np.abs(b.u).max()))
    assert a.mu == b.mu
    assert math.isclose(a.objective, b.objective, rel_tol=1e-9, abs_tol=tol)
    assert a.primal_residual <= 1e-6 * (1 + np.abs(b.u).max()) or a.status is not Status.optimal


STEP = dict(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
            privacy=st.sampled_from(["certified", "linearised"]),
            objective=st.sampled_from(["track", "privacy"]),
            box=st.sampled_from([None, 3.0, 40.0]),
            f_priv=st.floats(0.05, 1.5), f_env=st.floats(0.05, 1.5))


# --------------------------------------------------------------------------- daqp vs normal path
@HYP
@given(**STEP)
def test_daqp_fast_path_equals_normal_path(seed, n, privacy, objective, box, f_priv, f_env):
    sc, z, pred, x, t, d = random_data(seed, n, privacy, objective, box, f_priv, f_env)
    ref = solve_data(d, "daqp", facets=sc.solver.facets)  # verified (KKT) normal path
    fast = StepQP(sc, "daqp").solve(d)  # verify off (the default for daqp)
    assert_same(fast, ref)
    checked = StepQP(sc, "daqp", verify=True).solve(d)
    assert_same(checked, ref)
    assert checked.backend_status == ref.backend_status
    if ref.u is not None:
        assert fast.facets == ref.facets
        for k in ("ineq", "lb", "ub"):
            np.testing.assert_allclose(fast.y[k], ref.y[k], atol=1e-8)
    # solve_step with the StepQP as solver: the same
    via = solve_step(z, pred, sc, x, t, u_nom=d.u_nom, solver=StepQP(sc, "daqp"),
                     certs=d.certs, options=dict(privacy=privacy, objective=objective,
                                                 u_max=box, mode=d.mode,
                                                 rho_next=d.rho_next, budget=d.budget_kind,
                                                 beta=d.beta))
    assert_same(via, ref)


def test_one_kept_workspace_over_mixed_outcomes():
    """One StepQP (one kept DAQP workspace per structure) over a sequence of optimal and
    infeasible steps: each answer equals a fresh normal solve; both outcomes occur."""
    seen = set()
    qp = StepQP(scenario(2), "daqp")
    for seed in range(40):
        for fp, fe in ((0.6, 0.6), (0.1, 0.1), (1.2, 0.05)):
            *_, d = random_data(seed, 2, "certified", "track", None, fp, fe)
            sol = qp.solve(d)
            assert_same(sol, solve_data(d, "daqp"))
            seen.add((sol.status.value, sol.empty is not None))
    assert ("optimal", False) in seen
    assert ("infeasible", False) in seen  # disjoint balls: DAQP's own verdict


# --------------------------------------------------------------------------- the residual rule
@HYP
@given(seed=st.integers(0, 10_000), n=st.sampled_from([2, 3]),
       box=st.sampled_from([None, 3.0]), shift=st.sampled_from([0.0, 1e-9, 1e-5, 0.3, math.inf]),
       status=st.sampled_from([Status.optimal, Status.inaccurate, Status.max_iter,
                               Status.infeasible, Status.error]))
def test_fast_solution_rules_equal_from_backend(seed, n, box, shift, status):
    """The fast path's Solution is from_backend's on the normal polytope program: a DAQP answer
    replaced by a perturbed one (x shifted, the status given) through a stub model gives the
    same fields as from_backend on the normal path's polytope program with that answer."""
    sc, *_, d = random_data(seed, n, "certified", "track", box, 0.8, 0.8)
    if d.empty_reason() is not None:
        return
    prog = program_from_data(d).to_polytope(sc.solver.facets)
    ref0 = solve_data(d, "daqp", facets=sc.solver.facets)
    if ref0.x is None:
        return
    rng = np.random.default_rng(seed)
    x = np.array(ref0.x) + shift * rng.standard_normal(n) if shift != math.inf else np.full(
        n, np.inf)
    lam = np.concatenate((ref0.y["ub"] - ref0.y["lb"], ref0.y["ineq"]))
    qp = StepQP(sc, "daqp")
    flag = {Status.optimal: 1, Status.inaccurate: 1, Status.max_iter: -4,
            Status.infeasible: -1, Status.error: -2}[status]
    qp.solve(d)  # the kept model for this structure, then its answer replaced

    class Stub:
        def update(self, **kw):
            pass

        def solve(self):
            return x.copy(), 0.0, flag, {"iterations": 3, "lam": lam.copy()}

    for key in qp._models:
        qp._models[key] = Stub()
    b = qp.solve(d)
    raw = Status.optimal if flag == 1 else qp._status_map[flag]
    a = Solution.from_backend(prog, "daqp", raw, x.copy(), backend_status=qp._text[flag],
                              y={"eq": np.zeros(0), "ineq": ref0.y["ineq"], "lb": ref0.y["lb"],
                                 "ub": ref0.y["ub"], "soc": []})
    assert a.status is b.status or raw in (Status.infeasible, Status.error)
    if a.x is None:
        assert b.x is None and b.u is None and math.isnan(b.primal_residual)
    else:
        assert a.backend_status == b.backend_status
        # (the fast path's h is formed by its own kernel: equal to rounding)
        for f in ("primal_residual", "dual_residual", "duality_gap", "objective"):
            assert getattr(b, f) == pytest.approx(getattr(a, f), rel=1e-9, abs=1e-12), f
        np.testing.assert_array_equal(a.u, b.u)
        assert a.duals_recovered == b.duals_recovered if a.status in (
            Status.optimal, Status.inaccurate) and raw is Status.optimal else True


# --------------------------------------------------------------------------- empty constraints
def test_empty_constraints_short_circuit_like_solve_data():
    sc, z, pred, x, t, d = random_data(3, 2, "certified", "track", None, 0.5, 0.5)
    cases = [
        dataclasses.replace(d, rho_priv=None),
        dataclasses.replace(d, rho_priv=-0.01),
        dataclasses.replace(d, env_r=-1e-3),
        dataclasses.replace(d, Delta_r=None),
        dataclasses.replace(random_data(3, 2, "linearised", "track", None, 0.5, 0.5)[-1],
                            Delta_r=None),
    ]
    for backend in ("daqp", "clarabel"):
        if backend not in available():
            continue
        qp = StepQP(sc, backend)
        for c in cases:
            ref = solve_data(c, backend)
            sol = qp.solve(c)
            assert sol.status is Status.infeasible and sol.u is None and sol.x is None
            assert sol.backend_status == ref.backend_status
            assert extras(sol) == extras(ref)


def test_non_finite_data_raises_like_the_builder():
    sc, *_, d = random_data(5, 2, "certified", "track", None, 0.6, 0.6)
    bad = dataclasses.replace(d, u_nom=np.array([np.nan, 0.0]))
    with pytest.raises(ProgramError):
        program_from_data(bad)
    with pytest.raises(ProgramError):
        StepQP(sc, "daqp").solve(bad)


def test_no_privacy_ball_when_rho_priv_is_infinite():
    sc, *_, d = random_data(6, 2, "certified", "track", None, 0.6, 0.6)
    d = dataclasses.replace(d, rho_priv=math.inf)
    assert_same(StepQP(sc, "daqp").solve(d), solve_data(d, "daqp"))


# --------------------------------------------------------------------------- clarabel
@pytest.mark.skipif("clarabel" not in available(), reason="clarabel not installed")
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(**STEP)
def test_clarabel_fast_path_and_polytope_gap(seed, n, privacy, objective, box, f_priv, f_env):
    sc, z, pred, x, t, d = random_data(seed, n, privacy, objective, box, f_priv, f_env)
    cone = solve_data(d, "clarabel")
    qp = StepQP(sc, "clarabel")
    for _ in range(2):  # the second solve goes through update(q=, b=) on the kept solver
        assert_same(qp.solve(d), cone, tol=1e-7)
    poly = StepQP(sc, "daqp").solve(d)
    if poly.status is Status.optimal:
        # inscribed: the polytope optimum is feasible for the cones, and no better
        assert cone.status is Status.optimal
        prog = program_from_data(d)
        assert prog.residual(poly.x) <= 1e-6 * prog.rhs_scale()
        assert poly.objective >= cone.objective - 1e-7 * (1 + abs(cone.objective))
        radii = [c.d for c in prog.cones]
        tol = 2.0 * max(radii) * math.sqrt(2.0 * inscribed_gap(n, sc.solver.facets))
        assert np.abs(poly.u - cone.u).max() <= tol
    if cone.status is Status.infeasible:
        assert poly.status is Status.infeasible


@pytest.mark.skipif("clarabel" not in available(), reason="clarabel not installed")
def test_clarabel_kept_solver_follows_changing_steps():
    """One StepQP over a sequence of different steps: each equals a fresh normal solve."""
    sc = scenario(3)
    qp = StepQP(sc, "clarabel")
    for seed in range(12):
        *_, d = random_data(seed, 3, "certified", ["track", "privacy"][seed % 2],
                            [None, 3.0][seed % 3 == 0], 0.7, 0.7)
        assert_same(qp.solve(d), solve_data(d, "clarabel"))


def test_other_backends_take_the_normal_path():
    other = [b for b in ("piqp", "qpsolvers:quadprog") if b in available()]
    for backend in other:
        sc, *_, d = random_data(8, 2, "certified", "track", 3.0, 0.7, 0.7)
        assert_same(StepQP(sc, backend).solve(d), solve_data(d, backend))
        assert StepQP(sc, backend).native is False


def test_interpolation_family_takes_the_normal_path():
    sc = scenario(2)
    z, pred, x, t, _ = make_step(11, sc)
    d = step_data(z, pred, sc, x, t, family="interpolation", privacy="certified")
    assert_same(StepQP(sc, "daqp").solve(d), solve_data(d, "daqp"))


# --------------------------------------------------------------------------- structure sharing
def test_matrices_not_shared_between_shapes():
    """Δt, n and facets each give their own matrices; a step of another shape is refused."""
    seeds = range(6)
    for (n, dt, facets) in ((2, 0.1, 32), (2, 0.05, 32), (2, 0.1, 8), (3, 0.1, 32),
                            (3, 0.1, 12)):
        sc = scenario(n, dt, facets)
        qp = StepQP(sc, "daqp")
        assert qp.facets == facets
        for seed in seeds:
            z, pred, x, t, rng = make_step(seed, sc)
            c = certificates(z, pred, sc, x=x, t=t)
            d = step_data(z, pred, sc, x, t, certs=c, privacy="certified", budget="beta",
                          beta=beta_for_radius(c, 0.8 * max(c.D_q, 1e-3)),
                          rho_next=sc.dbar * sc.dt + 0.8 * max(c.D_q, 1e-3))
            assert_same(qp.solve(d), solve_data(d, "daqp", facets=facets))
    a, b = StepQP(scenario(2, 0.1), "daqp"), StepQP(scenario(2, 0.05), "daqp")
    *_, d = random_data(1, 2, "certified", "track", None, 0.7, 0.7)
    with pytest.raises(ParameterError, match="dt"):
        b.solve(d)
    with pytest.raises(ParameterError, match="n=3"):
        StepQP(scenario(3), "daqp").solve(d)
    assert a.solve(d).status is solve_data(d, "daqp").status
    # facets: 8 and 32 are different programs, each matching its own normal path
    s8, s32 = StepQP(scenario(2), "daqp", facets=8), StepQP(scenario(2), "daqp")
    r8, r32 = s8.solve(d), s32.solve(d)
    assert_same(r8, solve_data(d, "daqp", facets=8))
    assert_same(r32, solve_data(d, "daqp", facets=32))
    assert r8.facets != r32.facets


# --------------------------------------------------------------------------- bad input
def test_bad_input_raises_parameter_error():
    sc = scenario(2)
    with pytest.raises(ParameterError, match="sc"):
        StepQP("not a scenario")
    with pytest.raises(ParameterError, match="verify"):
        StepQP(sc, "daqp", verify="yes")
    with pytest.raises(ParameterError, match="x0"):
        StepQP(sc, "daqp", x0=[0.0, 0.0])
    with pytest.raises(ParameterError, match="data"):
        StepQP(sc, "daqp").solve({"u": 1})
    with pytest.raises(SolverError):
        StepQP(sc, "daqp", not_a_setting=1)
    with pytest.raises(ParameterError, match="facets"):
        StepQP(sc, "daqp", facets=2)
    z, pred, x, t, _ = make_step(0, sc)
    with pytest.raises(ParameterError, match="solver"):
        solve_step(z, pred, sc, x, t, solver=StepQP(sc, "daqp"), options={"privacy": "sampled"},
                   rng=np.random.default_rng(0))


@HYP
@given(**STEP)
def test_daqp_numba_step_equals_numpy_step(seed, n, privacy, objective, box, f_priv, f_env):
    """The fast path's numba right-hand sides give the Solution of its numpy form (the
    Solution itself is from_backend's in both)."""
    import pcbfopt.program.fast_path as fs

    if fs._step_kernel() is None:
        pytest.skip("numba not installed: the numpy form is the only one")
    sc, z, pred, x, t, d = random_data(seed, n, privacy, objective, box, f_priv, f_env)
    got = StepQP(sc, "daqp").solve(d)
    from pcbfopt import _compiled

    saved = dict(_compiled.FORCED)
    try:
        _compiled.FORCED["step"] = False
        want = StepQP(sc, "daqp").solve(d)
    finally:
        _compiled.FORCED.clear()
        _compiled.FORCED.update(saved)
    assert got.status is want.status and got.backend_status == want.backend_status
    # the right-hand sides may differ in the last bit, and with them an infeasibility
    # certificate's multipliers (a phase-1 solve): compare the certificate by what it proves
    fg, fw = got.farkas, want.farkas
    assert extras(got, skip=("farkas",)) == extras(want, skip=("farkas",))
    assert (fg is None) == (fw is None)
    if fw is not None:
        assert fg.verified and fw.verified and fg.source == fw.source
    if want.x is None:
        assert got.x is None and got.y is None
        return
    np.testing.assert_allclose(got.x, want.x, rtol=0, atol=1e-12 * (1 + np.abs(want.x).max()))
    # (a residual at rounding level, e.g. 2.5e-14 against 3.6e-14 where the last bits differ)
    assert got.primal_residual == pytest.approx(want.primal_residual, rel=1e-9, abs=1e-13)
    assert got.objective == pytest.approx(want.objective, rel=1e-12, abs=1e-12)
    for k in ("ineq", "lb", "ub"):
        np.testing.assert_allclose(got.y[k], want.y[k], rtol=0, atol=1e-12)
    assert not got.x.flags.writeable and got.u is got.x


@pytest.mark.parametrize("family", ["free", "interpolation"])
def test_builder_u_and_mu_entries_equal_the_names(family):
    """program_from_data records the Solution's u slice and mu index; they are the ones the
    names give (Program.u_index, Program.mu_index), on the program and its polytope."""
    from pcbfopt.program.cone import Program

    for n in (2, 3):
        sc, z, pred, x, t, _ = random_data(3, n, "certified", "track", 3.0, 0.8, 0.8)
        d = step_data(z, pred, sc, x, t, family=family, privacy="certified")
        prog = program_from_data(d)
        for p in (prog, prog.to_polytope(sc.solver.facets)):
            fresh = Program(p.P, p.q, A=p.A, b=p.b, G=p.G, h=p.h, lb=p.lb, ub=p.ub,
                            cones=p.cones, names=p.names)
            idx = np.arange(p.nv)
            np.testing.assert_array_equal(idx[p._u_take], fresh.u_index)
            assert p._mu_index == fresh.mu_index
