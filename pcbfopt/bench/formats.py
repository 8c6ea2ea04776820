"""Read the problem files a user of this field already has, for ``pcbfopt bench --programs``.

Four formats, told apart by their content (never by trusting a pickle):

- a pcbfopt program (:meth:`pcbfopt.program.cone.Program.save`): an ``.npz`` whose ``format``
  is ``pcbfopt.Program/1`` (cones allowed);
- a ``qpsolvers.Problem.save`` file: an ``.npz`` with the eight arrays P, q, G, h, A, b, lb,
  ub, where an absent one is stored as ``numpy.array(None)``, a pickled 0-d object array;
- a plain ``.npz`` (``numpy.savez(P=…, q=…, G=…, h=…)``) with any sensible subset of those
  keys: q or P (P missing: a linear program; q missing: zero), G with h, A with b, lb, ub;
- a Maros–Meszaros ``.mat`` file as qpbenchmark reads it (``scipy.io.loadmat``; keys P, q, A,
  l, u, n, m, infinity 1e20, the last n rows of A the identity carrying the bounds;
  ``l ≤ A x ≤ u`` rows with ``u − l < 1e-10`` are equalities, the others become
  ``[C; −C] x ≤ [u; −l]`` without the infinite sides).

Pickles: ``numpy.load(..., allow_pickle=False)`` reads every numeric array. An object array
is read only if its pickle, inspected opcode by opcode before anything is loaded, names no
global but numpy's array reconstruction, and is then loaded by an unpickler that can find
those globals and no other; it must turn out to be a 0-d array holding None. Anything else (a
pickled sparse matrix, any other object) is refused: the file is rejected with its reason.

:func:`read_problem` returns a :class:`~pcbfopt.program.cone.Program` (pcbfopt files) or a
:class:`QP` (the others; matrices stay ``scipy.sparse`` CSC when the file holds them sparse).
A file that is none of these raises :class:`UnsupportedFile`, whose message ends with
:data:`ACCEPTED`.
"""

from __future__ import annotations

import enum
import io
import math
import os
import pickle
import pickletools
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from pcbfopt.errors import ParameterError, ProgramError
from pcbfopt.program.cone import Program

__all__ = ["ACCEPTED", "FileFormat", "QP", "ProblemInfo", "UnsupportedFile", "read_problem",
           "problem_info", "SUFFIXES"]

#: What ``--programs`` accepts, said in every rejection.
ACCEPTED = ("accepted: a pcbfopt program .npz (Program.save), a qpsolvers.Problem.save .npz, "
            "an .npz with keys P, q, G, h, A, b, lb, ub (any sensible subset), or a "
            "Maros-Meszaros .mat (P, q, A, l, u, n, m)")

#: File suffixes read as problems.
SUFFIXES = (".npz", ".mat")

_QP_KEYS = ("P", "q", "G", "h", "A", "b", "lb", "ub")
_MAT_KEYS = ("P", "q", "A", "l", "u", "n", "m")
_INF = 9e19  # Maros-Meszaros' infinity is 1e20


class FileFormat(enum.Enum):
    """The format a problem file was read as."""

    pcbfopt = "pcbfopt program"
    qpsolvers = "qpsolvers.Problem.save"
    npz = "npz arrays"
    maros_meszaros = "Maros-Meszaros .mat"


class UnsupportedFile(ParameterError):
    """A file that is none of the accepted formats; the message names it and ends with
    :data:`ACCEPTED`."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"{path}: {reason}; {ACCEPTED}", field="programs")
        self.path = Path(path)
        self.reason = reason


@dataclass(frozen=True)
class QP:
    """``min ½xᵀPx + qᵀx`` s.t. ``Gx ≤ h``, ``Ax = b``, ``lb ≤ x ≤ ub`` as read from a file.

    ``P``, ``G``, ``A`` are dense float arrays or ``scipy.sparse`` CSC matrices (as the file
    held them; ``G``/``A`` of shape (0, nv) when absent); ``lb``/``ub`` have ±inf where
    unbounded. ``P`` is symmetric (checked on read).
    """

    P: Any
    q: np.ndarray
    G: Any
    h: np.ndarray
    A: Any
    b: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    fmt: FileFormat

    @property
    def nv(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_in(self) -> int:
        return int(self.h.shape[0])

    @property
    def n_eq(self) -> int:
        return int(self.b.shape[0])

    @property
    def sparse(self) -> bool:
        return any(sp.issparse(M) for M in (self.P, self.G, self.A))

    def nnz(self) -> int:
        """Nonzeros of P, G and A together."""
        return sum(int(M.nnz) if sp.issparse(M) else int(np.count_nonzero(M))
                   for M in (self.P, self.G, self.A))

    def to_program(self) -> Program:
        """The same problem as a (dense) :class:`Program`."""
        def dense(M: Any) -> np.ndarray:
            return M.toarray() if sp.issparse(M) else np.asarray(M)

        return Program.from_qp(dense(self.P), self.q, dense(self.G) if self.n_in else None,
                               self.h if self.n_in else None,
                               dense(self.A) if self.n_eq else None,
                               self.b if self.n_eq else None, self.lb, self.ub)

    def csc(self) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
        """(P, G, A) as CSC matrices."""
        return tuple(sp.csc_matrix(M, dtype=float) for M in (self.P, self.G, self.A))


@dataclass(frozen=True)
class ProblemInfo:
    """What a report says of one problem file: its format, sizes and sparsity."""

    fmt: FileFormat
    nv: int
    n_eq: int
    n_in: int
    n_bounds: int  # finite lower and upper bounds
    n_cones: int
    nnz: int
    sparse: bool

    @property
    def density(self) -> float:
        """nnz of P, G, A over their dense size."""
        size = self.nv * (self.nv + self.n_eq + self.n_in)
        return self.nnz / size if size else math.nan


def problem_info(p: Program | QP) -> ProblemInfo:
    """The :class:`ProblemInfo` of a problem read by :func:`read_problem`."""
    nb = int(np.isfinite(p.lb).sum() + np.isfinite(p.ub).sum())
    if isinstance(p, QP):
        return ProblemInfo(p.fmt, p.nv, p.n_eq, p.n_in, nb, 0, p.nnz(), p.sparse)
    nnz = sum(int(np.count_nonzero(M)) for M in (p.P, p.A, p.G))
    return ProblemInfo(FileFormat.pcbfopt, p.nv, p.n_eq, p.n_in, nb, len(p.cones), nnz, False)


# ============================================================================ pickles
#: The only globals an array pickle may name: numpy's reconstruction of an ndarray.
_SAFE_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
})


class _ArrayOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _SAFE_GLOBALS:
            raise pickle.UnpicklingError(f"global {module}.{name} refused")
        return super().find_class(module, name)


def _pickle_globals(data: bytes) -> list[str]:
    """The globals a pickle names, read from its opcodes without loading anything (strings
    fetched from the memo included)."""
    names: list[str] = []
    pushed: list[str | None] = []  # the strings pushed, None for anything else
    memo: dict[int, str | None] = {}
    for op, arg, _pos in pickletools.genops(io.BytesIO(data)):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8",
                       "SHORT_BINSTRING", "BINSTRING", "STRING"):
            pushed.append(str(arg))
        elif op.name == "MEMOIZE":
            memo[len(memo)] = pushed[-1] if pushed else None
        elif op.name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[int(arg)] = pushed[-1] if pushed else None  # type: ignore[arg-type]
        elif op.name in ("GET", "BINGET", "LONG_BINGET"):
            pushed.append(memo.get(int(arg)))  # type: ignore[arg-type]
        elif op.name == "GLOBAL":
            names.append(str(arg).replace(" ", "."))
            pushed.append(None)
        elif op.name == "STACK_GLOBAL":
            mod, name = (pushed[-2], pushed[-1]) if len(pushed) >= 2 else (None, None)
            names.append(f"{mod}.{name}" if mod and name else "an unnamed global")
            pushed.append(None)
        elif op.name in ("EXT1", "EXT2", "EXT4", "INST", "OBJ"):
            names.append(f"a global by {op.name}")
        elif op.stack_after:
            pushed.append(None)
    return names


def _none_entry(zf: zipfile.ZipFile, member: str) -> bool:
    """Whether the object array ``member`` of an ``.npz`` is ``numpy.array(None)``; raises
    ValueError naming what it holds otherwise. Loads the pickle only after checking that it
    names no global but numpy's array reconstruction."""
    with zf.open(member) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unsupported .npy version {version}")
        data = fh.read()
    if not dtype.hasobject or shape != ():
        raise ValueError(f"an object array of shape {shape}")
    try:
        names = _pickle_globals(data)
    except Exception as exc:  # noqa: BLE001 - a malformed pickle is refused
        raise ValueError(f"a malformed pickle ({type(exc).__name__})") from None
    bad = sorted(set(names) - {".".join(g) for g in _SAFE_GLOBALS})
    if bad:
        raise ValueError("a pickled object (" + ", ".join(bad) + "), refused: pickles are "
                         "not loaded")
    try:
        arr = _ArrayOnlyUnpickler(io.BytesIO(data)).load()
    except Exception as exc:  # noqa: BLE001 - refused
        raise ValueError(f"a pickle that is not numpy.array(None) ({exc})") from None
    if not (isinstance(arr, np.ndarray) and arr.shape == () and arr.dtype == object
            and arr.item() is None):
        raise ValueError("a pickled object that is not None, refused")
    return True


# ============================================================================ readers
def _vector(path: Path, name: str, v: Any, n: int | None) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1) if np.ndim(v) <= 2 else None
    if a is None or (np.ndim(v) == 2 and 1 not in np.shape(v)):
        raise UnsupportedFile(path, f"{name} has shape {np.shape(v)}: expected a vector")
    if n is not None and a.shape[0] != n:
        raise UnsupportedFile(path, f"{name} has {a.shape[0]} entries: expected {n}")
    return a


def _matrix(path: Path, name: str, M: Any, cols: int) -> Any:
    if sp.issparse(M):
        M = sp.csc_matrix(M, dtype=float)
    else:
        M = np.asarray(M, dtype=float)
        if M.ndim == 1:  # qpsolvers: a 1-D G or A is one row
            M = M.reshape(1, -1)
        if M.ndim != 2:
            raise UnsupportedFile(path, f"{name} has shape {M.shape}: expected a matrix")
    if M.shape[1] != cols:
        raise UnsupportedFile(path, f"{name} has shape {M.shape}: expected {cols} columns")
    return M


def _finite(path: Path, name: str, M: Any) -> None:
    vals = M.data if sp.issparse(M) else M
    if not np.isfinite(vals).all():
        raise UnsupportedFile(path, f"{name} has non-finite entries")


def _qp(path: Path, arrays: dict[str, Any], fmt: FileFormat) -> QP:
    """A :class:`QP` of the arrays (None for an absent one), checked."""
    P, q = arrays.get("P"), arrays.get("q")
    if P is None and q is None:
        raise UnsupportedFile(path, "neither P nor q: the number of variables is unknown")
    if q is not None:
        q = _vector(path, "q", q, None)
    nv = q.shape[0] if q is not None else int(np.shape(P)[0])  # type: ignore[arg-type]
    if nv == 0:
        raise UnsupportedFile(path, "no variables")
    if P is None:  # a linear program: dense zeros, unless the constraints are sparse
        sparse_in = any(sp.issparse(arrays.get(k)) for k in ("G", "A"))
        P = sp.csc_matrix((nv, nv)) if sparse_in else np.zeros((nv, nv))
    else:
        P = _matrix(path, "P", P, nv)
    if P.shape != (nv, nv):
        raise UnsupportedFile(path, f"P has shape {P.shape}: expected ({nv}, {nv})")
    q = np.zeros(nv) if q is None else q
    out: dict[str, Any] = {}
    for M, v in (("G", "h"), ("A", "b")):
        Mv, vv = arrays.get(M), arrays.get(v)
        if (Mv is None) != (vv is None):
            have, lack = (M, v) if vv is None else (v, M)
            raise UnsupportedFile(path, f"{have} without {lack}")
        if Mv is None:
            out[M], out[v] = np.zeros((0, nv)), np.zeros(0)
            continue
        out[M] = _matrix(path, M, Mv, nv)
        out[v] = _vector(path, v, vv, out[M].shape[0])
    for name, fill in (("lb", -np.inf), ("ub", np.inf)):
        bound = arrays.get(name)
        out[name] = np.full(nv, fill) if bound is None else _vector(path, name, bound, nv)
        if np.isnan(out[name]).any():
            raise UnsupportedFile(path, f"{name} has nan entries")
    for name in ("P", "G", "A"):
        _finite(path, name, P if name == "P" else out[name])
    for name in ("q", "h", "b"):
        if not np.isfinite(q if name == "q" else out[name]).all():
            raise UnsupportedFile(path, f"{name} has non-finite entries")
    asym = abs(P - P.T)
    asym = float(asym.max()) if asym.shape[0] else 0.0
    scale = 1.0 + (float(abs(P).max()) if P.shape[0] else 0.0)
    if asym > 1e-9 * scale:
        raise UnsupportedFile(path, f"P is not symmetric (max |P - P^T| = {asym:.3g})")
    return QP(P, q, out["G"], out["h"], out["A"], out["b"], out["lb"], out["ub"], fmt)


def _read_npz(path: Path) -> Program | QP:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise UnsupportedFile(path, f"not an .npz file ({exc})") from None
    with zf:
        members = {Path(m).stem: m for m in zf.namelist() if m.endswith(".npy")}
        if not members:
            raise UnsupportedFile(path, "a zip archive without .npy arrays: not an .npz file")
        if "format" in members:
            try:
                return Program.load(path)
            except ProgramError as exc:
                raise UnsupportedFile(path, str(exc).removeprefix(f"{path}: ")) from None
        extra = sorted(set(members) - set(_QP_KEYS))
        if extra:
            raise UnsupportedFile(path, f"unknown arrays {extra}")
        arrays: dict[str, Any] = {}
        try:
            npz = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - unreadable
            raise UnsupportedFile(path, f"not a readable .npz ({exc})") from None
        with npz:
            for key in _QP_KEYS:
                if key not in members:
                    continue
                try:
                    arrays[key] = npz[key]
                except ValueError:  # an object array: only numpy.array(None) is read
                    try:
                        _none_entry(zf, members[key])
                    except ValueError as exc:
                        raise UnsupportedFile(path, f"{key} is {exc}") from None
                    arrays[key] = None
                except Exception as exc:  # noqa: BLE001 - a broken member
                    raise UnsupportedFile(path, f"{key} is unreadable ({exc})") from None
    fmt = FileFormat.qpsolvers if set(members) == set(_QP_KEYS) else FileFormat.npz
    for key, v in arrays.items():
        if v is not None and v.dtype.kind not in "biuf":
            raise UnsupportedFile(path, f"{key} has dtype {v.dtype}: expected numbers")
    return _qp(path, arrays, fmt)


def _read_mat(path: Path) -> QP:
    import scipy.io

    try:
        d = scipy.io.loadmat(str(path))
    except NotImplementedError:  # MATLAB v7.3 (HDF5)
        raise UnsupportedFile(path, "a MATLAB v7.3 (HDF5) file, which scipy.io.loadmat cannot "
                              "read: save it with -v7") from None
    except Exception as exc:  # noqa: BLE001 - not a .mat file
        raise UnsupportedFile(path, f"not a readable .mat file ({exc})") from None
    missing = [k for k in _MAT_KEYS if k not in d]
    if missing:
        raise UnsupportedFile(path, f"a .mat file without {missing}")
    try:
        n = int(np.asarray(d["n"]).reshape(-1)[0])
        m = int(np.asarray(d["m"]).reshape(-1)[0])
        P = sp.csc_matrix(d["P"], dtype=float)
        C = sp.csr_matrix(d["A"], dtype=float)
        q = np.asarray(d["q"], dtype=float).reshape(-1)
        lo = np.asarray(d["l"], dtype=float).reshape(-1)
        up = np.asarray(d["u"], dtype=float).reshape(-1)
    except (TypeError, ValueError, IndexError) as exc:
        raise UnsupportedFile(path, f"a .mat file with invalid P, q, A, l, u, n, m ({exc})"
                              ) from None
    if C.shape != (m, n) or P.shape != (n, n) or q.shape != (n,) or lo.shape != (m,) \
            or up.shape != (m,):
        raise UnsupportedFile(path, f"shapes P {P.shape}, q {q.shape}, A {C.shape}, l "
                              f"{lo.shape}, u {up.shape} do not match n = {n}, m = {m}")
    lo = np.where(lo < -_INF, -np.inf, lo)
    up = np.where(up > _INF, np.inf, up)
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    if m >= n and (C[m - n:] != sp.eye(n, format="csr")).nnz == 0:  # the bounds' rows
        lb, ub = lo[m - n:], up[m - n:]
        C, lo, up = C[: m - n], lo[: m - n], up[: m - n]
    eq = up - lo < 1e-10
    A, b = C[eq], up[eq]
    Ci = C[~eq]
    G = sp.vstack([Ci, -Ci], format="csr")
    h = np.concatenate([up[~eq], -lo[~eq]])
    keep = np.isfinite(h)
    return _qp(path, {"P": P, "q": q, "G": sp.csc_matrix(G[keep]), "h": h[keep],
                      "A": sp.csc_matrix(A), "b": b, "lb": lb, "ub": ub},
               FileFormat.maros_meszaros)


def read_problem(path: str | os.PathLike) -> Program | QP:
    """The problem in ``path`` (see the module for the formats); :class:`UnsupportedFile`
    (one line, ending with what is accepted) when it is none of them."""
    path = Path(path)
    if not path.is_file():
        raise UnsupportedFile(path, "no such file")
    if path.suffix.lower() == ".mat":
        return _read_mat(path)
    if path.suffix.lower() == ".npz":
        return _read_npz(path)
    raise UnsupportedFile(path, f"suffix {path.suffix or '(none)'!r} is not .npz or .mat")
