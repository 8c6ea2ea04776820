"""The summary of one closed-loop run (method.md §9.1): what a log says about privacy and tracking.

:func:`summarise` turns the per-step log of :func:`pcbfopt.experiments.simulate.simulate` into
the run's figures (exact KL at t* and at the end, the goal error, the freeze and inference
times, the envelope, the privacy modes' claims: the fraction of steps certified or verified and
of their events b(z_{k+1}) ≥ level); :func:`freeze_time` and :func:`time_to_inference` are the
diagnostics it uses, public for the plots and the demo. Moved out of ``simulate`` to keep each
module to one job (and under the 900-line rule); ``simulate`` re-exports the three names.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.params import check_positive

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["freeze_time", "summarise", "time_to_inference"]


# --------------------------------------------------------------------------- diagnostics
def freeze_time(
    t: np.ndarray, neff_distinct_: np.ndarray, *, threshold: float = 1.5, min_steps: int = 10
) -> float | None:
    """When the observer froze: the first t_k from which N_eff over distinct θ stays below
    ``threshold`` to the end of the run, for at least ``min_steps`` rows; None if it never did.

    N_eff over distinct θ < 1.5 means one intent holds essentially all the mass (distinct θ = 1
    gives exactly 1); with the paper's resampling such a belief never moves again (method.md §2).
    """
    nd = np.asarray(neff_distinct_, dtype=np.float64)
    low = nd < threshold
    if nd.size == 0 or not low[-1]:
        return None
    # start of the final run of True values
    idx = np.flatnonzero(~low)
    start = 0 if idx.size == 0 else int(idx[-1]) + 1
    if nd.size - start < min(min_steps, nd.size):
        return None
    return float(t[start])


def time_to_inference(
    t: np.ndarray,
    err_x: np.ndarray,
    tol_x: float,
    *,
    err_r: np.ndarray | None = None,
    tol_r: float | None = None,
    err_t: np.ndarray | None = None,
    tol_t: float | None = None,
) -> float | None:
    """First t_k from which the observer's estimate stays within tolerance of θ* to the end.

    Within tolerance at row k: ‖x̂_goal,k − x*‖ ≤ tol_x and, when given, |r̂_k − r*| ≤ tol_r and
    |t̂_k − t*| ≤ tol_t. None if the estimate is not within tolerance at the last row.
    """
    ok = np.asarray(err_x) <= tol_x
    if tol_r is not None and err_r is not None:
        ok &= np.asarray(err_r) <= tol_r
    if tol_t is not None and err_t is not None:
        ok &= np.asarray(err_t) <= tol_t
    if ok.size == 0 or not ok[-1]:
        return None
    idx = np.flatnonzero(~ok)
    start = 0 if idx.size == 0 else int(idx[-1]) + 1
    return float(np.asarray(t)[start])


def _nanlast(a: np.ndarray) -> float:
    f = np.flatnonzero(np.isfinite(a))
    return float(a[f[-1]]) if f.size else float("nan")


def _at_time(t: np.ndarray, a: np.ndarray, when: float) -> float:
    """Value of ``a`` at the last finite row with t ≤ when (+1e-9)."""
    m = (np.asarray(t) <= when + 1e-9) & np.isfinite(a)
    f = np.flatnonzero(m)
    return float(a[f[-1]]) if f.size else float("nan")


def summarise(
    log: dict[str, np.ndarray],
    sc: Scenario,
    *,
    tol_x: float | None = None,
    tol_r: float | None = None,
    tol_t: float | None = None,
    freeze_threshold: float = 1.5,
    freeze_min_steps: int = 10,
) -> dict[str, Any]:
    """Summary of one run's log (method.md §9.1).

    Parameters
    ----------
    tol_x : tolerance on the goal estimate ‖x̂ − x*‖ for time-to-inference; default r* (the
        estimate lies inside the goal ball).
    tol_r, tol_t : optional tolerances on |r̂ − r*|, |t̂ − t*| (None: not required).
    freeze_threshold, freeze_min_steps : see :func:`freeze_time`.

    Returns
    -------
    dict with ``time_to_inference`` (s, or None), ``goal_err_0``, ``goal_err_end``,
    ``H_lower_0``/``_tstar``/``_end`` (the scenario's bound), ``exact_kl_0``/``_tstar``/``_end``
    (last measured value)/``_mean``, ``goal_reached_by_tstar`` (‖x_k − x*‖ ≤ r* for some
    t_k ≤ t*), ``goal_reached_time``, ``final_dist``, ``envelope_kept`` (‖x_k − x_q(t_k)‖ ≤ ϱ(t_k)
    at every row, 1e-9 slack), ``envelope_max_excess``, ``feasible_fraction`` (program steps
    solved optimal, None for baselines), ``fallback_steps``, ``froze``, ``froze_at``,
    ``distinct_end``, ``neff_distinct_end``, ``resamplings``, and the claim's fractions of
    :func:`_claim_summary` (``event_fraction``, ``certified_fraction``, ``verified_fraction``,
    ``event_fraction_claimed``, ``claimed_steps``, ``p_lo_median``).
    """
    t = log["t"]
    n = sc.n
    xs = sc.task.x
    x = np.column_stack([log[f"x{i}"] for i in range(n)])
    dist = np.linalg.norm(x - xs, axis=1)
    tol_x = sc.task.r if tol_x is None else check_positive("tol_x", tol_x)
    err_r = np.abs(log["r_est"] - sc.task.r)
    err_t = np.abs(log["t_est"] - sc.task.t)
    tstar = sc.task.t
    by_tstar = (t <= tstar + 1e-9) & (dist <= sc.task.r)
    reached = np.flatnonzero(dist <= sc.task.r)
    excess = log["track_err"] - log["rho"]
    decided = np.isfinite(log["u0"])
    used = log["controller_used"]
    is_prog = np.array([c in ("program", "fallback") for c in used]) & decided
    fro = freeze_time(
        t, log["neff_distinct"], threshold=freeze_threshold, min_steps=freeze_min_steps
    )
    kl = log["exact_kl"]
    return {
        "steps": int(t.size - 1),
        "time_to_inference": time_to_inference(
            t, log["goal_err"], tol_x, err_r=err_r, tol_r=tol_r, err_t=err_t, tol_t=tol_t
        ),
        "tol_x": float(tol_x),
        "goal_err_0": float(log["goal_err"][0]),
        "goal_err_tstar": _at_time(t, log["goal_err"], tstar),
        "goal_err_end": float(log["goal_err"][-1]),
        "H_lower_0": float(log["H_lower"][0]),
        "H_lower_tstar": _at_time(t, log["H_lower"], tstar),
        "H_lower_end": float(log["H_lower"][-1]),
        "exact_kl_0": float(kl[0]),
        "exact_kl_tstar": _at_time(t, kl, tstar),
        "exact_kl_end": _nanlast(kl),
        "exact_kl_mean": float(np.nanmean(kl)) if np.any(np.isfinite(kl)) else float("nan"),
        "goal_reached_by_tstar": bool(np.any(by_tstar)),
        "goal_reached_time": float(t[reached[0]]) if reached.size else None,
        "final_dist": float(dist[-1]),
        "envelope_kept": bool(np.all(excess <= 1e-9)),
        "envelope_max_excess": float(np.max(excess)),
        "feasible_fraction": (
            float(np.mean(log["feasible"][is_prog] > 0.5)) if np.any(is_prog) else None
        ),
        "fallback_steps": int(np.nansum(log["fallback"][decided])),
        "froze": fro is not None,
        "froze_at": fro,
        "distinct_end": int(log["distinct"][-1]),
        "neff_distinct_end": float(log["neff_distinct"][-1]),
        "resamplings": int(np.nansum(log["resampled"])),
        **_claim_summary(log, decided),
    }


def _claim_summary(log: dict[str, np.ndarray], decided: np.ndarray) -> dict[str, Any]:
    """The claim's fractions over the decided steps (method.md §6): ``event_fraction`` (b(z_{k+1}) ≥
    level), ``certified_fraction`` / ``verified_fraction`` (None where the mode claims none),
    ``event_fraction_claimed`` (the event on the certified or verified steps; None if none),
    ``claimed_steps``, ``p_lo_median`` (verified steps)."""
    out: dict[str, Any] = {}
    ev = log.get("event")
    if ev is None:
        return out
    ok = decided & np.isfinite(ev)
    out["event_fraction"] = float(np.mean(ev[ok] > 0.5)) if np.any(ok) else None
    claimed = np.zeros_like(decided)
    for name in ("certified", "verified"):
        c = log[name]
        has = decided & np.isfinite(c)
        out[f"{name}_fraction"] = float(np.mean(c[has] > 0.5)) if np.any(has) else None
        claimed |= has & (c > 0.5)
    out["claimed_steps"] = int(np.sum(claimed))
    out["event_fraction_claimed"] = (
        float(np.mean(ev[claimed] > 0.5)) if np.any(claimed) else None)
    plo = log["p_lo"][decided & (log["verified"] > 0.5)]
    out["p_lo_median"] = float(np.median(plo)) if plo.size else None
    return out


# --------------------------------------------------------------------------- helpers
