"""The one convex program type of pcbfopt, in cone form (SPEC §F).

.. math::

    \\min_x\\ ½ xᵀ P x + qᵀ x \\quad\\text{s.t.}\\quad A x = b,\\ G x ≤ h,\\ lb ≤ x ≤ ub,\\
    ‖F_i x + g_i‖₂ ≤ c_iᵀ x + d_i \\ (i = 1..K).

Every backend reads this one type: cone-capable backends take the cones as they are, QP-only
backends take :meth:`Program.to_polytope` (each ball replaced by its inscribed polytope, see
:mod:`pcbfopt.polytope`), done once by the registry. Shapes and finiteness are checked at
construction; a bad program raises :class:`~pcbfopt.errors.ProgramError` naming the array, its
shape and what is expected. ``±inf`` is allowed in ``lb``/``ub`` only.

A ``Program`` is immutable: its arrays are read-only, and derived data (the polytope version,
each backend's matrices) is cached on the instance, so re-solving the same program costs only
the solver call.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ProgramError
from .polytope import ball_halfspaces, unit_ball_polytope

__all__ = ["SOC", "Program"]

_EMPTY = np.zeros(0)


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


@dataclass(frozen=True, eq=False)
class SOC:
    """A second-order cone constraint ``‖F x + g‖₂ ≤ cᵀ x + d``.

    ``F`` has shape ``(k, nv)``, ``g`` ``(k,)``, ``c`` ``(nv,)``, ``d`` a float. A ball
    ``‖S x − center‖ ≤ radius`` is ``SOC.ball(S, center, radius)`` (``c = 0``, ``d = radius``).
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
        object.__setattr__(self, "F", _ro(F))
        object.__setattr__(self, "g", _ro(g))
        object.__setattr__(self, "c", _ro(c))
        object.__setattr__(self, "d", d)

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
        cone = object.__new__(cls)
        for name, val in (("F", _ro(S)), ("g", _ro(-center)), ("c", _ro(np.zeros(S.shape[1]))),
                          ("d", d)):
            object.__setattr__(cone, name, val)
        return cone

    def violation(self, x: np.ndarray) -> float:
        """``max(‖F x + g‖ − cᵀ x − d, 0)``."""
        return max(float(np.linalg.norm(self.F @ x + self.g) - self.c @ x - self.d), 0.0)


@dataclass(frozen=True, eq=False)
class Program:
    """A convex program ``min ½xᵀPx + qᵀx`` s.t. ``Ax = b``, ``Gx ≤ h``, ``lb ≤ x ≤ ub``, cones.

    Parameters
    ----------
    P : (nv, nv) symmetric positive semidefinite (dense; sparse input is densified).
    q : (nv,).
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
    """

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    G: np.ndarray | None = None
    h: np.ndarray | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    cones: tuple[SOC, ...] = ()
    names: tuple[str, ...] | None = None
    polytope_facets: int | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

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
        for attr, val in (
            ("P", _ro(P)), ("q", _ro(q)), ("A", A), ("b", b), ("G", G), ("h", h),
            ("lb", lb), ("ub", ub), ("cones", cones), ("names", names),
        ):
            object.__setattr__(self, attr, val)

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
        return cls(P, q, A=A, b=b, G=G, h=h, lb=lb, ub=ub, names=names)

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
        key = "u_index"
        if key not in self._cache:
            if self.names is None:
                idx = np.arange(self.nv)
            else:
                idx = np.array([i for i, s in enumerate(self.names) if s.startswith("u")], int)
                if idx.size == 0:
                    idx = np.arange(self.nv)
            self._cache[key] = _ro(idx)
        return self._cache[key]

    @property
    def mu_index(self) -> int | None:
        """Index of the variable named ``"mu"``, or None."""
        if self.names is not None and "mu" in self.names:
            return self.names.index("mu")
        return None

    @property
    def trivially_infeasible(self) -> bool:
        """True when some ``lb > ub``: infeasible without any solver."""
        v = self._cache.get("trivially_infeasible")
        if v is None:
            v = self._cache["trivially_infeasible"] = bool((self.lb > self.ub).any())
        return v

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
        if x.shape != (self.nv,) or not np.isfinite(x).all():
            return float("inf")
        M, h, A, b, Fs, gs, Cs, ds, starts = self._residual_form()
        r = 0.0
        if h.size:
            r = max(r, float((M @ x - h).max()))
        if b.size:
            r = max(r, float(np.abs(A @ x - b).max()))
        if ds.size:
            v = Fs @ x + gs
            norms = np.sqrt(np.add.reduceat(v * v, starts))
            r = max(r, float((norms - Cs @ x - ds).max()))
        return r

    def _kkt_form(self) -> tuple:
        """Cached (M, h, lbi, ubi, scale) with rows ``[G; I_ub; −I_lb] x ≤ h``."""
        form = self._cache.get("kkt_form")
        if form is None:
            M, h = self._residual_form()[:2]
            lbi = np.flatnonzero(np.isfinite(self.lb))
            ubi = np.flatnonzero(np.isfinite(self.ub))
            big = max(1.0, float(np.abs(self.q).max()), float(np.abs(self.P).max()))
            form = (M, h, lbi, ubi, big)
            self._cache["kkt_form"] = form
        return form

    def _residual_form(self) -> tuple:
        form = self._cache.get("residual_form")
        if form is None:
            nv = self.nv
            lbi = np.flatnonzero(np.isfinite(self.lb))
            ubi = np.flatnonzero(np.isfinite(self.ub))
            eye = np.eye(nv)
            M = np.vstack((self.G, eye[ubi], -eye[lbi]))
            h = np.concatenate((self.h, self.ub[ubi], -self.lb[lbi]))
            if self.cones:
                Fs = np.vstack([c.F for c in self.cones])
                gs = np.concatenate([c.g for c in self.cones])
                Cs = np.vstack([c.c for c in self.cones])
                ds = np.array([c.d for c in self.cones])
                starts = np.cumsum([0] + [c.k for c in self.cones[:-1]])
            else:
                Fs, gs = np.zeros((0, nv)), np.zeros(0)
                Cs, ds, starts = np.zeros((0, nv)), np.zeros(0), np.zeros(0, dtype=int)
            form = (M, h, self.A, self.b, Fs, gs, Cs, ds, starts)
            self._cache["residual_form"] = form
        return form

    def rhs_scale(self) -> float:
        """``1 +`` the largest |right-hand side| over b, h, finite bounds, cone d and ‖g‖."""
        key = "rhs_scale"
        if key not in self._cache:
            m = 0.0
            for v in (self.b, self.h, self.lb[np.isfinite(self.lb)], self.ub[np.isfinite(self.ub)]):
                if v.size:
                    m = max(m, float(np.abs(v).max()))
            for cone in self.cones:
                m = max(m, abs(cone.d), float(np.linalg.norm(cone.g)))
            self._cache[key] = 1.0 + m
        return self._cache[key]

    # ------------------------------------------------------------------ conversions
    def to_polytope(self, facets: int = 32) -> Program:
        """This program with every ball replaced by its inscribed polytope (SPEC §F).

        Each cone must be a ball (``c = 0``) of dimension 1..3: dimension 1 becomes an exact
        interval, 2 a regular ``facets``-gon, 3 the hull of ``facets`` Fibonacci points. The
        result's :attr:`polytope_facets` is the number of halfspaces added. A program without
        cones is returned as is. Cached per ``facets``.
        """
        if not self.cones:
            return self
        key = ("polytope", int(facets))
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        Gs = [self.G]
        hs = [self.h]
        count = 0
        for i, cone in enumerate(self.cones):
            if not cone.is_ball:
                raise ProgramError(
                    f"cones[{i}] has c ≠ 0: only balls (c = 0) have an inscribed polytope; use a "
                    "cone-capable backend"
                )
            if cone.k not in (1, 2, 3):
                raise ProgramError(
                    f"cones[{i}] has dimension {cone.k}: an inscribed polytope needs 1..3"
                )
            unit_ball_polytope(cone.k, facets)  # validates facets
            Gi, hi = ball_halfspaces(cone.F, -cone.g, cone.d, facets)
            Gs.append(Gi)
            hs.append(hi)
            count += Gi.shape[0]
        out = Program(
            self.P, self.q, A=self.A, b=self.b, G=np.vstack(Gs), h=np.concatenate(hs),
            lb=self.lb, ub=self.ub, names=self.names, polytope_facets=count,
        )
        self._cache[key] = out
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
        data: dict[str, np.ndarray] = {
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
