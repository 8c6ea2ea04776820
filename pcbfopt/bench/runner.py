"""The solver benchmark's runner: every backend × accuracy × start on every program of the
problem sets, one long-form CSV row per (problem, backend, accuracy, start).

What a row holds (:data:`FIELDS`): the median wall time of ``Solver.solve`` over ``repeats``
solves of a freshly loaded program (one untimed solve first: a control loop re-solves programs
of one structure, so the steady state is what it waits for), pcbfopt's status and the backend's
own, the build (setup) and solve times of the last solve apart (``build_time_s``,
``solve_time_s``), pcbfopt's three optimality figures at the answer (absolute, and relative to
their scales as in :mod:`pcbfopt.program.solution`), the objective error and the error in u
against the reference, how the backend got the problem (``route``), and the verdicts:

- ``success``: a point with scaled primal residual ≤ tol and relative objective error
  ``|f(x) − f*| / (1 + |f*|)`` ≤ tol (tol the level's), or, on a program the reference finds
  infeasible, the verdict infeasible (``infeasible_right``);
- ``wrong_optimal``: the backend said optimal (before pcbfopt's verdict: its status or a
  downgrade recorded in ``Solution.verdict``) but the program is infeasible, or the point is off
  by more than 10 × tol in residual or objective;
- ``infeasible_right``: on an infeasible program, whether the backend said infeasible (pcbfopt's
  ``infeasible``, or its claim when pcbfopt found no certificate it could check); on a feasible
  one, False when the backend claimed infeasibility (empty otherwise).

A user's QP read sparse from a file (:mod:`pcbfopt.bench.formats`) stays sparse for the
backends that take sparse matrices (``route`` ``sparse:…``, :mod:`pcbfopt.bench.sparse`); a
dense-only backend gets the densified :class:`Program` (``route`` ``dense``) when it has at most
``dense_limit`` entries, else its row is recorded with status ``skipped`` and the reason in
``error`` (and is not rerun). Every other row: ``route`` ``program``.

The reference of each program (:func:`reference`) is computed once per program and form (the
exact cones, and the 32-facet polytope a QP-only backend solves) with clarabel at pcbfopt's
default tolerances (1e-10/1e-11, tighter than ``high``) and polish, accepted only on pcbfopt's
own verdict (``optimal``: the three figures pass; ``infeasible``: a checked Farkas certificate),
with a second backend's answer (DAQP on QPs, IPOPT on cones) recorded beside it; when neither
gives one and the feasibility analyser proves the program empty, the reference is
``infeasible`` (backend ``analyser``).

Time limit: every solve runs in a worker process (:class:`Worker`, ``multiprocessing`` spawn);
a row that does not answer within ``(repeats + 1) × time_limit + grace`` seconds has its worker
killed and is a failed row (status ``timeout``), and the next row gets a fresh worker. The
backend's own time limit is set too where it has one
(:func:`pcbfopt.solvers.accuracy.time_limit_settings`), and a solve that returns after the limit
is also ``timeout``. A backend exception (or bad settings) is a failed row (status
``exception``), never a crash. Runs resume: rows already in the CSV are skipped.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import multiprocessing as mp
import os
import statistics
import time
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from multiprocessing.context import DefaultContext
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np

from pcbfopt.bench import sparse
from pcbfopt.bench.formats import QP, read_problem
from pcbfopt.bench.machine import machine
from pcbfopt.bench.problems import ProblemEntry, ProblemSet, info_kind, program_kind
from pcbfopt.errors import ParameterError
from pcbfopt.program.cone import Program

__all__ = ["FIELDS", "REF_FIELDS", "SolveLimits", "Worker", "InProcessWorker", "bench_backends",
           "execute", "reference", "run_benchmark", "read_rows", "evaluate"]

FACETS = 32
_Form = TypeVar("_Form", Program, QP)
_Out = TypeVar("_Out")
LEVEL_NAMES = ("low", "mid", "high")
STARTS = ("cold", "warm")

FIELDS = [
    "set", "problem", "kind", "backend", "accuracy", "tol", "start", "status", "backend_status",
    "claimed_optimal", "claimed_infeasible", "found", "runtime_s", "build_time_s", "solve_time_s",
    "repeats", "time_limit",
    "primal_residual", "dual_residual", "duality_gap", "primal_rel", "dual_rel", "gap_rel",
    "objective", "objective_err", "u_err", "u_err_exact", "form", "route", "reference", "expected",
    "success", "wrong_optimal", "infeasible_right", "iterations", "error",
]
REF_FIELDS = ["set", "problem", "form", "status", "backend", "objective", "x", "u",
              "second_backend", "second_u_err", "expected", "agrees_with_expected"]


def bench_backends() -> list[str]:
    """Every installed backend (:func:`pcbfopt.solvers.available`) and ``cvxpy`` if installed."""
    import importlib.util

    from pcbfopt import solvers

    out = list(solvers.available())
    if importlib.util.find_spec("cvxpy") is not None:
        out.append("cvxpy")
    return out


@functools.cache
def _cones_capable(backend: str) -> bool:
    if backend == "cvxpy":
        return True
    from pcbfopt import solvers

    return bool(solvers.info(backend).cones)


@functools.cache
def _warm_capable(backend: str) -> bool:
    if backend == "cvxpy":
        return False
    from pcbfopt import solvers

    return bool(solvers.info(backend).warm_start)


# ============================================================================ one row (worker)
def _figures(form: Program, x: np.ndarray | None, y: dict | None) -> dict:
    if x is None:
        return {}
    res, obj, dres, dsc, gap, gsc = form._figures(np.asarray(x, dtype=float), y)
    return {"primal_residual": res, "dual_residual": dres, "duality_gap": gap,
            "primal_rel": res / form.rhs_scale(), "dual_rel": dres / dsc if dsc else math.nan,
            "gap_rel": gap / gsc if gsc else math.nan, "objective": obj}


def _cvxpy_problem(p: Program) -> tuple[Any, Any]:
    import cvxpy as cp

    x = cp.Variable(p.nv)
    obj = 0.5 * cp.quad_form(x, cp.psd_wrap(np.array(p.P))) + np.array(p.q) @ x
    cons = []
    if p.n_eq:
        cons.append(np.array(p.A) @ x == np.array(p.b))
    if p.n_in:
        cons.append(np.array(p.G) @ x <= np.array(p.h))
    lo, hi = np.isfinite(p.lb), np.isfinite(p.ub)
    if lo.any():
        cons.append(x[np.flatnonzero(lo)] >= p.lb[lo])
    if hi.any():
        cons.append(x[np.flatnonzero(hi)] <= p.ub[hi])
    for c in p.cones:
        cons.append(cp.SOC(np.array(c.c) @ x + c.d, np.array(c.F) @ x + np.array(c.g)))
    return cp.Problem(cp.Minimize(obj), cons), x


def _load(job: dict) -> Program | QP:
    """The job's problem as its ``route`` needs it: ``program`` a pcbfopt program file,
    ``dense`` any accepted file as a (dense) Program, ``sparse:…`` the file's QP as read."""
    route = job.get("route", "program")
    if route == "program":
        return Program.load(job["path"])
    p = read_problem(job["path"])
    if route == "dense" and isinstance(p, QP):
        return p.to_program()
    return p


def _timed(job: dict, solve: Callable[[_Form], _Out],
           form: type[_Form]) -> tuple[list[float], _Form, _Out]:
    """``solve(program)`` on a fresh load of the job's program (no cached forms, as a new
    step's), once untimed and ``repeats`` times timed; a solve over the time limit is kept
    and ends the loop. ``form``: the class the job's route loads (:class:`QP` on a ``sparse:``
    route, else :class:`Program`). Returns (wall times, the last program, its result)."""
    walls: list[float] = []
    for r in range(job["repeats"] + 1):
        loaded = _load(job)
        if not isinstance(loaded, form):
            raise TypeError(f"route {job.get('route', 'program')!r} of {job['path']} gave a "
                            f"{type(loaded).__name__}, not a {form.__name__}")
        p = loaded
        t0 = time.perf_counter()
        out = solve(p)
        w = time.perf_counter() - t0
        if r:
            walls.append(w)
        if w > job["time_limit"]:
            walls.append(w)
            break
    return walls, p, out


def _execute_cvxpy(job: dict) -> dict:
    import cvxpy as cp

    settings = dict(job["settings"])
    stime = math.nan

    def solve(p: Program) -> tuple[Any, Any]:
        prob, x = _cvxpy_problem(p)
        prob.solve(solver=cp.CLARABEL, **settings)
        return prob, x

    walls, p, (prob, x) = _timed(job, solve, Program)
    status = str(prob.status)
    xv = None if x.value is None else np.array(x.value, dtype=float)
    stats = prob.solver_stats
    if stats is not None and stats.solve_time is not None:
        stime = float(stats.solve_time)
    pstat = {"optimal": "optimal", "infeasible": "infeasible",
             "optimal_inaccurate": "inaccurate"}.get(status, "error")
    out = {"status": pstat, "backend_status": status, "claimed_optimal": status == "optimal",
           "claimed_infeasible": status.startswith("infeasible"), "found": xv is not None,
           "runtime_s": statistics.median(walls), "solve_time_s": stime,
           "repeats": len(walls), "x": None if xv is None else xv.tolist(),
           "iterations": getattr(stats, "num_iters", None)}
    out.update(_figures(p, xv, None))
    return out


def _execute_sparse(job: dict) -> dict:
    x0 = None if job.get("x0") is None else np.asarray(job["x0"], dtype=float)
    walls, qp, res = _timed(job, lambda q: sparse.solve(q, job["backend"], job["settings"], x0),
                            QP)
    out = {"status": res.status, "backend_status": res.backend_status[:160],
           "claimed_optimal": res.claimed_optimal, "claimed_infeasible": res.claimed_infeasible,
           "found": res.x is not None, "runtime_s": statistics.median(walls),
           "build_time_s": res.build_time_s, "solve_time_s": res.solve_time_s,
           "repeats": len(walls), "x": None if res.x is None else res.x.tolist(),
           "iterations": res.iterations}
    if res.x is not None:
        f = sparse.figures(qp, res.x, res.y, res.z, res.z_box)
        out.update(primal_residual=f.primal_residual, dual_residual=f.dual_residual,
                   duality_gap=f.duality_gap, primal_rel=f.primal_rel, dual_rel=f.dual_rel,
                   gap_rel=f.gap_rel, objective=f.objective)
    return out


def execute(job: dict) -> dict:
    """Run one row's solves (in the worker): ``job`` has ``path``, ``backend``, ``settings``,
    ``x0`` (or None), ``repeats``, ``time_limit`` and ``route``. Returns the measured fields
    (and ``x``)."""
    if str(job.get("route", "")).startswith("sparse:"):
        return _execute_sparse(job)
    if job["backend"] == "cvxpy":
        return _execute_cvxpy(job)
    from pcbfopt.program.solution import Status
    from pcbfopt.solvers import Solver

    settings = dict(job["settings"])
    if job.get("x0") is not None:
        settings["x0"] = np.asarray(job["x0"], dtype=float)
    solver = Solver(job["backend"], **settings)
    walls, p, sol = _timed(job, solver.solve, Program)
    form = p if (not p.cones or _cones_capable(job["backend"])) else p.to_polytope(FACETS)
    claimed_opt = sol.status is Status.optimal or sol.verdict is not None
    claimed_inf = sol.status is Status.infeasible or sol.backend_status.startswith(
        "backend reported infeasible")
    out = {"status": sol.status.value, "backend_status": sol.backend_status[:160],
           "claimed_optimal": claimed_opt, "claimed_infeasible": claimed_inf,
           "found": sol.x is not None, "runtime_s": statistics.median(walls),
           "build_time_s": sol.build_time_s, "solve_time_s": sol.solve_time_s,
           "repeats": len(walls),
           "x": None if sol.x is None else sol.x.tolist(),
           "iterations": sol.iterations}
    out.update(_figures(form, sol.x, sol.y))
    return out


def _answer(fn: Callable[[dict], dict], job: dict) -> dict:
    """``fn(job)``, an exception turned into a failed row's fields."""
    try:
        return fn(job)
    except Exception as exc:  # noqa: BLE001 - a failed row, reported to the parent
        return {"status": "exception", "error": f"{type(exc).__name__}: {exc}"[:300],
                "traceback": traceback.format_exc()[-2000:]}


def _worker_main(conn: Any, fn: Callable[[dict], dict]) -> None:  # pragma: no cover - child
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        if job.get("_ping"):
            if fn is execute:
                _warm_up()
            conn.send({"status": "ready"})
            continue
        conn.send(_answer(fn, job))


def _warm_up() -> None:  # pragma: no cover - runs in the child
    """One tiny solve: imports the registry and compiles (or loads) pcbfopt's numba checks
    before the first timed row (not inside any row's time limit)."""
    from pcbfopt.program.cone import SOC
    from pcbfopt.solvers import Solver

    p = Program(np.eye(2), np.array([-2.0, 0.0]), cones=(SOC.ball(np.eye(2), np.zeros(2), 1.0),))
    Solver("clarabel").solve(p)


class InProcessWorker:
    """Runs ``fn`` (default :func:`execute`) in this process: no time-out is enforced (tests,
    and backends known not to hang); an exception is still a failed row."""

    def __init__(self, fn: Callable[[dict], dict] | None = None) -> None:
        self.fn = fn or execute

    def run(self, job: dict, timeout: float) -> dict:
        return _answer(self.fn, job)

    def close(self) -> None:
        pass


class Worker:
    """A child process that runs ``fn`` (default :func:`execute`); killed and replaced when a
    row does not answer in time. ``context``: the ``multiprocessing`` start method (``spawn``
    by default: no state of the parent's native libraries is shared)."""

    def __init__(self, fn: Callable[[dict], dict] | None = None, context: str = "spawn",
                 start_timeout: float = 600.0) -> None:
        # every start method's context has ``Process`` (the stubs give it to the concrete
        # context classes only, not to the ``BaseContext`` that ``get_context(str)`` returns)
        self._ctx = cast(DefaultContext, mp.get_context(context))
        self.fn = fn or execute
        self.start_timeout = start_timeout
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None

    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_worker_main, args=(child, self.fn), daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent
        parent.send({"_ping": True})  # start-up (imports, numba) outside every row's limit
        if not parent.poll(self.start_timeout):
            self.kill()
            raise RuntimeError(f"the benchmark worker did not start in {self.start_timeout} s")
        parent.recv()

    def run(self, job: dict, timeout: float) -> dict:
        """``execute(job)`` in the child; a dict with status ``timeout`` / ``crash`` when the
        child does not answer within ``timeout`` seconds or dies."""
        if self._proc is None or not self._proc.is_alive():
            self._start()
        conn = self._conn
        if conn is None:
            raise RuntimeError("the benchmark worker has no connection to its child")
        t0 = time.perf_counter()
        try:
            conn.send(job)
            if conn.poll(timeout):
                return conn.recv()
        except (EOFError, OSError, BrokenPipeError) as exc:
            self.kill()
            return {"status": "crash", "error": f"worker died: {type(exc).__name__}"}
        self.kill()
        return {"status": "timeout",
                "error": f"no answer in {time.perf_counter() - t0:.1f} s: worker killed",
                "runtime_s": job["time_limit"]}

    def kill(self) -> None:
        """End the child (this worker's own process, by its handle)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def close(self) -> None:
        # (the child and its connection are set and cleared together)
        if self._proc is not None and self._proc.is_alive() and self._conn is not None:
            try:
                self._conn.send(None)
                self._proc.join(5)
            except (OSError, BrokenPipeError):
                pass
        self.kill()


# ============================================================================ references
def reference(p: Program, time_limit: float | None = None) -> dict:
    """The trusted answer of ``p`` (pcbfopt's verdicts): clarabel at pcbfopt's defaults, kept
    when pcbfopt says ``optimal`` or ``infeasible``; else IPOPT (cones) / DAQP (QP) under the same
    rule; else ``unknown``. A second backend's u error is recorded beside an optimal reference.
    ``time_limit``: clarabel's, in seconds (None: none)."""
    from pcbfopt import solvers

    second = "casadi:ipopt" if p.cones else "daqp"
    avail = set(solvers.available())
    ref = {"status": "unknown", "backend": "", "objective": math.nan, "x": None, "u": None,
           "second_backend": "", "second_u_err": math.nan}
    for b in ("clarabel", second):
        if b not in avail:
            continue
        opts = {"time_limit": float(time_limit)} if b == "clarabel" and time_limit else {}
        sol = solvers.Solver(b, **opts).solve(p)
        if sol.ok or sol.status.value == "infeasible":
            ref.update(status=sol.status.value, backend=b,
                       objective=math.nan if sol.objective is None else sol.objective,
                       x=None if sol.x is None else sol.x.tolist(),
                       u=None if sol.u is None else sol.u.tolist())
            break
    if ref["status"] == "optimal" and second in avail and ref["backend"] != second:
        s2 = solvers.Solver(second).solve(p)
        ref["second_backend"] = second
        if s2.u is not None:
            ref["second_u_err"] = float(np.abs(s2.u - np.asarray(ref["u"])).max())
    return ref


def sparse_reference(qp: QP, time_limit: float | None = None) -> dict:
    """The trusted answer of a sparse QP: clarabel (sparse) at pcbfopt's defaults, kept when
    it says Solved (optimal) or PrimalInfeasible (infeasible), else ``unknown``."""
    ref = {"status": "unknown", "backend": "", "objective": math.nan, "x": None, "u": None,
           "second_backend": "", "second_u_err": math.nan}
    res = sparse.solve(qp, "clarabel", {"time_limit": float(time_limit)} if time_limit else {})
    if res.claimed_optimal and res.x is not None:
        f = sparse.figures(qp, res.x, res.y, res.z, res.z_box)
        ref.update(status="optimal", backend="clarabel (sparse)", objective=f.objective,
                   x=res.x.tolist(), u=res.x.tolist())
    elif res.claimed_infeasible:
        ref.update(status="infeasible", backend="clarabel (sparse)")
    return ref


def _ref_forms(entry: ProblemEntry, time_limit: float | None = None) -> dict[str, dict]:
    if entry.info is not None and entry.info.sparse:
        qp = read_problem(entry.path)
        if isinstance(qp, QP):
            r = sparse_reference(qp, time_limit)
            r["expected"] = entry.expected or ""
            r["agrees_with_expected"] = ""
            return {"exact": r}
    if entry.info is None:
        p = Program.load(entry.path)
    else:
        q = read_problem(entry.path)
        p = q.to_program() if isinstance(q, QP) else q
    forms = {"exact": p}
    if p.cones:
        forms[f"poly{FACETS}"] = p.to_polytope(FACETS)
    out = {}
    for name, q in forms.items():
        r = reference(q, time_limit)
        exp = entry.expected
        r["expected"] = exp or ""
        if r["status"] == "unknown" and exp == "infeasible":
            # no backend's certificate passed pcbfopt's check, but the analyser proves the exact
            # program empty (and the inscribed polytope is smaller still)
            r.update(status="infeasible", backend="analyser")
        # the analyser speaks of the exact program; a polytope is only smaller
        if exp is None or r["status"] == "unknown" or (name != "exact" and exp == "feasible"):
            r["agrees_with_expected"] = ""
        else:
            r["agrees_with_expected"] = (exp == "feasible") == (r["status"] == "optimal")
        out[name] = r
    return out


def _num(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def _load_refs(path: Path) -> dict[tuple, dict]:
    refs: dict[tuple, dict] = {}
    if not path.is_file():
        return refs
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            r["objective"] = float(r["objective"]) if r["objective"] else math.nan
            r["x"] = [float(v) for v in r["x"].split()] if r["x"] else None
            r["u"] = [float(v) for v in r["u"].split()] if r["u"] else None
            refs[(r["set"], r["problem"], r["form"])] = r
    return refs


def _write_ref(path: Path, key: tuple, r: dict) -> None:
    new = not path.is_file()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, REF_FIELDS)
        if new:
            w.writeheader()
        row = {"set": key[0], "problem": key[1], "form": key[2]}
        for k in REF_FIELDS[3:]:
            v = r.get(k)
            row[k] = " ".join(repr(float(t)) for t in v) if k in ("x", "u") and v else _num(v)
        w.writerow(row)


# ============================================================================ verdicts
def _b(v: Any) -> bool:
    return v is True or v == "True"


def evaluate(res: dict, ref: dict, ref_exact: dict | None, tol: float) -> dict:
    """The verdict columns of one row from the worker's result and the references."""
    out: dict[str, Any] = {}
    st = ref.get("status", "unknown")
    x = res.get("x")
    found = x is not None
    out["reference"] = st
    claimed_opt = _b(res.get("claimed_optimal"))
    if st == "optimal" and found and ref.get("x") is not None:
        fstar = float(ref["objective"])
        obj = float(res.get("objective", math.nan))
        oerr = (obj - fstar) / (1.0 + abs(fstar))
        pr = float(res.get("primal_rel", math.inf))
        out["objective_err"] = oerr
        ux = np.asarray(x)[: len(ref["u"])]
        out["u_err"] = float(np.abs(ux - np.asarray(ref["u"])).max())
        if ref_exact is not None and ref_exact.get("u") is not None:
            out["u_err_exact"] = float(np.abs(ux - np.asarray(ref_exact["u"])).max())
        out["success"] = bool(pr <= tol and abs(oerr) <= tol)
        out["wrong_optimal"] = bool(claimed_opt and (pr > 10 * tol or abs(oerr) > 10 * tol))
        if _b(res.get("claimed_infeasible")):
            out["infeasible_right"] = False
    elif st == "optimal":
        out["success"] = False
        out["wrong_optimal"] = claimed_opt  # "optimal" without a usable point
        if _b(res.get("claimed_infeasible")):
            out["infeasible_right"] = False
    elif st == "infeasible":
        # the backend's verdict is right when it says infeasible, whether or not pcbfopt could
        # check a Farkas certificate (status infeasible) or not (error "backend reported ...")
        right = res.get("status") == "infeasible" or _b(res.get("claimed_infeasible"))
        out["success"] = right
        out["infeasible_right"] = right
        out["wrong_optimal"] = claimed_opt
    return out


# ============================================================================ the run
def _commit() -> str:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                           text=True, cwd=Path(__file__).resolve().parent, check=False,
                           timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=False, timeout=10,
                               cwd=Path(__file__).resolve().parent).stdout.strip()
        return r.stdout.strip() + (" + uncommitted changes" if dirty else "") or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _write_meta(out: Path, sets: Sequence[ProblemSet], time_limit: float, repeats: int,
                command: str | None, finished: bool, fresh: bool = False) -> None:
    """Write ``run.json``: the run's start and end, machine, versions, commit, command, sets.
    ``fresh``: no row was recorded yet, so a ``run.json`` left there describes another run
    (its start, its notes of reruns) and is replaced, not continued."""
    import datetime
    import json

    path = out / "run.json"
    meta = json.loads(path.read_text()) if path.is_file() and not fresh else {}
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    if finished:
        meta["finished"] = now
    else:
        meta.setdefault("started", now)
        meta.update(machine("clarabel", "proxsuite", "piqp", "daqp", "osqp", "casadi",
                            "qpsolvers", "quadprog", "highspy", "scs", "cvxpy"))
        meta.update(time_limit=time_limit, repeats=repeats, commit=_commit())
        if command:
            meta["command"] = command
        meta.setdefault("sets", {}).update({s.name: s.description for s in sets})
        from pcbfopt.bench.problems import summarise_set

        for s in sets:
            summ = summarise_set(s)
            if summ is not None:
                meta.setdefault("set_info", {})[s.name] = dataclasses.asdict(summ)
    path.write_text(json.dumps(meta, indent=1))


def read_rows(path: str | os.PathLike) -> list[dict]:
    """The rows of a results CSV (strings, as written); ``<path>.gz`` (the committed, deflated
    copy) is read when ``path`` itself is missing."""
    import gzip

    path = Path(path)
    gz = path.with_name(path.name + ".gz")
    if not path.is_file():
        if not gz.is_file():
            return []
        with gzip.open(gz, "rt", newline="") as f:
            return list(csv.DictReader(f))
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _unpack(csv_path: Path) -> None:
    """Resume from a committed ``results.csv.gz``: unpack it to ``results.csv`` first."""
    import gzip
    import shutil

    gz = csv_path.with_name(csv_path.name + ".gz")
    if not csv_path.is_file() and gz.is_file():
        with gzip.open(gz, "rb") as src, open(csv_path, "wb") as dst:
            shutil.copyfileobj(src, dst)


def _jobs(sets: Sequence[ProblemSet], backends: Sequence[str], levels: Sequence[str],
          starts: Sequence[str], done: set) -> list[tuple]:
    jobs = []
    for s in sets:
        for e in s.programs:
            for b in backends:
                for lv in levels:
                    for st in starts:
                        if st == "warm" and (e.prev is None or not _warm_capable(b)):
                            continue
                        if (s.name, e.name, b, lv, st) in done:
                            continue
                        jobs.append((s, e, b, lv, st))
    return jobs


def _route(e: ProblemEntry, backend: str, dense_limit: int) -> tuple[str, str]:
    """(route, skip reason or ""): how ``backend`` gets the problem of ``e``."""
    if e.info is None:
        return "program", ""
    if not e.info.sparse:
        return "dense", ""
    r = sparse.sparse_route(backend) if backend != "cvxpy" else None
    if r is not None:
        return ("sparse:clarabel" if r == "clarabel" else f"sparse:qpsolvers-{r}"), ""
    entries = e.info.nv * (e.info.nv + e.info.n_eq + e.info.n_in)
    if entries > dense_limit:
        return "dense", (f"{backend} takes dense matrices only, and P, G, A of this problem "
                         f"({e.info.nv} variables, {e.info.n_eq + e.info.n_in} rows) would be "
                         f"{entries:.3g} dense entries ({8 * entries / 1e6:.0f} MB) > "
                         f"{dense_limit:.3g}")
    return "dense", ""


def _upgrade_csv(path: Path) -> None:
    """Rewrite a results CSV of an older column set with the current :data:`FIELDS` (columns
    it lacks left empty), so that appended rows line up with the header."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames == FIELDS:
            return
        rows = list(reader)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


@dataclasses.dataclass(frozen=True)
class SolveLimits:
    """How each row of :func:`run_benchmark` is solved: ``time_limit`` seconds a solve may take
    (> 0; also passed to the backends that take one, and clarabel's references get
    ``max(60, 10 × time_limit)``), ``repeats`` timed solves a row (≥ 1, the median kept),
    ``grace`` seconds beyond ``(repeats + 1) × time_limit`` before the worker is stopped
    (≥ 0), ``dense_limit`` the most dense entries of P, G, A a dense-only backend is given (≥ 1;
    a larger problem's row is recorded as skipped). Checked when made."""

    time_limit: float = 2.0
    repeats: int = 3
    grace: float = 20.0
    dense_limit: int = sparse.DENSE_LIMIT

    def __post_init__(self) -> None:
        t = self.time_limit
        if isinstance(t, bool) or not (isinstance(t, int | float) and math.isfinite(t) and t > 0):
            raise ParameterError.of("time_limit", t, "a number of seconds > 0")
        r = self.repeats
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ParameterError.of("repeats", r, "an integer >= 1")
        g = self.grace
        if isinstance(g, bool) or not (isinstance(g, int | float) and math.isfinite(g) and g >= 0):
            raise ParameterError.of("grace", g, "a number of seconds >= 0")
        n = self.dense_limit
        if isinstance(n, bool) or not isinstance(n, int | float) or not n >= 1:
            raise ParameterError.of("dense_limit", n, "a number of entries >= 1")


def run_benchmark(
    sets: Sequence[ProblemSet], out_dir: str | os.PathLike, *,
    backends: Sequence[str] | None = None, levels: Sequence[str] = LEVEL_NAMES,
    starts: Sequence[str] = STARTS, limits: SolveLimits | None = None, progress: bool = True,
    worker: Worker | InProcessWorker | None = None,
    log: Callable[[str], None] | None = print, command: str | None = None,
) -> Path:
    """Run every (program, backend, level, start) not yet in ``out_dir/results.csv`` and append
    its row; the references go to ``out_dir/references.csv`` (computed once, clarabel limited to
    ``max(60, 10 × time_limit)`` s). ``limits``: how each row is solved (:class:`SolveLimits`;
    default 2 s, 3 repeats). Returns the CSV. What it prints (``log``) is what it does:
    the number of rows it will append, the rows already there, the warm rows it cannot run (no
    previous solution to start from) and the skipped rows (recorded, with their reason).
    ``worker`` (tests): a :class:`Worker`-like object with ``run(job, timeout)`` and ``close()``."""
    from tqdm import tqdm

    from pcbfopt.solvers.accuracy import accuracy_settings, time_limit_settings, tolerance

    if limits is None:
        limits = SolveLimits()
    elif not isinstance(limits, SolveLimits):
        raise ParameterError.of("limits", type(limits).__name__, "None or a SolveLimits")
    time_limit, repeats, grace = limits.time_limit, limits.repeats, limits.grace
    dense_limit = limits.dense_limit
    backends = bench_backends() if backends is None else list(backends)
    if not backends:
        raise ParameterError.of("backend", backends, "at least one installed backend")
    for lv in levels:
        tolerance(lv)
    for st in starts:
        if st not in STARTS:
            raise ParameterError.of("start", st, "cold or warm")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, ref_path = out / "results.csv", out / "references.csv"
    _unpack(csv_path)
    _upgrade_csv(csv_path)
    done = {(r["set"], r["problem"], r["backend"], r["accuracy"], r["start"])
            for r in read_rows(csv_path)}
    jobs = _jobs(sets, backends, levels, starts, done)
    _write_meta(out, sets, time_limit, repeats, command, finished=False, fresh=not done)
    ref_limit = max(60.0, 10.0 * time_limit)
    refs = _load_refs(ref_path)
    need = [(s, e) for s, e in {(j[0].name, j[1].name): (j[0], j[1]) for j in jobs}.values()
            if (s.name, e.name, "exact") not in refs]
    for s, e in tqdm(need, desc="references", disable=not progress or not need):
        for form, r in _ref_forms(e, ref_limit).items():
            _write_ref(ref_path, (s.name, e.name, form), r)
    refs = _load_refs(ref_path)
    kinds: dict[str, str] = {}  # program file -> kind (cone programs have cones)

    def kind_of(e: ProblemEntry) -> str:
        k = kinds.get(str(e.path))
        if k is None:
            k = kinds[str(e.path)] = (info_kind(e.info) if e.info is not None
                                      else program_kind(Program.load(e.path)))
        return k

    def form_of(e: ProblemEntry, b: str) -> str:
        return ("exact" if (not kind_of(e).startswith("cone") or _cones_capable(b))
                else f"poly{FACETS}")

    # warm rows need the previous program's reference solution: decided before counting
    no_start = [j for j in jobs if j[4] == "warm"
                and refs.get((j[0].name, j[1].prev, form_of(j[1], j[2])), {}).get("x") is None]
    jobs = [j for j in jobs if j not in no_start]
    routes = {(s.name, e.name, b): _route(e, b, dense_limit) for s, e, b, _, _ in jobs}
    n_skip = sum(bool(routes[(s.name, e.name, b)][1]) for s, e, b, _, _ in jobs)
    if log:
        msg = f"{len(jobs)} rows to run ({len(done)} already in {csv_path})"
        if n_skip:
            msg += f"; {n_skip} of them recorded as skipped (a dense-only backend on a problem " \
                   "too large to densify)"
        if no_start:
            msg += f"; {len(no_start)} warm rows not run: the previous program has no " \
                   "reference solution to start from"
        log(msg)
    own = worker is None
    worker = Worker() if own and len(jobs) > n_skip else worker
    new = not csv_path.is_file()
    try:
        with open(csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            for s, e, b, lv, st in tqdm(jobs, desc="solves", disable=not progress):
                kind = kind_of(e)
                form = form_of(e, b)
                route, skip = routes[(s.name, e.name, b)]
                ref = refs.get((s.name, e.name, form), {})
                tol = tolerance(lv)
                row = {"set": s.name, "problem": e.name, "kind": kind, "backend": b,
                       "accuracy": lv, "tol": tol, "start": st, "form": form, "route": route,
                       "time_limit": time_limit, "expected": e.expected or ""}
                if skip:
                    row.update(status="skipped", error=skip, found=False, claimed_optimal=False,
                               claimed_infeasible=False, success=False, wrong_optimal=False,
                               reference=ref.get("status", "unknown"))
                    w.writerow({k: _num(v) for k, v in row.items()})
                    f.flush()
                    continue
                x0 = None
                if st == "warm":
                    x0 = refs[(s.name, e.prev, form)]["x"]
                settings = {**accuracy_settings(b, lv), **time_limit_settings(b, time_limit)}
                job = {"path": str(e.path), "backend": b, "settings": settings, "x0": x0,
                       "repeats": repeats, "time_limit": time_limit, "route": route}
                if worker is None:  # made above whenever a row is not skipped
                    raise RuntimeError("run_benchmark: no worker for a row to run")
                res = worker.run(job, timeout=(repeats + 1) * time_limit + grace)
                if res.get("status") not in ("timeout", "exception", "crash") and float(
                        res.get("runtime_s", 0.0)) > time_limit:
                    res["status"] = "timeout"
                    res["error"] = f"a solve took {res['runtime_s']:.3g} s > {time_limit} s"
                    res["x"] = None
                    res["found"] = False
                row.update({k: v for k, v in res.items() if k in FIELDS})
                if res.get("status") in ("timeout", "exception", "crash"):
                    row.update(found=False, claimed_optimal=False, claimed_infeasible=False,
                               success=False, wrong_optimal=False,
                               runtime_s=res.get("runtime_s", time_limit),
                               reference=ref.get("status", "unknown"))
                else:
                    row.update(evaluate(res, ref, refs.get((s.name, e.name, "exact")), tol))
                w.writerow({k: _num(v) for k, v in row.items()})
                f.flush()
    finally:
        if own and worker is not None:
            worker.close()
    _write_meta(out, sets, time_limit, repeats, command, finished=True)
    return csv_path
