"""pcbfopt: intent-privacy control against a Rao–Blackwellized particle-filter observer.

The public names of method.md §1.4 are importable from here. They load lazily, so ``import pcbfopt``
stays light: the solver backends, scipy.spatial, matplotlib and numba load only when used.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from pcbfopt.errors import ParameterError, PcbfError, ProgramError, SolverError, SolverNotFound
from pcbfopt.observer.belief import Belief
from pcbfopt.params import (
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
from pcbfopt.scenario import Scenario

__version__ = "0.1.0"

# name -> module (relative to the package) for lazily loaded public names
_LAZY: dict[str, str] = {
    # observer (method.md §2)
    "Prediction": "observer.filter",
    "predict": "observer.filter",
    "update": "observer.filter",
    "resample": "observer.filter",
    "step": "observer.filter",
    "effective_sample_size": "observer.filter",
    "paper_copies": "observer.filter",
    "distinct_count": "observer.filter",
    "neff_distinct": "observer.filter",
    "log_likelihood": "observer.filter",
    "log_likelihood_ratio": "observer.filter",
    "step_detailed": "observer.filter",
    # leakage (method.md §3)
    "log_kernels": "leakage.bounds",
    "log_S": "leakage.bounds",
    "log_S_batch": "leakage.bounds",
    "lower_bound": "leakage.bounds",
    "lower_bound_terms": "leakage.bounds",
    "upper_bound": "leakage.bounds",
    "exact_kl": "leakage.bounds",
    "barrier": "leakage.bounds",
    "effective_mass_bound": "leakage.bounds",
    # Chebyshev centre (paper §4.2)
    "chebyshev_center": "pcbf.chebyshev",
    "diameter": "pcbf.chebyshev",
    # certificates (method.md §4)
    "certificates": "pcbf.step",
    "Delta_r": "pcbf.lemma2",
    "Delta_b": "pcbf.lemma1",
    "Delta_b_at": "pcbf.lemma1",
    "psi": "pcbf.lemma1",
    "kappa_n": "pcbf.lemma1",
    "increment_bound": "pcbf.lemma1",
    "increment_bound_inverse": "pcbf.lemma1",
    "E_pi_gamma": "pcbf.lemma2",
    "mu_max": "pcbf.theorem2",
    "mu_interval": "pcbf.theorem2",
    "privacy_radius": "pcbf.theorem2",
    "alpha_thm2": "pcbf.theorem2",
    "delta_f": "pcbf.theorem2",
    "barrier_sharp": "pcbf.sharp",
    "barrier_sharp_gradient": "pcbf.sharp",
    "horizon_guarantee": "pcbf.theorem2",
    "per_step_delta": "pcbf.theorem2",
    "L_paper": "pcbf.lemma1",
    "u_b": "pcbf.lemma1",
    "u_p": "pcbf.lemma1",
    "u_t": "pcbf.lemma1",
    "systematic_count_bounds": "pcbf.lemma2",
    "systematic_log_A_max": "pcbf.lemma2",
    # sampled certificate (method.md §6.4 "sampled")
    "verify_step": "pcbf.sampled",
    "Verification": "pcbf.sampled",
    "cloud_geometry": "pcbf.chebyshev",
    # tight certificate (method.md §6)
    "certify": "pcbf.certify",
    "certify_ball": "pcbf.certify",
    "Certificate": "pcbf.certify",
    "tight_ball": "pcbf.tight",
    "TightBall": "pcbf.tight",
    "solve_sampled": "program.sampled",
    # the step program (method.md §5)
    "build_step": "program.builder",
    "solve_step": "program.solve",
    "step_report": "analysis.report",
    "step_data": "program.builder",
    "StepQP": "program.fast_path",
    # feasibility
    "analyse": "analysis.feasibility",
    "FeasibilityReport": "analysis.feasibility",
    "feasibility_map": "analysis.maps",
    "FeasibilityMap": "analysis.maps",
    "Program": "program.cone",
    "SOC": "program.cone",
    "Solution": "program.solution",
    "Status": "program.solution",
    "unit_ball_polytope": "program.polytope",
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
