"""Independent references for the backend tests: closed-form projections, a KKT checker and
the per-backend tolerances (each with the reason it is what it is).

Nothing here calls pcbfopt's solvers; the closed forms are derived by hand (see each
docstring) and the KKT check recomputes the optimality conditions from the program's arrays.
"""

from __future__ import annotations

import numpy as np

# --------------------------------------------------------------------------- tolerances
# Largest accepted ‖x − x_ref‖∞ (relative to 1 + ‖x_ref‖∞) against clarabel on the same
# program. A backend absent here gets DEFAULT_TOL.
DEFAULT_TOL = 1e-5
X_TOL: dict[str, float] = {
    "clarabel": 1e-6,
    "piqp": 1e-6,
    "daqp": 1e-6,
    "casadi": 1e-6,
    "proxsuite": 1e-5,
    "osqp": 1e-5,
    "casadi:ipopt": 1e-5,  # interior point on squared cone constraints
    "qpsolvers:proxqp": 1e-3,  # proxsuite's one-shot solve: eps_primal_inf not settable
    "qpsolvers:scs": 1e-4,  # first-order conic solver
    "qpsolvers:highs": 1e-5,
}
# Backends allowed to come back "inaccurate" (never a wrong "optimal") on the degenerate
# classes named in their docstrings.
MAY_BE_INACCURATE: dict[str, str] = {
    "casadi:ipopt": "radius-0 balls violate IPOPT's constraint qualification",
}
# Backends allowed "inaccurate" on any program (pcbfopt's KKT check flags their answers).
ALWAYS_MAY_BE_INACCURATE = {
    "qpsolvers:proxqp": "proxsuite's one-shot solve through qpsolvers stops early",
    "qpsolvers:scs": "first-order conic solver",
    # proxsuite stops on its primal/dual residuals (eps_abs), not on the duality gap: pcbfopt's
    # gap check (solution.GAP_TOL) flags answers a few 1e-6 (relative) off in objective
    "proxsuite": "ALM stopped on residuals, not on the gap",
}
# Backends allowed to return "error" (no point) on a feasible program: a verdict pcbfopt does
# not trust (see solvers/qpsolvers_.py).
FEASIBLE_MAY_ERROR = {
    "qpsolvers:proxqp": "PROXQP_PRIMAL_INFEASIBLE at eps_primal_inf = 1e-4 on feasible programs",
}
# Backends that may stop at max_iter on non-degenerate random QPs (never a wrong optimal).
MAY_HIT_MAX_ITER = {"osqp": "ADMM", "qpsolvers:osqp": "ADMM", "qpsolvers:scs": "first-order"}
# Backends that cannot tell infeasible from a failure: "error" (never a point) is accepted
# where clarabel certifies infeasibility.
INFEASIBLE_AS_ERROR = {
    "qpsolvers:daqp": "qpsolvers keeps no DAQP exit flag",
    "qpsolvers:highs": "qpsolvers keeps no HiGHS model status",
    "qpsolvers:proxqp": "its infeasibility verdict at eps_primal_inf = 1e-4 is not trusted",
    "qpsolvers:quadprog": "quadprog's 'inconsistent constraints' is not trusted",
}
# Backends that may stop at max_iter (never a wrong optimal) on degenerate LP-like QPs.
DEGENERATE_MAX_ITER = {"osqp": "ADMM on P = 0", "qpsolvers:osqp": "ADMM on P = 0",
                       "qpsolvers:scs": "first-order", "qpsolvers:proxqp": "eps_primal_inf"}
# Backends allowed to return "error" on a singular P (documented limitation).
SINGULAR_P_ERROR = {"qpsolvers:quadprog": "quadprog needs a positive definite P"}
# KKT tolerance (relative), for backends whose duals are exact at solver accuracy.
KKT_TOL: dict[str, float] = {"qpsolvers:scs": 1e-3, "qpsolvers:proxqp": 1e-2,
                             "casadi:ipopt": 1e-4, "osqp": 1e-5, "proxsuite": 1e-5}


def x_tol(backend: str) -> float:
    return X_TOL.get(backend, DEFAULT_TOL)


# --------------------------------------------------------------------------- closed forms
def project_ball(z: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Projection of z onto ‖x − c‖ ≤ r: z if inside, else c + r (z − c)/‖z − c‖."""
    v = z - c
    d = np.linalg.norm(v)
    return z.copy() if d <= r else c + r * v / d


def in_ball(x: np.ndarray, c: np.ndarray, r: float, tol: float = 1e-12) -> bool:
    return bool(np.linalg.norm(x - c) <= r + tol)


def circle_intersections(c1, r1, c2, r2) -> list[np.ndarray]:
    """The (at most two) intersection points of two circles in the plane.

    With e = (c2 − c1)/D, D = ‖c2 − c1‖: a = (r1² − r2² + D²)/(2D) is the distance from c1 to
    the chord, h = sqrt(r1² − a²) its half length; points c1 + a e ± h e⊥.
    """
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    D = np.linalg.norm(c2 - c1)
    if D == 0 or D > r1 + r2 or D < abs(r1 - r2):
        return []
    e = (c2 - c1) / D
    a = (r1 * r1 - r2 * r2 + D * D) / (2 * D)
    h = np.sqrt(max(r1 * r1 - a * a, 0.0))
    perp = np.array([-e[1], e[0]])
    base = c1 + a * e
    return [base + h * perp, base - h * perp]


def project_two_balls_2d(z, c1, r1, c2, r2) -> np.ndarray | None:
    """Projection of z onto B(c1, r1) ∩ B(c2, r2) in R² (None if empty).

    KKT: at the optimum either no constraint is active (z itself), exactly one is (the
    projection onto that ball, which must then satisfy the other), or both are (a corner of the
    lens, one of the two circle intersections: the nearer one). Candidates are checked in that
    order; the first feasible one of the first two kinds is optimal because the projection onto
    a superset that lands in the subset is the projection onto the subset.
    """
    z = np.asarray(z, float)
    if in_ball(z, c1, r1) and in_ball(z, c2, r2):
        return z.copy()
    p1 = project_ball(z, c1, r1)
    if in_ball(p1, c2, r2, 1e-12):
        return p1
    p2 = project_ball(z, c2, r2)
    if in_ball(p2, c1, r1, 1e-12):
        return p2
    pts = circle_intersections(c1, r1, c2, r2)
    if not pts:
        return None
    return min(pts, key=lambda p: np.linalg.norm(p - z))


def line_circle_intersections(a, beta, c, r) -> list[np.ndarray]:
    """Points of {aᵀx = β} on the circle ‖x − c‖ = r (a a unit normal in R²).

    The foot of c on the line is f = c + (β − aᵀc) a; the chord half length is
    sqrt(r² − (β − aᵀc)²) along a⊥.
    """
    a = np.asarray(a, float)
    s = beta - a @ c
    if abs(s) > r:
        return []
    f = c + s * a
    h = np.sqrt(max(r * r - s * s, 0.0))
    perp = np.array([-a[1], a[0]])
    return [f + h * perp, f - h * perp]


def project_halfspace_ball_2d(z, a, beta, c, r) -> np.ndarray | None:
    """Projection of z onto {aᵀx ≤ β} ∩ B(c, r) in R² (a unit), by the same case analysis."""
    z = np.asarray(z, float)
    a = np.asarray(a, float)
    if a @ z <= beta and in_ball(z, c, r):
        return z.copy()
    pb = project_ball(z, c, r)
    if a @ pb <= beta + 1e-12:
        return pb
    ph = z - max(a @ z - beta, 0.0) * a
    if in_ball(ph, c, r):
        return ph
    pts = line_circle_intersections(a, beta, c, r)
    if not pts:
        return None
    return min(pts, key=lambda p: np.linalg.norm(p - z))


def polytope_projection_tol(dist: float, delta: float) -> float:
    """Bound on ‖P_K1 z − P_K2 z‖ for K1 ⊂ K2 with K2 within Hausdorff δ of K1.

    With p2 = P_K2 z, D = ‖z − p2‖ and w ∈ K1, ‖w − p2‖ ≤ δ: ‖z − p1‖ ≤ D + δ, and p1 ∈ K2
    with K2 convex gives ‖z − p1‖² ≥ D² + ‖p1 − p2‖², so ‖p1 − p2‖ ≤ sqrt(2Dδ + δ²).
    """
    return float(np.sqrt(2 * dist * delta + delta * delta))


# --------------------------------------------------------------------------- KKT
def kkt_residuals(program, x: np.ndarray, y: dict) -> dict[str, float]:
    """Stationarity, dual-sign and complementarity residuals of (x, y) for ``program``.

    Convention (pcbfopt's Solution.y): L = ½xᵀPx + qᵀx + y_eqᵀ(Ax − b) + y_inᵀ(Gx − h)
    + y_lbᵀ(lb − x) + y_ubᵀ(x − ub) − Σ λ_iᵀ(c_iᵀx + d_i, F_i x + g_i), y_in, y_lb, y_ub ≥ 0,
    λ_i in the second-order cone (self-dual).
    """
    P, q = np.asarray(program.P), np.asarray(program.q)
    r = P @ x + q
    r = r + program.A.T @ y["eq"] + program.G.T @ y["ineq"] - y["lb"] + y["ub"]
    comp = [0.0]
    sign = [0.0]
    for cone, lam in zip(program.cones, y["soc"], strict=True):
        lam = np.asarray(lam, float)
        r = r - (cone.c * lam[0] + cone.F.T @ lam[1:])
        t = cone.c @ x + cone.d
        v = cone.F @ x + cone.g
        comp.append(abs(lam[0] * t + lam[1:] @ v))
        sign.append(max(np.linalg.norm(lam[1:]) - lam[0], 0.0))
    if program.n_in:
        sign.append(max(-y["ineq"].min(), 0.0))
        comp.append(float(np.abs(y["ineq"] * (program.h - program.G @ x)).max()))
    fin_l = np.isfinite(program.lb)
    fin_u = np.isfinite(program.ub)
    sign.append(max(-y["lb"].min(), -y["ub"].min(), 0.0))
    if fin_l.any():
        comp.append(float(np.abs(y["lb"][fin_l] * (x - program.lb)[fin_l]).max()))
    if fin_u.any():
        comp.append(float(np.abs(y["ub"][fin_u] * (program.ub - x)[fin_u]).max()))
    if (~fin_l).any():
        sign.append(float(np.abs(y["lb"][~fin_l]).max()))
    if (~fin_u).any():
        sign.append(float(np.abs(y["ub"][~fin_u]).max()))
    return {"stationarity": float(np.abs(r).max()), "sign": float(max(sign)),
            "complementarity": float(max(comp))}


def dual_scale(program, y: dict) -> float:
    parts = [1.0, float(np.abs(program.q).max()), float(np.abs(program.P).max())]
    for k in ("eq", "ineq", "lb", "ub"):
        if y[k].size:
            parts.append(float(np.abs(y[k]).max()))
    for lam in y["soc"]:
        parts.append(float(np.abs(lam).max()))
    return max(parts) * max(1.0, program.rhs_scale())


# --------------------------------------------------------------------------- independent solver
#: Backends that run clarabel underneath: compared with clarabel they would be compared with
#: themselves, so their agreement tests use :func:`slsqp_reference` (cone and polytope
#: programs) or another QP backend (random QPs) instead.
CLARABEL_BASED = frozenset({"clarabel", "qpsolvers:clarabel"})


def slsqp_reference(program):
    """An independent solution of a (small) program by scipy's SLSQP, with no pcbfopt solver.

    Cones ‖F x + g‖ ≤ cᵀx + d enter as the smooth (cᵀx + d)² − ‖F x + g‖² ≥ 0 (their c is 0 for
    the balls of these tests, so the squared form is equivalent), inequalities, equalities and
    bounds as they are; exact gradients, ftol 1e-15. Measured on 600 random feasible ball
    programs of test_backends: within 2e-8 of clarabel (SLSQP often ends with "positive
    directional derivative", i.e. it cannot improve further: the point is still accurate, and
    feasibility is checked here). Not for degenerate QPs (singular P with redundant equalities:
    SLSQP fails there). Returns an object with ``status`` (Status.optimal), ``x``,
    ``objective``.
    """
    from types import SimpleNamespace

    from scipy.optimize import minimize

    from pcbfopt.program.solution import Status

    P, q = np.asarray(program.P, float), np.asarray(program.q, float)
    cons = []
    for c in program.cones:
        F, g, cc, d = np.asarray(c.F), np.asarray(c.g), np.asarray(c.c), float(c.d)
        assert not cc.any(), "slsqp_reference: cones with c = 0 (balls) only"
        cons.append({
            "type": "ineq",
            "fun": lambda x, F=F, g=g, d=d: d * d - np.sum((F @ x + g) ** 2),
            "jac": lambda x, F=F, g=g: -2.0 * F.T @ (F @ x + g),
        })
    if program.n_in:
        cons.append({"type": "ineq", "fun": lambda x: program.h - program.G @ x,
                     "jac": lambda x: -program.G})
    if program.n_eq:
        cons.append({"type": "eq", "fun": lambda x: program.A @ x - program.b,
                     "jac": lambda x: program.A})
    bounds = [(lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
              for lo, hi in zip(program.lb, program.ub, strict=True)]
    res = minimize(lambda x: 0.5 * x @ P @ x + q @ x, np.zeros(program.nv),
                   jac=lambda x: P @ x + q, constraints=cons, bounds=bounds, method="SLSQP",
                   options={"ftol": 1e-15, "maxiter": 500})
    x = np.asarray(res.x, float)
    assert program.residual(x) <= 1e-8 * program.rhs_scale(), (res.message, x)
    return SimpleNamespace(status=Status.optimal, x=x, objective=float(0.5 * x @ P @ x + q @ x))


# --------------------------------------------------------------------------- a Solution's extras
# The fields a Solution carries beyond its point and its three figures (pcbfopt's checks, the
# solver's own output, the step's).
EXTRAS = ("duals_recovered", "verdict", "kkt_residual", "farkas", "iterations", "polished",
          "solver_output", "facets", "program_build_s", "fast_path", "empty", "tight",
          "verification", "sampled")


def extras(sol, skip=()) -> dict:
    """The extras ``sol`` has (None fields and a False ``fast_path`` left out), JSON-ready, so
    that two Solutions can be compared on what they recorded."""
    d = sol.to_dict()
    return {k: d[k] for k in EXTRAS
            if k not in skip and d[k] is not None and not (k == "fast_path" and not d[k])}
