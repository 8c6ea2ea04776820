"""pcbfopt: intent-privacy control against a Rao–Blackwellized particle-filter observer.

The public API, by floor of the pipeline (observer → leakage → certificates → program →
solvers → analysis). Every other name is reachable from its subpackage (``pcbfopt.params``,
``pcbfopt.observer``, ``pcbfopt.leakage``, ``pcbfopt.pcbf``, ``pcbfopt.program``,
``pcbfopt.analysis``, ``pcbfopt.experiments``). The names load lazily, so ``import pcbfopt``
stays light: the solver backends, scipy.spatial, matplotlib and numba load only when used.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from pcbfopt._lazy import load
from pcbfopt.errors import ParameterError, PcbfError, ProgramError, SolverError, SolverNotFound
from pcbfopt.observer.belief import Belief
from pcbfopt.scenario import Scenario

__version__ = "0.1.0"

# name -> module (relative to the package) for lazily loaded public names
_LAZY: dict[str, str] = {
    # the observer
    "Prediction": "observer.filter",
    "predict": "observer.filter",
    "update": "observer.filter",
    "resample": "observer.filter",
    "step": "observer.filter",
    # leakage: the bounds, the exact KL and the barrier
    "lower_bound": "leakage.bounds",
    "upper_bound": "leakage.bounds",
    "exact_kl": "leakage.bounds",
    "barrier": "leakage.bounds",
    # the step's certificates
    "certificates": "pcbf.step",
    "chebyshev_center": "pcbf.chebyshev",
    "psi": "pcbf.lemma1",
    "kappa_n": "pcbf.lemma1",
    "increment_bound": "pcbf.lemma1",
    "Delta_b": "pcbf.lemma1",
    "Delta_r": "pcbf.lemma2",
    "E_pi_gamma": "pcbf.lemma2",
    "mu_max": "pcbf.theorem2",
    "mu_interval": "pcbf.theorem2",
    # the tight and sampled certificates
    "certify": "pcbf.certify",
    "certify_ball": "pcbf.certify",
    "Certificate": "pcbf.certify",
    "tight_ball": "pcbf.tight",
    "resampling_bound": "pcbf.jitter",
    "verify_step": "pcbf.sampled",
    "Verification": "pcbf.sampled",
    # the step program and its solution
    "Program": "program.cone",
    "Solution": "program.solution",
    "Status": "program.solution",
    "build_step": "program.builder",
    "solve_step": "program.solve",
    "warm": "program.warm",
    "StepQP": "program.fast_path",
    # feasibility
    "analyse": "analysis.feasibility",
    "feasibility_map": "analysis.maps",
    "FeasibilityMap": "analysis.maps",
}

__all__ = [
    # configuration and errors
    "Scenario",
    "PcbfError",
    "ParameterError",
    "ProgramError",
    "SolverError",
    "SolverNotFound",
    # the belief (the rest of the observer is in _LAZY)
    "Belief",
    # the solver registry: pcbfopt.solvers.solve, Solver, available, …
    "solvers",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name == "solvers":
        return importlib.import_module(".solvers", __name__)
    mod = _LAZY.get(name)
    if mod is None and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f".{name}", __name__)
    return load(__name__, _LAZY, name)


def __dir__() -> list[str]:
    return sorted(__all__)
