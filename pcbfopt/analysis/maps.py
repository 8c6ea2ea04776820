"""Feasibility maps over (β, envelope): where the step program of method.md §5 is empty.

A map evaluates the analyser's checks (:func:`pcbfopt.analysis.feasibility.grid_checks`) over a
grid of
β (rows; with ``budget="beta"`` the privacy ball's budget is β, the §6 form) and an envelope
parameter (columns): ϱ(t_{k+1}) itself (``rhos``), or the ``rho0`` or the growth ``exponent`` of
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

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
_LABELS = {
    "rho": r"$\varrho(t_{k+1})$",
    "rho0": r"$\varrho_0$ in $\varrho(t)=\varrho_0+(r^*-\varrho_0)(t/t^*)^p$",
    "exponent": r"$p$ in $\varrho(t)=\varrho_0+(r^*-\varrho_0)(t/t^*)^p$",
}
_FORMAT = "pcbfopt.FeasibilityMap/1"


# ============================================================================ result type
@dataclass(frozen=True, eq=False)
class FeasibilityMap:
    """A feasibility map over β (rows) × an envelope parameter (columns).

    Attributes
    ----------
    betas : (B,) levels β.
    axis : "rho" (ϱ(t_{k+1})), "rho0" or "exponent".
    values : (R,) the second axis.
    verdict : (B, R) fraction of steps feasible (every applying check; 0 or 1 for one step).
    program : (B, R) fraction of steps whose program (method.md §5) is not empty.
    failed : id → (B, R) fraction of steps where that applying check failed.
    margins : id → (B, R) the check's margin (one step only; NaN where not evaluated).
    n_states : number of steps.
    meta : options (mode, privacy, family, budget, times, …).
    """

    betas: np.ndarray
    axis: str
    values: np.ndarray
    verdict: np.ndarray
    program: np.ndarray
    failed: dict[str, np.ndarray]
    margins: dict[str, np.ndarray]
    n_states: int
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.verdict.shape  # type: ignore[return-value]

    def save_npz(self, path: str | Path) -> Path:
        """Write axes, verdict, program verdict, failure fractions and margins to ``.npz``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data: dict[str, Any] = {
            "format": np.array(_FORMAT),
            "betas": self.betas,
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
        return cls(
            betas=data["betas"], axis=str(data["axis"]), values=data["values"],
            verdict=data["verdict"], program=data["program"],
            failed={k[7:]: v for k, v in data.items() if k.startswith("failed_")},
            margins={k[7:]: v for k, v in data.items() if k.startswith("margin_")},
            n_states=int(data["n_states"]), meta=json.loads(str(data["meta"])),
        )

    def plot(self, path: str | Path, *, which: str = "verdict", title: str | None = None,
             logx: bool | None = None, dpi: int = 120) -> Path:
        """PNG heatmap of the verdict with the feasibility boundary (contour at 1/2).

        ``which``: "verdict" (every applying check) or "program" (the program alone, without
        Theorem 2's conditions). Axes in the paper's symbols: β and ϱ(t_{k+1}) (or ϱ0, p); a
        one-step map also marks β = b(z) (Theorem 2 needs β ≤ b(z)). ``logx`` None: logarithmic
        β axis when the β range spans more than two decades. matplotlib (Agg canvas) is imported
        here only.
        """
        if which not in ("verdict", "program"):
            raise ParameterError.of("which", which, "'verdict' or 'program'")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig = Figure(figsize=(6.4, 4.8))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        V = (self.verdict if which == "verdict" else self.program).T  # rows: 2nd axis
        mesh = ax.pcolormesh(self.betas, self.values, V, cmap="RdYlGn", vmin=0.0, vmax=1.0,
                             shading="nearest")
        cb = fig.colorbar(mesh, ax=ax)
        cb.set_label("fraction of steps feasible" if self.n_states > 1
                     else "feasible (1) / infeasible (0)")
        if self.betas.size > 1 and self.values.size > 1 and V.min() < 0.5 < V.max():
            ax.contour(self.betas, self.values, V, levels=[0.5], colors="k", linewidths=1.5)
        b = self.meta.get("b")
        if self.n_states == 1 and isinstance(b, int | float) and math.isfinite(b):
            ax.axvline(b, color="0.2", linestyle="--", linewidth=1.0, label=r"$\beta = b(z)$")
            if self.betas.min() <= b <= self.betas.max():
                ax.legend(loc="upper left", fontsize=8)
        if logx is None:
            logx = bool(self.betas.min() > 0 and self.betas.max() / self.betas.min() > 100)
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(r"$\beta$")
        ax.set_ylabel(_LABELS[self.axis])
        if title is None:
            m = self.meta
            title = (f"{which}: mode {m.get('mode', '')}, {m.get('privacy', '')}, "
                     f"{m.get('family', '')}, budget {m.get('budget', '')}"
                     + (f", {self.n_states} steps" if self.n_states > 1
                        else f", $t_k$ = {float(m.get('t', 0.0)):.4g}"))
        ax.set_title(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
        return path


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
    if np.any(b <= 0):
        raise ParameterError.of("betas", b.tolist()[:5], "levels β > 0")
    v = _array(vals, {"rho": "rhos", "rho0": "rho0s", "exponent": "exponents"}[axis])
    if axis == "rho" and np.any(v < 0):
        raise ParameterError.of("rhos", v.tolist()[:5], "values ϱ(t_{k+1}) >= 0")
    if axis == "rho0" and (np.any(v < 0) or np.any(v >= sc.task.r)):
        raise ParameterError.of("rho0s", v.tolist()[:5], f"values in [0, r* = {sc.task.r})")
    if axis == "exponent" and np.any(v <= 0):
        raise ParameterError.of("exponents", v.tolist()[:5], "exponents > 0")
    return b, axis, v


def _array(v: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, "a 1-D array of finite numbers") from None
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
        raise ParameterError.of(name, v, "a non-empty 1-D array of finite numbers")
    return a


# ============================================================================ one state's grid
def _state_grid(d: StepData, sc: Scenario, betas: np.ndarray, axis: str, values: np.ndarray,
                budget: str, margins: bool) -> dict[str, np.ndarray]:
    """Verdicts of one step over betas × values (analytic, plus clarabel for a free-family box)."""
    rhos = envelope_values(sc, axis, values, d.t + d.dt)
    g = grid_checks(d, betas, rhos, budget_kind=budget)
    ok = grid_verdict(g)
    prog = grid_verdict(g, program_only=True)
    res: dict[str, np.ndarray] = {}
    fails = {cid: (~c.passed) for cid, c in g.items() if c.applies}
    marg = {cid: c.margin for cid, c in g.items()} if margins else {}
    if d.u_max is not None and d.family == "free":
        box_fail = np.zeros(ok.shape, dtype=bool)
        box_m = np.full(ok.shape, np.nan)
        for i, j in zip(*np.nonzero(prog), strict=True):
            dd = d.with_levels(beta=float(betas[i]), rho_next=float(rhos[j]), budget_kind=budget)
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
def _single_block(i: int, d: StepData, sc: Scenario, betas: np.ndarray, axis: str,
                  values: np.ndarray, budget: str) -> tuple[int, dict[str, np.ndarray]]:
    r = _state_grid(d, sc, betas, axis, values, budget, margins=True)
    return i, {k: (v.astype(np.float64) if v.dtype == bool else v) for k, v in r.items()}


def _traj_block(i: int, states: list, sc: Scenario, betas: np.ndarray, axis: str,
                values: np.ndarray, budget: str, overrides: dict) -> tuple[int, dict]:
    acc: dict[str, np.ndarray] = {}
    for z, pred, x, t in states:
        d = step_data(z, pred, sc, x, t, **overrides)
        r = _state_grid(d, sc, betas, axis, values, budget, margins=False)
        for k, v in r.items():
            acc[k] = acc.get(k, 0.0) + v.astype(np.float64)
    acc["_count"] = np.array(float(len(states)))
    return i, acc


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
    betas: Sequence[float] | np.ndarray,
    rhos: Sequence[float] | np.ndarray | None = None,
    rho0s: Sequence[float] | np.ndarray | None = None,
    exponents: Sequence[float] | np.ndarray | None = None,
    budget: str = "beta",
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
    """Feasibility of one step (or a trajectory) over a grid of β × an envelope parameter.

    Parameters
    ----------
    z, pred, sc, x, t : one step (as for :func:`pcbfopt.analysis.feasibility.analyse`); with
    ``states``
        (a list of (z, pred, x, t)) pass ``z = pred = None``: see :func:`trajectory_map`.
    betas : (B,) levels β (rows).
    rhos | rho0s | exponents : (R,) the second axis — ϱ(t_{k+1}) directly, or the envelope
        family's rho0 or growth exponent (exactly one).
    budget : "beta" (default, §6: the privacy ball's budget is β) or "alpha" (the budget stays
        (1 − α) b(z); β enters only Theorem 2's checks).
    certs : precomputed certificates of the step (reused).
    out : folder for the per-block results (resumable) and the final ``map.npz``.
    n_jobs, scheduler : joblib workers, or a Dask scheduler address (joblib's dask backend).
    block_rows : rows of β per block (one step); ``block_states``: states per block.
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
        return trajectory_map(states, sc, betas=betas, rhos=rhos, rho0s=rho0s,
                              exponents=exponents, budget=budget, out=out, n_jobs=n_jobs,
                              scheduler=scheduler, block_states=block_states,
                              progress=progress, **overrides)
    if budget not in ("alpha", "beta"):
        raise ParameterError.of("budget", budget, "'alpha' or 'beta'")
    _check_run_opts(n_jobs, scheduler, block_rows, "block_rows")
    b, axis, vals = _axes(sc, betas, rhos, rho0s, exponents)
    if x is None or t is None:
        raise ParameterError.of("x, t", (x, t), "the agent's position x_k and time t_k")
    ov = {k: v for k, v in overrides.items() if k not in ("beta", "rho_next")}
    if budget == "beta":
        ov["budget"] = "beta"
        ov["beta"] = float(b[0])
    d = step_data(z, pred, sc, x, t, certs=certs, **ov)

    h = hashlib.sha256()
    h.update(sc.to_toml().encode())
    h.update(json.dumps({"ov": ov, "axis": axis, "budget": budget, "rows": block_rows},
                        sort_keys=True, default=str).encode())
    _digest(h, b, vals)
    _state_digest(h, z, pred, x, t)
    fp = h.hexdigest()[:20]
    starts = list(range(0, b.size, block_rows))
    tasks = [(i, _single_block, (i, d, sc, b[s0:s0 + block_rows], axis, vals, budget))
             for i, s0 in enumerate(starts)]
    outp = None if out is None else Path(out)
    res = _run_blocks(tasks, fp, outp, n_jobs, scheduler, progress, "map blocks")
    keys = res[0].keys()
    full = {k: np.concatenate([res[i][k] for i in range(len(starts))], axis=0) for k in keys}
    fmap = FeasibilityMap(
        betas=b, axis=axis, values=vals, verdict=full["verdict"], program=full["program"],
        failed={k[7:]: v for k, v in full.items() if k.startswith("failed_")},
        margins={k[7:]: v for k, v in full.items() if k.startswith("margin_")},
        n_states=1, meta=_meta(d, budget, t=float(t), b=d.b, fingerprint=fp),
    )
    if outp is not None:
        fmap.save_npz(outp / "map.npz")
    return fmap


def _meta(d: StepData, budget: str, **extra: Any) -> dict:
    return {"mode": d.mode, "privacy": d.privacy, "family": d.family, "objective": d.objective,
            "budget": budget, "alpha": d.alpha, "u_max": d.u_max, "bound": d.bound,
            "conditional_on_y0": True, **extra}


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
    betas: Sequence[float] | np.ndarray,
    rhos: Sequence[float] | np.ndarray | None = None,
    rho0s: Sequence[float] | np.ndarray | None = None,
    exponents: Sequence[float] | np.ndarray | None = None,
    budget: str = "beta",
    out: str | Path | None = None,
    n_jobs: int | None = 1,
    scheduler: str | None = None,
    block_states: int = 4,
    progress: bool = False,
    **overrides: Any,
) -> FeasibilityMap:
    """The fraction of a trajectory's steps that are feasible, per (β, envelope) cell.

    ``states`` is a list of (z, pred, x, t) (e.g.
    :func:`pcbfopt.experiments.builtin.simulated_states`); each step's
    certificates are computed once (in its block's worker) and its grid is analytic (numpy) as
    in :func:`feasibility_map`. Blocks of ``block_states`` states run in parallel (joblib, or
    Dask with ``scheduler``) and are written to ``out`` as they finish (resumable).
    ``failed[id]`` is the fraction of steps where that check failed. Margins are not kept.
    """
    if budget not in ("alpha", "beta"):
        raise ParameterError.of("budget", budget, "'alpha' or 'beta'")
    _check_run_opts(n_jobs, scheduler, block_states, "block_states")
    b, axis, vals = _axes(sc, betas, rhos, rho0s, exponents)
    states = _check_states(states)
    ov = {k: v for k, v in overrides.items() if k not in ("beta", "rho_next")}
    if budget == "beta":
        ov["budget"] = "beta"
        ov["beta"] = float(b[0])
    # validate the options and the first state before any parallel work
    z0, p0, x0, t0 = states[0]
    d0 = step_data(z0, p0, sc, x0, t0, **ov)

    h = hashlib.sha256()
    h.update(sc.to_toml().encode())
    h.update(json.dumps({"ov": ov, "axis": axis, "budget": budget, "block": block_states},
                        sort_keys=True, default=str).encode())
    _digest(h, b, vals)
    for z, pred, x, t in states:
        _state_digest(h, z, pred, x, t)
    fp = h.hexdigest()[:20]
    starts = list(range(0, len(states), block_states))
    tasks = [(i, _traj_block, (i, states[s0:s0 + block_states], sc, b, axis, vals, budget, ov))
             for i, s0 in enumerate(starts)]
    outp = None if out is None else Path(out)
    res = _run_blocks(tasks, fp, outp, n_jobs, scheduler, progress, "map blocks (states)")
    total = sum(float(res[i]["_count"]) for i in range(len(starts)))
    keys = [k for k in res[0] if k != "_count"]
    acc = {k: sum(res[i][k] for i in range(len(starts))) / total for k in keys}
    fmap = FeasibilityMap(
        betas=b, axis=axis, values=vals, verdict=acc["verdict"], program=acc["program"],
        failed={k[7:]: v for k, v in acc.items() if k.startswith("failed_")},
        margins={}, n_states=len(states),
        meta=_meta(d0, budget, t=[float(s[3]) for s in states], fingerprint=fp),
    )
    if outp is not None:
        fmap.save_npz(outp / "map.npz")
    return fmap
