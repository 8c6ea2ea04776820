"""sharp_cells: lower bounds of b♯ on cells, as :func:`pcbfopt.pcbf.certify.certify_ball`'s
branch and bound evaluates them, for the searches that pair them with another bound per cell
(:mod:`pcbfopt.pcbf.drop_ball`, the cover search of :mod:`pcbfopt.pcbf.tight`), and the
:class:`~pcbfopt.pcbf.certify.Certificate` such a cover of cells gives a ball (method.md §6.3).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt._compiled import kernels
from pcbfopt.leakage.bounds import bounds_from_log_S
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import Prediction
from pcbfopt.pcbf.certify import (
    _BATCH_ELEMS,
    _CHANNELS,
    _ROUND,
    Certificate,
    _cell_bounds,
    _channels,
    _Cloud,
)
from pcbfopt.pcbf.sharp import barrier_sharp

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario


#: Lowest cells whose centres give a cover's certificate its upper value.
_CERT_POINTS = 16


class _SharpCells:
    """Lower bounds of b♯ on cells [lo, hi] ∩ B(0, R) (centred on c), as :func:`certify_ball`'s
    branch and bound evaluates them, in chunks: for the searches that pair them with another
    bound per cell (:mod:`pcbfopt.pcbf.drop_ball`, :mod:`pcbfopt.pcbf.tight`)."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray, R: float,
                 kind: str, eps: float) -> None:
        self.cl = _Cloud(z, pred, sc, c, R, _channels(kind), eps)
        self.R, self.kind, self.gamma = R, kind, sc.privacy.gamma
        self.consts = bounds_from_log_S({k: 0.0 for k in _CHANNELS}, sc.n, sc.observer.sigma_x)
        self.per = max(1, _BATCH_ELEMS // max(1, self.cl.N * sc.n))
        self.engine = "numba" if kernels("certify") is not None else "fast"

    def certificate(self, z: Belief, pred: Prediction, sc: Scenario, c: np.ndarray, r: float,
                    lo: np.ndarray, hi: np.ndarray, lb: np.ndarray, tol: float, cells: int,
                    t0: float) -> Certificate:
        """The Certificate of B(c, r), r ≤ R, from cells [lo, hi] that cover it with their
        bounds ``lb`` (each valid on its part of B(0, R), so on its part of the smaller ball):
        L their least, the upper value the least b♯ at the centres of the lowest cells
        (projected into the ball)."""
        low = np.argsort(lb, kind="stable")[:_CERT_POINTS]
        Y = 0.5 * (lo[low] + hi[low])
        ny = np.linalg.norm(Y, axis=1)
        Y = c + np.where((ny > r)[:, None], Y * (r / np.maximum(ny, 1e-300))[:, None], Y)
        bs = np.atleast_1d(barrier_sharp(z, pred, Y, sc, kind=self.kind))
        j = int(np.argmin(bs))
        y_min, upper = Y[j], float(bs[j])
        L = min(float(lb[low[0]]), upper)
        L -= _ROUND * (1.0 + abs(L))
        cl = self.cl
        return Certificate(
            lower_bound=L, upper_bound=upper, y_min=y_min, gap=upper - L, cells=cells,
            seconds=time.perf_counter() - t0, converged=bool(upper - L <= tol), center=c,
            radius=r, kind=self.kind, tol=tol, particles=cl.N,
            pruned=float(max(math.log1p(v) for v in cl.rho)),
            extra={"merged": cl.merged, "live": int(lb.size), "decided": True, "cut": False})

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        per = self.per
        return np.concatenate([
            _cell_bounds(self.cl, lo[k0:k0 + per], hi[k0:k0 + per], self.R, self.kind,
                         self.consts, self.gamma, engine=self.engine)[0]
            for k0 in range(0, lo.shape[0], per)])
