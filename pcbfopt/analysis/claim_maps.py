"""Feasibility maps of the four claims side by side (method.md §6).

One map per claim over β (rows) × an envelope parameter (columns), as
:mod:`pcbfopt.analysis.maps`, each cell computed with that claim's own condition:

* ``"paper"`` — the certified ball of Lemma 1 as printed (c_B = 3, one Lipschitz constant,
  paper Δ_r): :func:`pcbfopt.analysis.maps.feasibility_map` with ``mode="paper",
  privacy="certified"``; the program's verdict. Not a certificate (method.md §11.2).
* ``"sound"`` — the same with the sound Δ_b (method.md §4): b(z') ≥ b(z) − budget with probability
  ≥ 1 − δ_f, conditional on y0 through Δ_r.
* ``"tight"`` — the tight ball of method.md §6.3 meets the envelope ball. With c the ball's centre
  (ȳ for ``centre = "chebyshev"``, the envelope point nearest p(u_nom) for ``"nominal"``) and
  env_r = ϱ(t_{k+1}) − d̄Δt, the two balls meet iff ρ_tight ≥ ρ_need = max(0, ‖c − x_q‖ − env_r),
  and since L(B(c, ρ + e)) is non-increasing in ρ that is (up to the certificates' gaps) the
  condition L(B(c, ρ_need + e)) − Δ_r ≥ level, level = α b(z) (budget "alpha") or b(z) − β
  (budget "beta"). The map evaluates that condition directly, one
  :func:`pcbfopt.pcbf.certify.certify_ball` per distinct ρ_need of a step (columns share it, rows
  only compare levels), instead of one bisection (:func:`pcbfopt.pcbf.tight.tight_ball`) per
  cell; a cell is feasible only where a certificate qualified. Δ_r as
  :func:`~pcbfopt.pcbf.tight.tight_ball` takes it: by default the worst case over the same ball
  (:func:`~pcbfopt.pcbf.tight.delta_r_over_ball`, unconditional), paired with b♯ per cell where
  that falls short (:func:`~pcbfopt.pcbf.drop_ball.paired_bound` with :data:`MAP_PAIR_CELLS`
  cells; the cell's L − Δ_r is then the paired bound), with ``delta_r="ball"`` the worst case
  alone, or with ``delta_r="y0"`` the step's Certificates' (conditional on y0); uncertified
  Δ_r: infeasible. ``tight_radii = K``
  computes the certificates at no more than K radii per step
  (each column takes the smallest computed radius ≥ its ρ_need: a bound over a larger ball,
  valid and conservative).
* ``"sampled"`` — the sampled program of method.md §6.4 solved and verified in that cell:
  :func:`pcbfopt.program.sampled.solve_sampled` at the cell's level and ϱ(t_{k+1}), one seeded
  generator per cell (``SeedSequence([seed, step, row, column])``), verified iff p_lo ≥ 1 − δ_f.
  Costly (K + M draws of the observer's whole step per round, per cell), so
  :func:`claims_map` maps it on a coarser grid and fewer steps when asked (``sampled_grid``,
  ``sampled_every``) and the figure says so.

Every map is a :class:`~pcbfopt.analysis.maps.FeasibilityMap` (``program`` = ``verdict`` = the
claim's condition; ``failed`` per reason; margins for one step: tight L − Δ_r − level, sampled
p_lo − (1 − δ_f)). Blocks of states run through the same joblib/Dask/resume machinery as the
analytic maps (``out=DIR`` per claim). :func:`plot_claims` draws the maps side by side, one
panel a claim, each saying what it certifies.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, TypedDict

import numpy as np

from pcbfopt.analysis.maps import (
    FeasibilityMap,
    MapGrid,
    MapRun,
    _block_means,
    _check_states,
    _digest,
    _grid,
    _run,
    _run_blocks,
    _scenario_row,
    _state_digest,
    envelope_values,
    feasibility_map,
    subgrid,
    trajectory_map,
)
from pcbfopt.errors import ParameterError
from pcbfopt.program.builder import StepData, step_data

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = ["CERTIFIES", "CLAIMS", "ClaimOptions", "claim_map", "claims_figure", "claims_map",
           "plot_claims", "sampled_cell", "subgrid"]

#: The claims of the side-by-side map, in panel order.
CLAIMS = ("paper", "sound", "tight", "sampled")

#: What a feasible cell of each claim's map certifies (the panels' subtitles).
CERTIFIES = {
    "paper": "the paper's ball as printed: no guarantee (its bound is known to be wrong)",
    "sound": "the barrier stays above the level with prob. ≥ 1−δ_f (given the observation)",
    "tight": "the barrier stays above the level with prob. ≥ 1−δ_f (certified drop over a "
             "tighter ball)",
    "sampled": "checked by sampling the observer: holds with prob. ≥ 1−δ_f, high confidence",
}

#: Options of the step builder a claim map passes through (the rest are the claims' own).
_PASS = ("mode", "bound", "objective", "family", "margin", "u_max", "alpha")


class _Axes(NamedTuple):
    """A claim map's resolved grid: the rows (α or β values, ``row_axis``), the columns' axis and
    values, and the budget the rows' levels follow."""

    rows: np.ndarray
    row_axis: str
    axis: str
    values: np.ndarray
    budget: str


class _ClaimOpts(TypedDict):
    """The tight and sampled claims' own options of :func:`claim_map` (checked there)."""

    centre: str
    cert_tol: float
    tight_radii: int | None
    delta_r: str
    seed: int


def _count(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ParameterError.of(name, v, "an integer >= 1")


@dataclass(frozen=True)
class ClaimOptions:
    """How the tight and sampled maps are computed, and on how much of the grid and the steps
    (the paper and sound maps use none of it; see the module docstring).

    ``centre``: the tight ball's centre, "chebyshev" (ȳ) or "nominal" (None: the scenario's).
    ``cert_tol``: the tight certificates' gap tolerance (nats, > 0). ``tight_radii``: None (a
    certificate per distinct needed radius) or K ≥ 1 radii per step. ``delta_r``: the tight
    cells' Δ_r, as :func:`~pcbfopt.pcbf.tight.tight_ball`'s: "cells" (the worst case over the
    same ball, and where that falls short the drop paired with b♯ per cell; unconditional),
    "ball" (the worst case alone) or "y0" (the Certificates', conditional). ``seed``: root of
    the sampled cells' generators (≥ 0); their draws and checks are the scenario's
    ``[privacy]`` samples, verify_draws, confidence, rounds and disturbance.
    ``sampled_grid = (B', R')``: the sampled map on B' of the rows × R' of the
    columns (:func:`subgrid`); ``sampled_every = k``: on every k-th state of a trajectory;
    ``tight_every``: the same for tight. A reduced map's ``meta["reduced"]`` says to what.
    """

    centre: str | None = None
    cert_tol: float = 1e-3
    tight_radii: int | None = None
    delta_r: str = "cells"
    seed: int = 0
    sampled_grid: tuple[int, int] | None = None
    sampled_every: int = 1
    tight_every: int = 1

    def __post_init__(self) -> None:
        if self.centre is not None and self.centre not in ("chebyshev", "nominal"):
            raise ParameterError.of("centre", self.centre, "None, 'chebyshev' or 'nominal'")
        tol = self.cert_tol
        if not (isinstance(tol, int | float) and not isinstance(tol, bool)
                and math.isfinite(tol) and tol > 0):
            raise ParameterError.of("cert_tol", tol, "a finite number > 0")
        if self.tight_radii is not None:
            _count("tight_radii", self.tight_radii)
        if self.delta_r not in ("cells", "ball", "y0"):
            raise ParameterError.of("delta_r", self.delta_r, "'cells', 'ball' or 'y0'")
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ParameterError.of("seed", seed, "an integer >= 0")
        g = self.sampled_grid
        if g is not None:
            if (not isinstance(g, tuple | list) or len(g) != 2
                    or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in g)):
                raise ParameterError.of("sampled_grid", g, "None or (rows, columns) >= 1")
            object.__setattr__(self, "sampled_grid", (int(g[0]), int(g[1])))
        _count("sampled_every", self.sampled_every)
        _count("tight_every", self.tight_every)

    def every(self, claim: str) -> int:
        """The states a claim's map keeps along a trajectory: every ``every(claim)``-th."""
        return {"sampled": self.sampled_every, "tight": self.tight_every}.get(claim, 1)

    def _opts(self, sc: Scenario) -> _ClaimOpts:
        """The cells' options (the map's fingerprint), the centre resolved from the scenario."""
        return {"centre": sc.privacy.centre if self.centre is None else self.centre,
                "cert_tol": float(self.cert_tol), "tight_radii": self.tight_radii,
                "delta_r": self.delta_r, "seed": int(self.seed)}


# ============================================================================ per-state grids
def _levels(b: float, alpha: float, rows: np.ndarray, row_axis: str, budget: str
            ) -> np.ndarray:
    """level per row: α_i b(z) (rows of α), α b(z) (rows of β, budget "alpha") or b(z) − β_i
    (rows of β, budget "beta")."""
    if row_axis == "alpha":
        return rows * b
    return np.full(rows.shape, alpha * b) if budget == "alpha" else b - rows


def _step_cells(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
                grid: _Axes, ov: dict) -> tuple[StepData, np.ndarray, np.ndarray, np.ndarray]:
    """What the tight and sampled cells of one step share: the step's data (privacy
    "certified", for its levels and envelope), ϱ(t_{k+1}) and env_r = ϱ(t_{k+1}) − d̄Δt per
    column, and the level per row."""
    d = step_data(z, pred, sc, x, t, privacy="certified", **ov)
    rho = envelope_values(sc, grid.axis, grid.values, d.t + d.dt)
    level = _levels(d.b, d.alpha, grid.rows, grid.row_axis, grid.budget)
    return d, rho, rho - d.dbar * d.dt, level


#: The paired search's cell budget per radius in a map: tight_ball's first search (it goes on to
#: 20,000 cells where a finer cover could still decide). A bounded, machine-independent amount
#: of work, so the default map stays within seconds; its tight cells are certified (a valid,
#: slightly looser bound: on the default map 75.6 % of the cells × steps against 77.4 % with
#: 20,000 cells, in a third of the time).
MAP_PAIR_CELLS = 2_000


def _tight_grid(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
                grid: _Axes, ov: dict, opts: _ClaimOpts) -> dict[str, np.ndarray]:
    """The tight claim's cells of one step (module docstring)."""
    from pcbfopt.pcbf.certify import certify_ball
    from pcbfopt.pcbf.drop_ball import delta_r_over_ball, paired_bound

    d, _, env_r, level = _step_cells(z, pred, sc, x, t, grid, ov)
    B, R = grid.rows.size, grid.values.size
    env_bad = env_r < 0
    ball = opts["delta_r"] in ("ball", "cells")
    paired = opts["delta_r"] == "cells"
    lv_lo, lv_hi = float(np.min(level)), float(np.max(level))
    dr_bad = (not ball) and d.Delta_r is None
    L = np.full(R, -np.inf)
    D = np.full(R, np.nan if ball else (0.0 if d.Delta_r is None else float(d.Delta_r)))
    if not dr_bad:
        if opts["centre"] == "nominal":
            p = d.x + d.dt * d.u_nom
            v = p - d.xq
            nv = float(np.linalg.norm(v))
            C = np.array([d.xq + v * (min(1.0, max(r, 0.0) / nv) if nv > 0 else 0.0)
                          for r in env_r])
            need = np.zeros(R)
        else:
            C = np.repeat(d.ybar[None, :], R, axis=0)
            need = np.maximum(0.0, float(np.linalg.norm(d.ybar - d.xq)) - env_r)
        K = opts["tight_radii"]
        if K is not None and opts["centre"] != "nominal":
            ok = ~env_bad
            top = float(need[ok].max()) if np.any(ok) else 0.0
            radii = np.linspace(0.0, top, K) if K > 1 else np.array([top])
            need = np.where(ok, radii[np.searchsorted(radii, need * (1 - 1e-12), side="left")
                                      .clip(0, radii.size - 1)], need)
        cache: dict[bytes, tuple[float, float]] = {}
        for j in np.flatnonzero(~env_bad):
            key = np.concatenate([C[j], [need[j]]]).tobytes()
            if key not in cache:
                rad = float(need[j]) + d.e
                cert = certify_ball(z, pred, sc, C[j], rad, kind=d.bound, tol=opts["cert_tol"])
                dj = D[j]
                if ball:  # worst Δ_r over the same ball, as tight_ball takes it (method.md §6.2)
                    v = delta_r_over_ball(z, pred, sc, C[j], rad, kind=d.bound,
                                          mode=d.mode).value
                    dj = np.nan if v is None else float(v)
                Lj = float(cert.lower_bound)
                if (paired and dj > 0 and Lj - dj < lv_hi
                        and Lj + opts["cert_tol"] >= lv_lo):
                    # the drop paired with b♯ per cell (tight_ball's "cells"), where it can
                    # change a row's verdict; L − Δ_r stands for the paired bound P then
                    pb = paired_bound(z, pred, sc, C[j], rad, kind=d.bound, mode=d.mode,
                                      tol=opts["cert_tol"], max_cells=MAP_PAIR_CELLS)
                    if pb.value is not None and pb.value > Lj - dj:
                        dj = Lj - pb.value
                cache[key] = (Lj, dj)
            L[j], D[j] = cache[key]
    col_bad = np.broadcast_to((np.isnan(D) & ~env_bad)[None, :] | dr_bad, (B, R))
    margin = L[None, :] - np.nan_to_num(D, nan=0.0)[None, :] - level[:, None]
    priv_fail = ~(margin >= 0)
    fails = {
        "envelope": np.broadcast_to(env_bad[None, :], (B, R)).copy(),
        "Delta_r_uncertified": col_bad.copy(),
        "tight_radius": priv_fail & ~env_bad[None, :] & ~col_bad,
    }
    ok = ~(fails["envelope"] | fails["Delta_r_uncertified"] | fails["tight_radius"])
    out: dict[str, np.ndarray] = {"verdict": ok, "program": ok}
    for k, f in fails.items():
        out[f"failed_{k}"] = f
    m = np.where(env_bad[None, :] | col_bad, np.nan, margin)
    out["margin_tight"] = m
    return out


def _sampled_grid(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
                  grid: _Axes, ov: dict, opts: _ClaimOpts, index: int) -> dict[str, np.ndarray]:
    """The sampled claim's cells of one step: solve_sampled per cell (module docstring)."""
    from pcbfopt.pcbf.theorem2 import delta_f

    d, rho, env_r, level = _step_cells(z, pred, sc, x, t, grid, ov)
    B, R = grid.rows.size, grid.values.size
    df = delta_f(sc.privacy.delta1, sc.privacy.delta2)
    env_bad = np.broadcast_to((env_r < 0)[None, :], (B, R)).copy()
    infeas = np.zeros((B, R), dtype=bool)
    unver = np.zeros((B, R), dtype=bool)
    margin = np.full((B, R), np.nan)
    rounds = np.zeros((B, R))
    for i in range(B):
        for j in range(R):
            if env_bad[i, j]:
                continue
            rng = np.random.default_rng(np.random.SeedSequence([opts["seed"], index, i, j]))
            sol, ver = sampled_cell(z, pred, sc, x, t, rng, level=float(level[i]),
                                    rho_next=float(rho[j]), options=ov, certs=d.certs)
            rounds[i, j] = ver.rounds
            if sol.u is None:
                infeas[i, j] = True
                continue
            margin[i, j] = ver.p_lo - (1.0 - df)
            unver[i, j] = not ver.verified
    ok = ~(env_bad | infeas | unver)
    return {"verdict": ok, "program": ok, "failed_envelope": env_bad,
            "failed_sampled_infeasible": infeas, "failed_not_verified": unver,
            "margin_sampled": margin, "margin_rounds": rounds}


def sampled_cell(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
                 rng: np.random.Generator, *, level: float, rho_next: float,
                 options: dict | None = None, certs: Certificates | None = None):
    """One cell of the sampled map: :func:`pcbfopt.program.sampled.solve_sampled` at ``level``
    with ϱ(t_{k+1}) = ``rho_next`` (``options`` the step's builder options, ``certs`` the step's
    Certificates when already computed; K, M, confidence, rounds, disturbance and the backend
    are the scenario's). Returns (Solution, Verification)."""
    from pcbfopt.program.sampled import solve_sampled

    o = dict(options or {})
    o.update(rho_next=rho_next, privacy="sampled")
    return solve_sampled(step_data(z, pred, sc, x, t, certs=certs, **o), rng, level=level)


def _claim_block(i: int, claim: str, states: list, first: int, sc: Scenario, grid: _Axes,
                ov: dict, opts: _ClaimOpts, keep_margins: bool) -> tuple[int, dict]:
    acc: dict[str, np.ndarray] = {}
    for s, (z, pred, x, t) in enumerate(states):
        if claim == "tight":
            r = _tight_grid(z, pred, sc, x, t, grid, ov, opts)
        else:
            r = _sampled_grid(z, pred, sc, x, t, grid, ov, opts, first + s)
        for k, v in r.items():
            if k.startswith("margin_"):
                if keep_margins:
                    acc[k] = v
                continue
            acc[k] = acc.get(k, 0.0) + v.astype(np.float64)
    acc["_count"] = np.array(float(len(states)))
    return i, acc


# ============================================================================ public API
def _check_claim(claim: object) -> str:
    if claim not in CLAIMS:
        raise ParameterError.of("claim", claim, "one of " + ", ".join(map(repr, CLAIMS)))
    return str(claim)


def claim_map(
    z: Belief | None,
    pred: Prediction | None,
    sc: Scenario,
    x: np.ndarray | None = None,
    t: float | None = None,
    *,
    claim: str,
    grid: MapGrid,
    states: Sequence[tuple] | None = None,
    options: ClaimOptions | None = None,
    run: MapRun | None = None,
    **overrides: Any,
) -> FeasibilityMap:
    """The map of one claim (method.md §6.5; the module docstring says what each cell is).

    Parameters
    ----------
    z, pred, sc, x, t : one step; or ``states`` (a list of (z, pred, x, t)) with z = pred = None.
    claim : "paper", "sound", "tight" or "sampled".
    grid : the rows, columns and budget (:class:`~pcbfopt.analysis.maps.MapGrid`), as
        :func:`pcbfopt.analysis.maps.feasibility_map` (rows of β: level b(z) − β; rows of α:
        level α b(z)).
    options : the tight and sampled cells' options and reductions (:class:`ClaimOptions`;
        default ``ClaimOptions()``).
    run : as for the analytic maps (:class:`~pcbfopt.analysis.maps.MapRun`, resumable).
    **overrides : step options (mode of the bound, family, objective, u_max, alpha, bound,
        margin); ``privacy`` is the claim's own and may not be given.

    Returns
    -------
    FeasibilityMap
        ``meta["certifies"]`` the statement of a feasible cell, ``meta["claim"]`` the
        claim, ``meta["reduced"]`` (when ``options`` reduced it) the grid or the steps kept.
    """
    claim = _check_claim(claim)
    grid, run = _grid(grid), _run(run)
    if options is None:
        options = ClaimOptions()
    elif not isinstance(options, ClaimOptions):
        raise ParameterError.of("options", type(options).__name__, "None or a ClaimOptions")
    if "privacy" in overrides:
        raise ParameterError.of("privacy", overrides["privacy"],
                                "no privacy override: each claim map uses its own")
    one = states is None
    if states is None:
        if x is None or t is None:
            raise ParameterError.of("x, t", (x, t), "the agent's position x_k and time t_k")
        states = [(z, pred, x, t)]
    elif z is not None or pred is not None:
        raise ParameterError.of("z", type(z).__name__, "None when states are given")
    red: dict[str, Any] = {}
    if claim == "sampled" and options.sampled_grid is not None:
        small = grid.subgrid(*options.sampled_grid)
        if small.rows.size < grid.rows.size or small.values.size < grid.values.size:
            red["grid"] = [int(small.rows.size), int(small.values.size)]
        grid = small
    every = options.every(claim)
    if not one and every > 1:
        kept = list(states)[::every]
        if len(kept) < len(states):
            red["every"] = every
        states = kept
    if claim in ("paper", "sound"):
        ov = {**overrides, "mode": claim, "privacy": "certified"}
        fmap = (feasibility_map(z, pred, sc, x, t, grid=grid, run=run, **ov) if one
                else trajectory_map(states, sc, grid=grid, run=run, **ov))
        fmap.meta.update(claim=claim, certifies=CERTIFIES[claim])
        if red:
            fmap.meta["reduced"] = red
            if run.folder is not None:
                fmap.save_npz(run.folder / "map.npz")
        return fmap

    block_states = run.states_per_block
    rows, row_axis, budget = grid.rows, grid.row_axis, grid.budget_kind
    grid.check(sc)
    b, axis, vals = rows, grid.axis, grid.values
    states = _check_states(states)
    for k in overrides:
        if k not in _PASS:
            raise ParameterError.of(k, overrides[k], "an option of " + ", ".join(_PASS))
    opts = options._opts(sc)
    centre, cert_tol, tight_radii, delta_r = (opts["centre"], options.cert_tol,
                                              options.tight_radii, options.delta_r)
    ov = dict(overrides)
    if row_axis == "alpha":
        ov.pop("alpha", None)
    # validate the options on the first state before any parallel work
    z0, p0, x0, t0 = states[0]
    d0 = step_data(z0, p0, sc, x0, t0, privacy="certified", **ov)

    h = hashlib.sha256()
    h.update(sc.to_toml().encode())
    h.update(json.dumps({"claim": claim, "ov": ov, "opts": opts, "axis": axis, "budget": budget,
                         "block": block_states, "row_axis": row_axis},
                        sort_keys=True, default=str).encode())
    _digest(h, b, vals)
    for s in states:
        _state_digest(h, *s)
    fp = h.hexdigest()[:20]
    step = 1 if one else block_states
    starts = list(range(0, len(states), step))
    axes = _Axes(b, row_axis, axis, vals, budget)
    tasks = [(i, _claim_block, (i, claim, states[s0:s0 + step], s0, sc, axes, ov, opts, one))
             for i, s0 in enumerate(starts)]
    outp = run.folder
    res = _run_blocks(tasks, fp, outp, run.n_jobs, run.scheduler, run.progress,
                      f"{claim} map blocks")
    total = sum(float(res[i]["_count"]) for i in range(len(starts)))
    keys = [k for k in res[0] if k != "_count" and not k.startswith("margin_")]
    acc = _block_means(res, len(starts), keys, total)
    margins = {k[7:]: v for k, v in res[0].items() if k.startswith("margin_")} if one else {}
    meta: dict[str, Any] = {
            "mode": d0.mode, "privacy": claim, "claim": claim, "family": d0.family,
            "objective": d0.objective, "budget": budget, "row_axis": row_axis,
            "scenario_row": _scenario_row(sc, row_axis, ov), "alpha": d0.alpha,
            "bound": d0.bound,
            "u_max": d0.u_max, "certifies": CERTIFIES[claim], "fingerprint": fp,
            "conditional_on_y0": claim == "tight" and delta_r == "y0",
            "t": float(t0) if one else [float(s[3]) for s in states]}
    if one:
        meta["b"] = d0.b
    if claim == "tight":
        meta.update(centre=centre, cert_tol=cert_tol, tight_radii=tight_radii, delta_r=delta_r)
    else:
        pv = sc.privacy
        meta.update(seed=int(options.seed), samples=pv.samples, verify_draws=pv.verify_draws,
                    confidence=pv.confidence, rounds=pv.rounds, disturbance=pv.disturbance)
    if red:
        meta["reduced"] = red
    fmap = FeasibilityMap(rows=b, row_axis=row_axis, axis=axis, values=vals, verdict=acc["verdict"],
                          program=acc["program"],
                          failed={k[7:]: v for k, v in acc.items() if k.startswith("failed_")},
                          margins=margins, n_states=len(states), meta=meta)
    if outp is not None:
        fmap.save_npz(outp / "map.npz")
    return fmap


def claims_map(
    z: Belief | None,
    pred: Prediction | None,
    sc: Scenario,
    x: np.ndarray | None = None,
    t: float | None = None,
    *,
    grid: MapGrid,
    claims: Sequence[str] = CLAIMS,
    states: Sequence[tuple] | None = None,
    options: ClaimOptions | None = None,
    run: MapRun | None = None,
    **overrides: Any,
) -> dict[str, FeasibilityMap]:
    """The maps of several claims on one step or one trajectory: {claim: FeasibilityMap}.

    ``grid``, ``options`` and ``overrides``: as :func:`claim_map` (``options`` maps the sampled
    claim on a coarser grid and the tight and sampled claims on fewer steps when asked; each
    map's ``meta["reduced"]`` says what it was reduced to, {} when nothing). ``run.out``: one
    sub-folder per claim (resumable); along a trajectory the tight and sampled maps run one
    state per block unless ``run.block_states`` says otherwise.
    """
    claims = [_check_claim(c) for c in claims]
    if not claims or len(set(claims)) != len(claims):
        raise ParameterError.of("claims", list(claims),
                                "distinct claims among " + ", ".join(CLAIMS))
    grid, run = _grid(grid), _run(run)
    if options is not None and not isinstance(options, ClaimOptions):
        raise ParameterError.of("options", type(options).__name__, "None or a ClaimOptions")
    maps: dict[str, FeasibilityMap] = {}
    for claim in claims:
        run_c = dataclasses.replace(run, out=None if run.folder is None else run.folder / claim)
        if claim in ("tight", "sampled") and states is not None and run.block_states is None:
            run_c = dataclasses.replace(run_c, block_states=1)  # a bar (and estimate) per step
        fmap = claim_map(z, pred, sc, x, t, claim=claim, grid=grid, states=states,
                         options=options, run=run_c, **overrides)
        fmap.meta.setdefault("reduced", {})
        maps[claim] = fmap
    return maps


def plot_claims(maps: dict[str, FeasibilityMap], path: str | Path, *, title: str | None = None,
               dpi: int = 110) -> Path:
    """One PNG with the claims' maps side by side (one panel a claim, in :data:`CLAIMS` order).

    Each panel: the fraction of steps (or 0/1 for one step) whose program of that claim is
    feasible, its title the claim and what a feasible cell certifies, and a note where the
    claim's grid or steps were reduced. matplotlib (Agg) is imported here only.
    """
    path = Path(path)
    fig = claims_figure(maps, title=title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def claims_figure(maps: dict[str, FeasibilityMap], *, title: str | None = None) -> Any:
    """The matplotlib Figure of :func:`plot_claims` (Agg canvas), one panel a claim, each with its
    caption (:func:`pcbfopt.analysis.map_figures.caption`) below it; constrained layout."""
    if not maps:
        raise ParameterError.of("maps", maps, "at least one claim's map")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from pcbfopt.analysis.map_figures import caption as map_caption
    from pcbfopt.analysis.map_figures import draw_map, wrap

    order = [c for c in CLAIMS if c in maps] + [c for c in maps if c not in CLAIMS]
    fig = Figure(figsize=(4.3 * len(order) + 1.0, 6.4), layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, len(order), height_ratios=[3.0, 1.6])
    xlim = (min(float(f.rows.min()) for f in maps.values()),
            max(float(f.rows.max()) for f in maps.values()))
    ylim = (min(float(f.values.min()) for f in maps.values()),
            max(float(f.values.max()) for f in maps.values()))
    mesh = None
    axs = []
    for c, claim in enumerate(order):
        f = maps[claim]
        ax = fig.add_subplot(gs[0, c])
        axs.append(ax)
        mesh = draw_map(ax, f, "program", xlim=xlim, ylim=ylim)
        if c > 0:
            ax.set_ylabel("")
        red = f.meta.get("reduced") or {}
        note = []
        if "grid" in red:
            note.append(f"{red['grid'][0]}×{red['grid'][1]} grid")
        if "every" in red:
            note.append(f"every {red['every']}th step, {f.n_states} steps")
        sub = CERTIFIES.get(claim, str(f.meta.get("certifies", "")))
        ax.set_title(f"{claim}\n" + wrap(sub, 44)
                     + (f"\n(coarser: {', '.join(note)})" if note else ""), fontsize=8)
        cap = fig.add_subplot(gs[1, c])
        cap.axis("off")
        cap.text(0.0, 1.0, wrap(map_caption(f, "program"), 58), va="top", ha="left",
                 fontsize=6.5, transform=cap.transAxes)
    assert mesh is not None
    cb = fig.colorbar(mesh, ax=axs, fraction=0.025, pad=0.02)
    first = maps[order[0]]
    cb.set_label("share of steps feasible" if first.n_states > 1 else "feasible (1) / not (0)",
                 fontsize=8)
    if title is None:
        n = max(f.n_states for f in maps.values())
        title = ("The four claims side by side" + (f", {n} steps" if n > 1 else ""))
    fig.suptitle(wrap(title, 150), fontsize=10)
    return fig
