"""The certificates of one control step (method.md §4, §11): the PCBF's drop bounds.

Down the pipeline: :mod:`~pcbfopt.pcbf.chebyshev` (the cloud's minimum enclosing ball and
diameter, §4.2) → :mod:`~pcbfopt.pcbf.lemma1` (ψ, the increment bound, κ_n, Δ_b) and
:mod:`~pcbfopt.pcbf.lemma2` (Δ_r, its systematic extension, E_π[γ]) → :mod:`~pcbfopt.pcbf.theorem2`
(Δ_tot, δ_f, α of Theorem 2, the horizon, Remark 3's μ_max, §6's μ-interval and ρ_priv) →
:mod:`~pcbfopt.pcbf.sharp` (b♯(y) and its gradient through the weight update) →
:mod:`~pcbfopt.pcbf.step` (``certificates()``: all of them at one (belief, prediction) in one
fused pass, returned as :class:`~pcbfopt.pcbf.step.Certificates`). Knows the observer and
leakage; not programs, solvers or simulation.
"""
