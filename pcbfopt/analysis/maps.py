"""Feasibility maps over (α or β, envelope): where the step program of method.md §5 is empty.

A map evaluates the analyser's checks (:func:`pcbfopt.analysis.feasibility.grid_checks`) over a
grid of the budget's parameter (rows: α, the budget (1 − α) b(z) — the scenario's default and
``pcbfopt feasibility``'s — or β, the budget β) and an envelope parameter (columns):
ϱ(t_{k+1}) itself (``rhos``), or the ``rho0`` or the growth ``exponent`` of
the envelope family ϱ(t) = ϱ0 + (r* − ϱ0)(t/t*)^p (method.md §10.2),
evaluated at each step's t_{k+1}.

The grid — rows, columns and budget — is one :class:`MapGrid`, checked when it is made.

* One step (:func:`feasibility_map`): the certificates are computed once; every cell is then
  numpy over the grid — no Python loop over cells in the analytic modes. A cell's verdict equals
  :func:`pcbfopt.analysis.feasibility.analyse` at that (β, ϱ).
* A trajectory (:func:`trajectory_map`, or ``states=`` of :func:`feasibility_map`): a list of
  (z, pred, x, t) states; each cell holds the fraction of steps that are feasible.
* The input box of the free family is the one non-analytic check: its cells (only those where
  every other program check passes) are solved one by one with clarabel.

How a map runs is one :class:`MapRun`. Work is split in blocks (rows of β for one step, groups
of states for a trajectory), run in parallel through joblib, or on a Dask cluster with
``MapRun(scheduler=ADDRESS)`` (``distributed.Client(ADDRESS)`` and joblib's dask backend). With
``MapRun(out=DIR)`` every block is written to ``DIR/block_<i>.npz`` as soon as it is done, with
a fingerprint of the inputs; a run that is interrupted and started again loads the blocks that
exist and computes only the missing ones. The result is :class:`FeasibilityMap`: ``.save_npz``
(axes, verdict, margins) and ``.plot`` (PNG heatmap with the feasibility boundary, matplotlib
imported lazily, Agg).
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
    "MapGrid",
    "MapRun",
    "feasibility_map",
    "trajectory_map",
    "envelope_values",
    "subgrid",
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


#: A grid's axis kind → the MapGrid field holding its values.
_COLUMN_FIELDS = {"rho": "rhos", "rho0": "rho0s", "exponent": "exponents"}

_Values = Sequence[float] | np.ndarray


@dataclass(frozen=True, eq=False)
class MapGrid:
    """The grid of a feasibility map (method.md §8): rows × columns, and the budget.

    Rows (exactly one): ``betas``, levels β > 0 (the budget is β), or ``alphas``, decays
    0 ≤ α < 1 (the budget is (1 − α) b(z), the scenario's default kind and ``pcbfopt
    feasibility``'s at its defaults). Columns (exactly one): ``rhos``, ϱ(t_{k+1}) ≥ 0 itself, or
    the envelope family's ``rho0s`` (each < r*, checked against the scenario when the map runs)
    or growth ``exponents`` > 0 (method.md §10.2). ``budget``: None (the rows' own) or, with
    ``betas``, "alpha": the budget stays (1 − α) b(z) and β enters only the guarantee's
    conditions. Each given axis is kept as a read-only float64 array; a bad value raises
    :class:`~pcbfopt.errors.ParameterError` naming the field, before any work.
    """

    betas: _Values | None = None
    alphas: _Values | None = None
    rhos: _Values | None = None
    rho0s: _Values | None = None
    exponents: _Values | None = None
    budget: str | None = None

    def __post_init__(self) -> None:
        if self.budget is not None and self.budget not in ROW_AXES:
            raise ParameterError.of("budget", self.budget, "'alpha' or 'beta'")
        if (self.betas is None) == (self.alphas is None):
            raise ParameterError.of("betas/alphas", "both" if self.betas is not None else None,
                                    "exactly one of betas (rows of β) and alphas (rows of α)")
        if self.alphas is not None:
            if self.budget == "beta":
                raise ParameterError.of("budget", self.budget,
                                        '"alpha" (or None) with rows of α')
            a = _array(self.alphas, "alphas")
            if np.any(a < 0) or np.any(a >= 1):
                raise ParameterError.of("alphas", a.tolist()[:5], "decays 0 <= α < 1")
            object.__setattr__(self, "alphas", a)
        else:
            b = _array(self.betas, "betas")
            if np.any(b <= 0):
                raise ParameterError.of("betas", b.tolist()[:5], "levels β > 0")
            object.__setattr__(self, "betas", b)
        given = [a for a, f in _COLUMN_FIELDS.items() if getattr(self, f) is not None]
        if len(given) != 1:
            raise ParameterError.of("rhos/rho0s/exponents", given or None,
                                    "exactly one of rhos, rho0s, exponents")
        name = _COLUMN_FIELDS[given[0]]
        v = _array(getattr(self, name), name)
        if given[0] == "rho" and np.any(v < 0):
            raise ParameterError.of("rhos", v.tolist()[:5], "values ϱ(t_{k+1}) >= 0")
        if given[0] == "rho0" and np.any(v < 0):
            raise ParameterError.of("rho0s", v.tolist()[:5], "values >= 0 (and < r*)")
        if given[0] == "exponent" and np.any(v <= 0):
            raise ParameterError.of("exponents", v.tolist()[:5], "exponents > 0")
        object.__setattr__(self, name, v)

    @property
    def row_axis(self) -> str:
        """"alpha" (rows of α) or "beta" (rows of β)."""
        return "alpha" if self.alphas is not None else "beta"

    @property
    def rows(self) -> np.ndarray:
        """The rows' values (α or β), a read-only float64 array."""
        return cast(np.ndarray, self.alphas if self.alphas is not None else self.betas)

    @property
    def budget_kind(self) -> str:
        """The budget the rows mean: "alpha" ((1 − α) b(z)) or "beta" (β)."""
        return "alpha" if self.alphas is not None else (self.budget or "beta")

    @property
    def axis(self) -> str:
        """The columns' kind: "rho", "rho0" or "exponent" (:data:`AXES`)."""
        return next(a for a, f in _COLUMN_FIELDS.items() if getattr(self, f) is not None)

    @property
    def values(self) -> np.ndarray:
        """The columns' values, a read-only float64 array."""
        cols = {"rho": self.rhos, "rho0": self.rho0s, "exponent": self.exponents}
        return cast(np.ndarray, cols[self.axis])

    def with_axes(self, rows: _Values, values: _Values) -> MapGrid:
        """The same kinds of rows, columns and budget over other values."""
        axes: dict[str, Any] = {f"{self.row_axis}s": rows, _COLUMN_FIELDS[self.axis]: values}
        return dataclasses.replace(self, **axes)

    def subgrid(self, rows: int | None, values: int | None) -> MapGrid:
        """``rows`` of the rows × ``values`` of the columns, evenly spaced in index with the
        ends kept (all of an axis for None or at least its size)."""
        return self.with_axes(subgrid(self.rows, rows), subgrid(self.values, values))

    def check(self, sc: Scenario) -> None:
        """The one check that needs the scenario: each rho0 < r*."""
        if self.rho0s is not None and np.any(self.values >= sc.task.r):
            raise ParameterError.of("rho0s", self.values.tolist()[:5],
                                    f"values in [0, r* = {sc.task.r})")


@dataclass(frozen=True)
class MapRun:
    """How a map runs: where it is kept, and how its blocks are spread.

    ``out``: folder for the per-block results (resumable: blocks already there with the same
    inputs are loaded, the rest computed) and the final ``map.npz``; None keeps nothing.
    ``n_jobs``: joblib workers (None or -1: all cores; 1: in this process); ``scheduler``: a
    Dask scheduler address instead (joblib's dask backend). ``block_rows``: rows of one step's
    map per block; ``block_states``: states of a trajectory per block (None: 4, and 1 for
    the tight and sampled maps of :func:`~pcbfopt.analysis.claim_maps.claims_map`, so that each
    step moves the bar). ``progress``: a tqdm bar over the blocks.
    """

    out: str | Path | None = None
    n_jobs: int | None = 1
    scheduler: str | None = None
    block_rows: int = 64
    block_states: int | None = None
    progress: bool = False

    def __post_init__(self) -> None:
        if self.out is not None and not isinstance(self.out, str | Path):
            raise ParameterError.of("out", self.out, "None or a folder (str or Path)")
        n = self.n_jobs
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n == 0 or n < -1):
            raise ParameterError.of("n_jobs", n, "None, -1 (all cores) or an integer >= 1")
        if self.scheduler is not None and not isinstance(self.scheduler, str):
            raise ParameterError.of("scheduler", self.scheduler,
                                    "None or a Dask scheduler address")
        for name in ("block_rows", "block_states"):
            b = getattr(self, name)
            if b is None and name == "block_states":
                continue
            if isinstance(b, bool) or not isinstance(b, int) or b < 1:
                raise ParameterError.of(name, b, "an integer >= 1")
        if not isinstance(self.progress, bool):
            raise ParameterError.of("progress", self.progress, "True or False")

    @property
    def states_per_block(self) -> int:
        """``block_states``, 4 when None."""
        return 4 if self.block_states is None else self.block_states

    @property
    def folder(self) -> Path | None:
        """``out`` as a Path (None: nothing kept)."""
        return None if self.out is None else Path(self.out)


def subgrid(values: np.ndarray, count: int | None) -> np.ndarray:
    """``count`` values of a grid, evenly spaced in index, ends kept (all when count is None or
    at least the grid's size)."""
    v = np.asarray(values, dtype=np.float64)
    if count is None or count >= v.size:
        return v
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ParameterError.of("count", count, "None or an integer >= 1")
    idx = np.unique(np.round(np.linspace(0, v.size - 1, count)).astype(int))
    return v[idx]


def _array(v: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, "a 1-D array of finite numbers") from None
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
        raise ParameterError.of(name, v, "a non-empty 1-D array of finite numbers")
    a = a.copy()
    a.setflags(write=False)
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


# ============================================================================ public API
def _grid(grid: Any) -> MapGrid:
    if not isinstance(grid, MapGrid):
        raise ParameterError.of("grid", type(grid).__name__,
                                "a MapGrid (pcbfopt.analysis.MapGrid(betas=…, rhos=…))")
    return grid


def _run(run: Any) -> MapRun:
    if run is None:
        return MapRun()
    if not isinstance(run, MapRun):
        raise ParameterError.of("run", type(run).__name__,
                                "None or a MapRun (pcbfopt.analysis.MapRun(n_jobs=…, out=…))")
    return run


def feasibility_map(
    z: Belief | None,
    pred: Prediction | None,
    sc: Scenario,
    x: np.ndarray | None = None,
    t: float | None = None,
    *,
    grid: MapGrid,
    states: Sequence[tuple] | None = None,
    certs: Certificates | None = None,
    run: MapRun | None = None,
    **overrides: Any,
) -> FeasibilityMap:
    """Feasibility of one step (or a trajectory) over a grid of the budget × an envelope parameter.

    Parameters
    ----------
    z, pred, sc, x, t : one step (as for :func:`pcbfopt.analysis.feasibility.analyse`); with
        ``states`` (a list of (z, pred, x, t)) pass ``z = pred = None``: see
        :func:`trajectory_map`.
    grid : the rows (levels β or decays α), the columns (ϱ(t_{k+1}), or the envelope family's
        rho0 or growth exponent) and the budget: a :class:`MapGrid`.
    certs : precomputed certificates of the step (reused).
    run : where the map is kept and how its blocks run (:class:`MapRun`; default one process,
        nothing kept, blocks of ``block_rows`` rows).
    **overrides : step options (:data:`pcbfopt.program.builder.OVERRIDES`), e.g. ``mode="paper",
        privacy="certified"``.

    Returns
    -------
    FeasibilityMap
    """
    grid, run = _grid(grid), _run(run)
    if states is not None:
        if z is not None or pred is not None:
            raise ParameterError.of("z", type(z).__name__, "None when states are given")
        return trajectory_map(states, sc, grid=grid, run=run, **overrides)
    rows, row_axis, budget = grid.rows, grid.row_axis, grid.budget_kind
    grid.check(sc)
    axis, vals = grid.axis, grid.values
    if x is None or t is None:
        raise ParameterError.of("x, t", (x, t), "the agent's position x_k and time t_k")
    if z is None or pred is None:
        raise ParameterError.of("z, pred", (type(z).__name__, type(pred).__name__),
                                "the step's belief and prediction (or states)")
    ov = _row_overrides(overrides, rows, row_axis, budget)
    d = step_data(z, pred, sc, x, t, certs=certs, **ov)

    block_rows = run.block_rows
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
    outp = run.folder
    res = _run_blocks(tasks, fp, outp, run.n_jobs, run.scheduler, run.progress, "map blocks")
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
    grid: MapGrid,
    run: MapRun | None = None,
    **overrides: Any,
) -> FeasibilityMap:
    """The fraction of a trajectory's steps that are feasible, per (α or β, envelope) cell.

    ``grid``: the rows, columns and budget (:class:`MapGrid`), as :func:`feasibility_map`.

    ``states`` is a list of (z, pred, x, t) (e.g.
    :func:`pcbfopt.experiments.builtin.simulated_states`); each step's
    certificates are computed once (in its block's worker) and its grid is analytic (numpy) as
    in :func:`feasibility_map`. Blocks of ``run.block_states`` states run in parallel (joblib,
    or Dask with ``run.scheduler``) and are written to ``run.out`` as they finish (resumable).
    ``failed[id]`` is the fraction of steps where that check failed. Margins are not kept.
    """
    grid, run = _grid(grid), _run(run)
    rows, row_axis, budget = grid.rows, grid.row_axis, grid.budget_kind
    grid.check(sc)
    axis, vals = grid.axis, grid.values
    block_states = run.states_per_block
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
    outp = run.folder
    res = _run_blocks(tasks, fp, outp, run.n_jobs, run.scheduler, run.progress,
                      "map blocks (states)")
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
