"""CasADi backends: ``casadi`` (``conic`` with qpOASES, polytope) and ``casadi:ipopt``
(``nlpsol`` with IPOPT, exact cones as smooth constraints).

Both build their CasADi function once per *structure* (sizes and settings) with every number
of the program as a parameter, and keep it in a module cache; re-solving a program of the same
shape costs only the call.

``casadi`` — qpOASES via ``casadi.conic("S", "qpoases", {"h", "a"})``: ``[A; G]`` with
``lba = [b; −∞]``, ``uba = [b; h]``, ``lbx = lb``, ``ubx = ub``. Settings: qpOASES plugin
options (the names in ``casadi.doc_conic("qpoases")``, e.g. ``printLevel``, ``nWSR``,
``terminationTolerance``, ``enableRegularisation``, ``hessian_type``, ``sparse``, ``schur``)
and CasADi's ``error_on_fail``, ``print_time``, ``verbose``. Defaults: ``printLevel =
"none"``, ``error_on_fail = False``. A singular ``P`` is handed to qpOASES as
``hessian_type = "semidef"``, which regularises; a degenerate (rank-deficient) program may
still end in a qpOASES error status, reported as ``error``.

``casadi:ipopt`` — IPOPT via ``casadi.nlpsol``: the cone ``‖F x + g‖ ≤ cᵀx + d`` is the smooth
pair ``‖F x + g‖² − (cᵀx + d)² ≤ 0`` and ``cᵀx + d ≥ 0`` (for a ball, ``c = 0``, the single
convex ``‖F x + g‖² ≤ d²``; a ball of negative radius is reported infeasible by pcbfopt before
IPOPT runs). Settings: ``"ipopt.<option>"`` for the IPOPT options in ``IPOPT_OPTIONS`` and
CasADi's ``print_time``, ``error_on_fail``, ``verbose``, plus pcbfopt's ``x0`` (initial point).
Defaults: ``ipopt.tol = 1e-10``, ``ipopt.constr_viol_tol = 1e-10``, ``ipopt.print_level = 0``,
``ipopt.sb = "yes"``, ``print_time = False``.

Output: qpOASES prints its licence banner whenever a solver memory is created — at
``casadi.conic`` and at each ``Function.buffer()`` — whatever ``printLevel`` says; the solves
themselves print nothing with ``printLevel = "none"``. CasADi's Python module sends its output
stream to ``sys.stdout`` (measured: nothing reaches fds 1/2; tests/test_quiet.py checks it in a
subprocess), so the backend captures the Python streams (``_quiet.capture``,
``CAPTURE_OUTPUT``; no fd redirection, whose syscalls would cost ~20 µs on every new program)
around the per-program setup (function and buffer, once per program and settings) and around
the rarely used dict call (a concurrent solve may create a memory), never around the buffered
hot call; the banner is kept in the ``Solution.info["solver_output"]`` of the solve that built
the setup. A ``printLevel`` other than ``"none"`` or ``verbose = True`` turns the capture off
(the user asked for the log).
``casadi:ipopt`` is silenced by its settings alone (``ipopt.print_level = 0``, ``ipopt.sb =
"yes"``, ``print_time = False``): no capture.

Dependent equality rows are reduced first (SVD), for both: IPOPT stops with
``Not_Enough_Degrees_Of_Freedom`` when there are more equalities than variables, and qpOASES
declared a feasible LP with a redundant equality infeasible.

Limitations, kept honest:

- IPOPT is a local NLP method. Its ``Infeasible_Problem_Detected`` is a *local* certificate (a
  stationary point of the constraint violation); for these convex constraints it is right in
  practice, but IPOPT can also stop in ``Restoration_Failed`` or similar on an infeasible
  program — reported as ``error``, never as a point.
- A ball of radius 0 (a pinned point) violates IPOPT's constraint qualification: it converges
  slowly and the result is often ``inaccurate`` (pcbfopt's residual check), not optimal.
- The cone-as-square form with ``c ≠ 0`` is a nonconvex description of a convex set; IPOPT
  handles it but without the guarantees of a conic solver. Prefer ``clarabel``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from contextlib import nullcontext
from types import SimpleNamespace
from typing import Any

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, independent_equalities, qp_form
from ._quiet import capture

NAME = "casadi"
PACKAGE = "casadi"
CONES = False
WARM_START = False
DEFAULTS: dict[str, Any] = {"printLevel": "none", "error_on_fail": False}
STATUS_MAP: dict[str, Status] = {
    "SUCCESSFUL_RETURN": Status.optimal,
    "RET_MAX_NWSR_REACHED": Status.max_iter,
    "RET_INIT_FAILED_INFEASIBILITY": Status.infeasible,
    "RET_HOTSTART_STOPPED_INFEASIBILITY": Status.infeasible,
    "RET_QP_INFEASIBLE": Status.infeasible,
    "RET_QP_UNBOUNDED": Status.error,
    "RET_INIT_FAILED_UNBOUNDEDNESS": Status.error,
    "RET_HOTSTART_STOPPED_UNBOUNDEDNESS": Status.error,
}
CASADI_COMMON = frozenset({"error_on_fail", "print_time", "verbose"})
CAPTURE_OUTPUT: dict[str, bool] | None = {"fds": False, "streams": True}
"""How the qpOASES setup is captured (``_quiet.capture`` keywords); None: never."""


def _capture_for(settings: dict) -> Any:
    """A capture for qpOASES' banner, or None when the user asked for its output."""
    if (CAPTURE_OUTPUT is None or settings.get("verbose")
            or settings.get("printLevel", "none") != "none"):
        return None
    return capture(**CAPTURE_OUTPUT)


IPOPT_OPTIONS = frozenset({
    "tol", "acceptable_tol", "acceptable_iter", "acceptable_constr_viol_tol", "max_iter",
    "max_cpu_time", "print_level", "sb", "mu_strategy", "mu_init", "constr_viol_tol",
    "dual_inf_tol", "compl_inf_tol", "bound_relax_factor", "honor_original_bounds",
    "linear_solver", "hessian_approximation", "nlp_scaling_method", "warm_start_init_point",
    "warm_start_bound_push", "warm_start_mult_bound_push", "fixed_variable_treatment",
    "print_timing_statistics", "check_derivatives_for_naninf", "bound_push", "bound_frac",
})
IPOPT = SimpleNamespace(
    NAME="casadi:ipopt",
    PACKAGE="casadi",
    CONES=True,
    WARM_START=True,
    DEFAULTS={
        "ipopt.tol": 1e-10,
        "ipopt.constr_viol_tol": 1e-10,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
    },
    STATUS_MAP={
        "Solve_Succeeded": Status.optimal,
        "Solved_To_Acceptable_Level": Status.inaccurate,
        "Infeasible_Problem_Detected": Status.infeasible,
        "Maximum_Iterations_Exceeded": Status.max_iter,
        "Maximum_CpuTime_Exceeded": Status.max_iter,
        "Search_Direction_Becomes_Too_Small": Status.inaccurate,
        "Feasible_Point_Found": Status.inaccurate,
    },
)

_QPOASES: frozenset[str] | None = None
_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 32


def setting_names() -> frozenset[str]:
    """qpOASES plugin options (parsed from ``casadi.doc_conic("qpoases")``) and CasADi's."""
    global _QPOASES
    if _QPOASES is None:
        import re

        import casadi

        doc = casadi.doc_conic("qpoases")
        _QPOASES = frozenset(re.findall(r"^\| (\w+)\s+\| OT_", doc, re.M)) | CASADI_COMMON
    return _QPOASES


def validate(backend: str, settings: dict) -> None:
    if backend == "casadi:ipopt":
        accepted = {f"ipopt.{k}" for k in IPOPT_OPTIONS} | CASADI_COMMON | {"x0"}
        check_settings(backend, settings, accepted)
    else:
        check_settings(backend, settings, setting_names())


def _key(settings: dict) -> tuple:
    return tuple(sorted((k, repr(v)) for k, v in settings.items()))


def _cached(key: tuple, make: Any) -> Any:
    fn = _CACHE.get(key)
    if fn is None:
        fn = make()
        _CACHE[key] = fn
        if len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return fn


# ---------------------------------------------------------------------------- qpOASES
_KEYS: dict[int, tuple] = {}


def _settings_key(settings: dict) -> tuple:
    """``_key(settings)``, cached by the identity of the (never mutated) settings dict that
    :class:`~pcbfopt.solvers.Solver` passes at every call (kept alive by the cache)."""
    hit = _KEYS.get(id(settings))
    if hit is not None and hit[0] is settings:
        return hit[1]
    key = ("casadi", _key(settings))
    if len(_KEYS) >= 64:
        _KEYS.clear()
    _KEYS[id(settings)] = (settings, key)
    return key


class _QPSetup:
    """One program's qpOASES call: the conic function, its inputs as column-major numpy
    arrays and, for the default ``error_on_fail = False``, a ``casadi.FunctionBuffer`` bound
    to them (inputs and outputs in numpy memory): evaluating it costs ~10 µs where
    ``fn(**DM args)`` costs ~28 µs (SWIG's dict of DMs in and out). The DM arguments of the
    dict call are made only when it is used (``error_on_fail``, or a concurrent solve of the
    same program: the buffer is one qpOASES memory, taken with a non-blocking lock)."""

    __slots__ = ("fn", "args", "me", "U", "buf", "ev", "arrays", "x", "lam_a", "lam_x",
                 "lock", "_dm", "output")

    def __init__(self, fn: Any, args: dict, me: int, U: np.ndarray, buffered: bool) -> None:
        self.fn, self.args, self.me, self.U = fn, args, me, U
        self.output = ""  # what qpOASES printed while this setup was built (its banner)
        self._dm = None
        self.buf = self.ev = None
        if not buffered:
            return
        import threading

        arrays = []
        buf, ev = fn.buffer()
        for i, name in enumerate(fn.name_in()):
            nnz = fn.nnz_in(i)
            if not nnz:
                continue
            v = args.get(name)
            # dense inputs: CasADi's nonzeros are the column-major entries
            a = (np.zeros(nnz) if v is None
                 else np.array(np.asarray(v, dtype=float).ravel(order="F")))
            if a.shape != (nnz,):
                return  # not the dense layout expected: the dict call only
            arrays.append(a)
            buf.set_arg(i, memoryview(a))
        outs = {}
        for i, name in enumerate(fn.name_out()):
            o = outs[name] = np.zeros(fn.nnz_out(i))
            arrays.append(o)
            if o.size:
                buf.set_res(i, memoryview(o))
        self.arrays = arrays  # the buffer points into these: keep them alive
        self.x, self.lam_a, self.lam_x = outs["x"], outs["lam_a"], outs["lam_x"]
        self.lock = threading.Lock()
        self.buf, self.ev = buf, ev

    def dm_args(self) -> dict:
        if self._dm is None:
            import casadi

            self._dm = {k: casadi.DM(v) for k, v in self.args.items()}
        return self._dm


def _qp_setup(program: Program, settings: dict) -> _QPSetup | None:
    """The :class:`_QPSetup` of ``program``, cached on the program per settings (numpy → DM
    or buffer binding once, not per call). None: inconsistent equalities."""
    import casadi

    key = _settings_key(settings)
    hit = program._cache.get(key, False)
    if hit is not False:
        return hit
    f = qp_form(program)
    eq = independent_equalities(f.A, f.b)
    if eq is None:
        program._cache[key] = None
        return None
    Ae, be, U = eq
    nv, me, mi = program.nv, Ae.shape[0], program.n_in
    opts = dict(settings)
    if "hessian_type" not in opts and np.linalg.eigvalsh(f.P)[0] <= 1e-12 * (
            1.0 + np.abs(f.P).max()):
        opts["hessian_type"] = "semidef"
    M = np.vstack((Ae, f.G))

    def make() -> Any:
        Hs = casadi.Sparsity.dense(nv, nv)
        As = casadi.Sparsity.dense(me + mi, nv)
        return casadi.conic("S", "qpoases", {"h": Hs, "a": As}, opts)

    args = {
        "h": f.P, "g": f.q, "a": M,
        "lba": np.concatenate((be, np.full(mi, -np.inf))),
        "uba": np.concatenate((be, f.h)),
        "lbx": f.lb, "ubx": f.ub,
    }
    out = _capture_for(opts)
    with out or _NO_CAPTURE:  # the banner of a new qpOASES memory (conic and buffer)
        fn = _cached(("qpoases", nv, me, mi, _key(opts)), make)
        hit = _QPSetup(fn, args, me, U, buffered=not opts.get("error_on_fail", True))
    if out is not None:
        hit.output = out.text
    program._cache[key] = hit
    return hit


_SUCCESS_TEXT: list[str] = []
"""qpOASES' text for SUCCESSFUL_RETURN, as its stats() gave it on the first successful solve."""


def _status(stats: dict) -> tuple[Status, str]:
    text = str(stats.get("return_status", "unknown"))
    if stats.get("success", False):
        return Status.optimal, text
    status = STATUS_MAP.get(text, Status.error)
    if status is Status.optimal:
        status = Status.error
    if "infeasib" in text.lower():
        status = Status.infeasible
    return status, text


def _duals(setup: _QPSetup, la: np.ndarray, lx: np.ndarray) -> dict:
    """pcbfopt's duals from qpOASES' signed multipliers (new arrays)."""
    me = setup.me
    return {"eq": setup.U @ la[:me] if me else _EMPTY, "ineq": np.maximum(la[me:], 0.0),
            "lb": np.maximum(-lx, 0.0), "ub": np.maximum(lx, 0.0), "soc": []}


def solve(program: Program, settings: dict) -> Solution:
    """Solve a cone-free program with qpOASES through ``casadi.conic``."""
    t0 = time.perf_counter()
    key = _KEYS.get(id(settings))  # _qp_setup's cache entry, looked up inline
    setup = program._cache.get(key[1], False) if key is not None and key[0] is settings else False
    said = ""  # what qpOASES printed in this call (the banner of a setup built here)
    if setup is False:
        setup = _qp_setup(program, settings)
        if setup is not None:
            said = setup.output
    if setup is None:
        return Solution.failed(NAME, "inconsistent equalities A x = b (detected by pcbfopt)",
                               status=Status.infeasible)
    lock = setup.lock if setup.ev is not None else None
    if lock is not None and lock.acquire(blocking=False):
        try:
            t1 = time.perf_counter()
            setup.ev()
            t2 = time.perf_counter()
            # ret() is CasADi's unified return code: 0 exactly when qpOASES returned
            # SUCCESSFUL_RETURN (stats()["success"]); stats() (a 13-entry dict, ~4 µs) is
            # read only for other codes and for the success text, kept from the first success
            if setup.buf.ret() == 0 and _SUCCESS_TEXT:
                status, text = Status.optimal, _SUCCESS_TEXT[0]
            else:
                stats = setup.buf.stats()
                if stats.get("success", False):
                    status, text = Status.optimal, str(stats.get("return_status", "unknown"))
                    if not _SUCCESS_TEXT:
                        _SUCCESS_TEXT.append(text)
                else:
                    status, text = _status(stats)
            # the buffer's outputs are overwritten by the next call: x copied, the duals
            # made new by _duals, while the lock is held
            x = y = None
            if status is not Status.infeasible and status is not Status.error:
                x = setup.x.copy()
                x.setflags(write=False)
                # duals and pcbfopt's residual/KKT checks in one numba call where it applies
                # (the buffer's own float arrays of the program's sizes: checked)
                y = (program._signed_duals(x, setup.lam_a, setup.lam_x, checked=True)
                     if not setup.me else None) or _duals(setup, setup.lam_a, setup.lam_x)
        finally:
            lock.release()
    else:
        fn = setup.fn
        args = setup.dm_args()
        quiet = _capture_for(settings)
        t1 = time.perf_counter()
        with quiet or _NO_CAPTURE:  # a concurrent call may create a memory: its banner
            out = fn(**args)
        t2 = time.perf_counter()
        if quiet is not None:
            said += quiet.text
        status, text = _status(fn.stats())
        x = y = None
        if status is not Status.infeasible and status is not Status.error:
            # DM.nonzeros() (a list) is 5x faster than DM.full() for these dense vectors
            x = np.array(out["x"].nonzeros())
            y = _duals(setup, np.array(out["lam_a"].nonzeros()),
                       np.array(out["lam_x"].nonzeros()))
    sol = Solution.from_backend(
        program, NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1,
    )
    if said:  # kept, not printed
        sol.info["solver_output"] = said
    return sol


_EMPTY = np.zeros(0)
_NO_CAPTURE = nullcontext()
_EMPTY.setflags(write=False)


# ---------------------------------------------------------------------------- IPOPT
def _nlp(nv: int, me: int, mi: int, dims: tuple, cs: tuple, opts: dict) -> Any:
    import casadi

    x = casadi.SX.sym("x", nv)
    parts = []
    Pm = casadi.SX.sym("P", nv, nv)
    q = casadi.SX.sym("q", nv)
    A = casadi.SX.sym("A", me, nv)
    b = casadi.SX.sym("b", me)
    G = casadi.SX.sym("G", mi, nv)
    h = casadi.SX.sym("h", mi)
    parts += [casadi.vec(Pm), q, casadi.vec(A), b, casadi.vec(G), h]
    g = [A @ x - b, G @ x - h]
    for k, has_c in zip(dims, cs, strict=True):
        F = casadi.SX.sym("F", k, nv)
        gg = casadi.SX.sym("g", k)
        c = casadi.SX.sym("c", nv)
        d = casadi.SX.sym("d", 1)
        parts += [casadi.vec(F), gg, c, d]
        v = F @ x + gg
        t = casadi.dot(c, x) + d
        g.append(casadi.dot(v, v) - t * t)
        if has_c:
            g.append(-t)
    p = casadi.vertcat(*parts)
    obj = 0.5 * casadi.dot(x, Pm @ x) + casadi.dot(q, x)
    nlp = {"x": x, "p": p, "f": obj, "g": casadi.vertcat(*g)}
    return casadi.nlpsol("S", "ipopt", nlp, opts)


def solve_ipopt(program: Program, settings: dict) -> Solution:
    """Solve ``program`` (exact cones as smooth constraints) with IPOPT through nlpsol."""

    t0 = time.perf_counter()
    for i, cone in enumerate(program.cones):
        if cone.is_ball and cone.d < 0:
            return Solution.failed(
                IPOPT.NAME, f"cones[{i}] is a ball of negative radius {cone.d:.6g} "
                "(detected by pcbfopt)", status=Status.infeasible)
    eq = independent_equalities(program.A, program.b)
    if eq is None:
        return Solution.failed(IPOPT.NAME, "inconsistent equalities A x = b (detected by "
                               "pcbfopt)", status=Status.infeasible)
    Ae, be, U = eq
    opts = dict(settings)
    x0 = opts.pop("x0", None)
    nv, me, mi = program.nv, Ae.shape[0], program.n_in
    dims = tuple(c.k for c in program.cones)
    cs = tuple(not c.is_ball for c in program.cones)
    fn = _cached(("ipopt", nv, me, mi, dims, cs, _key(opts)),
                 lambda: _nlp(nv, me, mi, dims, cs, opts))
    pv = [program.P.ravel(order="F"), program.q, Ae.ravel(order="F"), be,
          program.G.ravel(order="F"), program.h]
    ubg = [np.zeros(me), np.zeros(mi)]
    lbg = [np.zeros(me), np.full(mi, -np.inf)]
    for cone, has_c in zip(program.cones, cs, strict=True):
        pv += [cone.F.ravel(order="F"), cone.g, cone.c, [cone.d]]
        ubg.append([0.0])
        lbg.append([-np.inf])
        if has_c:
            ubg.append([0.0])
            lbg.append([-np.inf])
    if x0 is None:
        x0 = np.clip(np.zeros(nv), program.lb, program.ub)
    args = {"p": np.concatenate(pv), "lbg": np.concatenate(lbg), "ubg": np.concatenate(ubg),
            "lbx": program.lb, "ubx": program.ub, "x0": np.asarray(x0, dtype=float)}
    t1 = time.perf_counter()
    out = fn(**args)
    t2 = time.perf_counter()
    stats = fn.stats()
    text = str(stats.get("return_status", "unknown"))
    status = IPOPT.STATUS_MAP.get(text, Status.error)
    x = np.array(out["x"]).reshape(-1) if status not in (Status.infeasible,
                                                         Status.error) else None
    y = None
    if x is not None:
        lg = np.array(out["lam_g"]).reshape(-1)
        lx = np.array(out["lam_x"]).reshape(-1)
        i = me + mi
        soc = []
        for cone, has_c in zip(program.cones, cs, strict=True):
            v = cone.F @ x + cone.g
            t = float(cone.c @ x + cone.d)
            lam = max(float(lg[i]), 0.0)
            i += 1
            extra = 0.0
            if has_c:
                extra = max(float(lg[i]), 0.0)
                i += 1
            soc.append(np.concatenate(([2.0 * lam * t + extra], -2.0 * lam * v)))
        y = {"eq": U @ lg[:me], "ineq": np.maximum(lg[me:me + mi], 0.0),
             "lb": np.maximum(-lx, 0.0), "ub": np.maximum(lx, 0.0), "soc": soc}
    return Solution.from_backend(
        program, IPOPT.NAME, status, x, backend_status=text, y=y, build_time_s=t1 - t0,
        solve_time_s=t2 - t1, info={"iterations": int(stats.get("iter_count", -1))},
    )
