"""Leakage (method.md §3): the kernels γ_ν, the sums S_ν, the lower and upper bounds of
KL(q_θ* ‖ Σ_j w_j q_θj), the barrier b(z) and the exact KL by Monte Carlo.

Modules: :mod:`~pcbfopt.leakage.bounds`. Depends on the observer's belief only.
"""
