"""Program (cone form) and Solution rules: shapes, finiteness, residuals, polytope, files."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcbfopt.errors import ProgramError
from pcbfopt.program.cone import SOC, Program
from pcbfopt.program.solution import Solution, Status, kkt_residual


def _prog(**kw):
    base = dict(P=np.eye(2), q=np.array([-2.0, 0.0]))
    base.update(kw)
    return Program(**base)


# --------------------------------------------------------------------------- shapes
@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(P=np.eye(3)), ["q", "(2,)", "(3,)"]),
        (dict(q=np.zeros(3)), ["q", "(3,)", "(2,)"]),
        (dict(P=np.ones((2, 3))), ["P", "(2, 3)", "square"]),
        (dict(A=np.ones((1, 3)), b=np.ones(1)), ["A", "(1, 3)"]),
        (dict(A=np.ones((2, 2)), b=np.ones(3)), ["b", "(3,)", "(2,)"]),
        (dict(G=np.ones((2, 2))), ["h", "missing"]),
        (dict(G=np.ones((2, 2)), h=np.ones(1)), ["h", "(1,)"]),
        (dict(lb=np.zeros(3)), ["lb", "(3,)"]),
        (dict(names=("u0",)), ["names"]),
        (dict(names=("u0", "u0")), ["distinct"]),
        (dict(cones=[SOC.ball(np.eye(3), np.zeros(3), 1.0)]), ["cones[0].F", "(3, 3)"]),
        (dict(cones=["ball"]), ["cones[0]", "SOC"]),
        (dict(P=np.array([[1.0, 2.0], [0.0, 1.0]])), ["symmetric"]),
        (dict(P=np.array([[1.0, 0.0], [0.0, -1.0]])), ["semidefinite", "-1"]),
    ],
)
def test_shape_errors_name_the_array(kw, words):
    with pytest.raises(ProgramError) as e:
        _prog(**kw)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(q=np.array([np.nan, 0.0])), "q"),
        (dict(P=np.array([[np.inf, 0], [0, 1.0]])), "P"),
        (dict(G=np.ones((1, 2)), h=np.array([np.inf])), "h"),
        (dict(A=np.ones((1, 2)), b=np.array([np.nan])), "b"),
        (dict(lb=np.array([np.nan, 0.0])), "lb"),
        (dict(lb=np.array([np.inf, 0.0])), "lb"),
        (dict(ub=np.array([-np.inf, 0.0])), "ub"),
    ],
)
def test_non_finite_rejected(kw, name):
    with pytest.raises(ProgramError) as e:
        _prog(**kw)
    assert name in str(e.value)


def test_non_finite_cone_rejected():
    with pytest.raises(ProgramError, match="center"):
        SOC.ball(np.eye(2), [np.nan, 0.0], 1.0)
    with pytest.raises(ProgramError, match="SOC.g"):
        SOC(np.eye(2), [np.nan, 0.0], None, 1.0)
    with pytest.raises(ProgramError, match="SOC.d"):
        SOC.ball(np.eye(2), [0.0, 0.0], np.inf)
    with pytest.raises(ProgramError, match="center"):
        SOC.ball(np.eye(2), [0.0, 0.0, 0.0], 1.0)


def test_infinite_bounds_allowed_and_read_only():
    p = _prog(lb=[-np.inf, 0.0], ub=[np.inf, 1.0])
    assert p.nv == 2 and not p.has_cones
    with pytest.raises(ValueError):
        p.q[0] = 1.0


def test_from_qp_accepts_sparse_and_qpsolvers_order():
    sp = pytest.importorskip("scipy.sparse")
    P = sp.csc_matrix(np.diag([2.0, 1.0, 0.0]))
    p = Program.from_qp(P, np.ones(3), G=np.ones((1, 3)), h=[1.0], A=[[1.0, 0, 0]], b=[0.5],
                        lb=[-1, -1, -1], ub=[1, 1, 1])
    assert (p.n_eq, p.n_in) == (1, 1)
    np.testing.assert_array_equal(p.P, np.diag([2.0, 1.0, 0.0]))


def test_from_qp_large():
    """A 300-variable QP with 50 inequalities: from_qp keeps the arrays as given, and the
    program it makes is the QP — clarabel's solution satisfies the QP's own KKT conditions
    (recomputed here from P, q, G, h with the duals), and an active-set backend agrees."""
    from _backend_helpers import kkt_residuals

    from pcbfopt.solvers import available, solve

    rng = np.random.default_rng(0)
    M = rng.standard_normal((300, 300))
    P, q = M @ M.T + 1e-2 * np.eye(300), rng.standard_normal(300)
    G, h = rng.standard_normal((50, 300)), np.ones(50)
    p = Program.from_qp(P, q, G=G, h=h)
    assert p.nv == 300 and (p.n_eq, p.n_in) == (0, 50) and not p.has_cones
    np.testing.assert_array_equal(p.P, P)
    np.testing.assert_array_equal(p.q, q)
    np.testing.assert_array_equal(p.G, G)
    np.testing.assert_array_equal(p.h, h)
    assert np.all(np.isinf(p.lb)) and np.all(np.isinf(p.ub))
    sol = solve(p, "clarabel")
    assert sol.status is Status.optimal
    x, lam = sol.x, sol.y["ineq"]
    scale = 1 + np.abs(q).max() + np.abs(lam).max() * np.abs(G).max()
    assert np.abs(P @ x + q + G.T @ lam).max() <= 1e-6 * scale  # stationarity
    assert (G @ x - h).max() <= 1e-7 and lam.min() >= -1e-9  # primal, dual feasibility
    assert np.abs(lam * (h - G @ x)).max() <= 1e-6 * scale  # complementarity
    assert 0 < int(np.sum(lam > 1e-6)) < 50  # some, not all, constraints active
    assert max(kkt_residuals(p, x, sol.y).values()) <= 1e-6 * scale
    assert sol.objective == pytest.approx(0.5 * x @ P @ x + q @ x, rel=1e-9)
    if "daqp" in available():
        ref = solve(p, "daqp")
        assert ref.status is Status.optimal
        np.testing.assert_allclose(ref.x, x, atol=1e-5 * (1 + np.abs(x).max()))


# --------------------------------------------------------------------------- helpers
def test_ball_constraint_index_and_matrix():
    s = Program.ball_constraint([0, 2], [1.0, 2.0], 0.5, nv=3)
    np.testing.assert_array_equal(s.F, [[1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_array_equal(s.g, [-1.0, -2.0])
    assert s.is_ball and s.d == 0.5
    s2 = Program.ball_constraint(0.1 * np.eye(2), [1.0, 2.0], 0.5)
    np.testing.assert_allclose(s2.F, 0.1 * np.eye(2))
    with pytest.raises(ProgramError, match="nv is required"):
        Program.ball_constraint([0, 1], [0, 0], 1.0)
    with pytest.raises(ProgramError, match="indices"):
        Program.ball_constraint([0, 3], [0, 0], 1.0, nv=3)


def test_residual_and_rhs_scale_by_hand():
    cone = SOC(np.eye(2), np.array([0.0, -3.0]), np.array([0.0, 1.0]), 0.5)  # ‖(x0, x1−3)‖ ≤ x1+.5
    p = Program(
        np.eye(2), np.zeros(2), A=[[1.0, 1.0]], b=[1.0], G=[[1.0, 0.0]], h=[0.25],
        lb=[-np.inf, -2.0], ub=[4.0, np.inf], cones=[cone],
    )
    x = np.array([0.5, 1.0])
    # eq: |1.5 − 1| = 0.5; ineq: 0.5 − 0.25 = 0.25; bounds fine; cone: √(0.25+4) − 1.5
    expected = max(0.5, 0.25, np.sqrt(4.25) - 1.5)
    assert p.residual(x) == pytest.approx(expected)
    assert p.residual([np.nan, 0.0]) == np.inf
    # 1 + max(|b|, |h|, finite bounds 4 and 2, d = 0.5, ‖g‖ = 3)
    assert p.rhs_scale() == pytest.approx(5.0)
    assert p.objective(x) == pytest.approx(0.5 * 1.25)


def test_names_u_and_mu():
    p = Program(np.eye(3), np.zeros(3), names=("u0", "u1", "mu"))
    np.testing.assert_array_equal(p.u_index, [0, 1])
    assert p.mu_index == 2
    q = Program(np.eye(2), np.zeros(2))
    np.testing.assert_array_equal(q.u_index, [0, 1])
    assert q.mu_index is None


# --------------------------------------------------------------------------- polytope
def test_to_polytope_replaces_balls():
    c = np.array([0.5, -0.25])
    p = _prog(cones=[SOC.ball(2 * np.eye(2), c, 1.0), SOC.ball(np.eye(2)[:1], [0.2], 0.3)],
              G=[[1.0, 1.0]], h=[3.0])
    poly = p.to_polytope(16)
    assert not poly.has_cones
    assert poly.polytope_facets == 16 + 2
    assert poly.n_in == 1 + 18
    assert p.to_polytope(16) is poly  # cached
    rng = np.random.default_rng(1)
    for x in rng.uniform(-2, 2, size=(500, 2)):
        if poly.residual(x) == 0.0:
            assert p.residual(x) <= 1e-12
    # the 1-D ball is an exact interval |x0 − 0.2| ≤ 0.3
    np.testing.assert_allclose(poly.G[-2:], [[1.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_allclose(poly.h[-2:], [0.5, 0.1])


def test_to_polytope_rejects_true_cones_and_high_dimension():
    cone = SOC(np.eye(2), np.zeros(2), np.array([1.0, 0.0]), 1.0)
    with pytest.raises(ProgramError, match="c ≠ 0"):
        _prog(cones=[cone]).to_polytope()
    big = Program(np.eye(4), np.zeros(4), cones=[SOC.ball(np.eye(4), np.zeros(4), 1.0)])
    with pytest.raises(ProgramError, match="dimension 4"):
        big.to_polytope()


def test_to_qpsolvers_problem():
    pytest.importorskip("qpsolvers")
    p = _prog(cones=[SOC.ball(np.eye(2), [0, 0], 1.0)], lb=[-5, -np.inf])
    prob = p.to_qpsolvers(facets=8)
    assert prob.G.shape == (8, 2) and prob.A is None
    np.testing.assert_array_equal(prob.lb, [-5, -np.inf])


# --------------------------------------------------------------------------- files
def test_save_load_round_trip(tmp_path):
    p = Program(
        np.diag([1.0, 2.0, 0.0]), np.array([1.0, -1.0, 0.0]), A=[[1.0, 0, 1]], b=[0.3],
        G=[[0, 1.0, 1]], h=[2.0], lb=[-np.inf, -1, 0], ub=[1, np.inf, 2],
        cones=[SOC(np.eye(3)[:2], [0.1, 0.2], [0, 0, 1.0], 0.4)], names=("u0", "u1", "mu"),
    )
    f = tmp_path / "prog.npz"
    p.save(f)
    r = Program.load(f)
    for k in ("P", "q", "A", "b", "G", "h", "lb", "ub"):
        np.testing.assert_array_equal(getattr(r, k), getattr(p, k))
    assert r.names == p.names and len(r.cones) == 1
    np.testing.assert_array_equal(r.cones[0].c, [0, 0, 1.0])
    assert r.cones[0].d == 0.4


def test_load_bad_files(tmp_path):
    with pytest.raises(ProgramError, match="no such file"):
        Program.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ProgramError, match="junk.npz"):
        Program.load(junk)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(2))
    with pytest.raises(ProgramError, match="missing"):
        Program.load(other)
    p = _prog()
    good = tmp_path / "good.npz"
    p.save(good)
    data = dict(np.load(good))
    data["q"] = np.array([np.nan, 1.0])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(ProgramError) as e:
        Program.load(bad)
    assert "bad.npz" in str(e.value) and "q" in str(e.value)


# --------------------------------------------------------------------------- Solution rules
def test_solution_optimal_needs_small_residual():
    p = _prog(cones=[SOC.ball(np.eye(2), [0, 0], 1.0)])
    ok = Solution.from_backend(p, "t", Status.optimal, [1.0, 0.0])
    assert ok.status is Status.optimal and ok.primal_residual == 0.0
    # violation 1e-5 > 1e-6 · rhs_scale (= 2e-6): a solver-optimal point becomes inaccurate
    bad = Solution.from_backend(p, "t", Status.optimal, [1.0 + 1e-5, 0.0])
    assert bad.status is Status.inaccurate
    assert bad.primal_residual == pytest.approx(1e-5)
    # 1.5e-6 ≤ 1e-6 · rhs_scale passes the primal check; with q = (−1.5, 0) (multiplier
    # 0.5) the objective moves by 0.75e-6 only, within the gap tolerance too (solution.GAP_TOL)
    p = _prog(q=np.array([-1.5, 0.0]), cones=[SOC.ball(np.eye(2), [0, 0], 1.0)])
    edge = Solution.from_backend(p, "t", Status.optimal, [1.0 + 1.5e-6, 0.0])
    assert edge.status is Status.optimal and edge.duals_recovered
    assert edge.primal_residual == pytest.approx(1.5e-6)


def test_solution_infeasible_drops_garbage():
    p = _prog()
    s = Solution.from_backend(p, "osqp", Status.infeasible, [2.1e9, 2.1e9],
                              y={"eq": np.zeros(0)})
    assert s.x is None and s.u is None and s.mu is None and s.y is None
    nan = Solution.from_backend(p, "t", Status.optimal, [np.nan, 0.0])
    assert nan.status is Status.error and nan.x is None


def test_solution_u_mu_from_names():
    p = Program(np.eye(3), np.zeros(3), names=("u0", "u1", "mu"))
    s = Solution.from_backend(p, "t", Status.optimal, [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(s.u, [1.0, 2.0])
    assert s.mu == 0.5 and s.objective == pytest.approx(0.5 * 5.25)
    # a str enum; (1, 2, 0.5) does not minimise ½‖x‖² (stationarity fails): not optimal
    assert s.status == "inaccurate" and "dual residual" in s.verdict
    assert Solution.from_backend(p, "t", Status.optimal, np.zeros(3)).status == "optimal"


# --------------------------------------------------------------------------- fast checks
def _loop_residual(p, x):
    """Independent primal residual: one constraint at a time, plain Python."""
    worst = 0.0
    for i in range(p.n_eq):
        worst = max(worst, abs(sum(p.A[i, j] * x[j] for j in range(p.nv)) - p.b[i]))
    for i in range(p.n_in):
        worst = max(worst, sum(p.G[i, j] * x[j] for j in range(p.nv)) - p.h[i])
    for j in range(p.nv):
        worst = max(worst, p.lb[j] - x[j], x[j] - p.ub[j])
    for c in p.cones:
        v = [sum(c.F[i, j] * x[j] for j in range(p.nv)) + c.g[i] for i in range(c.k)]
        t = sum(c.c[j] * x[j] for j in range(p.nv)) + c.d
        worst = max(worst, math.sqrt(sum(a * a for a in v)) - t)
    return worst


def _random_program(rng, nv, shared=None):
    P = rng.normal(size=(nv, nv))
    P = P @ P.T
    G = rng.normal(size=(int(rng.integers(0, 4)), nv))
    A = rng.normal(size=(int(rng.integers(0, 2)), nv))
    lb = np.where(rng.random(nv) < 0.5, -np.inf, -rng.random(nv))
    ub = np.where(rng.random(nv) < 0.5, np.inf, rng.random(nv))
    cones = []
    for _ in range(int(rng.integers(0, 3))):
        k = int(rng.integers(1, 4))
        F = rng.normal(size=(k, nv)) if shared is None else shared[:k]
        cones.append(SOC(F, rng.normal(size=k), rng.normal(size=nv), 2.0))
    return Program(P, rng.normal(size=nv), A=A, b=rng.normal(size=A.shape[0]), G=G,
                   h=rng.normal(size=G.shape[0]), lb=lb, ub=ub, cones=tuple(cones))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), nv=st.integers(1, 4))
def test_fast_residual_and_kkt_equal_loops(seed, nv):
    """Both engines of Program._check (numba kernels when installed, numpy) against loops."""
    from pcbfopt import _compiled

    saved = dict(_compiled.FORCED)
    engines = [False] + ([True] if _compiled.kernels("kkt") is not None else [])
    try:
        for compiled in engines:
            _compiled.FORCED["kkt"] = compiled
            _check_against_loops(seed, nv)
    finally:
        _compiled.FORCED.clear()
        _compiled.FORCED.update(saved)


def _check_against_loops(seed, nv):
    from _backend_helpers import dual_scale, kkt_residuals

    rng = np.random.default_rng(seed)
    p = _random_program(rng, nv)
    x = rng.normal(size=nv)
    assert p.residual(x) == pytest.approx(max(_loop_residual(p, x), 0.0), rel=1e-9, abs=1e-12)
    fin_l, fin_u = np.isfinite(p.lb), np.isfinite(p.ub)
    y = {"eq": rng.normal(size=p.n_eq), "ineq": rng.random(p.n_in),
         "lb": np.where(fin_l, rng.random(nv), 0.0), "ub": np.where(fin_u, rng.random(nv), 0.0),
         "soc": [np.r_[2.0 + c.k, rng.normal(size=c.k)] for c in p.cones]}
    parts = kkt_residuals(p, x, y)
    ref = max(parts.values()) / dual_scale(p, y)
    assert kkt_residual(p, x, y) == pytest.approx(ref, rel=1e-9, abs=1e-14)  # one pass
    xr = x.copy()
    xr.flags.writeable = False
    p.residual(xr)  # a Solution's x: its primal part is cached, the KKT part follows alone
    assert kkt_residual(p, xr, y) == pytest.approx(ref, rel=1e-9, abs=1e-14)
    # a stray multiplier on an infinite bound is a violation; malformed duals give nan
    if not fin_l.all():
        bad = dict(y, lb=np.where(fin_l, y["lb"], 1.0))
        assert kkt_residual(p, x, bad) > 0.5 / dual_scale(p, bad)
    assert math.isnan(kkt_residual(p, x, {k: v for k, v in y.items() if k != "eq"}))
    assert math.isnan(kkt_residual(p, x, dict(y, soc=y["soc"] + [np.ones(3)])))
    assert p.residual(np.r_[x[:-1], np.nan]) == math.inf
    assert p.residual(np.zeros(nv + 1)) == math.inf


def test_shared_structure_cache_keeps_programs_apart():
    """Programs built from the same read-only arrays share cached products, not answers."""
    rng = np.random.default_rng(3)
    S = np.eye(2)
    S.setflags(write=False)
    p1 = Program(np.eye(2), [1.0, 0.0], cones=(SOC.ball(S, [0.0, 0.0], 1.0),))
    p2 = Program(np.eye(2), [0.0, 1.0], cones=(SOC.ball(S, [1.0, 1.0], 0.5),), lb=[0, -np.inf])
    for _ in range(5):
        x = rng.normal(size=2)
        for p in (p1, p2, p1.to_polytope(8), p2.to_polytope(8)):
            assert p.residual(x) == pytest.approx(max(_loop_residual(p, x), 0.0), abs=1e-12)
    from pcbfopt.program.polytope import ball_halfspaces

    for p in (p1, p2):
        G, h = ball_halfspaces(p.cones[0].F, -p.cones[0].g, p.cones[0].d, 8)
        q = p.to_polytope(8)
        assert np.allclose(q.G, G) and np.allclose(q.h, h) and q.polytope_facets == 8
        assert not q.G.flags.writeable and not q.h.flags.writeable


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), nv=st.integers(1, 4))
def test_signed_duals_equal_the_reference_mapping_and_checks(seed, nv):
    """Program._signed_duals (QP backends' multipliers and both checks in one numba call) gives
    the duals of the np.maximum mapping and the residual/KKT residual of the numpy engine."""
    import pcbfopt.program.cone as prog_mod

    if prog_mod._kernels() is None:
        pytest.skip("numba not installed: the backends map the multipliers themselves")
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    lb = np.where(rng.random(nv) < 0.5, -np.inf, -rng.random(nv))
    ub = np.where(rng.random(nv) < 0.5, np.inf, rng.random(nv))
    p = Program(np.diag(rng.random(nv) + 0.1), rng.normal(size=nv), G=rng.normal(size=(m, nv)),
                h=rng.normal(size=m), lb=lb, ub=ub)
    x = rng.normal(size=nv)
    x.setflags(write=False)
    lrow, lbnd = rng.normal(size=m), rng.normal(size=nv)
    if seed % 5 == 0:
        lrow[0] = np.nan  # kept: the KKT check must fail, not see a zero
    y = p._signed_duals(x, lrow, lbnd)
    want = {"ineq": np.maximum(lrow, 0.0), "lb": np.maximum(-lbnd, 0.0),
            "ub": np.maximum(lbnd, 0.0)}
    for key, val in want.items():
        np.testing.assert_array_equal(y[key], val)
    assert y["eq"].shape == (0,) and y["soc"] == []
    got = p._check(x, y)  # the kept values
    from pcbfopt import _compiled

    saved = dict(_compiled.FORCED)
    try:
        _compiled.FORCED["kkt"] = False
        fresh = Program(p.P, p.q, G=p.G, h=p.h, lb=p.lb, ub=p.ub)
        ref = fresh._check(np.array(x), y)
    finally:
        _compiled.FORCED.clear()
        _compiled.FORCED.update(saved)
    assert got[0] == pytest.approx(ref[0], rel=1e-12, abs=1e-14)
    if math.isnan(ref[1]):
        assert math.isnan(got[1])
    else:
        assert got[1] == pytest.approx(ref[1], rel=1e-9, abs=1e-14)
    sol = Solution.from_backend(p, "test", Status.optimal, x, y=y)
    assert sol.primal_residual == got[0]
    assert sol.objective == pytest.approx(float(x @ (0.5 * p.P @ x + p.q)), rel=1e-12)
    # not for a writable x, equalities, or arrays of the wrong size
    assert p._signed_duals(np.array(x), lrow, lbnd) is None
    assert p._signed_duals(x, lrow[:-1], lbnd) is None


def test_solution_to_dict_is_json():
    """Solution.to_dict: every field, JSON-ready (no NaN, arrays as lists), the Farkas
    certificate of an infeasible answer as its own dict."""
    import json

    from pcbfopt.solvers import Solver

    ok = Solver("clarabel").solve(Program(np.eye(2), -np.ones(2), G=[[1.0, 1.0]], h=[1.0],
                                          cones=[SOC.ball(np.eye(2), np.zeros(2), 2.0)]))
    bad = Solver("clarabel").solve(Program(np.eye(2), np.zeros(2), lb=[0.0, 2.0],
                                           ub=[1.0, 1.0]))
    for sol in (ok, bad):
        d = sol.to_dict()
        assert set(d) == set(Solution.__dataclass_fields__)
        json.dumps(d, allow_nan=False)
    assert ok.status is Status.optimal and ok.to_dict()["u"] == pytest.approx(ok.u.tolist())
    assert ok.to_dict()["status"] == "optimal" and ok.to_dict()["y"]["soc"]
    assert bad.to_dict()["farkas"] == bad.farkas.as_dict() and bad.farkas.verified
    assert bad.to_dict()["x"] is None and bad.to_dict()["primal_residual"] is None
