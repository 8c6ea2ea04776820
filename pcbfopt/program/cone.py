"""The one convex program type of pcbfopt, in cone form (method.md §5.4).

.. math::

    \\min_x\\ ½ xᵀ P x + qᵀ x \\quad\\text{s.t.}\\quad A x = b,\\ G x ≤ h,\\ lb ≤ x ≤ ub,\\
    ‖F_i x + g_i‖₂ ≤ c_iᵀ x + d_i \\ (i = 1..K).

Every backend reads this one type: cone-capable backends take the cones as they are, QP-only
backends take :meth:`Program.to_polytope` (each ball replaced by its inscribed polytope, see
:mod:`pcbfopt.program.polytope`), done once by the registry. Shapes and finiteness are checked at
construction; a bad program raises :class:`~pcbfopt.errors.ProgramError` naming the array, its
shape and what is expected. ``±inf`` is allowed in ``lb``/``ub`` only.

A ``Program`` is treated as immutable: its arrays are read-only, and derived data (the
polytope version, the matrices of the checks, each backend's matrices) is cached on the instance
in typed slots, so re-solving the same program costs only the solver call.
"""

from __future__ import annotations

import math
import os
from collections.abc import Hashable, Sequence
from dataclasses import KW_ONLY, dataclass, field
from typing import Any

import numpy as np

from pcbfopt.errors import ProgramError
from pcbfopt.params import npz_problem
from pcbfopt.program.checks import (
    _F64,
    _figures_np,
    _float_parts,
    _kernels,
    _pieces,
    _span_array,
    _stack,
)
from pcbfopt.program.polytope import unit_ball_polytope

__all__ = ["SOC", "Program"]

_EMPTY = np.zeros(0)
_MAXAT = np.maximum.reduceat
# the ufuncs' reduce methods: ~0.5 µs a call against ~2 µs for np.max/np.min on the checks'
# few-element arrays, which run on every solve (a DAQP step solve is ~5 µs)
_MINRED = np.minimum.reduce
_MAXRED = np.maximum.reduce
def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _array(name: str, value: Any, ndim: int) -> np.ndarray:
    if hasattr(value, "toarray"):  # scipy.sparse
        value = value.toarray()
    try:
        a = np.array(value, dtype=float, ndmin=ndim)
    except (TypeError, ValueError) as exc:
        raise ProgramError(f"{name}: cannot be read as a float array ({exc})") from None
    if a.ndim != ndim:
        raise ProgramError(f"{name} has shape {a.shape}: expected a {ndim}-D array")
    return a


def _finite(name: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ProgramError(
            f"{name} has a non-finite entry {a[bad]!r} at index {bad}: only lb/ub may hold ±inf"
        )


_HALFSPACE_CACHE: dict[tuple, tuple] = {}


def _cone_halfspaces(cones: tuple, facets: int) -> np.ndarray:
    """The stacked ``A_i F_i`` of the inscribed polytopes of ``cones`` (all balls), read-only.

    Checks that every cone is a ball of dimension 1..3. Cached by the identity of the ``F``
    arrays (kept alive by the cache, so an id is never reused while cached): a builder that
    passes the same read-only ``F`` at every step pays for the products once.
    """
    for i, cone in enumerate(cones):
        if not cone.is_ball:
            raise ProgramError(
                f"cones[{i}] has c ≠ 0: only balls (c = 0) have an inscribed polytope; use a "
                "cone-capable backend"
            )
        if cone.k not in (1, 2, 3):
            raise ProgramError(
                f"cones[{i}] has dimension {cone.k}: an inscribed polytope needs 1..3"
            )
    key = (facets, *(id(c.F) for c in cones))
    hit = _HALFSPACE_CACHE.get(key)
    if hit is not None and all(f is c.F for f, c in zip(hit[0], cones, strict=True)):
        return hit[1]
    G = _ro(np.vstack([unit_ball_polytope(c.k, facets)[0] @ c.F for c in cones]))
    if not all(c.F.flags.writeable is False for c in cones):
        return G  # a writable F may change: do not cache
    if len(_HALFSPACE_CACHE) >= 256:
        _HALFSPACE_CACHE.clear()
    _HALFSPACE_CACHE[key] = (tuple(c.F for c in cones), G)
    return G


_STRUCTURE_CACHE: dict[tuple, tuple] = {}


def _structure(p: Program, lfin: np.ndarray, ufin: np.ndarray) -> tuple:
    """``(E, K, spans, Z, max|P|)`` of :meth:`Program._vform`, shared by structure.

    Keyed by the identity of the read-only arrays ``P``, ``A``, ``G`` and the cones' ``F``/``c``
    (kept alive by the cache and compared with ``is``, so a hit is the very same data) and by
    the finite-bound pattern: a step-program builder that reuses its structural arrays pays for
    the stacking once, not at every step. Arrays that are writable are not cached.
    """
    arrays = [p.P, p.A, p.G]
    for c in p.cones:
        arrays += (c.F, c.c)
    cacheable = True
    for a in arrays:
        if a.flags.writeable:
            cacheable = False
            break
    if cacheable:  # (plain loops: this runs for every fresh program of a step builder)
        key = (*map(id, arrays), lfin.tobytes(), ufin.tobytes())
        hit = _STRUCTURE_CACHE.get(key)
        if hit is not None and len(hit[0]) == len(arrays):
            for a, b in zip(hit[0], arrays):  # noqa: B905 - lengths checked
                if a is not b:
                    break
            else:
                return hit[1]
    nv = p.nv
    eye = np.eye(nv)
    E = np.vstack((p.G, eye * ufin[:, None], -eye * lfin[:, None]))
    if p.cones:
        K = np.vstack([np.vstack((c.c[None, :], c.F)) for c in p.cones])
    else:
        K = np.zeros((0, nv))
    spans, o = [], 0
    for c in p.cones:
        spans.append((o, o + 1, o + 1 + c.k))
        o += 1 + c.k
    Z = np.hstack((p.P, p.A.T, p.G.T, eye, -eye, -K.T))
    out = (E, K, tuple(spans), Z, float(np.abs(p.P).max()))
    if cacheable:
        if len(_STRUCTURE_CACHE) >= 256:
            _STRUCTURE_CACHE.clear()
        _STRUCTURE_CACHE[key] = (tuple(arrays), out)
    return out


@dataclass(eq=False)
class SOC:
    """A second-order cone constraint ``‖F x + g‖₂ ≤ cᵀ x + d``.

    ``F`` has shape ``(k, nv)``, ``g`` ``(k,)``, ``c`` ``(nv,)``, ``d`` a float. A ball
    ``‖S x − center‖ ≤ radius`` is ``SOC.ball(S, center, radius)`` (``c = 0``, ``d = radius``).

    Not frozen, so that :meth:`__post_init__` stores the validated read-only arrays and the
    builders' :meth:`_trusted` makes a cone without the checks (the step program makes several
    at every step) by plain assignment. Treat a cone as immutable: its arrays are read-only.
    """

    F: np.ndarray
    g: np.ndarray
    c: np.ndarray
    d: float

    def __post_init__(self) -> None:
        F = _array("SOC.F", self.F, 2)
        k, nv = F.shape
        g = _array("SOC.g", self.g, 1)
        if g.shape != (k,):
            raise ProgramError(f"SOC.g has shape {g.shape}: expected ({k},) to match F {F.shape}")
        c = _array("SOC.c", self.c, 1) if self.c is not None else np.zeros(nv)
        if c.shape != (nv,):
            raise ProgramError(f"SOC.c has shape {c.shape}: expected ({nv},) to match F {F.shape}")
        try:
            d = float(self.d)
        except (TypeError, ValueError):
            raise ProgramError(f"SOC.d = {self.d!r}: expected a float") from None
        for name, a in (("SOC.F", F), ("SOC.g", g), ("SOC.c", c), ("SOC.d", np.array([d]))):
            _finite(name, a)
        self.F = _ro(F)
        self.g = _ro(g)
        self.c = _ro(c)
        self.d = d

    @property
    def k(self) -> int:
        """Dimension of the cone's vector part (the ball's dimension)."""
        return self.F.shape[0]

    @property
    def is_ball(self) -> bool:
        """True when ``c == 0``: the cone is the ball ``‖F x + g‖ ≤ d``."""
        return not self.c.any()

    @classmethod
    def ball(cls, S: Any, center: Any, radius: float) -> SOC:
        """The ball ``‖S x − center‖₂ ≤ radius`` (``S`` of shape ``(k, nv)``).

        A negative radius is allowed: it is an infeasible constraint, not malformed data.
        """
        S = _array("ball S", S, 2)
        center = _array("ball center", center, 1)
        if center.shape != (S.shape[0],):
            raise ProgramError(
                f"ball center has shape {center.shape}: expected ({S.shape[0]},) to match S "
                f"{S.shape}"
            )
        try:
            d = float(radius)
        except (TypeError, ValueError):
            raise ProgramError(f"ball radius = {radius!r}: expected a float") from None
        _finite("ball S", S)
        _finite("ball center", center)
        if not np.isfinite(d):
            raise ProgramError(f"SOC.d (ball radius) = {d!r}: expected a finite float")
        # validated here: build without re-checking (the hot path of step programs)
        return cls._trusted(_ro(S), _ro(-center), _ro(np.zeros(S.shape[1])), d)

    @classmethod
    def _trusted(cls, F: np.ndarray, g: np.ndarray, c: np.ndarray, d: float) -> SOC:
        """An SOC from arrays already known to be valid (float, shapes, finite; no copy).

        For pcbfopt's own builders only: nothing is checked. The arrays should be read-only.
        """
        cone = object.__new__(cls)
        cone.F = F
        cone.g = g
        cone.c = c
        cone.d = d
        return cone

    def violation(self, x: np.ndarray) -> float:
        """``max(‖F x + g‖ − cᵀ x − d, 0)``."""
        return max(float(np.linalg.norm(self.F @ x + self.g) - self.c @ x - self.d), 0.0)


@dataclass(eq=False)
class Program:
    """A convex program ``min ½xᵀPx + qᵀx`` s.t. ``Ax = b``, ``Gx ≤ h``, ``lb ≤ x ≤ ub``, cones.

    Parameters
    ----------
    P : (nv, nv) symmetric positive semidefinite (dense; sparse input is densified).
    q : (nv,).
    A, b, G, h, lb, ub, cones, names : keyword-only (positionally, qpsolvers' order
        ``(P, q, G, h, A, b)`` would be misread; :meth:`from_qp` takes that order).
    A, b : (m_eq, nv), (m_eq,) or None.
    G, h : (m_in, nv), (m_in,) or None.
    lb, ub : (nv,) or None; entries may be ``-inf`` / ``+inf``. ``lb > ub`` is allowed and
        makes the program infeasible.
    cones : sequence of :class:`SOC`.
    names : optional tuple of ``nv`` distinct variable names. Variables named ``u…`` form
        :attr:`u_index` (all variables when unnamed); the variable ``"mu"`` is :attr:`mu_index`.

    Attributes
    ----------
    polytope_facets : int or None
        Set on a program made by :meth:`to_polytope`: the number of halfspaces that replaced
        its balls.

    Not frozen, so that :meth:`__post_init__` stores the validated read-only arrays, the builders'
    :meth:`_trusted` makes a program without the checks (one a control step) by plain assignment,
    and derived data is kept in the typed slots below. Treat a program as immutable: its arrays are
    read-only and the slots only cache what the arrays determine. The slots are plain attributes
    with a class default rather than ``functools.cached_property``: its first access costs about
    2 µs (it takes a lock), and a step program is new at every step, on a solve of about 5 µs.
    """

    P: np.ndarray
    q: np.ndarray
    # everything after P and q by keyword: qpsolvers' order is (P, q, G, h, A, b), ours
    # (A, b, G, h); a positional G must be an error, never an equality constraint
    _: KW_ONLY
    # None is accepted and replaced in __post_init__ (no rows: (0, nv) and (0,); no bounds:
    # ∓inf): once built, a Program always has every array
    A: np.ndarray = None  # type: ignore[assignment]
    b: np.ndarray = None  # type: ignore[assignment]
    G: np.ndarray = None  # type: ignore[assignment]
    h: np.ndarray = None  # type: ignore[assignment]
    lb: np.ndarray = None  # type: ignore[assignment]
    ub: np.ndarray = None  # type: ignore[assignment]
    cones: tuple[SOC, ...] = ()
    names: tuple[str, ...] | None = None
    polytope_facets: int | None = None
    # ---- derived data (what the arrays determine), computed on first use
    _u_index: np.ndarray | None = field(default=None, init=False, repr=False)
    #: how a Solution takes u from x: a slice when the u variables come first, else indices
    _u_take: slice | np.ndarray | None = field(default=None, init=False, repr=False)
    #: the index of "mu": -1 until known, then an index or None
    _mu_index: int | None = field(default=-1, init=False, repr=False)
    _trivially_infeasible: bool | None = field(default=None, init=False, repr=False)
    _rhs_scale: float | None = field(default=None, init=False, repr=False)
    #: the matrices of the residual and KKT checks (:meth:`_vform`)
    _form: tuple | None = field(default=None, init=False, repr=False)
    #: the arguments of the compiled checks (:meth:`_kernel_args`)
    _kargs: tuple | None = field(default=None, init=False, repr=False)
    #: the stacked matrices of the Farkas check (:func:`pcbfopt.program.farkas._stack`)
    _farkas_stack: tuple | None = field(default=None, init=False, repr=False)
    #: :meth:`to_polytope` by number of facets
    _polytopes: dict[int, Program] | None = field(default=None, init=False, repr=False)
    #: each backend's own build of this program (its matrices, its solver object), keyed by
    #: the backend; read and written by the backend modules only
    _backend_cache: dict[Hashable, Any] | None = field(default=None, init=False, repr=False)
    # ---- what the last checks of this program found (for the Solution that follows)
    #: ``(x, residual, slacks, cone values)`` of the last primal check of a Solution's x
    _last_check: tuple | None = field(default=None, init=False, repr=False)
    #: ``(x, y, residual, scaled KKT residual)`` computed in a backend's kernel
    _last_kkt: tuple | None = field(default=None, init=False, repr=False)
    #: ``(backend name, multipliers)``: a backend's own infeasibility certificate, for
    #: :func:`pcbfopt.solvers.decide_infeasible`
    _farkas_candidate: tuple | None = field(default=None, init=False, repr=False)

    # ------------------------------------------------------------------ construction
    def __post_init__(self) -> None:
        P = _array("P", self.P, 2)
        if P.shape[0] != P.shape[1] or P.shape[0] == 0:
            raise ProgramError(f"P has shape {P.shape}: expected a square (nv, nv) with nv ≥ 1")
        nv = P.shape[0]
        q = _array("q", self.q, 1)
        if q.shape != (nv,):
            raise ProgramError(f"q has shape {q.shape}: expected ({nv},) to match P {P.shape}")
        _finite("P", P)
        _finite("q", q)
        scale = 1.0 + float(np.abs(P).max())
        asym = float(np.abs(P - P.T).max())
        if asym > 1e-9 * scale:
            raise ProgramError(f"P is not symmetric: max |P − Pᵀ| = {asym:.3g}")
        P = 0.5 * (P + P.T)
        diag = P.diagonal()
        if nv == 1 or not (P - np.diag(diag)).any():  # diagonal: the common case, no eig
            lam = float(diag.min())
        else:
            lam = float(np.linalg.eigvalsh(P)[0])
        if lam < -1e-9 * scale:
            raise ProgramError(
                f"P is not positive semidefinite: smallest eigenvalue {lam:.3g} < 0"
            )
        A, b = self._pair("A", "b", self.A, self.b, nv)
        G, h = self._pair("G", "h", self.G, self.h, nv)
        lb = self._bound("lb", self.lb, nv, -np.inf)
        ub = self._bound("ub", self.ub, nv, np.inf)
        cones = tuple(self.cones)
        for i, cone in enumerate(cones):
            if not isinstance(cone, SOC):
                raise ProgramError(f"cones[{i}] is a {type(cone).__name__}: expected an SOC")
            if cone.F.shape[1] != nv:
                raise ProgramError(
                    f"cones[{i}].F has shape {cone.F.shape}: expected (k, {nv}) for nv = {nv}"
                )
        names = self.names
        if names is not None:
            names = tuple(names)
            if len(names) != nv or not all(isinstance(s, str) and s for s in names):
                raise ProgramError(
                    f"names = {names!r}: expected {nv} non-empty strings, one per variable"
                )
            if len(set(names)) != nv:
                raise ProgramError(f"names = {names!r}: names must be distinct")
        self.P, self.q, self.A, self.b, self.G, self.h = _ro(P), _ro(q), A, b, G, h
        self.lb, self.ub, self.cones, self.names = lb, ub, cones, names

    @staticmethod
    def _pair(mname: str, vname: str, M: Any, v: Any, nv: int) -> tuple[np.ndarray, np.ndarray]:
        if M is None and v is None:
            return _ro(np.zeros((0, nv))), _ro(np.zeros(0))
        if M is None or v is None:
            missing = mname if M is None else vname
            raise ProgramError(f"{mname} and {vname} go together: {missing} is missing")
        M = _array(mname, M, 2)
        v = _array(vname, v, 1)
        if M.size == 0 and v.size == 0:
            return _ro(np.zeros((0, nv))), _ro(np.zeros(0))
        if M.shape[1] != nv:
            raise ProgramError(f"{mname} has shape {M.shape}: expected (m, {nv}) for nv = {nv}")
        if v.shape != (M.shape[0],):
            raise ProgramError(
                f"{vname} has shape {v.shape}: expected ({M.shape[0]},) to match {mname} {M.shape}"
            )
        _finite(mname, M)
        _finite(vname, v)
        return _ro(M), _ro(v)

    @staticmethod
    def _bound(name: str, v: Any, nv: int, inf: float) -> np.ndarray:
        if v is None:
            return _ro(np.full(nv, inf))
        v = _array(name, v, 1)
        if v.shape != (nv,):
            raise ProgramError(f"{name} has shape {v.shape}: expected ({nv},)")
        bad = np.isnan(v) | (v == -inf)
        if bad.any():
            i = int(np.argmax(bad))
            raise ProgramError(
                f"{name}[{i}] = {v[i]!r}: expected a finite number or {inf:+}"
            )
        return _ro(v)

    @classmethod
    def _trusted(
        cls,
        P: np.ndarray,
        q: np.ndarray,
        A: np.ndarray,
        b: np.ndarray,
        G: np.ndarray,
        h: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        cones: tuple[SOC, ...] = (),
        names: tuple[str, ...] | None = None,
        polytope_facets: int | None = None,
    ) -> Program:
        """A Program from arrays already known to be valid, without any check or copy.

        For pcbfopt's own builders (the step program, :meth:`to_polytope`), whose shapes are
        right by construction: ``P`` symmetric PSD ``(nv, nv)``, ``A``/``G`` 2-D with ``nv``
        columns (``(0, nv)`` when absent), ``b``/``h``/``lb``/``ub`` 1-D, finite except
        ``±inf`` bounds, cones :class:`SOC` with ``nv`` columns, names a tuple or None. The
        arrays are made read-only (they become the program's). Users call ``Program(...)``.
        """
        for a in (P, q, A, b, G, h, lb, ub):
            a.setflags(write=False)  # (half the cost of flags.writeable = False: 8 per step)
        prog = object.__new__(cls)  # the derived slots keep their class defaults
        prog.P, prog.q, prog.A, prog.b, prog.G, prog.h = P, q, A, b, G, h
        prog.lb, prog.ub, prog.cones, prog.names = lb, ub, cones, names
        prog.polytope_facets = polytope_facets
        return prog

    @classmethod
    def from_qp(
        cls,
        P: Any,
        q: Any,
        G: Any = None,
        h: Any = None,
        A: Any = None,
        b: Any = None,
        lb: Any = None,
        ub: Any = None,
        *,
        names: Sequence[str] | None = None,
    ) -> Program:
        """Any QP ``min ½xᵀPx + qᵀx`` s.t. ``Gx ≤ h``, ``Ax = b``, ``lb ≤ x ≤ ub``.

        The argument order is qpsolvers'. Dense or scipy.sparse matrices are accepted.
        """
        return cls(P, q, A=A, b=b, G=G, h=h, lb=lb, ub=ub,
                   names=None if names is None else tuple(names))

    @staticmethod
    def ball_constraint(
        S: Any, center: Any, radius: float, nv: int | None = None
    ) -> SOC:
        """The ball ``‖S x − center‖ ≤ radius`` as an :class:`SOC`.

        ``S`` is either a ``(k, nv)`` matrix or a sequence of ``k`` variable indices (then
        ``nv`` is required): ``[0, 1]`` with ``nv = 3`` means ``‖(x₀, x₁) − center‖ ≤ radius``.
        """
        S_arr = np.asarray(S)
        if S_arr.ndim == 1 and (S_arr.size == 0 or np.issubdtype(S_arr.dtype, np.integer)):
            if nv is None:
                raise ProgramError("ball_constraint: nv is required when S is an index list")
            idx = S_arr.astype(int)
            if idx.size == 0 or idx.min() < 0 or idx.max() >= nv:
                raise ProgramError(
                    f"ball_constraint indices {idx.tolist()}: expected indices in 0..{nv - 1}"
                )
            M = np.zeros((idx.size, nv))
            M[np.arange(idx.size), idx] = 1.0
            return SOC.ball(M, center, radius)
        if nv is not None and S_arr.ndim == 2 and S_arr.shape[1] != nv:
            raise ProgramError(f"ball_constraint S has shape {S_arr.shape}: expected (k, {nv})")
        return SOC.ball(S_arr, center, radius)

    # ------------------------------------------------------------------ properties
    @property
    def nv(self) -> int:
        """Number of variables."""
        return self.P.shape[0]

    @property
    def n_eq(self) -> int:
        return self.A.shape[0]

    @property
    def n_in(self) -> int:
        return self.G.shape[0]

    @property
    def has_cones(self) -> bool:
        return len(self.cones) > 0

    @property
    def u_index(self) -> np.ndarray:
        """Indices of the variables named ``u…`` (all variables when unnamed or none match)."""
        idx = self._u_index
        if idx is None:
            if self.names is None:
                idx = np.arange(self.nv)
            else:
                idx = np.array([i for i, s in enumerate(self.names) if s.startswith("u")], int)
                if idx.size == 0:
                    idx = np.arange(self.nv)
            idx = self._u_index = _ro(idx)
        return idx

    @property
    def u_take(self) -> slice | np.ndarray:
        """:attr:`u_index` as a Solution takes u from x: ``slice(0, n)`` when the u variables
        are the first n, else the index array."""
        ui = self._u_take
        if ui is None:
            idx = self.u_index
            ui = self._u_take = (slice(0, idx.size) if np.array_equal(idx, np.arange(idx.size))
                                 else idx)
        return ui

    @property
    def mu_index(self) -> int | None:
        """Index of the variable named ``"mu"``, or None."""
        mi = self._mu_index
        if mi == -1:
            mi = self.names.index("mu") if self.names is not None and "mu" in self.names else None
            self._mu_index = mi
        return mi

    @property
    def trivially_infeasible(self) -> bool:
        """True when some ``lb > ub``: infeasible without any solver."""
        v = self._trivially_infeasible
        if v is None:
            v = self._trivially_infeasible = bool((self.lb > self.ub).any())
        return v

    @property
    def backend_cache(self) -> dict[Hashable, Any]:
        """Each backend's own build of this program (its matrices, its solver object), keyed
        by the backend: for the backend modules, so that a re-solve skips the build."""
        c = self._backend_cache
        if c is None:
            c = self._backend_cache = {}
        return c

    # ------------------------------------------------------------------ evaluation
    def objective(self, x: Any) -> float:
        """``½ xᵀ P x + qᵀ x``."""
        x = np.asarray(x, dtype=float)
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def residual(self, x: Any) -> float:
        """The largest constraint violation at ``x`` (pcbfopt's primal residual).

        ``max(|Ax − b|, (Gx − h)⁺, (lb − x)⁺, (x − ub)⁺, (‖F x + g‖ − cᵀx − d)⁺)``; ``inf``
        when ``x`` is not a finite vector of length nv.
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nv,):
            return math.inf
        return self._check(x, None)[0]

    def _vform(self) -> tuple:
        """Cached matrices of the residual and KKT checks (built once per program).

        ``E`` stacks the inequality rows ``[G; I; −I]`` (upper, then lower bounds, one row per
        variable; rows of infinite bounds are zero with right-hand side 1, so their slack is
        1 and the product with their multiplier is the multiplier itself), ``r`` their right-hand
        sides. ``K``/``k`` stack each cone's ``(cᵀ; F)`` and ``(d; g)`` so that ``K x + k`` is
        ``(t_1, v_1, t_2, v_2, …)``. ``Z = [P, Aᵀ, Gᵀ, I, −I, −Kᵀ]`` maps the stacked primal
        and dual vector ``(x, y_eq, y_ineq, y_ub, y_lb, λ_1, …)`` to the stationarity residual
        minus ``q``. The matrices depend only on the structure (``P``, ``A``, ``G``, the cones'
        ``F``/``c``, which bounds are finite) and are shared between programs built from the
        same read-only arrays (see :func:`_structure`).
        """
        form = self._form
        if form is None:
            nv, me = self.nv, self.n_eq
            lfin = np.isfinite(self.lb)
            ufin = np.isfinite(self.ub)
            E, K, spans, Z, Pmax = _structure(self, lfin, ufin)
            r = np.concatenate((self.h, np.where(ufin, self.ub, 1.0),
                                np.where(lfin, -self.lb, 1.0)))
            if self.cones:  # (d; g) per cone, in Python floats (tiny)
                kl: list = []
                for c in self.cones:
                    kl.append(c.d)
                    kl += c.g.tolist()
                k = np.array(kl)
            else:
                k = _EMPTY
            big = max(1.0, float(_MAXRED(np.abs(self.q))), Pmax)
            n_w = self.n_in + 2 * nv
            form = (E, r, K, k, spans, Z, nv + me, nv + me + n_w, big, me, _span_array(spans))
            self._form = form
        return form

    def _check(self, x: np.ndarray, y: dict | None) -> tuple[float, float]:
        """``(primal residual, scaled KKT residual)`` at ``x`` (float, shape (nv,)).

        The residual is :meth:`residual` (``inf`` when ``x`` is not finite); the KKT residual
        is that of :func:`pcbfopt.program.solution.kkt_residual` when the duals ``y`` are given
        (``nan`` when ``y`` is malformed), else ``nan``. A few stacked numpy operations, or
        one numba call for both parts (:func:`pcbfopt._compiled.kkt.primal_kkt`): this runs at every
        solve.
        """
        if y is not None:  # computed with these very duals (from_backend, _signed_duals)
            done = self._last_kkt
            if done is not None and done[0] is x and done[1] is y:
                return done[2], done[3]
        E, r, K, k, spans, Z, w0, w1, big, me, sa = self._form or self._vform()
        kern = _kernels()
        parts = None if y is None else _pieces(y, spans)
        if parts is not None and kern is not None:
            eq, ineq, ub, lb, lam = parts
            nd = np.ndarray
            if not (eq.__class__ is nd and ineq.__class__ is nd and ub.__class__ is nd
                    and lb.__class__ is nd and lam.__class__ is nd and eq.dtype is _F64
                    and ineq.dtype is _F64 and ub.dtype is _F64 and lb.dtype is _F64
                    and lam.dtype is _F64 and eq.ndim == 1 and ineq.ndim == 1
                    and ub.ndim == 1 and lb.ndim == 1 and lam.ndim == 1):
                parts = _float_parts(parts)  # what the kernels take, or None
        last = self._last_check
        # the primal part of this very x (read-only); its slacks s, sv are None when it came
        # from the fused kernel, and only a KKT check needs them
        if last is not None and last[0] is x and (parts is None or last[2] is not None):
            res, s, sv = last[1:]
        elif kern is not None:
            if parts is not None:
                res, obj, worst, ymax = kern.primal_kkt(
                    E, r, self.A, self.b, K, k, sa, x, self.P, self.q, Z, w0, w1, *parts)
                s = sv = None
            else:
                res, s, sv, obj = kern.primal(E, r, self.A, self.b, K, k, sa, x,
                                              self.P, self.q)  # fmt: skip
            if res == math.inf:
                return math.inf, math.nan
            if not x.flags.writeable and x.flags.owndata:  # a Solution's x: duals may follow
                self._last_check = (x, res, s, sv)
            if parts is not None:
                return res, worst / (max(big, ymax) * self.rhs_scale())
        else:
            if not math.isfinite(float(x.sum())):
                return math.inf, math.nan
            s = r - E @ x
            res = max(0.0, -float(_MINRED(s)))
            if me:
                res = max(res, float(np.abs(self.A @ x - self.b).max()))
            sv = []
            if spans:
                sv = (K @ x + k).tolist()
                for o, o1, o2 in spans:
                    res = max(res, math.hypot(*sv[o1:o2]) - sv[o])
            if not x.flags.writeable and x.flags.owndata:  # a Solution's x: duals may follow
                self._last_check = (x, res, s, sv)
        if parts is None:  # no duals, or malformed ones
            return res, math.nan
        if kern is not None:
            worst, ymax = kern.kkt_parts(Z, self.q, x, *parts, s, sv, sa, w0, w1)
            return res, worst / (max(big, ymax) * self.rhs_scale())
        v = _stack(x, parts, w0, w1, Z.shape[1])
        if v is None:
            return res, math.nan
        try:
            nv = x.shape[0]
            # |stationarity|, |w ∘ slack| (complementarity; stray multipliers of infinite
            # bounds), |duals| (the scale) and −w (sign), maxima in one reduceat
            c = np.concatenate((Z @ v + self.q, v[w0:w1] * s, v[nv:]))
            c = np.abs(c, out=c)
            n1 = nv + w1 - w0
            if c.shape[0] > n1:
                st, comp, ymax = _MAXAT(c, (0, nv, n1)).tolist()
                big = max(big, ymax)
            else:
                st, comp = _MAXAT(c, (0, nv)).tolist()
            worst = max(st, comp, -float(_MINRED(v[w0:w1])))
            if spans:
                lam = v[w1:].tolist()
                for o, o1, o2 in spans:
                    l1 = lam[o1:o2]
                    dot = lam[o] * sv[o]
                    for a, b in zip(l1, sv[o1:o2], strict=True):
                        dot += a * b
                    worst = max(worst, math.hypot(*l1) - lam[o], abs(dot))
        except (KeyError, ValueError, TypeError, IndexError):
            return res, math.nan
        return res, worst / (big * self.rhs_scale())

    def _figures(self, x: np.ndarray, y: dict | None) -> tuple:
        """The three optimality figures at ``(x, y)`` and their scales (method.md §5.6, the
        verdict of :meth:`Solution.from_backend`): ``(residual, objective, dual residual,
        dual scale, gap, gap scale)``; see :func:`pcbfopt._compiled.kkt.figures` for the
        definitions. One numba call (numpy without numba); the dual four are nan when ``y`` is
        None or malformed, all but the residual (inf) nan when x is not finite. ``x``: float,
        shape (nv,)."""
        E, r, K, k, spans, Z, w0, w1, big, me, sa = self._form or self._vform()
        kern = _kernels()
        parts = None if y is None else _pieces(y, spans)
        if kern is None:
            return _figures_np(self, x, parts)
        if parts is not None:
            for a in parts:  # what the kernel takes; else converted (or None)
                if a.__class__ is not np.ndarray or a.dtype is not _F64 or a.ndim != 1:
                    parts = _float_parts(parts)
                    break
        if parts is None:  # (y_ub of size 0 ≠ nv: the kernel reports no duals)
            parts = (_EMPTY, _EMPTY, _EMPTY, _EMPTY, _EMPTY)
        return kern.figures(E, r, self.A, self.b, K, k, sa, x, self.P, self.q, Z, w0, w1,
                            *parts)

    def _signed_duals(self, x: np.ndarray, lrow: np.ndarray, lbnd: np.ndarray,
                      checked: bool = False) -> dict | None:
        """pcbfopt's duals ``y`` of a QP backend's signed multipliers (``lrow`` of ``G x ≤ h``,
        ``lbnd`` of the bounds, + upper / − lower), made in one numba call
        (:func:`pcbfopt._compiled.kkt.signed_qp`) with the residual and KKT checks of ``(x, y)``,
        which
        are kept for :meth:`Solution.from_backend` and :meth:`Solution.verify_kkt` (``x``
        must be the owned read-only vector passed on to ``from_backend``). None (the caller
        maps the multipliers itself) without numba, with equalities or cones, or for other
        arrays than 1-D float64 of the right sizes (``checked``: the caller's own arrays, of
        those types and sizes by construction, and x owned and read-only)."""
        kern = _kernels()
        if kern is None or self.cones or self.A.shape[0]:
            return None
        if not checked and (
                x.flags.writeable or not x.flags.owndata or lrow.__class__ is not np.ndarray
                or lbnd.__class__ is not np.ndarray or lrow.dtype is not _F64
                or lbnd.dtype is not _F64
                or lrow.ndim != 1 or lbnd.ndim != 1 or lrow.shape[0] != self.G.shape[0]
                or lbnd.shape[0] != x.shape[0]):
            return None
        E, r, K, k, spans, Z, w0, w1, big, me, sa = self._form or self._vform()
        ineq, lb, ub, res, obj, worst, ymax = kern.signed_qp(
            E, r, self.A, self.b, K, k, sa, x, self.P, self.q, Z, w0, w1, lrow, lbnd)
        y = {"eq": _EMPTY, "ineq": ineq, "lb": lb, "ub": ub, "soc": []}
        self._keep_checks(x, y, res, obj, worst, ymax)
        return y

    def _kernel_args(self) -> tuple:
        """``(E, r, A, b, K, k, spans, P, q, Z, w0, w1)``: the arguments of the numba checks
        (:func:`pcbfopt._compiled.kkt.primal_kkt`) other than x and the duals, for a backend that
        runs them inside its own kernel (then :meth:`_keep_checks`); cached."""
        args = self._kargs
        if args is None:
            E, r, K, k, spans, Z, w0, w1, big, me, sa = self._form or self._vform()
            args = self._kargs = (E, r, self.A, self.b, K, k, sa, self.P, self.q, Z, w0, w1)
        return args

    def _keep_checks(self, x: np.ndarray, y: dict, res: float, obj: float, worst: float,
                     ymax: float) -> None:
        """Keep the values of :func:`pcbfopt._compiled.kkt.primal_kkt` at ``(x, y)`` (computed in a
        backend's kernel) for :meth:`_check`, ``from_backend`` and ``verify_kkt`` — only for
        the owned read-only x of a Solution, and a finite residual."""
        if res == math.inf or x.flags.writeable or not x.flags.owndata:
            return
        big = (self._form or self._vform())[8]
        rs = self._rhs_scale or self.rhs_scale()
        self._last_check = (x, res, None, None)
        self._last_kkt = (x, y, res, worst / (max(big, ymax) * rs))

    def rhs_scale(self) -> float:
        """``1 +`` the largest |right-hand side| over b, h, finite bounds, cone d and ‖g‖."""
        v = self._rhs_scale
        if v is None:  # once per program; Python floats (the arrays are tiny on step programs)
            m = 0.0
            for a in (self.b, self.h):
                if a.size:
                    m = max(m, float(_MAXRED(np.abs(a))))
            for a in (self.lb, self.ub):
                for t in a.tolist():
                    if -math.inf < t < math.inf and abs(t) > m:
                        m = abs(t)
            for cone in self.cones:
                m = max(m, abs(cone.d), math.hypot(*cone.g.tolist()))
            v = self._rhs_scale = 1.0 + m
        return v

    # ------------------------------------------------------------------ conversions
    def to_polytope(self, facets: int = 32) -> Program:
        """This program with every ball replaced by its inscribed polytope (method.md §5.4).

        Each cone must be a ball (``c = 0``) of dimension 1..3: dimension 1 becomes an exact
        interval, 2 a regular ``facets``-gon, 3 the hull of ``facets`` Fibonacci points. The
        result's :attr:`polytope_facets` is the number of halfspaces added. A program without
        cones is returned as is. Cached per ``facets``.
        """
        if not self.cones:
            return self
        facets = int(facets)
        polys = self._polytopes
        if polys is None:
            polys = self._polytopes = {}
        cached = polys.get(facets)
        if cached is not None:
            return cached
        Gc = _cone_halfspaces(self.cones, facets)
        hs = [self.h] if self.n_in else []
        for cone in self.cones:
            A, bb = unit_ball_polytope(cone.k, facets)
            hs.append(cone.d * bb - A @ cone.g)  # radius · b + A · centre, centre = −g
        G = np.vstack((self.G, Gc)) if self.n_in else Gc
        out = Program._trusted(
            self.P, self.q, self.A, self.b, G, np.concatenate(hs), self.lb, self.ub,
            names=self.names, polytope_facets=Gc.shape[0],
        )
        # the same variables: the Solution's u and mu
        out._u_index, out._u_take, out._mu_index = self.u_index, self._u_take, self._mu_index
        polys[facets] = out
        return out

    def to_qpsolvers(self, facets: int = 32) -> Any:
        """A ``qpsolvers.Problem`` of :meth:`to_polytope` (qpsolvers imported here)."""
        import qpsolvers

        p = self.to_polytope(facets)
        return qpsolvers.Problem(
            np.array(p.P), np.array(p.q),
            np.array(p.G) if p.n_in else None, np.array(p.h) if p.n_in else None,
            np.array(p.A) if p.n_eq else None, np.array(p.b) if p.n_eq else None,
            np.array(p.lb) if np.isfinite(p.lb).any() else None,
            np.array(p.ub) if np.isfinite(p.ub).any() else None,
        )

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> None:
        """Write the program to an ``.npz`` file (no pickles)."""
        data: dict[str, Any] = {
            "format": np.array("pcbfopt.Program/1"),
            "P": self.P, "q": self.q, "A": self.A, "b": self.b, "G": self.G, "h": self.h,
            "lb": self.lb, "ub": self.ub,
            "n_cones": np.array(len(self.cones)),
            "names": np.array(self.names if self.names is not None else [], dtype=str),
            "has_names": np.array(self.names is not None),
            "polytope_facets": np.array(-1 if self.polytope_facets is None
                                        else self.polytope_facets),
        }
        for i, cone in enumerate(self.cones):
            data[f"cone{i}_F"] = cone.F
            data[f"cone{i}_g"] = cone.g
            data[f"cone{i}_c"] = cone.c
            data[f"cone{i}_d"] = np.array(cone.d)
        np.savez(path, **data)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Program:
        """Read a program written by :meth:`save`; a bad file raises ProgramError naming it."""
        if (bad := npz_problem(path)) is not None:
            raise ProgramError(f"{path}: {bad}")
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except FileNotFoundError:
            raise ProgramError(f"{path}: no such file") from None
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a ProgramError
            raise ProgramError(f"{path}: not a readable .npz program ({exc})") from None
        need = ("format", "P", "q", "A", "b", "G", "h", "lb", "ub", "n_cones", "names",
                "has_names", "polytope_facets")
        missing = [k for k in need if k not in data]
        if missing:
            raise ProgramError(f"{path}: not a pcbfopt program file, missing {missing}")
        if str(data["format"]) != "pcbfopt.Program/1":
            raise ProgramError(f"{path}: unknown format {str(data['format'])!r}")
        try:
            n_cones = int(data["n_cones"])
            cones = []
            for i in range(n_cones):
                keys = [f"cone{i}_{s}" for s in "Fgcd"]
                lost = [k for k in keys if k not in data]
                if lost:
                    raise ProgramError(f"missing {lost}")
                cones.append(SOC(*(data[k] for k in keys)))
            names = tuple(str(s) for s in data["names"]) if bool(data["has_names"]) else None
            pf = int(data["polytope_facets"])
            return cls(
                data["P"], data["q"], A=data["A"], b=data["b"], G=data["G"], h=data["h"],
                lb=data["lb"], ub=data["ub"], cones=tuple(cones), names=names,
                polytope_facets=None if pf < 0 else pf,
            )
        except ProgramError as exc:
            raise ProgramError(f"{path}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ProgramError(f"{path}: invalid content ({exc})") from None

    def __repr__(self) -> str:
        parts = [f"nv={self.nv}", f"n_eq={self.n_eq}", f"n_in={self.n_in}",
                 f"cones={[c.k for c in self.cones]}"]
        nb = int(np.isfinite(self.lb).sum() + np.isfinite(self.ub).sum())
        if nb:
            parts.append(f"finite_bounds={nb}")
        if self.names is not None:
            parts.append(f"names={self.names}")
        if self.polytope_facets is not None:
            parts.append(f"polytope_facets={self.polytope_facets}")
        return f"Program({', '.join(parts)})"
