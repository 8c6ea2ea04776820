"""The analyser's verdict on one step: :class:`Check` and :class:`FeasibilityReport` with its
plain-words explanation (method.md §4, §5, §6; the checks themselves are computed by
:mod:`pcbfopt.analysis.feasibility`, which re-exports both names)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pcbfopt.errors import ParameterError

__all__ = ["Check", "FeasibilityReport"]


@dataclass(frozen=True)
class Check:
    """One named condition of one step: ``lhs`` vs ``rhs``, ``margin`` (≥ 0 means satisfied,
    in the units of the sides), ``passed`` (None: not evaluated, a prerequisite failed),
    ``applies`` (a condition of the configured step), ``program`` (a constraint of the program,
    not only of Theorem 2)."""

    id: str
    condition: str
    lhs: float | None
    rhs: float | None
    margin: float | None
    passed: bool | None
    applies: bool
    program: bool

    def to_dict(self) -> dict:
        return {
            "id": self.id, "condition": self.condition, "lhs": _j(self.lhs),
            "rhs": _j(self.rhs), "margin": _j(self.margin), "passed": self.passed,
            "applies": self.applies, "program": self.program,
        }


def _j(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class FeasibilityReport:
    """The analyser's verdict on one step: see :func:`analyse`.

    Attributes
    ----------
    feasible : every applying check passes.
    program_feasible : the step program (method.md §5) is not empty.
    reasons : identifiers of the failed applying checks (the certificates' vocabulary).
    checks : every :class:`Check`, applying or not.
    mode, privacy, family, objective, budget_kind : the step's options.
    budget, beta, alpha, b, rho_next, envelope_radius, privacy_radius, mu_interval : the levels.
    beta_min : the least β (``budget="beta"``, §6) at which every applying check but
        ``barrier_below_beta`` passes at this ϱ(t_{k+1}); None if no β does. ``beta_min_attained``
        False when the bound is strict (β must exceed it). ``beta_max`` = b(z): Theorem 2 needs
        β ≤ b(z).
    rho_min : the least ϱ(t_{k+1}) at which every applying check but ``barrier_below_beta``
        (which no ϱ changes) passes at this β (budget); None if no ϱ does; ``rho_min_attained``
        likewise.
    method : "analytic" or "solver" (the input box of the free family).
    """

    feasible: bool
    program_feasible: bool
    reasons: tuple[str, ...]
    checks: tuple[Check, ...]
    mode: str
    privacy: str
    family: str
    objective: str
    budget_kind: str
    budget: float | None
    beta: float | None
    alpha: float
    b: float | None
    rho_next: float
    envelope_radius: float
    privacy_radius: float | None
    mu_interval: list | None
    beta_min: float | None
    beta_min_attained: bool
    beta_max: float | None
    rho_min: float | None
    rho_min_attained: bool
    method: str
    t: float
    t_next: float
    y0: list
    solver_status: str | None = None
    extra: dict = field(default_factory=dict)

    def check(self, cid: str) -> Check:
        """The check named ``cid``."""
        for c in self.checks:
            if c.id == cid:
                return c
        raise ParameterError.of("cid", cid, "one of " + ", ".join(c.id for c in self.checks))

    def to_dict(self) -> dict:
        """A JSON-able dict (non-finite numbers as None)."""
        return {
            "feasible": self.feasible,
            "program_feasible": self.program_feasible,
            "reasons": list(self.reasons),
            "mode": self.mode,
            "privacy": self.privacy,
            "family": self.family,
            "objective": self.objective,
            "budget_kind": self.budget_kind,
            "budget": _j(self.budget),
            "beta": _j(self.beta),
            "alpha": _j(self.alpha),
            "b": _j(self.b),
            "rho_next": _j(self.rho_next),
            "envelope_radius": _j(self.envelope_radius),
            "privacy_radius": _j(self.privacy_radius),
            "mu_interval": None if self.mu_interval is None else [_j(v) for v in self.mu_interval],
            "beta_min": _j(self.beta_min),
            "beta_min_attained": self.beta_min_attained,
            "beta_max": _j(self.beta_max),
            "rho_min": _j(self.rho_min),
            "rho_min_attained": self.rho_min_attained,
            "method": self.method,
            "solver_status": self.solver_status,
            "t": self.t,
            "t_next": self.t_next,
            "y0": list(self.y0),
            "conditional_on_y0": self.conditional_on_y0,
            "checks": [c.to_dict() for c in self.checks],
            "explanation": self.explain(),
            **{k: _j(v) if isinstance(v, float) else v for k, v in self.extra.items()},
        }

    def explain(self) -> str:
        """One paragraph in plain words: verdict, the failing conditions and what would fix it."""
        if self.privacy in ("tight", "sampled"):  # method.md §6: a level, not a budget
            lv = (f"level b(z) − β with β = {self.beta:.6g}" if self.budget_kind == "beta" else
                  f"level α b(z) with α = {self.alpha:g}")
        else:
            lv = "budget " + (f"β = {self.beta:.6g}" if self.budget_kind == "beta" else
                              f"(1 − α) b(z) = {_fmt(self.budget)} with α = {self.alpha:g}")
        head = (f"Step t_k = {self.t:g} → t_{{k+1}} = {self.t_next:g} (mode {self.mode}, privacy "
                f"{self.privacy}, family {self.family}, {lv}, b(z) = {_fmt(self.b)}): ")
        tb = self.extra.get("tight")
        if tb is not None and tb.get("radius") is not None:
            head += (f"tight ball radius ρ_tight = {tb['radius']:.6g} (bracket "
                     f"[{tb['bracket'][0]:.6g}, {tb['bracket'][1]:.6g}]) around ("
                     + ", ".join(f"{v:.4g}" for v in tb["centre"]) + "); ")
        ver = self.extra.get("verification")
        if ver is not None and ver.get("draws"):
            head += (f"sampled check p̂ = {ver['p_hat']:.4g}, p_lo = {ver['p_lo']:.4g} over "
                     f"{ver['draws']} draws, {ver['rounds']} round(s); ")
        if self.feasible:
            body = "FEASIBLE — every applying condition holds"
            tight = [c for c in self.checks if c.applies and c.passed and c.margin is not None
                     and math.isfinite(c.margin)]
            if tight:
                c = min(tight, key=lambda c: c.margin if c.margin is not None else math.inf)
                body += f" (tightest: {c.id}, margin {c.margin:.3g})"
            body += "."
        else:
            parts = []
            for cid in self.reasons:
                parts.append(_why(self.check(cid), self))
            body = "INFEASIBLE — " + "; ".join(parts) + "."
        fix = []
        note = self.extra.get("thresholds_note")
        if note is not None and self.privacy == "sampled":
            lead = " Limits: " if self.feasible else " "
            return head + body + lead + note + "."
        if self.beta_min is not None:
            rel = "≥" if self.beta_min_attained else ">"
            s = f"at this ϱ(t_{{k+1}}) = {self.rho_next:.6g} it needs β {rel} {self.beta_min:.6g}"
            if self.beta_max is not None and self.beta_min > self.beta_max:
                s += (f", which exceeds b(z) = {self.beta_max:.6g}, so no β keeps z in C^β"
                      " (Theorem 2)")
            fix.append(s)
        else:
            fix.append(f"no β makes it feasible at ϱ(t_{{k+1}}) = {self.rho_next:.6g}")
        if self.feasible and self.beta_min is not None:
            fix[-1] = fix[-1].replace("it needs", "the tight ball needs" if self.privacy == "tight"
                                      else "Theorem 2's conditions need")
        if self.rho_min is not None:
            rel = "≥" if self.rho_min_attained else ">"
            at = "level" if self.privacy == "tight" else "budget"
            fix.append(f"at this {at} the step needs ϱ(t_{{k+1}}) {rel} {self.rho_min:.6g}")
        elif note is not None:
            fix.append(note)
        else:
            fix.append("no envelope ϱ(t_{k+1}) makes it feasible at this budget")
        lead = " Limits: " if self.feasible else " To be feasible: "
        if self.conditional_on_y0:
            cond = (". Δ_r is conditional on y0 = "
                    + "(" + ", ".join(f"{v:.4g}" for v in self.y0) + ").")
        else:
            cond = ". Δ_r is the worst case over B(c, ρ_tight + e) (not conditional on y0)."
        return head + body + lead + "; ".join(fix) + cond

    @property
    def conditional_on_y0(self) -> bool:
        """Whether the verdict's Δ_r is conditional on y0 (method.md §4): False for a tight ball
        whose Δ_r is the worst case over its ball (method.md §6)."""
        tb = self.extra.get("tight")
        return True if tb is None else bool(tb.get("conditional_on_y0", True))


def _fmt(v: float | None) -> str:
    return "undefined" if v is None or not math.isfinite(v) else f"{v:.6g}"


def _why(c: Check, r: FeasibilityReport) -> str:
    if c.id == "envelope":
        return (f"envelope: ϱ(t_{{k+1}}) = {_fmt(c.lhs)} is below d̄Δt = {_fmt(c.rhs)}, so even "
                "tracking cannot guarantee the envelope")
    if c.id == "privacy_radius":
        if c.lhs is None:
            return ("privacy_radius: ρ_priv is undefined — the budget "
                    f"{_fmt(r.budget)} is below Δ_r + c_B ψ, the certified barrier change at ȳ "
                    "itself")
        return (f"privacy_radius: ρ_priv = {_fmt(c.lhs)} < 0 — the budget {_fmt(r.budget)} "
                "cannot pay for the noise radius e = d̄Δt + κ even at ȳ")
    if c.id == "balls_disjoint":
        return (f"balls_disjoint: the privacy ball and the envelope ball are "
                f"{_fmt(c.lhs)} apart but their radii sum to {_fmt(c.rhs)} "
                f"(short by {_fmt(-c.margin if c.margin is not None else None)})")
    if c.id == "Delta_r_uncertified":
        return ("Delta_r_uncertified: resampling triggers at z♯(y0) and Lemma 2 does not apply to "
                "the configured resampling (jittered resampling has no certificate)")
    if c.id == "barrier_below_beta":
        return (f"barrier_below_beta: b(z) = {_fmt(c.lhs)} < β = {_fmt(c.rhs)}, so z ∉ C^β and "
                "Theorem 2 does not apply")
    if c.id == "beta_too_small":
        return (f"beta_too_small: β = {_fmt(c.lhs)} ≤ {_fmt(c.rhs)} (the least Δ_tot over μ, "
                "§6)")
    if c.id == "mu_interval_empty":
        return f"mu_interval_empty: the μ-interval [{_fmt(c.lhs)}, {_fmt(c.rhs)}] is empty"
    if c.id == "linearised_halfspace":
        return (f"linearised_halfspace: the linearised b♯ reaches at most {_fmt(c.lhs)} inside "
                f"the envelope, below α b(z) + Δ_r = {_fmt(c.rhs)}")
    if c.id == "segment_empty":
        return (f"segment_empty: on u_t + μ(u_p − u_t) the constraints need μ ≥ {_fmt(c.lhs)} and "
                f"μ ≤ {_fmt(c.rhs)}")
    if c.id == "input_box":
        return (f"input_box: the rest of the program needs ‖u‖_∞ ≥ {_fmt(c.lhs)} > u_max = "
                f"{_fmt(c.rhs)}")
    if c.id == "tight_radius":
        tb = r.extra.get("tight") or {}
        return ("tight_radius: no radius ρ ≥ 0 of the tight ball is certified — "
                + str(tb.get("reason") or "no tight ball"))
    if c.id == "tight_balls_disjoint":
        return (f"tight_balls_disjoint: the tight ball and the envelope ball are "
                f"{_fmt(c.lhs)} apart but their radii sum to {_fmt(c.rhs)} "
                f"(short by {_fmt(-c.margin if c.margin is not None else None)})")
    if c.id == "sampled_verified":
        v = r.extra.get("verification") or {}
        if c.lhs is None:
            return ("sampled_verified: the sampled program is infeasible (its K rows miss the "
                    "envelope ball), nothing to verify")
        return (f"sampled_verified: p_lo = {_fmt(c.lhs)} < 1 − δ_f = {_fmt(c.rhs)} "
                f"({v.get('failures')} of {v.get('draws')} fresh draws below the level after "
                f"{v.get('rounds')} round(s), confidence {_fmt(v.get('confidence'))})")
    return c.id
