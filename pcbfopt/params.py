"""Parameters of the problem (method.md §1.3) and their validation.

Every dataclass validates itself on construction and raises :class:`ParameterError` naming the
field, the value and what is accepted, before any work is done. Use :func:`dataclasses.replace`
to derive a changed copy (it validates again).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError

__all__ = [
    "IntentDomain",
    "Intent",
    "AgentParams",
    "Envelope",
    "ObserverParams",
    "PrivacyParams",
    "SolverParams",
    "SimulateParams",
    "lambda_gain",
    "check_choice",
    "check_count",
    "check_positive",
    "check_finite_array",
    "check_point",
    "check_spd",
    "npz_problem",
]


# --------------------------------------------------------------------------- validation helpers
def check_positive(name: str, value: float, *, strict: bool = True) -> float:
    """Return ``float(value)`` if it is finite and > 0 (``>= 0`` if not strict)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError.of(name, value, "a real number") from None
    ok = math.isfinite(v) and (v > 0 if strict else v >= 0)
    if not ok:
        raise ParameterError.of(name, value, "a finite number " + ("> 0" if strict else ">= 0"))
    return v


#: What a step returns when its time budget is spent before anything is certified:
#: "previous" (the previous step's certified input if still feasible, else as "track"),
#: "track" (the tracking input u_t) or "none" (no input).
BUDGET_FALLBACKS = ("previous", "track", "none")


def check_time_budget(name: str, value: Any) -> float:
    """A time budget in seconds: a finite number > 0 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ParameterError.of(name, value, "a finite number of seconds > 0")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ParameterError.of(name, value, "a finite number of seconds > 0")
    return v


def check_unit_open(name: str, value: float) -> float:
    """Return ``float(value)`` if 0 < value < 1."""
    v = check_positive(name, value)
    if not v < 1:
        raise ParameterError.of(name, value, "a number in the open interval (0, 1)")
    return v


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``choices``."""
    if value not in choices:
        raise ParameterError.of(name, value, "one of " + ", ".join(repr(c) for c in choices))
    return value


def check_finite_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a float64 array of ``shape`` (None = any length), all finite."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, value, f"a real array of shape {shape}") from None
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=False)
    ):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ParameterError(
            f"{name} has shape {a.shape}: an array of shape {want} is accepted", field=name
        )
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} contains non-finite values: finite numbers only", name)
    return a


def check_point(name: str, value: Any, n: int) -> np.ndarray:
    """Return ``value`` as a finite float64 point of ℝⁿ, shape (n,)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError.of(name, value, f"a finite point of {n} coordinates") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ParameterError.of(name, a.tolist(), f"a finite point of {n} coordinates")
    return a


def check_spd(name: str, value: Any, n: int) -> np.ndarray:
    """Return ``value`` as a symmetric positive definite (n, n) float64 matrix."""
    a = check_finite_array(name, value, (n, n))
    if not np.allclose(a, a.T, rtol=1e-10, atol=1e-12 * max(1.0, float(np.abs(a).max()))):
        raise ParameterError(f"{name} = {a.tolist()}: a symmetric matrix is accepted", name)
    if np.linalg.eigvalsh(a)[0] <= 0:
        raise ParameterError(f"{name} = {a.tolist()}: a positive definite matrix is accepted", name)
    return 0.5 * (a + a.T)


def npz_problem(path: Any) -> str | None:
    """Why ``path`` cannot be an ``.npz`` file (``"no such file"``, ``"not an .npz file"``), or
    None. An ``.npz`` is a zip archive; numpy's own error for anything else reads "contains
    pickled (object) data", which misleads."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except FileNotFoundError:
        return "no such file"
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if head[:2] != b"PK":
        return "not an .npz file (an .npz is a zip archive of .npy arrays, as np.savez writes)"
    return None


def lambda_gain(r: np.ndarray | float, t: np.ndarray | float, dbar: float, R: float):
    """Observer-model gain λ(θ) = max(d̄ / r(θ), log(R / r(θ)) / t(θ)) (method.md §2, paper §2)."""
    r = np.asarray(r, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return np.maximum(dbar / r, np.log(R / r) / t)


# --------------------------------------------------------------------------- the intent model
@dataclass(frozen=True)
class IntentDomain:
    """Θ = R𝔹 × [r_min, r_max] × [t_min, t_max] and its prior π (paper §2, §3).

    π: x uniform in the ball R𝔹 of ℝⁿ, r ~ U[r_min, r_max], t ~ U[t_min, t_max].
    """

    n: int = 2
    R: float = 10.0
    r_min: float = 0.5
    r_max: float = 2.0
    t_min: float = 5.0
    t_max: float = 20.0

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or self.n not in (2, 3):
            raise ParameterError.of("domain.n", self.n, "2 or 3")
        object.__setattr__(self, "n", int(self.n))
        for name in ("R", "r_min", "r_max", "t_min", "t_max"):
            object.__setattr__(self, name, check_positive(f"domain.{name}", getattr(self, name)))
        if not self.r_min < self.r_max:
            raise ParameterError.of("domain.r_max", self.r_max, f"> r_min = {self.r_min}")
        if not self.t_min < self.t_max:
            raise ParameterError.of("domain.t_max", self.t_max, f"> t_min = {self.t_min}")

    def sample_x(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """Points uniform in the ball R𝔹 ⊂ ℝⁿ, shape (size, n)."""
        g = rng.standard_normal((size, self.n))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        rad = self.R * rng.random(size) ** (1.0 / self.n)
        return g * rad[:, None]

    def sample(
        self, rng: np.random.Generator, size: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw ``size`` intents from π: arrays x (size, n), r (size,), t (size,)."""
        if not isinstance(rng, np.random.Generator):
            raise ParameterError.of("rng", rng, "a numpy.random.Generator")
        x = self.sample_x(rng, size)
        r = rng.uniform(self.r_min, self.r_max, size)
        t = rng.uniform(self.t_min, self.t_max, size)
        return x, r, t

    def contains(self, x: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Boolean mask of intents inside Θ."""
        inside = np.linalg.norm(np.atleast_2d(x), axis=-1) <= self.R * (1 + 1e-12)
        return (
            inside & (r >= self.r_min) & (r <= self.r_max) & (t >= self.t_min) & (t <= self.t_max)
        )


@dataclass(frozen=True)
class Intent:
    """An intent θ = (x, r, t): goal centre, goal radius, arrival time."""

    x: np.ndarray
    r: float
    t: float

    def __post_init__(self) -> None:
        x = np.asarray(self.x, dtype=np.float64)
        if x.ndim != 1 or x.shape[0] not in (2, 3) or not np.all(np.isfinite(x)):
            raise ParameterError.of("task.goal", self.x, "a finite list of 2 or 3 numbers")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "r", check_positive("task.radius", self.r))
        object.__setattr__(self, "t", check_positive("task.time", self.t))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Intent):
            return NotImplemented
        return bool(np.array_equal(self.x, other.x)) and self.r == other.r and self.t == other.t

    def __hash__(self) -> int:
        return hash((tuple(self.x), self.r, self.t))


# --------------------------------------------------------------------------- agent and task
DISTURBANCES = ("uniform", "none", "worst")
REFERENCES = ("line", "compliant")


@dataclass(frozen=True)
class AgentParams:
    """The agent ẋ ∈ u + d̄𝔹 sampled every Δt (paper eq. dynamics)."""

    x0: np.ndarray = field(default_factory=lambda: np.array([-4.0, -3.0]))
    dbar: float = 0.1
    dt: float = 0.1
    disturbance: str = "uniform"

    def __post_init__(self) -> None:
        x0 = np.asarray(self.x0, dtype=np.float64)
        if x0.ndim != 1 or x0.shape[0] not in (2, 3) or not np.all(np.isfinite(x0)):
            raise ParameterError.of("agent.x0", self.x0, "a finite list of 2 or 3 numbers")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "dbar", check_positive("agent.dbar", self.dbar))
        object.__setattr__(self, "dt", check_positive("agent.dt", self.dt))
        check_choice("agent.disturbance", self.disturbance, DISTURBANCES)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AgentParams):
            return NotImplemented
        return bool(np.array_equal(self.x0, other.x0)) and (
            self.dbar,
            self.dt,
            self.disturbance,
        ) == (other.dbar, other.dt, other.disturbance)

    __hash__ = None  # type: ignore[assignment]


ENVELOPE_KINDS = ("linear", "power")


@dataclass(frozen=True)
class Envelope:
    """Tracking envelope ϱ(t) (method.md §10.1), non-decreasing, ϱ(t*) = r*, held at r* after t*.

    linear: ϱ(t) = rho0 + (r* − rho0) t/t*; power: ϱ(t) = rho0 + (r* − rho0)(t/t*)^exponent.
    """

    r_star: float
    t_star: float
    kind: str = "linear"
    rho0: float = 0.2
    exponent: float = 1.0

    def __post_init__(self) -> None:
        check_choice("task.envelope.kind", self.kind, ENVELOPE_KINDS)
        object.__setattr__(self, "r_star", check_positive("task.radius", self.r_star))
        object.__setattr__(self, "t_star", check_positive("task.time", self.t_star))
        object.__setattr__(
            self, "rho0", check_positive("task.envelope.rho0", self.rho0, strict=False)
        )
        object.__setattr__(
            self, "exponent", check_positive("task.envelope.exponent", self.exponent)
        )
        if not self.rho0 < self.r_star:
            raise ParameterError.of(
                "task.envelope.rho0", self.rho0, f"0 <= rho0 < task.radius = {self.r_star}"
            )

    def __call__(self, t: float | np.ndarray) -> float | np.ndarray:
        s = np.clip(np.asarray(t, dtype=np.float64) / self.t_star, 0.0, 1.0)
        p = 1.0 if self.kind == "linear" else self.exponent
        out = self.rho0 + (self.r_star - self.rho0) * s**p
        return float(out) if np.ndim(out) == 0 else out


# --------------------------------------------------------------------------- observer
FILTERS = ("consistent", "paper")
RESAMPLINGS = ("paper", "systematic")


@dataclass(frozen=True)
class ObserverParams:
    """The observer's RBPF (method.md §2) and its intent representation q_θ (method.md §3)."""

    n: int
    N: int = 1000
    N0: int = 500
    sigma: float = 1.0
    # None is accepted and replaced in __post_init__ (the observer's defaults): once built,
    # the parameters always have both matrices
    Delta: np.ndarray = None  # type: ignore[assignment]
    P0: np.ndarray = None  # type: ignore[assignment]
    sigma_x: float = 1.0
    sigma_r: float = 0.5
    sigma_t: float = 0.5
    filter: str = "consistent"
    resampling: str = "paper"
    jitter: float = 0.0
    fresh: float = 0.0

    def __post_init__(self) -> None:
        n = self.n
        for name in ("N", "N0"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ParameterError.of(f"observer.{name}", v, "an integer >= 1")
            object.__setattr__(self, name, int(v))
        if not 1 <= self.N0 <= self.N:
            raise ParameterError.of("observer.N0", self.N0, f"1 <= N0 <= N = {self.N}")
        for name in ("sigma", "sigma_x", "sigma_r", "sigma_t"):
            object.__setattr__(self, name, check_positive(f"observer.{name}", getattr(self, name)))
        Delta = 0.05**2 * np.eye(n) if self.Delta is None else self.Delta
        object.__setattr__(self, "Delta", check_spd("observer.Delta", Delta, n))
        P0 = self.Delta if self.P0 is None else self.P0
        object.__setattr__(self, "P0", check_spd("observer.P0", P0, n))
        check_choice("observer.filter", self.filter, FILTERS)
        check_choice("observer.resampling", self.resampling, RESAMPLINGS)
        object.__setattr__(
            self, "jitter", check_positive("observer.jitter", self.jitter, strict=False)
        )
        fresh = check_positive("observer.fresh", self.fresh, strict=False)
        if not fresh < 1:
            raise ParameterError.of("observer.fresh", self.fresh, "a fraction in [0, 1)")
        object.__setattr__(self, "fresh", fresh)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObserverParams):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f), getattr(other, f)) for f in self.__dataclass_fields__
        )

    __hash__ = None  # type: ignore[assignment]


# --------------------------------------------------------------------------- privacy, solver
MODES = ("sound", "paper")
BOUNDS = ("sound", "joint", "paper")
#: The privacy constraints of the step program (method.md §5, §6).
PRIVACIES = ("certified", "linearised", "tight", "sampled")
#: Centres of the tight ball (method.md §6): ȳ, or the envelope ball's point nearest p(u_nom).
CENTRES = ("chebyshev", "nominal")
#: Laws of d in the sampled mode's draws (method.md §6).
SAMPLED_DISTURBANCES = ("uniform", "worst")


def check_count(name: str, value: Any, lo: int = 1) -> int:
    """Return ``int(value)`` if it is an integer (not a bool) ≥ ``lo``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) < lo:
        raise ParameterError.of(name, value, f"an integer >= {lo}")
    return int(value)


#: Values of ``privacy.resampling_bound``.
RESAMPLING_BOUND_SETTINGS = ("auto", "none", "lemma2", "systematic", "jitter")


@dataclass(frozen=True)
class PrivacyParams:
    """Barrier, PCBF and step-program options (method.md §3, §4, §5, §10.1, §6 ``[privacy]``).

    privacy "certified" / "linearised" (method.md §5), "tight" / "sampled" (method.md §6). The
    method.md §6 options: ``centre`` of the tight ball ("chebyshev" ȳ or "nominal", the envelope
    ball's point nearest p(u_nom)); the sampled mode's ``samples`` K (rows), ``verify_draws`` M
    (each check), ``confidence`` 1 − ε (overall, each check at 1 − ε/R), ``rounds`` R and the law of
    d in its draws, ``disturbance`` ("uniform" in d̄𝔹 or "worst").
    """

    mode: str = "sound"
    bound: str | None = None
    gamma: float = 0.0
    alpha: float = 0.5
    beta: float | None = None
    budget: str = "alpha"
    delta1: float = 0.01
    delta2: float = 0.01
    privacy: str = "linearised"
    objective: str = "track"
    family: str = "free"
    margin: str = "nominal"
    u_max: float | None = None
    centre: str = "chebyshev"
    samples: int = 200
    verify_draws: int = 500
    confidence: float = 0.99
    rounds: int = 3
    disturbance: str = "uniform"
    #: the bound on the resampling's drop: "auto" (jitter > 0: "jitter", the jittered bound of
    #: pcbf.jitter; else "systematic" / "lemma2" by the scheme), or one forced; "none": the
    #: drop is left uncertified wherever resampling can trigger
    resampling_bound: str = "auto"

    def __post_init__(self) -> None:
        check_choice("privacy.mode", self.mode, MODES)
        if self.bound is None:
            object.__setattr__(self, "bound", self.mode)
        check_choice("privacy.bound", self.bound, BOUNDS)
        object.__setattr__(self, "gamma", check_positive("privacy.gamma", self.gamma, strict=False))
        a = check_positive("privacy.alpha", self.alpha, strict=False)
        if not a < 1:
            raise ParameterError.of("privacy.alpha", self.alpha, "0 <= alpha < 1")
        object.__setattr__(self, "alpha", a)
        if self.beta is not None:
            object.__setattr__(self, "beta", check_positive("privacy.beta", self.beta))
        check_choice("privacy.budget", self.budget, ("alpha", "beta"))
        if self.budget == "beta" and self.beta is None:
            raise ParameterError.of("privacy.beta", None, 'a number > 0 when budget = "beta"')
        object.__setattr__(self, "delta1", check_unit_open("privacy.delta1", self.delta1))
        object.__setattr__(self, "delta2", check_unit_open("privacy.delta2", self.delta2))
        check_choice("privacy.privacy", self.privacy, PRIVACIES)
        check_choice("privacy.objective", self.objective, ("track", "privacy"))
        check_choice("privacy.family", self.family, ("free", "interpolation"))
        check_choice("privacy.margin", self.margin, ("nominal", "robust"))
        if self.u_max is not None:
            object.__setattr__(self, "u_max", check_positive("privacy.u_max", self.u_max))
        check_choice("privacy.centre", self.centre, CENTRES)
        for name in ("samples", "verify_draws", "rounds"):
            object.__setattr__(self, name, check_count(f"privacy.{name}", getattr(self, name)))
        object.__setattr__(self, "confidence",
                           check_unit_open("privacy.confidence", self.confidence))
        check_choice("privacy.disturbance", self.disturbance, SAMPLED_DISTURBANCES)
        check_choice("privacy.resampling_bound", self.resampling_bound, RESAMPLING_BOUND_SETTINGS)


@dataclass(frozen=True)
class SolverParams:
    """Backend choice and its settings (``[solver]``); ``time_budget`` the seconds a step may
    take (None: no deadline) and ``budget_fallback`` what a step returns when nothing is
    certified in time (:data:`BUDGET_FALLBACKS`, see :func:`pcbfopt.solve_step`)."""

    backend: str = "clarabel"
    facets: int = 32
    settings: dict = field(default_factory=dict)
    time_budget: float | None = None
    budget_fallback: str = "previous"

    def __post_init__(self) -> None:
        if not isinstance(self.backend, str) or not self.backend:
            raise ParameterError.of("solver.backend", self.backend, "a backend name")
        if isinstance(self.facets, bool) or not isinstance(self.facets, int) or self.facets < 3:
            raise ParameterError.of("solver.facets", self.facets, "an integer >= 3")
        if not isinstance(self.settings, dict):
            raise ParameterError.of("solver.settings", self.settings, "a table of settings")
        if self.time_budget is not None:
            object.__setattr__(self, "time_budget",
                               check_time_budget("solver.time_budget", self.time_budget))
        check_choice("solver.budget_fallback", self.budget_fallback, BUDGET_FALLBACKS)

    __hash__ = None  # type: ignore[assignment]


CONTROLLERS = ("program", "track", "compliant", "obfuscate")


@dataclass(frozen=True)
class SimulateParams:
    """Closed-loop options (``[simulate]``, method.md §9). ``horizon`` None means t* + 2."""

    controller: str = "program"
    horizon: float | None = None
    observer_model: str = "exact"
    fallback: str = "track"
    exact_kl_every: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice("simulate.controller", self.controller, CONTROLLERS)
        if self.horizon is not None:
            object.__setattr__(self, "horizon", check_positive("simulate.horizon", self.horizon))
        check_choice("simulate.observer_model", self.observer_model, ("exact", "proxy"))
        check_choice("simulate.fallback", self.fallback, ("track", "max_mu"))
        k = self.exact_kl_every
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ParameterError.of("simulate.exact_kl_every", k, "an integer >= 0 (0 = never)")
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ParameterError.of("simulate.seed", s, "an integer >= 0")
