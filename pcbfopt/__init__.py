"""pcbfopt: intent-privacy control against a Rao–Blackwellized particle-filter observer.

The public names of SPEC §A are importable from here. They load lazily, so ``import pcbfopt``
stays light: the solver backends, scipy.spatial, matplotlib and numba load only when used.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from .belief import Belief
from .errors import ParameterError, PcbfError, ProgramError, SolverError, SolverNotFound
from .params import (
    AgentParams,
    Envelope,
    Intent,
    IntentDomain,
    ObserverParams,
    PrivacyParams,
    SimulateParams,
    SolverParams,
    lambda_gain,
)
from .scenario import Scenario

__version__ = "0.1.0"

# name -> module (relative to the package) for lazily loaded public names
_LAZY: dict[str, str] = {
    # observer (SPEC §B)
    "Prediction": "observer",
    "predict": "observer",
    "update": "observer",
    "resample": "observer",
    "step": "observer",
    "effective_sample_size": "observer",
    "paper_copies": "observer",
    "distinct_count": "observer",
    "neff_distinct": "observer",
    "log_likelihood": "observer",
    "log_likelihood_ratio": "observer",
    "step_detailed": "observer",
    # leakage (SPEC §C)
    "log_kernels": "leakage",
    "log_S": "leakage",
    "log_S_batch": "leakage",
    "lower_bound": "leakage",
    "lower_bound_terms": "leakage",
    "upper_bound": "leakage",
    "exact_kl": "leakage",
    "barrier": "leakage",
    "effective_mass_bound": "leakage",
    # Chebyshev centre (paper §4.2)
    "chebyshev_center": "chebyshev",
    "diameter": "chebyshev",
    # certificates (SPEC §D)
    "certificates": "pcbf",
    "Delta_r": "pcbf",
    "Delta_b": "pcbf",
    "Delta_b_at": "pcbf",
    "psi": "pcbf",
    "kappa_n": "pcbf",
    "increment_bound": "pcbf",
    "increment_bound_inverse": "pcbf",
    "E_pi_gamma": "pcbf",
    "mu_max": "pcbf",
    "mu_interval": "pcbf",
    "privacy_radius": "pcbf",
    "alpha_thm2": "pcbf",
    "delta_f": "pcbf",
    "barrier_sharp": "pcbf",
    "barrier_sharp_gradient": "pcbf",
    "horizon_guarantee": "pcbf",
    "per_step_delta": "pcbf",
    "L_paper": "pcbf",
    "u_b": "pcbf",
    "u_p": "pcbf",
    "u_t": "pcbf",
    "systematic_count_bounds": "pcbf",
    "systematic_log_A_max": "pcbf",
    "cloud_geometry": "chebyshev",
    # the step program (SPEC §F)
    "build_step": "step_program",
    "solve_step": "step_program",
    "step_report": "step_program",
    "step_data": "step_program",
    "StepQP": "fast_step",
    # feasibility (issue 4)
    "analyse": "feasibility",
    "FeasibilityReport": "feasibility",
    "feasibility_map": "maps",
    "FeasibilityMap": "maps",
    "Program": "program",
    "SOC": "program",
    "Solution": "solution",
    "Status": "solution",
    "unit_ball_polytope": "polytope",
    "Solver": "solvers",
}

__all__ = [
    "AgentParams",
    "Belief",
    "Envelope",
    "Intent",
    "IntentDomain",
    "ObserverParams",
    "ParameterError",
    "PcbfError",
    "PrivacyParams",
    "ProgramError",
    "Scenario",
    "SimulateParams",
    "SolverError",
    "SolverNotFound",
    "SolverParams",
    "lambda_gain",
    "solvers",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name == "solvers":
        return importlib.import_module(".solvers", __name__)
    mod = _LAZY.get(name)
    if mod is None and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f".{name}", __name__)
    if mod is None:
        raise AttributeError(f"module 'pcbfopt' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
