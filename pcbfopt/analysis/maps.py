"""Feasibility maps over (α or β, envelope): where the step program of method.md §5 is empty.

A map evaluates the analyser's checks (:func:`pcbfopt.analysis.feasibility.grid_checks`) over a
grid of the budget's parameter (rows: α, the budget (1 − α) b(z) — the scenario's default and
``pcbfopt feasibility``'s — or β, the budget β) and an envelope parameter (columns):
ϱ(t_{k+1}) itself (``rhos``), or the ``rho0`` or the growth ``exponent`` of
the envelope family ϱ(t) = ϱ0 + (r* − ϱ0)(t/t*)^p (method.md §10.2),
evaluated at each step's t_{k+1}.

* One step (:func:`feasibility_map`): the certificates are computed once; every cell is then
  numpy over the grid — no Python loop over cells in the analytic modes. A cell's verdict equals
  :func:`pcbfopt.analysis.feasibility.analyse` at that (β, ϱ).
* A trajectory (:func:`trajectory_map`, or ``states=`` of :func:`feasibility_map`): a list of
  (z, pred, x, t) states; each cell holds the fraction of steps that are feasible.
* The input box of the free family is the one non-analytic check: its cells (only those where
  every other program check passes) are solved one by one with clarabel.

Work is split in blocks (rows of β for one step, groups of states for a trajectory), run in
parallel through joblib, or on a Dask cluster with ``scheduler=ADDRESS``
(``distributed.Client(ADDRESS)`` and joblib's dask backend). With ``out=DIR`` every block is
written to ``DIR/block_<i>.npz`` as soon as it is done, with a fingerprint of the inputs; a run
that is interrupted and started again loads the blocks that exist and computes only the missing
ones. The result is :class:`FeasibilityMap`: ``.save_npz`` (axes, verdict, margins) and
``.plot`` (PNG heatmap with the feasibility boundary, matplotlib imported lazily, Agg).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pcbfopt.analysis.feasibility import grid_checks, grid_verdict, min_box_radius
from pcbfopt.errors import ParameterError
from pcbfopt.params import Envelope
from pcbfopt.program.builder import StepData, step_data

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.pcbf.step import Certificates
    from pcbfopt.scenario import Scenario

__all__ = [
    "AXES",
    "FeasibilityMap",
    "feasibility_map",
    "trajectory_map",
    "envelope_values",
]

#: Second-axis kinds: ϱ(t_{k+1}) directly, the envelope's rho0, or its growth exponent.
AXES = ("rho", "rho0", "exponent")
#: Row kinds: the decay α (budget (1 − α) b(z)) or the level β (budget β).
ROW_AXES = ("alpha", "beta")
_FORMAT = "pcbfopt.FeasibilityMap/1"


# ============================================================================ result type
@dataclass(frozen=True, eq=False)
class FeasibilityMap:
    """A feasibility map over the budget's parameter (rows) × an envelope parameter (columns).

    Attributes
    ----------
    rows : (B,) the rows' values: decays α (``row_axis == "alpha"``, budget (1 − α) b(z)) or
        levels β (``row_axis == "beta"``).
    row_axis : "alpha" or "beta".
    axis : "rho" (ϱ(t_{k+1})), "rho0" or "exponent".
    values : (R,) the second axis.
    verdict : (B, R) fraction of steps feasible (every applying check; 0 or 1 for one step).
    program : (B, R) fraction of steps whose program (method.md §5) is not empty.
    failed : id → (B, R) fraction of steps where that applying check failed.
    margins : id → (B, R) the check's margin (one step only; NaN where not evaluated).
    n_states : number of steps.
    meta : options (mode, privacy, family, budget, times, …).
    """

    rows: np.ndarray
    row_axis: str
    axis: str
    values: np.ndarray
    verdict: np.ndarray
    program: np.ndarray
    failed: dict[str, np.ndarray]
    margins: dict[str, np.ndarray]
    n_states: int
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.row_axis not in ROW_AXES:
            raise ParameterError.of("row_axis", self.row_axis, "'alpha' or 'beta'")

    @property
    def shape(self) -> tuple[int, int]:
        return self.verdict.shape

    @property
    def betas(self) -> np.ndarray:
        """The rows' levels β (a map over β only)."""
        if self.row_axis != "beta":
            raise ParameterError.of("betas", "of a map over α", "a map over β (use .rows)")
        return self.rows

    @property
    def alphas(self) -> np.ndarray:
        """The rows' decays α (a map over α only)."""
        if self.row_axis != "alpha":
            raise ParameterError.of("alphas", "of a map over β", "a map over α (use .rows)")
        return self.rows

    def save_npz(self, path: str | Path) -> Path:
        """Write axes, verdict, program verdict, failure fractions and margins to ``.npz``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data: dict[str, Any] = {
            "format": np.array(_FORMAT),
            "rows": self.rows,
            "row_axis": np.array(self.row_axis),
            "axis": np.array(self.axis),
            "values": self.values,
            "verdict": self.verdict,
            "program": self.program,
            "n_states": np.array(self.n_states),
            "meta": np.array(json.dumps(self.meta, default=_jsonable)),
        }
        for k, v in self.failed.items():
            data[f"failed_{k}"] = v
        for k, v in self.margins.items():
            data[f"margin_{k}"] = v
        with open(path, "wb") as fh:
            np.savez(fh, **data)
        return path

    @classmethod
    def load_npz(cls, path: str | Path) -> FeasibilityMap:
        """Read a map written by :meth:`save_npz`."""
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except (OSError, ValueError) as exc:
            raise ParameterError.of("path", str(path), f"a readable map .npz ({exc})") from None
        if str(data.get("format", "")) != _FORMAT:
            raise ParameterError.of("path", str(path), f"a {_FORMAT} file")
        if "rows" in data:
            rows, row_axis = data["rows"], str(data["row_axis"])
        else:  # a map written before rows of α existed: rows of β
            rows, row_axis = data["betas"], "beta"
        return cls(
            rows=rows, row_axis=row_axis, axis=str(data["axis"]), values=data["values"],
            verdict=data["verdict"], program=data["program"],
            failed={k[7:]: v for k, v in data.items() if k.startswith("failed_")},
            margins={k[7:]: v for k, v in data.items() if k.startswith("margin_")},
            n_states=int(data["n_states"]), meta=json.loads(str(data["meta"])),
        )

    def plot(self, path: str | Path, *, which: str = "verdict", title: str | None = None,
             dpi: int = 120) -> Path:
        """PNG heatmap of the map with the feasibility boundary (contour at 1/2) and a caption.

        ``which``: "verdict" (every applying check) or "program" (the program alone, without
        the guarantee's conditions on β). The axes are labelled in words and end at the grid;
        the scenario's own α or β is dashed; the caption
        (:func:`pcbfopt.analysis.map_figures.caption`) says what the colours mean and why the
        picture looks as it does. matplotlib (Agg canvas) is imported here only.
        """
        if which not in ("verdict", "program"):
            raise ParameterError.of("which", which, "'verdict' or 'program'")
        from pcbfopt.analysis.map_figures import map_figure

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig = map_figure(self, which, title=title)
        fig.savefig(path, dpi=dpi)
        return path

    def figure(self, which: str = "verdict", *, title: str | None = None) -> Any:
        """The matplotlib Figure of :meth:`plot` (Agg canvas), for inspection or tests."""
        if which not in ("verdict", "program"):
            raise ParameterError.of("which", which, "'verdict' or 'program'")
        from pcbfopt.analysis.map_figures import map_figure

        return map_figure(self, which, title=title)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


# ============================================================================ axes
def envelope_values(sc: Scenario, axis: str, values: np.ndarray, t_next: float) -> np.ndarray:
    """ϱ(t_{k+1}) for each value of the second axis (method.md §10.2 envelope family).

    ``"rho"``: the values themselves; ``"rho0"``: the scenario's envelope kind and exponent with
    that rho0; ``"exponent"``: the power envelope with the scenario's rho0 and that exponent.
    """
    if axis == "rho":
        return np.asarray(values, dtype=np.float64)
    env = sc.envelope
    out = np.empty(len(values))
    for j, v in enumerate(values):
        if axis == "rho0":
            e = Envelope(env.r_star, env.t_star, env.kind, float(v), env.exponent)
        else:
            e = Envelope(env.r_star, env.t_star, "power", env.rho0, float(v))
        out[j] = float(e(t_next))
    return out


def _axes(sc: Scenario, betas, rhos, rho0s, exponents) -> tuple[np.ndarray, str, np.ndarray]:
    given = [(a, v) for a, v in (("rho", rhos), ("rho0", rho0s), ("exponent", exponents))
             if v is not None]
    if len(given) != 1:
        raise ParameterError.of("rhos/rho0s/exponents", [a for a, _ in given] or None,
                                "exactly one of rhos, rho0s, exponents")
    axis, vals = given[0]
    b = _array(betas, "betas")
    v = _array(vals, {"rho": "rhos", "rho0": "rho0s", "exponent": "exponents"}[axis])
    if axis == "rho" and np.any(v < 0):
        raise ParameterError.of("rhos", v.tolist()[:5], "values ϱ(t_{k+1}) >= 0")
    if axis == "rho0" and (np.any(v < 0) or np.any(v >= sc.task.r)):
        raise ParameterError.of("rho0s", v.tolist()[:5], f"values in [0, r* = {sc.task.r})")
    if axis == "exponent" and np.any(v <= 0):
        raise ParameterError.of("exponents", v.tolist()[:5], "exponents > 0")
    return b, axis, v


def _rows(betas: Any, alphas: Any, budget: str | None) -> tuple[np.ndarray, str, str]:
    """(row values, row kind, budget kind) of a map, checked before any work.

    Rows of α: the budget is (1 − α) b(z) (``budget`` None or "alpha"). Rows of β: the budget
    is β (``budget`` None or "beta"), or with ``budget="alpha"`` the scenario's (1 − α) b(z), β
    then entering only the guarantee's conditions.
    """
    if budget is not None and budget not in ("alpha", "beta"):
        raise ParameterError.of("budget", budget, "'alpha' or 'beta'")
    if (betas is None) == (alphas is None):
        raise ParameterError.of("betas/alphas", "both" if betas is not None else None,
                                "exactly one of betas (rows of β) and alphas (rows of α)")
    if alphas is not None:
        if budget == "beta":
            raise ParameterError.of("budget", budget, '"alpha" (or None) with rows of α')
        a = _array(alphas, "alphas")
        if np.any(a < 0) or np.any(a >= 1):
            raise ParameterError.of("alphas", a.tolist()[:5], "decays 0 <= α < 1")
        return a, "alpha", "alpha"
    b = _array(betas, "betas")
    if np.any(b <= 0):
        raise ParameterError.of("betas", b.tolist()[:5], "levels β > 0")
    return b, "beta", budget or "beta"


def _array(v: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, "a 1-D array of finite numbers") from None
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
        raise ParameterError.of(name, v, "a non-empty 1-D array of finite numbers")
    return a


# ============================================================================ one state's grid
def _state_grid(d: StepData, sc: Scenario, rows: np.ndarray, row_axis: str, axis: str,
                values: np.ndarray, budget: str, margins: bool) -> dict[str, np.ndarray]:
    """Verdicts of one step over rows (α or β) × values (analytic, plus clarabel for a
    free-family box)."""
    rhos = envelope_values(sc, axis, values, d.t + d.dt)
    if row_axis == "alpha":
        g = grid_checks(d, None, rhos, alphas=rows)
    else:
        g = grid_checks(d, rows, rhos, budget_kind=budget)
    ok = grid_verdict(g)
    prog = grid_verdict(g, program_only=True)
    res: dict[str, np.ndarray] = {}
    fails = {cid: (~c.passed) for cid, c in g.items() if c.applies}
    marg = {cid: c.margin for cid, c in g.items()} if margins else {}
    if d.u_max is not None and d.family == "free":
        box_fail = np.zeros(ok.shape, dtype=bool)
        box_m = np.full(ok.shape, np.nan)
        for i, j in zip(*np.nonzero(prog), strict=True):
            if row_axis == "alpha":
                dd = dataclasses.replace(d, alpha=float(rows[i])).with_levels(
                    rho_next=float(rhos[j]), budget_kind="alpha")
            else:
                dd = d.with_levels(beta=float(rows[i]), rho_next=float(rhos[j]),
                                   budget_kind=budget)
            s, _ = min_box_radius(dd)
            if s is None or not s <= d.u_max * (1 + 1e-9):
                box_fail[i, j] = True
            if s is not None:
                box_m[i, j] = d.u_max - s
        fails["input_box"] = box_fail
        if margins:
            marg["input_box"] = box_m
        ok = ok & ~box_fail
        prog = prog & ~box_fail
    res["verdict"] = ok
    res["program"] = prog
    for cid, f in fails.items():
        res[f"failed_{cid}"] = f
    for cid, m in marg.items():
        res[f"margin_{cid}"] = m
    return res


# ============================================================================ blocks
def _single_block(i: int, d: StepData, sc: Scenario, rows: np.ndarray, row_axis: str,
                  axis: str, values: np.ndarray, budget: str
                  ) -> tuple[int, dict[str, np.ndarray]]:
    r = _state_grid(d, sc, rows, row_axis, axis, values, budget, margins=True)
    return i, {k: (v.astype(np.float64) if v.dtype == bool else v) for k, v in r.items()}


def _step_stats(d: StepData) -> tuple[float, float]:
    """(b(z), the least budget at which the certified privacy ball is not empty) of a step:
    the numbers a caption quotes."""
    least = d.radius_budget(0.0) if math.isfinite(d.b) else math.nan
    return float(d.b), float(least)


def _traj_block(i: int, states: list, sc: Scenario, rows: np.ndarray, row_axis: str,
                axis: str, values: np.ndarray, budget: str, overrides: dict
                ) -> tuple[int, dict]:
    acc: dict[str, np.ndarray] = {}
    stats = []
    for z, pred, x, t in states:
        d = step_data(z, pred, sc, x, t, **overrides)
        stats.append(_step_stats(d))
        r = _state_grid(d, sc, rows, row_axis, axis, values, budget, margins=False)
        for k, v in r.items():
            acc[k] = acc.get(k, 0.0) + v.astype(np.float64)
    acc["_count"] = np.array(float(len(states)))
    acc["_stats"] = np.array(stats, dtype=np.float64)  # (steps, 2): b(z), least budget
    return i, acc


def _stats_meta(stats: np.ndarray, d: StepData) -> dict[str, float | None]:
    """The caption's numbers: the largest b(z), the smallest least budget, d̄Δt."""
    def fin(v: np.ndarray, f: Any) -> float | None:
        v = v[np.isfinite(v)]
        return float(f(v)) if v.size else None

    b, least = stats[:, 0], stats[:, 1]
    return {"b_max": fin(b, np.max), "least_budget_min": fin(least, np.min),
            "b_median": fin(b, np.median), "least_budget_median": fin(least, np.median),
            # steps where even the whole barrier is below the least change: no budget ≤ b(z)
            # gives a certified ball there
            "steps_b_below_least": int(np.sum(b < least)), "dbar_dt": float(d.dbar * d.dt)}


def _scenario_row(sc: Scenario, row_axis: str, ov: dict) -> float | None:
    """The scenario's own α or β when it is the budget ``pcbfopt feasibility`` uses by default
    (the figure marks it), else None."""
    pv = sc.privacy
    if row_axis != pv.budget:
        return None
    return float(ov.get("alpha", pv.alpha)) if row_axis == "alpha" else (
        None if pv.beta is None else float(pv.beta))


def _digest(h: Any, *arrays: Any) -> None:
    for a in arrays:
        if isinstance(a, np.ndarray):
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(repr(a).encode())


def _state_digest(h: Any, z: Belief, pred: Prediction, x: Any, t: float) -> None:
    _digest(h, z.x, z.r, z.t, z.xhat, z.P, z.logw, pred.a, pred.M, pred.c,
            np.asarray(x, dtype=np.float64), float(t))


def _run_blocks(tasks: list, fingerprint: str, out: Path | None, n_jobs: int | None,
                scheduler: str | None, progress: bool, desc: str) -> dict[int, dict]:
    """Run (index, fn, args) tasks, writing/loading ``out/block_<i>.npz`` (resume)."""
    results: dict[int, dict] = {}
    todo = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for i, fn, args in tasks:
            f = out / f"block_{i:05d}.npz"
            if f.exists():
                try:
                    with np.load(f, allow_pickle=False) as data:
                        if str(data["_fingerprint"]) == fingerprint:
                            results[i] = {k: data[k] for k in data.files
                                          if k != "_fingerprint"}
                            continue
                except (OSError, ValueError, KeyError):
                    pass  # a truncated block (interrupted write): recompute it
            todo.append((i, fn, args))
    else:
        todo = list(tasks)
    if not todo:
        return results
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc)

    def consume(gen: Iterable) -> None:
        for i, r in gen:
            results[i] = r
            if out is not None:
                tmp = out / f"block_{i:05d}.tmp.npz"
                with open(tmp, "wb") as fh:
                    np.savez(fh, _fingerprint=np.array(fingerprint), **r)
                tmp.replace(out / f"block_{i:05d}.npz")
            if bar is not None:
                bar.update(1)

    try:
        if scheduler is not None:
            from distributed import Client
            from joblib import Parallel, delayed, parallel_config

            with Client(scheduler), parallel_config(backend="dask"):
                consume(Parallel(return_as="generator_unordered")(
                    delayed(fn)(*args) for _, fn, args in todo))
        elif n_jobs == 1 or len(todo) == 1:
            consume(fn(*args) for _, fn, args in todo)
        else:
            from joblib import Parallel, delayed

            consume(Parallel(n_jobs=n_jobs or -1, return_as="generator_unordered")(
                delayed(fn)(*args) for _, fn, args in todo))
    finally:
        if bar is not None:
            bar.close()
    return results


def _block_means(res: dict[int, dict], n: int, keys: Iterable[str],
                 total: float) -> dict[str, np.ndarray]:
    """Each key's array summed over the ``n`` blocks of ``res`` and divided by ``total``."""
    return {k: cast(np.ndarray, sum(res[i][k] for i in range(n))) / total for k in keys}


def _check_run_opts(n_jobs: Any, scheduler: Any, block: Any, name: str) -> None:
    if n_jobs is not None and (isinstance(n_jobs, bool) or not isinstance(n_jobs, int)
                               or n_jobs == 0 or n_jobs < -1):
        raise ParameterError.of("n_jobs", n_jobs, "None, -1 (all cores) or an integer >= 1")
    if scheduler is not None and not isinstance(scheduler, str):
        raise ParameterError.of("scheduler", scheduler, "None or a Dask scheduler address")
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ParameterError.of(name, block, "an integer >= 1")


# ============================================================================ public API
def feasibility_map(
    z: Belief | None,
    pred: Prediction | None,
    sc: Scenario,
    x: np.ndarray | None = None,
    t: float | None = None,
    *,
    betas: Sequence[float] | np.ndarray | None = None,
    alphas: Sequence[float] | np.ndarray | None = None,
    rhos: Sequence[float] | np.ndarray | None = None,
    rho0s: Sequence[float] | np.ndarray | None = None,
    exponents: Sequence[float] | np.ndarray | None = None,
    budget: str | None = None,
    states: Sequence[tuple] | None = None,
    certs: Certificates | None = None,
    out: str | Path | None = None,
    n_jobs: int | None = 1,
    scheduler: str | None = None,
    block_rows: int = 64,
    block_states: int = 4,
    progress: bool = False,
    **overrides: Any,
) -> FeasibilityMap:
    """Feasibility of one step (or a trajectory) over a grid of the budget × an envelope parameter.

    Parameters
    ----------
    z, pred, sc, x, t : one step (as for :func:`pcbfopt.analysis.feasibility.analyse`); with
        ``states`` (a list of (z, pred, x, t)) pass ``z = pred = None``: see
        :func:`trajectory_map`.
    betas | alphas : (B,) the rows (exactly one): levels β (the budget is β) or decays α in
        [0, 1) (the budget is (1 − α) b(z), the scenario's default kind, as ``pcbfopt
        feasibility`` at its defaults).
    rhos | rho0s | exponents : (R,) the second axis — ϱ(t_{k+1}) directly, or the envelope
        family's rho0 or growth exponent (exactly one).
    budget : None (the rows' own: β with ``betas``, (1 − α) b(z) with ``alphas``) or, with
        ``betas``, "alpha": the budget stays (1 − α) b(z) and β enters only the guarantee's
        conditions.
    certs : precomputed certificates of the step (reused).
    out : folder for the per-block results (resumable) and the final ``map.npz``.
    n_jobs, scheduler : joblib workers, or a Dask scheduler address (joblib's dask backend).
    block_rows : rows per block (one step); ``block_states``: states per block.
    progress : tqdm bar over blocks.
    **overrides : step options (:data:`pcbfopt.program.builder.OVERRIDES`), e.g. ``mode="paper",
        privacy="certified"``.

    Returns
    -------
    FeasibilityMap
    """
    if states is not None:
        if z is not None or pred is not None:
            raise ParameterError.of("z", type(z).__name__, "None when states are given")
        return trajectory_map(states, sc, betas=betas, alphas=alphas, rhos=rhos, rho0s=rho0s,
                              exponents=exponents, budget=budget, out=out, n_jobs=n_jobs,
                              scheduler=scheduler, block_states=block_states,
                              progress=progress, **overrides)
    rows, row_axis, budget = _rows(betas, alphas, budget)
    _check_run_opts(n_jobs, scheduler, block_rows, "block_rows")
    _, axis, vals = _axes(sc, rows, rhos, rho0s, exponents)
    if x is None or t is None:
        raise ParameterError.of("x, t", (x, t), "the agent's position x_k and time t_k")
    if z is None or pred is None:
        raise ParameterError.of("z, pred", (type(z).__name__, type(pred).__name__),
                                "the step's belief and prediction (or states)")
    ov = _row_overrides(overrides, rows, row_axis, budget)
    d = step_data(z, pred, sc, x, t, certs=certs, **ov)

    h = hashlib.sha256()
    h.update(sc.to_toml().encode())
    h.update(json.dumps({"ov": ov, "axis": axis, "budget": budget, "rows": block_rows,
                         "row_axis": row_axis}, sort_keys=True, default=str).encode())
    _digest(h, rows, vals)
    _state_digest(h, z, pred, x, t)
    fp = h.hexdigest()[:20]
    starts = list(range(0, rows.size, block_rows))
    tasks = [(i, _single_block, (i, d, sc, rows[s0:s0 + block_rows], row_axis, axis, vals,
                                 budget)) for i, s0 in enumerate(starts)]
    outp = None if out is None else Path(out)
    res = _run_blocks(tasks, fp, outp, n_jobs, scheduler, progress, "map blocks")
    keys = res[0].keys()
    full = {k: np.concatenate([res[i][k] for i in range(len(starts))], axis=0) for k in keys}
    fmap = FeasibilityMap(
        rows=rows, row_axis=row_axis, axis=axis, values=vals, verdict=full["verdict"],
        program=full["program"],
        failed={k[7:]: v for k, v in full.items() if k.startswith("failed_")},
        margins={k[7:]: v for k, v in full.items() if k.startswith("margin_")},
        n_states=1,
        meta=_meta(d, budget, row_axis, t=float(t), b=d.b, rho_next=d.rho_next, fingerprint=fp,
                   scenario_row=_scenario_row(sc, row_axis, ov),
                   **_stats_meta(np.array([_step_stats(d)]), d)),
    )
    if outp is not None:
        fmap.save_npz(outp / "map.npz")
    return fmap


def _row_overrides(overrides: dict, rows: np.ndarray, row_axis: str, budget: str) -> dict:
    """The step options of a map: the rows' own level removed, the budget kind set."""
    drop = ("beta", "rho_next", "budget") + (("alpha",) if row_axis == "alpha" else ())
    ov = {k: v for k, v in overrides.items() if k not in drop}
    ov["budget"] = budget
    if budget == "beta":
        ov["beta"] = float(rows[0])
    return ov


def _meta(d: StepData, budget: str, row_axis: str, **extra: Any) -> dict:
    return {"mode": d.mode, "privacy": d.privacy, "family": d.family, "objective": d.objective,
            "budget": budget, "row_axis": row_axis, "alpha": d.alpha, "u_max": d.u_max,
            "bound": d.bound, "conditional_on_y0": True, **extra}


def _check_states(states: Any) -> list[tuple]:
    """A trajectory's steps as a list of (z, pred, x, t) tuples, checked before any work."""
    try:
        states = [tuple(s) for s in states]
    except TypeError:
        raise ParameterError.of("states", type(states).__name__,
                                "a list of (z, pred, x, t) tuples") from None
    if not states or any(len(s) != 4 for s in states):
        raise ParameterError.of("states", len(states), "a non-empty list of (z, pred, x, t)")
    return states


def trajectory_map(
    states: Sequence[tuple],
    sc: Scenario,
    *,
    betas: Sequence[float] | np.ndarray | None = None,
    alphas: Sequence[float] | np.ndarray | None = None,
    rhos: Sequence[float] | np.ndarray | None = None,
    rho0s: Sequence[float] | np.ndarray | None = None,
    exponents: Sequence[float] | np.ndarray | None = None,
    budget: str | None = None,
    out: str | Path | None = None,
    n_jobs: int | None = 1,
    scheduler: str | None = None,
    block_states: int = 4,
    progress: bool = False,
    **overrides: Any,
) -> FeasibilityMap:
    """The fraction of a trajectory's steps that are feasible, per (α or β, envelope) cell.

    ``betas`` | ``alphas`` and ``budget``: the rows, as :func:`feasibility_map`.

    ``states`` is a list of (z, pred, x, t) (e.g.
    :func:`pcbfopt.experiments.builtin.simulated_states`); each step's
    certificates are computed once (in its block's worker) and its grid is analytic (numpy) as
    in :func:`feasibility_map`. Blocks of ``block_states`` states run in parallel (joblib, or
    Dask with ``scheduler``) and are written to ``out`` as they finish (resumable).
    ``failed[id]`` is the fraction of steps where that check failed. Margins are not kept.
    """
    rows, row_axis, budget = _rows(betas, alphas, budget)
    _check_run_opts(n_jobs, scheduler, block_states, "block_states")
    _, axis, vals = _axes(sc, rows, rhos, rho0s, exponents)
    states = _check_states(states)
    ov = _row_overrides(overrides, rows, row_axis, budget)
    # validate the options and the first state before any parallel work
    z0, p0, x0, t0 = states[0]
    d0 = step_data(z0, p0, sc, x0, t0, **ov)

    h = hashlib.sha256()
    h.update(sc.to_toml().encode())
    h.update(json.dumps({"ov": ov, "axis": axis, "budget": budget, "block": block_states,
                         "row_axis": row_axis}, sort_keys=True, default=str).encode())
    _digest(h, rows, vals)
    for z, pred, x, t in states:
        _state_digest(h, z, pred, x, t)
    fp = h.hexdigest()[:20]
    starts = list(range(0, len(states), block_states))
    tasks = [(i, _traj_block, (i, states[s0:s0 + block_states], sc, rows, row_axis, axis,
                               vals, budget, ov)) for i, s0 in enumerate(starts)]
    outp = None if out is None else Path(out)
    res = _run_blocks(tasks, fp, outp, n_jobs, scheduler, progress, "map blocks (states)")
    total = sum(float(res[i]["_count"]) for i in range(len(starts)))
    keys = [k for k in res[0] if k not in ("_count", "_stats")]
    acc = _block_means(res, len(starts), keys, total)
    stats = np.concatenate([res[i]["_stats"] for i in range(len(starts))], axis=0)
    fmap = FeasibilityMap(
        rows=rows, row_axis=row_axis, axis=axis, values=vals, verdict=acc["verdict"],
        program=acc["program"],
        failed={k[7:]: v for k, v in acc.items() if k.startswith("failed_")},
        margins={}, n_states=len(states),
        meta=_meta(d0, budget, row_axis, t=[float(s[3]) for s in states], fingerprint=fp,
                   scenario_row=_scenario_row(sc, row_axis, ov), **_stats_meta(stats, d0)),
    )
    if outp is not None:
        fmap.save_npz(outp / "map.npz")
    return fmap
