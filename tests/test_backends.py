"""Every installed backend on the same programs: closed forms, clarabel, KKT, infeasibility.

Cone-capable backends solve the cone program; the others solve ``program.to_polytope(32)``
and are compared with clarabel on that SAME polytope program (and with the closed form of the
ball program within the polytope's inscribed gap). Backends that are not installed are not
parametrized (the list comes from ``pcbfopt.solvers.available()``); the few documented
limitations are in ``_backend_helpers`` with their reasons.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from _backend_helpers import (
    ALWAYS_MAY_BE_INACCURATE,
    CLARABEL_BASED,
    DEGENERATE_MAX_ITER,
    FEASIBLE_MAY_ERROR,
    INFEASIBLE_AS_ERROR,
    KKT_TOL,
    MAY_BE_INACCURATE,
    MAY_HIT_MAX_ITER,
    SINGULAR_P_ERROR,
    dual_scale,
    extras,
    kkt_residuals,
    polytope_projection_tol,
    project_ball,
    project_halfspace_ball_2d,
    project_two_balls_2d,
    slsqp_reference,
    x_tol,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pcbfopt.solvers as solvers
from pcbfopt.errors import ParameterError, ProgramError, SolverError, SolverNotFound
from pcbfopt.program.cone import SOC, Program
from pcbfopt.program.polytope import inscribed_gap, unit_ball_polytope
from pcbfopt.program.solution import Status

BACKENDS = solvers.available()
FACETS = 32
# Deterministic in CI; PCBFOPT_EXPLORE=<n> runs n random examples per test to hunt for bugs.
_EXPLORE = int(os.environ.get("PCBFOPT_EXPLORE", "0"))
HYP = settings(max_examples=_EXPLORE or 40, deadline=None, derandomize=not _EXPLORE,
               database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def run(program, backend, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return solvers.solve(program, backend, **kw)


def cones(backend):
    return solvers.info(backend).cones


def solved_program(program, backend):
    """The program the backend actually receives."""
    return program if cones(backend) else program.to_polytope(FACETS)


def reference(program, backend):
    """clarabel on the program the backend receives; for a backend that runs clarabel itself
    (CLARABEL_BASED) an independent solution by scipy's SLSQP instead (never clarabel against
    clarabel)."""
    prog = solved_program(program, backend)
    if backend in CLARABEL_BASED:
        return slsqp_reference(prog)
    return run(prog, "clarabel")


def qp_reference_backend(backend):
    """The reference for random QPs: clarabel, or for a clarabel-based backend the first
    installed interior-point / active-set QP backend that is not (SLSQP fails on the degenerate
    QPs there)."""
    if backend not in CLARABEL_BASED:
        return "clarabel"
    for b in ("piqp", "proxsuite", "daqp"):
        if b in BACKENDS:
            return b
    pytest.fail("no QP backend other than clarabel installed to compare clarabel with")


def assert_close(x, ref, backend, scale=1.0):
    tol = x_tol(backend) * scale
    err = float(np.abs(x - ref).max())
    assert err <= tol * (1 + float(np.abs(ref).max())), (
        f"{backend}: ‖x − x_ref‖∞ = {err:.3g} > {tol:.1g}; x = {x}, ref = {ref}")


def assert_optimal(sol, backend, program=None):
    allowed = {Status.optimal}
    if program is not None and backend in MAY_BE_INACCURATE and _has_point_ball(program):
        allowed.add(Status.inaccurate)
    if backend in ALWAYS_MAY_BE_INACCURATE:
        allowed.add(Status.inaccurate)
    assert sol.status in allowed, f"{backend}: {sol.status} ({sol.backend_status})"
    assert sol.x is not None
    if sol.status is Status.optimal and program is not None:
        assert sol.primal_residual <= 1e-6 * solved_program(program, backend).rhs_scale()


def _has_point_ball(program):
    return any(c.is_ball and c.d == 0.0 for c in program.cones)


def kkt_ok(program_solved, sol, backend):
    if sol.y is None or sol.status is not Status.optimal:
        return
    res = kkt_residuals(program_solved, sol.x, sol.y)
    tol = KKT_TOL.get(backend, 1e-6) * dual_scale(program_solved, sol.y)
    for k, v in res.items():
        assert v <= tol, f"{backend}: KKT {k} residual {v:.3g} > {tol:.3g} ({res})"


def ball(c, r, n=None):
    c = np.asarray(c, float)
    return SOC.ball(np.eye(c.size), c, r)


def proj_program(z, balls=(), G=None, h=None, lb=None, ub=None):
    z = np.asarray(z, float)
    n = z.size
    return Program(np.eye(n), -z, G=G, h=h, lb=lb, ub=ub,
                   cones=[ball(c, r) for c, r in balls],
                   names=tuple(f"u{i}" for i in range(n)))


# =========================================================================== registry
def test_available_lists_installed_without_importing_native_libraries():
    code = (
        "import sys, pcbfopt.solvers as s; names = s.available(); "
        "bad = [m for m in ('clarabel', 'osqp', 'proxsuite', 'piqp', 'daqp', 'casadi', "
        "'qpsolvers', 'quadprog') if m in sys.modules]; print(names); assert not bad, bad"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "clarabel" in BACKENDS


def test_known_and_info():
    assert set(BACKENDS) <= set(solvers.known())
    i = solvers.info("clarabel")
    assert i.installed and i.cones and i.version and i.name == "clarabel"
    for b in BACKENDS:
        inf = solvers.info(b)
        assert inf.installed and inf.version


def test_unknown_backend_names_choices():
    with pytest.raises(SolverNotFound) as e:
        solvers.solve(proj_program([1.0, 0.0]), "gurobi-ish")
    msg = str(e.value)
    assert "gurobi-ish" in msg and "clarabel" in msg and "osqp" in msg


def test_not_installed_backend_gives_pip_line():
    missing = [n for n in solvers.known() if n not in BACKENDS]
    if not missing:
        pytest.skip("every known backend is installed")
    with pytest.raises(SolverNotFound) as e:
        solvers.solve(proj_program([1.0, 0.0]), missing[0])
    assert 'pip install "pcbfopt[' in str(e.value)


@pytest.mark.parametrize("backend", BACKENDS)
def test_unknown_setting_names_backend_and_accepted(backend):
    with pytest.raises(SolverError) as e:
        solvers.solve(proj_program([1.0, 0.0]), backend, not_a_setting_xyz=1)
    msg = str(e.value)
    assert backend in msg and "not_a_setting_xyz" in msg and "accepted" in msg


def test_bad_facets_and_program_type():
    with pytest.raises(ParameterError, match="facets"):
        solvers.solve(proj_program([1.0, 0.0]), "clarabel", facets=2)
    with pytest.raises(ParameterError, match="program"):
        solvers.solve("not a program", "clarabel")


def test_backend_exception_becomes_error(monkeypatch):
    from pcbfopt.solvers import clarabel_

    def boom(program, settings):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(clarabel_, "solve", boom)
    sol = solvers.solve(proj_program([1.0, 0.0]), "clarabel")
    assert sol.status is Status.error and "kaboom" in sol.backend_status and sol.x is None


def test_true_cone_on_qp_backend_is_program_error():
    qp_only = [b for b in BACKENDS if not cones(b)]
    if not qp_only:
        pytest.skip("no QP-only backend installed")
    p = Program(np.eye(2), np.zeros(2), cones=[SOC(np.eye(2), np.zeros(2), [1.0, 0.0], 1.0)])
    with pytest.raises(ProgramError, match="c ≠ 0"):
        solvers.solve(p, qp_only[0])


def test_lb_above_ub_is_infeasible_for_all():
    p = Program(np.eye(2), np.zeros(2), lb=[1.0, 0.0], ub=[0.0, 1.0])
    for b in BACKENDS:
        s = run(p, b)
        assert s.status is Status.infeasible and s.x is None


# =========================================================================== references
Z_CASES = [([3.0, 1.0], [0.5, 0.0], 1.5), ([0.2, 0.1], [0.0, 0.0], 1.0),
           ([-4.0, 2.0, 1.0], [0.0, 1.0, -1.0], 2.0), ([0.3, 0.3, 0.3], [0, 0, 0], 1.0)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("z,c,r", Z_CASES)
def test_projection_onto_one_ball(backend, z, c, r):
    z, c = np.array(z), np.array(c)
    p = proj_program(z, [(c, r)])
    sol = run(p, backend)
    assert_optimal(sol, backend, p)
    exact = project_ball(z, c, r)
    if cones(backend):
        assert_close(sol.x, exact, backend)
    else:
        ref = reference(p, backend)
        assert_close(sol.x, ref.x, backend)
        delta = r * inscribed_gap(z.size, FACETS)
        tol = polytope_projection_tol(np.linalg.norm(z - exact), delta) + 1e-6
        assert np.linalg.norm(sol.x - exact) <= tol
        assert p.residual(sol.x) <= 1e-6 * p.rhs_scale()  # inscribed: ball-feasible
    kkt_ok(solved_program(p, backend), sol, backend)


TWO_BALLS = [
    # z, c1, r1, c2, r2 — lens corner; projection onto one ball lands in the other; inside
    ([0.0, 3.0], [-1.0, 0.0], 1.5, [1.0, 0.0], 1.5),
    ([3.0, 0.2], [0.0, 0.0], 2.0, [1.0, 0.0], 2.0),
    ([0.1, 0.0], [0.0, 0.0], 1.0, [0.5, 0.0], 1.0),
    ([-2.0, -2.0], [0.0, 0.0], 1.0, [1.2, 0.5], 0.8),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("z,c1,r1,c2,r2", TWO_BALLS)
def test_projection_onto_two_balls(backend, z, c1, r1, c2, r2):
    z, c1, c2 = map(np.array, (z, c1, c2))
    p = proj_program(z, [(c1, r1), (c2, r2)])
    exact = project_two_balls_2d(z, c1, r1, c2, r2)
    assert exact is not None
    sol = run(p, backend)
    assert_optimal(sol, backend, p)
    if cones(backend):
        assert_close(sol.x, exact, backend)
    else:
        assert_close(sol.x, reference(p, backend).x, backend)
        assert p.residual(sol.x) <= 1e-6 * p.rhs_scale()
    kkt_ok(solved_program(p, backend), sol, backend)


HALF_BALL = [
    ([2.0, 2.0], [1.0, 0.0], 0.5, [0.0, 0.0], 1.5),  # corner
    ([0.0, 3.0], [1.0, 0.0], 0.5, [0.0, 0.0], 1.5),  # ball projection satisfies halfspace
    ([2.0, 0.0], [0.6, 0.8], 0.2, [0.0, 0.0], 3.0),  # halfspace projection inside ball
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("z,a,beta,c,r", HALF_BALL)
def test_projection_onto_halfspace_and_ball(backend, z, a, beta, c, r):
    z, a, c = map(np.array, (z, a, c))
    p = proj_program(z, [(c, r)], G=a[None, :], h=[beta])
    exact = project_halfspace_ball_2d(z, a, beta, c, r)
    sol = run(p, backend)
    assert_optimal(sol, backend, p)
    if cones(backend):
        assert_close(sol.x, exact, backend)
    else:
        assert_close(sol.x, reference(p, backend).x, backend)
    kkt_ok(solved_program(p, backend), sol, backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_point_ball(backend):
    c = np.array([0.3, -0.7])
    p = proj_program([2.0, 1.0], [(c, 0.0)])
    sol = run(p, backend)
    assert_optimal(sol, backend, p)
    # an "inaccurate" point (IPOPT, documented) is still close: within 1e-4
    scale = 10.0 if sol.status is Status.inaccurate else 1.0
    assert_close(sol.x, c, backend, scale=scale)


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_equalities_pin_x(backend):
    # x0 = 0.25, x1 = 0.5 pinned by two (one redundant) equalities, inside a ball
    p = Program(np.eye(2), np.array([-3.0, 1.0]), A=[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]],
                b=[0.25, 0.5, 0.75], cones=[ball([0, 0], 1.0)])
    sol = run(p, backend)
    if backend == "qpsolvers:quadprog" and sol.status is Status.infeasible:
        pytest.xfail("quadprog rejects linearly dependent equalities (qpsolvers: found=False)")
    assert_optimal(sol, backend, p)
    assert_close(sol.x, np.array([0.25, 0.5]), backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_disjoint_balls_infeasible(backend):
    p = proj_program([0.0, 0.0], [([-1.0, 0.0], 0.9), ([1.0, 0.0], 0.9)])
    assert run(p, "clarabel").status is Status.infeasible
    sol = run(p, backend)
    ok = {Status.infeasible} | ({Status.error} if backend in INFEASIBLE_AS_ERROR else set())
    assert sol.status in ok, f"{backend}: {sol.status} {sol.backend_status}"
    assert sol.x is None and sol.u is None


# =========================================================================== random programs
def _feasible_case(draw_n, seed):
    rng = np.random.default_rng(seed)
    n = draw_n
    bmin = float(unit_ball_polytope(n, FACETS)[1].min())
    p0 = rng.uniform(-1.5, 1.5, n)
    u_nom = rng.uniform(-4, 4, n)
    balls = []
    for _ in range(rng.integers(1, 4)):
        c = rng.uniform(-2.5, 2.5, n)
        r = np.linalg.norm(c - p0) / bmin + rng.uniform(0.05, 1.0)
        balls.append((c, r))
    G = h = None
    if rng.random() < 0.5:
        a = rng.standard_normal(n)
        a /= np.linalg.norm(a)
        G, h = a[None, :], [a @ p0 + rng.uniform(0.05, 1.0)]
    lb = ub = None
    if rng.random() < 0.5:
        u_max = np.abs(p0).max() + rng.uniform(0.05, 1.0)
        lb, ub = -u_max * np.ones(n), u_max * np.ones(n)
    return proj_program(u_nom, balls, G=G, h=h, lb=lb, ub=ub)


def _infeasible_case(n, seed):
    rng = np.random.default_rng(seed)
    c1 = rng.uniform(-2, 2, n)
    e = rng.standard_normal(n)
    e /= np.linalg.norm(e)
    r1, r2 = rng.uniform(0.2, 2.0, 2)
    c2 = c1 + (r1 + r2 + rng.uniform(0.02, 1.0)) * e
    balls = [(c1, r1), (c2, r2)]
    if rng.random() < 0.5:
        balls.append((rng.uniform(-2, 2, n), rng.uniform(0.5, 4.0)))
    lb = ub = None
    if rng.random() < 0.5:
        lb, ub = -10 * np.ones(n), 10 * np.ones(n)
    return proj_program(rng.uniform(-3, 3, n), balls, lb=lb, ub=ub)


@pytest.mark.parametrize("backend", BACKENDS)
@HYP
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**32 - 1))
def test_random_feasible_agree_with_clarabel(backend, n, seed):
    """Every backend against clarabel on the program it receives (clarabel-based backends
    against scipy's SLSQP)."""
    p = _feasible_case(n, seed)
    ref = reference(p, backend)
    assert ref.status is Status.optimal
    sol = run(p, backend)
    if backend in FEASIBLE_MAY_ERROR and sol.status is Status.error:
        assert sol.x is None  # documented: an untrusted infeasibility verdict
        return
    assert_optimal(sol, backend, p)
    if sol.status is Status.optimal:
        assert_close(sol.x, ref.x, backend)
    assert solved_program(p, backend).residual(sol.x) <= 1e-6 * p.rhs_scale()
    assert p.residual(sol.x) <= 1e-6 * p.rhs_scale()  # polytope solutions are ball-feasible
    kkt_ok(solved_program(p, backend), sol, backend)


@pytest.mark.parametrize("backend", BACKENDS)
@HYP
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**32 - 1))
def test_random_infeasible_reported(backend, n, seed):
    p = _infeasible_case(n, seed)
    assert run(p, "clarabel").status is Status.infeasible  # clarabel's certificate
    sol = run(p, backend)
    ok = {Status.infeasible} | ({Status.error} if backend in INFEASIBLE_AS_ERROR else set())
    assert sol.status in ok, f"{backend}: {sol.status} {sol.backend_status}"
    assert sol.x is None


def _random_qp(seed, degenerate):
    rng = np.random.default_rng(seed)
    nv = int(rng.integers(2, 9))
    rank = int(rng.integers(0, nv)) if degenerate else nv
    M = rng.standard_normal((rank, nv))
    P = M.T @ M + (0.0 if degenerate else 0.1 * np.eye(nv))
    q = rng.standard_normal(nv)
    x0 = rng.uniform(-1, 1, nv)
    me = int(rng.integers(0, min(3, nv)))
    A = rng.standard_normal((me, nv))
    if degenerate and me:
        A = np.vstack((A, 2.0 * A[:1]))  # a redundant equality
    b = A @ x0
    mi = int(rng.integers(0, 7))
    G = rng.standard_normal((mi, nv))
    h = G @ x0 + rng.uniform(0, 1, mi) * (rng.random(mi) < 0.7)
    lb, ub = -3 * np.ones(nv), 3 * np.ones(nv)
    if rng.random() < 0.3:
        lb[0] = -np.inf
        ub[-1] = np.inf
        P[0, 0] += 1.0  # keep it bounded along the freed directions
        P[-1, -1] += 1.0
    return Program.from_qp(P, q, G=G if mi else None, h=h if mi else None,
                           A=A if A.shape[0] else None, b=b if A.shape[0] else None,
                           lb=lb, ub=ub), rank == nv and not degenerate


@pytest.mark.parametrize("backend", BACKENDS)
@HYP
@given(seed=st.integers(0, 2**32 - 1), degenerate=st.booleans())
def test_from_qp_agree_with_clarabel(backend, seed, degenerate):
    """Every backend against clarabel on random QPs (clarabel itself against piqp)."""
    p, unique = _random_qp(seed, degenerate)
    rb = qp_reference_backend(backend)
    ref = run(p, rb)
    assert ref.status is Status.optimal, ref.backend_status
    sol = run(p, backend)
    # The invariant for every backend and every QP: never a wrong "optimal".
    if sol.status is Status.optimal:
        tol = max(x_tol(backend), x_tol(rb)) * 10
        assert abs(sol.objective - ref.objective) <= tol * (1 + abs(ref.objective)), (
            f"{backend}: objective {sol.objective} vs {ref.objective}")
        assert sol.primal_residual <= 1e-6 * p.rhs_scale()
        if unique:
            assert_close(sol.x, ref.x, backend, scale=10)
        kkt_ok(p, sol, backend)
        return
    assert sol.x is None or sol.status in (Status.inaccurate, Status.max_iter)
    # Otherwise only documented limitations may fail to be optimal:
    if backend in FEASIBLE_MAY_ERROR and sol.status is Status.error:
        return
    if degenerate:
        assert (backend in SINGULAR_P_ERROR or backend in DEGENERATE_MAX_ITER
                or sol.status in (Status.inaccurate, Status.max_iter)), (
            f"{backend}: {sol.status} ({sol.backend_status}) on a feasible degenerate QP")
        return
    assert (backend in ALWAYS_MAY_BE_INACCURATE and sol.status is Status.inaccurate) or (
        backend in MAY_HIT_MAX_ITER and sol.status is Status.max_iter), (
        f"{backend}: {sol.status} ({sol.backend_status}) on a feasible QP")


# =========================================================================== clarabel session
def test_clarabel_session_updates_and_rebuilds():
    from pcbfopt.solvers import ClarabelSession

    sess = ClarabelSession()
    rng = np.random.default_rng(3)
    c1, c2 = np.array([0.0, 0.0]), np.array([1.0, 0.5])
    for k in range(6):
        z = rng.uniform(-3, 3, 2)
        p = proj_program(z, [(c1 + 0.1 * k, 1.5), (c2, 1.2 + 0.05 * k)])
        s = sess.solve(p)
        fresh = run(p, "clarabel")
        assert s.status is Status.optimal
        np.testing.assert_allclose(s.x, fresh.x, atol=1e-7)
        exact = project_two_balls_2d(z, c1 + 0.1 * k, 1.5, c2, 1.2 + 0.05 * k)
        np.testing.assert_allclose(s.x, exact, atol=1e-6)
    assert sess.rebuilds == 1 and sess.updates == 5
    s = sess.solve(proj_program([3.0, 0.0], [(c1, 1.0)]))  # a different structure
    assert sess.rebuilds == 2 and s.status is Status.optimal
    np.testing.assert_allclose(s.x, [1.0, 0.0], atol=1e-7)
    inf = sess.solve(proj_program([0.0, 0.0], [(c1, 0.4), (np.array([1.0, 0.0]), 0.4)]))
    assert inf.status is Status.infeasible and inf.x is None


# --------------------------------------------------------------------------- Solver object
@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("backend", BACKENDS)
def test_solver_object_equals_solve_function(backend):
    """Solver(backend).solve(p) is solvers.solve(p, backend): same status and point."""
    rng = np.random.default_rng(11)
    fast = solvers.Solver(backend)
    for _ in range(6):
        n = int(rng.integers(2, 4))
        c = rng.normal(0, 0.3, n)
        p = proj_program(rng.normal(0, 2, n), balls=[(c, 1.0), (c + rng.normal(0, 0.5, n), 0.8)],
                         ub=np.full(n, 3.0), lb=np.full(n, -3.0))
        a, b = fast.solve(p), solvers.solve(p, backend)
        assert a.status == b.status
        if a.x is not None:
            assert np.allclose(a.x, b.x, atol=1e-12, rtol=0)
    empty = proj_program(np.zeros(2), balls=[(np.zeros(2), 0.5), (np.full(2, 3.0), 0.5)])
    assert fast.solve(empty).u is None and fast.solve(empty).status != Status.optimal
    box = Program(np.eye(2), np.zeros(2), lb=[1.0, 0.0], ub=[-1.0, 1.0])
    assert fast.solve(box).status == Status.infeasible and fast.solve(box).u is None


def test_solver_object_validates_once_and_rejects_bad_input():
    name = BACKENDS[0]
    with pytest.raises(SolverError):
        solvers.Solver(name, no_such_setting=1)
    with pytest.raises(ParameterError):
        solvers.Solver(name, facets=2)
    with pytest.raises(SolverNotFound):
        solvers.Solver("no-such-backend")
    with pytest.raises(ParameterError):
        solvers.Solver(name).solve("not a program")
    assert "verify=False" in repr(solvers.Solver(name, verify=False))


def _raw_clarabel_case(n, seed, box):
    """A random feasible or infeasible program (box bounds added if asked), its clarabel form
    and clarabel's raw result with its (x, z), at pcbfopt's default settings."""
    import clarabel

    from pcbfopt.solvers import clarabel_

    p = _feasible_case(n, seed) if seed % 3 else _infeasible_case(n, seed)
    if box and not np.isfinite(p.ub).any():
        p = Program(p.P, p.q, G=p.G, h=p.h, lb=-10 * np.ones(n), ub=10 * np.ones(n),
                    cones=p.cones)  # fmt: skip
    f = clarabel_._form(p)
    s = clarabel_._settings({k: v for k, v in clarabel_.DEFAULTS.items()})
    res = clarabel.DefaultSolver(f.P, f.q, f.A, f.b, f.cones, s).solve()
    return p, f, res, np.asarray(res.x, dtype=float), np.asarray(res.z, dtype=float)


@HYP
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**32 - 1), box=st.booleans())
def test_clarabel_polish_numba_equals_numpy(n, seed, box):
    """The numba polish is the numpy one, step for step: same verdict, same (x, z)."""
    from pcbfopt.solvers import clarabel_

    if clarabel_._polish_kernel() is None:
        pytest.skip("numba not installed: only the numpy polish exists")
    p, f, res, x, z = _raw_clarabel_case(n, seed, box)
    got = clarabel_.polish(p, f, x, z)
    want = clarabel_._polish_numpy(p, f, x, z)
    assert (got is None) == (want is None)
    if got is not None:
        np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-12)


@pytest.mark.skipif("casadi" not in BACKENDS, reason="casadi not installed")
@HYP
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**32 - 1))
def test_casadi_buffer_equals_dict_call(n, seed):
    """qpOASES through the FunctionBuffer bound to numpy arrays (the default path) gives the
    Solution of CasADi's dict call on DM arguments (the path taken while the buffer is busy)."""
    from pcbfopt.solvers import casadi_

    p = _feasible_case(n, seed) if seed % 3 else _infeasible_case(n, seed)
    solver = solvers.Solver("casadi")
    got = solver.solve(p)
    setup = casadi_._qp_setup(p.to_polytope(FACETS), solver._merged)
    assert setup.ev is not None  # the buffer path is the default
    # the backend reads stats() only when CasADi's return code is not 0: 0 iff success
    assert (setup.buf.ret() == 0) == bool(setup.buf.stats()["success"])
    if setup.buf.ret() != 0:
        assert got.status is not Status.optimal
    with setup.lock:  # busy: the dict call
        want = solver.solve(p)
    assert setup._dm is not None
    # the texts may differ on infeasible programs: qpOASES hot-starts from the previous
    # call in the same memory (the buffer's: this program; the dict call's: a shared pool)
    assert got.status == want.status, (got.backend_status, want.backend_status)
    if got.status is Status.optimal:
        assert got.backend_status == want.backend_status
    assert (got.x is None) == (want.x is None)
    if got.x is not None:
        np.testing.assert_allclose(got.x, want.x, rtol=0, atol=1e-12)
        # at a degenerate vertex (more active facets than n) the multipliers are not unique,
        # and the two memories' hot starts may return different ones: each must then satisfy
        # the KKT conditions of the polytope program (checked by the tests' own residuals)
        poly = p.to_polytope(FACETS)
        if not all(np.allclose(got.y[k], want.y[k], rtol=0, atol=1e-10)
                   for k in ("eq", "ineq", "lb", "ub")):  # fmt: skip
            for sol in (got, want):
                kkt_ok(poly, sol, "casadi")
        assert got.primal_residual == pytest.approx(want.primal_residual, abs=1e-12)


@HYP
@given(n=st.sampled_from([2, 3]), seed=st.integers(0, 2**32 - 1), box=st.booleans())
def test_clarabel_checked_duals_equal_reference(n, seed, box):
    """clarabel's duals made in one numba call with the residual/KKT checks (_checked_duals)
    are _duals' split of z, and the kept residual/KKT values are those of the numpy engine."""
    from pcbfopt import _compiled
    from pcbfopt.solvers import clarabel_

    kern = clarabel_._polish_kernel()
    if kern is None:
        pytest.skip("numba not installed: the numpy path is the only one")
    p, f, res, x, z = _raw_clarabel_case(n, seed, box)
    x.setflags(write=False)
    y, r = clarabel_._checked_duals(kern, p, f, x, z)
    want = clarabel_._duals(p, f, z)
    for key in ("eq", "ineq", "lb", "ub"):
        np.testing.assert_array_equal(y[key], want[key])
    assert len(y["soc"]) == len(want["soc"])
    for a, b in zip(y["soc"], want["soc"], strict=True):
        np.testing.assert_array_equal(a, b)
    got = p._check(x, y)  # the kept values
    saved = dict(_compiled.FORCED)
    try:
        _compiled.FORCED["kkt"] = False
        fresh = Program(p.P, p.q, A=p.A, b=p.b, G=p.G, h=p.h, lb=p.lb, ub=p.ub, cones=p.cones)
        ref = fresh._check(np.array(x), want)
    finally:
        _compiled.FORCED.clear()
        _compiled.FORCED.update(saved)
    assert r == got[0] == pytest.approx(ref[0], rel=1e-9, abs=1e-15)
    assert got[1] == pytest.approx(ref[1], rel=1e-7, abs=1e-15)
    # the whole Solution agrees with the numpy path's
    sol = clarabel_._solution(p, f, res, 0.0, 0.0)
    try:
        _compiled.FORCED.update(kkt=False, polish=False)
        fresh2 = Program(p.P, p.q, A=p.A, b=p.b, G=p.G, h=p.h, lb=p.lb, ub=p.ub, cones=p.cones)
        ref_sol = clarabel_._solution(fresh2, clarabel_._form(fresh2), res, 0.0, 0.0)
    finally:
        _compiled.FORCED.clear()
        _compiled.FORCED.update(saved)
    assert sol.status == ref_sol.status and extras(sol) == extras(ref_sol)
    if sol.x is not None:
        np.testing.assert_allclose(sol.x, ref_sol.x, rtol=0, atol=1e-12)
        assert sol.primal_residual == pytest.approx(ref_sol.primal_residual, rel=1e-6,
                                                    abs=1e-15)
