"""The one-step report of ``pcbfopt step`` (SPEC §G): the certificates, the analyser's verdict
and the solve, as one JSON-ready dict."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.pcbf.lemma1 import Delta_b_at
from pcbfopt.pcbf.theorem2 import alpha_thm2
from pcbfopt.program.solution import Status

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

from pcbfopt.program.builder import (
    _finite_or_none,
    scenario_settings,
    step_data,
)
from pcbfopt.program.solve import solve_data

__all__ = ["step_report"]

def step_report(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    backend: str | None = None,
    u_nom: np.ndarray | None = None,
    *,
    options: dict | None = None,
    **settings: Any,
) -> dict:
    """The JSON object of ``pcbfopt step`` (SPEC §G): certificates + the solve.

    The keys of :func:`~pcbfopt.pcbf.step.certificates` (its extras included), with
    ``feasible``/``reasons`` from :func:`pcbfopt.analysis.feasibility.analyse` (the checks that
    apply to
    the configured program), plus ``status``, ``u``, ``mu``, ``backend``, ``solve_time_s``;
    ``Delta_b``, ``Delta_tot`` and ``alpha_thm2`` are at the returned u (None when infeasible),
    ``privacy_radius``/``mu_interval``/``mu_max``/``envelope_radius`` those of the program.
    Values not finite are None; vectors are lists.
    """
    from pcbfopt.analysis.feasibility import analyse_data

    backend = backend or sc.solver.backend
    d = step_data(z, pred, sc, x, t, u_nom, **(options or {}))
    sol = solve_data(d, backend, **scenario_settings(sc, settings))
    rep = analyse_data(d, solve_box=True, thresholds=False)
    out = d.certs.to_dict()
    out["privacy_radius"] = _finite_or_none(d.rho_priv)
    out["envelope_radius"] = _finite_or_none(d.env_r)
    out["mu_max"] = _finite_or_none(d.mu_max)
    out["mu_interval"] = None if d.mu_iv is None else [float(v) for v in d.mu_iv]
    out["budget"] = _finite_or_none(d.budget)
    out["beta"] = _finite_or_none(d.beta)
    out["alpha"] = d.alpha
    out["feasible"] = rep.feasible
    out["reasons"] = list(rep.reasons)
    u = None if sol.u is None else np.asarray(sol.u, dtype=np.float64)
    if u is not None and sol.status in (Status.optimal, Status.inaccurate):
        Db = Delta_b_at(d.x + d.dt * u, d.ybar, d.psi, d.G, d.e, d.cB)
        Dtot = None if d.Delta_r is None else Db + d.Delta_r
        out["Delta_b"] = _finite_or_none(Db)
        out["Delta_tot"] = _finite_or_none(Dtot)
        out["alpha_thm2"] = _finite_or_none(alpha_thm2(Dtot, d.beta))
        out["Delta_b_at"] = "u"
    else:
        u = None
        out["Delta_b"] = out["Delta_tot"] = out["alpha_thm2"] = None
        out["Delta_b_at"] = None
    out.update(
        status=str(sol.status),
        u=None if u is None else [float(v) for v in u],
        mu=None if sol.mu is None or u is None else float(sol.mu),
        backend=sol.backend,
        solve_time_s=float(sol.solve_time_s),
        backend_status=sol.backend_status,
        primal_residual=_finite_or_none(sol.primal_residual),
        dual_residual=_finite_or_none(sol.dual_residual),
        duality_gap=_finite_or_none(sol.duality_gap),
        farkas=sol.info.get("farkas"),
        solver_output=sol.info.get("solver_output"),
        privacy=d.privacy,
        objective=d.objective,
        family=d.family,
    )
    return out
