"""Why a step is (in)feasible, and where (method.md §5, §10): the feasibility analyser
(:mod:`~pcbfopt.analysis.feasibility`), the one-step report of ``pcbfopt step``
(:mod:`~pcbfopt.analysis.report`) and the feasibility maps over (β, ϱ)
(:mod:`~pcbfopt.analysis.maps`). Asks the solver registry, never a particular backend.
"""
