"""The closed loop: agent, observer and controller (method.md §9.1).

One run, step k = 0 … K−1 (K = round(horizon / Δt)):

1. the observer (and, in ``"proxy"`` mode, the agent's own copy of it) forms its prediction from
   z_k (paper §2 propagation step, method.md §2);
2. the controller chooses u_k from the agent's model of the observer (``"exact"``: the observer's
   own belief and prediction, the paper's setting; ``"proxy"``: an RBPF the agent runs itself);
3. the true agent moves, x_{k+1} = x_k + Δt (u_k + d_k) (paper eq. dynamics), with d_k uniform in
   d̄𝔹 (``"uniform"``), zero (``"none"``) or the direction that lowers the barrier most
   (``"worst"``: −d̄ ∇b♯/‖∇b♯‖ at the nominal next position, method.md §5's b♯);
4. the observer sees y_{k+1} = x_{k+1} + ξ, ξ ~ N(0, Δ), and updates and resamples.

Randomness comes from six independent streams spawned from ``numpy.random.SeedSequence(seed)``
(see :func:`streams`): ``"disturbance"`` (d_k), ``"noise"`` (ξ), ``"observer"`` (the observer's
initial particles, the paper filter's ξ draws and its resampling), ``"proxy"`` (the same for the
agent's proxy RBPF), ``"kl"`` (the Monte-Carlo samples of the exact KL) and ``"sampled"`` (the
draws of privacy "sampled", method.md §6.4: step j of the run draws from its own child
``spawn(K)[j]`` of that stream, so a step's draws do not depend on how many rounds earlier steps
took). Because the streams are
separate, ``"exact"`` and ``"proxy"`` runs differ only through the observer's randomness: with the
proxy seeded like the observer (``proxy_seed=streams(seed)["observer"]``) they are bit-for-bit
equal.

Every step is written to a CSV log as the run goes (one flushed row per step, see
:func:`log_columns`) and summarised by :func:`summarise`: time to inference, leakage over time,
goal reached by t*, envelope kept, fraction of feasible step programs, and whether (and when) the
observer froze.

The per-step claim of the privacy modes (method.md §6) can be checked from the log alone: row k
holds the event's ``level`` (α b(z_k) or b(z_k) − β; for privacy "tight" and "sampled" the level the
mode certified), ``event`` = [b(z_{k+1}) ≥ level] with b(z_{k+1}) the ``b`` of row k+1, and what
the mode claimed: ``certified`` (privacy "tight": a tight radius exists and the program was
solved; privacy "certified": the program was solved) or ``verified`` with ``p_hat``, ``p_lo``,
``draws``, ``failures``, ``rounds``, ``margin`` (privacy "sampled", the
:class:`~pcbfopt.pcbf.sampled.Verification` of the applied u_k) and ``tight_radius``.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.experiments.settings import OBSERVERS, SimulationSettings

# re-exported: the run summary lives in its own module
from pcbfopt.experiments.summary import (  # noqa: F401
    freeze_time,
    summarise,
    time_to_inference,
)
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import (
    Prediction,
    distinct_count,
    effective_sample_size,
    neff_distinct,
    predict,
    resample,
    update,
)
from pcbfopt.params import check_choice
from pcbfopt.scenario import Scenario

if TYPE_CHECKING:
    from pcbfopt.pcbf.step import Certificates

__all__ = [
    "STREAMS",
    "SimulationResult",
    "streams",
    "robust_observer",
    "simulate",
    "summarise",
    "time_to_inference",
    "freeze_time",
    "log_columns",
    "read_log",
    "uniform_ball",
]

STREAMS = ("disturbance", "noise", "observer", "proxy", "kl", "sampled")
"""Names of the independent random streams of one run, in spawn order."""

_BOUND_KINDS = ("sound", "joint", "paper")
_T = TypeVar("_T")
_TEXT_COLUMNS = ("status", "controller_used", "privacy", "outcome")


# --------------------------------------------------------------------------- randomness
def streams(seed: int | np.random.SeedSequence) -> dict[str, np.random.SeedSequence]:
    """The independent seed sequences of one run: ``SeedSequence(seed).spawn(6)``.

    Keys, in spawn order: ``"disturbance"``, ``"noise"``, ``"observer"``, ``"proxy"``, ``"kl"``,
    ``"sampled"`` (the sixth child came with privacy "sampled"; a child's spawn key is its index,
    so the first five are those of ``spawn(5)`` and older runs are unchanged).
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return dict(zip(STREAMS, ss.spawn(len(STREAMS)), strict=True))


def uniform_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """One point uniform in the ball radius·𝔹 ⊂ ℝⁿ (direction n+1 normals, radius U^{1/n})."""
    g = rng.standard_normal(n)
    nrm = float(np.linalg.norm(g))
    g = g / nrm if nrm > 0 else np.eye(n)[0]
    return radius * rng.random() ** (1.0 / n) * g


# --------------------------------------------------------------------------- observers
def robust_observer(sc: Scenario) -> Scenario:
    """``sc`` with an observer that cannot freeze (method.md §2.6 remedies, §9.1).

    Systematic resampling of all N by weight and Gaussian jitter of the copies' θ with standard
    deviation 0.1 × the prior's per coordinate.
    """
    return sc.with_(observer={"resampling": "systematic", "jitter": 0.1})


def paper_observer(sc: Scenario) -> Scenario:
    """``sc`` with the paper's resampling and no remedies (method.md §2: it can freeze)."""
    return sc.with_(observer={"resampling": "paper", "jitter": 0.0, "fresh": 0.0})


def _observer_scenario(sc: Scenario, observer: str | None) -> Scenario:
    if observer is None or observer == "scenario":
        return sc
    check_choice("observer", observer, OBSERVERS)
    return robust_observer(sc) if observer == "robust" else paper_observer(sc)


# --------------------------------------------------------------------------- the log
def log_columns(n: int, certify_modes: Sequence[str] = ()) -> list[str]:
    """Column names of the per-step CSV log for dimension ``n``.

    Row k describes time t_k = kΔt: the state (x_k, y_k, the observer's z_k and the update that
    produced it) and the decision taken at t_k (u_k, μ_k, feasibility, solver; empty on the last
    row). Per-coordinate columns are suffixed 0 … n−1.

    The claim columns (method.md §6; empty on the last row and where they do not apply):
    ``privacy`` the program's privacy constraint (empty for the baselines); ``level`` the event's
    level, ``event`` 1 iff b(z_{k+1}) ≥ level (b(z_{k+1}) is row k+1's ``b``); ``certified``
    (privacy "tight": radius not None and the program solved; "certified": solved);
    ``verified``, ``p_hat``, ``p_lo``, ``draws``, ``failures``, ``rounds``, ``margin``,
    ``bounded``, ``bound_tail`` (privacy "sampled": the check of the applied u_k; the draws its
    jittered bound decided and the η taken off p_lo for them); ``tight_radius`` ρ_tight
    (privacy "tight").

    The time columns of controller "program": ``time_used_s`` the whole step (certificates,
    search, solve; ``solve_time_s`` is the backend's call alone), ``budget_cut`` 1 when the time
    budget stopped the work, ``outcome`` what the step returned (complete, partial, previous,
    track, none: :class:`~pcbfopt.program.solution.Outcome`).
    """
    v = lambda name: [f"{name}{i}" for i in range(n)]  # noqa: E731
    cols = ["k", "t", *v("x"), *v("y"), *v("xref")]
    cols += ["track_err", "rho", "envelope_ok"]
    cols += ["b", "H_lower", "lb_sound", "lb_joint", "lb_paper", "H_upper", "b_sharp"]
    cols += ["exact_kl", "exact_kl_se"]
    cols += ["neff", "resampled", "distinct", "neff_distinct"]
    cols += [*v("goal_est"), "r_est", "t_est", "goal_err"]
    cols += [*v("u"), "mu", *v("d"), "controller_used", "feasible", "fallback"]
    cols += ["status", "solve_time_s", "mu_max", "time_used_s", "budget_cut", "outcome"]
    cols += ["privacy", "level", "event", "certified", "verified", "p_hat", "p_lo", "draws"]
    cols += ["failures", "rounds", "margin", "bounded", "bound_tail", "tight_radius"]
    for m in certify_modes:
        cols += [f"b_{m}", f"b_sharp_{m}", f"Delta_b_{m}", f"Delta_b_proof_{m}"]
        cols += [f"Delta_r_{m}", f"alpha_thm2_{m}"]
    cols += ["wall_s"]
    return cols


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, float | np.floating):
        return "" if math.isnan(v) else repr(float(v))
    return str(v)


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a CSV log written by :func:`simulate`: numeric columns as float arrays (empty = nan),
    ``status``, ``controller_used`` and ``privacy`` as string arrays."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in body]
        if name in _TEXT_COLUMNS:
            out[name] = np.array(col, dtype=object)
        else:
            out[name] = np.array([float(c) if c != "" else np.nan for c in col])
    return out


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, eq=False)
class SimulationResult:
    """One closed-loop run.

    Attributes
    ----------
    scenario : the scenario as run (with the chosen observer preset).
    controller, observer, observer_model : what was run ("observer" is the preset label).
    seed : the root seed of :func:`streams`.
    log : column name → array over rows k = 0 … K (see :func:`log_columns`).
    summary : :func:`summarise` of the log.
    belief : the observer's final belief z_K.
    snapshots : list of (t_k, Belief) at the requested snapshot times (for plots).
    wall_s : seconds the run took.
    """

    scenario: Scenario
    controller: str
    observer: str
    observer_model: str
    seed: int
    log: dict[str, np.ndarray]
    summary: dict[str, Any]
    belief: Belief
    snapshots: list[tuple[float, Belief]] = field(default_factory=list)
    wall_s: float = 0.0

    def column(self, name: str) -> np.ndarray:
        return self.log[name]

    def vector(self, name: str) -> np.ndarray:
        """A per-coordinate quantity as an (K+1, n) array, e.g. ``vector("x")``."""
        n = self.scenario.n
        return np.column_stack([self.log[f"{name}{i}"] for i in range(n)])


def _goal_estimate(z: Belief) -> tuple[np.ndarray, float, float]:
    """The observer's estimate of θ: weighted means of x_j, r_j, t_j."""
    w = z.w
    return w @ z.x, float(w @ z.r), float(w @ z.t)


def _bounds(z: Belief, sc: Scenario, upper: bool = True) -> dict[str, float]:
    """H_lower of every kind (one pass over the particles) and H̄ (method.md §3)."""
    from pcbfopt.leakage.bounds import bounds_from_log_S, log_S, upper_bound

    b = bounds_from_log_S(log_S(z, sc), sc.n, sc.observer.sigma_x)
    out = {k: float(b[k]) for k in _BOUND_KINDS}
    if upper:
        out["upper"] = float(upper_bound(z, sc))
    return out


def _kind(sc: Scenario) -> str:
    bound = sc.privacy.bound
    if bound is None:  # Privacy.__post_init__ sets it (to the mode when not given)
        raise ParameterError.of("privacy.bound", bound, "a bound kind (set by Privacy)")
    return bound


def _u_t(sc: Scenario, x: np.ndarray, t_next: float) -> np.ndarray:
    """u_t = (x_q(t_{k+1}) − x_k)/Δt (method.md §4)."""
    return (sc.reference(t_next) - x) / sc.dt


def _u_b(sc: Scenario, x: np.ndarray, t_next: float, ybar: np.ndarray | Sequence[float],
         mu: float) -> np.ndarray:
    """u_b(μ) = μ u_p + (1 − μ) u_t with u_p = (ȳ − x_k)/Δt (method.md §4, with the 1/Δt)."""
    return (mu * (np.asarray(ybar) - x) + (1.0 - mu) * (sc.reference(t_next) - x)) / sc.dt


def _certs(z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float,
           **kw: Any) -> Certificates:
    from pcbfopt.pcbf.step import certificates

    return certificates(z, pred, sc, x=x, t=t, **kw)


def _given(v: _T | None, name: str) -> _T:
    """A certificate the controller needs (``None``: not finite, where the step gives one)."""
    if v is None:
        raise TypeError(f"the step's certificates give no {name} (None: not finite)")
    return v


def _max_mu(certs: Certificates) -> float:
    """The largest feasible μ on the u_b family: min(μ_max, the μ-interval's hi)."""
    mu = float(_given(certs.mu_max, "mu_max"))
    iv = certs.mu_interval
    if iv is not None and iv[1] is not None and math.isfinite(iv[1]):
        mu = min(mu, float(iv[1]))
    return max(mu, 0.0)


def _check_start(start: Any, sc: Scenario) -> tuple[Belief, np.ndarray, float]:
    """Validate ``start = (z, x, t)`` of :func:`simulate` (before any work)."""
    from pcbfopt.params import check_point

    accepted = "a tuple (z: Belief, x: n numbers, t: a time >= 0)"
    if not isinstance(start, tuple | list) or len(start) != 3:
        raise ParameterError.of("start", type(start).__name__, accepted)
    z, x, t = start
    if not isinstance(z, Belief) or z.n != sc.n:
        raise ParameterError.of("start", type(z).__name__, f"{accepted} with z.n = {sc.n}")
    x = check_point("start x", x, sc.n)
    if isinstance(t, bool) or not isinstance(t, int | float | np.number) or not (
        math.isfinite(float(t)) and float(t) >= 0
    ):
        raise ParameterError.of("start t", t, "a finite time >= 0")
    return z, np.array(x, dtype=np.float64), float(t)


def _level(sc: Scenario, b: float) -> float:
    """The event's level for barrier value b = b(z_k): α b (budget "alpha") or b − β
    (method.md §6)."""
    pv = sc.privacy
    if pv.budget != "beta":
        return pv.alpha * b
    if pv.beta is None:  # Privacy.__post_init__ requires it with budget "beta"
        raise ParameterError.of("privacy.beta", None, 'a number > 0 when budget = "beta"')
    return b - float(pv.beta)


_CLAIM_KEYS = ("certified", "verified", "p_hat", "p_lo", "draws", "failures", "rounds", "margin",
               "bounded", "bound_tail", "tight_radius")


def _claim_row(pmode: str | None, level: float | None, event: bool | None) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(_CLAIM_KEYS)
    row.update(privacy=pmode or "", level=level, event=event)
    return row


def _solve_program(
    z: Belief, pred: Prediction, sc: Scenario, x: np.ndarray, t: float, pmode: str,
    seed: np.random.SeedSequence | None, level: float, previous: Any = None,
) -> tuple[Any, dict[str, Any], float]:
    """One step program with the scenario's privacy ``pmode``: (Solution, claim columns, level).

    Every mode through :func:`~pcbfopt.program.solve.solve_step`. ``"sampled"``: with
    ``rng=default_rng(seed)`` (it runs :func:`~pcbfopt.program.sampled.solve_sampled`); the
    claim is the Solution's ``verification`` and the level the one it checked. ``"tight"``:
    certified iff the program is solved and its ``tight.radius`` is not None, the level the tight
    ball's. ``"certified"``: certified iff solved. ``"linearised"``: no claim. ``previous``
    the previous step's Solution (the time budget's fallback, ``sc.solver``).
    """
    from pcbfopt.program.deadline import StepDeadline
    from pcbfopt.program.solve import solve_step

    deadline = StepDeadline(previous=previous)  # the scenario's budget and fallback
    if pmode == "sampled":
        sol = solve_step(z, pred, sc, x=x, t=t, rng=np.random.default_rng(seed),
                         deadline=deadline)
        assert sol.verification is not None  # solve_step checks every sampled answer
        ver = sol.verification.to_dict()
        claim: dict[str, Any] = {k: ver[k] for k in ("verified", "p_hat", "p_lo", "draws",
                                                     "failures", "rounds", "margin", "bounded",
                                                     "bound_tail")}
        return sol, claim, float(ver["level"])
    sol = solve_step(z, pred, sc, x=x, t=t, deadline=deadline)
    solved = bool(sol.ok) and sol.u is not None
    claim = {}
    if pmode == "tight":
        ball = sol.tight
        radius = None if ball is None else ball.radius
        claim = {"certified": solved and radius is not None, "tight_radius": radius}
        if ball is not None and ball.level is not None:
            level = float(ball.level)
    elif pmode == "certified":
        claim = {"certified": solved}
    return sol, claim, level


def _worst_direction(z: Belief, pred: Prediction, sc: Scenario, p: np.ndarray) -> np.ndarray:
    """Unit direction that lowers b♯ most at the nominal next position p: −∇b♯(p)/‖∇b♯(p)‖."""
    from pcbfopt.pcbf.sharp import barrier_sharp_gradient

    g = np.asarray(barrier_sharp_gradient(z, pred, p, sc), dtype=np.float64)
    nrm = float(np.linalg.norm(g))
    if not math.isfinite(nrm) or nrm == 0.0:
        return np.zeros(sc.n)
    return -g / nrm


# --------------------------------------------------------------------------- the loop
def simulate(
    sc: Scenario,
    settings: SimulationSettings | None = None,
    *,
    start: tuple[Belief, np.ndarray, float] | None = None,
    certify_modes: Sequence[str] = (),
    snapshot_times: Sequence[float] = (),
    log_path: str | Path | None = None,
    progress: bool = False,
    callback: Callable[[dict], None] | None = None,
) -> SimulationResult:
    """Run the agent against the observer in closed loop (method.md §9.1).

    Parameters
    ----------
    sc : the scenario; its ``[simulate]`` table (and ``[privacy]``, ``[solver]``, ``[agent]``)
        gives the defaults of the settings.
    settings : what the run runs (:class:`~pcbfopt.experiments.settings.SimulationSettings`:
        controller, observer and the agent's model of it, privacy mode, backend, time budget,
        disturbance, fallback, μ, horizon, seeds, exact KL, tolerances); None: all the
        scenario's. Privacy "sampled" solves with
        :func:`pcbfopt.program.sampled.solve_sampled` (through ``solve_step(..., rng=)``; the
        scenario's samples, verify_draws, confidence, rounds and disturbance; step j's draws
        from the ``"sampled"`` stream's child j) and applies the last round's u whenever its
        program is feasible, verified or not (``verified`` says which); an infeasible program
        falls back as ``fallback`` says: ``"track"`` (u = u_t) or ``"max_mu"`` (u_b at the
        largest feasible μ, min(μ_max, the μ-interval's hi)); every such step is logged
        (``fallback = 1``). Privacy "tight" logs ``certified`` and ``tight_radius`` from
        ``Solution.tight``. A step whose time budget ran out before a certified answer applies
        the fallback the Solution carries (``sc.solver budget_fallback``; logged ``fallback =
        1`` and its ``outcome``; "none" falls back as ``fallback`` says).
    start : ``(z, x, t)``: start from the observer's belief z, the agent at x, at time t
        (rounded to a multiple of Δt) instead of the prior at x0, t = 0 — e.g. a snapshot of
        another run; the first row's y is NaN (not observed in this run). Rows are numbered
        k = round(t/Δt) … on, the horizon counts from t. Not with the proxy observer model.
    certify_modes : certificate modes ("sound", "paper") whose Δ_b (at the applied u_k, before
        y; at u_b(μ_k) for the controllers on the u_b family), the proof's A1 + (1−μ)B1 (mode
        paper) and Δ_r (at the realised z♯_k, after y) are logged with b and b♯ in that mode's
        bound kind: what the Monte-Carlo checks of Lemma 1, Lemma 2 and Theorem 2 need.
    snapshot_times : times at which to keep the observer's belief (for plots).
    log_path : CSV file written row by row while the run goes (flushed every step).
    progress : show a tqdm bar over the steps.
    callback : called with each row dict after it is written.

    Returns
    -------
    SimulationResult
        the log (rows k = k0 … k0 + K, k0 = 0 unless ``start``, :func:`log_columns`), its
        :func:`summarise` summary, the final
        belief and the snapshots. Everything but the timing columns ``wall_s``,
        ``time_used_s`` and ``solve_time_s`` is bit-for-bit reproducible from the seed (and,
        under a time budget, the steps the budget cut).

    Notes
    -----
    In ``"exact"`` mode the agent plans with the observer's own prediction (for
    ``filter="paper"`` including its ξ draws), which the observer then updates with; baselines
    (``track``, ``compliant``) never look at a model, so no proxy is run for them.
    """
    t_wall = time.perf_counter()
    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario")
    if settings is None:
        settings = SimulationSettings()
    elif not isinstance(settings, SimulationSettings):
        raise ParameterError.of("settings", type(settings).__name__,
                                "None or a SimulationSettings")
    s = settings
    sim = sc.simulate
    controller = sim.controller if s.controller is None else s.controller
    seed = sim.seed if s.seed is None else s.seed
    observer_label = "scenario" if s.observer is None else s.observer
    sc = _observer_scenario(sc, s.observer)
    observer_model = sim.observer_model if s.observer_model is None else s.observer_model
    disturbance = sc.agent.disturbance if s.disturbance is None else s.disturbance
    fallback = sim.fallback if s.fallback is None else s.fallback
    if s.time_budget is not None:
        from dataclasses import replace as _replace

        sc = sc.replace(solver=_replace(sc.solver, time_budget=s.time_budget))
    every = sim.exact_kl_every if s.exact_kl_every is None else s.exact_kl_every
    exact_kl_samples = s.exact_kl_samples
    H = sc.horizon if s.horizon is None else s.horizon
    K = int(round(H / sc.dt))
    if K < 1:
        raise ParameterError.of("horizon", H, f"at least one step dt = {sc.dt}")
    mu = s.mu
    privacy = s.privacy
    if privacy is not None and privacy != sc.privacy.privacy:
        sc = sc.with_(privacy={"privacy": privacy})
    pmode = sc.privacy.privacy if controller == "program" else None
    k0 = 0
    if start is not None:
        start_z, start_x, start_t = _check_start(start, sc)
        k0 = int(round(start_t / sc.dt))
        if observer_model == "proxy" and controller in ("program", "obfuscate"):
            raise ParameterError.of("start", "(z, x, t)", "the exact observer model "
                                    "(observer_model='exact') when a run starts from a state")
    certify_modes = tuple(certify_modes)
    for m in certify_modes:
        check_choice("certify_modes", m, ("sound", "paper"))
    for s_ in snapshot_times:
        if not (isinstance(s_, int | float) and math.isfinite(s_) and s_ >= 0):
            raise ParameterError.of("snapshot_times", list(snapshot_times), "times >= 0")
    if s.backend is not None:
        sc = sc.with_(solver={"backend": s.backend})
    proxy_seed = s.proxy_seed
    snap_k = sorted({min(k0 + K, int(round(s_ / sc.dt))) for s_ in snapshot_times})

    n, dt, dbar = sc.n, sc.dt, sc.dbar
    ss = streams(seed)
    rng_d = np.random.default_rng(ss["disturbance"])
    rng_xi = np.random.default_rng(ss["noise"])
    rng_obs = np.random.default_rng(ss["observer"])
    rng_kl = np.random.default_rng(ss["kl"])
    step_seeds = ss["sampled"].spawn(K) if pmode == "sampled" else []
    chol = np.linalg.cholesky(sc.Delta)
    use_proxy = observer_model == "proxy" and controller in ("program", "obfuscate")
    rng_px: np.random.Generator | None = None
    if use_proxy:
        rng_px = np.random.default_rng(ss["proxy"] if proxy_seed is None else proxy_seed)

    from pcbfopt.leakage.bounds import exact_kl

    if start is None:
        x = sc.agent.x0.copy()
        y = x + chol @ rng_xi.standard_normal(n)
        z = Belief.initial(sc, y, rng_obs)
    else:
        x, y, z = start_x.copy(), np.full(n, np.nan), start_z
    # the agent's proxy model of the observer (use_proxy: rng_px and zp are set)
    zp = Belief.initial(sc, y, rng_px) if rng_px is not None else None
    cols = log_columns(n, certify_modes)
    rows: list[dict[str, Any]] = []
    snapshots: list[tuple[float, Belief]] = []
    gamma = sc.privacy.gamma
    kind = _kind(sc)
    prev = {"neff": z.N, "resampled": False, "b_sharp": float("nan")}
    prev_sharp_modes: dict[str, float] = {}
    prev_sol: Any = None  # the previous step's Solution (the time budget's fallback)

    fh = None
    writer = None
    if log_path is not None:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        fh = open(log_path, "w", newline="")  # noqa: SIM115 - closed in finally
        writer = csv.writer(fh)
        writer.writerow(cols)
        fh.flush()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=K, desc=f"{controller}/{observer_label} seed {seed}", leave=False)
    try:
        bnd = _bounds(z, sc)
        for j in range(K + 1):
            k = k0 + j
            t = k * dt
            if k in snap_k:
                snapshots.append((t, z))
            g_est, r_est, t_est = _goal_estimate(z)
            xref = sc.reference(t)
            rho = float(sc.envelope(t))
            terr = float(np.linalg.norm(x - xref))
            row: dict[str, Any] = {"k": k, "t": t}
            row.update({f"x{i}": x[i] for i in range(n)})
            row.update({f"y{i}": y[i] for i in range(n)})
            row.update({f"xref{i}": xref[i] for i in range(n)})
            row.update(track_err=terr, rho=rho, envelope_ok=terr <= rho + 1e-9)
            row.update(
                b=bnd[kind] - gamma,
                H_lower=bnd[kind],
                lb_sound=bnd["sound"],
                lb_joint=bnd["joint"],
                lb_paper=bnd["paper"],
                H_upper=bnd["upper"],
                b_sharp=prev["b_sharp"],
            )
            kl = kl_se = float("nan")
            if every and (j % every == 0 or j == K):
                kl, kl_se = exact_kl(z, sc, samples=int(exact_kl_samples), rng=rng_kl)
            row.update(exact_kl=kl, exact_kl_se=kl_se)
            row.update(
                neff=prev["neff"],
                resampled=prev["resampled"],
                distinct=distinct_count(z),
                neff_distinct=neff_distinct(z),
            )
            row.update({f"goal_est{i}": g_est[i] for i in range(n)})
            row.update(
                r_est=r_est, t_est=t_est, goal_err=float(np.linalg.norm(g_est - sc.task.x))
            )
            for m in certify_modes:
                row[f"b_{m}"] = bnd[m] - gamma
                row[f"b_sharp_{m}"] = prev_sharp_modes.get(m, float("nan"))
            if j == K:
                row.update({f"u{i}": float("nan") for i in range(n)})
                row.update({f"d{i}": float("nan") for i in range(n)})
                row.update(mu=float("nan"), controller_used="", feasible=None, fallback=None)
                row.update(status="", solve_time_s=float("nan"), mu_max=float("nan"),
                           time_used_s=float("nan"), budget_cut=None, outcome="")
                row.update(_claim_row(None, None, None))
                for m in certify_modes:
                    row.update({f"Delta_b_{m}": None, f"Delta_r_{m}": None})
                    row[f"Delta_b_proof_{m}"] = None
                    row[f"alpha_thm2_{m}"] = None
                _emit(row, cols, rows, writer, fh, t_wall, callback)
                break

            # ---- the observer's prediction, and the agent's model of it
            pred = predict(z, sc, rng_obs)
            if zp is not None and rng_px is not None:  # use_proxy
                pred_a = predict(zp, sc, rng_px)
                z_a = zp
            else:
                pred_a, z_a = pred, z
            t_next = (k + 1) * dt
            u_t = _u_t(sc, x, t_next)
            certs_a: Certificates | None = None
            timing: dict[str, Any] = {"time_used_s": float("nan"), "budget_cut": None,
                                      "outcome": ""}
            mu_k: float = float("nan")
            feasible: bool | None = None
            fb = False
            status = ""
            solve_s = float("nan")
            used = controller
            claim: dict[str, Any] = {}
            level = _level(sc, row["b"])
            if controller == "track":
                u, mu_k = u_t, 0.0
            elif controller == "compliant":
                u = -sc.lambda_star * (x - sc.task.x)
            elif controller == "obfuscate":
                certs_a = _certs(z_a, pred_a, sc, x, t)
                mmax = _given(certs_a.mu_max, "mu_max")
                mu_k = float(mmax) if mu is None else min(mu, mmax)
                u = _u_b(sc, x, t_next, _given(certs_a.chebyshev_center, "chebyshev_center"),
                         mu_k)
            else:
                if pmode is None:  # set whenever controller == "program"
                    raise ParameterError.of("privacy", pmode, "a privacy mode")
                sol, claim, level = _solve_program(
                    z_a, pred_a, sc, x, t, pmode, step_seeds[j] if step_seeds else None, level,
                    prev_sol)
                prev_sol = sol
                status = str(sol.status)
                solve_s = float(sol.solve_time_s)
                timing = {"time_used_s": float(sol.time_used_s),
                          "budget_cut": bool(sol.budget_cut), "outcome": str(sol.outcome)}
                feasible = sol.ok if hasattr(sol, "ok") else status == "optimal"
                if sol.outcome in ("previous", "track") and sol.u is not None:
                    # the time budget's fallback, named by the Solution (not certified)
                    fb, used = True, "fallback"
                    u, mu_k = np.asarray(sol.u, dtype=np.float64)[:n].copy(), 0.0
                elif feasible and sol.u is not None:
                    u = np.asarray(sol.u, dtype=np.float64)[:n].copy()
                    mu_k = float("nan") if sol.mu is None else float(sol.mu)
                else:
                    fb, used = True, "fallback"
                    if fallback == "track":
                        u, mu_k = u_t, 0.0
                    else:
                        certs_a = _certs(z_a, pred_a, sc, x, t)
                        mu_k = _max_mu(certs_a)
                        u = _u_b(sc, x, t_next,
                                 _given(certs_a.chebyshev_center, "chebyshev_center"), mu_k)
            u = np.asarray(u, dtype=np.float64)

            # ---- the true agent moves, the observer sees it
            if disturbance == "uniform":
                d = uniform_ball(rng_d, n, dbar)
            elif disturbance == "none":
                d = np.zeros(n)
            else:
                d = dbar * _worst_direction(z, pred, sc, x + dt * u)
            x1 = x + dt * (u + d)
            y1 = x1 + chol @ rng_xi.standard_normal(n)
            zs = update(z, pred, y1, sc)
            neff = effective_sample_size(zs)
            z1 = resample(zs, sc, rng_obs, y=y1)
            if zp is not None and rng_px is not None:  # use_proxy
                zps = update(zp, pred_a, y1, sc)
                zp = resample(zps, sc, rng_px, y=y1)

            mu_max = float("nan")
            if certs_a is not None:
                mu_max = float(_given(certs_a.mu_max, "mu_max"))
            row.update({f"u{i}": u[i] for i in range(n)})
            row.update({f"d{i}": d[i] for i in range(n)})
            row.update(mu=mu_k, controller_used=used, feasible=feasible, fallback=fb)
            row.update(status=status, solve_time_s=solve_s, mu_max=mu_max, **timing)
            bnd_next = _bounds(z1, sc)
            b_next = bnd_next[kind] - gamma
            row.update(_claim_row(pmode, level, b_next >= level))
            row.update(claim)
            prev_sharp_modes = {}
            bsh = _bounds(zs, sc, upper=False)
            if certify_modes:
                on_family = controller in ("track", "obfuscate") or (
                    fb and math.isfinite(mu_k)
                )
                for m in certify_modes:
                    kw = {"mu": mu_k} if on_family else {"u": u}
                    c = _certs(z, pred, sc, x, t, mode=m, y=y1, **kw)
                    row[f"Delta_b_{m}"] = _num(c.Delta_b)
                    # what the proof of Lemma 1 gives on the u_b family (method.md §11.2): A1 +
                    # (1−μ)B1 in mode paper (the printed μA1 + (1−μ)B1 drops (1−μ)A1);
                    # else Δ_b itself
                    proof = row[f"Delta_b_{m}"]
                    if m == "paper" and on_family:
                        proof = _num(c.A1) + (1.0 - mu_k) * _num(c.B1)
                    row[f"Delta_b_proof_{m}"] = proof
                    # at y = y_{k+1}: Δ_r at the realised z♯_k (0 when no resampling; nan when
                    # Lemma 2 does not apply to the configured resampling)
                    row[f"Delta_r_{m}"] = _num(c.Delta_r)
                    row[f"alpha_thm2_{m}"] = _num(c.alpha_thm2)
                    prev_sharp_modes[m] = bsh[m] - gamma
            _emit(row, cols, rows, writer, fh, t_wall, callback)

            prev = {"neff": neff, "resampled": z1 is not zs, "b_sharp": bsh[kind] - gamma}
            x, y, z, bnd = x1, y1, z1, bnd_next
            if bar is not None:
                bar.update(1)
    finally:
        if fh is not None:
            fh.close()
        if bar is not None:
            bar.close()

    log = {c: _column(rows, c) for c in cols}
    summary = summarise(log, sc, tol_x=settings.tol_x, tol_r=settings.tol_r, tol_t=settings.tol_t)
    summary.update(
        controller=controller, observer=observer_label, observer_model=observer_model, seed=seed
    )
    wall = time.perf_counter() - t_wall
    summary["wall_s"] = wall
    return SimulationResult(
        scenario=sc,
        controller=controller,
        observer=observer_label,
        observer_model=observer_model,
        seed=seed,
        log=log,
        summary=summary,
        belief=z,
        snapshots=snapshots,
        wall_s=wall,
    )


def _num(v: Any) -> float:
    if v is None:
        return float("nan")
    try:
        f = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return f


def _emit(row, cols, rows, writer, fh, t_wall, callback) -> None:
    row["wall_s"] = time.perf_counter() - t_wall
    rows.append(row)
    if writer is not None:
        writer.writerow([_fmt(row.get(c)) for c in cols])
        fh.flush()
    if callback is not None:
        callback(row)


def _column(rows: list[dict], c: str) -> np.ndarray:
    if c in _TEXT_COLUMNS:
        return np.array([r.get(c, "") for r in rows], dtype=object)
    out = np.empty(len(rows))
    for i, r in enumerate(rows):
        v = r.get(c)
        out[i] = np.nan if v is None else float(v)
    return out
