"""The step program of one control step (paper §5–§6, method.md §5) and its one-call solve.

One control step at agent position x_k, time t_k, belief z and prediction ``pred`` becomes one
convex program in cone form (:class:`~pcbfopt.program.cone.Program`), built here from the
certificates of :func:`pcbfopt.pcbf.step.certificates` and from no solver:

variables
    u ∈ ℝⁿ (named ``u0 … u{n−1}``), plus μ (``"mu"``) in the ``interpolation`` family;
    p(u) = x_k + Δt u is the next nominal position.
objective
    ``"track"`` (default, the CBF form): ½‖u − u_nom‖², u_nom = u_t unless given;
    ``"privacy"``: −∇b♯(y0)ᵀ Δt u + (ε/2)‖u − u_nom‖², ε = :data:`EPS_PRIVACY` = 1e-3 (maximise
    the linearised b♯ within the constraints; ε makes the minimiser unique).
privacy ``"certified"``
    the ball ‖p(u) − ȳ‖ ≤ ρ_priv, ρ_priv = G⁻¹((budget − Δ_r)/c_B − ψ) − e
    (:func:`~pcbfopt.pcbf.theorem2.privacy_radius`): exactly the p where Δ_b(p) + Δ_r ≤ budget
    (Lemma 1's proof, mode paper or sound), budget = (1 − α) b(z) (``budget="alpha"``) or β
    (``budget="beta"``, §6; Theorem 2 needs b(z) ≥ β, which
    :func:`pcbfopt.analysis.feasibility.analyse`
    checks). Conditional on y0 through Δ_r (method.md §4).
privacy ``"tight"`` (method.md §6)
    the ball ‖p(u) − c‖ ≤ ρ_tight of :func:`pcbfopt.pcbf.tight.tight_ball`: c = ȳ
    (``centre="chebyshev"``) or the point of the envelope ball B(x_q, ϱ − d̄Δt) nearest
    p(u_nom) (``"nominal"``); ρ_tight the largest ρ ≤ ‖c − x_q‖ + (ϱ − d̄Δt) with
    L(B(c, ρ + e)) − Δ_r ≥ level, level = α b(z) (``budget="alpha"``) or b(z) − β
    (``"beta"``). The same second-order cone as the certified ball, so every backend solves it.
    Empty (radius None: no ρ ≥ 0 qualifies, Δ_r uncertified, or a level < 0) → ``infeasible``
    before solving, with the TightBall's reason. Conditional on y0 through Δ_r (method.md §4).
privacy ``"sampled"`` (method.md §6)
    K linear rows from draws of the observer's whole step (set by
    :func:`pcbfopt.program.sampled.solve_sampled`, which also verifies the answer); no Δ_r.
privacy ``"linearised"``
    b♯(y0) + ∇b♯(y0)ᵀ(p(u) − y0) − margin ≥ α b(z) + Δ_r, y0 = p(u_nom), with the exact gradient
    of b♯(y) = b(z♯(y)) through the weight update
    (:func:`~pcbfopt.pcbf.sharp.barrier_sharp_gradient`); margin 0 (``"nominal"``) or
    c_B G(e) (``"robust"``). Not a certificate.
tracking envelope
    ‖p(u) − x_q(t_{k+1})‖ ≤ ϱ(t_{k+1}) − d̄Δt (Remark 3).
family
    ``"free"`` (any u) or ``"interpolation"``: u = u_t + μ(u_p − u_t) with μ in the §6 interval
    (:func:`~pcbfopt.pcbf.theorem2.mu_interval`, or [0, μ_max] when β is not given). In this family
    the privacy, envelope and box constraints stay in the program as well (they are then
    intervals in μ; in mode sound with ``budget="beta"`` the ball and the μ-interval coincide).
input box
    |u_i| ≤ u_max when ``u_max`` is given (variable bounds).

Balls are second-order cones in u-space: ‖u − u_p‖ ≤ ρ_priv/Δt and ‖u − u_t‖ ≤ (ϱ − d̄Δt)/Δt;
QP-only backends receive the inscribed polytope from the registry (method.md §5).

Empty constraints. When ρ_priv is undefined (the argument of G⁻¹ is negative, or Δ_r has no
certificate) the privacy ball is built with radius −1 (an empty ball); a negative ρ_priv or a
negative envelope radius is kept as it is (also an empty ball); a linearised constraint without a
Δ_r, and an empty μ-interval, become variable bounds with lb > ub. So a built program is
infeasible on every backend. :func:`solve_step` does not call a backend at all in those cases:
it returns ``Status.infeasible`` at once, with the reason in ``backend_status`` (measured: some
QP backends report ``max_iter`` or ``error`` rather than infeasible on a ball of radius −1e-6).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.params import CENTRES, PRIVACIES, check_choice, check_point
from pcbfopt.pcbf.lemma1 import Delta_b_at, Increment
from pcbfopt.pcbf.sharp import barrier_sharp, barrier_sharp_gradient
from pcbfopt.pcbf.step import Certificates, certificates
from pcbfopt.pcbf.theorem2 import mu_interval, mu_max, privacy_radius
from pcbfopt.pcbf.tight import TightBall, tight_ball
from pcbfopt.program.cone import SOC, Program
from pcbfopt.program.solution import Solution, Status

if TYPE_CHECKING:
    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = [
    "EPS_PRIVACY",
    "OVERRIDES",
    "StepData",
    "step_data",
    "program_from_data",
    "build_step",
    "StepSolver",
]

#: ε of the ``"privacy"`` objective (method.md §5).
EPS_PRIVACY = 1e-3

#: Keyword overrides of the scenario's ``[privacy]`` options accepted by the builder.
OVERRIDES = (
    "mode",
    "bound",
    "privacy",
    "objective",
    "family",
    "margin",
    "u_max",
    "budget",
    "alpha",
    "beta",
    "rho_next",
    "centre",
)

_CHOICES = {
    "mode": ("sound", "paper"),
    "privacy": PRIVACIES,
    "centre": CENTRES,
    "objective": ("track", "privacy"),
    "family": ("free", "interpolation"),
    "margin": ("nominal", "robust"),
    "budget": ("alpha", "beta"),
}


def _inf_if_none(v: Any) -> float:
    return math.inf if v is None else float(v)


def _given(name: str, v: float | None) -> float:
    """``certs.<name>``, which the step needs: None (not finite) only in Certificates not made by
    :func:`~pcbfopt.pcbf.step.certificates` for a valid scenario."""
    if v is None:
        raise ParameterError.of(f"certs.{name}", None,
                                "a finite number (recompute the certificates)")
    return v


def _finite_or_none(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True, eq=False)
class StepData:
    """Everything the step program and the feasibility analyser need, as small arrays/scalars.

    Built once per step by :func:`step_data` from :func:`~pcbfopt.pcbf.step.certificates`
    (the belief-dependent part, one pass over the particles) and the step options (the rest is
    O(1)). Attribute names follow the paper: ``ybar`` ȳ, ``xq`` x_q(t_{k+1}), ``Dq`` D_q,
    ``up``/``ut`` u_p/u_t, ``psi`` ψ, ``G`` the increment bound (L s in mode paper, g in mode
    sound), ``e`` = d̄Δt + κ, ``cB`` c_B, ``Delta_r`` Δ_r (None: triggered without a Lemma 2
    certificate), ``rho_next`` ϱ(t_{k+1}), ``env_r`` ϱ(t_{k+1}) − d̄Δt, ``rho_priv`` ρ_priv
    (None: undefined), ``mu_max`` μ_max, ``mu_iv`` the §6 μ-interval (None without β);
    privacy "tight": ``centre_kind`` and ``tight`` the :class:`~pcbfopt.pcbf.tight.TightBall`
    (None in the other modes), recomputed by :meth:`with_levels`.
    """

    n: int
    dt: float
    dbar: float
    x: np.ndarray
    t: float
    mode: str
    bound: str
    privacy: str
    objective: str
    family: str
    margin_kind: str
    u_max: float | None
    budget_kind: str
    alpha: float
    beta: float | None
    certs: Certificates
    ybar: np.ndarray
    xq: np.ndarray
    Dq: float
    up: np.ndarray
    ut: np.ndarray
    u_nom: np.ndarray
    y0: np.ndarray
    b: float
    psi: float
    G: Increment
    e: float
    cB: int
    Delta_r: float | None
    triggered: bool
    A1: float
    B1: float
    rho_next: float
    env_r: float
    budget: float | None
    rho_priv: float | None
    mu_max: float
    mu_iv: list | None
    bsharp0: float | None = None
    grad: np.ndarray | None = None
    lin_margin: float = 0.0
    #: privacy "sampled": the scenario constraints G u ≤ h of method.md §6.4 step 1, (G (K, n), h
    #: (K,)) from :func:`pcbfopt.pcbf.sampled.sampled_rows` (set by
    #: :func:`pcbfopt.program.sampled.solve_sampled`); Δ_r is not used (the draws resample).
    rows: tuple[np.ndarray, np.ndarray] | None = None
    #: privacy "tight" (method.md §6): the centre's kind and the ball (None in the other modes)
    centre_kind: str = "chebyshev"
    tight: TightBall | None = None
    #: (z, pred, sc) of the step (privacy "tight": for recomputing the tight ball at other
    #: levels; "sampled": what the draws start from), else None
    source: tuple | None = dataclasses.field(default=None, repr=False)
    #: a ``time.perf_counter()`` value the tight ball's search stops at (None: no deadline)
    deadline: float | None = None

    # ------------------------------------------------------------------ derived quantities
    def radius_budget(self, s: float) -> float:
        """The budget at which ρ_priv = s ≥ 0: Δ_b at distance s from ȳ plus Δ_r (Lemma 1)."""
        p = self.ybar.copy()
        p[0] += s
        return Delta_b_at(p, self.ybar, self.psi, self.G, self.e, self.cB) + (
            math.inf if self.Delta_r is None else self.Delta_r
        )

    def rho_priv_for(self, budget: float) -> float | None:
        """ρ_priv at another budget (:func:`~pcbfopt.pcbf.theorem2.privacy_radius`)."""
        return privacy_radius(budget, self.Delta_r, self.psi, self.G, self.e, self.cB)

    def lin_rhs(self) -> float:
        """Right-hand side α b(z) + Δ_r of the linearised constraint (None Δ_r → +inf)."""
        return self.alpha * self.b + (math.inf if self.Delta_r is None else self.Delta_r)

    def tight_level(self) -> float:
        """The level of privacy "tight"/"sampled" (method.md §6):
        α b(z) or b(z) − β by the budget."""
        if self.budget_kind == "alpha":
            return self.alpha * self.b
        if self.beta is None:  # step_data and with_levels refuse budget "beta" without a β
            raise ParameterError.of("beta", None, 'a number > 0 when budget = "beta"')
        return self.b - float(self.beta)

    def tight_centre(self, env_r: float | None = None) -> np.ndarray:
        """The tight ball's centre (method.md §6): ȳ (``"chebyshev"``), or the point of the envelope
        ball B(x_q, env_r) nearest p(u_nom) (``"nominal"``; env_r < 0 is taken as 0)."""
        if self.centre_kind == "chebyshev":
            return self.ybar
        r = max(self.env_r if env_r is None else env_r, 0.0)
        v = self.y0 - self.xq
        dist = float(np.linalg.norm(v))
        return self.y0.copy() if dist <= r else self.xq + (r / dist) * v

    def empty_reason(self) -> str | None:
        """Why one constraint of the program is empty on its own (None if none is)."""
        if self.env_r < 0:
            return (f"envelope: ϱ(t_{{k+1}}) − d̄Δt = {self.env_r:.6g} < 0 (the envelope ball is "
                    "empty)")
        if self.privacy == "tight":
            tb = self.tight
            if tb is None or tb.radius is None:
                why = "no tight ball" if tb is None else tb.reason
                return f"tight_radius: no ρ_tight ≥ 0 ({why})"
        elif self.Delta_r is None and self.privacy != "sampled":
            return ("Delta_r_uncertified: resampling triggers at z♯(y0) and Lemma 2 gives no Δ_r "
                    "for the configured resampling")
        if self.privacy == "certified":
            if self.rho_priv is None:
                return "privacy_radius: ρ_priv is undefined (the budget is below Δ_r + c_B ψ)"
            if self.rho_priv < 0:
                return f"privacy_radius: ρ_priv = {self.rho_priv:.6g} < 0"
        if self.family == "interpolation":
            lo, hi = self.mu_bounds()
            if lo > hi:
                return f"mu_interval_empty: μ ∈ [{lo:.6g}, {hi:.6g}]"
        return None

    def with_levels(
        self,
        *,
        beta: float | None | str = "keep",
        rho_next: float | None = None,
        budget_kind: str | None = None,
    ) -> StepData:
        """This step at another β, ϱ(t_{k+1}) or budget kind (the belief-dependent part kept).

        Recomputes env_r, μ_max, the budget, ρ_priv and the μ-interval with the functions of
        :mod:`pcbfopt.certificates`, and for privacy "tight" the TightBall (a new
        :func:`~pcbfopt.pcbf.tight.tight_ball` when the level or the centre changes; see
        :func:`_tight`). ``beta="keep"`` keeps β (None removes it).
        """
        if beta == "keep":
            new_beta = self.beta
        elif isinstance(beta, str):
            raise ParameterError.of("beta", beta, 'a number > 0, None or "keep"')
        else:
            new_beta = beta
        budget_kind = budget_kind or self.budget_kind
        if budget_kind == "beta" and new_beta is None:
            raise ParameterError.of("beta", None, 'a number > 0 when budget = "beta"')
        rho_next = self.rho_next if rho_next is None else float(rho_next)
        return _levels(self, beta=new_beta, rho_next=rho_next, budget_kind=budget_kind)

    def mu_bounds(self) -> tuple[float, float]:
        """The bounds on μ of the ``interpolation`` family: the §6 interval (certified,
        linearised) or [0, μ_max] (tight, sampled: §6's interval is Lemma 1's)."""
        if self.mu_iv is not None and self.privacy in ("certified", "linearised"):
            return float(self.mu_iv[0]), float(self.mu_iv[1])
        return 0.0, float(self.mu_max)


def _check_overrides(overrides: dict) -> None:
    for k in overrides:
        if k not in OVERRIDES:
            raise ParameterError.of(k, overrides[k], "an option of " + ", ".join(OVERRIDES))
    for k, choices in _CHOICES.items():
        if k in overrides and overrides[k] is not None:
            check_choice(k, overrides[k], choices)


def _real(name: str, v: Any, accepted: str, lo: float = -math.inf, strict: bool = False):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ParameterError.of(name, v, accepted) from None
    if isinstance(v, bool) or not math.isfinite(f) or f < lo or (strict and f <= lo):
        raise ParameterError.of(name, v, accepted)
    return f


def step_data(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    deadline: float | None = None,
    **overrides: Any,
) -> StepData:
    """The data of one step program (method.md §5), from the certificates and the options.

    Parameters
    ----------
    z, pred, sc, x, t : belief, ``predict(z, sc, rng)``, scenario, x_k, t_k.
    u_nom : nominal control (default u_t); y0 = p(u_nom).
    certs : a dict from :func:`~pcbfopt.pcbf.step.certificates` for this (z, pred, x, t) —
        reused as it is (its Δ_r is conditional on its ``y0``); computed here when None.
    **overrides : any of :data:`OVERRIDES`, replacing the scenario's ``[privacy]`` option of the
        same name; ``rho_next`` replaces ϱ(t_{k+1}) (the feasibility maps use it). Passing
        ``beta`` without ``budget`` keeps the scenario's budget.
    deadline : privacy "tight": a ``time.perf_counter()`` value at which the tight ball's
        search stops with the last radius proven (:func:`~pcbfopt.pcbf.tight.tight_ball`).
    """
    _check_overrides(overrides)
    n = sc.n
    x = check_point("x", x, n)
    t = _real("t", t, "a finite time >= 0", lo=0.0)
    pv = sc.privacy
    mode = overrides.get("mode") or pv.mode
    privacy = overrides.get("privacy") or pv.privacy
    centre_kind = overrides.get("centre") or pv.centre
    objective = overrides.get("objective") or pv.objective
    family = overrides.get("family") or pv.family
    margin_kind = overrides.get("margin") or pv.margin
    budget_kind = overrides.get("budget") or pv.budget
    alpha = pv.alpha
    if overrides.get("alpha") is not None:
        alpha = _real("alpha", overrides["alpha"], "0 <= alpha < 1", lo=0.0)
        if not alpha < 1:
            raise ParameterError.of("alpha", overrides["alpha"], "0 <= alpha < 1")
    beta = pv.beta
    if overrides.get("beta") is not None:
        beta = _real("beta", overrides["beta"], "a finite number > 0", lo=0.0, strict=True)
    if budget_kind == "beta" and beta is None:
        raise ParameterError.of("beta", None, 'a number > 0 when budget = "beta"')
    u_max = pv.u_max if "u_max" not in overrides else overrides["u_max"]
    if u_max is not None:
        u_max = _real("u_max", u_max, "None or a finite number > 0", lo=0.0, strict=True)
    dt, dbar = sc.dt, sc.dbar

    if certs is None:
        y = None
        if u_nom is not None:
            u_nom = check_point("u_nom", u_nom, n)
            y = x + dt * u_nom
        # b♯(y0) and ∇b♯(y0) from the certificates' own pass when this step's program needs
        # them (the options, not only the scenario, decide)
        certs = certificates(z, pred, sc, x=x, t=t, mode=mode, y=y, beta=beta,
                             bound=overrides.get("bound"),
                             sharp=privacy == "linearised" or objective == "privacy")
    elif not isinstance(certs, Certificates):
        raise ParameterError.of("certs", type(certs).__name__,
                                "the Certificates returned by pcbfopt.certificates")
    elif certs.mode != mode:
        raise ParameterError.of("certs.mode", certs.mode,
                                f"the step's mode {mode!r} (recompute the certificates)")
    elif overrides.get("bound") is not None and certs.bound != overrides["bound"]:
        raise ParameterError.of("certs.bound", certs.bound,
                                f"the step's bound {overrides['bound']!r}")

    ybar = np.asarray(certs.chebyshev_center, dtype=np.float64)
    xq = np.asarray(certs.envelope_center, dtype=np.float64)
    up = (ybar - x) / dt
    ut = (xq - x) / dt
    if u_nom is None:
        u_nom = ut
    else:
        u_nom = check_point("u_nom", u_nom, n)
    y0 = x + dt * u_nom
    if mode == "paper":
        G = Increment(_inf_if_none(certs.L), 0.0)
    else:
        G = Increment(_inf_if_none(certs.k), _inf_if_none(certs.dM))
    psi = _inf_if_none(certs.psi)
    e = float(_given("e", certs.e))
    cB = int(certs.c_B)
    Dr = certs.Delta_r
    Dq = float(_given("D_q", certs.D_q))
    b = certs.b
    b = -math.inf if b is None else float(b)
    if "rho_next" in overrides and overrides["rho_next"] is not None:
        rho_next = _real("rho_next", overrides["rho_next"], "a finite number >= 0", lo=0.0)
    else:
        rho_next = float(_given("rho_next", certs.rho_next))
    A1, B1 = _inf_if_none(certs.A1), _inf_if_none(certs.B1)

    bsharp0 = grad = None
    lin_margin = 0.0
    if privacy == "linearised" or objective == "privacy":
        kind = certs.bound
        # b♯(y0), ∇b♯(y0): from the certificates' own pass over the particles when they were
        # taken at this y0 (``sharp``; their y0 is x_q(t_{k+1}) = p(u_t), equal to this one up
        # to the rounding of x + Δt (x_q − x)/Δt), else computed here (one more pass)
        cy = None if certs.grad_b_sharp is None or certs.b_sharp is None else certs.y0
        fused_here = cy is not None and all(  # n floats: Python arithmetic, not numpy's calls
            abs(c - v) <= 8 * math.ulp(1.0) * (abs(xi) + abs(v))
            for c, v, xi in zip(cy, y0.tolist(), x.tolist(), strict=True))
        if fused_here:
            grad = np.array(certs.grad_b_sharp, dtype=np.float64)
        else:
            grad = np.asarray(barrier_sharp_gradient(z, pred, y0, sc, kind=kind), dtype=np.float64)
        if privacy == "linearised":
            # (fused_here: certs.b_sharp is not None)
            bsharp0 = (float(certs.b_sharp) if fused_here and certs.b_sharp is not None
                       else float(barrier_sharp(z, pred, y0, sc, kind=kind)))
            if margin_kind == "robust":
                lin_margin = float(cB * G(e))
        if not np.all(np.isfinite(grad)):
            raise ParameterError("∇b♯(y0) is not finite: check the belief and prediction", "grad")

    base = StepData(
        n=n, dt=dt, dbar=dbar, x=x, t=t, mode=mode, bound=certs.bound, privacy=privacy,
        objective=objective, family=family, margin_kind=margin_kind, u_max=u_max,
        budget_kind=budget_kind, alpha=alpha, beta=beta, certs=certs, ybar=ybar, xq=xq, Dq=Dq,
        up=up, ut=ut, u_nom=u_nom, y0=y0, b=b, psi=psi, G=G, e=e, cB=cB, Delta_r=Dr,
        triggered=certs.resampling_triggered, A1=A1, B1=B1,
        rho_next=rho_next, env_r=math.nan, budget=None, rho_priv=None, mu_max=math.nan,
        mu_iv=None, bsharp0=bsharp0, grad=grad, lin_margin=lin_margin,
        centre_kind=centre_kind,
        source=(z, pred, sc) if privacy in ("tight", "sampled") else None,
        deadline=deadline,
    )
    return _levels(base, beta=beta, rho_next=rho_next, budget_kind=budget_kind)


def _levels(d: StepData, *, beta: float | None, rho_next: float, budget_kind: str) -> StepData:
    """Fill the level-dependent fields of ``d`` (Remark 3, §6, method.md §5) for β, ϱ(t_{k+1}),
    budget."""
    env_r = rho_next - d.dbar * d.dt
    mmax = mu_max(rho_next, d.dbar, d.dt, d.Dq)
    budget = (1.0 - d.alpha) * d.b if budget_kind == "alpha" else beta
    if budget is not None and not math.isfinite(budget):
        budget = None
    rho_priv = privacy_radius(budget, d.Delta_r, d.psi, d.G, d.e, d.cB)
    mu_iv = None
    if beta is not None:
        rho_beta = rho_priv if budget_kind == "beta" else privacy_radius(
            beta, d.Delta_r, d.psi, d.G, d.e, d.cB)
        mu_iv = mu_interval(beta, mmax, d.mode, Delta_r=d.Delta_r, A1=d.A1, B1=d.B1,
                            rho_priv=rho_beta, Dq=d.Dq)
    out = dataclasses.replace(
        d, beta=beta, budget_kind=budget_kind, rho_next=rho_next, env_r=env_r, mu_max=mmax,
        budget=budget, rho_priv=rho_priv, mu_iv=mu_iv,
    )
    if d.privacy == "tight":
        out = dataclasses.replace(out, tight=_tight(out, d.tight))
    return out


def _no_ball(centre: np.ndarray, level: float, d: StepData, reason: str) -> TightBall:
    return TightBall(centre=centre, radius=None, bracket=(0.0, 0.0), level=level, e=d.e,
                     Delta_r=d.Delta_r, conditional_on_y0=True, lower_bound=None,
                     certificate=None, evaluations=0, seconds=0.0, reason=reason)


def _tight(d: StepData, old: TightBall | None) -> TightBall:
    """The tight ball of ``d``'s levels (method.md §6), by :func:`~pcbfopt.pcbf.tight.tight_ball`.

    rho_max = ‖c − x_q‖ + max(env_r, 0): beyond it the ball holds the whole envelope ball.
    ``old`` (the ball at the previous levels) is reused when only rho_max changed (same level,
    same centre) and it was not capped: its radius qualified and is ≤ the largest qualifying
    one, so it stays valid (clamped to a smaller rho_max: the certificate of the larger ball
    bounds the smaller one); a capped ball (radius = its rho_max) is recomputed when rho_max
    grows. A level < 0 (b(z) < β, or b(z) < 0) asks for nothing and gets no ball.
    """
    c = d.tight_centre()
    level = d.tight_level()
    if not math.isfinite(level):
        return _no_ball(c, level, d, f"the level is not finite (b(z) = {d.b})")
    if level < 0:
        return _no_ball(c, level, d, f"level = {level:.6g} < 0 (b(z) = {d.b:.6g}"
                        + (f" < β = {d.beta:.6g}: z ∉ C^β, Theorem 2)" if d.budget_kind == "beta"
                           else ")"))
    rho_max = float(np.linalg.norm(c - d.xq)) + max(d.env_r, 0.0)
    if (old is not None and old.level == level and np.array_equal(old.centre, c)
            and old.radius is not None and old.radius < old.bracket[1]
            and old.radius <= rho_max):
        lo, hi = old.bracket
        return dataclasses.replace(old, bracket=(lo, min(hi, rho_max)))
    if (old is not None and old.level == level and np.array_equal(old.centre, c)
            and old.radius is not None and rho_max <= old.radius):
        return dataclasses.replace(old, radius=rho_max, bracket=(rho_max, rho_max))
    if (old is not None and old.level == level and np.array_equal(old.centre, c)
            and old.radius is None and not old.cut):
        return old  # nothing qualified at radius 0: no rho_max changes that
    if d.source is None:
        raise ParameterError.of("source", None, 'the (z, pred, sc) of the step (build privacy '
                                '"tight" with step_data, not by replacing a StepData\'s privacy)')
    z, pred, sc = d.source
    return tight_ball(z, pred, sc, centre=c, level=level, rho_max=rho_max, certs=d.certs,
                      kind=d.bound, deadline=d.deadline)


_CONST: dict[tuple, np.ndarray] = {}


def _const(key: tuple) -> np.ndarray:
    """Read-only structural arrays shared by every step program of one shape.

    Sharing them (same objects at every step) lets :meth:`Program.to_polytope` and the
    residual/KKT check reuse their products (caches keyed by array identity).
    """
    a = _CONST.get(key)
    if a is None:
        kind, n, nv = key[:3]
        if kind == "S":
            a = np.eye(n, nv)
        elif kind == "P":
            a = np.zeros((nv, nv))
            a[:n, :n] = key[3] * np.eye(n)
        elif kind == "c":
            a = np.zeros(nv)
        else:  # "0": no rows
            a = np.zeros((0, nv))
        a.setflags(write=False)
        _CONST[key] = a
    return a


def step_objective(d: StepData, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """``(P, q)`` of the step objective over ``nv`` variables (method.md §5).

    ``"track"``: P = I, q = −u_nom; ``"privacy"``: P = ε I, q = −Δt ∇b♯(y0) − ε u_nom.
    ``P`` is the read-only array shared by every program of this shape.
    """
    n = d.n
    if d.objective == "track":
        P = _const(("P", n, nv, 1.0))
        qu = -d.u_nom
    else:
        assert d.grad is not None
        P = _const(("P", n, nv, EPS_PRIVACY))
        qu = -d.dt * d.grad - EPS_PRIVACY * d.u_nom
    if nv == n:
        return P, np.array(qu, dtype=np.float64)
    q = np.zeros(nv)
    q[:n] = qu
    return P, q


def linearised_row(d: StepData, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """``(G (1, nv), h (1,))`` of the linearised privacy constraint ``G u ≤ h`` (method.md §5).

    b♯(y0) + ∇b♯(y0)ᵀ(x_k + Δt u − y0) − margin ≥ α b(z) + Δ_r; needs ``d.Delta_r``.
    """
    assert d.grad is not None and d.Delta_r is not None and d.bsharp0 is not None
    G = np.zeros((1, nv))
    G[0, :d.n] = -d.dt * d.grad
    h = np.array([d.bsharp0 + float(d.grad @ (d.x - d.y0)) - d.lin_margin - d.lin_rhs()])
    return G, h


def step_balls(d: StepData) -> list[tuple[np.ndarray, float]]:
    """The balls ``‖u − centre‖ ≤ radius`` of the step program in u-space, in program order.

    The certified privacy ball (centre u_p, radius ρ_priv/Δt; −1/Δt when ρ_priv is undefined,
    absent when ρ_priv = +inf) or the tight ball (centre (c − x_k)/Δt, radius ρ_tight/Δt; −1/Δt
    when there is none), then the envelope ball (centre u_t, radius (ϱ − d̄Δt)/Δt).
    """
    out = []
    if d.privacy == "certified":
        r = -1.0 if d.rho_priv is None else d.rho_priv
        if r != math.inf:  # +inf: no privacy constraint at all
            out.append((d.up, r / d.dt))
    elif d.privacy == "tight":
        tb = d.tight
        r = -1.0 if tb is None or tb.radius is None else tb.radius
        c = d.ybar if tb is None else tb.centre
        out.append(((c - d.x) / d.dt, r / d.dt))
    out.append((d.ut, d.env_r / d.dt))
    return out


def program_from_data(d: StepData) -> Program:
    """The cone-form step program of method.md §5 from :class:`StepData` (small dense arrays).

    Built with :meth:`Program._trusted` (its shapes are right by construction) when every
    number is finite; otherwise through the validating constructor, which raises
    :class:`~pcbfopt.errors.ProgramError` naming the bad array.
    """
    n = d.n
    interp = d.family == "interpolation"
    nv = n + 1 if interp else n
    names = _NAMES.get(n) if not interp else _NAMES_MU.get(n)
    if names is None:
        names = tuple(f"u{i}" for i in range(n)) + (("mu",) if interp else ())
        (_NAMES_MU if interp else _NAMES)[n] = names
    P, q = step_objective(d, nv)
    Su = _const(("S", n, nv))
    c0 = _const(("c", n, nv))
    cones = []
    none = _const(("0", n, nv))
    G = A = none
    h = b = _EMPTY
    lb = np.full(nv, -np.inf)
    ub = np.full(nv, np.inf)
    if d.u_max is not None:
        lb[:n] = -d.u_max
        ub[:n] = d.u_max
    marker = False  # a constraint with no finite data: lb > ub
    checks = [q]
    if d.privacy in ("certified", "tight"):
        pass
    elif d.privacy == "sampled":
        if d.rows is None:
            raise ParameterError.of(
                "rows", None, 'the rows of privacy "sampled" (solve it with '
                "pcbfopt.program.sampled.solve_sampled)")
        Gs, h = d.rows
        G = np.zeros((Gs.shape[0], nv))
        G[:, :n] = Gs
        checks += [G.ravel(), h]
    elif d.Delta_r is None:
        marker = True
    else:
        G, h = linearised_row(d, nv)
        checks += [G[0], h]
    for centre, radius in step_balls(d):
        g = -centre
        cones.append(SOC._trusted(Su, g, c0, radius))
        checks.append(g)
    if interp:
        A = np.zeros((n, nv))
        A[:, :n] = np.eye(n)
        A[:, n] = -(d.up - d.ut)
        b = d.ut.copy()
        checks.append(A[:, n])
        lo, hi = d.mu_bounds()
        if (d.Delta_r is None and d.privacy in ("certified", "linearised")) or lo > hi:
            marker = True
        else:
            lb[n], ub[n] = lo, hi
    if marker:
        lb[0], ub[0] = 1.0, -1.0
    scalars = [c.d for c in cones]
    if d.u_max is not None:
        scalars.append(d.u_max)
    if interp and not marker:
        scalars += [0.0 if lo == -math.inf else lo, 0.0 if hi == math.inf else hi]
    if math.isfinite(sum(float(v.sum()) for v in checks) + sum(scalars)):
        for c in cones:
            c.g.flags.writeable = False
        prog = Program._trusted(P, q, A, b, G, h, lb, ub, tuple(cones), names)
        # the Solution's u and mu by the names u0…u{n-1} (+ "mu"): known here, not searched
        prog._u_take = slice(0, n)
        prog._mu_index = n if interp else None
        return prog
    # something is not finite: let the validating constructor name it
    return Program(np.array(P), q, A=A, b=b, G=G, h=h, lb=lb, ub=ub,
                   cones=tuple(SOC(c.F, c.g, c.c, c.d) for c in cones), names=names)


_NAMES: dict[int, tuple[str, ...]] = {}
_NAMES_MU: dict[int, tuple[str, ...]] = {}
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


def build_step(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray | None = None,
    *,
    certs: Certificates | None = None,
    **overrides: Any,
) -> Program:
    """The step program of one control step (method.md §5, paper §5–§6) as a cone-form Program.

    Parameters
    ----------
    z, pred : the belief z_k and ``predict(z, sc, rng)``.
    sc : Scenario; its ``[privacy]`` table chooses mode (paper|sound), privacy
        (certified|linearised), objective (track|privacy), family (free|interpolation), margin,
        budget (alpha|beta), β, α and the input box u_max.
    x, t : agent position x_k and time t_k (t_{k+1} = t_k + Δt).
    u_nom : nominal control (default u_t = (x_q(t_{k+1}) − x_k)/Δt).
    certs : precomputed ``certificates(z, pred, sc, x=x, t=t, mode=...)`` to reuse (a closed
        loop computes them once per step).
    **overrides : options of :data:`OVERRIDES` replacing the scenario's (e.g. ``privacy=
        "certified"``, ``beta=2.0, budget="beta"``, ``rho_next=0.5``).

    Returns
    -------
    Program
        Variables ``u0 … u{n−1}`` (and ``mu``); see the module docstring for every constraint.
        Backend independent.
    """
    return program_from_data(step_data(z, pred, sc, x, t, u_nom, certs=certs, **overrides))


def scenario_settings(sc: Scenario, settings: dict) -> dict:
    """The backend settings of a solve: ``sc.solver.settings`` (with ``facets``), overridden by
    the call's."""
    out = dict(sc.solver.settings)
    out.setdefault("facets", sc.solver.facets)
    out.update(settings)
    return out


class StepSolver(abc.ABC):
    """What solves a :class:`StepData` directly (the per-step fast path,
    :class:`pcbfopt.program.fast_path.StepQP`): :func:`pcbfopt.program.solve.solve_data` accepts
    one as ``solver=`` beside a :class:`pcbfopt.solvers.Solver`. Defined here, below both, so
    that neither module imports the other."""

    @abc.abstractmethod
    def solve(self, d: StepData) -> Solution:
        """The Solution of the step program of ``d``."""


def empty_solution(backend: str, why: str, build_time_s: float = 0.0) -> Solution:
    """The ``infeasible`` Solution of a program with an empty constraint (no backend call).

    ``why`` is :meth:`StepData.empty_reason`; shared by :func:`pcbfopt.program.solve.solve_data`
    and the per-step
    fast path :class:`pcbfopt.program.fast_path.StepQP`.
    """
    return Solution.failed(
        backend, f"infeasible before solving (pcbfopt): {why}", status=Status.infeasible,
        build_time_s=build_time_s, empty=why.split(":")[0],
    )
