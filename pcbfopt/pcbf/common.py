"""What every certificate module shares: the modes, the terms of the sound bound, and the
validation of (scenario, belief, prediction, points) done before any work (method.md §1, §4)."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    KINDS,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
)

if TYPE_CHECKING:
    from pcbfopt.scenario import Scenario

__all__ = ["MODES", "TERMS", "bound_kind"]

#: Certificate modes (method.md §4).
MODES = ("sound", "paper")
#: Terms of the sound bound, in the order that breaks ties (method.md §4.8, Δ_r).
TERMS = ("joint", "x", "r", "t")
_CH = {"x": 0, "r": 1, "t": 2, "joint": 3}  # rows of leakage.log_kernel_matrix
_CHUNK_BYTES = 64 * 2**20


# ============================================================================ validation
def _check_scenario(sc: object) -> None:
    from pcbfopt.scenario import Scenario

    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario")


def _check_mode(sc: Scenario, mode: object) -> str:
    if mode is None:
        return sc.privacy.mode
    if mode not in MODES:
        raise ParameterError.of("mode", mode, "None or one of " + ", ".join(map(repr, MODES)))
    return mode


def _check_zp(z: object, pred: object, sc: Scenario) -> None:
    _check_scenario(sc)
    if not isinstance(z, Belief):
        raise ParameterError.of("z", type(z).__name__, "a pcbfopt.Belief")
    if z.n != sc.n:
        raise ParameterError.of("z.n", z.n, f"the scenario's n = {sc.n}")
    if not isinstance(pred, Prediction):
        raise ParameterError.of("pred", type(pred).__name__, "a pcbfopt.Prediction (predict())")
    N, n = z.N, z.n
    for name, arr, shape in (
        ("pred.a", pred.a, (N, n)),
        ("pred.M", pred.M, (N, n, n)),
        ("pred.c", pred.c, (N,)),
    ):
        if np.shape(arr) != shape:
            raise ParameterError(
                f"{name} has shape {np.shape(arr)}: shape {shape} (the belief's N, n) is accepted",
                name,
            )
    if not pred.from_predict:
        _check_curvature(pred, z)


def _check_curvature(pred: Prediction, z: Belief) -> None:
    """A prediction not made by ``predict``: finite a, M, c and every M_j (w_j > 0) symmetric
    positive semidefinite — the branch and bound's pruning (the quadratic ½ vᵀM_j v ≥ 0 of
    ℓ_j's remainder) and Lemma 1's increment assume M_j ⪰ 0 (ℓ_j a concave Gaussian log-density).
    Tolerance: 1e-10 of the largest |entry| of M_j."""
    s = z.support
    M = np.asarray(pred.M, dtype=np.float64)[s]
    for name, arr in (("pred.a", np.asarray(pred.a)[s]), ("pred.M", M),
                      ("pred.c", np.asarray(pred.c)[s])):
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"{name} has non-finite values at particles with w > 0: "
                                 "finite only", name)
    scale = np.abs(M).max(axis=(1, 2)) if M.size else np.zeros(0)
    asym = np.abs(M - np.swapaxes(M, 1, 2)).max(axis=(1, 2)) if M.size else np.zeros(0)
    bad = np.flatnonzero(asym > 1e-10 * scale)
    if bad.size:
        j = int(np.flatnonzero(s)[bad[0]])
        raise ParameterError(f"pred.M[{j}] is not symmetric: symmetric positive semidefinite "
                             "curvatures (as predict() gives) are accepted", "pred.M")
    lam = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))[:, 0] if M.size else scale
    bad = np.flatnonzero(lam < -1e-10 * scale)
    if bad.size:
        j = int(np.flatnonzero(s)[bad[0]])
        raise ParameterError(f"pred.M[{j}] is indefinite (least eigenvalue {lam[bad[0]]:.6g}): "
                             "symmetric positive semidefinite curvatures (as predict() gives) "
                             "are accepted", "pred.M")


def _check_points(name: str, v: object, n: int) -> tuple[np.ndarray, bool]:
    """y of shape (n,) or (K, n); returns (array (K, n), was_single)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, f"a point ({n},) or a batch (K, {n})") from None
    if a.ndim == 1 and a.shape == (n,):
        single = True
        a = a[None, :]
    elif a.ndim == 2 and a.shape[1] == n and a.shape[0] >= 1:
        single = False
    else:
        raise ParameterError(
            f"{name} has shape {a.shape}: a point ({n},) or a batch (K, {n}) is accepted", name
        )
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} contains non-finite values: finite numbers only", name)
    return a, single


def _check_real(name: str, v: object, accepted: str, lo: float = -math.inf) -> float:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, accepted) from None
    if isinstance(v, bool) or not math.isfinite(f) or f < lo:
        raise ParameterError.of(name, v, accepted)
    return f


def _check_unit(name: str, v: object) -> float:
    f = _check_real(name, v, "a number in the open interval (0, 1)")
    if not 0.0 < f < 1.0:
        raise ParameterError.of(name, v, "a number in the open interval (0, 1)")
    return f


def bound_kind(sc: Scenario, mode: str | None = None, bound: str | None = None) -> str:
    """The lower-bound kind of the barrier b(z) = H_lower(z) − γ for a mode (method.md §3).

    ``bound`` if given; else the scenario's ``privacy.bound`` — except that when ``mode``
    overrides the scenario's mode and the scenario's bound is its mode's default, the new mode's
    default is taken ("paper" for mode paper, "sound" for mode sound).
    """
    _check_scenario(sc)
    mode = _check_mode(sc, mode)
    if bound is not None:
        if bound not in KINDS:
            raise ParameterError.of("bound", bound, "None or one of " + ", ".join(map(repr, KINDS)))
        return bound
    pv = sc.privacy
    if pv.bound is None:  # Privacy.__post_init__ sets it (to the mode when not given)
        raise RuntimeError("privacy.bound is None: the Privacy was not initialised")
    if mode != pv.mode and pv.bound == pv.mode:
        return mode
    return pv.bound


# ============================================================================ deadlines
class RoundSizer:
    """How many parent cells one round of a cell search splits (the branch and bounds of
    :mod:`pcbfopt.pcbf.drop_ball` and :mod:`pcbfopt.pcbf.jitter_ball`).

    Without a deadline: ``cap``. Under one (a ``time.perf_counter()`` value), the clock is looked
    at between rounds, so a round must not run far past it: the first round splits ``first``
    parents; every later one as many as half the time left allows at the cost per parent of the
    round before (:meth:`record`), between 1 and ``cap``. A round overruns the deadline by
    about its own estimate's error at most, and a deadline far away leaves the rounds as large
    as without one (small rounds pay a round's fixed costs — the upper values' pointwise
    evaluations — per few cells: a fixed 16 made such a search 1.5–2× slower).
    """

    __slots__ = ("deadline", "cap", "first", "rate")

    def __init__(self, deadline: float | None, cap: int = 64, first: int = 16) -> None:
        self.deadline, self.cap, self.first = deadline, cap, first
        self.rate: float | None = None  # seconds a parent took in the last round

    def parents(self) -> int:
        if self.deadline is None:
            return self.cap
        if self.rate is None:
            return self.first
        left = self.deadline - time.perf_counter()
        return int(max(1, min(self.cap, 0.5 * left / max(self.rate, 1e-9))))

    def record(self, parents: int, seconds: float) -> None:
        """The last round split ``parents`` parents in ``seconds``."""
        if parents > 0:
            self.rate = seconds / parents
