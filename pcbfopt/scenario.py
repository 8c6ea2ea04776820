"""The scenario: every parameter of one problem, read from TOML (method.md §10.1) or built in.

Every key is optional; absent keys take the built-in default scenario's value; unknown keys are
errors. Validation happens here, before any work (method.md §1.2).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.params import (
    REFERENCES,
    AgentParams,
    Envelope,
    Intent,
    IntentDomain,
    ObserverParams,
    PrivacyParams,
    SimulateParams,
    SolverParams,
    check_choice,
    lambda_gain,
)

__all__ = ["Scenario"]

_KEYS: dict[str, set[str]] = {
    "domain": {"n", "R", "r_min", "r_max", "t_min", "t_max"},
    "agent": {"x0", "dbar", "dt", "disturbance"},
    "task": {"goal", "radius", "time", "reference", "envelope"},
    "task.envelope": {"kind", "rho0", "exponent"},
    "observer": {
        "N",
        "N0",
        "sigma",
        "obs_std",
        "Delta",
        "P0",
        "sigma_x",
        "sigma_r",
        "sigma_t",
        "filter",
        "resampling",
        "jitter",
        "fresh",
    },
    "privacy": {
        "mode",
        "bound",
        "gamma",
        "alpha",
        "beta",
        "budget",
        "delta1",
        "delta2",
        "privacy",
        "objective",
        "family",
        "margin",
        "u_max",
        "centre",
        "samples",
        "verify_draws",
        "confidence",
        "rounds",
        "disturbance",
        "resampling_bound",
    },
    "solver": {"backend", "facets", "settings", "time_budget", "budget_fallback"},
    "simulate": {
        "controller",
        "horizon",
        "observer_model",
        "fallback",
        "exact_kl_every",
        "seed",
    },
}


def _check_keys(table: str, data: Any) -> dict:
    if not isinstance(data, dict):
        raise ParameterError.of(table, data, "a table")
    unknown = sorted(set(data) - _KEYS[table])
    if unknown:
        raise ParameterError(
            f"[{table}] has unknown key {unknown[0]!r}: accepted keys are "
            + ", ".join(sorted(_KEYS[table])),
            field=f"{table}.{unknown[0]}",
        )
    return data


@dataclass(frozen=True)
class Scenario:
    """One intent-privacy problem: domain Θ, agent, task θ*, observer, privacy, solver.

    ``task`` is θ* (an :class:`Intent`); ``reference_kind`` chooses x_{q,θ*}(t) (method.md §1.2);
    ``envelope`` is ϱ(t).
    """

    domain: IntentDomain = field(default_factory=IntentDomain)
    agent: AgentParams = field(default_factory=AgentParams)
    task: Intent = field(default_factory=lambda: Intent(np.array([6.0, 4.0]), 1.0, 10.0))
    reference_kind: str = "line"
    # None is accepted and replaced in __post_init__ (the envelope of the task, the observer
    # of the domain's n): once built, a Scenario always has both
    envelope: Envelope = None  # type: ignore[assignment]
    observer: ObserverParams = None  # type: ignore[assignment]
    privacy: PrivacyParams = field(default_factory=PrivacyParams)
    solver: SolverParams = field(default_factory=SolverParams)
    simulate: SimulateParams = field(default_factory=SimulateParams)

    def __post_init__(self) -> None:
        n = self.domain.n
        if self.agent.x0.shape[0] != n:
            raise ParameterError.of("agent.x0", self.agent.x0.tolist(), f"{n} coordinates (n)")
        if self.task.x.shape[0] != n:
            raise ParameterError.of("task.goal", self.task.x.tolist(), f"{n} coordinates (n)")
        d = self.domain
        if np.linalg.norm(self.task.x) > d.R:
            raise ParameterError.of(
                "task.goal", self.task.x.tolist(), f"a point with norm <= R = {d.R}"
            )
        if not d.r_min <= self.task.r <= d.r_max:
            raise ParameterError.of(
                "task.radius", self.task.r, f"in [r_min, r_max] = [{d.r_min}, {d.r_max}]"
            )
        if not d.t_min <= self.task.t <= d.t_max:
            raise ParameterError.of(
                "task.time", self.task.t, f"in [t_min, t_max] = [{d.t_min}, {d.t_max}]"
            )
        check_choice("task.reference", self.reference_kind, REFERENCES)
        if self.envelope is None:
            object.__setattr__(self, "envelope", Envelope(self.task.r, self.task.t))
        elif (self.envelope.r_star, self.envelope.t_star) != (self.task.r, self.task.t):
            raise ParameterError.of(
                "task.envelope",
                (self.envelope.r_star, self.envelope.t_star),
                f"an envelope with r* = task.radius = {self.task.r}"
                f" and t* = task.time = {self.task.t}",
            )
        if self.observer is None:
            object.__setattr__(self, "observer", ObserverParams(n=n))
        elif self.observer.n != n:
            raise ParameterError.of("observer.n", self.observer.n, f"the domain's n = {n}")

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ shorthands
    @property
    def n(self) -> int:
        return self.domain.n

    @property
    def dt(self) -> float:
        return self.agent.dt

    @property
    def dbar(self) -> float:
        return self.agent.dbar

    @property
    def Delta(self) -> np.ndarray:
        return self.observer.Delta

    @property
    def horizon(self) -> float:
        """Simulation horizon, t* + 2 unless given."""
        h = self.simulate.horizon
        return self.task.t + 2.0 if h is None else h

    @property
    def lambda_star(self) -> float:
        """λ(θ*), the gain of the observer's model for the true intent."""
        return float(lambda_gain(self.task.r, self.task.t, self.dbar, self.domain.R))

    def reference(self, t: float, q: np.ndarray | None = None) -> np.ndarray:
        """Reference point x_{q,θ*}(t) (method.md §1.2), q = agent.x0 unless given.

        ``"line"``: q + min(t/t*, 1)(x* − q) (paper eq. reference path: interval, held at x*);
        ``"compliant"``: x* + (q − x*) e^{−λ(θ*) t}, the observer model's own trajectory.
        """
        q = self.agent.x0 if q is None else np.asarray(q, dtype=np.float64)
        xs = self.task.x
        if not math.isfinite(t) or t < 0:
            raise ParameterError.of("t", t, "a finite time >= 0")
        if self.reference_kind == "line":
            s = min(t / self.task.t, 1.0)
            return q + s * (xs - q)
        return xs + (q - xs) * math.exp(-self.lambda_star * t)

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(cls) -> Scenario:
        """The built-in scenario of method.md §10.1 (n = 2, goal (6, 4), r* = 1, t* = 10)."""
        return cls()

    def with_(self, **tables: dict) -> Scenario:
        """A copy with some keys changed, given as tables: ``sc.with_(observer={"N": 100})``."""
        data = self.to_dict()
        for table, values in tables.items():
            if table not in data:
                raise ParameterError.of("table", table, "one of " + ", ".join(data))
            if table == "task" and "envelope" in values:
                data["task"]["envelope"].update(values["envelope"])
                values = {k: v for k, v in values.items() if k != "envelope"}
            data[table].update(values)
            if table == "observer" and ("obs_std" in values or "Delta" in values):
                data["observer"].pop("Delta" if "obs_std" in values else "obs_std", None)
                if "obs_std" in values and "P0" not in values:
                    data["observer"].pop("P0", None)
        return Scenario.from_dict(data)

    @classmethod
    def from_toml(cls, path: str | Path) -> Scenario:
        """Read a scenario TOML file (method.md §10.1)."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ParameterError(f"scenario file {str(p)!r} cannot be read: {e.strerror}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ParameterError(f"scenario file {str(p)!r} is not valid TOML: {e}") from None
        try:
            return cls.from_dict(data)
        except ParameterError as e:
            raise ParameterError(f"scenario file {str(p)!r}: {e}", e.field) from None

    @classmethod
    def from_dict(cls, data: dict) -> Scenario:
        """Build from the nested tables of method.md §10.1 (missing keys take their defaults)."""
        unknown = sorted(set(data) - {k for k in _KEYS if "." not in k})
        if unknown:
            raise ParameterError(
                f"unknown table [{unknown[0]}]: accepted tables are "
                "domain, agent, task, observer, privacy, solver, simulate",
                field=unknown[0],
            )
        dom = _check_keys("domain", data.get("domain", {}))
        domain = IntentDomain(**dom)
        n = domain.n
        ag = dict(_check_keys("agent", data.get("agent", {})))
        if "x0" not in ag:
            ag["x0"] = [-4.0, -3.0] + ([0.0] if n == 3 else [])
        agent = AgentParams(**ag)
        tk = dict(_check_keys("task", data.get("task", {})))
        env = _check_keys("task.envelope", tk.pop("envelope", {}))
        goal = tk.get("goal", [6.0, 4.0] + ([0.0] if n == 3 else []))
        task = Intent(goal, tk.get("radius", 1.0), tk.get("time", 10.0))
        envelope = Envelope(task.r, task.t, **env)
        ob = dict(_check_keys("observer", data.get("observer", {})))
        if "obs_std" in ob and "Delta" in ob:
            raise ParameterError.of(
                "observer.obs_std", ob["obs_std"], "absent when observer.Delta is given (not both)"
            )
        if "Delta" not in ob:
            from pcbfopt.params import check_positive

            s = check_positive("observer.obs_std", ob.pop("obs_std", 0.05))
            ob["Delta"] = s**2 * np.eye(n)
        observer = ObserverParams(n=n, **ob)
        privacy = PrivacyParams(**_check_keys("privacy", data.get("privacy", {})))
        solver = SolverParams(**_check_keys("solver", data.get("solver", {})))
        simulate = SimulateParams(**_check_keys("simulate", data.get("simulate", {})))
        return cls(
            domain=domain,
            agent=agent,
            task=task,
            reference_kind=tk.get("reference", "line"),
            envelope=envelope,
            observer=observer,
            privacy=privacy,
            solver=solver,
            simulate=simulate,
        )

    def to_dict(self) -> dict:
        """The nested tables of method.md §10.1 (round-trips through :meth:`from_dict`)."""
        ob = self.observer
        pr = self.privacy
        sim = self.simulate
        out = {
            "domain": {k: getattr(self.domain, k) for k in _KEYS["domain"]},
            "agent": {
                "x0": self.agent.x0.tolist(),
                "dbar": self.agent.dbar,
                "dt": self.agent.dt,
                "disturbance": self.agent.disturbance,
            },
            "task": {
                "goal": self.task.x.tolist(),
                "radius": self.task.r,
                "time": self.task.t,
                "reference": self.reference_kind,
                "envelope": {
                    "kind": self.envelope.kind,
                    "rho0": self.envelope.rho0,
                    "exponent": self.envelope.exponent,
                },
            },
            "observer": {
                k: (getattr(ob, k).tolist() if k in ("Delta", "P0") else getattr(ob, k))
                for k in _KEYS["observer"] - {"obs_std"}
            },
            # the bound is written only when it differs from its mode's default, so that
            # with_(privacy={"mode": ...}) changes a defaulted bound along with the mode
            "privacy": {
                k: getattr(pr, k)
                for k in _KEYS["privacy"]
                if getattr(pr, k) is not None and not (k == "bound" and pr.bound == pr.mode)
            },
            "solver": {
                "backend": self.solver.backend,
                "facets": self.solver.facets,
                "settings": dict(self.solver.settings),
                "budget_fallback": self.solver.budget_fallback,
                **({} if self.solver.time_budget is None
                   else {"time_budget": self.solver.time_budget}),
            },
            "simulate": {
                k: getattr(sim, k) for k in _KEYS["simulate"] if getattr(sim, k) is not None
            },
        }
        return out

    def to_toml(self) -> str:
        """Serialise to TOML text (the format :meth:`from_toml` reads)."""
        lines: list[str] = []

        def fmt(v: Any) -> str:
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, str):
                return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
            if isinstance(v, list | tuple):
                return "[" + ", ".join(fmt(x) for x in v) + "]"
            if isinstance(v, dict):
                return "{" + ", ".join(f"{k} = {fmt(x)}" for k, x in v.items()) + "}"
            return repr(float(v)) if isinstance(v, float) else str(v)

        d = self.to_dict()
        for table in ("domain", "agent", "task", "observer", "privacy", "solver", "simulate"):
            lines.append(f"[{table}]")
            for k, v in sorted(d[table].items()):
                if table == "task" and k == "envelope":
                    continue
                lines.append(f"{k} = {fmt(v)}")
            lines.append("")
            if table == "task":
                lines.append("[task.envelope]")
                for k, v in sorted(d["task"]["envelope"].items()):
                    lines.append(f"{k} = {fmt(v)}")
                lines.append("")
        return "\n".join(lines)

    def replace(self, **changes: Any) -> Scenario:
        """``dataclasses.replace`` on the scenario (validated again)."""
        return replace(self, **changes)
