"""Dual recovery: multipliers for a primal point when a backend returns none usable
(method.md §5.6).

:meth:`pcbfopt.program.solution.Solution.from_backend` calls :func:`recover` when the backend's
duals
are missing, malformed or fail the dual-residual or gap check while the primal residual
passes. The duals are the least-squares solution of stationarity on the active set,

.. math::

    \\min_{w}\\ ‖P x + q + M_\\mathcal{A}^T w‖_2 \\quad\\text{s.t.}\\quad w_i ≥ 0
    \\ \\text{(inequalities, bounds, cones)},\\ w_i \\text{ free (equalities)},

solved by :func:`scipy.optimize.lsq_linear` (BVLS, exact for these few columns). The active
set is every equality row, every inequality or finite bound whose slack is ≤
``ACTIVE_TOL · rhs_scale``, and every cone whose point ``s = (s0, s1) = (cᵀx + d, F x + g)``
lies on the boundary away from the apex (``s0 − ‖s1‖ ≤ ACTIVE_TOL · rhs_scale`` and
``s0 > ACTIVE_TOL · rhs_scale``): its complementary multiplier is ``α (s0, −s1)``, α ≥ 0, one
scalar per cone (its column ``−α (c s0 − Fᵀ s1)`` of the stationarity map). A cone at its apex
(any multiplier of the dual cone is complementary) is not recovered: :func:`recover` returns
None and the answer stays ``inaccurate``.

The recovered duals are then judged by the same three checks as a backend's own; recovery
never makes a wrong x pass (the gap and dual residual of *any* duals bound x's objective
error by weak duality), it only rescues a right x whose backend gave no usable duals.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pcbfopt.program.cone import Program

__all__ = ["ACTIVE_TOL", "recover"]

ACTIVE_TOL = 1e-5
"""A constraint is active for the recovery when its slack is ≤ ACTIVE_TOL · rhs_scale (ten
times the primal tolerance: an answer that passes the primal check within OPTIMAL_TOL has
its active rows well inside, and an inactive row wrongly taken gets a multiplier only if
stationarity needs it — the gap check then rejects it)."""


def recover(program: Program, x: np.ndarray) -> dict | None:
    """Duals of ``program`` at ``x`` (finite, shape (nv,)) by least squares on the active set.

    Returns pcbfopt's dual dict (the sign convention of :attr:`Solution.y`), or None when a
    cone is active at its apex or the least-squares solver fails.
    """
    from scipy.optimize import lsq_linear

    E, r, K, k, spans, Z, w0, w1, big, me, sa = program._form or program._vform()
    nv = program.nv
    tau = ACTIVE_TOL * program.rhs_scale()
    s = r - E @ x
    # rows of infinite bounds are zero rows of E (slack 1): never active
    act = np.flatnonzero((s <= tau) & np.abs(E).any(axis=1))
    cols = [program.A.T, E[act].T]
    lo = [np.full(me, -np.inf), np.zeros(act.size)]
    sv = K @ x + k
    cone_cols: list[np.ndarray | None] = []
    for o, o1, o2 in spans:
        s0, s1 = float(sv[o]), sv[o1:o2]
        if s0 - float(np.linalg.norm(s1)) > tau:
            cone_cols.append(None)  # strictly inside: multiplier 0
            continue
        if s0 <= tau:
            return None  # at the apex: not one ray of multipliers
        lam = np.concatenate(([s0], -s1))
        cone_cols.append(lam)
    kcols = [(-K[o:o2].T @ lam) for (o, _, o2), lam in zip(spans, cone_cols, strict=True)
             if lam is not None]
    if kcols:
        cols.append(np.column_stack(kcols))
        lo.append(np.zeros(len(kcols)))
    M = np.hstack(cols)
    target = -(program.P @ x + program.q)
    if M.shape[1]:
        try:
            out = lsq_linear(M, target, bounds=(np.concatenate(lo), np.inf), method="bvls")
        except (ValueError, np.linalg.LinAlgError):
            return None
        if not np.isfinite(out.x).all():
            return None
        w = out.x
    else:
        w = np.zeros(0)
    v = np.zeros(w1 - w0)
    v[act] = w[me:me + act.size]
    m_in = program.n_in
    alphas = iter(w[me + act.size:].tolist())
    soc = []
    for (o, _, o2), col in zip(spans, cone_cols, strict=True):
        soc.append(np.zeros(o2 - o) if col is None else next(alphas) * col)
    return {"eq": w[:me].copy(), "ineq": v[:m_in].copy(), "ub": v[m_in:m_in + nv].copy(),
            "lb": v[m_in + nv:].copy(), "soc": soc}
