"""The observer's information state z = (θ, x̂, ω) plus the covariances P (paper §4.1).

Weights are kept in log scale (``logw``); ``w`` gives them normalised. All arrays float64.
File format (method.md §10.3): ``.npz`` with ``x (N,n)``, ``r (N,)``, ``t (N,)``, ``xhat (N,n)``,
``P (N,n,n)``, ``logw (N,)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import logsumexp

from pcbfopt.errors import ParameterError
from pcbfopt.params import npz_problem

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["Belief"]

_FIELDS = ("x", "r", "t", "xhat", "P", "logw")


@dataclass(frozen=True, eq=False)
class Belief:
    """RBPF information state: intents (x, r, t), Kalman estimates (xhat, P), log-weights.

    Construction validates shapes, finiteness, r, t > 0, every P_j symmetric positive definite
    and that not all log-weights are −inf (method.md §1). The observer builds its outputs through
    :meth:`trusted`, which skips the checks on the hot path.
    """

    x: np.ndarray
    r: np.ndarray
    t: np.ndarray
    xhat: np.ndarray
    P: np.ndarray
    logw: np.ndarray

    def __post_init__(self) -> None:
        arrays = {}
        for name in _FIELDS:
            try:
                arrays[name] = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise ParameterError.of(
                    f"belief.{name}", getattr(self, name), "a real array"
                ) from None
        x = arrays["x"]
        if x.ndim != 2 or x.shape[1] not in (2, 3) or x.shape[0] < 1:
            raise ParameterError(
                f"belief.x has shape {x.shape}: an array of shape (N, n), N >= 1, n in (2, 3)"
                " is accepted",
                "belief.x",
            )
        N, n = x.shape
        want = {"r": (N,), "t": (N,), "xhat": (N, n), "P": (N, n, n), "logw": (N,)}
        for name, shape in want.items():
            if arrays[name].shape != shape:
                raise ParameterError(
                    f"belief.{name} has shape {arrays[name].shape}: shape {shape} is accepted"
                    f" (N = {N}, n = {n} from belief.x)",
                    f"belief.{name}",
                )
        for name in ("x", "r", "t", "xhat", "P"):
            if not np.all(np.isfinite(arrays[name])):
                raise ParameterError(f"belief.{name} has non-finite values: finite only", name)
        lw = arrays["logw"]
        if np.any(np.isnan(lw)) or np.any(lw == np.inf):
            raise ParameterError("belief.logw has NaN or +inf: finite values or -inf", "logw")
        if not np.any(np.isfinite(lw)):
            raise ParameterError("belief.logw is -inf everywhere: some weight must be > 0", "logw")
        for name in ("r", "t"):
            if np.any(arrays[name] <= 0):
                j = int(np.argmax(arrays[name] <= 0))
                raise ParameterError.of(f"belief.{name}[{j}]", float(arrays[name][j]), "> 0")
        P = arrays["P"]
        asym = np.abs(P - np.swapaxes(P, 1, 2)).max(axis=(1, 2))
        scale = np.abs(P).max(axis=(1, 2))
        bad = asym > 1e-9 * np.maximum(scale, 1e-300)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise ParameterError(f"belief.P[{j}] is not symmetric: SPD matrices only", "P")
        eig_min = np.linalg.eigvalsh(P)[:, 0]
        if np.any(eig_min <= 0):
            j = int(np.argmax(eig_min <= 0))
            raise ParameterError(
                f"belief.P[{j}] has eigenvalue {eig_min[j]:.3g}: positive definite only", "P"
            )
        for name, a in arrays.items():
            object.__setattr__(self, name, a)

    # ------------------------------------------------------------------ fast path
    @classmethod
    def trusted(cls, x, r, t, xhat, P, logw) -> Belief:
        """Build without validation (arrays must already be valid float64)."""
        b = object.__new__(cls)
        for name, a in zip(_FIELDS, (x, r, t, xhat, P, logw), strict=True):
            object.__setattr__(b, name, a)
        return b

    # ------------------------------------------------------------------ views
    @property
    def N(self) -> int:
        return self.x.shape[0]

    @property
    def n(self) -> int:
        return self.x.shape[1]

    @property
    def log_norm(self) -> float:
        """log Σ_j exp(logw_j)."""
        return float(logsumexp(self.logw))

    @property
    def logw_normalised(self) -> np.ndarray:
        return self.logw - self.log_norm

    @property
    def w(self) -> np.ndarray:
        """Normalised weights ω (sum to 1)."""
        return np.exp(self.logw_normalised)

    @property
    def support(self) -> np.ndarray:
        """Boolean mask of particles with w_j > 0."""
        return np.isfinite(self.logw)

    def copy(self) -> Belief:
        return Belief.trusted(*(getattr(self, f).copy() for f in _FIELDS))

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the ``.npz`` file of method.md §10.3."""
        np.savez(path, **{f: getattr(self, f) for f in _FIELDS})

    @classmethod
    def load(cls, path: str | Path) -> Belief:
        """Read and validate a belief ``.npz`` (method.md §10.3)."""
        p = Path(path)
        bad = npz_problem(p)
        if bad is not None:
            raise ParameterError(f"belief file {str(p)!r}: {bad}", "belief")
        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [f for f in _FIELDS if f not in data.files]
                if missing:
                    raise ParameterError(
                        f"belief file {str(p)!r} lacks array {missing[0]!r}: it needs "
                        + ", ".join(_FIELDS),
                        "belief",
                    )
                arrays = {f: data[f] for f in _FIELDS}
        except ParameterError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise ParameterError(f"belief file {str(p)!r} cannot be read as .npz: {e}") from None
        try:
            return cls(**arrays)
        except ParameterError as e:
            raise ParameterError(f"belief file {str(p)!r}: {e}", e.field) from None

    # ------------------------------------------------------------------ initial belief
    @classmethod
    def initial(cls, sc: Scenario, y0: np.ndarray, rng: np.random.Generator) -> Belief:
        """Initial belief (paper §2): θ_j ~ π, w_j = 1/N, x̂_j = y0, P_j = P0."""
        n, N = sc.n, sc.observer.N
        y0 = np.asarray(y0, dtype=np.float64)
        if y0.shape != (n,) or not np.all(np.isfinite(y0)):
            raise ParameterError.of("y0", y0.tolist(), f"a finite point of {n} coordinates")
        if not isinstance(rng, np.random.Generator):
            raise ParameterError.of("rng", rng, "a numpy.random.Generator")
        x, r, t = sc.domain.sample(rng, N)
        xhat = np.broadcast_to(y0, (N, n)).copy()
        P = np.broadcast_to(sc.observer.P0, (N, n, n)).copy()
        logw = np.full(N, -np.log(N))
        return cls.trusted(x, r, t, xhat, P, logw)
