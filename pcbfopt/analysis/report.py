"""The one-step report of ``pcbfopt step`` (method.md §10.4, §6): the certificates, the analyser's
verdict and the solve, as one JSON-ready dict."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.lemma1 import Delta_b_at
from pcbfopt.pcbf.theorem2 import alpha_thm2
from pcbfopt.program.builder import _finite_or_none
from pcbfopt.program.solution import Status

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = ["TIGHT_KEYS", "VERIFICATION_KEYS", "step_report"]

#: The tight ball's keys of the report (method.md §6.3 privacy "tight"; null in the other modes).
TIGHT_KEYS = ("tight_center", "tight_radius", "tight_bracket", "tight_lower_bound",
              "tight_level", "tight_Delta_r", "tight_conditional_on_y0", "tight_evaluations",
              "tight_seconds", "tight_reason", "tight_resampling_bound", "tight_paired")
#: The sampled check's keys of the report (method.md §6.4 privacy "sampled";
#: null in the other modes).
VERIFICATION_KEYS = ("verified", "p_hat", "p_lo", "draws", "failures", "rounds", "margin",
                     "sampled_level", "confidence", "looks", "sampled_disturbance",
                     "sampled_seconds")


def _tight_fields(tb: Any) -> dict:
    if tb is None:
        return dict.fromkeys(TIGHT_KEYS)
    return {
        "tight_center": [float(v) for v in tb.centre],
        "tight_radius": _finite_or_none(tb.radius),
        "tight_bracket": [float(tb.bracket[0]), float(tb.bracket[1])],
        "tight_lower_bound": _finite_or_none(tb.lower_bound),
        "tight_level": _finite_or_none(tb.level),
        "tight_Delta_r": _finite_or_none(tb.Delta_r),
        "tight_conditional_on_y0": bool(tb.conditional_on_y0),
        "tight_evaluations": int(tb.evaluations),
        "tight_seconds": float(tb.seconds),
        "tight_reason": tb.reason,
        "tight_resampling_bound": tb.resampling_bound,
        # b♯ and the drop paired per cell (Δ_r is then L − the paired bound): its value
        "tight_paired": None if tb.paired is None else _finite_or_none(tb.paired.value),
    }


def _verification_fields(v: dict | None) -> dict:
    if v is None:
        return dict.fromkeys(VERIFICATION_KEYS)
    return {
        "verified": bool(v["verified"]),
        "p_hat": _finite_or_none(v["p_hat"]),
        "p_lo": _finite_or_none(v["p_lo"]),
        "draws": int(v["draws"]),
        "failures": int(v["failures"]),
        "rounds": int(v["rounds"]),
        "margin": _finite_or_none(v["margin"]),
        "sampled_level": _finite_or_none(v["level"]),
        "confidence": _finite_or_none(v["confidence"]),
        "looks": int(v["looks"]),
        "sampled_disturbance": v["disturbance"],
        "sampled_seconds": _finite_or_none(v["seconds"]),
    }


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
    rng: np.random.Generator | None = None,
    time_budget: float | None = None,
) -> dict:
    """The JSON object of ``pcbfopt step`` (method.md §10.4, §6): certificates + the solve.

    The keys of :func:`~pcbfopt.pcbf.step.certificates` (its extras included), with
    ``feasible``/``reasons`` from :func:`pcbfopt.analysis.feasibility.analyse_data` (the checks
    that apply to the configured program), plus ``status``, ``u``, ``mu``, ``backend``,
    ``solve_time_s``; ``Delta_b``, ``Delta_tot`` and ``alpha_thm2`` are at the returned u (None
    when infeasible), ``privacy_radius``/``mu_interval``/``mu_max``/``envelope_radius`` those of
    the program. Privacy "tight": the :data:`TIGHT_KEYS` (the program's ball ‖p(u) − c‖ ≤
    ρ_tight); privacy "sampled" (``rng`` needed): the :data:`VERIFICATION_KEYS` of the check of
    its answer; both null in the modes they do not belong to. Values not finite are None;
    vectors are lists. The time keys: ``time_used_s`` (the whole step), ``time_budget_s``
    (``time_budget`` seconds, default the scenario's ``[solver] time_budget``; the fallback the
    scenario's ``budget_fallback``), ``budget_cut`` and
    ``outcome`` (:func:`pcbfopt.program.solve.solve_step`); a fallback's ``u`` is reported
    with ``status`` max_iter.
    """
    from pcbfopt.analysis.feasibility import analyse_data
    from pcbfopt.program.deadline import StepDeadline
    from pcbfopt.program.solve import solve_with_data

    backend = backend or sc.solver.backend
    privacy = (options or {}).get("privacy") or sc.privacy.privacy
    if privacy == "sampled" and not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, 'a numpy.random.Generator for privacy "sampled" '
                                "(its draws)")
    sol, d = solve_with_data(z, pred, sc, x, t, u_nom, options=options, solver=backend,
                             rng=rng if privacy == "sampled" else None,
                             deadline=StepDeadline(seconds=time_budget))
    ver = None if sol.verification is None else sol.verification.to_dict()
    rep = analyse_data(d, solve_box=True, thresholds=False, verification=ver)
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
        if sol.u is not None and sol.outcome in ("previous", "track"):
            u = np.asarray(sol.u, dtype=np.float64)  # the time budget's fallback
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
        farkas=None if sol.farkas is None else sol.farkas.as_dict(),
        solver_output=sol.solver_output,
        privacy=d.privacy,
        objective=d.objective,
        family=d.family,
        centre=d.centre_kind if d.privacy == "tight" else None,
        time_used_s=float(sol.time_used_s),
        time_budget_s=sol.time_budget_s,
        budget_cut=bool(sol.budget_cut),
        outcome=str(sol.outcome),
    )
    out.update(_tight_fields(d.tight))
    out.update(_verification_fields(ver))
    return out
