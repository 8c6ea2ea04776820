"""Certificates of primal infeasibility (Farkas vectors), found by anyone, checked by pcbfopt.

A backend's "infeasible" is its own word; pcbfopt says ``infeasible`` only with a certificate
that its own arithmetic (numpy, below) has checked. The registry
(:meth:`pcbfopt.solvers.Solver.solve`) and the per-step fast path call :func:`certify` when a
backend returns no solution.

Derivation
----------
Write the constraints of a :class:`~pcbfopt.program.cone.Program` in one stacked cone form
``s = β_vec − M x ∈ K`` with the rows

====================  ==================  ===================  ==========================
block                 rows of ``M``       ``β_vec``            cone of ``s``
====================  ==================  ===================  ==========================
equalities            ``A``               ``b``                {0}
inequalities          ``G``               ``h``                ≥ 0
finite upper bounds   ``e_jᵀ``            ``ub_j``             ≥ 0
finite lower bounds   ``−e_jᵀ``           ``−lb_j``            ≥ 0
cone i                ``−[c_iᵀ; F_i]``    ``[d_i; g_i]``       second-order cone
====================  ==================  ===================  ==========================

(cone i is ``(c_iᵀx + d_i, F_i x + g_i) ∈ SOC``, i.e. ``‖F_i x + g_i‖ ≤ c_iᵀx + d_i``). Take
multipliers ``u = (y, z, w_ub, w_lb, λ_1, …) ∈ K*`` — ``y`` free, ``z, w ≥ 0``, each
``λ_i = (t_i, v_i)`` with ``‖v_i‖ ≤ t_i`` (the second-order cone is self-dual). For every
feasible x, ``uᵀs ≥ 0`` term by term, so with

    r = Mᵀu = Aᵀy + Gᵀz + w_ub − w_lb − Σ_i (t_i c_i + F_iᵀ v_i),
    β = β_vecᵀu = bᵀy + hᵀz + ubᵀw_ub − lbᵀw_lb + Σ_i (t_i d_i + v_iᵀ g_i),

every feasible x satisfies ``rᵀx ≤ β``. (``r`` is the constraint part of the stationarity
condition in the sign convention of :attr:`pcbfopt.program.solution.Solution.y`, and the multipliers
are stored in that dict layout.) If ``r = 0`` and ``β < 0`` this is ``0 ≤ β < 0``: no x exists.

With ``r ≠ 0`` (every solver's vector is approximate) the certificate proves less. Split the
variables into those whose bounds bound ``r_j x_j`` from below (``r_j > 0`` and ``lb_j``
finite, ``r_j < 0`` and ``ub_j`` finite, or ``r_j = 0``) — their sum is at least
``m_B = Σ_j min(r_j lb_j, r_j ub_j)`` on the box — and the rest ``U``. A feasible x then has
``m_B − ‖x_U‖∞ ‖r_U‖₁ ≤ rᵀx ≤ β``, so, when the gap ``m_B − β`` is positive, it has

    ‖x‖∞ ≥ X = (m_B − β) / ‖r_U‖₁                 (X = ∞ when r_U = 0: an exact proof).

:func:`check` computes ``r``, ``β`` and ``m_B`` in floating point and widens each by a bound on
its rounding error (``γ_m = m·u/(1 − m·u)`` times the sums of absolute values, Higham §3.1),
so X is a lower bound of the exact X of the vector as given. It accepts when the gap is
positive and ``X ≥ X_LIMIT · x_scale`` with ``x_scale = rhs_scale / min(1, a_min)``
(``a_min`` the smallest nonzero ∞-norm of a row of ``M``): a feasible point would have to be a
million times beyond the size the data suggest. The multipliers' signs and cone membership are
checked as given (nothing is clipped in the check).

Finding one (:func:`certify`): the backend's own certificate when it gives one (clarabel's
``z`` on ``PrimalInfeasible``, OSQP's ``prim_inf_cert``), cleaned (negative parts of sign-
constrained multipliers set to 0, cone multipliers lifted into the cone) and checked; else, for
a cone-free program, a phase-1 QP on DAQP when it is installed (``min t + ε/2 (‖x‖² + t²)`` s.t.
``Gx − t ≤ h``, ``Ax = b``, the bounds hard; its multipliers are a certificate when ``t > 0``),
then the LP ``min β`` s.t. ``r = 0``, ``y ∈ [−1, 1]``, ``z, w ∈ [0, 1]`` (scipy's HiGHS); for a
program with cones the same program as an SOCP on clarabel (``λ_i ∈ SOC``, ``t_i ≤ 1``). The box
keeps these bounded; their optimum is < 0 exactly when the program is infeasible (strongly:
a weakly infeasible conic program has no certificate, and is reported ``error``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.program.cone import Program

__all__ = ["FarkasCertificate", "check", "certify", "trivial", "X_LIMIT"]

X_LIMIT = 1e6
"""A certificate with ``r ≠ 0`` is accepted when ``X ≥ X_LIMIT · x_scale`` (module docstring)."""

_EPS = np.finfo(float).eps / 2  # unit roundoff u
_PHASE1_EPS = 1e-8
_PHASE1_CACHE: dict[tuple, tuple] = {}
_INF1 = np.array([np.inf])
_NINF1 = np.array([-np.inf])


@dataclass(frozen=True)
class FarkasCertificate:
    """A certificate of primal infeasibility and pcbfopt's verdict on it.

    Attributes
    ----------
    multipliers : dict or None — ``{"eq", "ineq", "lb", "ub", "soc"}`` as in
        :attr:`pcbfopt.program.solution.Solution.y` (None when nothing was found).
    r_norm : float — ``‖r‖₁`` of ``r = Mᵀu`` (module docstring), computed by pcbfopt.
    rhs : float — the combined right-hand side ``β`` (< 0 for a certificate).
    gap : float — ``m_B − β`` less its rounding bound (> 0 for a certificate).
    X : float — no feasible x has ``‖x‖∞ < X`` (``inf``: an exact contradiction).
    x_limit : float — the X needed for acceptance (``X_LIMIT · x_scale``).
    source : str — ``"backend"``, ``"phase1"`` (DAQP), ``"lp"`` (HiGHS), ``"socp"``
        (clarabel), ``"bounds"`` (lb > ub) or ``""``.
    verified : bool — True when the check passed.
    message : str — what was found or why it was rejected.
    """

    multipliers: dict | None
    r_norm: float
    rhs: float
    gap: float
    X: float
    x_limit: float
    source: str
    verified: bool
    message: str

    def as_dict(self) -> dict:
        """A JSON-friendly dict (lists of floats; ``X`` None when infinite)."""
        mult = None
        if self.multipliers is not None:
            mult = {k: ([np.asarray(v, dtype=float).tolist() for v in self.multipliers[k]]
                        if k == "soc" else np.asarray(self.multipliers[k], dtype=float).tolist())
                    for k in ("eq", "ineq", "lb", "ub", "soc")}
        return {"verified": self.verified, "source": self.source, "rhs": _num(self.rhs),
                "r_norm": _num(self.r_norm), "gap": _num(self.gap),
                "X": None if self.X == math.inf else _num(self.X),
                "x_limit": _num(self.x_limit), "message": self.message, "multipliers": mult}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _stack(program: Program) -> tuple:
    """``(M, β_vec, |M|, spans, lbi, ubi, x_limit)`` of the module docstring, cached."""
    hit = program._farkas_stack
    if hit is not None:
        return hit
    nv = program.nv
    ubi = np.flatnonzero(np.isfinite(program.ub))
    lbi = np.flatnonzero(np.isfinite(program.lb))
    eye = np.eye(nv)
    blocks = [program.A, program.G, eye[ubi], -eye[lbi]]
    rhs = [program.b, program.h, program.ub[ubi], -program.lb[lbi]]
    spans = []
    o = program.n_eq + program.n_in + ubi.size + lbi.size
    for cone in program.cones:
        blocks.append(-np.vstack((cone.c[None, :], cone.F)))
        rhs.append(np.concatenate(([cone.d], cone.g)))
        spans.append((o, o + 1 + cone.k))
        o += 1 + cone.k
    M = np.vstack(blocks)
    bvec = np.concatenate(rhs)
    absM = np.abs(M)
    rown = absM.max(axis=1) if M.shape[0] else np.zeros(0)
    nz = rown[rown > 0]
    a_min = min(1.0, float(nz.min())) if nz.size else 1.0
    x_limit = X_LIMIT * program.rhs_scale() / a_min
    hit = (M, bvec, absM, tuple(spans), lbi, ubi, x_limit)
    program._farkas_stack = hit
    return hit


_ABS_CACHE: dict[int, tuple] = {}


def _abs_rows(M: np.ndarray) -> tuple[np.ndarray, float]:
    """``(|M|, smallest nonzero row ∞-norm or inf)``; cached by identity for a read-only M
    (a step-program builder passes the same constant G at every step)."""
    hit = _ABS_CACHE.get(id(M))
    if hit is not None and hit[0] is M:
        return hit[1], hit[2]
    aM = np.abs(M)
    rn = aM.max(axis=1) if M.shape[0] and M.shape[1] else np.zeros(0)
    nz = rn[rn > 0]
    amin = float(nz.min()) if nz.size else math.inf
    if not M.flags.writeable:
        if len(_ABS_CACHE) >= 256:
            _ABS_CACHE.clear()
        _ABS_CACHE[id(M)] = (M, aM, amin)  # keeps M alive: its id is not reused
    return aM, amin


def _parts(program: Program, mult: dict) -> tuple | str:
    """``(eq, ineq, lb, ub, soc)`` of ``mult`` as float arrays, or why they are malformed."""
    nv = program.nv
    try:
        eq, ineq, lb, ub = (np.asarray(mult[k], dtype=float).reshape(-1)
                            for k in ("eq", "ineq", "lb", "ub"))
        soc = [np.asarray(v, dtype=float).reshape(-1) for v in mult["soc"]]
    except (KeyError, TypeError, ValueError) as exc:
        return f"malformed multipliers ({type(exc).__name__}: {exc})"
    for k, v, n in (("eq", eq, program.n_eq), ("ineq", ineq, program.n_in), ("lb", lb, nv),
                    ("ub", ub, nv)):
        if v.shape != (n,):
            return f"multipliers[{k!r}] has shape {v.shape}: expected ({n},)"
    if len(soc) != len(program.cones) or any(
            v.shape != (c.k + 1,) for v, c in zip(soc, program.cones, strict=False)):
        return "multipliers['soc'] does not match the program's cones"
    return eq, ineq, lb, ub, soc


def _reject(mult: Any, x_limit: float, source: str, why: str, r: float = math.nan,
            beta: float = math.nan, gap: float = math.nan, X: float = 0.0) -> FarkasCertificate:
    return FarkasCertificate(mult, r, beta, gap, X, x_limit, source, False, why)


def check(program: Program, multipliers: dict, source: str = "") -> FarkasCertificate:
    """Check a candidate certificate of ``program``'s infeasibility in pcbfopt's arithmetic.

    Nothing is clipped: a negative ``ineq``/``lb``/``ub`` entry, a nonzero multiplier on an
    infinite bound or a cone multiplier outside the second-order cone rejects the vector.
    Returns the :class:`FarkasCertificate` with ``verified`` True when ``u ∈ K*``, the gap
    ``m_B − β`` (less rounding) is positive and ``X ≥ x_limit`` (module docstring). The sums
    are formed block by block (``Aᵀy + Gᵀz + w_ub − w_lb − Σ …``), never as a stacked matrix.
    """
    if not isinstance(program, Program):
        raise ParameterError.of("program", type(program).__name__, "a pcbfopt Program")
    A, G, lbv, ubv = program.A, program.G, program.lb, program.ub
    aA, amin_a = _abs_rows(A)
    aG, amin_g = _abs_rows(G)
    amin = min(amin_a, amin_g)  # (a bound's row e_j has norm 1: in the min(1, ·) below)
    cones = program.cones
    aF, ball = [], []
    for c in cones:
        a, am = _abs_rows(c.F)
        aF.append(a)
        ball.append(not c.c.any())
        amin = min(amin, am, math.inf if ball[-1] else float(np.abs(c.c).max()))
    x_limit = X_LIMIT * program.rhs_scale() / min(1.0, amin)
    parts = _parts(program, multipliers)
    if isinstance(parts, str):
        return _reject(None, x_limit, source, parts)
    eq, ineq, lb, ub, soc = parts
    inf = math.inf
    # u ∈ K* (as given: nothing clipped) and the bounds' part of β, in Python floats (the
    # per-variable work: nv is small); Σ|terms| alongside for the rounding bound
    beta = abeta = 0.0
    lbl, ubl = lbv.tolist(), ubv.tolist()
    for j, (wu, wl, uj, lj) in enumerate(zip(ub.tolist(), lb.tolist(), ubl, lbl,
                                             strict=True)):
        if not (wu >= 0.0 and wl >= 0.0):  # nan fails too
            return _reject(multipliers, x_limit, source,
                           f"multipliers['ub'/'lb'][{j}] = ({wu:.3g}, {wl:.3g}): expected ≥ 0")
        if wu:
            if uj == inf:
                return _reject(multipliers, x_limit, source,
                               f"multipliers['ub'][{j}] = {wu:.3g} on the infinite bound")
            beta += uj * wu
            abeta += abs(uj * wu)
        if wl:
            if lj == -inf:
                return _reject(multipliers, x_limit, source,
                               f"multipliers['lb'][{j}] = {wl:.3g} on the infinite bound")
            beta -= lj * wl
            abeta += abs(lj * wl)
    if ineq.size and not ineq.min() >= 0.0:  # nan fails too
        return _reject(multipliers, x_limit, source,
                       f"multipliers['ineq'] has a negative (or nan) entry {ineq.min():.3g}")
    socl = [v.tolist() for v in soc]
    for j, v in enumerate(socl):
        if not (math.isfinite(v[0]) and v[0] >= math.hypot(*v[1:]) * (1.0 + (len(v) + 1) * _EPS)):
            return _reject(multipliers, x_limit, source,
                           f"cone multiplier {j} is outside the second-order cone")
    # r = Aᵀy + Gᵀz + w_ub − w_lb − Σ (t c + Fᵀv) and β, each with the sum of |terms| for
    # the rounding bound γ_m · Σ|terms| (m terms per entry at most); a nan or inf multiplier
    # makes r or β non-finite, which rejects below
    r = ub - lb
    ar = np.abs(ub) + np.abs(lb)  # (= ub + lb for a valid u; the bound must not rely on it)
    if eq.size:
        r += A.T @ eq
        aeq = np.abs(eq)
        ar += aA.T @ aeq
        beta += float(program.b @ eq)
        abeta += float(np.abs(program.b) @ aeq)
    if ineq.size:
        r += G.T @ ineq
        aineq = np.abs(ineq)
        ar += aG.T @ aineq
        beta += float(program.h @ ineq)
        abeta += float(np.abs(program.h) @ aineq)
    for c, a, isball, v, vl in zip(cones, aF, ball, soc, socl, strict=True):
        t, w = vl[0], v[1:]
        r -= c.F.T @ w
        ar += a.T @ np.abs(w)
        if not isball:
            r -= t * c.c
            ar += t * np.abs(c.c)
        beta += t * c.d
        abeta += abs(t * c.d)
        for gi, wi in zip(c.g.tolist(), vl[1:], strict=True):
            beta += gi * wi
            abeta += abs(gi * wi)
    m = eq.size + ineq.size + 2 * program.nv + sum(v.size for v in soc)
    gam = 2.0 * m * _EPS / (1.0 - m * _EPS)  # γ_m, doubled for the bound's own rounding
    ebeta = gam * abeta
    # m_B: the least r_j x_j over lb_j ≤ x_j ≤ ub_j and r_j's rounding interval [lo, hi]
    # (a zero coefficient times an infinite bound contributes 0); U: the unbounded ones
    mB = amB = rU = rnorm = 0.0
    for rj, aj, lj, uj in zip(r.tolist(), ar.tolist(), lbl, ubl, strict=True):
        ej = gam * aj
        if not (math.isfinite(rj) and math.isfinite(ej)):
            return _reject(multipliers, x_limit, source, "multipliers are not finite")
        rnorm += abs(rj)
        low = inf
        for a in (rj - ej, rj + ej):
            for x in (lj, uj):
                p = 0.0 if a == 0.0 else a * x
                if p < low:
                    low = p
        if low == -inf:
            rU += abs(rj) + ej
        else:
            mB += low
            amB += abs(low)
    gap = mB - 2.0 * program.nv * _EPS * amB - beta - ebeta
    if not gap > 0:
        return _reject(multipliers, x_limit, source,
                       f"no contradiction: combined rhs {beta:.3g} does not fall below the "
                       f"bound {mB:.3g} of rᵀx on the box (rounding included)", rnorm, beta,
                       gap)
    X = math.inf if rU == 0.0 else gap / rU
    if not X >= x_limit:
        return _reject(multipliers, x_limit, source,
                       f"too weak: proves only ‖x‖∞ ≥ {X:.3g} < {x_limit:.3g}", rnorm, beta,
                       gap, X)
    what = "every x (exact)" if X == math.inf else f"every x with ‖x‖∞ < {X:.3g}"
    return FarkasCertificate(multipliers, rnorm, beta, gap, X, x_limit, source, True,
                             f"Farkas certificate ({source or 'given'}): rᵀx ≤ {beta:.3g} "
                             f"is violated by {what} within the bounds")


def trivial(program: Program) -> FarkasCertificate:
    """The certificate of ``lb_j > ub_j``: ``w_ub = w_lb = e_j`` (``r = 0``, β = ub_j − lb_j)."""
    j = int(np.argmax(program.lb - program.ub))
    e = np.zeros(program.nv)
    e[j] = 1.0
    mult = {"eq": np.zeros(program.n_eq), "ineq": np.zeros(program.n_in), "lb": e, "ub": e,
            "soc": [np.zeros(c.k + 1) for c in program.cones]}
    return check(program, mult, "bounds")


def _clean(program: Program, mult: dict) -> dict:
    """A solver's vector made sign-correct: negative parts of z, w dropped, zero on infinite
    bounds, each cone multiplier lifted to ``t = max(t, ‖v‖(1 + 8u(k+2)))``."""
    ub = np.maximum(np.asarray(mult["ub"], dtype=float), 0.0)
    lb = np.maximum(np.asarray(mult["lb"], dtype=float), 0.0)
    ub[program.ub == math.inf] = 0.0
    lb[program.lb == -math.inf] = 0.0
    soc = []
    for v in mult["soc"]:
        v = np.array(v, dtype=float)
        if v.size:
            vl = v.tolist()
            v[0] = max(vl[0], math.hypot(*vl[1:]) * (1.0 + 8 * _EPS * (v.size + 2)))
        soc.append(v)
    return {"eq": np.asarray(mult["eq"], dtype=float),
            "ineq": np.maximum(np.asarray(mult["ineq"], dtype=float), 0.0),
            "lb": lb, "ub": ub, "soc": soc}


def _unflat(program: Program, u: np.ndarray, lbi: np.ndarray, ubi: np.ndarray) -> dict:
    nv = program.nv
    o = np.cumsum([0, program.n_eq, program.n_in, ubi.size, lbi.size])
    ub = np.zeros(nv)
    ub[ubi] = u[o[2]:o[3]]
    lb = np.zeros(nv)
    lb[lbi] = u[o[3]:o[4]]
    soc, p = [], int(o[4])
    for c in program.cones:
        soc.append(u[p:p + c.k + 1].copy())
        p += c.k + 1
    return {"eq": u[o[0]:o[1]].copy(), "ineq": u[o[1]:o[2]].copy(), "lb": lb, "ub": ub,
            "soc": soc}


def _phase1(program: Program) -> dict | str:
    """Multipliers of DAQP's phase-1 QP ``min t + ε/2(‖x‖² + t²)`` s.t. ``Gx − t ≤ h``,
    ``Ax = b``, ``lb ≤ x ≤ ub`` (cone-free programs): stationarity gives
    ``Aᵀy + Gᵀz + w_ub − w_lb = −εx`` and ``1ᵀz = 1 + εt``; when ``t > 0`` they are a
    certificate with ``r = −εx``."""
    try:
        import daqp
    except ImportError:
        return "daqp not installed"
    nv, me, mi = program.nv, program.n_eq, program.n_in
    if mi == 0:
        return "no inequality rows to relax"
    n1 = nv + 1
    A, G = program.A, program.G
    hit = _PHASE1_CACHE.get((id(A), id(G)))
    if hit is not None and hit[0] is A and hit[1] is G:
        H, f, Mrows, sense, minf = hit[2]
    else:
        H = np.eye(n1) * _PHASE1_EPS
        f = np.zeros(n1)
        f[nv] = 1.0
        Mrows = np.zeros((me + mi, n1))
        Mrows[:me, :nv] = A
        Mrows[me:, :nv] = G
        Mrows[me:, nv] = -1.0
        sense = np.zeros(n1 + me + mi, dtype=np.int32)
        sense[n1:n1 + me] = 5
        minf = np.full(mi, -np.inf)
        if not (A.flags.writeable or G.flags.writeable):  # kept alive: ids not reused
            if len(_PHASE1_CACHE) >= 64:
                _PHASE1_CACHE.clear()
            _PHASE1_CACHE[(id(A), id(G))] = (A, G, (H, f, Mrows, sense, minf))
    bu = np.concatenate((program.ub, _INF1, program.b, program.h))
    bl = np.concatenate((program.lb, _NINF1, program.b, minf))
    try:  # (DAQP does not write to its arguments; the sense flags are copied)
        x, _f, flag, info = daqp.solve(H, f, Mrows, bu, bl, sense.copy(), primal_tol=1e-12)
    except Exception as exc:  # noqa: BLE001 - a failure here is "not found"
        return f"phase 1 (DAQP) raised {type(exc).__name__}: {exc}"
    if int(flag) not in (1, 2):
        return f"phase 1 (DAQP) ended with flag {int(flag)}"
    if not x[nv] > 0:
        return f"phase 1 (DAQP): least violation t = {x[nv]:.3g} ≤ 0 (looks feasible)"
    lam = np.asarray(info["lam"], dtype=float)
    bd = lam[:nv]
    return {"eq": lam[n1:n1 + me].copy(), "ineq": lam[n1 + me:].copy(),
            "lb": np.maximum(-bd, 0.0), "ub": np.maximum(bd, 0.0),
            "soc": []}


def _lp(program: Program) -> dict | str:
    """The certificate LP ``min β_vecᵀu`` s.t. ``Mᵀu = 0``, ``y ∈ [−1, 1]``, ``z, w ∈ [0, 1]``
    (scipy's HiGHS)."""
    from scipy.optimize import linprog

    M, bvec, _, _, lbi, ubi, _ = _stack(program)
    m = M.shape[0]
    if m == 0:
        return "no constraints"
    me = program.n_eq
    bounds = np.zeros((m, 2))
    bounds[:, 1] = 1.0
    bounds[:me, 0] = -1.0
    res = linprog(bvec, A_eq=M.T, b_eq=np.zeros(program.nv), bounds=bounds, method="highs",
                  options={"primal_feasibility_tolerance": 1e-10,
                           "dual_feasibility_tolerance": 1e-10})
    if res.status != 0 or res.x is None:
        return f"certificate LP (HiGHS): {res.message}"
    if not res.fun < 0:
        return f"certificate LP (HiGHS): min β = {res.fun:.3g} ≥ 0 (looks feasible)"
    return _unflat(program, np.asarray(res.x, dtype=float), lbi, ubi)


def _socp(program: Program) -> dict | str:
    """The certificate SOCP (the LP with ``λ_i ∈ SOC``, ``t_i ≤ 1``) on clarabel."""
    import clarabel
    from scipy.sparse import csc_matrix

    M, bvec, _, spans, lbi, ubi, _ = _stack(program)
    m, nv = M.shape
    me = program.n_eq
    nn = spans[0][0] if spans else m  # end of the sign-constrained block
    eye = np.eye(m)
    tops = [o for o, _ in spans]
    rows = [M.T, eye[:me], -eye[:me], -eye[me:nn], eye[me:nn], eye[tops]]
    rhs = [np.zeros(nv), np.ones(me), np.ones(me), np.zeros(nn - me), np.ones(nn - me),
           np.ones(len(tops))]
    cones = [clarabel.ZeroConeT(nv),
             clarabel.NonnegativeConeT(2 * me + 2 * (nn - me) + len(tops))]
    for o, e in spans:
        rows.append(-eye[o:e])
        rhs.append(np.zeros(e - o))
        cones.append(clarabel.SecondOrderConeT(e - o))
    Ac = csc_matrix(np.vstack(rows))
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_feas = s.tol_gap_abs = s.tol_gap_rel = 1e-10
    try:
        res = clarabel.DefaultSolver(csc_matrix((m, m)), bvec, Ac, np.concatenate(rhs), cones,
                                     s).solve()
    except Exception as exc:  # noqa: BLE001
        return f"certificate SOCP (clarabel) raised {type(exc).__name__}: {exc}"
    if str(res.status) not in ("Solved", "AlmostSolved"):
        return f"certificate SOCP (clarabel): {res.status}"
    if not res.obj_val < 0:
        return f"certificate SOCP (clarabel): min β = {res.obj_val:.3g} ≥ 0 (looks feasible)"
    return _unflat(program, np.asarray(res.x, dtype=float), lbi, ubi)


def certify(program: Program, candidate: dict | None = None) -> FarkasCertificate:
    """Find and check a certificate of ``program``'s infeasibility (module docstring).

    ``candidate`` is the backend's own vector in the :attr:`Solution.y` layout (or None). Tries
    it (cleaned), then DAQP's phase 1 and the HiGHS LP (cone-free programs) or the clarabel SOCP
    (programs with cones); returns the first that :func:`check` accepts, else a
    :class:`FarkasCertificate` with ``verified`` False whose message lists every attempt.
    """
    if not isinstance(program, Program):
        raise ParameterError.of("program", type(program).__name__, "a pcbfopt Program")
    if program.trivially_infeasible:
        return trivial(program)
    tried = []
    if candidate is not None:
        try:
            cand: Any = _clean(program, candidate)
        except (KeyError, TypeError, ValueError) as exc:
            cand = f"malformed ({type(exc).__name__}: {exc})"
        if isinstance(cand, dict):
            cert = check(program, cand, "backend")
            if cert.verified:
                return cert
            tried.append(f"backend's vector: {cert.message}")
        else:
            tried.append(f"backend's vector: {cand}")
    finders = [("socp", _socp)] if program.cones else [("phase1", _phase1), ("lp", _lp)]
    last = None
    for name, finder in finders:
        found = finder(program)
        if isinstance(found, str):
            tried.append(found)
            continue
        cert = check(program, _clean(program, found), name)
        if cert.verified:
            return cert
        last = cert
        tried.append(f"{name}: {cert.message}")
    msg = "; ".join(tried) or "nothing to try"
    if last is None:
        return FarkasCertificate(None, math.nan, math.nan, math.nan, 0.0,
                                 _stack(program)[6], "", False, msg)
    return FarkasCertificate(last.multipliers, last.r_norm, last.rhs, last.gap, last.X,
                             last.x_limit, last.source, False, msg)
