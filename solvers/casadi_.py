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
hot call; the banner is kept in the ``Solution.solver_output`` of the solve that built
the setup. A ``printLevel`` other than ``"none"`` or ``verbose = True`` turns the capture off
(the user asked for the log).
``casadi:ipopt`` is silenced by its settings alone (``ipopt.print_level = 0``, ``ipopt.sb =
"yes"``, ``print_time = False``): no capture.

qpOASES state (``casadi``): a CasADi qpOASES memory calls ``init`` on its first solve and
``hotstart`` on every later one — CasADi marks it "called once" whatever the outcome — and a
memory released by a dropped ``Function.buffer()`` (the previous step's program) is handed to the
next buffer or dict call of the same Function. That reuse is the backend's warm start: a step
starts from the previous step's active set. After a solve that qpOASES did not end with
``SUCCESSFUL_RETURN`` (infeasible, ``max_iter``, an error status, an exception), the memory holds
no solved QP and every later hot start from it returns "Unable to perform homotopy as previous
QP is not solved"; so the backend then forgets that structure's Function (``_CACHE``) and the
failed program's buffer (:func:`_forget`): the next solve of the shape builds a new Function
(~50 µs) and starts cold on a new memory, and consecutive successful steps keep hot-starting.
A freed qpOASES instance (a forgotten Function, once the last program using it is dropped)
turns qpOASES' global error messages back on ("ERROR: Premature homotopy termination …" on
``sys.stdout`` inside a hot start); the next solve hides them again (:func:`_rehide`).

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
import weakref
from collections import OrderedDict
from collections.abc import Callable
from contextlib import nullcontext
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pcbfopt.program.cone import Program
from pcbfopt.program.solution import Solution, Status

from ._common import check_settings, independent_equalities, qp_form
from ._quiet import capture

if TYPE_CHECKING:
    import threading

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
                 "lock", "_dm", "output", "ckey", "make", "quiet")

    fn: Any  # a casadi.Function (casadi has no type information)
    args: dict
    me: int
    U: np.ndarray
    buf: Any  # its casadi.FunctionBuffer; None: the dict call only
    ev: Callable[[], object] | None  # the buffer's evaluation, or _rebind (see _forget)
    arrays: list[np.ndarray]
    x: np.ndarray
    lam_a: np.ndarray
    lam_x: np.ndarray
    lock: threading.Lock
    _dm: dict | None
    output: str
    ckey: tuple
    make: Any
    quiet: bool

    def __init__(self, fn: Any, args: dict, me: int, U: np.ndarray, buffered: bool,
                 ckey: tuple = (), make: Any = None, quiet: bool = False) -> None:
        self.fn, self.args, self.me, self.U = fn, args, me, U
        # fn's _CACHE key and maker: the dict call and a rebind (_rebind) take the
        # structure's current Function (fn is forgotten after a failed solve: _forget)
        self.ckey, self.make = ckey, make
        self.quiet = quiet  # capture qpOASES' banner when a rebind makes a memory
        self.output = ""  # what qpOASES printed while this setup was built (its banner)
        self._dm = None
        self.buf = self.ev = None
        if buffered:
            import threading

            self.lock = threading.Lock()
            self._bind(fn)

    def _bind(self, fn: Any) -> None:
        """A buffer of ``fn`` (a memory from its pool) bound to new numpy arrays: the
        program's data, and the outputs. Leaves ``buf`` None when the layout is not dense."""
        arrays = []
        buf, ev = fn.buffer()
        for i, name in enumerate(fn.name_in()):
            nnz = fn.nnz_in(i)
            if not nnz:
                continue
            v = self.args.get(name)
            # dense inputs: CasADi's nonzeros are the column-major entries
            a = (np.zeros(nnz) if v is None
                 else np.array(np.asarray(v, dtype=float).ravel(order="F")))
            if a.shape != (nnz,):
                return  # not the dense layout expected: the dict call only
            arrays.append(a)
            # a.data is memoryview(a) (numpy's stubs give ndarray the buffer protocol on 3.12+)
            buf.set_arg(i, a.data)
        outs = {}
        for i, name in enumerate(fn.name_out()):
            o = outs[name] = np.zeros(fn.nnz_out(i))
            arrays.append(o)
            if o.size:
                buf.set_res(i, o.data)
        self.fn, self.buf, self.ev = fn, buf, ev  # the previous buffer (if any) is dropped
        self.arrays = arrays  # the buffer points into these: keep them alive
        self.x, self.lam_a, self.lam_x = outs["x"], outs["lam_a"], outs["lam_x"]

    def _rebind(self) -> None:
        """``ev`` of a setup whose memory ended a solve unsuccessfully (set by
        :func:`_forget`): a new buffer on the structure's current Function — a memory that
        holds a solved QP or none (cold start) — then the evaluation. Runs under ``lock``."""
        quiet = capture(**CAPTURE_OUTPUT) if self.quiet and CAPTURE_OUTPUT else None
        with quiet or _NO_CAPTURE:  # the banner of a new memory: dropped
            self._bind(_cached(self.ckey, self.make))
        if self.ev is None:  # not so: ev is this method (set by _forget) or the new buffer's
            raise RuntimeError("a qpOASES setup without an evaluation")
        self.ev()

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
    hit = program.backend_cache.get(key, False)
    if hit is not False:
        return hit
    f = qp_form(program)
    eq = independent_equalities(f.A, f.b)
    if eq is None:
        program.backend_cache[key] = None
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
        fn = casadi.conic("S", "qpoases", {"h": Hs, "a": As}, opts)
        # its qpOASES instances, when freed, make qpOASES' error messages visible again
        weakref.finalize(fn, _HIDE.__setitem__, 0, False)
        return fn

    args = {
        "h": f.P, "g": f.q, "a": M,
        "lba": np.concatenate((be, np.full(mi, -np.inf))),
        "uba": np.concatenate((be, f.h)),
        "lbx": f.lb, "ubx": f.ub,
    }
    out = _capture_for(opts)
    ckey = ("qpoases", nv, me, mi, _key(opts))
    with out or _NO_CAPTURE:  # the banner of a new qpOASES memory (conic and buffer)
        fn = _cached(ckey, make)
        hit = _QPSetup(fn, args, me, U, buffered=not opts.get("error_on_fail", True),
                       ckey=ckey, make=make, quiet=out is not None)
    if out is not None:
        hit.output = out.text
    program.backend_cache[key] = hit
    return hit


def _forget(setup: _QPSetup, fn: Any, rebind: bool) -> None:
    """After a qpOASES call on ``fn`` that did not return ``SUCCESSFUL_RETURN``: the memory it
    used holds no solved QP (every later hot start from it fails), so ``fn`` leaves
    ``_CACHE`` — its memories are never checked out again: new setups and dict calls take a new
    Function, whose first solve is cold. ``rebind`` (the failed call was ``setup``'s buffer):
    the setup stays, its next buffered solve first binds a new buffer (:meth:`_QPSetup._rebind`;
    the failed memory goes back to ``fn``'s pool, unused)."""
    if _CACHE.get(setup.ckey) is fn:
        del _CACHE[setup.ckey]
    if rebind:
        setup.ev = setup._rebind


_HIDE: list = [True, None]
"""[qpOASES' error messages hidden?, the Function whose qpOASES instance hid them]."""


def _rehide(quiet: Any) -> None:
    """Hide qpOASES' error messages again (they print to ``sys.stdout`` inside a solve,
    e.g. "ERROR: Premature homotopy termination because QP is infeasible").

    qpOASES keeps their visibility in one global message handler: a new instance with print
    level none hides them (``setPrintLevel``), and *every* instance's destructor resets the
    handler to visible (``~QProblemB``: ``getGlobalMessageHandler()->reset()``). A forgotten
    Function (:func:`_forget`, or an LRU eviction) dies when the last program using it does,
    and its finalizer clears ``_HIDE[0]``; the next solve calls this: a new one-variable qpOASES
    instance (~40 µs, its banner captured by ``quiet`` and dropped), the previous one freed
    first."""
    import casadi

    _HIDE[1] = None  # its destructor shows the messages; the new instance hides them
    with quiet:
        fn = casadi.conic("hide", "qpoases", {"h": casadi.Sparsity.dense(1, 1)},
                          {"printLevel": "none"})
        fn.checkout()  # a memory: its qpOASES instance, created with print level none
    _HIDE[1] = fn
    _HIDE[0] = True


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
    hit = (program.backend_cache.get(key[1], False) if key is not None and key[0] is settings
           else False)
    said = ""  # what qpOASES printed in this call (the banner of a setup built here)
    if hit is False:
        setup = _qp_setup(program, settings)
        if setup is not None:
            said = setup.output
    else:  # _qp_setup's entry
        setup = cast("_QPSetup | None", hit)
    if setup is None:
        return Solution.failed(NAME, "inconsistent equalities A x = b (detected by pcbfopt)",
                               status=Status.infeasible)
    if not _HIDE[0]:  # a qpOASES instance was freed: its error messages would print
        quiet = _capture_for(settings)
        if quiet is not None:  # (unless the user asked for qpOASES' output)
            _rehide(quiet)
    lock = setup.lock if setup.ev is not None else None
    if lock is not None and lock.acquire(blocking=False):
        try:
            t1 = time.perf_counter()
            ev = setup.ev  # read under the lock: a failed solve may have set it to _rebind
            if ev is None:  # not so: the lock is a buffered setup's, whose ev stays set
                raise RuntimeError("a buffered qpOASES setup without an evaluation")
            ev()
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
                    _forget(setup, setup.fn, True)  # its memory: no solved QP to hot-start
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
        except BaseException:
            _forget(setup, setup.fn, True)
            raise
        finally:
            lock.release()
    else:
        args = setup.dm_args()
        quiet = _capture_for(settings)
        with quiet or _NO_CAPTURE:  # a new Function or memory (concurrent call): its banner
            # the structure's current Function: setup.fn may have been forgotten after a
            # failure (its pool may hand out the failed memory)
            fn = _cached(setup.ckey, setup.make) if setup.make is not None else setup.fn
            t1 = time.perf_counter()
            try:
                out = fn(**args)
            except BaseException:  # error_on_fail = True: a failed solve raises
                _forget(setup, fn, False)
                raise
            t2 = time.perf_counter()
        if quiet is not None:
            said += quiet.text
        stats = fn.stats()
        status, text = _status(stats)
        if not stats.get("success", False):
            _forget(setup, fn, False)  # a memory of fn's pool, not the setup's buffer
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
        sol.solver_output = said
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
    pv: list[np.ndarray | list[float]] = [program.P.ravel(order="F"), program.q,
                                          Ae.ravel(order="F"), be, program.G.ravel(order="F"),
                                          program.h]
    ubg: list[np.ndarray | list[float]] = [np.zeros(me), np.zeros(mi)]
    lbg: list[np.ndarray | list[float]] = [np.zeros(me), np.full(mi, -np.inf)]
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
        solve_time_s=t2 - t1, iterations=int(stats.get("iter_count", -1)),
    )
