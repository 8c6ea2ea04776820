"""pcbfopt's verdict (method.md §5.6; pcbfopt.program.solution): "optimal" means the three
optimality conditions hold — primal residual, dual residual, duality gap — on the backend's duals or
on duals recovered from x (pcbfopt.program.duals).

The references are planted programs: x*, y*, z* (and a cone multiplier) are drawn first and
q, h, b, d, g derived so that the KKT conditions hold exactly at them, so the optimum
f* = f(x*) is known without any solver. The figures are checked against an independent numpy
computation written here (the dual objective in its textbook form, not the slack form the
code uses).

Objective tolerance of the invariant (every backend, every planted program): an ``optimal``
answer satisfies ``|f − f*| ≤ 1e-6 (1 + |f*|) + ‖w*‖₁ · residual + dual residual · ‖x − x*‖₁``
— the gap tolerance (GAP_TOL = 1e-6 relative) plus what the primal and dual tolerances admit
by weak duality (a point violating a constraint by r can be r·w* below f*; a stationarity error
e allows e·‖x − x*‖₁). Backends at pcbfopt's defaults land far inside it (~1e-9).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from _backend_helpers import extras
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pcbfopt.program.cone as prog_mod
import pcbfopt.solvers as solvers
from pcbfopt.program.cone import SOC, Program
from pcbfopt.program.solution import GAP_TOL, OPTIMAL_TOL, Solution, Status

HYP = settings(max_examples=12, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow])
BACKENDS = solvers.available()
CONE_BACKENDS = [b for b in BACKENDS if solvers.info(b).cones]


# --------------------------------------------------------------------------- planted programs
def planted(seed: int, n: int, *, degenerate: bool = False, scaled: bool = False,
            cone: bool = False, x_zero: bool = False, eq: bool = True) -> dict:
    """A convex QP (optionally with one active second-order cone) whose KKT point is drawn.

    Rows: ``m_act`` active inequalities with multipliers > 0 (weakly active ones with 0 when
    ``degenerate``, plus a duplicated active row sharing its multiplier), inactive rows with a
    positive slack, equalities with free multipliers, a few active finite bounds, the rest of
    the bounds infinite or loose. ``scaled``: rows and P scaled by powers of ten.
    """
    rng = np.random.default_rng(seed)
    x = np.zeros(n) if x_zero else rng.normal(0, 1, n)
    B = rng.normal(0, 1, (n, n))
    P = B @ B.T / n + 0.1 * np.eye(n)
    if degenerate:  # a singular P
        k = max(1, n // 2)
        P = B[:, :k] @ B[:, :k].T / n
    me = int(rng.integers(0, max(1, n // 3) + 1)) if eq else 0
    m_act = int(rng.integers(1, max(2, n // 2) + 1))
    m_in = int(rng.integers(0, n + 1))
    A = rng.normal(0, 1, (me, n))
    Ga = rng.normal(0, 1, (m_act, n))
    Gi = rng.normal(0, 1, (m_in, n))
    ya = rng.uniform(0.1, 2.0, me) * rng.choice([-1, 1], me)
    za = rng.uniform(0.2, 2.0, m_act)
    if degenerate and m_act > 1:
        za[-1] = 0.0  # weakly active
    if degenerate:  # a dependent (duplicated) active row, its multiplier split
        Ga = np.vstack((Ga, Ga[0]))
        za = np.concatenate((za, [0.5 * za[0]]))
        za[0] *= 0.5
    if scaled:
        sr = 10.0 ** rng.integers(-3, 4, Ga.shape[0])
        Ga = Ga * sr[:, None]
        za = za / sr
        P = P * 10.0 ** int(rng.integers(-2, 3))
    G = np.vstack((Ga, Gi))
    z = np.concatenate((za, np.zeros(m_in)))
    h = G @ x + np.concatenate((np.zeros(Ga.shape[0]), rng.uniform(0.1, 2.0, m_in)))
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    ylb = np.zeros(n)
    yub = np.zeros(n)
    for j in rng.choice(n, size=min(n, int(rng.integers(0, 3))), replace=False):
        kind = rng.integers(0, 3)
        if kind == 0:
            lb[j] = x[j]
            ylb[j] = rng.uniform(0.2, 2.0)
        elif kind == 1:
            ub[j] = x[j]
            yub[j] = rng.uniform(0.2, 2.0)
        else:
            lb[j], ub[j] = x[j] - rng.uniform(0.1, 1), x[j] + rng.uniform(0.1, 1)
    cones = []
    lam = []
    cone_term = np.zeros(n)
    if cone:
        k = int(rng.integers(1, 4))
        F = rng.normal(0, 1, (k, n))
        c = rng.normal(0, 0.3, n)
        v = rng.normal(0, 1, k)
        t = float(np.linalg.norm(v))
        g = v - F @ x
        d = t - float(c @ x)
        alpha = float(rng.uniform(0.2, 2.0))
        lam = [alpha * np.concatenate(([t], -v))]
        cone_term = c * lam[0][0] + F.T @ lam[0][1:]
        cones = [SOC(F, g, c, d)]
    q = -(P @ x + A.T @ ya + G.T @ z - ylb + yub - cone_term)
    b = A @ x
    p = Program(P, q, A=A if me else None, b=b if me else None, G=G, h=h, lb=lb, ub=ub,
                cones=tuple(cones))
    y = {"eq": ya, "ineq": z, "lb": ylb, "ub": yub, "soc": lam}
    f = float(0.5 * x @ P @ x + q @ x)
    return {"p": p, "x": x, "y": y, "f": f}


# --------------------------------------------------------------------------- independent figures
def figures_ref(p: Program, x: np.ndarray, y: dict) -> tuple[float, float, float]:
    """(primal residual, dual residual, |primal − dual objective|) by the textbook formulas,
    one constraint at a time; the dual objective
    ``−½xᵀPx − bᵀy_eq − hᵀz − Σ_finite ub·y_ub + Σ_finite lb·y_lb − Σ (d λ0 + gᵀλ1)``."""
    res = 0.0
    for i in range(p.n_eq):
        res = max(res, abs(float(p.A[i] @ x) - p.b[i]))
    for i in range(p.n_in):
        res = max(res, float(p.G[i] @ x) - p.h[i])
    for j in range(p.nv):
        res = max(res, p.lb[j] - x[j], x[j] - p.ub[j])
    for cone in p.cones:
        res = max(res, cone.violation(x))
    stat = p.P @ x + p.q + p.A.T @ y["eq"] + p.G.T @ y["ineq"] - y["lb"] + y["ub"]
    dres = 0.0
    for cone, lam in zip(p.cones, y["soc"], strict=True):
        stat = stat - (cone.c * lam[0] + cone.F.T @ lam[1:])
        dres = max(dres, float(np.linalg.norm(lam[1:])) - lam[0])
    dres = max(dres, float(np.abs(stat).max()))
    for w in (y["ineq"], y["lb"], y["ub"]):
        if w.size:
            dres = max(dres, -float(w.min()))
    pobj = 0.5 * x @ p.P @ x + p.q @ x
    dobj = -0.5 * x @ p.P @ x - p.b @ y["eq"] - p.h @ y["ineq"]
    for j in range(p.nv):
        if math.isfinite(p.ub[j]):
            dobj -= p.ub[j] * y["ub"][j]
        else:
            dobj -= y["ub"][j]  # pcbfopt's convention: an infinite bound's slack counts as 1
        if math.isfinite(p.lb[j]):
            dobj += p.lb[j] * y["lb"][j]
        else:
            dobj -= y["lb"][j]
    for cone, lam in zip(p.cones, y["soc"], strict=True):
        dobj -= cone.d * lam[0] + cone.g @ lam[1:]
    return res, dres, abs(float(pobj - dobj))


def term_scale(p: Program, x: np.ndarray, y: dict) -> float:
    """1 + the sizes of the terms the figures sum (the rounding scale of a comparison)."""
    mags = [np.abs(p.P @ x).max(), np.abs(p.q).max(), np.abs(x).max()]
    for w, M in ((y["eq"], p.A), (y["ineq"], p.G)):
        if w.size:
            mags.append(float(np.abs(M.T * w).max()) * (1 + np.abs(x).max()))
    return 1.0 + max(mags) * (1 + p.rhs_scale())


def assert_figures_match(p: Program, sol: Solution) -> None:
    res, dres, gap = figures_ref(p, np.array(sol.x), sol.y)
    sc = term_scale(p, np.array(sol.x), sol.y)
    assert sol.primal_residual == pytest.approx(max(res, 0.0), rel=1e-9, abs=1e-13 * sc)
    assert sol.dual_residual == pytest.approx(dres, rel=1e-9, abs=1e-13 * sc)
    assert sol.duality_gap == pytest.approx(gap, rel=1e-7, abs=1e-12 * sc)


def run(p: Program, backend: str) -> Solution:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return solvers.solve(p, backend)


def invariant(pl: dict, p_solved: Program, sol: Solution, backend: str) -> None:
    """An optimal answer is right: within the objective tolerance of the module docstring,
    feasible within the primal tolerance, its figures those of the independent formulas."""
    if sol.status is not Status.optimal:
        return
    x = np.array(sol.x)
    w = np.concatenate([pl["y"][k] for k in ("eq", "ineq", "lb", "ub")]
                       + [lam for lam in pl["y"]["soc"]])
    f_star = pl["f"]
    if p_solved is not pl["p"]:  # the inscribed polytope: an optimum ≥ f*, no right f here
        assert sol.objective >= f_star - 1e-6 * (1 + abs(f_star)) - np.abs(w).sum() * (
            sol.primal_residual)
    else:
        tol = (1e-6 * (1 + abs(f_star)) + np.abs(w).sum() * sol.primal_residual
               + sol.dual_residual * np.abs(x - pl["x"]).sum())
        assert abs(sol.objective - f_star) <= tol, (
            f"{backend}: objective {sol.objective!r} vs planted {f_star!r} ({extras(sol)})")
    assert sol.primal_residual <= OPTIMAL_TOL * p_solved.rhs_scale()
    assert_figures_match(p_solved, sol)


PLANTED = dict(seed=st.integers(0, 2**31), n=st.integers(2, 30),
               degenerate=st.booleans(), scaled=st.booleans())


@pytest.mark.parametrize("backend", BACKENDS)
@HYP
@given(**PLANTED)
def test_every_backend_optimal_is_right_on_planted_qps(backend, seed, n, degenerate, scaled):
    pl = planted(seed, n, degenerate=degenerate, scaled=scaled)
    sol = run(pl["p"], backend)
    invariant(pl, pl["p"], sol, backend)


@pytest.mark.parametrize("backend", CONE_BACKENDS)
@settings(HYP, max_examples=8)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 12), degenerate=st.booleans())
def test_cone_backends_optimal_is_right_on_planted_socps(backend, seed, n, degenerate):
    pl = planted(seed, n, degenerate=degenerate, cone=True)
    sol = run(pl["p"], backend)
    invariant(pl, pl["p"], sol, backend)


def test_the_planted_answers_are_optimal_and_their_figures_zero():
    """The planted (x*, y*) pass with figures at rounding level: the construction and the
    verdict agree on what optimal is (also with the cone)."""
    for seed in range(20):
        for kw in ({}, {"cone": True}, {"degenerate": True}, {"scaled": True}):
            pl = planted(seed, 3 + seed % 10, **kw)
            sol = Solution.from_backend(pl["p"], "t", Status.optimal, pl["x"].copy(),
                                        y=pl["y"])
            assert sol.status is Status.optimal, (kw, sol.backend_status)
            assert sol.duals_recovered is False
            assert sol.objective == pytest.approx(pl["f"], rel=1e-12, abs=1e-12)
            assert_figures_match(pl["p"], sol)


# --------------------------------------------------------------------------- wrong answers
def gap_only_wrong_answer(seed: int, n: int, rel_err: float = 1e-5) -> tuple:
    """A feasible x' whose objective is ``rel_err`` (relative to 1 + |f*|) above f*, with duals
    y' for which stationarity and the dual signs hold exactly: only the gap can tell.

    One active row g (multiplier z > 0), P positive definite: x' = x* − t P⁻¹g, y' = y* + t
    on that row (P x' + q + gᵀ(z + t) = P x* + q + gᵀz = 0), the row's slack t gᵀP⁻¹g > 0 and
    f(x') − f* = t z gᵀP⁻¹g + ½ t² gᵀP⁻¹g.
    """
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, n)
    B = rng.normal(0, 1, (n, n))
    P = B @ B.T / n + 0.5 * np.eye(n)
    g = rng.normal(0, 1, n)
    z = float(rng.uniform(0.5, 2.0))
    Gi = rng.normal(0, 1, (n, n))
    G = np.vstack((g, Gi))
    h = G @ x + np.concatenate(([0.0], rng.uniform(1.0, 2.0, n)))
    q = -(P @ x + z * g)
    p = Program(P, q, G=G, h=h)
    f_star = float(0.5 * x @ P @ x + q @ x)
    u = np.linalg.solve(P, g)
    a = float(g @ u)
    target = rel_err * (1 + abs(f_star))
    t = (-z + math.sqrt(z * z + 2 * target / a))  # z t a + ½ t² a = target
    xw = x - t * u
    yw = {"eq": np.zeros(0), "ineq": np.concatenate(([z + t], np.zeros(n))),
          "lb": np.zeros(n), "ub": np.zeros(n), "soc": []}
    assert float(0.5 * xw @ P @ xw + q @ xw) - f_star == pytest.approx(target, rel=1e-6)
    assert p.residual(xw) == 0.0
    return p, x, xw, yw, f_star


@settings(HYP, max_examples=20)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 30))
def test_a_wrong_answer_the_gap_alone_catches_is_never_optimal(seed, n):
    """1e-5 relative objective error, x' feasible, y' stationary with the right signs: the
    primal and dual residuals pass, the gap does not; recovery cannot rescue x' either."""
    p, x, xw, yw, f_star = gap_only_wrong_answer(seed, n)
    sol = Solution.from_backend(p, "t", Status.optimal, xw.copy(), y=yw)
    assert sol.status is Status.inaccurate
    assert sol.primal_residual <= OPTIMAL_TOL and sol.dual_residual <= 1e-12 * (
        1 + np.abs(p.q).max() + np.abs(p.P).max() * np.abs(xw).max())
    assert sol.duality_gap > GAP_TOL * (1 + abs(f_star))
    assert "duality gap" in sol.verdict
    assert Solution.from_backend(p, "t", Status.optimal, xw.copy()).status is Status.inaccurate
    # and the right answer of the same program passes, through recovery too
    right = Solution.from_backend(p, "t", Status.optimal, x.copy())
    assert right.status is Status.optimal and right.duals_recovered


@settings(HYP, max_examples=20)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 30), cone=st.booleans())
def test_perturbed_x_is_never_optimal(seed, n, cone):
    """x* + δ (‖δ‖∞ = 1e-4 (1 + ‖x*‖∞)) with the planted duals, with none, with nan ones:
    never optimal unless its objective is within tolerance (P singular may allow that)."""
    pl = planted(seed, n, cone=cone)
    p, x = pl["p"], pl["x"]
    rng = np.random.default_rng(seed + 1)
    d = rng.normal(0, 1, n)
    xw = x + 1e-4 * (1 + np.abs(x).max()) * d / np.abs(d).max()
    nan_y = dict(pl["y"], ineq=np.full(p.n_in, np.nan))
    for y in (pl["y"], None, nan_y, dict(pl["y"], ub=np.zeros(n + 1))):
        sol = Solution.from_backend(p, "t", Status.optimal, xw.copy(), y=y)
        if sol.status is Status.optimal:
            assert abs(sol.objective - pl["f"]) <= 1e-6 * (1 + abs(pl["f"]))
        else:
            assert sol.status is Status.inaccurate and sol.verdict


def wrong_active_set_duals(pl: dict) -> dict:
    """The planted duals with the first active row's multiplier moved to an inactive row."""
    y = {k: (v.copy() if k != "soc" else [a.copy() for a in v]) for k, v in pl["y"].items()}
    z = y["ineq"]
    inactive = np.flatnonzero(z == 0.0)
    assert inactive.size and z[0] > 0
    z[inactive[-1]] = z[0]
    z[0] = 0.0
    return y


def nondegenerate(seed: int, n: int, cone: bool = False) -> dict:
    """A planted program whose duals are unique: active rows (with the equalities, active
    bounds and the cone's ray) linearly independent, every inequality multiplier > 0, at
    least one inactive row."""
    for s in range(seed, seed + 1000):
        pl = planted(s, n, cone=cone)
        p, y = pl["p"], pl["y"]
        if not (y["ineq"] == 0).any():
            continue
        cols = [p.A.T, p.G[y["ineq"] > 0].T, np.eye(n)[:, y["lb"] > 0], np.eye(n)[:, y["ub"] > 0]]
        for cone_, lam in zip(p.cones, y["soc"], strict=True):
            cols.append((cone_.c * lam[0] + cone_.F.T @ lam[1:])[:, None])
        M = np.hstack(cols)
        if M.shape[1] <= n and np.linalg.matrix_rank(M) == M.shape[1]:
            return pl
    raise AssertionError("no nondegenerate planted program found")


def assert_duals_equal(y: dict, want: dict, tol: float) -> None:
    for k in ("eq", "ineq", "lb", "ub"):
        np.testing.assert_allclose(y[k], want[k], rtol=tol, atol=tol)
    assert len(y["soc"]) == len(want["soc"])
    for a, b in zip(y["soc"], want["soc"], strict=True):
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)


@settings(HYP, max_examples=20)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 20), cone=st.booleans())
def test_wrong_or_missing_duals_are_replaced_by_the_planted_ones(seed, n, cone):
    """x right, duals from a wrong active set, or missing, or malformed: the backend's duals
    are not accepted as they are; pcbfopt recovers the planted duals (unique here) and the
    answer is optimal with ``duals_recovered``."""
    pl = nondegenerate(seed, n, cone=cone)
    p, x = pl["p"], pl["x"]
    bad = wrong_active_set_duals(pl)
    for y in (bad, None, {"eq": [1.0]}, dict(pl["y"], lb=np.full(n, np.nan))):
        sol = Solution.from_backend(p, "t", Status.optimal, x.copy(), y=y)
        assert sol.status is Status.optimal, sol.backend_status
        assert sol.duals_recovered is True
        assert_duals_equal(sol.y, pl["y"], 1e-7)
        assert_figures_match(p, sol)
    # the wrong duals' own figures fail
    res, dres, gap = figures_ref(p, x, bad)
    assert dres > 1e-3 or gap > 1e-3


@settings(HYP, max_examples=20)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 20))
def test_slightly_wrong_duals_fail_the_dual_tolerance(seed, n):
    """x* = 0 (so h = 0 on the active rows and the gap of any active-row multipliers is 0):
    multipliers off by 1e-4 (relative) fail the dual-residual check alone, so the answer is
    optimal only through recovery (``duals_recovered``); the planted ones pass as they are."""
    pl = planted(seed, n, x_zero=True, eq=False)
    p = pl["p"]
    y = {k: (v.copy() if k != "soc" else v) for k, v in pl["y"].items()}
    y["ineq"] = y["ineq"] * (1 + 1e-4)
    sol = Solution.from_backend(p, "t", Status.optimal, pl["x"].copy(), y=y)
    assert sol.status is Status.optimal and sol.duals_recovered is True
    res, dres, gap = figures_ref(p, pl["x"], y)
    assert gap <= 1e-12 * term_scale(p, pl["x"], y)  # only the dual residual can tell
    ok = Solution.from_backend(p, "t", Status.optimal, pl["x"].copy(), y=pl["y"])
    assert ok.status is Status.optimal and ok.duals_recovered is False


def test_recovery_of_an_active_cone_multiplier():
    """The cone's multiplier α (s0, −s1) is recovered (one scalar), and a cone at its apex is
    not recovered: the answer stays inaccurate (documented limitation)."""
    found = 0
    for seed in range(30):
        pl = nondegenerate(seed, 4, cone=True)
        sol = Solution.from_backend(pl["p"], "t", Status.optimal, pl["x"].copy())
        assert sol.status is Status.optimal and sol.duals_recovered
        assert_duals_equal(sol.y, pl["y"], 1e-7)
        found += 1
    assert found == 30
    # apex: ‖x‖ ≤ 0 + x0 … here ‖(x0, x1)‖ ≤ 0 at x = 0 with q pulling outward
    apex = Program(np.eye(2), np.array([1.0, 0.0]), cones=(SOC(np.eye(2), np.zeros(2),
                                                               np.zeros(2), 0.0),))
    sol = Solution.from_backend(apex, "t", Status.optimal, np.zeros(2))
    assert sol.status is Status.inaccurate and "no duals recovered" in sol.verdict


def test_no_recovery_when_the_primal_check_fails_and_figures_for_every_status():
    pl = planted(3, 6)
    p = pl["p"]
    far = pl["x"] + 1.0
    sol = Solution.from_backend(p, "t", Status.optimal, far.copy(), y=pl["y"])
    assert sol.status is Status.inaccurate and "primal residual" in sol.verdict
    assert sol.duals_recovered is False
    for status in (Status.inaccurate, Status.max_iter):
        s = Solution.from_backend(p, "t", status, pl["x"].copy(), y=pl["y"])
        assert s.status is status
        assert s.dual_residual <= 1e-12 * term_scale(p, pl["x"], pl["y"])
        assert s.duality_gap <= 1e-12 * term_scale(p, pl["x"], pl["y"])
    failed = Solution.failed("t", "boom")
    assert math.isnan(failed.dual_residual) and math.isnan(failed.duality_gap)
    assert math.isnan(Solution.from_backend(p, "t", Status.max_iter, far).dual_residual)


# --------------------------------------------------------------------------- numba = numpy
@settings(HYP, max_examples=30)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 30), cone=st.booleans(),
       noise=st.sampled_from([0.0, 1e-3, 1.0]))
def test_figures_kernel_equals_numpy(seed, n, cone, noise):
    if prog_mod._kernels() is None:
        pytest.skip("numba not installed")
    pl = planted(seed, n, cone=cone)
    p = pl["p"]
    rng = np.random.default_rng(seed)
    x = pl["x"] + noise * rng.normal(0, 1, n)
    y = {k: (v + noise * rng.normal(0, 1, v.shape) if k != "soc" else
             [a + noise * rng.normal(0, 1, a.shape) for a in v]) for k, v in pl["y"].items()}
    got = p._figures(x, y)
    want = prog_mod._figures_np(p, x, prog_mod._pieces(y, p._vform()[4]))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * term_scale(p, x, y))
    assert all(math.isnan(v) for v in p._figures(x, None)[2:])
    assert all(math.isnan(v) for v in prog_mod._figures_np(p, x, None)[2:])


# --------------------------------------------------------------------------- fast = normal path
@pytest.mark.skipif("daqp" not in BACKENDS, reason="daqp not installed")
@pytest.mark.parametrize("privacy", ["certified", "linearised"])
def test_fast_path_and_normal_path_give_the_same_solution_fields(privacy):
    from test_fast_step import random_data

    from pcbfopt.program.fast_path import StepQP
    from pcbfopt.program.solve import solve_data

    backends = [b for b in ("daqp", "clarabel") if b in BACKENDS]
    seen = set()
    for seed in range(25):
        sc, *_, d = random_data(seed, 2 + seed % 2, privacy, "track", 3.0 if seed % 3 else None,
                                0.6, 0.6)
        for backend in backends:
            for verify in (False, True):
                fast = StepQP(sc, backend, verify=verify).solve(d)
                ref = solve_data(d, backend, verify=verify)
                seen.add((backend, fast.status.value))
                assert fast.status is ref.status and fast.backend_status == ref.backend_status
                skip = ("fast_path", "iterations", "program_build_s")  # how, not what
                ia, ib = extras(fast, skip), extras(ref, skip)
                assert ia.keys() == ib.keys()
                if fast.x is None:
                    assert ref.x is None and fast.y is None and ref.y is None
                    continue
                np.testing.assert_allclose(fast.x, ref.x, atol=1e-9)
                for f in ("primal_residual", "dual_residual", "duality_gap", "objective"):
                    assert getattr(fast, f) == pytest.approx(getattr(ref, f), rel=1e-6,
                                                             abs=1e-9), (backend, f)
                assert fast.duals_recovered == ref.duals_recovered
    assert ("daqp", "optimal") in seen
